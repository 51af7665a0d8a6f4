//! The Burn batcher: stacks [`Sample`]s (plain arrays) into one [`SampleBatch`] of tensors on
//! a device, the input of the detector and its losses.
//!
//! | field | shape | dtype | content |
//! |---|---|---|---|
//! | `image` | `[B, 3, H, W]` | float | the normalized images ([`crate::ImageArray`]) |
//! | `lidar_points` | `[B, P, N_L, D_L]` | float | dense LiDAR pillars ([`Pillars::write_dense`]) |
//! | `lidar_mask` | `[B, P, N_L]` | float | 1 real point, 0 padding |
//! | `radar_points` | `[B, P, N_R, D_R]` | float | dense radar pillars |
//! | `radar_mask` | `[B, P, N_R]` | float | 1 real point, 0 padding |
//! | `classes` | `[B, M]` | int | class index ([`stalefusion_geom::Class::index`]), `-1` padding |
//! | `boxes2d` | `[B, M, 4]` | float | `cx, cy, w, h` of the clipped 2D box over `(W, H)` |
//! | `boxes3d` | `[B, M, 8]` | float | `x, y, z, l, w, h, sin ry, cos ry`, camera frame at `T_C` |
//! | `velocities` | `[B, M, 3]` | float | velocity in camera axes, m/s |
//! | `valid` | `[B, M]` | bool | a real target (not padding) |
//! | `ignore` | `[B, M]` | bool | a real target marked ignore (never true on padding) |
//! | `intrinsics` | `[B, 4]` | float | `fx / W, fy / H, cx / W, cy / H` of the camera |
//!
//! `P = grid_h * grid_w` pillars, cells row-major (`p = row * grid_w + col`), the layout of
//! the `pillars` crate's encoder; `M` is the largest number of targets of a sample in the
//! batch, at least 1; padding is zero (and `-1` / `false`). `ry` is the KITTI `rotation_y`
//! of the box ([`crate::Target::rotation_y`]). All samples must share the image size and the
//! pillar layout of each modality (grid, points per pillar, features), and LiDAR and radar
//! must share the grid; anything else is a [`DataError::Batch`].
//!
//! Burn's `Batcher` trait lives behind its `dataset` feature (not enabled in this workspace)
//! and cannot return an error, so [`SampleBatcher`] only mirrors its `batch(items, device)`
//! shape.

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};

use crate::config::LIDAR_DEPTH_FEATURE;
use crate::error::{DataError, Result};
use crate::pillars::Pillars;
use crate::sample::{Sample, SampleKey, SampleMeta};

/// Values per 3D box in [`SampleBatch::boxes3d`]: `x, y, z, l, w, h, sin ry, cos ry`.
pub const BOX3_VALUES: usize = 8;

/// A batch of samples as tensors (see the [module docs](self) for the shapes), plus what
/// each sample was assembled from.
#[derive(Debug, Clone)]
pub struct SampleBatch {
    /// `[B, 3, H, W]` normalized images.
    pub image: Tensor<4>,
    /// `[B, P, N_L, D_L]` dense LiDAR pillars.
    pub lidar_points: Tensor<4>,
    /// `[B, P, N_L]` LiDAR mask, 1.0 real point, 0.0 padding.
    pub lidar_mask: Tensor<3>,
    /// `[B, P·4^l]` for `l = 0, 1, 2`: the nearest LiDAR depth (m, `0` = no point) of every
    /// pillar cell, and of its half and quarter cells ([`Pillars::nearest_levels`]).
    pub lidar_nearest: [Tensor<2>; 3],
    /// `[B, P, N_R, D_R]` dense radar pillars.
    pub radar_points: Tensor<4>,
    /// `[B, P, N_R]` radar mask, 1.0 real point, 0.0 padding.
    pub radar_mask: Tensor<3>,
    /// `[B, M]` class index of every target slot, `-1` for padding.
    pub classes: Tensor<2, Int>,
    /// `[B, M, 4]` `cx, cy, w, h` of the clipped 2D boxes, normalized by the image size.
    pub boxes2d: Tensor<3>,
    /// `[B, M, 8]` `x, y, z, l, w, h, sin ry, cos ry` of the 3D boxes, camera frame at `T_C`.
    pub boxes3d: Tensor<3>,
    /// `[B, M, 3]` velocities in camera axes, m/s.
    pub velocities: Tensor<3>,
    /// `[B, M]` true for a real target, false for padding.
    pub valid: Tensor<2, Bool>,
    /// `[B, M]` true for a real target marked ignore; false for positives and padding.
    pub ignore: Tensor<2, Bool>,
    /// `[B, 4]` the pinhole intrinsics over the image size, `fx / W, fy / H, cx / W, cy / H`:
    /// a normalized image point `(u, v)` looks along `x / z = (u - cx/W) / (fx/W)` (and `y`).
    pub intrinsics: Tensor<2>,
    /// Number of real targets of every sample (the first `num_targets[b]` slots of row `b`).
    pub num_targets: Vec<usize>,
    /// Pillar grid `(grid_h, grid_w)`, shared by LiDAR and radar: `P = grid_h * grid_w`.
    pub grid: (usize, usize),
    /// Image size `(width, height)`, pixels.
    pub image_size: (usize, usize),
    /// The key of every sample.
    pub keys: Vec<SampleKey>,
    /// What every sample was assembled from (log, camera, `T_C`, staleness per modality).
    pub meta: Vec<SampleMeta>,
}

impl SampleBatch {
    /// Number of samples `B`.
    pub fn batch_size(&self) -> usize {
        self.meta.len()
    }

    /// Target slots per sample `M`.
    pub fn max_targets(&self) -> usize {
        self.classes.dims()[1]
    }
}

/// Stacks samples into a [`SampleBatch`]; mirrors Burn's `Batcher::batch(items, device)`.
#[derive(Debug, Clone, Copy, Default)]
pub struct SampleBatcher;

impl SampleBatcher {
    /// [`to_tensors`].
    pub fn batch(&self, items: &[Sample], device: &Device) -> Result<SampleBatch> {
        to_tensors(items, device)
    }
}

fn batch_error(msg: impl Into<String>) -> DataError {
    DataError::Batch(msg.into())
}

/// Names a sample in an error message.
fn describe(i: usize, s: &Sample) -> String {
    format!(
        "sample {i} ({}, camera {}, T_C = {} ns)",
        s.meta.log.display(),
        s.meta.camera,
        s.meta.t_c
    )
}

fn product(dims: &[usize]) -> Result<usize> {
    dims.iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| batch_error(format!("tensor of shape {dims:?} is too large")))
}

/// One modality's dense pillars of the whole batch.
struct DensePillars {
    grid: (usize, usize),
    max_points: usize,
    num_features: usize,
    features: Vec<f32>,
    mask: Vec<f32>,
}

/// Checks that `p`'s arrays agree with its layout, so that [`Pillars::write_dense`] cannot
/// index out of bounds.
fn check_pillars(p: &Pillars) -> std::result::Result<(), String> {
    let (n, d) = (p.max_points, p.num_features);
    let cells = p.grid_h.saturating_mul(p.grid_w);
    let len = p.len();
    if len.checked_mul(n).and_then(|x| x.checked_mul(d)) != Some(p.features.len()) {
        return Err(format!(
            "{len} pillars of {n} x {d} need {} features, got {}",
            len.saturating_mul(n).saturating_mul(d),
            p.features.len()
        ));
    }
    if len.checked_mul(n) != Some(p.mask.len()) {
        return Err(format!(
            "{len} pillars of {n} points need {} mask values, got {}",
            len.saturating_mul(n),
            p.mask.len()
        ));
    }
    if let Some(&c) = p.cells.iter().find(|&&c| c as usize >= cells) {
        return Err(format!(
            "cell {c} outside the {} x {} grid",
            p.grid_h, p.grid_w
        ));
    }
    Ok(())
}

fn stack_pillars(
    samples: &[Sample],
    modality: &str,
    get: impl Fn(&Sample) -> &Pillars,
) -> Result<DensePillars> {
    let Some(first) = samples.first().map(&get) else {
        return Err(batch_error("no samples"));
    };
    let layout = (
        first.grid_h,
        first.grid_w,
        first.max_points,
        first.num_features,
    );
    let (gh, gw, n, d) = layout;
    if gh == 0 || gw == 0 || n == 0 || d == 0 {
        return Err(batch_error(format!(
            "{}: {modality} pillars have an empty layout (grid {gh} x {gw}, {n} points of {d} \
             features)",
            describe(0, &samples[0])
        )));
    }
    let cells = product(&[gh, gw])?;
    let per_sample = product(&[cells, n, d])?;
    let per_sample_mask = product(&[cells, n])?;
    let mut features = vec![0.0f32; product(&[samples.len(), per_sample])?];
    let mut mask = vec![0.0f32; product(&[samples.len(), per_sample_mask])?];
    for (i, ((s, f), m)) in samples
        .iter()
        .zip(features.chunks_exact_mut(per_sample))
        .zip(mask.chunks_exact_mut(per_sample_mask))
        .enumerate()
    {
        let p = get(s);
        let this = (p.grid_h, p.grid_w, p.max_points, p.num_features);
        if this != layout {
            return Err(batch_error(format!(
                "{}: {modality} pillars are a {} x {} grid of {} points of {} features, sample 0 \
                 has {gh} x {gw} of {n} of {d}",
                describe(i, s),
                this.0,
                this.1,
                this.2,
                this.3
            )));
        }
        check_pillars(p)
            .and_then(|()| p.write_dense(f, m))
            .map_err(|e| batch_error(format!("{}: {modality} pillars: {e}", describe(i, s))))?;
    }
    Ok(DensePillars {
        grid: (gh, gw),
        max_points: n,
        num_features: d,
        features,
        mask,
    })
}

/// Stacks `samples` into one [`SampleBatch`] on `device` (shapes in the [module docs](self)).
///
/// Fails with [`DataError::Batch`] when there are no samples, when the images differ in size
/// (or an image's data does not match its size), when a modality's pillar layout differs
/// between samples or the LiDAR and radar grids differ, or when a sample's pillar arrays do
/// not match their layout.
pub fn to_tensors(samples: &[Sample], device: &Device) -> Result<SampleBatch> {
    let Some(first) = samples.first() else {
        return Err(batch_error("no samples"));
    };
    let b = samples.len();
    let (w, h) = (first.image.width as usize, first.image.height as usize);
    let image = stack_images(samples, w, h)?;
    let intrinsics = stack_intrinsics(samples)?;
    let lidar = stack_pillars(samples, "LiDAR", |s| &s.lidar_pillars)?;
    let radar = stack_pillars(samples, "radar", |s| &s.radar_pillars)?;
    if lidar.grid != radar.grid {
        return Err(batch_error(format!(
            "LiDAR pillar grid {} x {} differs from the radar grid {} x {}",
            lidar.grid.0, lidar.grid.1, radar.grid.0, radar.grid.1
        )));
    }
    let p = lidar.grid.0 * lidar.grid.1;
    let stride = w.div_ceil(lidar.grid.1) as f32;
    let mut nearest: [Vec<f32>; 3] = Default::default();
    for s in samples {
        let levels = s.lidar_pillars.nearest_levels(LIDAR_DEPTH_FEATURE, stride);
        for (all, one) in nearest.iter_mut().zip(levels) {
            all.extend(one);
        }
    }
    let lidar_nearest = nearest.map(|v| {
        let cells = v.len() / b;
        Tensor::from_data(TensorData::new(v, [b, cells]), device)
    });

    let num_targets: Vec<usize> = samples.iter().map(|s| s.targets.len()).collect();
    let t = stack_targets(samples, &num_targets, w, h)?;
    let m = t.slots_per_sample;
    let (nl, dl, nr, dr) = (
        lidar.max_points,
        lidar.num_features,
        radar.max_points,
        radar.num_features,
    );
    Ok(SampleBatch {
        image: Tensor::from_data(TensorData::new(image, [b, 3, h, w]), device),
        lidar_points: Tensor::from_data(TensorData::new(lidar.features, [b, p, nl, dl]), device),
        lidar_mask: Tensor::from_data(TensorData::new(lidar.mask, [b, p, nl]), device),
        lidar_nearest,
        radar_points: Tensor::from_data(TensorData::new(radar.features, [b, p, nr, dr]), device),
        radar_mask: Tensor::from_data(TensorData::new(radar.mask, [b, p, nr]), device),
        classes: Tensor::from_data(TensorData::new(t.classes, [b, m]), device),
        boxes2d: Tensor::from_data(TensorData::new(t.boxes2d, [b, m, 4]), device),
        boxes3d: Tensor::from_data(TensorData::new(t.boxes3d, [b, m, BOX3_VALUES]), device),
        velocities: Tensor::from_data(TensorData::new(t.velocities, [b, m, 3]), device),
        valid: Tensor::from_data(TensorData::new(t.valid, [b, m]), device),
        ignore: Tensor::from_data(TensorData::new(t.ignore, [b, m]), device),
        intrinsics: Tensor::from_data(TensorData::new(intrinsics, [b, 4]), device),
        num_targets,
        grid: lidar.grid,
        image_size: (w, h),
        keys: samples.iter().map(|s| s.key).collect(),
        meta: samples.iter().map(|s| s.meta.clone()).collect(),
    })
}

/// The images as one `[B, 3, H, W]` buffer; every image must be `w x h` with its data.
fn stack_images(samples: &[Sample], w: usize, h: usize) -> Result<Vec<f32>> {
    if w == 0 || h == 0 {
        return Err(batch_error(format!(
            "{}: empty {w} x {h} image",
            describe(0, &samples[0])
        )));
    }
    let plane = product(&[3, h, w])?;
    let mut image = Vec::with_capacity(product(&[samples.len(), plane])?);
    for (i, s) in samples.iter().enumerate() {
        let (sw, sh) = (s.image.width as usize, s.image.height as usize);
        if (sw, sh) != (w, h) {
            return Err(batch_error(format!(
                "{}: image is {sw} x {sh}, sample 0's is {w} x {h}",
                describe(i, s)
            )));
        }
        if s.image.data.len() != plane {
            return Err(batch_error(format!(
                "{}: a 3 x {h} x {w} image needs {plane} values, got {}",
                describe(i, s),
                s.image.data.len()
            )));
        }
        image.extend_from_slice(&s.image.data);
    }
    Ok(image)
}

/// `[B, 4]` intrinsics `fx / W, fy / H, cx / W, cy / H`, all finite.
fn stack_intrinsics(samples: &[Sample]) -> Result<Vec<f32>> {
    let intrinsics: Vec<f32> = samples
        .iter()
        .flat_map(|s| {
            let c = &s.camera;
            let (cw, ch) = (f64::from(c.width), f64::from(c.height));
            [c.fx / cw, c.fy / ch, c.cx / cw, c.cy / ch].map(|v| v as f32)
        })
        .collect();
    if let Some(i) = intrinsics.iter().position(|v| !v.is_finite()) {
        return Err(batch_error(format!(
            "{}: camera intrinsics are not finite (a {} x {} camera)",
            describe(i / 4, &samples[i / 4]),
            samples[i / 4].camera.width,
            samples[i / 4].camera.height
        )));
    }
    Ok(intrinsics)
}

/// The targets of a batch as flat buffers, padded to the largest count (at least one slot).
struct StackedTargets {
    slots_per_sample: usize,
    classes: Vec<i64>,
    boxes2d: Vec<f32>,
    boxes3d: Vec<f32>,
    velocities: Vec<f32>,
    valid: Vec<bool>,
    ignore: Vec<bool>,
}

/// Stacks the targets: 2D boxes as normalized `cx, cy, w, h` of the `w x h` image, 3D boxes
/// as [`BOX3_VALUES`] values (centre, size, `sin` and `cos` of the yaw), velocities.
fn stack_targets(
    samples: &[Sample],
    num_targets: &[usize],
    w: usize,
    h: usize,
) -> Result<StackedTargets> {
    let m = num_targets.iter().copied().max().unwrap_or(0).max(1);
    let slots = product(&[samples.len(), m])?;
    let mut t = StackedTargets {
        slots_per_sample: m,
        classes: vec![-1i64; slots],
        boxes2d: vec![0.0f32; slots * 4],
        boxes3d: vec![0.0f32; slots * BOX3_VALUES],
        velocities: vec![0.0f32; slots * 3],
        valid: vec![false; slots],
        ignore: vec![false; slots],
    };
    let (wf, hf) = (w as f64, h as f64);
    for (bi, s) in samples.iter().enumerate() {
        for (ti, target) in s.targets.iter().enumerate() {
            let k = bi * m + ti;
            t.classes[k] = target.class_index() as i64;
            t.valid[k] = true;
            t.ignore[k] = target.ignore;
            let b2 = &target.box2;
            t.boxes2d[k * 4..(k + 1) * 4].copy_from_slice(&[
                ((b2.x1 + b2.x2) / 2.0 / wf) as f32,
                ((b2.y1 + b2.y2) / 2.0 / hf) as f32,
                ((b2.x2 - b2.x1) / wf) as f32,
                ((b2.y2 - b2.y1) / hf) as f32,
            ]);
            let b3 = &target.box3;
            let (sin, cos) = target.rotation_y.sin_cos();
            t.boxes3d[k * BOX3_VALUES..(k + 1) * BOX3_VALUES].copy_from_slice(&[
                b3.center.x as f32,
                b3.center.y as f32,
                b3.center.z as f32,
                b3.size.x as f32,
                b3.size.y as f32,
                b3.size.z as f32,
                sin as f32,
                cos as f32,
            ]);
            t.velocities[k * 3..(k + 1) * 3].copy_from_slice(&[
                b3.velocity.x as f32,
                b3.velocity.y as f32,
                b3.velocity.z as f32,
            ]);
        }
    }
    Ok(t)
}
