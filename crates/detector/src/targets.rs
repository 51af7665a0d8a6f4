//! The batch's padded target tensors back to per-image host targets (denoising queries and
//! the criterion match on the host).

use stalefusion_data::SampleBatch;
use stalefusion_dino::{BOX3_ENCODED, ImageTargets};

use crate::error::DetectorError;

fn floats<const D: usize>(
    t: &burn::tensor::Tensor<D>,
    what: &str,
) -> Result<Vec<f32>, DetectorError> {
    t.clone()
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .map_err(|e| DetectorError::Batch(format!("{what}: {e:?}")))
}

/// Per-image targets of `batch`: class, normalized `(cx, cy, w, h)`, the raw 3D box and
/// velocity `[x, y, z, l, w, h, sin ry, cos ry, vx, vy, vz]`, ignore flag.
pub fn image_targets(batch: &SampleBatch) -> Result<Vec<ImageTargets>, DetectorError> {
    let b = batch.batch_size();
    let m = batch.max_targets();
    let classes = batch
        .classes
        .clone()
        .into_data()
        .convert::<i64>()
        .try_to_vec::<i64>()
        .map_err(|e| DetectorError::Batch(format!("classes: {e:?}")))?;
    let boxes2d = floats(&batch.boxes2d, "boxes2d")?;
    let boxes3d = floats(&batch.boxes3d, "boxes3d")?;
    let vel = floats(&batch.velocities, "velocities")?;
    // Through an integer tensor: backends store booleans differently (GPU backends as u32).
    let ignore: Vec<bool> = batch
        .ignore
        .clone()
        .int()
        .into_data()
        .convert::<i64>()
        .try_to_vec::<i64>()
        .map_err(|e| DetectorError::Batch(format!("ignore: {e:?}")))?
        .into_iter()
        .map(|v| v != 0)
        .collect();
    let b3 = stalefusion_data::BOX3_VALUES;
    let mut out = Vec::with_capacity(b);
    for (i, &n) in batch.num_targets.iter().enumerate().take(b) {
        let mut t = ImageTargets::default();
        for j in 0..n.min(m) {
            let slot = i * m + j;
            let class = classes[slot];
            if class < 0 {
                return Err(DetectorError::Batch(format!(
                    "sample {i} target {j} has class {class}"
                )));
            }
            t.labels.push(class as usize);
            let bx = &boxes2d[slot * 4..slot * 4 + 4];
            t.boxes.push([bx[0], bx[1], bx[2], bx[3]]);
            let mut raw = [0.0f32; BOX3_ENCODED];
            raw[..b3].copy_from_slice(&boxes3d[slot * b3..slot * b3 + b3]);
            raw[b3..].copy_from_slice(&vel[slot * 3..slot * 3 + 3]);
            t.boxes3d.push(raw);
            t.ignore.push(ignore[slot]);
        }
        out.push(t);
    }
    Ok(out)
}
