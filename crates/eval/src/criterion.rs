//! When a detection counts as finding a ground-truth object.

use serde::{Deserialize, Serialize};
use stalefusion_geom::{Class, Detection};

use crate::error::EvalError;
use crate::matching::GroundTruth;

/// The rule that decides whether a detection and a ground-truth box of the same class may be
/// matched, and which of several candidates is the better one.
///
/// Serialized with a `kind` tag; omitted fields take their defaults:
/// `{ kind = "bev_center" }` is `BevCenter { car: 2.0, cyc: 1.0, ped: 1.0 }`,
/// `{ kind = "iou2d" }` is `Iou2d { threshold: 0.5 }`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum MatchCriterion {
    /// Distance of the 3D box centres in the camera frame's ground plane (over x and z; the
    /// camera y axis points down), metres. A pair matches when the distance is at most the
    /// class's radius (inclusive); the closer candidate is the better one.
    BevCenter {
        /// Radius for cars, metres.
        #[serde(default = "default_car_m")]
        car: f64,
        /// Radius for cyclists, metres.
        #[serde(default = "default_cyc_m")]
        cyc: f64,
        /// Radius for pedestrians, metres.
        #[serde(default = "default_ped_m")]
        ped: f64,
    },
    /// Intersection over union of the 2D image boxes. A pair matches when the IoU is at least
    /// `threshold` (inclusive); the higher IoU is the better candidate.
    Iou2d {
        /// Minimum IoU, in `(0, 1]`.
        #[serde(default = "default_iou")]
        threshold: f64,
    },
}

fn default_car_m() -> f64 {
    2.0
}
fn default_cyc_m() -> f64 {
    1.0
}
fn default_ped_m() -> f64 {
    1.0
}
fn default_iou() -> f64 {
    0.5
}

impl Default for MatchCriterion {
    /// [`MatchCriterion::bev_center`].
    fn default() -> Self {
        Self::bev_center()
    }
}

impl MatchCriterion {
    /// Centre distance in the ground plane with the default radii: Car 2 m, Cyc 1 m, Ped 1 m.
    pub fn bev_center() -> Self {
        Self::BevCenter {
            car: default_car_m(),
            cyc: default_cyc_m(),
            ped: default_ped_m(),
        }
    }

    /// 2D IoU with the default threshold 0.5.
    pub fn iou2d() -> Self {
        Self::Iou2d {
            threshold: default_iou(),
        }
    }

    /// A short name for tables and result files, e.g. `bev_center(car=2m;cyc=1m;ped=1m)` or
    /// `iou2d(0.5)` (no commas, so it needs no quoting in CSV).
    pub fn name(&self) -> String {
        match *self {
            Self::BevCenter { car, cyc, ped } => {
                format!("bev_center(car={car}m;cyc={cyc}m;ped={ped}m)")
            }
            Self::Iou2d { threshold } => format!("iou2d({threshold})"),
        }
    }

    /// Checks the values: radii finite and positive; IoU threshold in `(0, 1]`.
    pub fn validate(&self) -> Result<(), EvalError> {
        match *self {
            Self::BevCenter { car, cyc, ped } => {
                for (key, r) in [("car", car), ("cyc", cyc), ("ped", ped)] {
                    if !(r.is_finite() && r > 0.0) {
                        return Err(EvalError::Criterion(format!(
                            "bev_center.{key} must be a finite positive radius in metres, got {r}"
                        )));
                    }
                }
                Ok(())
            }
            Self::Iou2d { threshold } => {
                if threshold > 0.0 && threshold <= 1.0 {
                    Ok(())
                } else {
                    Err(EvalError::Criterion(format!(
                        "iou2d.threshold must be in (0, 1], got {threshold}"
                    )))
                }
            }
        }
    }

    /// How well `det` fits `gt`, higher is better (`-distance` or IoU), or `None` when the pair
    /// does not satisfy the criterion. Classes are not compared here (the matcher does).
    pub fn quality(&self, det: &Detection, gt: &GroundTruth) -> Option<f64> {
        match *self {
            Self::BevCenter { car, cyc, ped } => {
                let radius = match gt.class {
                    Class::Car => car,
                    Class::Cyc => cyc,
                    Class::Ped => ped,
                };
                let d = bev_distance(det, gt);
                (d <= radius).then_some(-d)
            }
            Self::Iou2d { threshold } => {
                let iou = det.box2.iou(&gt.box2);
                (iou >= threshold).then_some(iou)
            }
        }
    }
}

/// Distance of the 3D box centres over the camera frame's x and z axes, metres.
pub fn bev_distance(det: &Detection, gt: &GroundTruth) -> f64 {
    let dx = det.box3.center.x - gt.box3.center.x;
    let dz = det.box3.center.z - gt.box3.center.z;
    dx.hypot(dz)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_and_names() {
        assert_eq!(
            MatchCriterion::default(),
            MatchCriterion::BevCenter {
                car: 2.0,
                cyc: 1.0,
                ped: 1.0
            }
        );
        assert_eq!(
            MatchCriterion::default().name(),
            "bev_center(car=2m;cyc=1m;ped=1m)"
        );
        assert_eq!(MatchCriterion::iou2d().name(), "iou2d(0.5)");
    }

    #[test]
    fn serde_fills_defaults_and_rejects_unknown_fields() {
        let c: MatchCriterion = serde_json::from_str(r#"{"kind":"bev_center"}"#).unwrap();
        assert_eq!(c, MatchCriterion::bev_center());
        let c: MatchCriterion = serde_json::from_str(r#"{"kind":"bev_center","ped":0.5}"#).unwrap();
        assert_eq!(
            c,
            MatchCriterion::BevCenter {
                car: 2.0,
                cyc: 1.0,
                ped: 0.5
            }
        );
        let c: MatchCriterion = serde_json::from_str(r#"{"kind":"iou2d"}"#).unwrap();
        assert_eq!(c, MatchCriterion::Iou2d { threshold: 0.5 });
        assert!(serde_json::from_str::<MatchCriterion>(r#"{"kind":"iou2d","thr":0.7}"#).is_err());
        for c in [MatchCriterion::bev_center(), MatchCriterion::iou2d()] {
            let back: MatchCriterion =
                serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
            assert_eq!(back, c);
        }
    }

    #[test]
    fn validation() {
        assert!(MatchCriterion::bev_center().validate().is_ok());
        assert!(MatchCriterion::iou2d().validate().is_ok());
        let bad = MatchCriterion::BevCenter {
            car: 2.0,
            cyc: 0.0,
            ped: 1.0,
        };
        let msg = bad.validate().unwrap_err().to_string();
        assert!(msg.contains("bev_center.cyc"), "{msg}");
        assert!(
            MatchCriterion::BevCenter {
                car: f64::NAN,
                cyc: 1.0,
                ped: 1.0
            }
            .validate()
            .is_err()
        );
        for t in [0.0, -0.1, 1.5, f64::NAN] {
            assert!(MatchCriterion::Iou2d { threshold: t }.validate().is_err());
        }
        assert!(MatchCriterion::Iou2d { threshold: 1.0 }.validate().is_ok());
    }
}
