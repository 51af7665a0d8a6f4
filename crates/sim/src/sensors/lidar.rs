//! The spinning LiDAR: one revolution per sweep, each azimuth column fired at its own instant
//! against the scene as it is at that instant (paper §2.1: `T_L` is the last point's time and
//! every point keeps its own `T_i`).

use super::{
    Check, Mount, SectorIndex, SensorConfigError, Snapshot, chance, gauss, offset_time,
    sensor_velocity,
};
use crate::num::wrap_pi;
use crate::scene::World;
use nalgebra::{Point3, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};
use stalefusion_geom::{Nanos, Pose};
use stalefusion_logs::types::{LidarPoint, LidarSweep};
use std::f64::consts::TAU;

/// One spinning LiDAR.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LidarConfig {
    /// Name (topic `/lidar_<name>`).
    pub name: String,
    /// Placement on the ego.
    pub mount: Mount,
    /// Number of beams (lasers), spread evenly over the vertical field of view; ring 0 is the
    /// lowest.
    pub beams: u32,
    /// Elevation of the lowest beam, degrees.
    pub fov_min_deg: f64,
    /// Elevation of the highest beam, degrees.
    pub fov_max_deg: f64,
    /// Firing columns per revolution (horizontal resolution 360° / steps).
    pub azimuth_steps: u32,
    /// Revolutions per second (sweeps per second).
    pub rate_hz: f64,
    /// Azimuth of the sweep's last column in the sensor frame, degrees (0 = forward,
    /// 90 = left, 180 = backwards). The spin is counter-clockwise seen from above.
    pub sweep_end_azimuth_deg: f64,
    /// Farthest return, metres.
    pub max_range_m: f64,
    /// Nearest return (closer hits are dropped, as the sensor's blind zone), metres.
    pub min_range_m: f64,
    /// Standard deviation of the range noise, metres.
    pub range_noise_m: f64,
    /// Probability that a return is lost.
    pub dropout: f64,
    /// Standard deviation of the additive intensity noise (intensity is 0..1).
    pub intensity_noise: f64,
}

impl Default for LidarConfig {
    fn default() -> Self {
        Self {
            name: "top".to_string(),
            mount: Mount::default(),
            beams: 32,
            fov_min_deg: -25.0,
            fov_max_deg: 15.0,
            azimuth_steps: 1024,
            rate_hz: 10.0,
            sweep_end_azimuth_deg: 180.0,
            max_range_m: 100.0,
            min_range_m: 0.5,
            range_noise_m: 0.02,
            dropout: 0.02,
            intensity_noise: 0.02,
        }
    }
}

impl LidarConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), SensorConfigError> {
        let c = Check(&self.name);
        c.name()?;
        self.mount.validate(&self.name)?;
        c.count("beams", self.beams, 1, 1024)?;
        c.count("azimuth_steps", self.azimuth_steps, 1, 65_536)?;
        c.range("fov_min_deg", self.fov_min_deg, -90.0, 90.0)?;
        c.range("fov_max_deg", self.fov_max_deg, self.fov_min_deg, 90.0)?;
        c.range("rate_hz", self.rate_hz, 0.1, 1000.0)?;
        c.range(
            "sweep_end_azimuth_deg",
            self.sweep_end_azimuth_deg,
            -360.0,
            360.0,
        )?;
        c.positive("max_range_m", self.max_range_m)?;
        c.range("min_range_m", self.min_range_m, 0.0, self.max_range_m)?;
        c.non_negative("range_noise_m", self.range_noise_m)?;
        c.range("dropout", self.dropout, 0.0, 1.0)?;
        c.non_negative("intensity_noise", self.intensity_noise)
    }

    /// Sweep period, nanoseconds.
    pub fn period_ns(&self) -> Nanos {
        if self.rate_hz > 0.0 && self.rate_hz.is_finite() {
            (1e9 / self.rate_hz).round() as Nanos
        } else {
            0
        }
    }

    /// Azimuth of the sweep end in the ego frame, radians in `[-pi, pi)`: θ_L of the camera
    /// phase lock `T_C = T_L - (θ_L - θ_C) / (2 pi rate)`. Equals the sensor-frame azimuth plus
    /// the mount yaw for a level mount.
    pub fn sweep_end_azimuth_ego(&self) -> f64 {
        let a = self.sweep_end_azimuth_deg.to_radians();
        let d = self.mount.pose().rotation * Vector3::new(a.cos(), a.sin(), 0.0);
        wrap_pi(d.y.atan2(d.x))
    }

    /// Elevation of each beam, radians, ring 0 first (lowest).
    pub fn beam_elevations(&self) -> Vec<f64> {
        let (lo, hi) = (self.fov_min_deg.to_radians(), self.fov_max_deg.to_radians());
        match self.beams {
            0 => vec![],
            1 => vec![(lo + hi) / 2.0],
            n => (0..n)
                .map(|b| lo + (hi - lo) * b as f64 / (n - 1) as f64)
                .collect(),
        }
    }
}

/// Sectors of the azimuth culling grid (each object is tested only by the columns of the
/// sectors its bounding sphere overlaps).
const SECTORS: usize = 128;

/// One sweep ending at `t_l` (the last column fires exactly at `t_l`).
///
/// Column `k` of `N` fires at `T_k = t_l - (N-1-k)/N / rate` with azimuth
/// `φ_k = φ_end - 2π (t_l - T_k) rate`; all beams of a column share `T_k`. Each ray leaves the
/// LiDAR origin with the ego pose at `T_k` and meets the scene at `T_k`, so a point is where
/// the surface was at its own capture instant, in the sensor frame of that instant. Points are
/// in firing order (time order); `t = T_k - t_l` seconds.
pub fn simulate_sweep(
    world: &World,
    cfg: &LidarConfig,
    ego_from_lidar: &Pose,
    t_l: Nanos,
    rng: &mut impl Rng,
) -> LidarSweep {
    simulate_sweep_with_truth(world, cfg, ego_from_lidar, t_l, rng).0
}

/// [`simulate_sweep`], plus for every point the index of the object it hit (`-1` for the
/// ground), the ground truth of tests and point-wise labels.
pub fn simulate_sweep_with_truth(
    world: &World,
    cfg: &LidarConfig,
    ego_from_lidar: &Pose,
    t_l: Nanos,
    rng: &mut impl Rng,
) -> (LidarSweep, Vec<i32>) {
    let mut sweep = LidarSweep {
        name: cfg.name.clone(),
        t_l,
        points: Vec::new(),
    };
    let mut truth = Vec::new();
    let period = cfg.period_ns();
    let n = cfg.azimuth_steps as u64;
    let elevations = cfg.beam_elevations();
    if period == 0
        || n == 0
        || elevations.is_empty()
        || cfg.max_range_m.is_nan()
        || cfg.max_range_m <= 0.0
    {
        return (sweep, truth);
    }
    let beams: Vec<(f64, f64)> = elevations.iter().map(|e| (e.cos(), e.sin())).collect();
    let max_range = cfg.max_range_m;
    let min_range = cfg.min_range_m.max(0.0);
    let phi_end = cfg.sweep_end_azimuth_deg.to_radians();

    // Cull once per sweep, around the pose at mid-sweep.
    let half_span = period as f64 * 0.5e-9;
    let t_mid = offset_time(t_l, -half_span);
    let world_from_sensor_mid = world.ego_pose(t_mid) * ego_from_lidar;
    let speed = sensor_velocity(world, ego_from_lidar, t_mid).norm();
    let yaw_slack = world.ego.yaw_rate_at(t_mid).abs() * half_span * 1.5 + 1e-3;
    let index = SectorIndex::build(
        world,
        &world_from_sensor_mid,
        t_mid,
        half_span,
        speed,
        yaw_slack,
        max_range,
        SECTORS,
    );

    sweep.points.reserve(beams.len() * n as usize);
    truth.reserve(beams.len() * n as usize);
    let mut snap = Snapshot::default();
    for k in 0..n {
        // Integer arithmetic keeps the last column at exactly t_l.
        let back_ns = ((n - 1 - k) as u128 * period as u128 / n as u128) as u64;
        let t_k = t_l.saturating_sub(back_ns);
        let back_s = (t_l - t_k) as f64 * 1e-9;
        let phi = phi_end - TAU * back_s * cfg.rate_hz;
        let (sin_p, cos_p) = phi.sin_cos();
        let world_from_sensor = world.ego_pose(t_k) * ego_from_lidar;
        let origin = Point3::from(world_from_sensor.translation.vector);
        let rot = world_from_sensor.rotation.to_rotation_matrix();
        snap.fill(world, &index.buckets[index.sector_of(phi)], t_k);
        let t_rel = -(back_s as f32);
        for (ring, &(cos_e, sin_e)) in beams.iter().enumerate() {
            let d_sensor = Vector3::new(cos_e * cos_p, cos_e * sin_p, sin_e);
            let dir = rot * d_sensor;
            let Some(hit) = snap.raycast(world, &origin, &dir, max_range) else {
                continue;
            };
            if chance(rng, cfg.dropout) {
                continue;
            }
            let range = hit.distance + gauss(rng, cfg.range_noise_m);
            // Diffuse return: reflectivity falls with the cosine of the incidence angle.
            let cos_inc = hit.normal.dot(&dir).abs();
            let intensity = hit.material.lidar_reflectivity() as f64 * cos_inc
                + gauss(rng, cfg.intensity_noise);
            if range < min_range || range > max_range {
                continue;
            }
            let p = d_sensor * range;
            sweep.points.push(LidarPoint {
                xyz: [p.x as f32, p.y as f32, p.z as f32],
                intensity: intensity.clamp(0.0, 1.0) as f32,
                t: t_rel,
                ring: ring as u16,
            });
            truth.push(hit.object.map_or(-1, |i| i as i32));
        }
    }
    (sweep, truth)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Material, Motion, ObjectKind};
    use crate::sensors::testutil::*;
    use nalgebra::UnitQuaternion;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use stalefusion_geom::Class;

    fn quiet() -> LidarConfig {
        LidarConfig {
            range_noise_m: 0.0,
            dropout: 0.0,
            intensity_noise: 0.0,
            ..LidarConfig::default()
        }
    }

    /// Independent slab intersection of a world ray with an upright box (centre `c`, yaw,
    /// full `size`): the distance to the nearest face.
    fn ray_box(
        o: &Point3<f64>,
        d: &Vector3<f64>,
        c: &Point3<f64>,
        yaw: f64,
        size: &Vector3<f64>,
    ) -> Option<f64> {
        let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -yaw);
        let (lo, ld) = (r * (o - c), r * d);
        let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
        for a in 0..3 {
            let h = size[a] / 2.0;
            let (p, q) = ((-h - lo[a]) / ld[a], (h - lo[a]) / ld[a]);
            t0 = t0.max(p.min(q));
            t1 = t1.min(p.max(q));
        }
        (t0 <= t1 && t0 > 0.0).then_some(t0)
    }

    #[test]
    fn moving_box_points_are_hits_at_their_own_capture_time() {
        // A car 12 m ahead driving diagonally towards the (also moving) ego at ~13 m/s.
        let size = Vector3::new(4.5, 1.8, 1.5);
        let (x0, y0, vx, vy): (f64, f64, f64, f64) = (14.0, 4.0, -8.0, -10.0);
        let yaw = vy.atan2(vx);
        let car = box_object(
            size,
            Motion::Moving(linear(x0, y0, vx, vy, yaw)),
            Material::Metal,
            ObjectKind::Agent(Class::Car),
        );
        let ego = linear(0.0, 0.0, 6.0, 0.0, 0.0);
        let w = world(vec![car], ego.clone());
        let cfg = quiet();
        let mount = cfg.mount.pose();
        let t_l: Nanos = 1_000_000_000;
        let (sweep, truth) =
            simulate_sweep_with_truth(&w, &cfg, &mount, t_l, &mut ChaCha8Rng::seed_from_u64(1));
        assert_eq!(sweep.t_l, t_l);

        let (mut on_car, mut far_from_tl) = (0, 0);
        for (p, &obj) in sweep.points.iter().zip(&truth) {
            if obj != 0 {
                continue;
            }
            on_car += 1;
            let t_i = offset_time(t_l, p.t as f64);
            // The ray, rebuilt from the point and the ego trajectory at T_i.
            let sensor = planar_pose(6.0 * secs(t_i), 0.0, 0.0, 0.0) * mount;
            let local = Vector3::new(p.xyz[0] as f64, p.xyz[1] as f64, p.xyz[2] as f64);
            let dir = sensor.rotation * local.normalize();
            let o = Point3::from(sensor.translation.vector);
            // The car from its known constant-velocity trajectory at T_i.
            let ts = secs(t_i);
            let c = Point3::new(x0 + vx * ts, y0 + vy * ts, size.z / 2.0);
            let want = ray_box(&o, &dir, &c, yaw, &size).expect("the ray must hit the car at T_i");
            assert!(
                (local.norm() - want).abs() < 1e-4,
                "range {} vs analytic {want}",
                local.norm()
            );
            // The same ray against the car as it was at T_L lands somewhere else.
            let tl = secs(t_l);
            let c_l = Point3::new(x0 + vx * tl, y0 + vy * tl, size.z / 2.0);
            if ray_box(&o, &dir, &c_l, yaw, &size).is_none_or(|d| (d - want).abs() > 0.1) {
                far_from_tl += 1;
            }
        }
        assert!(on_car > 100, "too few points on the car: {on_car}");
        assert!(
            far_from_tl * 2 > on_car,
            "capture time should matter: {far_from_tl}/{on_car}"
        );
    }

    use stalefusion_geom::{planar_pose, secs};

    #[test]
    fn times_span_one_sweep_and_end_at_t_l() {
        let w = world(vec![], linear(0.0, 0.0, 10.0, 0.0, 0.0));
        let cfg = LidarConfig::default();
        let t_l: Nanos = 2_345_678_901;
        let sweep = simulate_sweep(
            &w,
            &cfg,
            &cfg.mount.pose(),
            t_l,
            &mut ChaCha8Rng::seed_from_u64(2),
        );
        let min = sweep
            .points
            .iter()
            .map(|p| p.t)
            .fold(f32::INFINITY, f32::min);
        let max = sweep
            .points
            .iter()
            .map(|p| p.t)
            .fold(f32::NEG_INFINITY, f32::max);
        let period = 1.0 / cfg.rate_hz as f32;
        let step = period / cfg.azimuth_steps as f32;
        assert!(
            (min + period - step).abs() < 1e-6,
            "first column at -(N-1)/N period: {min}"
        );
        assert_eq!(max, 0.0);
        assert_eq!(
            sweep.points.last().unwrap().t,
            0.0,
            "the last point is captured at T_L"
        );
        assert!(
            sweep.points.windows(2).all(|w| w[0].t <= w[1].t),
            "points in firing order"
        );
        // The last column points at the configured sweep end (backwards): negative x.
        let last = sweep.points.last().unwrap();
        assert!(last.xyz[0] < 0.0 && (last.xyz[1] / last.xyz[0]).abs() < 0.01);
        // Azimuth follows time: a point at t has azimuth φ_end - 2π |t| rate.
        for p in sweep.points.iter().step_by(97) {
            let az = (p.xyz[1] as f64).atan2(p.xyz[0] as f64);
            let want = std::f64::consts::PI + TAU * p.t as f64 * cfg.rate_hz;
            assert!(wrap_pi(az - want).abs() < 1e-4, "az {az} want {want}");
        }
    }

    #[test]
    fn retroreflector_is_brighter_than_asphalt() {
        // The flat test ground has a retro-reflective strip at x in [20, 22] m.
        let w = world(vec![], still());
        let cfg = LidarConfig {
            intensity_noise: 0.0,
            ..LidarConfig::default()
        };
        let mount = cfg.mount.pose();
        let sweep = simulate_sweep(
            &w,
            &cfg,
            &mount,
            500_000_000,
            &mut ChaCha8Rng::seed_from_u64(3),
        );
        let (mut retro, mut asphalt) = (vec![], vec![]);
        for p in &sweep.points {
            let q = mount * Point3::new(p.xyz[0] as f64, p.xyz[1] as f64, p.xyz[2] as f64);
            if (20.1..21.9).contains(&q.x) {
                retro.push(p.intensity);
            } else if (14.0..18.0).contains(&q.x) {
                asphalt.push(p.intensity);
            }
        }
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        assert!(!retro.is_empty() && !asphalt.is_empty());
        assert!(
            mean(&retro) > 5.0 * mean(&asphalt),
            "{} vs {}",
            mean(&retro),
            mean(&asphalt)
        );
    }

    #[test]
    fn noise_and_dropouts_behave() {
        let w = world(
            vec![static_box(
                15.0,
                0.0,
                0.0,
                Vector3::new(2.0, 30.0, 6.0),
                Material::Brick,
            )],
            still(),
        );
        let cfg = LidarConfig {
            range_noise_m: 0.05,
            dropout: 0.2,
            ..LidarConfig::default()
        };
        let clean = simulate_sweep(
            &w,
            &quiet(),
            &cfg.mount.pose(),
            500_000_000,
            &mut ChaCha8Rng::seed_from_u64(4),
        );
        let noisy = simulate_sweep(
            &w,
            &cfg,
            &cfg.mount.pose(),
            500_000_000,
            &mut ChaCha8Rng::seed_from_u64(4),
        );
        let ratio = noisy.points.len() as f64 / clean.points.len() as f64;
        assert!((0.77..0.83).contains(&ratio), "dropout ratio {ratio}");
        // No point beyond max range, none without a surface (the sky half is empty).
        let r = |p: &LidarPoint| (p.xyz[0].powi(2) + p.xyz[1].powi(2) + p.xyz[2].powi(2)).sqrt();
        assert!(noisy.points.iter().all(|p| r(p) <= cfg.max_range_m as f32));
        assert!(clean.points.len() < (cfg.beams * cfg.azimuth_steps) as usize);
        // Range noise on the wall: spread of x for the front-facing wall points.
        let xs: Vec<f64> = noisy
            .points
            .iter()
            .filter(|p| p.xyz[0] > 10.0 && p.xyz[1].abs() < 0.3 && p.xyz[2] > 0.0)
            .map(|p| p.xyz[0] as f64 - (15.0 - 1.0 - cfg.mount.x))
            .collect();
        let sd = (xs.iter().map(|x| x * x).sum::<f64>() / xs.len() as f64).sqrt();
        assert!(
            (0.03..0.08).contains(&sd),
            "range noise sd {sd} over {}",
            xs.len()
        );
    }

    #[test]
    fn same_seed_same_sweep() {
        let w = world(
            vec![pole(8.0, 2.0, 0.3, 5.0)],
            linear(0.0, 0.0, 5.0, 1.0, 0.1),
        );
        let cfg = LidarConfig::default();
        let a = simulate_sweep(
            &w,
            &cfg,
            &cfg.mount.pose(),
            700_000_000,
            &mut ChaCha8Rng::seed_from_u64(11),
        );
        let b = simulate_sweep(
            &w,
            &cfg,
            &cfg.mount.pose(),
            700_000_000,
            &mut ChaCha8Rng::seed_from_u64(11),
        );
        let c = simulate_sweep(
            &w,
            &cfg,
            &cfg.mount.pose(),
            700_000_000,
            &mut ChaCha8Rng::seed_from_u64(12),
        );
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn sweep_end_azimuth_in_ego_frame() {
        let cfg = LidarConfig {
            mount: Mount::at(0.0, 0.0, 2.0, 30.0),
            sweep_end_azimuth_deg: 90.0,
            ..LidarConfig::default()
        };
        assert!((cfg.sweep_end_azimuth_ego() - 120f64.to_radians()).abs() < 1e-12);
        let cfg = LidarConfig::default();
        assert!((cfg.sweep_end_azimuth_ego().abs() - std::f64::consts::PI).abs() < 1e-12);
    }
}
