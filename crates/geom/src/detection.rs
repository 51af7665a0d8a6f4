//! A detected object: what the detector outputs and what evaluation and the tools consume.

use serde::{Deserialize, Serialize};

use crate::boxes::{Box2, Box3};
use crate::class::Class;

/// One detection in one camera image.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    /// The predicted class.
    pub class: Class,
    /// Confidence in `0..1` (the sigmoid of the class logit).
    pub score: f32,
    /// The 2D box in pixels.
    pub box2: Box2,
    /// The 3D box and its velocity in the camera frame at the image's capture time `T_C`
    /// (OpenCV axes); upright, see [`Box3::in_camera`].
    pub box3: Box3,
}
