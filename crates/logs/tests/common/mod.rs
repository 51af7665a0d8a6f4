//! A hand-made log with every message type, shared by the integration tests.
#![allow(dead_code)] // each test binary uses a different part

use std::collections::BTreeMap;
use std::path::Path;

use stalefusion_geom::nalgebra::{Point3, Vector3};
use stalefusion_geom::{Box3, CameraModel, Class, Nanos, planar_pose};
use stalefusion_logs::types::{
    CameraFrame, CameraInfo, Label, LabelSet, LidarPoint, LidarSweep, RadarPoint, RadarScan,
    Transform, names,
};
use stalefusion_logs::{LogWriter, WriterOptions};

/// A large epoch (2023), so timestamps exercise the full u32-seconds range.
pub const T0: Nanos = 1_700_000_000_000_000_000;
pub const MS: Nanos = 1_000_000;

/// One message of the synthetic log (the library's own message value).
pub use stalefusion_logs::types::Message as Msg;

pub struct Synthetic {
    /// `(log_time, message)` in the order they are written (sorted by log_time).
    pub messages: Vec<(Nanos, Msg)>,
    pub segment: BTreeMap<String, String>,
    pub cameras: Vec<CameraModel>,
}

pub fn camera_model() -> CameraModel {
    CameraModel::from_fov(64, 48, 70f64.to_radians(), 25e-6, 0.008)
}

/// A small deterministic pseudo-random sequence (no rand dependency in this crate).
pub struct Lcg(pub u64);
impl Lcg {
    pub fn next_f32(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

pub fn lidar_sweep(name: &str, t_l: Nanos, n: usize, rng: &mut Lcg) -> LidarSweep {
    let points = (0..n)
        .map(|i| LidarPoint {
            xyz: [
                rng.next_f32() * 50.0,
                rng.next_f32() * 50.0,
                rng.next_f32() * 3.0,
            ],
            intensity: rng.next_f32().abs(),
            t: -0.1 * (n - 1 - i) as f32 / n as f32,
            ring: (i % 32) as u16,
        })
        .collect();
    LidarSweep {
        name: name.into(),
        t_l,
        points,
    }
}

pub fn radar_scan(name: &str, t_r: Nanos, ts: &[f32], rng: &mut Lcg) -> RadarScan {
    RadarScan {
        name: name.into(),
        t_r,
        points: ts
            .iter()
            .map(|&t| RadarPoint {
                xyz: [rng.next_f32() * 80.0, rng.next_f32() * 20.0, rng.next_f32()],
                rcs: rng.next_f32() * 20.0,
                snr: rng.next_f32().abs() * 30.0,
                doppler: rng.next_f32() * 10.0,
                doppler_interval: 40.0,
                t,
            })
            .collect(),
    }
}

pub fn jpeg_like(seed: u8, len: usize) -> Vec<u8> {
    // Arbitrary bytes: the round trip must preserve them exactly, whatever they are.
    let mut v = vec![0xFF, 0xD8];
    v.extend((0..len).map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed)));
    v.extend([0xFF, 0xD9]);
    v
}

/// Builds the synthetic log: 2 LiDARs, 3 radars, 2 cameras, ego poses at 100 Hz for 0.5 s,
/// static extrinsics, calibrations, labels, segment metadata; varied arrival delays.
pub fn synthetic() -> Synthetic {
    let mut rng = Lcg(7);
    let mut msgs: Vec<(Nanos, Msg)> = Vec::new();
    let cam = camera_model();
    // Static extrinsics and calibration at the start (capture 0 and T0), arriving at T0.
    for (i, frame) in [
        "lidar_top",
        "lidar_rear",
        "radar_front",
        "radar_left",
        "radar_rear",
        "cam_front",
        "cam_back",
    ]
    .iter()
    .enumerate()
    {
        let tf = Transform {
            t: 0,
            parent: names::EGO.into(),
            child: frame.to_string(),
            pose: planar_pose(1.0 + i as f64 * 0.1, -0.3, 1.7, 0.25 * i as f64),
        };
        msgs.push((T0, Msg::Transform(tf)));
    }
    for name in ["front", "back"] {
        let info = CameraInfo {
            name: name.into(),
            t: T0,
            model: cam,
        };
        msgs.push((T0, Msg::CameraInfo(info)));
    }
    // Ego poses at 100 Hz, 5 ms transport delay.
    for k in 0..50u64 {
        let t = T0 + k * 10 * MS;
        let s = k as f64 * 0.01;
        let tf = Transform {
            t,
            parent: names::WORLD.into(),
            child: names::EGO.into(),
            pose: planar_pose(100.0 + 10.0 * s, -20.0 + 0.5 * s * s, 0.0, 0.3 + 0.2 * s),
        };
        msgs.push((t + 5 * MS, Msg::Transform(tf)));
    }
    // LiDARs at 10 Hz; the rear one is late by 120 ms once (an old sweep arriving late).
    for k in 0..4u64 {
        let t = T0 + 100 * MS * (k + 1);
        msgs.push((
            t + 30 * MS,
            Msg::Lidar(lidar_sweep("top", t, 300, &mut rng)),
        ));
        let delay = if k == 1 { 120 * MS } else { 20 * MS };
        let mut rear = lidar_sweep("rear", t - 3 * MS, 100, &mut rng);
        if k == 0 {
            // NaN and infinities pass through the writer and reader bit for bit.
            rear.points[0].xyz[0] = f32::NAN;
            rear.points[1].intensity = f32::INFINITY;
            rear.points[2].t = -0.0;
        }
        msgs.push((t - 3 * MS + delay, Msg::Lidar(rear)));
        let labels = LabelSet {
            t,
            objects: (0..3u64)
                .map(|i| Label {
                    track_id: 1000 + i,
                    class: Class::ALL[i as usize],
                    box3: Box3::upright(
                        Point3::new(10.0 + i as f64 / 3.0, -2.0 * i as f64, 0.8),
                        Vector3::new(4.5 - i as f64, 1.9, 1.6),
                        0.1 * k as f64 - 0.7 * i as f64,
                        Vector3::new(5.0 + 0.1 * k as f64, 1.0 / 3.0, 0.0),
                    ),
                })
                .collect(),
        };
        msgs.push((t + 1, Msg::Labels(labels)));
    }
    // Cameras phase-locked 25 ms before the sweep end, 40-70 ms delays.
    for k in 0..4u64 {
        for (ci, name) in ["front", "back"].iter().enumerate() {
            let t = T0 + 100 * MS * (k + 1) - 25 * MS * (ci as u64 + 1);
            let frame = CameraFrame {
                name: name.to_string(),
                t_c: t,
                jpeg: jpeg_like((k * 2 + ci as u64) as u8, 500 + 37 * k as usize),
            };
            msgs.push((t + (40 + 10 * k + 5 * ci as u64) * MS, Msg::Camera(frame)));
        }
    }
    // Radars at their own rates and phases; points up to 40 ms before the scan time.
    for (name, period, phase) in [
        ("front", 50 * MS, 3 * MS),
        ("left", 70 * MS, 11 * MS),
        ("rear", 80 * MS, 0),
    ] {
        let mut t = T0 + phase;
        while t < T0 + 450 * MS {
            let scan = radar_scan(name, t, &[-0.04, -0.02, -0.001, 0.0], &mut rng);
            msgs.push((t + 15 * MS, Msg::Radar(scan)));
            t += period;
        }
    }
    msgs.sort_by_key(|m| m.0);
    let mut segment = BTreeMap::new();
    segment.insert("seed".to_string(), "42".to_string());
    segment.insert("latency_profile".to_string(), "nominal".to_string());
    segment.insert(
        "config_toml".to_string(),
        "[world]\ndensity = 0.5\n".to_string(),
    );
    Synthetic {
        messages: msgs,
        segment,
        cameras: vec![cam, cam],
    }
}

impl Synthetic {
    pub fn write(&self, path: &Path, options: WriterOptions) {
        let mut w = LogWriter::create_with(path, options).unwrap();
        w.write_metadata("stalefusion.segment", &self.segment)
            .unwrap();
        for (log, m) in &self.messages {
            w.write(m, *log).unwrap();
        }
        w.finish().unwrap();
    }

    pub fn count(&self, topic: &str) -> usize {
        self.messages
            .iter()
            .filter(|(_, m)| m.topic() == topic)
            .count()
    }

    pub fn topics(&self) -> Vec<String> {
        let mut t: Vec<String> = self.messages.iter().map(|(_, m)| m.topic()).collect();
        t.sort();
        t.dedup();
        t
    }
}

/// Bitwise equality of LiDAR points (NaN == NaN when the bits match).
pub fn lidar_bits(p: &LidarPoint) -> [u32; 6] {
    [
        p.xyz[0].to_bits(),
        p.xyz[1].to_bits(),
        p.xyz[2].to_bits(),
        p.intensity.to_bits(),
        p.t.to_bits(),
        p.ring as u32,
    ]
}

pub fn radar_bits(p: &RadarPoint) -> [u32; 8] {
    [
        p.xyz[0].to_bits(),
        p.xyz[1].to_bits(),
        p.xyz[2].to_bits(),
        p.rcs.to_bits(),
        p.snr.to_bits(),
        p.doppler.to_bits(),
        p.doppler_interval.to_bits(),
        p.t.to_bits(),
    ]
}
