//! The rolling-shutter camera: a rasterizer that renders each band of rows with the scene and
//! the camera where they were when those rows were exposed, then JPEG-encodes the image.
//!
//! Timing (paper §2.1, [`CameraModel`]): row `r` shows the scene at mid-exposure,
//! `T_C + r t_row - exposure / 2`. The ground and sky are shaded per pixel with the exact
//! camera pose of the pixel's row. Objects are rasterized in bands of `band_rows` rows, each
//! band with the object and camera poses at the band's middle row; a row in a band is thus
//! off by at most `band_rows / 2 * t_row` (8 rows x 25 µs = 0.1 ms by default). An object at
//! relative speed v and depth z seen with focal length f pixels moves `f v dt / z` pixels in
//! that time: 0.27 px at 20 m/s and 2 m with the default 384-pixel, 70° camera (f ≈ 274), and
//! the ego's yaw rate ω adds `f ω dt` (0.03 px at 1 rad/s) — below a pixel wherever objects are
//! not almost touching the lens.

use super::raster::{CamVert, GBuffer, Intrinsics, Mesh, NEAR, draw_triangle};
use super::{Check, Mount, SensorConfigError, cell_noise, hash64, offset_time, sensor_velocity};
use crate::num::ifloor;
use crate::scene::{Material, Motion, ObjectKind, World};
use image::RgbImage;
use image::codecs::jpeg::JpegEncoder;
use nalgebra::{Matrix3, Point3, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};
use stalefusion_geom::{CameraModel, Nanos, Pose};
use stalefusion_logs::types::CameraFrame;
use std::cell::RefCell;

/// One rolling-shutter camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// Name (topics `/cam_<name>/...`).
    pub name: String,
    /// Placement on the ego (body frame; the image frame is OpenCV, see
    /// [`Mount::camera_pose`]).
    pub mount: Mount,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Horizontal field of view, degrees (square pixels, principal point at the centre).
    pub hfov_deg: f64,
    /// Rolling-shutter row time `t_row`, seconds.
    pub row_time_s: f64,
    /// Exposure time, seconds.
    pub exposure_s: f64,
    /// JPEG quality, 1-100.
    pub jpeg_quality: u8,
    /// Standard deviation of the per-pixel sensor noise, 8-bit levels.
    pub noise: f64,
    /// Rows rendered with one scene instant (see the module docs for the error bound).
    pub band_rows: u32,
    /// Farthest surface drawn; beyond, the horizon haze, metres.
    pub max_distance_m: f64,
    /// Distance at which fog covers half of a surface's colour, metres.
    pub fog_distance_m: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            name: "front".to_string(),
            mount: Mount::at(1.7, 0.0, 1.6, 0.0),
            width: 384,
            height: 192,
            hfov_deg: 70.0,
            row_time_s: 25e-6,
            exposure_s: 0.01,
            jpeg_quality: 85,
            noise: 2.0,
            band_rows: 8,
            max_distance_m: 300.0,
            fog_distance_m: 350.0,
        }
    }
}

impl CameraConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), SensorConfigError> {
        let c = Check(&self.name);
        c.name()?;
        self.mount.validate(&self.name)?;
        c.count("width", self.width, 1, 8192)?;
        c.count("height", self.height, 1, 8192)?;
        c.range("hfov_deg", self.hfov_deg, 1.0, 170.0)?;
        c.range("row_time_s", self.row_time_s, 0.0, 1e-3)?;
        c.range("exposure_s", self.exposure_s, 0.0, 0.1)?;
        c.count("jpeg_quality", self.jpeg_quality as u32, 1, 100)?;
        c.range("noise", self.noise, 0.0, 64.0)?;
        c.count("band_rows", self.band_rows, 1, 8192)?;
        c.positive("max_distance_m", self.max_distance_m)?;
        c.positive("fog_distance_m", self.fog_distance_m)
    }

    /// The camera model (intrinsics and rolling-shutter timing).
    pub fn model(&self) -> CameraModel {
        CameraModel::from_fov(
            self.width,
            self.height,
            self.hfov_deg.to_radians(),
            self.row_time_s,
            self.exposure_s,
        )
    }

    /// θ_C of the phase lock: heading of the optical axis in the ego frame, radians in
    /// `[-pi, pi)` (the mount yaw for a level camera).
    pub fn heading_ego(&self) -> f64 {
        let d = self.mount.camera_pose().rotation * Vector3::z();
        crate::num::wrap_pi(d.y.atan2(d.x))
    }

    /// The model with out-of-range values clamped, so rendering never fails on bad input.
    fn safe_model(&self) -> CameraModel {
        let hfov = if self.hfov_deg.is_finite() {
            self.hfov_deg.clamp(1.0, 170.0)
        } else {
            70.0
        };
        let nn = |v: f64| {
            if v.is_finite() {
                v.clamp(0.0, 1.0)
            } else {
                0.0
            }
        };
        CameraModel::from_fov(
            self.width.clamp(1, 8192),
            self.height.clamp(1, 8192),
            hfov.to_radians(),
            nn(self.row_time_s),
            nn(self.exposure_s),
        )
    }
}

/// A rendered image with its per-pixel ground truth, before JPEG encoding.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedImage {
    /// The image.
    pub rgb: RgbImage,
    /// Per pixel (row-major): index of the object seen in [`World::objects`], `-1` for the
    /// ground or the sky.
    pub object_ids: Vec<i32>,
}

/// A camera frame as logged (JPEG) plus the raw image and object ids.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedFrame {
    /// The logged frame: JPEG at `T_C`.
    pub frame: CameraFrame,
    /// The image before compression.
    pub rgb: RgbImage,
    /// Per-pixel object index, `-1` for ground and sky (see [`RenderedImage`]).
    pub object_ids: Vec<i32>,
}

/// Renders and JPEG-encodes the frame with time `t_c` (when the first row stops exposing).
/// `ego_from_cam` is the `ego <- camera (OpenCV)` pose, normally `cfg.mount.camera_pose()`.
/// Never fails: out-of-range config values are clamped (validate the config to reject them).
pub fn render_frame(
    world: &World,
    cfg: &CameraConfig,
    ego_from_cam: &Pose,
    t_c: Nanos,
    rng: &mut impl Rng,
) -> RenderedFrame {
    let img = render_image(world, cfg, ego_from_cam, t_c, rng);
    // The encoder fails only for sizes outside 1..=65535 or on writer errors; the image is
    // clamped to 1..=8192 pixels a side and the writer is a Vec.
    let jpeg = encode_jpeg(&img.rgb, cfg.jpeg_quality)
        .expect("JPEG encoding of a 1..=8192 px RGB image into memory cannot fail");
    RenderedFrame {
        frame: CameraFrame {
            name: cfg.name.clone(),
            t_c,
            jpeg,
        },
        rgb: img.rgb,
        object_ids: img.object_ids,
    }
}

/// JPEG-encodes an image at `quality` (clamped to 1-100).
pub fn encode_jpeg(rgb: &RgbImage, quality: u8) -> Result<Vec<u8>, image::ImageError> {
    let mut out = Vec::with_capacity(rgb.len() / 8);
    JpegEncoder::new_with_quality(&mut out, quality.clamp(1, 100)).encode_image(rgb)?;
    Ok(out)
}

/// Light: direction towards the sun (world frame), and the ambient / diffuse / sky weights.
const SUN: [f64; 3] = [0.35, 0.25, 0.90];
const AMBIENT: f64 = 0.42;
const DIFFUSE: f64 = 0.55;
const SKYLIGHT: f64 = 0.12;
const ZENITH: [f32; 3] = [88.0, 138.0, 208.0];
const HORIZON: [f32; 3] = [188.0, 206.0, 224.0];

/// How a triangle is textured.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Texture {
    /// Building walls: a grid of windows per floor.
    Windows,
    /// Fine, strong cell noise (leaves).
    Leaves,
    /// Vertical streaks (bark).
    Streaks,
    /// Faint cell noise of the given amplitude.
    Plain(f32),
}

/// Per-triangle shading, computed once per frame.
#[derive(Debug, Clone, Copy)]
struct Shade {
    /// Base colour times the lighting.
    lit: [f32; 3],
    texture: Texture,
    object: i32,
    salt: u64,
}

/// An object that may be seen, with its mesh and the rows it may cover.
struct Visible {
    index: usize,
    mesh: Mesh,
    shade_base: u32,
    rows: (usize, usize),
}

/// Renders the image with time `t_c` (see [`render_frame`]). Never fails: out-of-range config
/// values are clamped (validate the config to reject them).
pub fn render_image(
    world: &World,
    cfg: &CameraConfig,
    ego_from_cam: &Pose,
    t_c: Nanos,
    rng: &mut impl Rng,
) -> RenderedImage {
    let model = cfg.safe_model();
    let (w, h) = (model.width as usize, model.height as usize);
    let k = Intrinsics {
        fx: model.fx,
        fy: model.fy,
        cx: model.cx,
        cy: model.cy,
    };
    let max_dist = if cfg.max_distance_m > 0.0 {
        cfg.max_distance_m
    } else {
        300.0
    };
    let sun = Vector3::from(SUN).normalize();
    let sample = |r: f64| row_time(&model, t_c, r);
    let t_mid = sample((h - 1) as f64 / 2.0);
    let half_span = (h - 1) as f64 / 2.0 * model.row_time_s;
    let cam_from_world_mid = (world.ego_pose(t_mid) * ego_from_cam).inverse();
    let cam_speed = sensor_velocity(world, ego_from_cam, t_mid).norm();
    let yaw_rate = world.ego.yaw_rate_at(t_mid).abs();

    // Cull once per frame by bounding sphere (grown by how far it can move during readout),
    // build meshes and per-triangle shading of what may be seen.
    let mut visible = Vec::new();
    let mut shades: Vec<Shade> = Vec::new();
    for (i, obj) in world.objects.iter().enumerate() {
        let pose = obj.pose_at(t_mid);
        let c = cam_from_world_mid * Point3::from(pose.translation.vector);
        // 1 m/s extra covers speed changes during the readout.
        let speed = match obj.motion {
            Motion::Static(_) => 0.0,
            Motion::Moving(_) => obj.velocity_at(t_mid).norm() + 1.0,
        };
        let r =
            obj.bound_radius + (speed + cam_speed + yaw_rate * c.coords.norm()) * half_span + 0.05;
        if c.z + r < NEAR || c.z - r > max_dist {
            continue;
        }
        let Some(rows) = sphere_rows(&k, &c, r, w, h) else {
            continue;
        };
        let mut mesh = Mesh::default();
        for (pi, part) in obj.parts.iter().enumerate() {
            mesh.add_part(pi, part);
        }
        let shade_base = shades.len() as u32;
        for tri in &mesh.tris {
            let face = mesh.faces[tri.face as usize];
            let part = &obj.parts[face.part as usize];
            let n = pose.rotation * tri.normal;
            let light = AMBIENT + DIFFUSE * n.dot(&sun).max(0.0) + SKYLIGHT * (0.5 + 0.5 * n.z);
            let texture = match (obj.kind, part.material) {
                (ObjectKind::Building, Material::Brick | Material::Concrete) if face.vertical => {
                    Texture::Windows
                }
                (_, Material::Foliage) => Texture::Leaves,
                (_, Material::Bark) => Texture::Streaks,
                (_, Material::Cloth) => Texture::Plain(0.12),
                (_, Material::Brick | Material::Concrete) => Texture::Plain(0.08),
                _ => Texture::Plain(0.04),
            };
            shades.push(Shade {
                lit: part.color.map(|c| c as f32 * light as f32),
                texture,
                object: i as i32,
                salt: hash64(i as u64 * 131 + face.part as u64),
            });
        }
        visible.push(Visible {
            index: i,
            mesh,
            shade_base,
            rows,
        });
    }

    SCRATCH.with_borrow_mut(|scratch| {
        let gb = scratch.gb.get_or_insert_with(|| GBuffer::new(w, h));
        gb.reset(w, h);
        rasterize(world, &model, &k, cfg, ego_from_cam, t_c, &visible, gb);
        let seed = rng.next_u64();
        shade(
            world,
            &model,
            cfg,
            ego_from_cam,
            t_c,
            &shades,
            gb,
            &mut scratch.ground,
            seed,
        )
    })
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// The instant row `r` (fractional) is sampled at: mid-exposure.
fn row_time(model: &CameraModel, t_c: Nanos, r: f64) -> Nanos {
    offset_time(t_c, r * model.row_time_s - model.exposure_s / 2.0)
}

/// Rasterizes the visible objects band by band, each band with its own scene instant.
#[allow(clippy::too_many_arguments)]
fn rasterize(
    world: &World,
    model: &CameraModel,
    k: &Intrinsics,
    cfg: &CameraConfig,
    ego_from_cam: &Pose,
    t_c: Nanos,
    visible: &[Visible],
    gb: &mut GBuffer,
) {
    let h = model.height as usize;
    let sample = |r: f64| row_time(model, t_c, r);
    let band = (cfg.band_rows.max(1) as usize).min(h);
    let mut cam_verts: Vec<CamVert> = Vec::new();
    for r0 in (0..h).step_by(band) {
        let r1 = (r0 + band).min(h);
        let t_b = sample((r0 + r1 - 1) as f64 / 2.0);
        let cam_from_world = (world.ego_pose(t_b) * ego_from_cam).inverse();
        for vis in visible.iter().filter(|v| v.rows.0 < r1 && v.rows.1 >= r0) {
            let cam_from_obj = cam_from_world * world.objects[vis.index].pose_at(t_b);
            // A matrix transforms the many vertices faster than the quaternion.
            let rot: Matrix3<f64> = cam_from_obj.rotation.to_rotation_matrix().into_inner();
            let tr = cam_from_obj.translation.vector;
            cam_verts.clear();
            cam_verts.extend(vis.mesh.verts.iter().map(|v| CamVert {
                p: rot * v.p.coords + tr,
                s: v.s,
                t: v.t,
            }));
            for (j, tri) in vis.mesh.tris.iter().enumerate() {
                let [a, b, c] = tri.v.map(|i| cam_verts[i as usize]);
                // Back faces of the closed solids are never seen.
                if (rot * tri.normal).dot(&a.p) >= 0.0 {
                    continue;
                }
                draw_triangle(gb, k, [a, b, c], r0, r1, vis.shade_base + j as u32);
            }
        }
    }
}

/// Ground geometry and samples kept between the shading passes.
#[derive(Default)]
struct GroundScratch {
    /// World x of each pixel's ground point.
    x: Vec<f64>,
    /// World y of each pixel's ground point.
    y: Vec<f64>,
    /// Distance to the ground point; negative where the pixel does not show the ground.
    dist: Vec<f32>,
    /// Per 2x2 block: the ground map at the block's first ground pixel.
    block: Vec<Option<(Material, [u8; 3])>>,
}

/// Per-thread buffers reused between frames (clearing is cheaper than faulting fresh pages).
#[derive(Default)]
struct Scratch {
    gb: Option<GBuffer>,
    ground: GroundScratch,
}

/// Shades the G-buffer: objects from their triangles' shading, ground and sky per pixel with
/// the exact camera pose of the pixel's row.
///
/// The ground map is queried once per 2x2 pixel block where the block and its four neighbours
/// show the same material, and per pixel elsewhere (material edges such as lane markings stay
/// sharp). Within a uniform block the map's colour is shared; a block covers a few centimetres
/// near the car and aliases anyway far away, so this costs no visible detail and saves about
/// three quarters of the map queries, which can dominate a frame.
#[allow(clippy::too_many_arguments)]
fn shade(
    world: &World,
    model: &CameraModel,
    cfg: &CameraConfig,
    ego_from_cam: &Pose,
    t_c: Nanos,
    shades: &[Shade],
    gb: &GBuffer,
    gs: &mut GroundScratch,
    noise_seed: u64,
) -> RenderedImage {
    let (w, h) = (model.width as usize, model.height as usize);
    let finish = Finish {
        fog_dist: if cfg.fog_distance_m > 0.0 {
            cfg.fog_distance_m
        } else {
            350.0
        },
        sigma: if cfg.noise.is_finite() {
            cfg.noise.clamp(0.0, 64.0) as f32
        } else {
            0.0
        },
        noise_seed,
    };
    let mut rgb = vec![0u8; w * h * 3];
    let mut ids = vec![-1i32; w * h];
    let pass = ShadePass {
        world,
        model,
        finish: &finish,
        // Texture detail: cells smaller than ~2 pixels alias into noise, so cell sizes grow
        // with distance in powers of two.
        pixel_angle: 1.0 / model.fx,
    };
    pass.objects_and_sky(cfg, ego_from_cam, t_c, shades, gb, gs, &mut rgb, &mut ids);
    pass.ground(gs, &mut rgb);
    let rgb = RgbImage::from_raw(w as u32, h as u32, rgb).expect("buffer sized to the image");
    RenderedImage {
        rgb,
        object_ids: ids,
    }
}

/// Fog, sensor noise and quantization of one pixel.
struct Finish {
    fog_dist: f64,
    /// Noise standard deviation, grey levels.
    sigma: f32,
    noise_seed: u64,
}

impl Finish {
    #[inline]
    fn apply(&self, rgb: &mut [u8], i: usize, mut color: [f32; 3], dist: f64) {
        if dist > 0.0 {
            // Fog fraction d / (d + fog distance): half at the fog distance, one division.
            let f = (dist / (dist + self.fog_dist)) as f32;
            for c in 0..3 {
                color[c] += (HORIZON[c] - color[c]) * f;
            }
        }
        // A triangular (near-Gaussian) deviate per channel from a hash of the pixel and the
        // frame's seed, so noise costs no RNG draws.
        let hsh = hash64(self.noise_seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let out = &mut rgb[i * 3..i * 3 + 3];
        for (c, v) in color.iter().enumerate() {
            let u1 = ((hsh >> (c * 20)) & 0x3FF) as f32 / 1024.0;
            let u2 = ((hsh >> (c * 20 + 10)) & 0x3FF) as f32 / 1024.0;
            let n = (u1 + u2 - 1.0) * 2.449 * self.sigma;
            // Rounds: the cast truncates, saturates to 0..=255 and maps NaN to 0.
            out[c] = (v + n + 0.5) as u8;
        }
    }
}

/// What the shading passes of one frame share.
struct ShadePass<'a> {
    world: &'a World,
    model: &'a CameraModel,
    finish: &'a Finish,
    /// The angle of one pixel, radians (texture level of detail).
    pixel_angle: f64,
}

impl ShadePass<'_> {
    /// Pass 1: objects and sky are shaded at once; ground pixels keep their ground point in
    /// `gs` (distance < 0 where a pixel is not ground).
    #[allow(clippy::too_many_arguments)]
    fn objects_and_sky(
        &self,
        cfg: &CameraConfig,
        ego_from_cam: &Pose,
        t_c: Nanos,
        shades: &[Shade],
        gb: &GBuffer,
        gs: &mut GroundScratch,
        rgb: &mut [u8],
        ids: &mut [i32],
    ) {
        let model = self.model;
        let (w, h) = (model.width as usize, model.height as usize);
        let max_dist = if cfg.max_distance_m > 0.0 {
            cfg.max_distance_m
        } else {
            300.0
        };
        gs.x.resize(w * h, 0.0);
        gs.y.resize(w * h, 0.0);
        gs.dist.clear();
        gs.dist.resize(w * h, -1.0);
        for row in 0..h {
            let world_from_cam =
                self.world.ego_pose(row_time(model, t_c, row as f64)) * ego_from_cam;
            let rot: Matrix3<f64> = world_from_cam.rotation.to_rotation_matrix().into_inner();
            let o = world_from_cam.translation.vector;
            let yn = (row as f64 + 0.5 - model.cy) / model.fy;
            let d_row = rot * Vector3::new(-model.cx / model.fx, yn, 1.0);
            let d_col = rot.column(0) / model.fx;
            for col in 0..w {
                let i = row * w + col;
                let d = d_row + d_col * (col as f64 + 0.5);
                let norm = d.norm();
                // Inverse depth of the ground along this pixel's ray (the ray has camera z = 1).
                let ground_w = if d.z < -1e-9 && o.z > 0.0 {
                    -d.z / o.z
                } else {
                    0.0
                };
                let face = gb.face[i];
                if face != u32::MAX && gb.inv_z[i] as f64 >= ground_w {
                    let sh = shades[face as usize];
                    let dist = norm / gb.inv_z[i] as f64;
                    let color = texture(&sh, gb.s[i], gb.t[i], lod_scale(dist * self.pixel_angle));
                    ids[i] = sh.object;
                    self.finish.apply(rgb, i, color, dist);
                } else if ground_w > 0.0 && norm / ground_w < max_dist {
                    let p = o + d / ground_w;
                    gs.x[i] = p.x;
                    gs.y[i] = p.y;
                    gs.dist[i] = (norm / ground_w) as f32;
                } else {
                    // Sky (and ground beyond the draw distance: haze at the horizon).
                    let a = ((d.z / norm).max(0.0) as f32).sqrt();
                    let color = std::array::from_fn(|c| HORIZON[c] + (ZENITH[c] - HORIZON[c]) * a);
                    self.finish.apply(rgb, i, color, 0.0);
                }
            }
        }
    }

    /// Passes 2 and 3: one ground-map sample per 2x2 block, then the ground shaded, reusing
    /// the block's sample where the material is uniform.
    fn ground(&self, gs: &mut GroundScratch, rgb: &mut [u8]) {
        let (w, h) = (self.model.width as usize, self.model.height as usize);
        let world = self.world;
        let sun = Vector3::from(SUN).normalize();
        let ground_light = (AMBIENT + DIFFUSE * sun.z + SKYLIGHT) as f32;
        let (bw, bh) = (w.div_ceil(2), h.div_ceil(2));
        let block_pixels = |bx: usize, by: usize| {
            (2 * by..(2 * by + 2).min(h))
                .flat_map(move |r| (2 * bx..(2 * bx + 2).min(w)).map(move |c| r * w + c))
        };
        gs.block.clear();
        gs.block.resize(bw * bh, None);
        for by in 0..bh {
            for bx in 0..bw {
                if let Some(i) = block_pixels(bx, by).find(|&i| gs.dist[i] >= 0.0) {
                    gs.block[by * bw + bx] = Some(world.ground.surface(gs.x[i], gs.y[i]));
                }
            }
        }
        for by in 0..bh {
            for bx in 0..bw {
                let Some((material, color)) = gs.block[by * bw + bx] else {
                    continue;
                };
                let same = |nx: usize, ny: usize| {
                    nx >= bw
                        || ny >= bh
                        || gs.block[ny * bw + nx].is_none_or(|(m, _)| m == material)
                };
                let uniform = same(bx + 1, by)
                    && same(bx, by + 1)
                    && (bx == 0 || same(bx - 1, by))
                    && (by == 0 || same(bx, by - 1));
                let mut first = true;
                for i in block_pixels(bx, by) {
                    if gs.dist[i] < 0.0 {
                        continue;
                    }
                    let (x, y) = (gs.x[i], gs.y[i]);
                    let (m, base) = if uniform || first {
                        (material, color)
                    } else {
                        world.ground.surface(x, y)
                    };
                    first = false;
                    let dist = gs.dist[i] as f64;
                    let f = ground_texture(m, x, y, lod_scale(dist * self.pixel_angle));
                    let c = base.map(|c| c as f32 * ground_light * f);
                    self.finish.apply(rgb, i, c, dist);
                }
            }
        }
    }
}

/// The rows `[lo, hi]` a camera-frame sphere may cover (conservative: the image of its
/// bounding box), `None` if it is outside the image.
fn sphere_rows(
    k: &Intrinsics,
    c: &Point3<f64>,
    r: f64,
    w: usize,
    h: usize,
) -> Option<(usize, usize)> {
    let near = c.z - r;
    if near < NEAR {
        // Straddles the camera plane: test only the side planes' half-spaces.
        return Some((0, h - 1));
    }
    let far = c.z + r;
    let lo = |a: f64| if a < 0.0 { a / near } else { a / far };
    let hi = |a: f64| if a > 0.0 { a / near } else { a / far };
    let (u0, u1) = (k.cx + k.fx * lo(c.x - r), k.cx + k.fx * hi(c.x + r));
    let (v0, v1) = (k.cy + k.fy * lo(c.y - r), k.cy + k.fy * hi(c.y + r));
    if u1 < 0.0 || u0 > w as f64 || v1 < 0.0 || v0 > h as f64 {
        return None;
    }
    Some((
        v0.max(0.0) as usize,
        (v1.min(h as f64 - 1.0)).max(0.0) as usize,
    ))
}

/// Texture cell scale: 1 when a pixel covers less than `BASE` metres, then powers of two.
fn lod_scale(pixel_size_m: f64) -> f32 {
    const BASE: f64 = 0.05;
    let r = (pixel_size_m / BASE) as f32;
    if r.is_nan() || r <= 1.0 {
        return 1.0;
    }
    if r >= 1e30 {
        return 1e30;
    }
    // The next power of two >= r, from the float's exponent bits (this runs per pixel).
    let bits = r.to_bits();
    let exp = (bits >> 23) & 0xff;
    let exp = if bits & 0x7f_ffff != 0 { exp + 1 } else { exp };
    f32::from_bits(exp << 23)
}

fn texture(sh: &Shade, s: f32, t: f32, lod: f32) -> [f32; 3] {
    let cell = |size: f32, salt: u64| {
        let size = size * lod;
        cell_noise(
            ifloor((s / size) as f64),
            ifloor((t / size) as f64),
            sh.salt ^ salt,
        )
    };
    match sh.texture {
        Texture::Windows => {
            // Floors every 3 m with windows 1.2 m tall from 0.9 m; bays every 2.4 m.
            let (fs, ft) = (s.rem_euclid(2.4), t.rem_euclid(3.0));
            if (0.5..1.7).contains(&fs) && (0.9..2.1).contains(&ft) && t > 0.5 {
                let pane = cell_noise(ifloor(s as f64 / 2.4), ifloor(t as f64 / 3.0), sh.salt);
                let g = 0.75 + 0.5 * pane;
                [52.0 * g, 64.0 * g, 82.0 * g]
            } else {
                let f = 0.92 + 0.16 * cell(0.2, 1);
                sh.lit.map(|c| c * f)
            }
        }
        Texture::Leaves => {
            let f = 0.7 + 0.6 * cell(0.15, 2);
            sh.lit.map(|c| c * f)
        }
        Texture::Streaks => {
            let size = 0.06 * lod;
            let f = 0.8 + 0.4 * cell_noise(ifloor((s / size) as f64), 0, sh.salt);
            sh.lit.map(|c| c * f)
        }
        Texture::Plain(amp) => {
            let f = 1.0 - amp + 2.0 * amp * cell(0.1, 3);
            sh.lit.map(|c| c * f)
        }
    }
}

/// Fine grain on the ground (the ground map supplies the large-scale colour, markings and
/// joints): a brightness factor.
fn ground_texture(material: Material, x: f64, y: f64, lod: f32) -> f32 {
    let size = 0.1 * lod as f64;
    let n = cell_noise(ifloor(x / size), ifloor(y / size), 11);
    match material {
        Material::Grass | Material::Foliage => 0.8 + 0.4 * n,
        Material::LaneMarking | Material::Retroreflector => 0.97 + 0.06 * n,
        _ => 0.93 + 0.14 * n,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Material;
    use crate::sensors::lidar::{LidarConfig, simulate_sweep_with_truth};
    use crate::sensors::testutil::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn rng() -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(42)
    }

    #[test]
    fn jpeg_decodes_to_the_configured_size() {
        let w = world(
            vec![static_box(
                12.0,
                0.0,
                0.4,
                Vector3::new(3.0, 3.0, 3.0),
                Material::Brick,
            )],
            still(),
        );
        let cfg = CameraConfig::default();
        let f = render_frame(&w, &cfg, &cfg.mount.camera_pose(), 300_000_000, &mut rng());
        assert_eq!(f.frame.t_c, 300_000_000);
        assert_eq!(f.frame.name, "front");
        let img = image::load_from_memory(&f.frame.jpeg).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (384, 192));
        assert_eq!(f.object_ids.len(), 384 * 192);
        // Sky at the top is blue-ish, the ground at the bottom grey, the box is seen.
        let top = f.rgb.get_pixel(5, 2);
        assert!(top[2] > top[0], "sky {top:?}");
        assert!(f.object_ids.contains(&0));
        // The decoded JPEG stays close to the raw image.
        let mean_err: f64 = img
            .as_raw()
            .iter()
            .zip(f.rgb.as_raw())
            .map(|(&a, &b)| (a as f64 - b as f64).abs())
            .sum::<f64>()
            / img.as_raw().len() as f64;
        assert!(mean_err < 6.0, "{mean_err}");
    }

    #[test]
    fn near_box_hides_far_box() {
        let near = static_box(8.0, 0.0, 0.0, Vector3::new(1.0, 1.5, 2.5), Material::Metal);
        let far = static_box(20.0, 0.0, 0.0, Vector3::new(1.0, 6.0, 4.0), Material::Brick);
        let w = world(vec![near, far], still());
        let cfg = CameraConfig {
            noise: 0.0,
            ..CameraConfig::default()
        };
        let mount = cfg.mount.camera_pose();
        let img = render_image(&w, &cfg, &mount, 100_000_000, &mut rng());
        let model = cfg.model();
        let id_at = |p: Point3<f64>| {
            let (u, v) = model.project(&(mount.inverse() * p)).unwrap();
            img.object_ids[v as usize * 384 + u as usize]
        };
        // The near box's front face centre, and the far box beside it.
        assert_eq!(id_at(Point3::new(7.5, 0.0, 1.5)), 0);
        assert_eq!(id_at(Point3::new(19.5, 2.5, 1.5)), 1);
        // Where the near box's face projects, nothing of the far box shows.
        let mut hidden = 0;
        for y in [-0.6, -0.3, 0.0, 0.3, 0.6] {
            for z in [0.2, 1.0, 1.6, 2.3] {
                assert_eq!(id_at(Point3::new(7.5, y, z)), 0);
                hidden += 1;
            }
        }
        assert_eq!(hidden, 20);
        let far_pixels = img.object_ids.iter().filter(|&&i| i == 1).count();
        let near_pixels = img.object_ids.iter().filter(|&&i| i == 0).count();
        assert!(
            far_pixels > 500 && near_pixels > 500,
            "{far_pixels} {near_pixels}"
        );
    }

    #[test]
    fn rolling_shutter_shears_a_pole_as_predicted() {
        // The ego slides sideways at 30 m/s past a pole 5 m ahead of the camera.
        let vy = 30.0;
        let cfg = CameraConfig {
            noise: 0.0,
            ..CameraConfig::default()
        };
        let mount = cfg.mount.camera_pose();
        let pole_x = cfg.mount.x + 5.0;
        let w = world(
            vec![pole(pole_x, 0.0, 0.15, 6.0)],
            linear(0.0, -30.0, 0.0, vy, 0.0),
        );
        let t_c: Nanos = 1_000_000_000;
        let img = render_image(&w, &cfg, &mount, t_c, &mut rng());
        let model = cfg.model();
        // Predicted column of the pole's axis for a row: the camera at that row's instant.
        let predicted = |row: u32| {
            let t = secs(t_c) + model.row_sample_offset_s(row);
            let ego = planar_pose(0.0, -30.0 + vy * t, 0.0, 0.0);
            let cam = (ego * mount).inverse();
            // A point on the pole axis at the row's height: the axis is vertical, so its
            // image is a vertical line; any height gives the column.
            let p = cam * Point3::new(pole_x, 0.0, 1.6);
            model.fx * p.x / p.z + model.cx
        };
        let measured = |row: usize| {
            let cols: Vec<f64> = (0..384)
                .filter(|&c| img.object_ids[row * 384 + c] == 0)
                .map(|c| c as f64 + 0.5)
                .collect();
            assert!(cols.len() > 5, "pole not seen in row {row}");
            cols.iter().sum::<f64>() / cols.len() as f64
        };
        for row in [2usize, 40, 96, 150, 175] {
            let (m, p) = (measured(row), predicted(row as u32));
            assert!(
                (m - p).abs() < 1.0,
                "row {row}: measured {m}, predicted {p}"
            );
        }
        let shift_m = measured(175) - measured(2);
        let shift_p = predicted(175) - predicted(2);
        assert!(
            shift_p.abs() > 5.0,
            "the test needs a visible shear ({shift_p})"
        );
        assert!(
            (shift_m - shift_p).abs() < 1.0,
            "shear {shift_m} vs {shift_p}"
        );
    }

    #[test]
    fn lidar_points_on_a_static_box_land_in_its_pixels() {
        let size = Vector3::new(2.0, 4.0, 2.5);
        let w = world(
            vec![static_box(12.0, 1.0, 0.5, size, Material::Brick)],
            still(),
        );
        let lidar = LidarConfig {
            range_noise_m: 0.0,
            dropout: 0.0,
            ..LidarConfig::default()
        };
        let cam = CameraConfig {
            noise: 0.0,
            ..CameraConfig::default()
        };
        let ego_from_lidar = lidar.mount.pose();
        let ego_from_cam = cam.mount.camera_pose();
        let t: Nanos = 500_000_000;
        let (sweep, truth) = simulate_sweep_with_truth(&w, &lidar, &ego_from_lidar, t, &mut rng());
        let img = render_image(&w, &cam, &ego_from_cam, t, &mut rng());
        let model = cam.model();
        let cam_from_lidar = ego_from_cam.inverse() * ego_from_lidar;
        let (mut total, mut inside) = (0, 0);
        for (p, &obj) in sweep.points.iter().zip(&truth) {
            if obj != 0 {
                continue;
            }
            let q = cam_from_lidar * Point3::new(p.xyz[0] as f64, p.xyz[1] as f64, p.xyz[2] as f64);
            let Ok((u, v)) = model.project(&q) else {
                continue;
            };
            total += 1;
            inside += (img.object_ids[v as usize * 384 + u as usize] == 0) as usize;
        }
        assert!(total > 200, "too few projected points: {total}");
        let frac = inside as f64 / total as f64;
        assert!(frac >= 0.95, "{inside}/{total} = {frac}");
    }

    #[test]
    fn same_seed_same_frame() {
        let w = world(
            vec![
                pole(9.0, 1.0, 0.2, 5.0),
                static_box(
                    14.0,
                    -3.0,
                    0.2,
                    Vector3::new(3.0, 2.0, 2.0),
                    Material::Metal,
                ),
            ],
            linear(0.0, 0.0, 8.0, 0.0, 0.0),
        );
        let cfg = CameraConfig::default();
        let m = cfg.mount.camera_pose();
        let a = render_frame(&w, &cfg, &m, 400_000_000, &mut rng());
        let b = render_frame(&w, &cfg, &m, 400_000_000, &mut rng());
        assert_eq!(a.frame.jpeg, b.frame.jpeg);
        let c = render_frame(&w, &cfg, &m, 400_000_000, &mut ChaCha8Rng::seed_from_u64(7));
        assert_ne!(a.rgb, c.rgb, "noise follows the seed");
    }

    use stalefusion_geom::{planar_pose, secs};

    /// The flat test ground, counting its queries.
    struct Counting(std::sync::Arc<std::sync::atomic::AtomicUsize>);
    impl crate::scene::GroundMap for Counting {
        fn surface(&self, x: f64, y: f64) -> (Material, [u8; 3]) {
            self.0.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            crate::scene::GroundMap::surface(&Flat, x, y)
        }
    }

    #[test]
    fn ground_is_sampled_sparsely_but_keeps_material_edges() {
        // The test ground is asphalt with a bright retro-reflective strip at x in [20, 22].
        let counter = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let mut w = world(vec![], still());
        w.ground = Box::new(Counting(counter.clone()));
        let cfg = CameraConfig {
            noise: 0.0,
            ..CameraConfig::default()
        };
        let mount = cfg.mount.camera_pose();
        let img = render_image(&w, &cfg, &mount, 100_000_000, &mut rng());
        let model = cfg.model();
        let (mut ground, mut checked) = (0, 0);
        for row in 0..192u32 {
            for col in 0..384u32 {
                let d = mount.rotation * model.ray(col as f64 + 0.5, row as f64 + 0.5);
                if d.z >= -1e-6 {
                    continue;
                }
                ground += 1;
                let x = (mount.translation.vector + d * (-mount.translation.z / d.z)).x;
                let lum = img
                    .rgb
                    .get_pixel(col, row)
                    .0
                    .iter()
                    .map(|&c| c as u32)
                    .sum::<u32>()
                    / 3;
                if (20.2..21.8).contains(&x) {
                    assert!(lum > 180, "strip pixel ({col}, {row}) at x = {x}: {lum}");
                    checked += 1;
                } else if !(19.8..22.2).contains(&x) && x < 60.0 {
                    assert!(lum < 130, "asphalt pixel ({col}, {row}) at x = {x}: {lum}");
                }
            }
        }
        assert!(checked > 300, "{checked}");
        let calls = counter.load(std::sync::atomic::Ordering::Relaxed);
        assert!(
            calls * 10 < ground * 4,
            "{calls} ground-map calls for {ground} ground pixels"
        );
    }

    #[test]
    fn texture_detail_halves_in_powers_of_two() {
        assert_eq!(lod_scale(0.01), 1.0);
        assert_eq!(lod_scale(0.05), 1.0);
        assert_eq!(lod_scale(0.06), 2.0);
        assert_eq!(lod_scale(0.1), 2.0);
        assert_eq!(lod_scale(0.11), 4.0);
        assert_eq!(lod_scale(f64::NAN), 1.0);
        assert!(lod_scale(f64::INFINITY) >= 1e30);
    }
}
