use super::testutil::*;
use super::*;
use crate::num::wrap_pi;
use crate::scene::{Material, Motion, ObjectKind};
use nalgebra::{Point3, Vector3};
use rand::RngExt;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use stalefusion_geom::Class;
use std::f64::consts::{PI, TAU};

#[test]
fn camera_pose_looks_along_body_x() {
    let m = Mount::at(1.0, 0.5, 1.6, 90.0);
    let p = m.camera_pose();
    // Optical axis (cv z) points along ego +y for a camera turned left by 90°.
    assert!((p.rotation * Vector3::z() - Vector3::y()).norm() < 1e-12);
    // cv y (down) is ego -z; cv x (right) is ego +x (forward) when looking left.
    assert!((p.rotation * Vector3::y() + Vector3::z()).norm() < 1e-12);
    assert!((p.rotation * Vector3::x() - Vector3::x()).norm() < 1e-12);
    assert_eq!(p.translation.vector, Vector3::new(1.0, 0.5, 1.6));
    // Positive pitch looks down.
    let down = Mount {
        pitch_deg: 10.0,
        ..Mount::default()
    }
    .pose()
    .rotation
        * Vector3::x();
    assert!(down.z < 0.0);
}

#[test]
fn default_rig_is_valid_and_shaped_like_the_paper() {
    let (lidars, cameras, radars) = default_rig();
    validate_rig(&lidars, &cameras, &radars).unwrap();
    assert_eq!((lidars.len(), cameras.len(), radars.len()), (1, 6, 5));
    let headings: Vec<f64> = cameras
        .iter()
        .map(|c| c.heading_ego().to_degrees())
        .collect();
    for (h, want) in headings
        .iter()
        .zip([0.0, 60.0, -60.0, 120.0, -120.0, 180.0])
    {
        assert!(
            wrap_pi((h - want).to_radians()).abs() < 1e-9,
            "{h} vs {want}"
        );
    }
    let intervals: std::collections::HashSet<u64> = radars
        .iter()
        .map(|r| r.doppler_interval_mps.to_bits())
        .collect();
    assert_eq!(
        intervals.len(),
        5,
        "every radar has its own Doppler interval"
    );
    // Scans per second of the default radars: ~70.
    let rate: f64 = radars.iter().map(|r| r.rate_hz).sum();
    assert!((60.0..80.0).contains(&rate));
}

#[test]
fn configs_round_trip_through_toml_and_reject_unknown_keys() {
    let (lidars, cameras, radars) = default_rig();
    let l: LidarConfig = toml::from_str(&toml::to_string(&lidars[0]).unwrap()).unwrap();
    assert_eq!(l, lidars[0]);
    let c: CameraConfig = toml::from_str(&toml::to_string(&cameras[3]).unwrap()).unwrap();
    assert_eq!(c, cameras[3]);
    let r: RadarConfig = toml::from_str(&toml::to_string(&radars[2]).unwrap()).unwrap();
    assert_eq!(r, radars[2]);
    let partial: LidarConfig =
        toml::from_str("name = \"roof\"\nbeams = 16\n[mount]\nz = 2.0\n").unwrap();
    assert_eq!((partial.beams, partial.mount.z), (16, 2.0));
    assert_eq!(partial.rate_hz, LidarConfig::default().rate_hz);
    assert_eq!(partial.mount.x, Mount::default().x);
    let err = toml::from_str::<LidarConfig>("beems = 16\n").unwrap_err();
    assert!(err.to_string().contains("beems"));
    let err = toml::from_str::<CameraConfig>("[mount]\nyaw = 3.0\n").unwrap_err();
    assert!(err.to_string().contains("yaw"));
}

#[test]
fn invalid_configs_are_errors_not_panics() {
    let (lidars, cameras, radars) = default_rig();
    let check = |l: &[LidarConfig], c: &[CameraConfig], r: &[RadarConfig]| validate_rig(l, c, r);
    let mut l = lidars.clone();
    l[0].beams = 0;
    assert!(matches!(
        check(&l, &cameras, &radars),
        Err(SensorConfigError::Invalid { field: "beams", .. })
    ));
    let mut c = cameras.clone();
    c[1].width = 0;
    assert!(matches!(
        check(&lidars, &c, &radars),
        Err(SensorConfigError::Invalid { field: "width", .. })
    ));
    let mut r = radars.clone();
    r[2].doppler_interval_mps = -1.0;
    let err = check(&lidars, &cameras, &r).unwrap_err();
    assert!(err.to_string().contains("doppler_interval_mps"), "{err}");
    let mut c = cameras.clone();
    c[2].name = c[0].name.clone();
    assert!(matches!(
        check(&lidars, &c, &radars),
        Err(SensorConfigError::DuplicateName { .. })
    ));
    let mut l = lidars.clone();
    l[0].mount.z = f64::NAN;
    assert!(check(&l, &cameras, &radars).is_err());
    let mut l = lidars.clone();
    l[0].name = "top lidar".into();
    assert!(check(&l, &cameras, &radars).is_err());

    // The models themselves never panic on bad input: they produce empty output.
    let w = world(vec![], still());
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let bad = LidarConfig {
        beams: 0,
        rate_hz: 0.0,
        azimuth_steps: 0,
        ..LidarConfig::default()
    };
    assert!(
        simulate_sweep(&w, &bad, &bad.mount.pose(), 0, &mut rng)
            .points
            .is_empty()
    );
    let bad = RadarConfig {
        max_points: 0,
        clutter_rate: f64::NAN,
        ..RadarConfig::default()
    };
    assert!(
        simulate_scan(&w, &bad, &bad.mount.pose(), 0, &mut rng)
            .points
            .is_empty()
    );
    let bad = RadarConfig {
        hfov_deg: f64::NAN,
        vfov_deg: f64::INFINITY,
        snr_offset_db: f64::NAN,
        ..RadarConfig::default()
    };
    simulate_scan(&w, &bad, &bad.mount.pose(), 0, &mut rng);
    let bad = CameraConfig {
        width: 0,
        height: 0,
        hfov_deg: -3.0,
        jpeg_quality: 0,
        ..CameraConfig::default()
    };
    let f = render_frame(&w, &bad, &bad.mount.camera_pose(), 0, &mut rng);
    assert!(f.rgb.width() >= 1 && !f.frame.jpeg.is_empty());
}

#[test]
fn snapshot_raycast_matches_world_raycast() {
    let mut objects = vec![
        static_box(10.0, 2.0, 0.3, Vector3::new(4.0, 2.0, 1.5), Material::Metal),
        pole(6.0, -3.0, 0.2, 5.0),
        box_object(
            Vector3::new(4.5, 1.8, 1.5),
            Motion::Moving(linear(20.0, -10.0, -3.0, 8.0, 1.9)),
            Material::Metal,
            ObjectKind::Agent(Class::Car),
        ),
    ];
    objects[1].parts.push(crate::scene::Part {
        shape: crate::scene::Shape::Sphere { radius: 1.0 },
        offset: stalefusion_geom::planar_pose(0.0, 0.0, 5.5, 0.0),
        material: Material::Foliage,
        color: [30, 120, 30],
    });
    let w = world(objects, linear(0.0, 0.0, 5.0, 0.0, 0.0));
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let all: Vec<usize> = (0..w.objects.len()).collect();
    let mut snap = Snapshot::default();
    let mut hits = 0;
    for k in 0..2000 {
        let t = 100_000_000 + k * 500_000;
        snap.fill(&w, &all, t);
        let o = Point3::new(
            rng.random_range(-2.0..2.0),
            rng.random_range(-2.0..2.0),
            1.8,
        );
        let d = Vector3::new(
            rng.random_range(0.3..1.0),
            rng.random_range(-0.5..0.5),
            rng.random_range(-0.2..0.15),
        )
        .normalize();
        let a = w.raycast(&o, &d, t, 80.0, None);
        let b = snap.raycast(&w, &o, &d, 80.0);
        assert_eq!(a, b, "ray {k}");
        hits += a.is_some_and(|h| h.object.is_some()) as usize;
    }
    assert!(hits > 50, "the rays should hit objects often ({hits})");
}

#[test]
fn sector_index_never_drops_a_hit() {
    // Moving objects around a moving, turning ego: every hit over a sweep comes from an
    // object binned in the ray's sector.
    let objects: Vec<_> = (0..24)
        .map(|i| {
            let a = i as f64 * TAU / 24.0;
            box_object(
                Vector3::new(4.0, 2.0, 1.5),
                Motion::Moving(linear(
                    12.0 * a.cos(),
                    12.0 * a.sin(),
                    -10.0 * a.sin(),
                    10.0 * a.cos(),
                    a,
                )),
                Material::Metal,
                ObjectKind::Agent(Class::Car),
            )
        })
        .collect();
    let w = world(objects, linear_turning(0.0, 0.0, 8.0, 0.0, 0.0, 0.8));
    let mount = Mount::default().pose();
    let (t0, t1) = (1_000_000_000u64, 1_100_000_000u64);
    let t_mid = (t0 + t1) / 2;
    let mid = w.ego_pose(t_mid) * mount;
    let speed = sensor_velocity(&w, &mount, t_mid).norm();
    let index = SectorIndex::build(&w, &mid, t_mid, 0.05, speed, 0.8 * 0.05, 100.0, 64);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for k in 0..5000u64 {
        let t = t0 + k * 20_000;
        let sensor = w.ego_pose(t) * mount;
        let az: f64 = rng.random_range(-PI..PI);
        let el: f64 = rng.random_range(-0.3..0.1);
        let d_s = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
        let d = sensor.rotation * d_s;
        let o = Point3::from(sensor.translation.vector);
        if let Some(i) = w.raycast(&o, &d, t, 100.0, None).and_then(|h| h.object) {
            assert!(
                index.buckets[index.sector_of(az)].contains(&i),
                "ray {k} hit {i}"
            );
        }
    }
}

#[test]
fn helpers_behave() {
    assert_eq!(offset_time(1_000, -2e-6), 0);
    assert_eq!(offset_time(1_000_000, 1e-3), 2_000_000);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let n: usize = (0..2000).map(|_| poisson(&mut rng, 3.0, 100)).sum();
    assert!((5400..6600).contains(&n), "{n}");
    assert_eq!(poisson(&mut rng, 0.0, 10), 0);
    assert!(poisson(&mut rng, 1e6, 50) <= 50);
}
