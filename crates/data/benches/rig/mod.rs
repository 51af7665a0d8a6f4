//! A synthetic log with the default rig's sizes (shared by the pipeline bench and the memory
//! example): one 32-beam LiDAR (32 x 1024 returns per sweep), six 384 x 192 cameras (textured
//! JPEG, quality 85), five radars (~70 scans/s of 64 points), ego poses at 100 Hz, 20 labelled
//! objects per sweep.
#![allow(dead_code)]

use std::f64::consts::{PI, TAU};
use std::path::Path;

use nalgebra::{Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use stalefusion_geom::{Box3, CameraModel, Class, Nanos, Pose, planar_pose, to_nanos};
use stalefusion_logs::LogWriter;
use stalefusion_logs::types::{
    CameraFrame, Label, LabelSet, LidarPoint, LidarSweep, Message, RadarPoint, RadarScan,
    Transform, names,
};

const MS: Nanos = 1_000_000;
const T0: Nanos = 1_000_000_000;

fn ego(t: Nanos) -> Pose {
    let s = (t as f64 - T0 as f64) * 1e-9;
    let (v, w) = (10.0, 0.1);
    planar_pose(
        v / w * (w * s).sin(),
        v / w * (1.0 - (w * s).cos()),
        0.0,
        w * s,
    )
}

fn camera_pose(heading_deg: f64) -> Pose {
    let base = UnitQuaternion::from_quaternion(Quaternion::new(0.5, -0.5, 0.5, -0.5));
    let yaw = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), heading_deg.to_radians());
    let h = heading_deg.to_radians();
    Pose::from_parts(
        Translation3::new(1.0 + 0.7 * h.cos(), 0.7 * h.sin(), 1.6),
        yaw * base,
    )
}

/// A textured image (smooth shading plus high-frequency detail), so JPEG decode costs what a
/// rendered street scene costs.
fn image_for(k: u64, c: usize) -> Vec<u8> {
    let mut rgb = image::RgbImage::new(384, 192);
    let mut seed = k * 31 + c as u64 + 1;
    for (x, y, p) in rgb.enumerate_pixels_mut() {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let n = ((seed >> 58) as u8).wrapping_mul(3);
        let sky = y < 80;
        let base = if sky {
            [120 + (y / 2) as u8, 160, 220]
        } else {
            let stripe = if (x / 24 + y / 12) % 2 == 0 { 40 } else { 0 };
            [90 + stripe, 90 + stripe, 95 + stripe]
        };
        *p = image::Rgb([
            base[0].saturating_add(n),
            base[1].saturating_add(n),
            base[2].saturating_add(n),
        ]);
    }
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 85)
        .encode_image(&rgb)
        .expect("jpeg");
    out
}

fn sweep(k: u64, t_l: Nanos) -> LidarSweep {
    let mut points = Vec::with_capacity(32 * 1024);
    for col in 0..1024u64 {
        let back = (1023 - col) * 100 * MS / 1024;
        let az = PI - TAU * back as f64 / (100 * MS) as f64;
        for ring in 0..32u16 {
            let el = (-25.0 + 40.0 * ring as f64 / 31.0f64).to_radians();
            let d = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            // Ground below, a wall 30 m away elsewhere.
            let r = if d.z < -0.02 {
                (1.8 / -d.z).min(30.0)
            } else {
                30.0
            };
            let p = d * (r + ((col + ring as u64 + k) % 7) as f64 * 0.01);
            points.push(LidarPoint {
                xyz: [p.x as f32, p.y as f32, p.z as f32],
                intensity: 0.3,
                t: -(back as f64 * 1e-9) as f32,
                ring,
            });
        }
    }
    LidarSweep {
        name: "top".into(),
        t_l,
        points,
    }
}

/// Writes a log of `sweeps` LiDAR sweeps (10 per second) to `path`.
pub fn write_log(path: &Path, sweeps: u64) {
    let mut w = LogWriter::create(path).expect("create");
    let headings = [0.0, 60.0, -60.0, 120.0, -120.0, 180.0];
    let cams = [
        "front",
        "front_left",
        "front_right",
        "rear_left",
        "rear_right",
        "rear",
    ];
    let radars = [
        ("front", 0.0, 13.0),
        ("front_left", 45.0, 13.0),
        ("front_right", -45.0, 14.0),
        ("rear_left", 135.0, 15.0),
        ("rear_right", -135.0, 13.5),
    ];
    let t_static = T0 - 900 * MS;
    let mut statics = vec![(names::lidar_frame("top"), planar_pose(1.0, 0.0, 1.8, 0.0))];
    for (c, h) in cams.iter().zip(headings) {
        statics.push((names::camera_frame(c), camera_pose(h)));
    }
    for (r, yaw, _) in radars {
        statics.push((
            names::radar_frame(r),
            planar_pose(2.0, 0.0, 0.5, f64::to_radians(yaw)),
        ));
    }
    let model = CameraModel::from_fov(384, 192, 70f64.to_radians(), 25e-6, 0.01);
    let cameras: Vec<_> = cams.iter().map(|c| (c.to_string(), model)).collect();
    w.write_rig(&statics, &cameras, t_static).expect("rig");
    let mut msgs: Vec<(Nanos, Message)> = Vec::new();
    let end = T0 + sweeps * 100 * MS;
    let mut t = T0 - 900 * MS;
    while t <= end + 100 * MS {
        let tf = Transform {
            t,
            parent: names::WORLD.into(),
            child: names::EGO.into(),
            pose: ego(t),
        };
        msgs.push((t + 2 * MS, Message::Transform(tf)));
        t += 10 * MS;
    }
    for k in 0..sweeps {
        let t_l = T0 + (k + 1) * 100 * MS;
        msgs.push((t_l + 30 * MS, Message::Lidar(sweep(k, t_l))));
        for (c, (name, h)) in cams.iter().zip(headings).enumerate() {
            let d = (PI - h.to_radians()).rem_euclid(TAU);
            let t_c = t_l - to_nanos(0.1 * d / TAU);
            let f = CameraFrame {
                name: (*name).into(),
                t_c,
                jpeg: image_for(k, c),
            };
            msgs.push((t_c + 25 * MS, Message::Camera(f)));
        }
        let objects = (0..20u64)
            .map(|i| {
                let a = i as f64 * TAU / 20.0;
                let e = ego(t_l);
                let c = e * Point3::new(15.0 * a.cos(), 15.0 * a.sin(), 0.8);
                Label {
                    track_id: i,
                    class: Class::ALL[i as usize % 3],
                    box3: Box3::upright(
                        c,
                        Vector3::new(4.0, 1.8, 1.6),
                        a,
                        Vector3::new(5.0, 0.0, 0.0),
                    ),
                }
            })
            .collect();
        msgs.push((t_l, Message::Labels(LabelSet { t: t_l, objects })));
    }
    for (ri, (name, _, rate)) in radars.iter().enumerate() {
        let mut j = 0u64;
        loop {
            let t_r = T0 + to_nanos(0.011 * (ri + 1) as f64 + j as f64 / rate);
            if t_r > end {
                break;
            }
            let points = (0..64)
                .map(|i| {
                    let az = ((i as f64 - 32.0) * 2.0).to_radians();
                    let r = 10.0 + i as f64;
                    RadarPoint {
                        xyz: [(r * az.cos()) as f32, (r * az.sin()) as f32, 0.5],
                        rcs: 5.0,
                        snr: 20.0,
                        doppler: -3.0,
                        doppler_interval: 26.0,
                        t: 0.0,
                    }
                })
                .collect();
            let scan = RadarScan {
                name: (*name).into(),
                t_r,
                points,
            };
            msgs.push((t_r + 15 * MS, Message::Radar(scan)));
            j += 1;
        }
    }
    msgs.sort_by_key(|m| m.0);
    for (lt, m) in &msgs {
        w.write(m, *lt).expect("write");
    }
    w.finish().expect("finish");
}
