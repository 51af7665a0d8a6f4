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
