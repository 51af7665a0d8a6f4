//! Staleness on arrival (the paper's Figure 2): at each decision time, what was the newest
//! LiDAR sweep, camera frame and radar scan that had arrived, and how far apart were their
//! capture times?

use stalefusion_geom::{Nanos, secs_between};
use stalefusion_logs::LogReader;
use stalefusion_logs::types::names;

/// Capture-time offsets seen on arrival.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ArrivalOffsets {
    /// `T_C - T_L`, seconds, one sample per (decision, camera, LiDAR).
    pub camera_minus_lidar: Vec<f64>,
    /// `T_R - T_L`, seconds, one sample per (decision, LiDAR); `T_R` is the newest radar point
    /// of all radars that had arrived.
    pub radar_minus_lidar: Vec<f64>,
    /// Number of decision times.
    pub decisions: usize,
}

/// The offsets at decision times `d_k = T_L(k) + budget`, one per sweep `k` of the first LiDAR:
/// the detector runs once per cycle, `budget` after the sweep's capture (enough for on-time
/// data to arrive). It takes, per sensor, the newest message of cycle `k` or older that had
/// arrived by `d_k` (log_time <= d_k): LiDARs and cameras captured at or before `T_L(k)` (the
/// phase-locked camera frames of cycle `k` precede `T_L(k)`), so a late sweep makes the LiDAR
/// stale (`T_C - T_L > 0`) and a late frame the camera (`T_C - T_L < -period`). Radars are not
/// phase-locked: the newest radar point that had arrived by `d_k` counts, whatever its cycle.
pub fn arrival_offsets(reader: &LogReader, budget: Nanos) -> ArrivalOffsets {
    let lidars = reader.lidars();
    let cameras = reader.cameras();
    let radars = reader.radars();
    let mut out = ArrivalOffsets::default();
    let Some(first) = lidars.first() else {
        return out;
    };
    // The decision clock follows the first LiDAR's capture schedule (its median sweep period),
    // so a cycle whose sweep was lost still has a decision (with a stale LiDAR).
    let sweeps: Vec<Nanos> = reader
        .lidar_sweeps(first)
        .iter()
        .map(|e| e.publish_time)
        .collect();
    let mut periods: Vec<Nanos> = sweeps
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|&p| p > 0)
        .collect();
    periods.sort_unstable();
    let decisions: Vec<Nanos> = match (
        sweeps.first(),
        sweeps.last(),
        periods.get(periods.len() / 2),
    ) {
        (Some(&t0), Some(&t1), Some(&period)) => {
            let n = ((t1 - t0) as f64 / period as f64).round() as u64;
            (0..=n).map(|k| t0 + k * period + budget).collect()
        }
        _ => sweeps.iter().map(|t| t + budget).collect(),
    };
    for &d in &decisions {
        let t_r = radars
            .iter()
            .filter_map(|r| reader.latest_arrived(&names::radar_topic(r), d))
            .map(|e| e.publish_time)
            .max();
        for l in &lidars {
            let Some(t_l) = reader
                .latest_arrived_captured_by(&names::lidar_topic(l), d, d - budget)
                .map(|e| e.publish_time)
            else {
                continue;
            };
            for c in &cameras {
                let topic = names::camera_image_topic(c);
                if let Some(t_c) = reader.latest_arrived_captured_by(&topic, d, d - budget) {
                    out.camera_minus_lidar
                        .push(secs_between(t_c.publish_time, t_l));
                }
            }
            if let Some(t_r) = t_r {
                out.radar_minus_lidar.push(secs_between(t_r, t_l));
            }
        }
        out.decisions += 1;
    }
    out
}
