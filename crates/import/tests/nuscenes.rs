//! Imports a hand-made nuScenes dataroot (official v1.0 schema: JSON tables, `.pcd.bin`,
//! binary radar PCD, JPEG) and checks the log against the answers the fixture was built with.

use std::path::Path;

use serde_json::{Value, json};
use stalefusion_geom::Class;
use stalefusion_import::nuscenes::{
    ImportError, ImportOptions, RawLidarPoint, RawRadarPoint, Tables, import_scene, import_scenes,
    write_lidar_bin, write_radar_pcd,
};
use stalefusion_logs::LogReader;

const T0: u64 = 1_533_000_000_000_000; // µs
const VERSION: &str = "v1.0-mini";

fn write_table(root: &Path, name: &str, rows: Value) {
    let dir = root.join(VERSION);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join(format!("{name}.json")), rows.to_string()).unwrap();
}

fn yaw_quat(yaw: f64) -> Value {
    json!([(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()])
}

fn jpeg() -> Vec<u8> {
    let img = image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([x as u8 * 4, y as u8 * 5, 90]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

/// Two keyframes 0.5 s apart with a LiDAR sweep between them; one front camera and radar; a
/// car (two annotations, moving +4 m along x), a pedestrian, a cyclist with rider and a
/// bicycle without one.
fn dataroot(root: &Path) {
    let t = [T0, T0 + 250_000, T0 + 500_000];
    write_table(
        root,
        "scene",
        json!([{"token": "sc1", "name": "scene-0001", "first_sample_token": "s0",
        "last_sample_token": "s1", "nbr_samples": 2, "log_token": "log1", "description": ""}]),
    );
    write_table(
        root,
        "sample",
        json!([
        {"token": "s0", "timestamp": t[0], "prev": "", "next": "s1", "scene_token": "sc1"},
        {"token": "s1", "timestamp": t[2], "prev": "s0", "next": "", "scene_token": "sc1"}]),
    );
    write_table(
        root,
        "sensor",
        json!([
        {"token": "L", "channel": "LIDAR_TOP", "modality": "lidar"},
        {"token": "C", "channel": "CAM_FRONT", "modality": "camera"},
        {"token": "R", "channel": "RADAR_FRONT", "modality": "radar"}]),
    );
    // nuScenes' LIDAR_TOP frame is x right, y forward: -90° about z from the ego's.
    write_table(
        root,
        "calibrated_sensor",
        json!([
        {"token": "cL", "sensor_token": "L", "translation": [0.9, 0.0, 1.8], "rotation": yaw_quat(-std::f64::consts::FRAC_PI_2), "camera_intrinsic": []},
        {"token": "cC", "sensor_token": "C", "translation": [1.7, 0.0, 1.5], "rotation": [0.5, -0.5, 0.5, -0.5],
         "camera_intrinsic": [[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]]},
        {"token": "cR", "sensor_token": "R", "translation": [3.4, 0.0, 0.5], "rotation": [1.0, 0.0, 0.0, 0.0], "camera_intrinsic": []}]),
    );
    // The ego drives +x at 8 m/s.
    let ego = |i: usize, ti: u64| {
        json!({"token": format!("e{i}"), "timestamp": ti,
        "translation": [8.0 * (ti as f64 - T0 as f64) * 1e-6, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]})
    };
    let mut poses = Vec::new();
    let mut data = Vec::new();
    let mut n = 0;
    let mut add = |sensor: &str, sample: &str, ti: u64, key: bool, file: String, w: u32, h: u32| {
        poses.push(ego(n, ti));
        data.push(json!({"token": format!("d{n}"), "sample_token": sample, "ego_pose_token": format!("e{n}"),
            "calibrated_sensor_token": format!("c{sensor}"), "timestamp": ti, "fileformat": "",
            "is_key_frame": key, "height": h, "width": w, "filename": file, "prev": "", "next": ""}));
        n += 1;
    };
    add(
        "L",
        "s0",
        t[0],
        true,
        "samples/LIDAR_TOP/a.pcd.bin".into(),
        0,
        0,
    );
    add(
        "L",
        "s0",
        t[1],
        false,
        "sweeps/LIDAR_TOP/b.pcd.bin".into(),
        0,
        0,
    );
    add(
        "L",
        "s1",
        t[2],
        true,
        "samples/LIDAR_TOP/c.pcd.bin".into(),
        0,
        0,
    );
    add(
        "C",
        "s0",
        t[0] - 20_000,
        true,
        "samples/CAM_FRONT/a.jpg".into(),
        64,
        48,
    );
    add(
        "R",
        "s0",
        t[0] + 10_000,
        true,
        "samples/RADAR_FRONT/a.pcd".into(),
        0,
        0,
    );
    write_table(root, "ego_pose", Value::Array(poses));
    write_table(root, "sample_data", Value::Array(data));
    write_table(
        root,
        "category",
        json!([
        {"token": "kc", "name": "vehicle.car"}, {"token": "kp", "name": "human.pedestrian.adult"},
        {"token": "kb", "name": "vehicle.bicycle"}]),
    );
    write_table(
        root,
        "attribute",
        json!([{"token": "rider", "name": "cycle.with_rider"},
        {"token": "norider", "name": "cycle.without_rider"}]),
    );
    write_table(
        root,
        "instance",
        json!([
        {"token": "i_car", "category_token": "kc"}, {"token": "i_ped", "category_token": "kp"},
        {"token": "i_cyc", "category_token": "kb"}, {"token": "i_bike", "category_token": "kb"}]),
    );
    let ann = |tok: &str,
               s: &str,
               inst: &str,
               attrs: Value,
               xyz: [f64; 3],
               wlh: [f64; 3],
               yaw: f64,
               prev: &str,
               next: &str| {
        json!({
        "token": tok, "sample_token": s, "instance_token": inst, "attribute_tokens": attrs, "visibility_token": "4",
        "translation": xyz, "size": wlh, "rotation": yaw_quat(yaw), "prev": prev, "next": next,
        "num_lidar_pts": 10, "num_radar_pts": 1})
    };
    write_table(
        root,
        "sample_annotation",
        json!([
            ann(
                "a_car0",
                "s0",
                "i_car",
                json!([]),
                [20.0, 3.0, 0.8],
                [1.9, 4.5, 1.6],
                0.3,
                "",
                "a_car1"
            ),
            ann(
                "a_car1",
                "s1",
                "i_car",
                json!([]),
                [24.0, 3.0, 0.8],
                [1.9, 4.5, 1.6],
                0.3,
                "a_car0",
                ""
            ),
            ann(
                "a_ped",
                "s0",
                "i_ped",
                json!([]),
                [12.0, -4.0, 0.9],
                [0.6, 0.7, 1.8],
                0.0,
                "",
                ""
            ),
            ann(
                "a_cyc",
                "s1",
                "i_cyc",
                json!(["rider"]),
                [15.0, 5.0, 0.9],
                [0.6, 1.8, 1.7],
                1.0,
                "",
                ""
            ),
            ann(
                "a_bike",
                "s1",
                "i_bike",
                json!(["norider"]),
                [9.0, 6.0, 0.5],
                [0.5, 1.7, 1.0],
                0.0,
                "",
                ""
            )
        ]),
    );
    // Files: points 10 m ahead, left and right of the LiDAR (in its own frame: y ahead, x right).
    let lidar = write_lidar_bin(&[
        RawLidarPoint {
            xyz: [0.0, 10.0, 0.0],
            intensity: 255.0,
            ring: 5.0,
        },
        RawLidarPoint {
            xyz: [-10.0, 0.0, 0.0],
            intensity: 51.0,
            ring: 6.0,
        },
        RawLidarPoint {
            xyz: [10.0, 0.0, -1.0],
            intensity: 0.0,
            ring: 7.0,
        },
    ]);
    for f in [
        "samples/LIDAR_TOP/a.pcd.bin",
        "sweeps/LIDAR_TOP/b.pcd.bin",
        "samples/LIDAR_TOP/c.pcd.bin",
    ] {
        std::fs::create_dir_all(root.join(f).parent().unwrap()).unwrap();
        std::fs::write(root.join(f), &lidar).unwrap();
    }
    std::fs::create_dir_all(root.join("samples/CAM_FRONT")).unwrap();
    std::fs::write(root.join("samples/CAM_FRONT/a.jpg"), jpeg()).unwrap();
    std::fs::create_dir_all(root.join("samples/RADAR_FRONT")).unwrap();
    let radar = write_radar_pcd(&[
        RawRadarPoint {
            xyz: [10.0, 0.0, 0.0],
            rcs: 6.5,
            vxy: [-5.0, 2.0],
        },
        RawRadarPoint {
            xyz: [3.0, 4.0, 0.0],
            rcs: -1.0,
            vxy: [3.0, 4.0],
        },
    ]);
    std::fs::write(root.join("samples/RADAR_FRONT/a.pcd"), radar).unwrap();
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn a_scene_becomes_a_log_with_every_sensor_pose_and_label() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("nuscenes");
    dataroot(&root);
    let tables = Tables::load(&root, VERSION).unwrap();
    let out = dir.path().join("logs");
    let s = import_scenes(
        &tables,
        VERSION,
        &[],
        &out,
        &ImportOptions::default(),
        &|_, _| {},
    )
    .unwrap();
    assert_eq!(s.len(), 1);
    let s = &s[0];
    assert_eq!(s.labels, [2, 1, 1], "Car, Cyc, Ped kept");
    assert_eq!(s.left_out.get("vehicle.bicycle"), Some(&1));
    let r = LogReader::open(&s.path).unwrap();
    assert!(r.damage().is_empty());
    assert_eq!(
        r.metadata_named("stalefusion.segment").unwrap()["arrival_times"],
        "none"
    );
    assert!(!r.has_arrival_times());
    assert_eq!(r.primary_lidar(), Some("top"));

    // LiDAR: the extrinsic turned into the log's x-forward frame, the points with it.
    let e = r.extrinsic("lidar_top").unwrap();
    assert!(e.rotation.angle() < 1e-9, "{e}");
    assert!((e.translation.vector - nalgebra::Vector3::new(0.9, 0.0, 1.8)).norm() < 1e-12);
    let sweeps = r.lidar_sweeps("top");
    assert_eq!(sweeps.len(), 3);
    let sweep = r.lidar_sweep(&sweeps[1]).unwrap();
    assert_eq!(sweep.t_l, (T0 + 250_000) * 1000);
    let p = &sweep.points;
    for (q, want) in p
        .iter()
        .zip([[10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, -10.0, -1.0]])
    {
        for k in 0..3 {
            assert!(
                close(f64::from(q.xyz[k]), want[k], 1e-5),
                "{:?} vs {want:?}",
                q.xyz
            );
        }
    }
    // Clockwise, the seam behind: ahead is half a rotation before the end, left three
    // quarters, right one quarter.
    for (q, frac) in p.iter().zip([0.5, 0.75, 0.25]) {
        assert!(close(f64::from(q.t), -frac * 0.05, 1e-6), "t {}", q.t);
    }
    assert!(
        close(f64::from(p[0].intensity), 1.0, 1e-6) && close(f64::from(p[1].intensity), 0.2, 1e-6)
    );
    assert_eq!(p.iter().map(|q| q.ring).collect::<Vec<_>>(), vec![5, 6, 7]);

    // Camera: bytes as they were, intrinsics, capture time.
    let frames = r.camera_frames("front");
    assert_eq!(frames.len(), 1);
    let f = r.camera_frame(&frames[0]).unwrap();
    assert_eq!(
        f.jpeg,
        std::fs::read(root.join("samples/CAM_FRONT/a.jpg")).unwrap()
    );
    assert_eq!(f.t_c, (T0 - 20_000) * 1000);
    let m = r.camera_info("front").unwrap().unwrap().model;
    assert_eq!(
        (m.width, m.height, m.fx, m.cx, m.cy, m.row_time_s),
        (64, 48, 50.0, 32.0, 24.0, 0.0)
    );

    // Radar: Doppler is the radial part of the raw velocity, positive away.
    let scan = r.radar_scan(&r.radar_scans("front")[0]).unwrap();
    assert!(close(f64::from(scan.points[0].doppler), -5.0, 1e-6));
    assert!(close(f64::from(scan.points[1].doppler), 5.0, 1e-6));
    assert_eq!(
        (scan.points[0].rcs, scan.points[0].doppler_interval),
        (6.5, 0.0)
    );

    // Poses: the ego at 8 m/s along x.
    let pose = r.ego_track().at((T0 + 250_000) * 1000).unwrap();
    assert!(close(pose.translation.vector.x, 2.0, 1e-9));

    // Labels at the keyframes: length and width swapped into the log's order, the yaw, the
    // car's velocity from its two annotations (4 m in 0.5 s).
    let sets: Vec<_> = r.labels().iter().map(|e| r.label_set(e).unwrap()).collect();
    assert_eq!(sets.len(), 2);
    assert_eq!(sets[0].t, T0 * 1000);
    let car = sets[0]
        .objects
        .iter()
        .find(|o| o.class == Class::Car)
        .unwrap();
    assert!(close(car.box3.size.x, 4.5, 1e-9) && close(car.box3.size.y, 1.9, 1e-9));
    assert!(close(car.box3.rotation.euler_angles().2, 0.3, 1e-9));
    assert!(close(car.box3.velocity.x, 8.0, 1e-9) && close(car.box3.velocity.y, 0.0, 1e-9));
    let car1 = sets[1]
        .objects
        .iter()
        .find(|o| o.class == Class::Car)
        .unwrap();
    assert_eq!(car.track_id, car1.track_id);
    assert!(sets[1].objects.iter().any(|o| o.class == Class::Cyc));
    assert_eq!(
        sets[1].objects.len(),
        2,
        "the bicycle without rider is left out"
    );

    // A second run keeps the log.
    let again = import_scene(
        &tables,
        VERSION,
        "scene-0001",
        &out,
        &ImportOptions::default(),
    )
    .unwrap();
    assert!(again.skipped);
}

#[test]
fn bad_input_names_the_file_and_token() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("nuscenes");
    dataroot(&root);
    let err = Tables::load(&root, "v2.0").unwrap_err();
    assert!(matches!(err, ImportError::Version(_)), "{err}");

    // A truncated sweep: the file and the offset of the cut point.
    let f = root.join("sweeps/LIDAR_TOP/b.pcd.bin");
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..45]).unwrap();
    let tables = Tables::load(&root, VERSION).unwrap();
    let out = dir.path().join("logs");
    let err = import_scene(
        &tables,
        VERSION,
        "scene-0001",
        &out,
        &ImportOptions::default(),
    )
    .unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("b.pcd.bin") && msg.contains("at byte 40"),
        "{msg}"
    );
    assert!(
        !out.join("scene-0001.mcap").exists(),
        "nothing half-written"
    );
    let err = import_scene(
        &tables,
        VERSION,
        "scene-9999",
        &out,
        &ImportOptions::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("scene-9999"), "{err}");

    // A dangling token: the table and the token.
    write_table(
        &root,
        "instance",
        json!([{"token": "i_car", "category_token": "nope"}]),
    );
    std::fs::write(&f, &bytes).unwrap();
    let tables = Tables::load(&root, VERSION).unwrap();
    let msg = import_scene(
        &tables,
        VERSION,
        "scene-0001",
        &out,
        &ImportOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        msg.contains("instance.json") || msg.contains("category.json"),
        "{msg}"
    );

    // A missing table.
    std::fs::remove_file(root.join(VERSION).join("ego_pose.json")).unwrap();
    let msg = Tables::load(&root, VERSION).unwrap_err().to_string();
    assert!(msg.contains("ego_pose.json"), "{msg}");
}
