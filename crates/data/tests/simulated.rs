//! Sample assembly against the simulator's truth on a short simulated segment: static world
//! points seen by the LiDAR, compensated to `T_C`, land where the camera rendered them, and
//! labels at `T_C` equal the simulator's ground truth at `T_C`.
//!
//! The truth side uses the simulator's own continuous ego trajectory and world (regenerated
//! from the segment seed), not the log's 100 Hz poses.

use nalgebra::{Point3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use stalefusion_data::{Dataset, Loader, LoaderConfig, Mode, SampleConfig, SampleKey};
use stalefusion_geom::{CameraModel, Nanos, Pose, secs_between, to_nanos};
use stalefusion_logs::LogReader;
use stalefusion_sim::config::SimConfig;
use stalefusion_sim::scene::{Motion, World};
use stalefusion_sim::segment::{labels_at, segment_seed, simulate_segment};
use stalefusion_sim::sensors::render_frame;
use std::sync::Arc;

fn sim_config() -> SimConfig {
    let mut cfg = SimConfig {
        duration_s: 1.5,
        segments: 1,
        seed: 3,
        ..SimConfig::default()
    };
    // Two cameras and two radars keep the test fast; the geometry is the default rig's.
    cfg.rig
        .cameras
        .retain(|c| c.name == "front" || c.name == "front_left");
    cfg.rig.radars.truncate(2);
    cfg
}

/// The pixel where a rolling-shutter camera renders a static world point: row `v` shows the
/// scene at `T_C + v t_row - exposure / 2` (solved by fixed-point iteration).
fn rendered_pixel(
    world: &World,
    ego_from_cam: &Pose,
    model: &CameraModel,
    t_c: Nanos,
    x: &Point3<f64>,
) -> Option<(f64, f64)> {
    let at = |t: Nanos| (world.ego_pose(t) * ego_from_cam).inverse() * x;
    let (mut u, mut v) = model.project_unbounded(&at(t_c)).ok()?;
    for _ in 0..4 {
        let dt = v.clamp(0.0, model.height as f64) * model.row_time_s - model.exposure_s / 2.0;
        let t = (t_c as i128 + (dt * 1e9).round() as i128) as Nanos;
        (u, v) = model.project_unbounded(&at(t)).ok()?;
    }
    Some((u, v))
}

#[test]
fn simulated_segment_points_and_labels_match_the_simulator_truth() {
    let cfg = sim_config();
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("segment.mcap");
    simulate_segment(&cfg, 0, &path, &|_| {}).expect("simulate");
    let world = stalefusion_sim::world::generate(
        &cfg.world,
        segment_seed(cfg.seed, 0),
        0,
        cfg.duration_s + 3.0,
    )
    .expect("world");

    let ds = Dataset::open(&[&path], SampleConfig::default()).expect("dataset");
    let cams = ds.cameras(0);
    let reader = LogReader::open(&path).expect("log");
    let lidar_cfg = &cfg.rig.lidars[0];
    let ego_from_lidar = lidar_cfg.mount.pose();
    let (mut checked, mut worst_tc, mut worst_rendered) = (0usize, 0.0f64, 0.0f64);
    let (mut on_object, mut object_agrees) = (0usize, 0usize);
    let (mut cv_agents, mut all_agents) = (0usize, 0usize);
    for (ci, name) in cams.iter().enumerate() {
        let cam_cfg = cfg
            .rig
            .cameras
            .iter()
            .find(|c| c.name == *name)
            .expect("camera config");
        let model = cam_cfg.model();
        let ego_from_cam = cam_cfg.mount.camera_pose();
        for sweep in [6u32, 11] {
            let key = SampleKey {
                log: 0,
                sweep,
                camera: ci as u16,
            };
            let s = ds
                .sample(key, &mut ChaCha8Rng::seed_from_u64(0))
                .expect("sample");
            assert!(s.warnings.is_empty(), "{:?}", s.warnings);
            let t_c = s.meta.t_c;
            let t_l = s.meta.lidar_t_l.expect("sweep");
            // Phase lock (paper eq. 3) with the simulator's own geometry.
            let d = (lidar_cfg.sweep_end_azimuth_ego() - cam_cfg.heading_ego())
                .rem_euclid(std::f64::consts::TAU);
            let want = t_l - to_nanos(0.1 * d / std::f64::consts::TAU);
            assert!(t_c.abs_diff(want) <= 1, "T_C {t_c} vs {want}");

            // Our pixels, bucketed for nearest-neighbour lookups.
            let mut grid: std::collections::HashMap<(i64, i64), Vec<usize>> = Default::default();
            for (i, uv) in s.lidar.uv.iter().enumerate() {
                grid.entry((uv[0] as i64, uv[1] as i64))
                    .or_default()
                    .push(i);
            }
            let nearest = |u: f64, v: f64| -> Option<(usize, f64)> {
                let mut best: Option<(usize, f64)> = None;
                for du in -1..=1 {
                    for dv in -1..=1 {
                        let cell = (u as i64 + du, v as i64 + dv);
                        for &i in grid.get(&cell).map_or(&[][..], |v| v.as_slice()) {
                            let q = s.lidar.uv[i];
                            let d = (q[0] as f64 - u).hypot(q[1] as f64 - v);
                            if best.is_none_or(|b| d < b.1) {
                                best = Some((i, d));
                            }
                        }
                    }
                }
                best
            };
            let rendered = render_frame(
                &world,
                cam_cfg,
                &ego_from_cam,
                t_c,
                &mut ChaCha8Rng::seed_from_u64(0),
            );
            let cam_from_world = (world.ego_pose(t_c) * ego_from_cam).inverse();
            let e = reader
                .closest(&format!("/lidar_{}", lidar_cfg.name), t_l)
                .expect("entry");
            let raw = reader.lidar_sweep(&e).expect("sweep");
            for p in &raw.points {
                if !p.xyz.iter().all(|v| v.is_finite()) {
                    continue;
                }
                let t_i = (raw.t_l as i128 + (p.t as f64 * 1e9).round() as i128) as Nanos;
                let world_from_lidar = world.ego_pose(t_i) * ego_from_lidar;
                let x = world_from_lidar
                    * Point3::new(p.xyz[0] as f64, p.xyz[1] as f64, p.xyz[2] as f64);
                let Ok((u, v)) = model.project(&(cam_from_world * x)) else {
                    continue;
                };
                if u < 1.0
                    || v < 1.0
                    || u > model.width as f64 - 1.0
                    || v > model.height as f64 - 1.0
                {
                    continue;
                }
                // What the ray hit: only static surfaces land where the camera saw them.
                let origin = world_from_lidar * Point3::origin();
                let dir: Vector3<f64> = (x - origin).normalize();
                let Some(hit) = world.raycast(&origin, &dir, t_i, 200.0, None) else {
                    continue;
                };
                let object = hit.object;
                if object.is_some_and(|i| !matches!(world.objects[i].motion, Motion::Static(_))) {
                    continue;
                }
                let (_, d_tc) = nearest(u, v).expect("a compensated point near the true pixel");
                worst_tc = worst_tc.max(d_tc);
                let (ru, rv) =
                    rendered_pixel(&world, &ego_from_cam, &model, t_c, &x).expect("in front");
                worst_rendered = worst_rendered.max((ru - u).hypot(rv - v));
                checked += 1;
                if let Some(i) = object {
                    on_object += 1;
                    let px = (rv as usize).min(model.height as usize - 1) * model.width as usize
                        + (ru as usize).min(model.width as usize - 1);
                    object_agrees += usize::from(rendered.object_ids[px] == i as i32);
                }
            }

            // Labels at T_C against the simulator's truth at T_C.
            let truth = labels_at(&world, t_c, cfg.label_range_m);
            let label_t = s.meta.label_time.expect("labels");
            for t in &s.targets {
                // (An object at the edge of the label range may be out of it at T_C.)
                let Some(obj) = truth.objects.iter().find(|o| o.track_id == t.track_id) else {
                    continue;
                };
                let b = obj.box3.transformed(&cam_from_world);
                let err = (t.box3.center - b.center).norm();
                all_agents += 1;
                // How far from constant velocity the agent is between the label and T_C.
                let at_label = labels_at(&world, label_t, cfg.label_range_m);
                let v0 = at_label
                    .objects
                    .iter()
                    .find(|o| o.track_id == t.track_id)
                    .map(|o| o.box3.velocity)
                    .expect("labelled");
                let dv = (v0 - obj.box3.velocity).norm();
                let dt = secs_between(t_c, label_t).abs();
                assert!(
                    err <= 0.5 * dv * dt + 2e-3,
                    "track {}: {err} m off (dv {dv}, dt {dt})",
                    t.track_id
                );
                if dv < 1e-6 {
                    cv_agents += 1;
                    assert!((t.box3.velocity - b.velocity).norm() < 1e-6);
                    assert!((t.rotation_y - b.rotation_y()).abs() < 1e-6);
                }
            }
        }
    }
    eprintln!(
        "{checked} static LiDAR points: worst {worst_tc:.4} px from the truth at T_C, worst \
         {worst_rendered:.3} px from the rendered (rolling-shutter) pixel; {object_agrees} of \
         {on_object} on objects hit the same object in the rendered image; {cv_agents} of \
         {all_agents} boxes constant-velocity"
    );
    assert!(checked > 500, "{checked}");
    assert!(worst_tc < 0.02, "compensated pixels {worst_tc} px off");
    // Up to the rolling shutter: the rows are sampled up to exposure/2 + H t_row from T_C.
    assert!(
        worst_rendered < 2.0,
        "{worst_rendered} px from the rendered pixel"
    );
    if on_object > 20 {
        assert!(
            object_agrees as f64 >= 0.8 * on_object as f64,
            "{object_agrees} of {on_object}"
        );
    }
    assert!(
        all_agents > 0 && cv_agents > 0,
        "{cv_agents} of {all_agents}"
    );

    // Every mode assembles every sample of the segment without errors.
    for mode in [
        Mode::Synchronized,
        Mode::Stale {
            camera_s: 0.1,
            lidar_s: 0.1,
            radar_s: 0.1,
        },
        Mode::Augmented {
            p_s: 0.5,
            t_j: 0.1,
            radar_jitter: true,
        },
        Mode::OnVehicle { budget_s: 0.05 },
    ] {
        let ds = Arc::new(
            Dataset::open(
                &[&path],
                SampleConfig {
                    mode,
                    ..SampleConfig::default()
                },
            )
            .expect("dataset"),
        );
        let loader = Loader::new(
            ds,
            LoaderConfig {
                batch_size: 16,
                workers: 2,
                ..LoaderConfig::default()
            },
            0,
        )
        .expect("loader");
        let mut n = 0;
        for b in loader {
            assert!(b.failed.is_empty(), "{}: {:?}", mode.name(), b.failed);
            n += b.samples.len();
        }
        assert!(n >= 20, "{}: {n} samples", mode.name());
    }
}
