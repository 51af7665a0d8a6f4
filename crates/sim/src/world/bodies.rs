//! Object shapes built from parts: cars, cyclists, pedestrians, buildings, poles, trees.
//!
//! Object frame: x forward, y left, z up, origin on the ground at the centre of the footprint.
//! Agent parts fill their label box (length and width are reached by some part, the top of the
//! highest part is the label height) so the label matches what the sensors see.

use crate::scene::{Material, Part, Shape};
use nalgebra::{Point3, Vector3};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use stalefusion_geom::planar_pose;

/// A body: parts and label extents (length, width, height).
#[derive(Debug, Clone)]
pub(crate) struct Body {
    pub parts: Vec<Part>,
    pub size: Vector3<f64>,
}

fn cuboid(size: [f64; 3], center: [f64; 3], material: Material, color: [u8; 3]) -> Part {
    Part {
        shape: Shape::Cuboid {
            size: Vector3::new(size[0], size[1], size[2]),
        },
        offset: planar_pose(center[0], center[1], center[2], 0.0),
        material,
        color,
    }
}

fn sphere(radius: f64, center: [f64; 3], material: Material, color: [u8; 3]) -> Part {
    Part {
        shape: Shape::Sphere { radius },
        offset: planar_pose(center[0], center[1], center[2], 0.0),
        material,
        color,
    }
}

fn cylinder(radius: f64, height: f64, base: [f64; 3], material: Material, color: [u8; 3]) -> Part {
    Part {
        shape: Shape::Cylinder { radius, height },
        offset: planar_pose(base[0], base[1], base[2], 0.0),
        material,
        color,
    }
}

/// Radius of the sphere about the object origin that holds every part.
pub(crate) fn bound_radius(parts: &[Part]) -> f64 {
    let mut r: f64 = 0.0;
    for p in parts {
        let far = match p.shape {
            Shape::Cuboid { size } => {
                let h = size / 2.0;
                let mut m: f64 = 0.0;
                for k in 0..8 {
                    let c = Point3::new(
                        if k & 1 != 0 { h.x } else { -h.x },
                        if k & 2 != 0 { h.y } else { -h.y },
                        if k & 4 != 0 { h.z } else { -h.z },
                    );
                    m = m.max((p.offset * c).coords.norm());
                }
                m
            }
            Shape::Cylinder { radius, height } => {
                let base = p.offset.translation.vector;
                let top = p.offset * Point3::new(0.0, 0.0, height);
                let horiz = base.xy().norm().max(top.coords.xy().norm()) + radius;
                horiz.hypot(base.z.abs().max(top.z.abs()))
            }
            Shape::Sphere { radius } => p.offset.translation.vector.norm() + radius,
        };
        r = r.max(far);
    }
    // A hair of slack so a ray grazing the outermost point is never culled by rounding.
    r + 1e-6
}

fn jitter(rng: &mut ChaCha8Rng, c: [u8; 3], amount: i32) -> [u8; 3] {
    let d = rng.random_range(-amount..=amount);
    c.map(|v| (v as i32 + d + rng.random_range(-amount / 3..=amount / 3)).clamp(0, 255) as u8)
}

/// A palette colour, jittered.
fn color(rng: &mut ChaCha8Rng, palette: &[([u8; 3], f64)], amount: i32) -> [u8; 3] {
    let c = pick(rng, palette);
    jitter(rng, c, amount)
}

fn pick<T: Copy>(rng: &mut ChaCha8Rng, items: &[(T, f64)]) -> T {
    let total: f64 = items.iter().map(|i| i.1).sum();
    let mut x = rng.random_range(0.0..total);
    for &(item, w) in items {
        if x < w {
            return item;
        }
        x -= w;
    }
    items[items.len() - 1].0
}

const PAINT: [([u8; 3], f64); 10] = [
    ([235, 235, 235], 0.22), // white
    ([25, 25, 28], 0.18),    // black
    ([160, 163, 168], 0.16), // silver
    ([95, 98, 102], 0.12),   // grey
    ([165, 25, 25], 0.09),   // red
    ([30, 60, 140], 0.09),   // blue
    ([20, 35, 70], 0.05),    // dark blue
    ([40, 90, 55], 0.03),    // green
    ([200, 180, 140], 0.03), // beige
    ([230, 160, 20], 0.03),  // yellow
];

/// A car of random type (compact, sedan, SUV, van): wheels, body, glass cabin with a painted
/// roof, retro-reflective number plates front and back. `max_width` caps the width (lane
/// width).
pub(crate) fn car(rng: &mut ChaCha8Rng, max_width: f64) -> Body {
    #[derive(Clone, Copy)]
    enum Kind {
        Compact,
        Sedan,
        Suv,
        Van,
    }
    let kind = pick(
        rng,
        &[
            (Kind::Compact, 0.25),
            (Kind::Sedan, 0.4),
            (Kind::Suv, 0.25),
            (Kind::Van, 0.1),
        ],
    );
    let (l, w, h, cabin_frac): (f64, f64, f64, f64) = match kind {
        Kind::Compact => (
            rng.random_range(3.6..4.1),
            rng.random_range(1.65..1.76),
            rng.random_range(1.42..1.55),
            0.55,
        ),
        Kind::Sedan => (
            rng.random_range(4.2..4.9),
            rng.random_range(1.74..1.88),
            rng.random_range(1.38..1.52),
            0.5,
        ),
        Kind::Suv => (
            rng.random_range(4.4..5.0),
            rng.random_range(1.82..1.98),
            rng.random_range(1.62..1.85),
            0.58,
        ),
        Kind::Van => (
            rng.random_range(4.8..5.4),
            rng.random_range(1.9..2.05),
            rng.random_range(1.9..2.2),
            0.75,
        ),
    };
    let w = w.min(max_width);
    let paint = color(rng, &PAINT, 8);
    let clearance = 0.28;
    let body_h = (h - clearance)
        * if matches!(kind, Kind::Van) {
            0.45
        } else {
            rng.random_range(0.46..0.54)
        };
    let cabin_len = l * cabin_frac;
    let cabin_x = if matches!(kind, Kind::Van) {
        0.08 * l
    } else {
        -l * rng.random_range(0.02..0.1)
    };
    let cabin_bottom = clearance + body_h;
    let roof = 0.06;
    let cabin_h = h - cabin_bottom - roof;
    let glass = jitter(rng, [45, 55, 65], 6);
    let tyre = [22, 22, 24];
    let plate = [235, 235, 225];
    let mut parts = Vec::with_capacity(9);
    // Body spans the full width and (with the plates) the full length.
    let body_len = l - 0.04;
    parts.push(cuboid(
        [body_len, w, body_h],
        [0.0, 0.0, clearance + body_h / 2.0],
        Material::Metal,
        paint,
    ));
    let wheel = 0.62_f64.min(clearance + body_h);
    let wx = l / 2.0 - 0.75;
    for (sx, sy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
        parts.push(cuboid(
            [wheel, 0.24, wheel],
            [sx * wx, sy * (w / 2.0 - 0.13), wheel / 2.0],
            Material::Metal,
            tyre,
        ));
    }
    parts.push(cuboid(
        [cabin_len, w - 0.12, cabin_h],
        [cabin_x, 0.0, cabin_bottom + cabin_h / 2.0],
        Material::Glass,
        glass,
    ));
    parts.push(cuboid(
        [cabin_len - 0.1, w - 0.16, roof],
        [cabin_x, 0.0, h - roof / 2.0],
        Material::Metal,
        paint,
    ));
    for sx in [1.0, -1.0] {
        parts.push(cuboid(
            [0.03, 0.5, 0.12],
            [sx * (l / 2.0 - 0.015), 0.0, clearance + 0.25 * body_h],
            Material::Retroreflector,
            plate,
        ));
    }
    Body {
        parts,
        size: Vector3::new(l, w, h),
    }
}

const CLOTH: [([u8; 3], f64); 9] = [
    ([30, 30, 35], 0.2),
    ([40, 50, 90], 0.18),
    ([90, 90, 95], 0.12),
    ([150, 30, 30], 0.08),
    ([200, 200, 195], 0.1),
    ([60, 90, 50], 0.08),
    ([120, 80, 50], 0.08),
    ([220, 170, 40], 0.06),
    ([90, 40, 110], 0.1),
];

const SKIN: [([u8; 3], f64); 5] = [
    ([240, 200, 170], 0.25),
    ([210, 160, 120], 0.25),
    ([170, 120, 85], 0.2),
    ([120, 80, 55], 0.15),
    ([80, 55, 40], 0.15),
];

/// A bicycle with its rider, or (15 %) a motorcycle with a helmeted rider.
pub(crate) fn cyclist(rng: &mut ChaCha8Rng) -> Body {
    let motorbike = rng.random_bool(0.15);
    let (l, w, h) = if motorbike {
        (
            rng.random_range(1.9..2.2),
            rng.random_range(0.7..0.8),
            rng.random_range(1.45..1.62),
        )
    } else {
        (
            rng.random_range(1.65..1.9),
            rng.random_range(0.55..0.68),
            rng.random_range(1.6..1.85),
        )
    };
    let frame = color(rng, &PAINT, 10);
    let shirt = color(rng, &CLOTH, 10);
    let trousers = color(rng, &CLOTH, 10);
    let skin = color(rng, &SKIN, 6);
    let mut parts = Vec::with_capacity(8);
    let seat = if motorbike { 0.8 } else { 0.9 };
    if motorbike {
        parts.push(cuboid(
            [l, 0.14, 0.66],
            [0.0, 0.0, 0.33],
            Material::Metal,
            [25, 25, 25],
        ));
        parts.push(cuboid(
            [0.55 * l, 0.42, 0.42],
            [0.05 * l, 0.0, 0.55],
            Material::Metal,
            frame,
        ));
    } else {
        // Wheels and frame as one thin slab: what LiDAR sees from the side.
        parts.push(cuboid(
            [l, 0.08, seat],
            [0.0, 0.0, seat / 2.0],
            Material::Metal,
            frame,
        ));
    }
    // Handlebar spans the full width.
    parts.push(cuboid(
        [0.06, w, 0.05],
        [0.3 * l, 0.0, seat + 0.12],
        Material::Metal,
        [40, 40, 40],
    ));
    let head_r = if motorbike { 0.15 } else { 0.11 };
    let torso_top = h - 2.0 * head_r - 0.03;
    let torso_bottom = seat + 0.05;
    let legs_bottom = seat - 0.45;
    parts.push(cuboid(
        [0.36, 0.32, seat + 0.05 - legs_bottom],
        [-0.05 * l, 0.0, (legs_bottom + seat + 0.05) / 2.0],
        Material::Cloth,
        trousers,
    ));
    parts.push(cuboid(
        [0.32, (w - 0.12).min(0.45), torso_top - torso_bottom],
        [0.0, 0.0, (torso_top + torso_bottom) / 2.0],
        Material::Cloth,
        shirt,
    ));
    let head_color = if motorbike {
        color(rng, &PAINT, 10)
    } else {
        skin
    };
    let head_material = if motorbike {
        Material::Metal
    } else {
        Material::Cloth
    };
    parts.push(sphere(
        head_r,
        [0.06 * l, 0.0, h - head_r],
        head_material,
        head_color,
    ));
    parts.push(cuboid(
        [0.02, 0.07, 0.05],
        [-l / 2.0 + 0.01, 0.0, 0.6 * seat],
        Material::Retroreflector,
        [220, 40, 30],
    ));
    Body {
        parts,
        size: Vector3::new(l, w, h),
    }
}

/// A pedestrian (10 % children): legs (apart when `walking`), torso, arms, neck, head.
pub(crate) fn pedestrian(rng: &mut ChaCha8Rng, walking: bool) -> Body {
    let child = rng.random_bool(0.1);
    let (h, w) = if child {
        (rng.random_range(1.1..1.4), rng.random_range(0.4..0.5))
    } else {
        (rng.random_range(1.55..1.95), rng.random_range(0.5..0.66))
    };
    let l = if walking {
        rng.random_range(0.55..0.78) * h / 1.75
    } else {
        rng.random_range(0.3..0.4) * h / 1.75
    };
    let shirt = color(rng, &CLOTH, 12);
    let trousers = color(rng, &CLOTH, 12);
    let skin = color(rng, &SKIN, 6);
    let leg_h = 0.47 * h;
    let torso_top = 0.8 * h;
    let head_r = 0.062 * h;
    let mut parts = Vec::with_capacity(7);
    // Legs: one forward and one back (a stride while walking, feet apart when standing), so
    // the parts span the label length.
    let leg = [0.16_f64.min(l), 0.15, leg_h];
    let lx = l / 2.0 - leg[0] / 2.0;
    parts.push(cuboid(
        leg,
        [lx, 0.09, leg_h / 2.0],
        Material::Cloth,
        trousers,
    ));
    parts.push(cuboid(
        leg,
        [-lx, -0.09, leg_h / 2.0],
        Material::Cloth,
        trousers,
    ));
    parts.push(cuboid(
        [0.24_f64.min(l), w - 0.16, torso_top - leg_h],
        [0.0, 0.0, (torso_top + leg_h) / 2.0],
        Material::Cloth,
        shirt,
    ));
    // Arms at the sides span the full width.
    for sy in [1.0, -1.0] {
        parts.push(cuboid(
            [0.09, 0.08, 0.33 * h],
            [0.0, sy * (w / 2.0 - 0.04), torso_top - 0.165 * h],
            Material::Cloth,
            shirt,
        ));
    }
    parts.push(cylinder(
        0.045 * h / 1.75,
        h - 2.0 * head_r - torso_top + 0.01,
        [0.0, 0.0, torso_top - 0.005],
        Material::Cloth,
        skin,
    ));
    parts.push(sphere(
        head_r,
        [0.0, 0.0, h - head_r],
        Material::Cloth,
        skin,
    ));
    Body {
        parts,
        size: Vector3::new(l, w, h),
    }
}

const WALLS: [([u8; 3], f64); 9] = [
    ([150, 75, 55], 0.18),
    ([172, 98, 72], 0.14),
    ([118, 60, 46], 0.1),
    ([196, 176, 146], 0.12),
    ([205, 200, 190], 0.12),
    ([140, 132, 122], 0.1),
    ([108, 104, 100], 0.08),
    ([182, 124, 92], 0.08),
    ([225, 215, 180], 0.08),
];

/// A building of footprint `frontage x depth` and `height`, its street face at local +y, with
/// glass window bands on the street face (one per floor, up to 10).
pub(crate) fn building(rng: &mut ChaCha8Rng, frontage: f64, depth: f64, height: f64) -> Body {
    let wall = color(rng, &WALLS, 10);
    let glass = jitter(rng, [55, 72, 92], 10);
    let mut parts = vec![cuboid(
        [frontage, depth, height],
        [0.0, 0.0, height / 2.0],
        Material::Brick,
        wall,
    )];
    let floor_h = rng.random_range(3.0..3.6);
    let band_h = rng.random_range(1.1..1.7_f64).min(floor_h - 0.6);
    let floors = ((height - 0.8) / floor_h).floor().clamp(0.0, 10.0) as usize;
    if frontage > 4.0 {
        for f in 0..floors {
            let z = f as f64 * floor_h + floor_h * 0.55;
            if z + band_h / 2.0 > height - 0.3 {
                break;
            }
            // 10 cm thick, half sunk into the wall so it shows 5 cm proud of the facade.
            parts.push(cuboid(
                [frontage - 1.2, 0.1, band_h],
                [0.0, depth / 2.0, z],
                Material::Glass,
                glass,
            ));
        }
    }
    Body {
        parts,
        size: Vector3::new(frontage, depth, height),
    }
}

/// A street light (arm with a lamp head towards local +x; the flag is `true`) or (40 %) a sign
/// pole with a retro-reflective plate facing along local x.
pub(crate) fn pole(rng: &mut ChaCha8Rng) -> (Body, bool) {
    let grey = jitter(rng, [120, 122, 125], 12);
    if rng.random_bool(0.6) {
        let r = rng.random_range(0.08..0.14);
        let h = rng.random_range(4.5..8.0);
        let parts = vec![
            cylinder(r, h, [0.0, 0.0, 0.0], Material::Metal, grey),
            cuboid(
                [1.0, 0.28, 0.18],
                [0.5, 0.0, h - 0.09],
                Material::Metal,
                grey,
            ),
        ];
        (
            Body {
                parts,
                size: Vector3::new(1.0 + r, 2.0 * r, h),
            },
            true,
        )
    } else {
        let r = rng.random_range(0.04..0.07);
        let h = rng.random_range(2.6..3.3);
        let sign = color(
            rng,
            &[
                ([230, 230, 230], 0.4),
                ([30, 80, 170], 0.3),
                ([200, 30, 30], 0.3),
            ],
            8,
        );
        let parts = vec![
            cylinder(r, h, [0.0, 0.0, 0.0], Material::Metal, grey),
            cuboid(
                [0.05, 0.6, 0.6],
                [0.0, 0.0, h - 0.3],
                Material::Retroreflector,
                sign,
            ),
        ];
        (
            Body {
                parts,
                size: Vector3::new(0.1, 0.6, h),
            },
            false,
        )
    }
}

/// A traffic signal: a pole with a dark signal head box on top.
pub(crate) fn signal_pole(rng: &mut ChaCha8Rng) -> Body {
    let h = rng.random_range(3.2..3.8);
    let parts = vec![
        cylinder(0.1, h, [0.0, 0.0, 0.0], Material::Metal, [70, 72, 70]),
        cuboid(
            [0.32, 0.32, 0.95],
            [0.0, 0.0, h + 0.475],
            Material::Metal,
            [25, 27, 25],
        ),
    ];
    Body {
        parts,
        size: Vector3::new(0.32, 0.32, h + 0.95),
    }
}

/// A tree: a bark trunk and one or two foliage spheres.
pub(crate) fn tree(rng: &mut ChaCha8Rng) -> Body {
    let trunk_r = rng.random_range(0.12..0.28);
    let trunk_h = rng.random_range(1.8..3.5);
    let crown_r = rng.random_range(1.3..2.6);
    let bark = jitter(rng, [88, 64, 44], 10);
    let leaves = color(
        rng,
        &[
            ([48, 92, 38], 0.5),
            ([70, 110, 45], 0.3),
            ([35, 70, 40], 0.2),
        ],
        12,
    );
    let crown_z = trunk_h + 0.6 * crown_r;
    let mut parts = vec![
        cylinder(
            trunk_r,
            trunk_h + 0.3 * crown_r,
            [0.0, 0.0, 0.0],
            Material::Bark,
            bark,
        ),
        sphere(crown_r, [0.0, 0.0, crown_z], Material::Foliage, leaves),
    ];
    let mut top = crown_z + crown_r;
    if rng.random_bool(0.4) {
        let r2 = 0.7 * crown_r;
        let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let c = [
            0.5 * crown_r * a.cos(),
            0.5 * crown_r * a.sin(),
            crown_z + 0.5 * crown_r,
        ];
        top = top.max(c[2] + r2);
        parts.push(sphere(r2, c, Material::Foliage, jitter(rng, leaves, 8)));
    }
    Body {
        parts,
        size: Vector3::new(2.0 * crown_r, 2.0 * crown_r, top),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::intersect_shape;
    use rand::SeedableRng;

    /// Every part lies inside the label box (with a hair of slack) and the box's extremes are
    /// reached: probe rays from outside hit something near each face's centre region.
    #[test]
    fn agent_parts_fill_their_label_box() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for k in 0..60 {
            let body = match k % 3 {
                0 => car(&mut rng, 3.0),
                1 => cyclist(&mut rng),
                _ => pedestrian(&mut rng, k % 2 == 0),
            };
            let h = body.size / 2.0;
            let mut max = Vector3::<f64>::zeros();
            let mut top: f64 = 0.0;
            for p in &body.parts {
                let (lo, hi) = match p.shape {
                    Shape::Cuboid { size } => {
                        let c = p.offset.translation.vector;
                        (c - size / 2.0, c + size / 2.0)
                    }
                    Shape::Sphere { radius } => {
                        let c = p.offset.translation.vector;
                        (c.add_scalar(-radius), c.add_scalar(radius))
                    }
                    Shape::Cylinder { radius, height } => {
                        let c = p.offset.translation.vector;
                        (
                            Vector3::new(c.x - radius, c.y - radius, c.z),
                            Vector3::new(c.x + radius, c.y + radius, c.z + height),
                        )
                    }
                };
                assert!(
                    lo.x >= -h.x - 1e-9 && hi.x <= h.x + 1e-9,
                    "part outside length: {k} {p:?}"
                );
                assert!(
                    lo.y >= -h.y - 1e-9 && hi.y <= h.y + 1e-9,
                    "part outside width: {k} {p:?}"
                );
                assert!(
                    lo.z >= -1e-9 && hi.z <= body.size.z + 1e-9,
                    "part outside height: {k} {p:?}"
                );
                max.x = max.x.max(hi.x).max(-lo.x);
                max.y = max.y.max(hi.y).max(-lo.y);
                top = top.max(hi.z);
            }
            assert!(
                (max.x - h.x).abs() < 1e-9 && (max.y - h.y).abs() < 1e-9,
                "{k}: {max:?} vs {h:?}"
            );
            assert!(
                (top - body.size.z).abs() < 1e-9,
                "{k}: top {top} vs {}",
                body.size.z
            );
            // bound_radius covers every part: a ray from far away hitting any part hits within
            // the sphere.
            let r = bound_radius(&body.parts);
            for p in &body.parts {
                let o = Point3::new(30.0, 0.3, 0.8);
                let inv = p.offset.inverse();
                let target = p.offset.translation.vector + Vector3::new(0.0, 0.0, 0.01);
                let d = (Point3::from(target) - o).normalize();
                if let Some((t, _)) =
                    intersect_shape(&p.shape, &(inv * o), &(inv.rotation * d), 100.0)
                {
                    assert!((o + d * t).coords.norm() <= r + 1e-9);
                }
            }
        }
    }

    #[test]
    fn label_sizes_are_realistic() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for _ in 0..200 {
            let c = car(&mut rng, 3.5).size;
            assert!(
                (3.5..5.5).contains(&c.x) && (1.6..2.1).contains(&c.y) && (1.3..2.3).contains(&c.z),
                "{c:?}"
            );
            let b = cyclist(&mut rng).size;
            assert!(
                (1.6..2.3).contains(&b.x)
                    && (0.5..0.85).contains(&b.y)
                    && (1.4..1.9).contains(&b.z),
                "{b:?}"
            );
            let p = pedestrian(&mut rng, true).size;
            assert!(
                (0.3..0.9).contains(&p.x)
                    && (0.35..0.7).contains(&p.y)
                    && (1.0..2.0).contains(&p.z),
                "{p:?}"
            );
        }
    }
}
