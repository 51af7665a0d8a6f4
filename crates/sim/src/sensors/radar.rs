//! The radar: sparse detections of object surfaces with RCS, SNR and ambiguous Doppler, plus
//! false alarms (clutter) and multipath ghosts.
//!
//! Model, per scan at `t_r` (all detections of a scan share its instant, `t = 0`: a scan is one
//! coherent processing interval):
//! - every object in range and field of view offers a few scattering centres: rays towards
//!   random points of its parts, kept where the first surface hit is that object (occlusion);
//! - RCS by kind and size (car ~10 dBsm, cyclist ~2, pedestrian ~-5, walls large), weakened
//!   at grazing incidence and fluctuating; `SNR = RCS + snr_offset - 40 log10(range)` plus
//!   noise (the radar equation with the sensor's constants folded into `snr_offset_db`); a
//!   detection needs `SNR >= snr_threshold_db`. The reported RCS is what the radar infers
//!   from its measured SNR and range;
//! - Doppler = line-of-sight component of (point velocity - sensor velocity), positive moving
//!   away, the sensor velocity including the ego yaw rate's lever arm; then wrapped into
//!   `[-I/2, I/2)` with `I = doppler_interval_mps`;
//! - range / azimuth / elevation noise;
//! - clutter: a Poisson number of weak detections at random places with the static world's
//!   Doppler; ghosts: a strong detection may echo at twice its range (double bounce, double
//!   Doppler) or mirrored under the road surface, a few dB weaker.

use super::{
    Check, Mount, SensorConfigError, Snapshot, chance, gauss, object_point_velocity, poisson,
    sensor_velocity,
};
use crate::num::wrap_pi;
use crate::scene::{Object, ObjectKind, Shape, World};
use nalgebra::{Point3, Vector3};
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};
use stalefusion_geom::{Class, Nanos, Pose};
use stalefusion_logs::types::{RadarPoint, RadarScan};

/// One radar.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RadarConfig {
    /// Name (topic `/radar_<name>`).
    pub name: String,
    /// Placement on the ego (boresight along body x).
    pub mount: Mount,
    /// Scans per second.
    pub rate_hz: f64,
    /// Time of the first scan after the segment start, seconds (radars fire at offsets so they
    /// do not interfere).
    pub firing_offset_s: f64,
    /// Horizontal field of view, degrees.
    pub hfov_deg: f64,
    /// Vertical field of view, degrees.
    pub vfov_deg: f64,
    /// Farthest detection, metres.
    pub max_range_m: f64,
    /// Nearest detection, metres.
    pub min_range_m: f64,
    /// Width of the unambiguous Doppler interval, m/s: measured radial velocities wrap into
    /// `[-interval/2, interval/2)`.
    pub doppler_interval_mps: f64,
    /// Standard deviation of the range noise, metres.
    pub range_sigma_m: f64,
    /// Standard deviation of the azimuth noise, degrees.
    pub azimuth_sigma_deg: f64,
    /// Standard deviation of the elevation noise, degrees.
    pub elevation_sigma_deg: f64,
    /// Standard deviation of the Doppler noise, m/s.
    pub doppler_sigma_mps: f64,
    /// Standard deviation of the RCS fluctuation of a scattering centre, dB.
    pub rcs_sigma_db: f64,
    /// SNR of a 0 dBsm target at 1 m, dB (the radar equation's constants: power, gains,
    /// wavelength, noise figure).
    pub snr_offset_db: f64,
    /// Standard deviation of the SNR noise, dB.
    pub snr_sigma_db: f64,
    /// Detection threshold, dB.
    pub snr_threshold_db: f64,
    /// Mean number of false alarms per scan.
    pub clutter_rate: f64,
    /// Probability that a strong detection (3 dB over the threshold) also produces a ghost.
    pub ghost_probability: f64,
    /// Most detections per scan (the strongest are kept).
    pub max_points: u32,
}

impl Default for RadarConfig {
    fn default() -> Self {
        Self {
            name: "front".to_string(),
            mount: Mount::at(3.7, 0.0, 0.5, 0.0),
            rate_hz: 20.0,
            firing_offset_s: 0.0,
            hfov_deg: 60.0,
            vfov_deg: 14.0,
            max_range_m: 200.0,
            min_range_m: 0.5,
            doppler_interval_mps: 40.0,
            range_sigma_m: 0.15,
            azimuth_sigma_deg: 0.3,
            elevation_sigma_deg: 1.0,
            doppler_sigma_mps: 0.1,
            rcs_sigma_db: 2.0,
            snr_offset_db: 90.0,
            snr_sigma_db: 1.5,
            snr_threshold_db: 10.0,
            clutter_rate: 3.0,
            ghost_probability: 0.05,
            max_points: 128,
        }
    }
}

impl RadarConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), SensorConfigError> {
        let c = Check(&self.name);
        c.name()?;
        self.mount.validate(&self.name)?;
        c.range("rate_hz", self.rate_hz, 0.1, 1000.0)?;
        c.range("firing_offset_s", self.firing_offset_s, 0.0, 10.0)?;
        c.range("hfov_deg", self.hfov_deg, 1.0, 360.0)?;
        c.range("vfov_deg", self.vfov_deg, 1.0, 180.0)?;
        c.positive("max_range_m", self.max_range_m)?;
        c.range("min_range_m", self.min_range_m, 0.0, self.max_range_m)?;
        c.positive("doppler_interval_mps", self.doppler_interval_mps)?;
        c.non_negative("range_sigma_m", self.range_sigma_m)?;
        c.non_negative("azimuth_sigma_deg", self.azimuth_sigma_deg)?;
        c.non_negative("elevation_sigma_deg", self.elevation_sigma_deg)?;
        c.non_negative("doppler_sigma_mps", self.doppler_sigma_mps)?;
        c.non_negative("rcs_sigma_db", self.rcs_sigma_db)?;
        c.range("snr_offset_db", self.snr_offset_db, -100.0, 300.0)?;
        c.non_negative("snr_sigma_db", self.snr_sigma_db)?;
        c.range("snr_threshold_db", self.snr_threshold_db, -50.0, 100.0)?;
        c.range("clutter_rate", self.clutter_rate, 0.0, 1000.0)?;
        c.range("ghost_probability", self.ghost_probability, 0.0, 1.0)?;
        c.count("max_points", self.max_points, 1, 100_000)
    }
}

/// What produced a radar detection (ground truth for tests and debugging).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RadarOrigin {
    /// A reflection off object `i` of [`World::objects`].
    Object(usize),
    /// A multipath ghost of a reflection off object `i`.
    Ghost(usize),
    /// A false alarm.
    Clutter,
}

/// The radar cross section of an object, dBsm, before aspect and fluctuation.
pub fn object_rcs_dbsm(obj: &Object) -> f64 {
    let s = obj.label_size;
    // Frontal area: the larger vertical face of the label box, or the bounding sphere's disc.
    let area = if s.x > 0.0 && s.y > 0.0 && s.z > 0.0 {
        s.x.max(s.y) * s.z
    } else {
        std::f64::consts::PI * obj.bound_radius.powi(2)
    };
    let db = |x: f64| 10.0 * x.max(1e-6).log10();
    let reflectivity = obj
        .parts
        .first()
        .map_or(0.3, |p| p.material.radar_reflectivity() as f64);
    match obj.kind {
        // A 4.5 x 1.5 m car side is ~10 dBsm; vans and trucks scale with their area.
        ObjectKind::Agent(Class::Car) => 10.0 + db(area / 6.75).clamp(-3.0, 10.0),
        ObjectKind::Agent(Class::Cyc) => 2.0,
        ObjectKind::Agent(Class::Ped) => -5.0,
        ObjectKind::Pole => 5.0,
        ObjectKind::Tree => 0.0,
        ObjectKind::Building => (db(area) + db(reflectivity) + 10.0).clamp(5.0, 35.0),
    }
}

/// Scattering centres an object offers per scan.
fn reflections(obj: &Object) -> usize {
    match obj.kind {
        ObjectKind::Agent(Class::Car) => 3,
        ObjectKind::Agent(Class::Cyc) => 2,
        ObjectKind::Agent(Class::Ped) | ObjectKind::Pole => 1,
        ObjectKind::Tree => 2,
        ObjectKind::Building => 6,
    }
}

/// `v` wrapped into `[-interval/2, interval/2)` (no wrap for a non-positive interval).
pub fn wrap_doppler(v: f64, interval: f64) -> f64 {
    if interval > 0.0 && interval.is_finite() {
        v - interval * ((v + interval / 2.0) / interval).floor()
    } else {
        v
    }
}

/// One scan at `t_r` (every detection is captured at `t_r`).
pub fn simulate_scan(
    world: &World,
    cfg: &RadarConfig,
    ego_from_radar: &Pose,
    t_r: Nanos,
    rng: &mut impl Rng,
) -> RadarScan {
    simulate_scan_with_truth(world, cfg, ego_from_radar, t_r, rng).0
}

/// A detection before the cap, in sensor-frame spherical coordinates.
struct Detection {
    range: f64,
    azimuth: f64,
    elevation: f64,
    snr: f64,
    doppler: f64,
    origin: RadarOrigin,
}

/// The geometry one scan shares: field of view, range gates and the sensor's pose and
/// velocity at the scan's instant `t_r`.
struct ScanGeometry {
    t_r: Nanos,
    min_range: f64,
    max_range: f64,
    /// Half fields of view, radians.
    half_h: f64,
    half_v: f64,
    world_from_sensor: Pose,
    sensor_from_world: Pose,
    /// The sensor's origin in the world.
    origin: Point3<f64>,
    /// The sensor's velocity in the world.
    v_sensor: Vector3<f64>,
    snr_offset_db: f64,
}

impl ScanGeometry {
    /// `None` when the config sees nothing (no points allowed, an empty or NaN range gate).
    fn new(world: &World, cfg: &RadarConfig, ego_from_radar: &Pose, t_r: Nanos) -> Option<Self> {
        let max_range = cfg.max_range_m;
        let min_range = cfg.min_range_m.max(0.0);
        if cfg.max_points == 0 || max_range.is_nan() || max_range <= min_range {
            return None;
        }
        // Half fields of view; a non-finite config value sees nothing rather than panicking.
        let half = |deg: f64, max: f64| {
            let h = deg.to_radians() / 2.0;
            if h.is_finite() {
                h.clamp(0.0, max)
            } else {
                0.0
            }
        };
        let world_from_sensor = world.ego_pose(t_r) * ego_from_radar;
        Some(Self {
            t_r,
            min_range,
            max_range,
            half_h: half(cfg.hfov_deg, std::f64::consts::PI),
            half_v: half(cfg.vfov_deg, std::f64::consts::FRAC_PI_2),
            sensor_from_world: world_from_sensor.inverse(),
            origin: Point3::from(world_from_sensor.translation.vector),
            world_from_sensor,
            v_sensor: sensor_velocity(world, ego_from_radar, t_r),
            snr_offset_db: cfg.snr_offset_db,
        })
    }

    fn in_fov(&self, range: f64, az: f64, el: f64) -> bool {
        (self.min_range..=self.max_range).contains(&range)
            && az.abs() <= self.half_h
            && el.abs() <= self.half_v
    }

    /// The radar equation's SNR of a target of `rcs` dBsm at `range`, dB.
    fn snr_of(&self, rcs: f64, range: f64) -> f64 {
        rcs + self.snr_offset_db - 40.0 * range.max(1e-3).log10()
    }

    /// Objects that may be seen: in range and overlapping the horizontal field of view.
    fn candidates(&self, world: &World) -> Vec<usize> {
        world
            .objects
            .iter()
            .enumerate()
            .filter(|(_, obj)| {
                let c =
                    self.sensor_from_world * Point3::from(obj.pose_at(self.t_r).translation.vector);
                let (d, r) = (c.coords.norm(), obj.bound_radius);
                if d - r > self.max_range {
                    return false;
                }
                let dh = c.x.hypot(c.y);
                dh <= r || c.y.atan2(c.x).abs() - (r / dh).asin() <= self.half_h
            })
            .map(|(i, _)| i)
            .collect()
    }
}

/// [`simulate_scan`], plus what produced each detection. The stages, in the order they draw
/// from `rng`: object scattering centres, ghosts of strong ones, clutter, the strongest
/// `max_points` kept, measurement noise.
pub fn simulate_scan_with_truth(
    world: &World,
    cfg: &RadarConfig,
    ego_from_radar: &Pose,
    t_r: Nanos,
    rng: &mut impl Rng,
) -> (RadarScan, Vec<RadarOrigin>) {
    let mut scan = RadarScan {
        name: cfg.name.clone(),
        t_r,
        points: Vec::new(),
    };
    let Some(g) = ScanGeometry::new(world, cfg, ego_from_radar, t_r) else {
        return (scan, Vec::new());
    };
    let mut dets = object_detections(world, cfg, &g, rng);
    add_ghosts(cfg, &g, &mut dets, rng);
    add_clutter(cfg, &g, &mut dets, rng);

    // Keep the strongest; sort_by is stable, so ties keep generation order (determinism).
    dets.sort_by(|a, b| b.snr.total_cmp(&a.snr));
    dets.truncate(cfg.max_points as usize);

    let interval = cfg.doppler_interval_mps;
    let mut origins = Vec::with_capacity(dets.len());
    for d in &dets {
        let range = (d.range + gauss(rng, cfg.range_sigma_m)).max(g.min_range);
        let az = wrap_pi(d.azimuth + gauss(rng, cfg.azimuth_sigma_deg.to_radians()));
        let el = d.elevation + gauss(rng, cfg.elevation_sigma_deg.to_radians());
        let doppler = wrap_doppler(d.doppler + gauss(rng, cfg.doppler_sigma_mps), interval);
        let p = spherical(range, az, el);
        scan.points.push(RadarPoint {
            xyz: [p.x as f32, p.y as f32, p.z as f32],
            // The radar's own RCS estimate: its SNR and range through the radar equation.
            rcs: (d.snr - cfg.snr_offset_db + 40.0 * range.log10()) as f32,
            snr: d.snr as f32,
            doppler: doppler as f32,
            doppler_interval: interval as f32,
            t: 0.0,
        });
        origins.push(d.origin);
    }
    (scan, origins)
}

/// Detections of the objects' scattering centres: random points on their parts, kept where
/// the ray reaches them unoccluded, in the field of view and over the SNR threshold.
fn object_detections(
    world: &World,
    cfg: &RadarConfig,
    g: &ScanGeometry,
    rng: &mut impl Rng,
) -> Vec<Detection> {
    let candidates = g.candidates(world);
    // All rays of the scan share its instant: freeze the candidates once.
    let mut snap = Snapshot::default();
    snap.fill(world, &candidates, g.t_r);
    let mut dets: Vec<Detection> = Vec::new();
    for &i in &candidates {
        let obj = &world.objects[i];
        if obj.parts.is_empty() {
            continue;
        }
        let pose = obj.pose_at(g.t_r);
        // Scattering centres this scan: up to the kind's number (aspect changes them).
        let k = rng.random_range(1..=reflections(obj));
        let rcs_obj = object_rcs_dbsm(obj) - 5.0 * (k as f64).log10();
        let mut found = 0;
        for _ in 0..2 * k {
            if found == k {
                break;
            }
            let part = &obj.parts[rng.random_range(0..obj.parts.len())];
            let target = pose * part.offset * random_point_in(&part.shape, rng);
            let to = target - g.origin;
            let Some(dir) = to.try_normalize(1e-9) else {
                continue;
            };
            let d_s = g.sensor_from_world.rotation * dir;
            let (az, el) = (d_s.y.atan2(d_s.x), d_s.z.asin());
            if !g.in_fov(to.norm().min(g.max_range), az, el) {
                continue;
            }
            let Some(hit) = snap.raycast(world, &g.origin, &dir, g.max_range) else {
                continue;
            };
            if hit.object != Some(i) || hit.distance < g.min_range {
                continue; // occluded by something else, or too close
            }
            found += 1;
            let p = g.origin + dir * hit.distance;
            let cos_inc = hit.normal.dot(&dir).abs();
            let rcs = rcs_obj + 10.0 * (0.2 + 0.8 * cos_inc).log10() + gauss(rng, cfg.rcs_sigma_db);
            let snr = g.snr_of(rcs, hit.distance) + gauss(rng, cfg.snr_sigma_db);
            if snr < cfg.snr_threshold_db {
                continue;
            }
            let radial = dir.dot(&(object_point_velocity(world, i, &p, g.t_r) - g.v_sensor));
            dets.push(Detection {
                range: hit.distance,
                azimuth: az,
                elevation: el,
                snr,
                doppler: radial,
                origin: RadarOrigin::Object(i),
            });
        }
    }
    dets
}

/// Ghosts of strong object detections: a double bounce (twice the range and Doppler) or a
/// reflection off the road (the target mirrored under the ground plane).
fn add_ghosts(cfg: &RadarConfig, g: &ScanGeometry, dets: &mut Vec<Detection>, rng: &mut impl Rng) {
    let n_real = dets.len();
    for j in 0..n_real {
        let RadarOrigin::Object(i) = dets[j].origin else {
            continue;
        };
        if dets[j].snr < cfg.snr_threshold_db + 3.0 || !chance(rng, cfg.ghost_probability) {
            continue;
        }
        let d = &dets[j];
        let weaker = d.snr - rng.random_range(3.0..9.0);
        let ghost = if rng.random::<bool>() {
            // Double bounce (target -> ego -> target): twice the path, twice the Doppler.
            Detection {
                range: 2.0 * d.range,
                snr: weaker,
                doppler: 2.0 * d.doppler,
                origin: RadarOrigin::Ghost(i),
                ..*d
            }
        } else {
            // Reflection off the road: the target mirrored under the ground plane.
            let dir = g.world_from_sensor.rotation * spherical(1.0, d.azimuth, d.elevation);
            let p = g.origin + dir * d.range;
            let mirrored = Point3::new(p.x, p.y, -p.z);
            let m = g.sensor_from_world * mirrored;
            let range = m.coords.norm();
            Detection {
                range,
                azimuth: m.y.atan2(m.x),
                elevation: (m.z / range).asin(),
                snr: weaker,
                doppler: d.doppler,
                origin: RadarOrigin::Ghost(i),
            }
        };
        if ghost.snr >= cfg.snr_threshold_db
            && g.in_fov(ghost.range, ghost.azimuth, ghost.elevation)
        {
            dets.push(ghost);
        }
    }
}

/// Clutter: false alarms spread uniformly over the field of view's area, just over the
/// threshold, moving with the static world.
fn add_clutter(cfg: &RadarConfig, g: &ScanGeometry, dets: &mut Vec<Detection>, rng: &mut impl Rng) {
    let (min_range, max_range) = (g.min_range, g.max_range);
    let n_clutter = poisson(rng, cfg.clutter_rate, cfg.max_points as usize);
    for _ in 0..n_clutter {
        let u: f64 = rng.random();
        let range =
            (min_range * min_range + u * (max_range * max_range - min_range * min_range)).sqrt();
        let azimuth = rng.random_range(-g.half_h..=g.half_h);
        let elevation = rng.random_range(-g.half_v..=g.half_v) * 0.3;
        let dir = g.world_from_sensor.rotation * spherical(1.0, azimuth, elevation);
        let snr = cfg.snr_threshold_db - 2.0 * (1.0 - rng.random::<f64>()).ln();
        dets.push(Detection {
            range,
            azimuth,
            elevation,
            snr,
            doppler: -dir.dot(&g.v_sensor),
            origin: RadarOrigin::Clutter,
        });
    }
}

fn spherical(range: f64, az: f64, el: f64) -> Vector3<f64> {
    let (se, ce) = el.sin_cos();
    let (sa, ca) = az.sin_cos();
    Vector3::new(range * ce * ca, range * ce * sa, range * se)
}

/// A random point inside a shape (part frame).
fn random_point_in(shape: &Shape, rng: &mut impl Rng) -> Point3<f64> {
    let mut u = || rng.random::<f64>() - 0.5;
    match *shape {
        Shape::Cuboid { size } => Point3::new(u() * size.x, u() * size.y, u() * size.z),
        Shape::Cylinder { radius, height } => {
            Point3::new(u() * radius * 1.4, u() * radius * 1.4, (u() + 0.5) * height)
        }
        Shape::Sphere { radius } => {
            Point3::new(u() * radius * 1.2, u() * radius * 1.2, u() * radius * 1.2)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Material, Motion};
    use crate::sensors::testutil::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use stalefusion_geom::Box3;

    fn exact() -> RadarConfig {
        RadarConfig {
            range_sigma_m: 0.0,
            azimuth_sigma_deg: 0.0,
            elevation_sigma_deg: 0.0,
            doppler_sigma_mps: 0.0,
            rcs_sigma_db: 0.0,
            snr_sigma_db: 0.0,
            clutter_rate: 0.0,
            ghost_probability: 0.0,
            doppler_interval_mps: 1000.0,
            ..RadarConfig::default()
        }
    }

    fn car(x: f64, y: f64, vx: f64, vy: f64) -> Object {
        box_object(
            Vector3::new(4.5, 1.8, 1.5),
            Motion::Moving(linear(x, y, vx, vy, vy.atan2(vx))),
            Material::Metal,
            ObjectKind::Agent(Class::Car),
        )
    }

    fn world_point(w: &World, mount: &Pose, t: Nanos, p: &RadarPoint) -> Point3<f64> {
        w.ego_pose(t) * mount * Point3::new(p.xyz[0] as f64, p.xyz[1] as f64, p.xyz[2] as f64)
    }

    #[test]
    fn doppler_is_the_radial_relative_velocity() {
        // Ego at 10 m/s along x; an oncoming car drifting left, 30 m ahead.
        let (vx, vy) = (-6.0, 2.0);
        let w = world(
            vec![car(35.0, 3.0, vx, vy)],
            linear(0.0, 0.0, 10.0, 0.0, 0.0),
        );
        let cfg = exact();
        let mount = cfg.mount.pose();
        let t: Nanos = 500_000_000;
        let mut n = 0;
        for seed in 0..10 {
            let (scan, origins) =
                simulate_scan_with_truth(&w, &cfg, &mount, t, &mut ChaCha8Rng::seed_from_u64(seed));
            for (p, o) in scan.points.iter().zip(&origins) {
                assert_eq!(*o, RadarOrigin::Object(0));
                let q = world_point(&w, &mount, t, p);
                let sensor = (w.ego_pose(t) * mount).translation.vector;
                let u = (q.coords - sensor).normalize();
                let want = u.dot(&(Vector3::new(vx, vy, 0.0) - Vector3::new(10.0, 0.0, 0.0)));
                assert!(
                    (p.doppler as f64 - want).abs() < 1e-4,
                    "{} vs {want}",
                    p.doppler
                );
                assert!(want < -15.0, "closing fast: {want}");
                // The point is on the car's surface at t.
                let b: Box3 = w.objects[0].label_box(t);
                assert!(b.contains(&q, 1e-3));
                assert_eq!(p.t, 0.0);
                assert_eq!(p.doppler_interval, 1000.0);
                n += 1;
            }
        }
        assert!(n >= 10, "too few detections: {n}");
    }

    #[test]
    fn doppler_includes_the_yaw_rate_lever_arm() {
        // The ego turns in place at 0.5 rad/s; a static wall seen by the front-left corner
        // radar: the only sensor motion is omega x r of the mount.
        let omega = 0.5;
        let wall = static_box(
            20.0,
            20.0,
            -std::f64::consts::FRAC_PI_4,
            Vector3::new(1.0, 12.0, 4.0),
            Material::Brick,
        );
        let w = world(vec![wall], linear_turning(0.0, 0.0, 0.0, 0.0, 0.0, omega));
        let cfg = RadarConfig {
            mount: Mount::at(3.5, 0.8, 0.5, 45.0),
            hfov_deg: 150.0,
            ..exact()
        };
        let mount = cfg.mount.pose();
        let t: Nanos = 10_000_000; // yaw still ~0 so the geometry is simple
        let (scan, _) =
            simulate_scan_with_truth(&w, &cfg, &mount, t, &mut ChaCha8Rng::seed_from_u64(1));
        assert!(!scan.points.is_empty());
        let ego = w.ego_pose(t);
        let r = ego.rotation * mount.translation.vector;
        let v_sensor = Vector3::new(-omega * r.y, omega * r.x, 0.0);
        for p in &scan.points {
            let q = world_point(&w, &mount, t, p);
            let u = (q.coords - (ego * mount).translation.vector).normalize();
            let want = -u.dot(&v_sensor);
            assert!(
                (p.doppler as f64 - want).abs() < 1e-3,
                "{} vs {want}",
                p.doppler
            );
            assert!(want.abs() > 0.3);
        }
    }

    #[test]
    fn doppler_wraps_into_the_interval() {
        let interval = 7.0;
        let w = world(
            vec![car(40.0, -2.0, -12.0, 0.0), car(25.0, 4.0, 9.0, -1.0)],
            linear(0.0, 0.0, 14.0, 0.0, 0.0),
        );
        let wide = exact();
        let narrow = RadarConfig {
            doppler_interval_mps: interval,
            ..exact()
        };
        let mount = wide.mount.pose();
        let t: Nanos = 300_000_000;
        let mut wrapped = 0;
        for seed in 0..8 {
            let a = simulate_scan(&w, &wide, &mount, t, &mut ChaCha8Rng::seed_from_u64(seed));
            let b = simulate_scan(&w, &narrow, &mount, t, &mut ChaCha8Rng::seed_from_u64(seed));
            assert_eq!(a.points.len(), b.points.len());
            for (p, q) in a.points.iter().zip(&b.points) {
                assert_eq!(p.xyz, q.xyz, "the interval changes only the Doppler");
                let (truth, meas) = (p.doppler as f64, q.doppler as f64);
                assert!((-interval / 2.0..interval / 2.0).contains(&meas), "{meas}");
                let k = (truth - meas) / interval;
                assert!((k - k.round()).abs() < 1e-4, "true {truth} measured {meas}");
                wrapped += (k.round() != 0.0) as usize;
                assert_eq!(q.doppler_interval, interval as f32);
            }
        }
        assert!(wrapped > 5, "the test should exercise wrapping ({wrapped})");
    }

    #[test]
    fn clutter_and_ghosts_follow_their_probabilities() {
        let w = world(
            vec![
                car(30.0, 0.0, 5.0, 0.0),
                car(50.0, 5.0, -5.0, 0.0),
                static_box(
                    60.0,
                    -10.0,
                    0.0,
                    Vector3::new(5.0, 20.0, 8.0),
                    Material::Brick,
                ),
            ],
            linear(0.0, 0.0, 10.0, 0.0, 0.0),
        );
        let base = RadarConfig {
            clutter_rate: 0.0,
            ghost_probability: 0.0,
            ..RadarConfig::default()
        };
        let mount = base.mount.pose();
        let scans = |cfg: &RadarConfig| {
            (0..200u64)
                .map(|s| {
                    simulate_scan_with_truth(
                        &w,
                        cfg,
                        &mount,
                        500_000_000,
                        &mut ChaCha8Rng::seed_from_u64(s),
                    )
                })
                .collect::<Vec<_>>()
        };
        let count = |runs: &[(RadarScan, Vec<RadarOrigin>)], f: fn(&RadarOrigin) -> bool| {
            runs.iter()
                .map(|(_, o)| o.iter().filter(|x| f(x)).count())
                .sum::<usize>()
        };
        let clean = scans(&base);
        assert_eq!(count(&clean, |o| !matches!(o, RadarOrigin::Object(_))), 0);
        let real = count(&clean, |o| matches!(o, RadarOrigin::Object(_)));
        assert!(real > 400, "{real}");

        let cl = scans(&RadarConfig {
            clutter_rate: 10.0,
            ..base.clone()
        });
        let n = count(&cl, |o| *o == RadarOrigin::Clutter) as f64 / 200.0;
        assert!((9.0..11.0).contains(&n), "clutter per scan {n}");
        for (scan, origins) in &cl {
            for (p, o) in scan.points.iter().zip(origins) {
                let r = (p.xyz[0].powi(2) + p.xyz[1].powi(2) + p.xyz[2].powi(2)).sqrt() as f64;
                assert!(r <= base.max_range_m + 1.0 && p.xyz[0] > 0.0);
                if *o == RadarOrigin::Clutter {
                    assert!(p.snr as f64 >= base.snr_threshold_db);
                }
            }
        }

        let gh = scans(&RadarConfig {
            ghost_probability: 1.0,
            ..base.clone()
        });
        let ghosts = count(&gh, |o| matches!(o, RadarOrigin::Ghost(_)));
        let reals = count(&gh, |o| matches!(o, RadarOrigin::Object(_)));
        assert!(
            ghosts > reals / 5 && ghosts <= reals,
            "{ghosts} ghosts of {reals}"
        );
    }

    #[test]
    fn weak_far_targets_are_not_detected_and_points_are_capped() {
        let ped = box_object(
            Vector3::new(0.5, 0.5, 1.8),
            Motion::Static(stalefusion_geom::planar_pose(150.0, 0.0, 0.0, 0.0)),
            Material::Cloth,
            ObjectKind::Agent(Class::Ped),
        );
        let w = world(vec![ped, car(100.0, 6.0, 0.0, 0.0)], still());
        let cfg = exact();
        let (_, o) = simulate_scan_with_truth(
            &w,
            &cfg,
            &cfg.mount.pose(),
            100_000_000,
            &mut ChaCha8Rng::seed_from_u64(3),
        );
        assert!(
            !o.contains(&RadarOrigin::Object(0)),
            "a pedestrian at 150 m is below the threshold"
        );
        assert!(
            o.contains(&RadarOrigin::Object(1)),
            "a car at 100 m is seen"
        );
        let capped = RadarConfig {
            clutter_rate: 50.0,
            max_points: 5,
            ..RadarConfig::default()
        };
        let s = simulate_scan(
            &w,
            &capped,
            &capped.mount.pose(),
            100_000_000,
            &mut ChaCha8Rng::seed_from_u64(3),
        );
        assert_eq!(s.points.len(), 5);
        assert!(
            s.points.windows(2).all(|p| p[0].snr >= p[1].snr),
            "the strongest are kept"
        );
    }

    #[test]
    fn same_seed_same_scan() {
        let w = world(
            vec![car(30.0, 0.0, 5.0, 0.0)],
            linear(0.0, 0.0, 10.0, 0.0, 0.0),
        );
        let cfg = RadarConfig::default();
        let m = cfg.mount.pose();
        let a = simulate_scan(&w, &cfg, &m, 250_000_000, &mut ChaCha8Rng::seed_from_u64(5));
        let b = simulate_scan(&w, &cfg, &m, 250_000_000, &mut ChaCha8Rng::seed_from_u64(5));
        assert_eq!(a, b);
        assert!(!a.points.is_empty());
    }

    #[test]
    fn wrap_doppler_known_values() {
        assert_eq!(wrap_doppler(0.0, 10.0), 0.0);
        assert_eq!(wrap_doppler(5.0, 10.0), -5.0);
        assert_eq!(wrap_doppler(-5.0, 10.0), -5.0);
        assert!((wrap_doppler(23.0, 10.0) - 3.0).abs() < 1e-12);
        assert!((wrap_doppler(-17.0, 10.0) - 3.0).abs() < 1e-12);
        assert_eq!(wrap_doppler(7.0, 0.0), 7.0);
    }
}
