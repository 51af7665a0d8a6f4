//! Transforms (`foxglove.FrameTransform`) and the pose conversions shared by the codecs.

use foxglove::messages::{FrameTransform, Quaternion as FxQuaternion, Vector3 as FxVector3};
use stalefusion_geom::Pose;
use stalefusion_geom::nalgebra::{Quaternion, Translation3, UnitQuaternion, Vector3};

use crate::types::Transform;

use super::*;

pub(super) fn fx_vector(v: &Vector3<f64>) -> FxVector3 {
    FxVector3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

pub(super) fn fx_quaternion(q: &UnitQuaternion<f64>) -> FxQuaternion {
    FxQuaternion {
        x: q.i,
        y: q.j,
        z: q.k,
        w: q.w,
    }
}

/// A unit quaternion from stored components; values already of unit norm (to 1e-9) are taken
/// as they are so that a write/read round trip is bit-exact.
pub(super) fn decode_rotation(q: Option<&FxQuaternion>) -> Result<UnitQuaternion<f64>> {
    let Some(q) = q else {
        return Ok(UnitQuaternion::identity());
    };
    let quat = Quaternion::new(q.w, q.x, q.y, q.z);
    let norm = quat.norm();
    if !norm.is_finite() || norm < 1e-9 {
        return layout(format!(
            "invalid rotation quaternion (x={}, y={}, z={}, w={})",
            q.x, q.y, q.z, q.w
        ));
    }
    if (norm - 1.0).abs() < 1e-9 {
        Ok(UnitQuaternion::new_unchecked(quat))
    } else {
        Ok(UnitQuaternion::new_normalize(quat))
    }
}

pub(super) fn decode_translation(v: Option<&FxVector3>) -> Result<Vector3<f64>> {
    let v = v.map_or(Vector3::zeros(), |v| Vector3::new(v.x, v.y, v.z));
    if v.iter().all(|c| c.is_finite()) {
        Ok(v)
    } else {
        layout(format!("non-finite translation {:?}", v.as_slice()))
    }
}

pub(super) fn decode_pose(t: Option<&FxVector3>, q: Option<&FxQuaternion>) -> Result<Pose> {
    Ok(Pose::from_parts(
        Translation3::from(decode_translation(t)?),
        decode_rotation(q)?,
    ))
}

/// Encodes a transform as a `foxglove.FrameTransform` (translation/rotation = pose of the child
/// in the parent frame).
pub fn encode_transform(tf: &Transform) -> Result<FrameTransform> {
    Ok(FrameTransform {
        timestamp: Some(timestamp(tf.t)?),
        parent_frame_id: tf.parent.clone(),
        child_frame_id: tf.child.clone(),
        translation: Some(fx_vector(&tf.pose.translation.vector)),
        rotation: Some(fx_quaternion(&tf.pose.rotation)),
    })
}

/// Decodes a `/tf` message.
pub fn decode_transform(ft: &FrameTransform) -> Result<Transform> {
    let t = required_time(&ft.timestamp)?;
    if ft.parent_frame_id.is_empty() || ft.child_frame_id.is_empty() {
        return layout("empty parent or child frame id");
    }
    Ok(Transform {
        t,
        parent: ft.parent_frame_id.clone(),
        child: ft.child_frame_id.clone(),
        pose: decode_pose(ft.translation.as_ref(), ft.rotation.as_ref())?,
    })
}
