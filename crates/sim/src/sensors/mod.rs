//! Sensor models: spinning LiDARs ([`lidar`]), rolling-shutter cameras ([`camera`]) and radars
//! ([`radar`]), each sensing a [`World`] at the exact instants its hardware would.
//!
//! Every model is a pure function of the world, its config, its mount pose, the capture time and
//! an RNG passed in, so the same seed gives the same bytes. The timeline (which sweep, frame or
//! scan happens when, the camera phase lock, latency) lives in the segment driver, not here.
//!
//! Frames: each sensor's *body* frame is x forward, y left, z up, placed on the ego by a
//! [`Mount`]. LiDAR and radar points are expressed in that body frame at their own capture
//! instant (no motion compensation). Cameras use the OpenCV frame (x right, y down, z forward),
//! [`Mount::camera_pose`].
//!
//! Entry points: [`simulate_sweep`], [`render_frame`] (or [`render_image`] + [`encode_jpeg`]),
//! [`simulate_scan`]; the `*_with_truth` variants also return which object produced each
//! point. [`default_rig`] is the paper-like rig, [`validate_rig`] checks a rig. [`demo`] is a
//! fixed street scene for benchmarks and quick looks, independent of the world generator.
//!
//! Speed (one core, release, demo street of ~200 objects; `cargo bench -p stalefusion-sim
//! --bench sensors`): a 32x1024 LiDAR sweep ~5 ms, a 384x192 camera frame ~5 ms to render plus
//! ~2 ms JPEG, a radar scan 0.1-0.4 ms; one simulated second of the default rig ~0.5 s.

pub mod camera;
pub mod demo;
pub mod lidar;
pub mod radar;
mod raster;

pub use camera::{
    CameraConfig, RenderedFrame, RenderedImage, encode_jpeg, render_frame, render_image,
};
pub use lidar::{LidarConfig, simulate_sweep, simulate_sweep_with_truth};
pub use radar::{RadarConfig, RadarOrigin, simulate_scan, simulate_scan_with_truth};

use crate::num::wrap_pi;
use crate::scene::{Hit, Part, World, intersect_shape};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};
use rand::{Rng, RngExt};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use stalefusion_geom::{Nanos, Pose};
use std::f64::consts::{PI, TAU};

/// A sensor configuration that cannot be simulated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SensorConfigError {
    /// A field has a value outside its valid range.
    #[error("sensor `{sensor}`: `{field}` {reason}")]
    Invalid {
        /// Sensor name.
        sensor: String,
        /// Field name as written in the config.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// Two sensors of the same modality share a name (their topics would collide).
    #[error("duplicate {modality} name `{name}`")]
    DuplicateName {
        /// `lidar`, `camera` or `radar`.
        modality: &'static str,
        /// The repeated name.
        name: String,
    },
}

/// Where a sensor sits on the vehicle: the `ego <- sensor body` transform as a translation and
/// roll/pitch/yaw (applied yaw, then pitch, then roll about the body axes, i.e.
/// `R = Rz(yaw) * Ry(pitch) * Rx(roll)`).
///
/// In a config file, fields left out of a sensor's `[mount]` table take the values of
/// `Mount::default()` (the roof LiDAR's spot: x 1.3, y 0, z 1.9, level), not those of that
/// sensor type's default mount; leaving out the whole table keeps the sensor's default mount.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Mount {
    /// Position along ego x (forward from the rear axle), metres.
    pub x: f64,
    /// Position along ego y (left), metres.
    pub y: f64,
    /// Height above the ground, metres.
    pub z: f64,
    /// Roll about the body x axis, degrees.
    pub roll_deg: f64,
    /// Pitch about the body y axis, degrees (positive tilts the boresight down).
    pub pitch_deg: f64,
    /// Yaw about the body z axis, degrees (positive turns the boresight left).
    pub yaw_deg: f64,
}

impl Default for Mount {
    fn default() -> Self {
        Self {
            x: 1.3,
            y: 0.0,
            z: 1.9,
            roll_deg: 0.0,
            pitch_deg: 0.0,
            yaw_deg: 0.0,
        }
    }
}

impl Mount {
    /// A mount at `(x, y, z)` turned by `yaw_deg`, level.
    pub fn at(x: f64, y: f64, z: f64, yaw_deg: f64) -> Self {
        Self {
            x,
            y,
            z,
            roll_deg: 0.0,
            pitch_deg: 0.0,
            yaw_deg,
        }
    }

    /// The `ego <- sensor body` pose (body: x forward, y left, z up).
    pub fn pose(&self) -> Pose {
        Isometry3::from_parts(
            Vector3::new(self.x, self.y, self.z).into(),
            UnitQuaternion::from_euler_angles(
                self.roll_deg.to_radians(),
                self.pitch_deg.to_radians(),
                self.yaw_deg.to_radians(),
            ),
        )
    }

    /// The `ego <- camera` pose with the camera frame in the OpenCV convention (x right, y down,
    /// z forward along the body's x axis).
    pub fn camera_pose(&self) -> Pose {
        self.pose() * Isometry3::from_parts(Vector3::zeros().into(), body_from_opencv())
    }

    fn validate(&self, sensor: &str) -> Result<(), SensorConfigError> {
        let all = [
            self.x,
            self.y,
            self.z,
            self.roll_deg,
            self.pitch_deg,
            self.yaw_deg,
        ];
        if all.iter().any(|v| !v.is_finite()) {
            return Err(invalid(sensor, "mount", "must have finite values"));
        }
        Ok(())
    }
}

/// The rotation `body <- opencv`: OpenCV x (right) is body -y, y (down) is body -z, z (forward)
/// is body +x.
pub fn body_from_opencv() -> UnitQuaternion<f64> {
    let m = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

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

// ---------------------------------------------------------------------------------------------
// Small shared helpers.

fn invalid(sensor: &str, field: &'static str, reason: &str) -> SensorConfigError {
    SensorConfigError::Invalid {
        sensor: sensor.to_string(),
        field,
        reason: reason.to_string(),
    }
}

/// Validation helpers: each checks one field and names it in the error.
pub(crate) struct Check<'a>(pub &'a str);

impl Check<'_> {
    fn name(&self) -> Result<(), SensorConfigError> {
        let ok = !self.0.is_empty()
            && self
                .0
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_');
        if ok {
            Ok(())
        } else {
            Err(invalid(self.0, "name", "must be non-empty [A-Za-z0-9_]"))
        }
    }

    fn positive(&self, field: &'static str, v: f64) -> Result<(), SensorConfigError> {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(invalid(
                self.0,
                field,
                &format!("must be a finite number > 0 (got {v})"),
            ))
        }
    }

    fn non_negative(&self, field: &'static str, v: f64) -> Result<(), SensorConfigError> {
        if v.is_finite() && v >= 0.0 {
            Ok(())
        } else {
            Err(invalid(
                self.0,
                field,
                &format!("must be a finite number >= 0 (got {v})"),
            ))
        }
    }

    fn range(
        &self,
        field: &'static str,
        v: f64,
        lo: f64,
        hi: f64,
    ) -> Result<(), SensorConfigError> {
        if v.is_finite() && (lo..=hi).contains(&v) {
            Ok(())
        } else {
            Err(invalid(
                self.0,
                field,
                &format!("must lie in [{lo}, {hi}] (got {v})"),
            ))
        }
    }

    fn count(
        &self,
        field: &'static str,
        v: u32,
        lo: u32,
        hi: u32,
    ) -> Result<(), SensorConfigError> {
        if (lo..=hi).contains(&v) {
            Ok(())
        } else {
            Err(invalid(
                self.0,
                field,
                &format!("must lie in [{lo}, {hi}] (got {v})"),
            ))
        }
    }
}

/// `t + dt_s` in nanoseconds, clamped at 0 (the log epoch).
pub(crate) fn offset_time(t: Nanos, dt_s: f64) -> Nanos {
    let dt = (dt_s * 1e9).round();
    if dt >= 0.0 {
        t.saturating_add(dt as u64)
    } else {
        t.saturating_sub((-dt) as u64)
    }
}

/// A zero-mean normal sample with standard deviation `sigma` (0 or invalid sigma: no draw, 0).
pub(crate) fn gauss(rng: &mut (impl Rng + ?Sized), sigma: f64) -> f64 {
    if sigma > 0.0 && sigma.is_finite() {
        let z: f64 = rng.sample(StandardNormal);
        z * sigma
    } else {
        0.0
    }
}

/// Bernoulli draw that tolerates any `p` (clamped to [0, 1]; 0 makes no draw).
pub(crate) fn chance(rng: &mut (impl Rng + ?Sized), p: f64) -> bool {
    if p > 0.0 {
        rng.random::<f64>() < p.min(1.0)
    } else {
        false
    }
}

/// A Poisson sample (Knuth's method, in chunks of 30 so large means do not underflow), capped
/// at `cap`.
pub(crate) fn poisson(rng: &mut (impl Rng + ?Sized), mean: f64, cap: usize) -> usize {
    if !(mean > 0.0 && mean.is_finite()) {
        return 0;
    }
    let mut n = 0;
    let mut left = mean;
    while left > 0.0 && n < cap {
        let chunk = left.min(30.0);
        left -= chunk;
        let limit = (-chunk).exp();
        let mut p = rng.random::<f64>();
        while p > limit && n < cap {
            n += 1;
            p *= rng.random::<f64>();
        }
    }
    n
}

/// A 64-bit mix of integers: deterministic per-pixel / per-cell noise without touching the
/// RNG stream.
pub(crate) use stalefusion_config::seed::splitmix64 as hash64;

/// Hash of a 2D integer cell and a salt, as a float in [0, 1).
pub(crate) fn cell_noise(i: i64, j: i64, salt: u64) -> f32 {
    let h = hash64((i as u64).wrapping_mul(0x8CB9_2BA7_2F3D_8DD7) ^ hash64(j as u64 ^ salt));
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// The sensor's world-frame velocity at `t`: the ego's velocity plus the yaw-rate lever arm
/// `omega x r` of the mount offset `r` (rotated into the world).
pub(crate) fn sensor_velocity(world: &World, ego_from_sensor: &Pose, t: Nanos) -> Vector3<f64> {
    let v = world.ego.velocity_at(t);
    let omega = world.ego.yaw_rate_at(t);
    let r = world.ego_pose(t).rotation * ego_from_sensor.translation.vector;
    v + Vector3::new(-omega * r.y, omega * r.x, 0.0)
}

/// World-frame velocity of the point `p` of object `i` at `t` (translation plus the object's
/// own yaw rate about its origin).
pub(crate) fn object_point_velocity(
    world: &World,
    i: usize,
    p: &Point3<f64>,
    t: Nanos,
) -> Vector3<f64> {
    use crate::scene::Motion;
    let obj = &world.objects[i];
    match &obj.motion {
        Motion::Static(_) => Vector3::zeros(),
        Motion::Moving(traj) => {
            let omega = traj.yaw_rate_at(t);
            let c = obj.pose_at(t).translation.vector;
            let r = p.coords - c;
            traj.velocity_at(t) + Vector3::new(-omega * r.y, omega * r.x, 0.0)
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Culling into azimuth sectors around a sensor, for the ray casters.

/// Objects that may be hit by a ray in each azimuth sector around a sensor over a time span.
pub(crate) struct SectorIndex {
    /// Objects per sector; sector `k` covers sensor azimuths `[k, k + 1) * 2 pi / n - pi`.
    pub buckets: Vec<Vec<usize>>,
}

impl SectorIndex {
    /// Bins every object that can come within `max_range` of a sensor whose body frame at the
    /// middle of the span is `world_from_sensor_mid`. Positions are taken at `t_mid`; the
    /// bounding spheres grow by the distance objects and sensor may move in `half_span_s`, and
    /// the angular windows by the sensor's own rotation `yaw_slack` (radians), so no object
    /// that a ray of the span could hit is left out.
    #[allow(clippy::too_many_arguments)] // all plain numbers describing one span
    pub fn build(
        world: &World,
        world_from_sensor_mid: &Pose,
        t_mid: Nanos,
        half_span_s: f64,
        sensor_speed: f64,
        yaw_slack: f64,
        max_range: f64,
        sectors: usize,
    ) -> Self {
        let sectors = sectors.max(1);
        let mut buckets = vec![Vec::new(); sectors];
        let inv = world_from_sensor_mid.inverse();
        let width = TAU / sectors as f64;
        for (i, obj) in world.objects.iter().enumerate() {
            let c = inv * Point3::from(obj.pose_at(t_mid).translation.vector);
            // 1 m/s extra covers speed changes within the span; 5 cm covers rounding.
            let obj_speed = match obj.motion {
                crate::scene::Motion::Static(_) => 0.0,
                _ => obj.velocity_at(t_mid).norm() + 1.0,
            };
            let r = obj.bound_radius + (obj_speed + sensor_speed) * half_span_s + 0.05;
            if c.coords.norm() - r > max_range {
                continue;
            }
            let dh = c.x.hypot(c.y);
            let half = if dh <= r {
                PI
            } else {
                (r / dh).asin() + yaw_slack + 1e-6
            };
            if half >= PI {
                buckets.iter_mut().for_each(|b| b.push(i));
                continue;
            }
            let az = c.y.atan2(c.x);
            let lo = ((az - half + PI) / width).floor() as i64;
            let hi = ((az + half + PI) / width).floor() as i64;
            for k in lo..=hi {
                buckets[k.rem_euclid(sectors as i64) as usize].push(i);
            }
        }
        Self { buckets }
    }

    /// The sector of a sensor-frame azimuth.
    pub fn sector_of(&self, azimuth: f64) -> usize {
        let n = self.buckets.len();
        let k = ((wrap_pi(azimuth) + PI) / (TAU / n as f64)).floor() as usize;
        k.min(n - 1)
    }
}

/// The scene frozen at one instant for a subset of objects: object and part transforms are
/// computed once and reused for many rays (all beams of a LiDAR column share one instant).
/// Gives exactly the hits of [`World::raycast`] (same arithmetic), but evaluates the ground's
/// material only when the ground is the nearest hit.
#[derive(Default)]
pub(crate) struct Snapshot<'w> {
    objects: Vec<SnapObject>,
    parts: Vec<SnapPart<'w>>,
}

struct SnapObject {
    index: usize,
    center: Point3<f64>,
    radius: f64,
    parts: std::ops::Range<usize>,
}

struct SnapPart<'w> {
    part: &'w Part,
    /// `part <- world`.
    to_part: Pose,
    /// `world <- part` rotation, for normals.
    rotation: UnitQuaternion<f64>,
}

impl<'w> Snapshot<'w> {
    /// Freezes `candidates` of `world` at time `t` (reusing the buffers).
    pub fn fill(&mut self, world: &'w World, candidates: &[usize], t: Nanos) {
        self.objects.clear();
        self.parts.clear();
        for &i in candidates {
            let obj = &world.objects[i];
            let pose = obj.pose_at(t);
            let start = self.parts.len();
            for part in &obj.parts {
                let world_from_part = pose * part.offset;
                self.parts.push(SnapPart {
                    part,
                    to_part: world_from_part.inverse(),
                    rotation: pose.rotation * part.offset.rotation,
                });
            }
            self.objects.push(SnapObject {
                index: i,
                center: Point3::from(pose.translation.vector),
                radius: obj.bound_radius,
                parts: start..self.parts.len(),
            });
        }
    }

    /// The nearest hit of a world-frame unit ray, as [`World::raycast`] at the snapshot time.
    pub fn raycast(
        &self,
        world: &World,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        max_distance: f64,
    ) -> Option<Hit> {
        let mut limit = max_distance;
        let mut ground = false;
        if dir.z < -1e-9 {
            let dist = -origin.z / dir.z;
            if dist > 1e-6 && dist < max_distance {
                limit = dist;
                ground = true;
            }
        }
        let mut best: Option<Hit> = None;
        for o in &self.objects {
            let oc = o.center - origin;
            let along = oc.dot(dir);
            let perp2 = oc.norm_squared() - along * along;
            if perp2 > o.radius * o.radius || along + o.radius < 0.0 || along - o.radius > limit {
                continue;
            }
            let mut obj_best: Option<Hit> = None;
            for sp in &self.parts[o.parts.clone()] {
                let lo = sp.to_part * origin;
                let ld = sp.to_part.rotation * dir;
                let l = obj_best.map_or(limit, |h| h.distance);
                if let Some((dist, n)) = intersect_shape(&sp.part.shape, &lo, &ld, l) {
                    obj_best = Some(Hit {
                        distance: dist,
                        normal: sp.rotation * n,
                        material: sp.part.material,
                        color: sp.part.color,
                        object: Some(o.index),
                    });
                }
            }
            if let Some(h) = obj_best {
                limit = h.distance;
                best = Some(h);
                ground = false;
            }
        }
        if ground {
            let p = origin + dir * limit;
            let (material, color) = world.ground.surface(p.x, p.y);
            return Some(Hit {
                distance: limit,
                normal: Vector3::z(),
                material,
                color,
                object: None,
            });
        }
        best
    }
}

#[cfg(test)]
pub(crate) mod testutil {
    //! Hand-made worlds for the sensor tests.
    use crate::scene::*;
    use nalgebra::Vector3;
    use stalefusion_geom::{Nanos, planar_pose};
    use std::sync::Arc;

    /// Flat asphalt everywhere, except a retro-reflective strip at x in [20, 22].
    pub struct Flat;
    impl GroundMap for Flat {
        fn surface(&self, x: f64, _y: f64) -> (Material, [u8; 3]) {
            if (20.0..22.0).contains(&x) {
                (Material::Retroreflector, [250, 250, 250])
            } else {
                (Material::Asphalt, [70, 70, 72])
            }
        }
    }

    /// A constant-velocity trajectory over [0, 3 s] sampled every 10 ms.
    pub fn linear(x0: f64, y0: f64, vx: f64, vy: f64, yaw: f64) -> Arc<Trajectory> {
        linear_turning(x0, y0, vx, vy, yaw, 0.0)
    }

    /// A constant-velocity trajectory with a constant yaw rate.
    pub fn linear_turning(
        x0: f64,
        y0: f64,
        vx: f64,
        vy: f64,
        yaw: f64,
        yaw_rate: f64,
    ) -> Arc<Trajectory> {
        let period: Nanos = 10_000_000;
        Arc::new(Trajectory {
            t0: 0,
            period_ns: period,
            states: (0..=300)
                .map(|i| {
                    let t = i as f64 * 0.01;
                    State {
                        x: x0 + vx * t,
                        y: y0 + vy * t,
                        yaw: yaw + yaw_rate * t,
                        speed: vx.hypot(vy),
                    }
                })
                .collect(),
        })
    }

    /// A box object of full size `size` standing on the ground (part centred at half height).
    pub fn box_object(
        size: Vector3<f64>,
        motion: Motion,
        material: Material,
        kind: ObjectKind,
    ) -> Object {
        Object {
            kind,
            track_id: matches!(kind, ObjectKind::Agent(_)).then_some(7),
            parts: vec![Part {
                shape: Shape::Cuboid { size },
                offset: planar_pose(0.0, 0.0, size.z / 2.0, 0.0),
                material,
                color: [180, 40, 40],
            }],
            label_size: size,
            motion,
            bound_radius: size.norm() / 2.0 + size.z / 2.0,
        }
    }

    /// A static box.
    pub fn static_box(x: f64, y: f64, yaw: f64, size: Vector3<f64>, material: Material) -> Object {
        box_object(
            size,
            Motion::Static(planar_pose(x, y, 0.0, yaw)),
            material,
            ObjectKind::Building,
        )
    }

    /// A vertical pole.
    pub fn pole(x: f64, y: f64, radius: f64, height: f64) -> Object {
        Object {
            kind: ObjectKind::Pole,
            track_id: None,
            parts: vec![Part {
                shape: Shape::Cylinder { radius, height },
                offset: planar_pose(0.0, 0.0, 0.0, 0.0),
                material: Material::Metal,
                color: [200, 200, 60],
            }],
            label_size: Vector3::new(2.0 * radius, 2.0 * radius, height),
            motion: Motion::Static(planar_pose(x, y, 0.0, 0.0)),
            bound_radius: radius.hypot(height),
        }
    }

    /// A world with the flat ground, the objects and an ego trajectory.
    pub fn world(objects: Vec<Object>, ego: Arc<Trajectory>) -> World {
        World {
            ground: Box::new(Flat),
            objects,
            ego,
        }
    }

    /// A stationary ego at the origin.
    pub fn still() -> Arc<Trajectory> {
        linear(0.0, 0.0, 0.0, 0.0, 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::testutil::*;
    use super::*;
    use crate::scene::{Material, Motion, ObjectKind};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use stalefusion_geom::Class;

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
        let check =
            |l: &[LidarConfig], c: &[CameraConfig], r: &[RadarConfig]| validate_rig(l, c, r);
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
}
