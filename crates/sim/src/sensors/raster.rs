//! Triangle meshes of the scene's parts and a z-buffered scanline rasterizer writing a
//! G-buffer (inverse depth, object, face, face-space texture coordinates). The camera shades
//! the G-buffer afterwards, so hidden fragments cost no shading.

use crate::num::{iceil, ifloor};
use crate::scene::{Part, Shape};
use nalgebra::{Point3, Vector3};
use std::f64::consts::TAU;
use std::sync::LazyLock;

/// Segments around a cylinder.
const CYL_SEGMENTS: usize = 12;
/// Slices (longitude) and stacks (latitude) of a sphere.
const SPHERE_SLICES: usize = 12;
const SPHERE_STACKS: usize = 7;

/// `(cos, sin)` of the cylinder segment boundaries, `CYL_SEGMENTS + 1` entries.
static RING: LazyLock<Vec<(f64, f64)>> = LazyLock::new(|| {
    (0..=CYL_SEGMENTS)
        .map(|i| {
            let (s, c) = (TAU * i as f64 / CYL_SEGMENTS as f64).sin_cos();
            (c, s)
        })
        .collect()
});

/// Unit directions of the sphere's latitude-longitude grid with their (longitude, latitude),
/// row-major over `(SPHERE_STACKS + 1) x (SPHERE_SLICES + 1)`.
static SPHERE_GRID: LazyLock<Vec<(Vector3<f64>, f64, f64)>> = LazyLock::new(|| {
    let mut g = Vec::new();
    for j in 0..=SPHERE_STACKS {
        for i in 0..=SPHERE_SLICES {
            let lon = TAU * i as f64 / SPHERE_SLICES as f64;
            let lat = std::f64::consts::PI * (j as f64 / SPHERE_STACKS as f64 - 0.5);
            let d = Vector3::new(lat.cos() * lon.cos(), lat.cos() * lon.sin(), lat.sin());
            g.push((d, lon, lat));
        }
    }
    g
});

/// A mesh vertex: object-frame position and face-space texture coordinates in metres.
#[derive(Debug, Clone, Copy)]
pub struct Vertex {
    pub p: Point3<f64>,
    pub s: f64,
    pub t: f64,
}

/// A triangle: vertex indices, the face it belongs to, its outward geometric normal (object
/// frame; zero when degenerate).
#[derive(Debug, Clone, Copy)]
pub struct Tri {
    pub v: [u32; 3],
    pub face: u32,
    pub normal: Vector3<f64>,
}

/// A face: the surface of one part under one texture orientation. `vertical` marks walls
/// (texture `t` is height above the object's ground).
#[derive(Debug, Clone, Copy)]
pub struct Face {
    pub part: u32,
    pub vertical: bool,
}

/// The triangle mesh of a whole object, in the object frame.
#[derive(Debug, Clone, Default)]
pub struct Mesh {
    pub verts: Vec<Vertex>,
    pub tris: Vec<Tri>,
    pub faces: Vec<Face>,
}

impl Mesh {
    /// Appends the mesh of one part (placed by its offset).
    pub fn add_part(&mut self, part_index: usize, part: &Part) {
        let off = part.offset;
        let part_index = part_index as u32;
        match part.shape {
            Shape::Cuboid { size } => {
                let h = size / 2.0;
                // For each axis and sign: the face's normal and its two in-plane axes.
                for axis in 0..3 {
                    for sign in [-1.0, 1.0] {
                        let mut n = Vector3::zeros();
                        n[axis] = sign;
                        let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
                        let n_obj = off.rotation * n;
                        let vertical = n_obj.z.abs() < 0.5;
                        let face = self.push_face(part_index, vertical);
                        let base = self.verts.len() as u32;
                        for (ca, cb) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                            let mut l = Vector3::zeros();
                            l[axis] = sign * h[axis];
                            l[a] = ca * h[a];
                            l[b] = cb * h[b];
                            let p = off * Point3::from(l);
                            // Walls: s runs along the horizontal in-plane axis, t is height;
                            // roofs and floors: the two in-plane axes.
                            let (s, t) = if vertical {
                                let horiz = if (off.rotation * unit(a)).z.abs() < 0.5 {
                                    a
                                } else {
                                    b
                                };
                                (l[horiz] + h[horiz], p.z)
                            } else {
                                (l[a] + h[a], l[b] + h[b])
                            };
                            self.verts.push(Vertex { p, s, t });
                        }
                        self.quad(base, face, n_obj);
                    }
                }
            }
            Shape::Cylinder { radius, height } => {
                // Radius that keeps the polygon's area equal to the circle's, so silhouettes
                // match the ray-cast cylinder on average.
                let n = CYL_SEGMENTS;
                let r = radius * ((TAU / n as f64) / (TAU / n as f64).sin()).sqrt();
                let side = self.push_face(part_index, true);
                let ring = &*RING;
                for i in 0..n {
                    let base = self.verts.len() as u32;
                    for (k, z) in [(i, 0.0), (i + 1, 0.0), (i + 1, height), (i, height)] {
                        let (c, s) = ring[k];
                        let p = off * Point3::new(r * c, r * s, z);
                        let a = TAU * k as f64 / n as f64;
                        self.verts.push(Vertex {
                            p,
                            s: a * radius,
                            t: p.z,
                        });
                    }
                    let (c0, s0) = ring[i];
                    let (c1, s1) = ring[i + 1];
                    self.quad(
                        base,
                        side,
                        off.rotation * Vector3::new(c0 + c1, s0 + s1, 0.0),
                    );
                }
                for (z, nz) in [(height, 1.0), (0.0, -1.0)] {
                    let nrm = off.rotation * Vector3::new(0.0, 0.0, nz);
                    let cap = self.push_face(part_index, false);
                    let center = self.verts.len() as u32;
                    self.verts.push(Vertex {
                        p: off * Point3::new(0.0, 0.0, z),
                        s: 0.0,
                        t: 0.0,
                    });
                    for &(c, s) in &ring[..n] {
                        let (x, y) = (r * c, r * s);
                        self.verts.push(Vertex {
                            p: off * Point3::new(x, y, z),
                            s: x,
                            t: y,
                        });
                    }
                    for i in 0..n as u32 {
                        let (a, b) = (center + 1 + i, center + 1 + (i + 1) % n as u32);
                        self.tri([center, a, b], cap, nrm);
                    }
                }
            }
            Shape::Sphere { radius } => {
                let (ns, nt) = (SPHERE_SLICES, SPHERE_STACKS);
                // Scaled so the low-poly sphere's volume roughly matches the true one.
                let r = radius * 1.04;
                let face = self.push_face(part_index, false);
                let grid = &*SPHERE_GRID;
                for j in 0..nt {
                    for i in 0..ns {
                        let base = self.verts.len() as u32;
                        let mut mid = Vector3::zeros();
                        for (a, b) in [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)] {
                            let (d, lon, lat) = grid[b * (ns + 1) + a];
                            mid += d;
                            let p = off * Point3::from(d * r);
                            self.verts.push(Vertex {
                                p,
                                s: lon * radius,
                                t: lat * radius,
                            });
                        }
                        // Degenerate quads at the poles still rasterize as one triangle.
                        self.quad(base, face, off.rotation * mid.normalize());
                    }
                }
            }
        }
    }

    fn push_face(&mut self, part: u32, vertical: bool) -> u32 {
        self.faces.push(Face { part, vertical });
        (self.faces.len() - 1) as u32
    }

    fn quad(&mut self, base: u32, face: u32, outward: Vector3<f64>) {
        self.tri([base, base + 1, base + 2], face, outward);
        self.tri([base, base + 2, base + 3], face, outward);
    }

    /// Adds a triangle with its geometric normal, oriented like `outward`. Degenerate
    /// triangles (at sphere poles) get a zero normal, which back-face culling drops.
    fn tri(&mut self, v: [u32; 3], face: u32, outward: Vector3<f64>) {
        let p = v.map(|i| self.verts[i as usize].p);
        let n = (p[1] - p[0]).cross(&(p[2] - p[0]));
        let len = n.norm();
        let normal = if len > 1e-12 {
            let n = n / len;
            if n.dot(&outward) < 0.0 { -n } else { n }
        } else {
            Vector3::zeros()
        };
        self.tris.push(Tri { v, face, normal });
    }
}

fn unit(a: usize) -> Vector3<f64> {
    let mut v = Vector3::zeros();
    v[a] = 1.0;
    v
}

/// What the rasterizer writes per pixel.
pub struct GBuffer {
    pub width: usize,
    /// Inverse camera depth `1/z` of the nearest fragment (0 = nothing).
    pub inv_z: Vec<f32>,
    /// Face table index of the nearest fragment (`u32::MAX` = none).
    pub face: Vec<u32>,
    /// Face-space texture coordinates, metres.
    pub s: Vec<f32>,
    /// Face-space texture coordinates, metres.
    pub t: Vec<f32>,
}

impl GBuffer {
    pub fn new(width: usize, height: usize) -> Self {
        let mut gb = Self {
            width: 0,
            inv_z: vec![],
            face: vec![],
            s: vec![],
            t: vec![],
        };
        gb.reset(width, height);
        gb
    }

    /// Clears the buffer for an image of the given size, reusing the allocations.
    pub fn reset(&mut self, width: usize, height: usize) {
        let n = width * height;
        self.width = width;
        self.inv_z.clear();
        self.inv_z.resize(n, 0.0);
        self.face.clear();
        self.face.resize(n, u32::MAX);
        // Texture coordinates are only read where a face was written: no need to clear.
        self.s.resize(n, 0.0);
        self.t.resize(n, 0.0);
    }
}

/// A camera-space vertex with its texture coordinates.
#[derive(Debug, Clone, Copy)]
pub struct CamVert {
    pub p: Vector3<f64>,
    pub s: f64,
    pub t: f64,
}

/// Pinhole intrinsics for the rasterizer.
#[derive(Debug, Clone, Copy)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// Closest camera depth drawn (triangles are clipped there), metres.
pub const NEAR: f64 = 0.05;

/// Clips a camera-space triangle against the near plane and rasterizes the rows
/// `[row0, row1)` of what is left.
pub fn draw_triangle(
    gb: &mut GBuffer,
    k: &Intrinsics,
    v: [CamVert; 3],
    row0: usize,
    row1: usize,
    face: u32,
) {
    let inside = v.map(|c| c.p.z >= NEAR);
    if inside.iter().all(|&i| i) {
        raster(
            gb,
            k,
            [project(k, &v[0]), project(k, &v[1]), project(k, &v[2])],
            row0,
            row1,
            face,
        );
        return;
    }
    if !inside.iter().any(|&i| i) {
        return;
    }
    // Sutherland-Hodgman against z = NEAR: at most four vertices remain.
    let mut poly: [CamVert; 4] = [v[0]; 4];
    let mut n = 0;
    for i in 0..3 {
        let (a, b) = (v[i], v[(i + 1) % 3]);
        let (ia, ib) = (a.p.z >= NEAR, b.p.z >= NEAR);
        if ia {
            poly[n] = a;
            n += 1;
        }
        if ia != ib {
            let f = (NEAR - a.p.z) / (b.p.z - a.p.z);
            poly[n] = CamVert {
                p: a.p + (b.p - a.p) * f,
                s: a.s + (b.s - a.s) * f,
                t: a.t + (b.t - a.t) * f,
            };
            poly[n].p.z = NEAR;
            n += 1;
        }
    }
    let sv: Vec<ScreenVert> = poly[..n].iter().map(|c| project(k, c)).collect();
    for i in 1..n.saturating_sub(1) {
        raster(gb, k, [sv[0], sv[i], sv[i + 1]], row0, row1, face);
    }
}

#[derive(Debug, Clone, Copy)]
struct ScreenVert {
    x: f64,
    y: f64,
    /// 1/z.
    w: f64,
    /// s/z.
    sw: f64,
    /// t/z.
    tw: f64,
}

fn project(k: &Intrinsics, c: &CamVert) -> ScreenVert {
    let w = 1.0 / c.p.z;
    ScreenVert {
        x: k.fx * c.p.x * w + k.cx,
        y: k.fy * c.p.y * w + k.cy,
        w,
        sw: c.s * w,
        tw: c.t * w,
    }
}

/// Rasterizes a screen-space triangle: pixels whose centres lie inside, rows `[row0, row1)`.
/// `1/z`, `s/z` and `t/z` are affine in screen space (perspective-correct interpolation).
fn raster(
    gb: &mut GBuffer,
    _k: &Intrinsics,
    v: [ScreenVert; 3],
    row0: usize,
    row1: usize,
    face: u32,
) {
    let [a, b, c] = v;
    let area = (b.x - a.x) * (c.y - a.y) - (c.x - a.x) * (b.y - a.y);
    if area.is_nan() || area.abs() <= 1e-12 {
        return;
    }
    let ymin = a.y.min(b.y).min(c.y);
    let ymax = a.y.max(b.y).max(c.y);
    // Rows whose centre (r + 0.5) lies in [ymin, ymax].
    let r_lo = iceil(ymin - 0.5).max(row0 as i64);
    let r_hi = ifloor(ymax - 0.5).min(row1 as i64 - 1);
    if r_hi < r_lo {
        return;
    }
    let (r_lo, r_hi) = (r_lo as usize, r_hi as usize);
    let inv_area = 1.0 / area;
    // Attribute planes: value = v0 + dx * (x - a.x) + dy * (y - a.y).
    let plane = |fa: f64, fb: f64, fc: f64| {
        let dx = ((fb - fa) * (c.y - a.y) - (fc - fa) * (b.y - a.y)) * inv_area;
        let dy = ((fc - fa) * (b.x - a.x) - (fb - fa) * (c.x - a.x)) * inv_area;
        (fa, dx, dy)
    };
    let pw = plane(a.w, b.w, c.w);
    let ps = plane(a.sw, b.sw, c.sw);
    let pt = plane(a.tw, b.tw, c.tw);
    // Edges oriented so that the inside is where every edge function is >= 0.
    let sign = area.signum();
    let edges = [(a, b), (b, c), (c, a)].map(|(p, q)| {
        // e(x, y) = (q.x - p.x)(y - p.y) - (q.y - p.y)(x - p.x), times the orientation sign.
        (p, (q.x - p.x) * sign, (q.y - p.y) * sign)
    });
    let w = gb.width as f64;
    for row in r_lo..=r_hi {
        let y = row as f64 + 0.5;
        // The span of x where all three edge functions are >= 0: each is affine in x with
        // slope -ey; solve for its zero.
        let (mut x_lo, mut x_hi) = (0.5f64, w - 0.5);
        let mut empty = false;
        for &(p, ex, ey) in &edges {
            let e0 = ex * (y - p.y) + ey * p.x; // e(x) = e0 - ey * x
            if ey.abs() < 1e-15 {
                if e0 < 0.0 {
                    empty = true;
                }
            } else if ey > 0.0 {
                x_hi = x_hi.min(e0 / ey);
            } else {
                x_lo = x_lo.max(e0 / ey);
            }
        }
        if empty || x_hi < x_lo {
            continue;
        }
        // Pixels whose centre px + 0.5 lies in [x_lo, x_hi].
        let c_lo = iceil(x_lo - 0.5).max(0);
        let c_hi = ifloor(x_hi - 0.5).min(gb.width as i64 - 1);
        if c_hi < c_lo {
            continue;
        }
        let (c_lo, c_hi) = (c_lo as usize, c_hi as usize);
        let dy = y - a.y;
        let x0 = c_lo as f64 + 0.5 - a.x;
        let mut wv = pw.0 + pw.1 * x0 + pw.2 * dy;
        let mut sv = ps.0 + ps.1 * x0 + ps.2 * dy;
        let mut tv = pt.0 + pt.1 * x0 + pt.2 * dy;
        let base = row * gb.width;
        for col in c_lo..=c_hi {
            let i = base + col;
            let wf = wv as f32;
            if wf > gb.inv_z[i] {
                gb.inv_z[i] = wf;
                gb.face[i] = face;
                gb.s[i] = (sv / wv) as f32;
                gb.t[i] = (tv / wv) as f32;
            }
            wv += pw.1;
            sv += ps.1;
            tv += pt.1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rasterizes_a_square_exactly_once_per_pixel() {
        let mut gb = GBuffer::new(20, 20);
        let k = Intrinsics {
            fx: 10.0,
            fy: 10.0,
            cx: 10.0,
            cy: 10.0,
        };
        // Square from pixel 5 to 15 at depth 1: x in [-0.5, 0.5].
        let cv = |x: f64, y: f64| CamVert {
            p: Vector3::new(x, y, 1.0),
            s: x,
            t: y,
        };
        let q = [cv(-0.5, -0.5), cv(0.5, -0.5), cv(0.5, 0.5), cv(-0.5, 0.5)];
        draw_triangle(&mut gb, &k, [q[0], q[1], q[2]], 0, 20, 1);
        draw_triangle(&mut gb, &k, [q[0], q[2], q[3]], 0, 20, 2);
        let covered = gb.face.iter().filter(|&&f| f != u32::MAX).count();
        assert_eq!(covered, 100);
        assert_eq!(gb.face[5 * 20 + 4], u32::MAX);
        assert_ne!(gb.face[5 * 20 + 5], u32::MAX);
        assert!((gb.inv_z[10 * 20 + 10] - 1.0).abs() < 1e-6);
        // Texture coordinate at pixel (10, 10) centre: x = (10.5 - 10) / 10 = 0.05.
        assert!((gb.s[10 * 20 + 10] - 0.05).abs() < 1e-6);
    }

    #[test]
    fn near_plane_clipping_keeps_the_visible_part() {
        let mut gb = GBuffer::new(40, 40);
        let k = Intrinsics {
            fx: 20.0,
            fy: 20.0,
            cx: 20.0,
            cy: 20.0,
        };
        // A floor triangle reaching behind the camera.
        let cv = |x: f64, z: f64| CamVert {
            p: Vector3::new(x, 1.0, z),
            s: 0.0,
            t: 0.0,
        };
        draw_triangle(
            &mut gb,
            &k,
            [cv(-1.0, -2.0), cv(1.0, -2.0), cv(0.0, 10.0)],
            0,
            40,
            0,
        );
        let covered = gb.face.iter().filter(|&&f| f != u32::MAX).count();
        assert!(covered > 50, "{covered}");
        // Nothing in the upper half (the floor is below the horizon).
        assert!(gb.face[..40 * 20].iter().all(|&f| f == u32::MAX));
    }

    #[test]
    fn meshes_have_consistent_sizes() {
        use crate::scene::Material;
        use stalefusion_geom::planar_pose;
        let mk = |shape| Part {
            shape,
            offset: planar_pose(0.0, 0.0, 0.0, 0.3),
            material: Material::Metal,
            color: [0; 3],
        };
        let mut m = Mesh::default();
        m.add_part(
            0,
            &mk(Shape::Cuboid {
                size: Vector3::new(1.0, 2.0, 3.0),
            }),
        );
        assert_eq!((m.verts.len(), m.tris.len()), (24, 12));
        m.add_part(
            1,
            &mk(Shape::Cylinder {
                radius: 0.5,
                height: 2.0,
            }),
        );
        m.add_part(2, &mk(Shape::Sphere { radius: 1.0 }));
        assert!(
            m.tris
                .iter()
                .all(|t| t.v.iter().all(|&i| (i as usize) < m.verts.len()))
        );
        // Outward normals: from the part centre towards each triangle.
        for t in &m.tris[..12] {
            let c = (m.verts[t.v[0] as usize].p.coords
                + m.verts[t.v[1] as usize].p.coords
                + m.verts[t.v[2] as usize].p.coords)
                / 3.0;
            assert!(c.dot(&t.normal) > 0.0);
        }
    }
}
