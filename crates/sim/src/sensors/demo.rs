//! A small synthetic street, independent of the procedural world generator: the fixed scene of
//! the sensor benchmarks and a quick way to look at the sensor models.

use crate::scene::{
    GroundMap, Material, Motion, Object, ObjectKind, Part, Shape, State, Trajectory, World,
};
use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use stalefusion_geom::{Class, Nanos, planar_pose};
use std::sync::Arc;

/// A straight road along world x: four 3.5 m lanes (|y| < 7), dashed centre and lane lines,
/// concrete sidewalks to |y| = 10, grass beyond.
pub struct DemoGround;

impl GroundMap for DemoGround {
    fn surface(&self, x: f64, y: f64) -> (Material, [u8; 3]) {
        let ay = y.abs();
        if ay < 7.0 {
            let on_line = [0.0, 3.5].iter().any(|&l| (ay - l).abs() < 0.08);
            let dashed = ay > 0.5 || x.rem_euclid(6.0) < 3.0;
            if on_line && dashed {
                (Material::LaneMarking, [225, 225, 215])
            } else {
                (Material::Asphalt, [72, 72, 76])
            }
        } else if ay < 10.0 {
            (Material::Concrete, [150, 148, 140])
        } else {
            (Material::Grass, [70, 110, 50])
        }
    }
}

fn part(shape: Shape, offset: Isometry3<f64>, material: Material, color: [u8; 3]) -> Part {
    Part {
        shape,
        offset,
        material,
        color,
    }
}

fn cuboid(x: f64, y: f64, z: f64) -> Shape {
    Shape::Cuboid {
        size: Vector3::new(x, y, z),
    }
}

/// A straight constant-speed trajectory over `[0, span_s]`, 10 ms samples.
fn straight(x0: f64, y0: f64, yaw: f64, speed: f64, span_s: f64) -> Arc<Trajectory> {
    let n = (span_s / 0.01).ceil() as usize + 1;
    let (c, s) = (yaw.cos(), yaw.sin());
    Arc::new(Trajectory {
        t0: 0,
        period_ns: 10_000_000,
        states: (0..n)
            .map(|i| {
                let t = i as f64 * 0.01;
                State {
                    x: x0 + c * speed * t,
                    y: y0 + s * speed * t,
                    yaw,
                    speed,
                }
            })
            .collect(),
    })
}

fn car(rng: &mut ChaCha8Rng, motion: Motion) -> Object {
    let (l, w) = (rng.random_range(4.0..4.8), rng.random_range(1.7..1.9));
    let colors = [
        [180, 30, 30],
        [30, 60, 150],
        [200, 200, 205],
        [30, 30, 32],
        [90, 90, 95],
        [20, 110, 60],
    ];
    let color = colors[rng.random_range(0..colors.len())];
    let wheel = |x: f64, y: f64| {
        let offset = Isometry3::from_parts(
            Vector3::new(x, y, 0.33).into(),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2),
        );
        // A vertical cylinder turned about x: its axis now runs along y, from y to y - 0.22.
        part(
            Shape::Cylinder {
                radius: 0.33,
                height: 0.22,
            },
            offset,
            Material::Cloth,
            [25, 25, 25],
        )
    };
    let parts = vec![
        part(
            cuboid(l, w, 0.8),
            planar_pose(0.0, 0.0, 0.75, 0.0),
            Material::Metal,
            color,
        ),
        part(
            cuboid(l * 0.5, w * 0.9, 0.55),
            planar_pose(-0.2, 0.0, 1.42, 0.0),
            Material::Glass,
            [60, 70, 85],
        ),
        wheel(l * 0.32, w / 2.0 + 0.02),
        wheel(-l * 0.32, w / 2.0 + 0.02),
        wheel(l * 0.32, -w / 2.0 + 0.2),
        wheel(-l * 0.32, -w / 2.0 + 0.2),
    ];
    Object {
        kind: ObjectKind::Agent(Class::Car),
        track_id: None,
        parts,
        label_size: Vector3::new(l, w, 1.7),
        motion,
        bound_radius: (l / 2.0).hypot(w / 2.0).hypot(1.7),
    }
}

fn pedestrian(motion: Motion, color: [u8; 3]) -> Object {
    Object {
        kind: ObjectKind::Agent(Class::Ped),
        track_id: None,
        parts: vec![
            part(
                Shape::Cylinder {
                    radius: 0.2,
                    height: 1.5,
                },
                planar_pose(0.0, 0.0, 0.0, 0.0),
                Material::Cloth,
                color,
            ),
            part(
                Shape::Sphere { radius: 0.12 },
                planar_pose(0.0, 0.0, 1.62, 0.0),
                Material::Cloth,
                [200, 160, 130],
            ),
        ],
        label_size: Vector3::new(0.5, 0.5, 1.75),
        motion,
        bound_radius: 1.8,
    }
}

fn cyclist(motion: Motion) -> Object {
    Object {
        kind: ObjectKind::Agent(Class::Cyc),
        track_id: None,
        parts: vec![
            part(
                cuboid(1.7, 0.15, 0.6),
                planar_pose(0.0, 0.0, 0.5, 0.0),
                Material::Metal,
                [40, 40, 40],
            ),
            part(
                Shape::Cylinder {
                    radius: 0.2,
                    height: 0.75,
                },
                planar_pose(0.0, 0.0, 0.85, 0.0),
                Material::Cloth,
                [220, 180, 40],
            ),
            part(
                Shape::Sphere { radius: 0.13 },
                planar_pose(0.0, 0.0, 1.72, 0.0),
                Material::Cloth,
                [240, 240, 240],
            ),
        ],
        label_size: Vector3::new(1.8, 0.6, 1.85),
        motion,
        bound_radius: 2.0,
    }
}

/// Buildings along one side of the street (`side` = -1 right, +1 left).
fn buildings(rng: &mut ChaCha8Rng, side: f64, objects: &mut Vec<Object>) {
    let mut x = -100.0;
    while x < 300.0 {
        let (l, d, h) = (
            rng.random_range(10.0..16.0),
            rng.random_range(8.0..14.0),
            rng.random_range(6.0..24.0),
        );
        let colors = [
            [150, 80, 60],
            [190, 180, 160],
            [120, 120, 125],
            [170, 140, 100],
        ];
        let color = colors[rng.random_range(0..colors.len())];
        objects.push(Object {
            kind: ObjectKind::Building,
            track_id: None,
            parts: vec![part(
                cuboid(l, d, h),
                planar_pose(0.0, 0.0, h / 2.0, 0.0),
                Material::Brick,
                color,
            )],
            label_size: Vector3::new(l, d, h),
            motion: Motion::Static(planar_pose(x + l / 2.0, side * (12.0 + d / 2.0), 0.0, 0.0)),
            bound_radius: (l / 2.0).hypot(d / 2.0).hypot(h),
        });
        x += l + rng.random_range(2.0..8.0);
    }
}

/// Street lights every 25 m along one side, and trees between them.
fn lights_and_trees(rng: &mut ChaCha8Rng, side: f64, objects: &mut Vec<Object>) {
    for i in 0..16 {
        let x = -100.0 + i as f64 * 25.0;
        objects.push(Object {
            kind: ObjectKind::Pole,
            track_id: None,
            parts: vec![part(
                Shape::Cylinder {
                    radius: 0.12,
                    height: 7.0,
                },
                planar_pose(0.0, 0.0, 0.0, 0.0),
                Material::Metal,
                [110, 110, 115],
            )],
            label_size: Vector3::new(0.24, 0.24, 7.0),
            motion: Motion::Static(planar_pose(x, side * 8.0, 0.0, 0.0)),
            bound_radius: 7.0,
        });
        let r = rng.random_range(1.5..2.5);
        objects.push(Object {
            kind: ObjectKind::Tree,
            track_id: None,
            parts: vec![
                part(
                    Shape::Cylinder {
                        radius: 0.2,
                        height: 3.0,
                    },
                    planar_pose(0.0, 0.0, 0.0, 0.0),
                    Material::Bark,
                    [90, 60, 40],
                ),
                part(
                    Shape::Sphere { radius: r },
                    planar_pose(0.0, 0.0, 3.0 + r * 0.8, 0.0),
                    Material::Foliage,
                    [50, 120, 40],
                ),
            ],
            label_size: Vector3::new(2.0 * r, 2.0 * r, 3.0 + 1.8 * r),
            motion: Motion::Static(planar_pose(x + 12.5, side * 9.0, 0.0, 0.0)),
            bound_radius: 3.0 + 2.0 * r,
        });
    }
}

/// Parked cars along one kerb and moving traffic in one lane: the ego's lane (y = -1.75)
/// flows at the ego's 10 m/s, the oncoming lane (y = +1.75) at random speeds.
fn cars(rng: &mut ChaCha8Rng, side: f64, span: f64, objects: &mut Vec<Object>) {
    for i in 0..14 {
        let x = -60.0 + i as f64 * 22.0 + rng.random_range(-3.0..3.0);
        let yaw = if side > 0.0 {
            0.0
        } else {
            std::f64::consts::PI
        };
        objects.push(car(
            rng,
            Motion::Static(planar_pose(x, side * 6.0, 0.0, yaw)),
        ));
    }
    // Moving traffic: the ego's lane (y = -1.75) flows at the ego's 10 m/s, the oncoming
    // lane (y = +1.75) at random speeds.
    for i in 0..12 {
        let x = -85.0 + i as f64 * 30.0 + rng.random_range(-5.0..5.0);
        if side < 0.0 && x.abs() < 12.0 {
            continue; // keep the ego's own spot free
        }
        let (yaw, lane, speed) = if side < 0.0 {
            (0.0, -1.75, 10.0)
        } else {
            (std::f64::consts::PI, 1.75, rng.random_range(5.0..15.0))
        };
        objects.push(car(
            rng,
            Motion::Moving(straight(x, lane, yaw, speed, span)),
        ));
    }
}

/// Cyclists near one kerb and pedestrians on its sidewalk (some crossing).
fn vulnerable(rng: &mut ChaCha8Rng, side: f64, span: f64, objects: &mut Vec<Object>) {
    for i in 0..5 {
        let x = -40.0 + i as f64 * 60.0;
        let yaw = if side < 0.0 {
            0.0
        } else {
            std::f64::consts::PI
        };
        objects.push(cyclist(Motion::Moving(straight(
            x,
            side * 4.4,
            yaw,
            rng.random_range(2.0..7.0),
            span,
        ))));
    }
    for i in 0..10 {
        let x = -50.0 + i as f64 * 30.0 + rng.random_range(-4.0..4.0);
        let crossing = i % 4 == 0;
        let yaw = if crossing {
            -side * std::f64::consts::FRAC_PI_2
        } else {
            rng.random_range(-3.1..3.1)
        };
        let speed = if crossing {
            1.4
        } else {
            rng.random_range(0.0..2.0)
        };
        let y = side * if crossing { 9.5 } else { 8.5 };
        objects.push(pedestrian(
            Motion::Moving(straight(x, y, yaw, speed, span)),
            [rng.random_range(20..220), 60, rng.random_range(20..220)],
        ));
    }
}

/// The demo street: buildings along both sides, street lights, trees, parked and moving cars,
/// cyclists and pedestrians — about 200 objects over x in [-100, 300] m — and the ego driving
/// along the road at 10 m/s from x = 0, all over `[0, span_s]` seconds.
pub fn demo_world(seed: u64, span_s: f64) -> World {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut objects = Vec::new();
    let span = span_s.max(0.1);
    // Per side, in this order (the draws from `rng` follow it).
    for side in [-1.0f64, 1.0] {
        buildings(&mut rng, side, &mut objects);
        lights_and_trees(&mut rng, side, &mut objects);
        cars(&mut rng, side, span, &mut objects);
        vulnerable(&mut rng, side, span, &mut objects);
    }
    // Track ids for the agents, in order.
    let agents = objects
        .iter_mut()
        .filter(|o| matches!(o.kind, ObjectKind::Agent(_)));
    for (id, obj) in (1..).zip(agents) {
        obj.track_id = Some(id);
    }
    World {
        ground: Box::new(DemoGround),
        objects,
        ego: straight(0.0, -1.75, 0.0, 10.0, span),
    }
}

/// The time of the demo world's instants used by the benchmarks: mid-span.
pub fn demo_time(span_s: f64) -> Nanos {
    (span_s.max(0.1) * 0.5e9) as Nanos
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensors::{default_rig, render_image, simulate_scan, simulate_sweep};

    #[test]
    fn demo_world_has_about_two_hundred_objects_and_sensors_see_them() {
        let w = demo_world(1, 2.0);
        assert!((150..260).contains(&w.objects.len()), "{}", w.objects.len());
        let (lidars, cameras, radars) = default_rig();
        let t = demo_time(2.0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let lidar = &lidars[0];
        let sweep = simulate_sweep(&w, lidar, &lidar.mount.pose(), t, &mut rng);
        assert!(sweep.points.len() > 15_000, "{}", sweep.points.len());
        let radar = &radars[0];
        let scan = simulate_scan(&w, radar, &radar.mount.pose(), t, &mut rng);
        assert!(scan.points.len() > 5, "{}", scan.points.len());
        let cam = &cameras[0];
        let img = render_image(&w, cam, &cam.mount.camera_pose(), t, &mut rng);
        let seen = img.object_ids.iter().filter(|&&i| i >= 0).count();
        assert!(seen > 384 * 192 / 10, "{seen}");
    }
}
