//! The simulated scene: objects made of simple solid parts (boxes, vertical cylinders,
//! spheres), each with a material and colour, moving along sampled trajectories. Sensors query
//! it at any instant: [`World::raycast`] for LiDAR and radar, [`Object::pose_at`] and the parts
//! for the camera rasterizer.

use nalgebra::{Point3, Vector3};
use stalefusion_geom::{Box3, Class, Nanos, Pose, planar_pose};
use std::sync::Arc;

use crate::num::wrap_pi;

/// Surface material: drives LiDAR intensity, radar cross section and camera shading.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Material {
    /// Road surface.
    Asphalt,
    /// Painted lane markings.
    LaneMarking,
    /// Sidewalks, kerbs.
    Concrete,
    /// Grass verges.
    Grass,
    /// Building walls.
    Brick,
    /// Windows.
    Glass,
    /// Car bodies, poles.
    Metal,
    /// Tree trunks.
    Bark,
    /// Tree crowns.
    Foliage,
    /// Pedestrians and riders.
    Cloth,
    /// Retro-reflective parts (licence plates, signs): very bright to LiDAR.
    Retroreflector,
}

impl Material {
    /// Diffuse LiDAR reflectivity at normal incidence, 0..1.
    pub fn lidar_reflectivity(self) -> f32 {
        match self {
            Material::Asphalt => 0.08,
            Material::LaneMarking => 0.55,
            Material::Concrete => 0.25,
            Material::Grass => 0.3,
            Material::Brick => 0.2,
            Material::Glass => 0.05,
            Material::Metal => 0.4,
            Material::Bark => 0.15,
            Material::Foliage => 0.35,
            Material::Cloth => 0.22,
            Material::Retroreflector => 0.95,
        }
    }

    /// Radar reflectivity factor: metal reflects strongly, vegetation and people weakly.
    pub fn radar_reflectivity(self) -> f32 {
        match self {
            Material::Metal | Material::Retroreflector => 1.0,
            Material::Glass => 0.5,
            Material::Brick | Material::Concrete => 0.35,
            Material::Bark => 0.15,
            Material::Cloth => 0.1,
            Material::Foliage => 0.05,
            Material::Asphalt | Material::LaneMarking | Material::Grass => 0.02,
        }
    }
}

/// A solid primitive in its part's local frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Axis-aligned box centred on the origin with the given full extents (x, y, z), metres.
    Cuboid {
        /// Full extents, metres.
        size: Vector3<f64>,
    },
    /// Vertical (z-axis) cylinder from z = 0 to z = `height`.
    Cylinder {
        /// Radius, metres.
        radius: f64,
        /// Height, metres.
        height: f64,
    },
    /// Sphere centred on the origin.
    Sphere {
        /// Radius, metres.
        radius: f64,
    },
}

/// One solid part of an object.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    /// The primitive.
    pub shape: Shape,
    /// `object <- part` placement.
    pub offset: Pose,
    /// Surface material.
    pub material: Material,
    /// Base colour (sRGB).
    pub color: [u8; 3],
}

/// A ray-surface intersection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the (unit) ray, metres.
    pub distance: f64,
    /// Outward unit surface normal (world frame).
    pub normal: Vector3<f64>,
    /// Material at the hit.
    pub material: Material,
    /// Colour at the hit.
    pub color: [u8; 3],
    /// Index of the object hit in [`World::objects`], `None` for the ground.
    pub object: Option<usize>,
}

/// Planar kinematic state sampled along a trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    /// Position x, world frame, metres.
    pub x: f64,
    /// Position y, world frame, metres.
    pub y: f64,
    /// Heading about +z, radians.
    pub yaw: f64,
    /// Speed along the heading, m/s.
    pub speed: f64,
}

/// States sampled at a fixed period starting at `t0`; queried anywhere by interpolation.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// Time of the first state, ns.
    pub t0: Nanos,
    /// Sampling period, ns.
    pub period_ns: Nanos,
    /// The states.
    pub states: Vec<State>,
}

impl Trajectory {
    /// The interpolated state at `t` (clamped to the sampled span).
    pub fn state_at(&self, t: Nanos) -> State {
        let n = self.states.len();
        assert!(n > 0, "trajectory without states");
        if t <= self.t0 || n == 1 {
            return self.states[0];
        }
        let rel = (t - self.t0) as f64 / self.period_ns as f64;
        let i = rel.floor() as usize;
        if i + 1 >= n {
            return self.states[n - 1];
        }
        let a = rel - i as f64;
        let (s0, s1) = (self.states[i], self.states[i + 1]);
        State {
            x: s0.x + (s1.x - s0.x) * a,
            y: s0.y + (s1.y - s0.y) * a,
            yaw: s0.yaw + wrap_pi(s1.yaw - s0.yaw) * a,
            speed: s0.speed + (s1.speed - s0.speed) * a,
        }
    }

    /// The `world <- object` pose at `t` (z = 0: objects stand on the ground).
    pub fn pose_at(&self, t: Nanos) -> Pose {
        let s = self.state_at(t);
        planar_pose(s.x, s.y, 0.0, s.yaw)
    }

    /// World-frame velocity at `t`, from the interpolated positions (central difference over one
    /// period), so it is consistent with [`Trajectory::pose_at`].
    pub fn velocity_at(&self, t: Nanos) -> Vector3<f64> {
        let h = self.period_ns / 2;
        let (ta, tb) = (t.saturating_sub(h).max(self.t0), t + h);
        let (a, b) = (self.state_at(ta), self.state_at(tb));
        let dt = (tb - ta) as f64 * 1e-9;
        if dt <= 0.0 {
            return Vector3::zeros();
        }
        Vector3::new((b.x - a.x) / dt, (b.y - a.y) / dt, 0.0)
    }

    /// Yaw rate at `t`, rad/s.
    pub fn yaw_rate_at(&self, t: Nanos) -> f64 {
        let h = self.period_ns / 2;
        let (ta, tb) = (t.saturating_sub(h).max(self.t0), t + h);
        let dt = (tb - ta) as f64 * 1e-9;
        if dt <= 0.0 {
            return 0.0;
        }
        wrap_pi(self.state_at(tb).yaw - self.state_at(ta).yaw) / dt
    }
}

/// How an object moves.
#[derive(Debug, Clone, PartialEq)]
pub enum Motion {
    /// Fixed `world <- object` pose.
    Static(Pose),
    /// Moving along a trajectory.
    Moving(Arc<Trajectory>),
}

/// What an object is, for labels and for the sensors' behaviour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectKind {
    /// A labelled agent of a class (moving or parked).
    Agent(Class),
    /// A building.
    Building,
    /// A pole (street light, sign).
    Pole,
    /// A tree.
    Tree,
}

/// One object of the scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    /// What it is.
    pub kind: ObjectKind,
    /// Track id for labelled agents (unique in the segment).
    pub track_id: Option<u64>,
    /// Its solid parts, in the object frame (x forward, y left, z up, origin on the ground).
    pub parts: Vec<Part>,
    /// Full extents (length, width, height) of the label box.
    pub label_size: Vector3<f64>,
    /// How it moves.
    pub motion: Motion,
    /// Radius of a sphere around the object origin containing every part (for culling).
    pub bound_radius: f64,
}

impl Object {
    /// The `world <- object` pose at `t`.
    pub fn pose_at(&self, t: Nanos) -> Pose {
        match &self.motion {
            Motion::Static(p) => *p,
            Motion::Moving(traj) => traj.pose_at(t),
        }
    }

    /// World-frame velocity at `t`.
    pub fn velocity_at(&self, t: Nanos) -> Vector3<f64> {
        match &self.motion {
            Motion::Static(_) => Vector3::zeros(),
            Motion::Moving(traj) => traj.velocity_at(t),
        }
    }

    /// The class, for labelled agents.
    pub fn class(&self) -> Option<Class> {
        match self.kind {
            ObjectKind::Agent(c) => Some(c),
            _ => None,
        }
    }

    /// The ground-truth label box (world frame) at `t`: the label extents standing on the
    /// ground at the object pose, with the object's velocity.
    pub fn label_box(&self, t: Nanos) -> Box3 {
        let pose = self.pose_at(t);
        let center = pose * Point3::new(0.0, 0.0, self.label_size.z / 2.0);
        let yaw = pose.rotation.euler_angles().2;
        Box3::upright(center, self.label_size, yaw, self.velocity_at(t))
    }

    /// The nearest intersection of a world-frame ray with this object at time `t`.
    pub fn raycast(
        &self,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        t: Nanos,
        max_distance: f64,
    ) -> Option<Hit> {
        let pose = self.pose_at(t);
        // Cheap rejection with the bounding sphere.
        let c = Point3::from(pose.translation.vector);
        let oc = c - origin;
        let along = oc.dot(dir);
        let perp2 = oc.norm_squared() - along * along;
        if perp2 > self.bound_radius * self.bound_radius || along + self.bound_radius < 0.0 {
            return None;
        }
        let mut best: Option<Hit> = None;
        for part in &self.parts {
            let to_part = (pose * part.offset).inverse();
            let o = to_part * origin;
            let d = to_part.rotation * dir;
            let limit = best.map_or(max_distance, |h| h.distance);
            if let Some((dist, n_local)) = intersect_shape(&part.shape, &o, &d, limit) {
                best = Some(Hit {
                    distance: dist,
                    normal: (pose.rotation * part.offset.rotation) * n_local,
                    material: part.material,
                    color: part.color,
                    object: None,
                });
            }
        }
        best
    }
}

/// Ray-shape intersection in the shape's local frame: nearest `(distance, outward normal)` with
/// `1e-6 < distance < max_distance`.
pub fn intersect_shape(
    shape: &Shape,
    o: &Point3<f64>,
    d: &Vector3<f64>,
    max_distance: f64,
) -> Option<(f64, Vector3<f64>)> {
    const EPS: f64 = 1e-6;
    match *shape {
        Shape::Cuboid { size } => {
            let h = size / 2.0;
            let (mut t_near, mut t_far) = (f64::NEG_INFINITY, f64::INFINITY);
            let mut axis_near = 0;
            for a in 0..3 {
                if d[a].abs() < 1e-12 {
                    if o[a].abs() > h[a] {
                        return None;
                    }
                    continue;
                }
                let (mut t0, mut t1) = ((-h[a] - o[a]) / d[a], (h[a] - o[a]) / d[a]);
                if t0 > t1 {
                    std::mem::swap(&mut t0, &mut t1);
                }
                if t0 > t_near {
                    t_near = t0;
                    axis_near = a;
                }
                t_far = t_far.min(t1);
                if t_near > t_far {
                    return None;
                }
            }
            if t_near > EPS && t_near < max_distance {
                let mut n = Vector3::zeros();
                n[axis_near] = -d[axis_near].signum();
                Some((t_near, n))
            } else {
                None // origin inside the box or box behind: no visible outer surface
            }
        }
        Shape::Cylinder { radius, height } => {
            let mut best: Option<(f64, Vector3<f64>)> = None;
            // Side wall.
            let a = d.x * d.x + d.y * d.y;
            if a > 1e-12 {
                let b = o.x * d.x + o.y * d.y;
                let c = o.x * o.x + o.y * o.y - radius * radius;
                let disc = b * b - a * c;
                if disc >= 0.0 {
                    let t = (-b - disc.sqrt()) / a;
                    let z = o.z + t * d.z;
                    if t > EPS && t < max_distance && (0.0..=height).contains(&z) {
                        let p = o + d * t;
                        best = Some((t, Vector3::new(p.x, p.y, 0.0) / radius));
                    }
                }
            }
            // Caps.
            if d.z.abs() > 1e-12 {
                for (zc, nz) in [(height, 1.0), (0.0, -1.0)] {
                    let t = (zc - o.z) / d.z;
                    if t > EPS && t < best.map_or(max_distance, |b| b.0) {
                        let p = o + d * t;
                        if p.x * p.x + p.y * p.y <= radius * radius && d.z * nz < 0.0 {
                            best = Some((t, Vector3::new(0.0, 0.0, nz)));
                        }
                    }
                }
            }
            best
        }
        Shape::Sphere { radius } => {
            let b = o.coords.dot(d);
            let c = o.coords.norm_squared() - radius * radius;
            let disc = b * b - c;
            if disc < 0.0 {
                return None;
            }
            let t = -b - disc.sqrt();
            (t > EPS && t < max_distance).then(|| (t, (o + d * t).coords / radius))
        }
    }
}

/// What covers the ground at a point: the road layout, queried by sensors and the renderer.
pub trait GroundMap: Send + Sync {
    /// Material and colour of the ground surface at world `(x, y)`.
    fn surface(&self, x: f64, y: f64) -> (Material, [u8; 3]);
}

/// A simulated world over one segment: the ground, every object, and the ego trajectory.
pub struct World {
    /// The ground surface (plane z = 0).
    pub ground: Box<dyn GroundMap>,
    /// Every object, static clutter and agents.
    pub objects: Vec<Object>,
    /// The ego vehicle's trajectory (`world <- ego`).
    pub ego: Arc<Trajectory>,
}

impl World {
    /// The `world <- ego` pose at `t`.
    pub fn ego_pose(&self, t: Nanos) -> Pose {
        self.ego.pose_at(t)
    }

    /// Nearest hit of a world-frame unit ray with the ground or any object, the scene taken at
    /// time `t`. `candidates` restricts the objects tested (indices into `objects`); `None`
    /// tests all.
    pub fn raycast(
        &self,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        t: Nanos,
        max_distance: f64,
        candidates: Option<&[usize]>,
    ) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        if dir.z < -1e-9 {
            let dist = -origin.z / dir.z;
            if dist > 1e-6 && dist < max_distance {
                let p = origin + dir * dist;
                let (material, color) = self.ground.surface(p.x, p.y);
                best = Some(Hit {
                    distance: dist,
                    normal: Vector3::z(),
                    material,
                    color,
                    object: None,
                });
            }
        }
        let test = |i: usize, best: &mut Option<Hit>| {
            let limit = best.map_or(max_distance, |h| h.distance);
            if let Some(mut h) = self.objects[i].raycast(origin, dir, t, limit) {
                h.object = Some(i);
                *best = Some(h);
            }
        };
        match candidates {
            Some(list) => list.iter().for_each(|&i| test(i, &mut best)),
            None => (0..self.objects.len()).for_each(|i| test(i, &mut best)),
        }
        best
    }

    /// Labelled agents, as `(object index, track id, class)`.
    pub fn agents(&self) -> impl Iterator<Item = (usize, u64, Class)> + '_ {
        self.objects
            .iter()
            .enumerate()
            .filter_map(|(i, o)| Some((i, o.track_id?, o.class()?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Flat;
    impl GroundMap for Flat {
        fn surface(&self, _x: f64, _y: f64) -> (Material, [u8; 3]) {
            (Material::Asphalt, [60, 60, 60])
        }
    }

    fn cube_at(x: f64, y: f64) -> Object {
        Object {
            kind: ObjectKind::Building,
            track_id: None,
            parts: vec![Part {
                shape: Shape::Cuboid {
                    size: Vector3::new(2.0, 2.0, 2.0),
                },
                offset: planar_pose(0.0, 0.0, 1.0, 0.0),
                material: Material::Brick,
                color: [200, 80, 60],
            }],
            label_size: Vector3::new(2.0, 2.0, 2.0),
            motion: Motion::Static(planar_pose(x, y, 0.0, 0.0)),
            bound_radius: 2.0,
        }
    }

    fn world(objects: Vec<Object>) -> World {
        World {
            ground: Box::new(Flat),
            objects,
            ego: Arc::new(Trajectory {
                t0: 0,
                period_ns: 10_000_000,
                states: vec![State {
                    x: 0.0,
                    y: 0.0,
                    yaw: 0.0,
                    speed: 0.0,
                }],
            }),
        }
    }

    #[test]
    fn ray_hits_cube_face_and_ground() {
        let w = world(vec![cube_at(10.0, 0.0)]);
        let o = Point3::new(0.0, 0.0, 1.0);
        let h = w.raycast(&o, &Vector3::x(), 0, 100.0, None).unwrap();
        assert!((h.distance - 9.0).abs() < 1e-9);
        assert_eq!(h.normal, Vector3::new(-1.0, 0.0, 0.0));
        assert_eq!(h.object, Some(0));
        // Straight down: the ground at distance 1.
        let h = w.raycast(&o, &-Vector3::z(), 0, 100.0, None).unwrap();
        assert!((h.distance - 1.0).abs() < 1e-9 && h.object.is_none());
        // Upwards: nothing.
        assert!(w.raycast(&o, &Vector3::z(), 0, 100.0, None).is_none());
    }

    #[test]
    fn cylinder_and_sphere_known_hits() {
        let o = Point3::new(-5.0, 0.0, 1.0);
        let (t, n) = intersect_shape(
            &Shape::Cylinder {
                radius: 0.5,
                height: 3.0,
            },
            &o,
            &Vector3::x(),
            100.0,
        )
        .unwrap();
        assert!((t - 4.5).abs() < 1e-9 && (n - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-9);
        let (t, _) = intersect_shape(
            &Shape::Sphere { radius: 2.0 },
            &Point3::new(-5.0, 0.0, 0.0),
            &Vector3::x(),
            100.0,
        )
        .unwrap();
        assert!((t - 3.0).abs() < 1e-9);
        // Cylinder top cap from above.
        let (t, n) = intersect_shape(
            &Shape::Cylinder {
                radius: 0.5,
                height: 3.0,
            },
            &Point3::new(0.0, 0.0, 10.0),
            &-Vector3::z(),
            100.0,
        )
        .unwrap();
        assert!((t - 7.0).abs() < 1e-9 && n == Vector3::z());
    }

    #[test]
    fn trajectory_interpolates_and_reports_velocity() {
        let traj = Trajectory {
            t0: 0,
            period_ns: 10_000_000,
            states: (0..100)
                .map(|i| State {
                    x: i as f64 * 0.1,
                    y: 0.0,
                    yaw: 0.0,
                    speed: 10.0,
                })
                .collect(),
        };
        let s = traj.state_at(15_000_000);
        assert!((s.x - 0.15).abs() < 1e-12);
        assert!((traj.velocity_at(500_000_000) - Vector3::new(10.0, 0.0, 0.0)).norm() < 1e-9);
    }

    #[test]
    fn yaw_interpolation_wraps() {
        let traj = Trajectory {
            t0: 0,
            period_ns: 10,
            states: vec![
                State {
                    x: 0.0,
                    y: 0.0,
                    yaw: 3.1,
                    speed: 0.0,
                },
                State {
                    x: 0.0,
                    y: 0.0,
                    yaw: -3.1,
                    speed: 0.0,
                },
            ],
        };
        let yaw = traj.state_at(5).yaw;
        // Halfway between 3.1 and -3.1 through ±pi, not through 0.
        assert!((yaw.cos() + 1.0).abs() < 1e-3);
    }
}
