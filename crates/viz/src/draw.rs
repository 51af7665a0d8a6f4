//! Drawing on camera images: points, lines, projected 3D boxes, a colour map.

use image::{Rgb, RgbImage};
use nalgebra::Point3;
use stalefusion_geom::camera::MIN_DEPTH;
use stalefusion_geom::{Box2, Box3, CameraModel};

/// The "turbo" colour map (Google, 2019), polynomial approximation; `x` in 0..1.
pub fn turbo(x: f64) -> [u8; 3] {
    let x = x.clamp(0.0, 1.0);
    let r = 0.13572138
        + x * (4.61539260
            + x * (-42.66032258 + x * (132.13108234 + x * (-152.94239396 + x * 59.28637943))));
    let g = 0.09140261
        + x * (2.19418839
            + x * (4.84296658 + x * (-14.18503333 + x * (4.27729857 + x * 2.82956604))));
    let b = 0.10667330
        + x * (12.64194608
            + x * (-60.58204836 + x * (110.36276771 + x * (-89.90310912 + x * 27.34824973))));
    let c = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    [c(r), c(g), c(b)]
}

/// Colour for class index 0 (Car), 1 (Cyc), 2 (Ped).
pub fn class_color(index: usize) -> [u8; 3] {
    match index {
        0 => [255, 200, 0],
        1 => [0, 230, 255],
        _ => [255, 60, 200],
    }
}

/// A filled disc of `radius` pixels at `(u, v)`.
pub fn draw_point(img: &mut RgbImage, u: f64, v: f64, radius: f64, color: [u8; 3]) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let r = radius.max(0.5);
    let (x0, x1) = ((u - r).floor() as i64, (u + r).ceil() as i64);
    let (y0, y1) = ((v - r).floor() as i64, (v + r).ceil() as i64);
    for y in y0.max(0)..y1.min(h) {
        for x in x0.max(0)..x1.min(w) {
            let (dx, dy) = (x as f64 + 0.5 - u, y as f64 + 0.5 - v);
            if dx * dx + dy * dy <= r * r {
                img.put_pixel(x as u32, y as u32, Rgb(color));
            }
        }
    }
}

/// A line segment (pixel coordinates), clipped to the image.
pub fn draw_line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), color: [u8; 3]) {
    let (w, h) = (img.width() as f64, img.height() as f64);
    let Some((a, b)) = clip_segment(a, b, w, h) else {
        return;
    };
    let steps = (b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil().max(1.0) as usize;
    for i in 0..=steps {
        let s = i as f64 / steps as f64;
        let (x, y) = (a.0 + (b.0 - a.0) * s, a.1 + (b.1 - a.1) * s);
        if x >= 0.0 && y >= 0.0 && x < w && y < h {
            img.put_pixel(x as u32, y as u32, Rgb(color));
        }
    }
}

/// Liang-Barsky clipping of a segment to `[0, w) x [0, h)`.
fn clip_segment(a: (f64, f64), b: (f64, f64), w: f64, h: f64) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    let max = (w - 1e-6, h - 1e-6);
    for (p, q) in [(-dx, a.0), (dx, max.0 - a.0), (-dy, a.1), (dy, max.1 - a.1)] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    (t0 <= t1).then_some((
        (a.0 + t0 * dx, a.1 + t0 * dy),
        (a.0 + t1 * dx, a.1 + t1 * dy),
    ))
}

/// The wireframe of a camera-frame 3D box, each edge clipped at the near plane.
pub fn draw_box3(img: &mut RgbImage, camera: &CameraModel, b: &Box3, color: [u8; 3]) {
    let corners = b.corners();
    for (i, j) in Box3::EDGES {
        let (mut p, mut q) = (corners[i], corners[j]);
        if p.z < MIN_DEPTH && q.z < MIN_DEPTH {
            continue;
        }
        let clip = |a: Point3<f64>, b: Point3<f64>| {
            let s = (MIN_DEPTH - a.z) / (b.z - a.z);
            let mut c = a + (b - a) * s;
            c.z = MIN_DEPTH;
            c
        };
        if p.z < MIN_DEPTH {
            p = clip(p, q);
        } else if q.z < MIN_DEPTH {
            q = clip(q, p);
        }
        if let (Ok(a), Ok(b)) = (camera.project_unbounded(&p), camera.project_unbounded(&q)) {
            draw_line(img, a, b, color);
        }
    }
}

/// The outline of a 2D box.
pub fn draw_box2(img: &mut RgbImage, b: &Box2, color: [u8; 3]) {
    let c = [(b.x1, b.y1), (b.x2, b.y1), (b.x2, b.y2), (b.x1, b.y2)];
    for i in 0..4 {
        draw_line(img, c[i], c[(i + 1) % 4], color);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    #[test]
    fn turbo_endpoints() {
        let lo = turbo(0.15);
        let hi = turbo(0.9);
        assert!(lo[2] > lo[0], "low end is blue-ish: {lo:?}");
        assert!(hi[0] > hi[2], "high end is red-ish: {hi:?}");
    }

    #[test]
    fn line_is_clipped_and_drawn() {
        let mut img = RgbImage::new(10, 10);
        draw_line(&mut img, (-5.0, 5.5), (20.0, 5.5), [255, 0, 0]);
        for x in 0..10 {
            assert_eq!(img.get_pixel(x, 5).0, [255, 0, 0]);
        }
        assert_eq!(img.get_pixel(3, 3).0, [0, 0, 0]);
        // Entirely outside: nothing drawn, no panic.
        draw_line(&mut img, (-5.0, -5.0), (-1.0, -9.0), [0, 255, 0]);
    }

    #[test]
    fn box_wireframe_lands_on_projected_corners() {
        let cam = CameraModel::from_fov(200, 100, std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        let b = Box3 {
            center: Point3::new(0.0, 0.0, 10.0),
            size: Vector3::new(2.0, 2.0, 2.0),
            rotation: UnitQuaternion::identity(),
            velocity: Vector3::zeros(),
        };
        let mut img = RgbImage::new(200, 100);
        draw_box3(&mut img, &cam, &b, [0, 255, 0]);
        // Near-face top-left corner at (100 - 100/9, 50 - 100/9).
        let (u, v) = (100.0 - 100.0 / 9.0, 50.0 - 100.0 / 9.0);
        assert_eq!(img.get_pixel(u as u32, v as u32).0, [0, 255, 0]);
        assert_eq!(img.get_pixel(100, 50).0, [0, 0, 0]);
    }
}
