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

/// The offsets at decision times `d = T_L + budget` for every sweep `T_L` of every LiDAR in the
/// log: the detector runs once per sweep, `budget` after its capture (enough for an on-time
/// sweep to arrive). Everything that had arrived by `d` (log_time <= d) counts.
pub fn arrival_offsets(reader: &LogReader, budget: Nanos) -> ArrivalOffsets {
    let lidars = reader.lidars();
    let cameras = reader.cameras();
    let radars = reader.radars();
    let mut out = ArrivalOffsets::default();
    let Some(first) = lidars.first() else {
        return out;
    };
    // The decision clock follows the first LiDAR's capture schedule.
    let decisions: Vec<Nanos> = reader
        .lidar_sweeps(first)
        .iter()
        .map(|e| e.publish_time + budget)
        .collect();
    for &d in &decisions {
        let t_r = radars
            .iter()
            .filter_map(|r| reader.latest_arrived(&names::radar_topic(r), d))
            .map(|e| e.publish_time)
            .max();
        for l in &lidars {
            let Some(t_l) = reader.latest_arrived(&names::lidar_topic(l), d).map(|e| e.publish_time) else {
                continue;
            };
            for c in &cameras {
                if let Some(t_c) = reader.latest_arrived(&names::camera_image_topic(c), d) {
                    out.camera_minus_lidar.push(secs_between(t_c.publish_time, t_l));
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
