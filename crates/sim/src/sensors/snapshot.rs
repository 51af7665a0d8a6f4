//! Culling objects into azimuth sectors around a sensor, and a frozen snapshot of them at
//! one instant, for the ray casters.

use crate::num::wrap_pi;
use crate::scene::{Hit, Part, World, intersect_shape};
use nalgebra::{Point3, UnitQuaternion, Vector3};
use stalefusion_geom::{Nanos, Pose};
use std::f64::consts::{PI, TAU};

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
