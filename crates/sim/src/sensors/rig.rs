//! The default rig and the check of a whole rig.

use super::*;

/// Checks every sensor of a rig and that names are unique per modality (their topics and
/// frames would collide).
pub fn validate_rig(
    lidars: &[LidarConfig],
    cameras: &[CameraConfig],
    radars: &[RadarConfig],
) -> Result<(), SensorConfigError> {
    fn unique<'a>(
        modality: &'static str,
        names: impl Iterator<Item = &'a str>,
    ) -> Result<(), SensorConfigError> {
        let mut seen = std::collections::HashSet::new();
        for n in names {
            if !seen.insert(n) {
                return Err(SensorConfigError::DuplicateName {
                    modality,
                    name: n.to_string(),
                });
            }
        }
        Ok(())
    }
    lidars.iter().try_for_each(LidarConfig::validate)?;
    cameras.iter().try_for_each(CameraConfig::validate)?;
    radars.iter().try_for_each(RadarConfig::validate)?;
    unique("lidar", lidars.iter().map(|s| s.name.as_str()))?;
    unique("camera", cameras.iter().map(|s| s.name.as_str()))?;
    unique("radar", radars.iter().map(|s| s.name.as_str()))
}

/// The default rig, resembling the paper's: one 32-beam roof LiDAR at 10 Hz whose sweep ends
/// pointing backwards; six 384x192 cameras around the roof (front, front-left/right at ±60°,
/// rear-left/right at ±120°, rear); five radars: a 20 Hz long-range front radar and four
/// corner radars at 13-15 Hz with distinct firing offsets and Doppler intervals.
pub fn default_rig() -> (Vec<LidarConfig>, Vec<CameraConfig>, Vec<RadarConfig>) {
    let lidars = vec![LidarConfig::default()];
    let cams = [
        ("front", 0.0, 1.7, 0.0),
        ("front_left", 60.0, 1.5, 0.7),
        ("front_right", -60.0, 1.5, -0.7),
        ("rear_left", 120.0, 0.6, 0.7),
        ("rear_right", -120.0, 0.6, -0.7),
        ("rear", 180.0, 0.2, 0.0),
    ];
    let cameras = cams
        .iter()
        .map(|&(name, yaw, x, y)| CameraConfig {
            name: name.to_string(),
            mount: Mount::at(x, y, 1.6, yaw),
            ..CameraConfig::default()
        })
        .collect();
    let front = RadarConfig::default();
    // Corner radars: (name, x, y, yaw, rate, firing offset, Doppler interval). Distinct rates,
    // offsets and intervals as the paper's rig, so their velocity ambiguities differ.
    let corners = [
        ("front_left", 3.5, 0.8, 45.0, 13.0, 0.011, 26.0),
        ("front_right", 3.5, -0.8, -45.0, 14.0, 0.023, 29.0),
        ("rear_left", -0.9, 0.8, 135.0, 15.0, 0.037, 32.0),
        ("rear_right", -0.9, -0.8, -135.0, 13.5, 0.049, 35.0),
    ];
    let mut radars = vec![front];
    radars.extend(
        corners
            .iter()
            .map(|&(name, x, y, yaw, rate, off, interval)| RadarConfig {
                name: name.to_string(),
                mount: Mount::at(x, y, 0.5, yaw),
                rate_hz: rate,
                firing_offset_s: off,
                hfov_deg: 150.0,
                max_range_m: 80.0,
                doppler_interval_mps: interval,
                snr_offset_db: 78.0,
                clutter_rate: 4.0,
                max_points: 64,
                ..RadarConfig::default()
            }),
    );
    (lidars, cameras, radars)
}
