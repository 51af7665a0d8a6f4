//! What to do with stale data on the vehicle: the paper's recommendation (consume a modality
//! stale below a threshold, drop one staler than that) and the two extremes it is measured
//! against (always consume, always drop), and one per modality (drop a late image, consume a
//! late sweep).

use stalefusion_data::Staleness;
use stalefusion_fusion::Modality;

/// Staleness below this counts as on time (phase jitter, not a missed frame), seconds.
pub const ON_TIME_S: f64 = 0.02;

/// The policy's choice for one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Branch {
    /// Every modality on time (staleness within [`ON_TIME_S`] of zero).
    Fresh,
    /// A modality stale but kept, consumed as it is.
    ConsumeStale(Modality),
    /// A modality dropped at inference (inference-time modality dropout).
    Drop(Modality),
}

impl Branch {
    /// `fresh`, `consume-stale-<modality>` or `drop-<modality>`.
    pub fn name(self) -> String {
        match self {
            Branch::Fresh => "fresh".into(),
            Branch::ConsumeStale(m) => format!("consume-stale-{}", m.name()),
            Branch::Drop(m) => format!("drop-{}", m.name()),
        }
    }

    /// The modality dropped, if any.
    pub fn dropped(self) -> Option<Modality> {
        match self {
            Branch::Drop(m) => Some(m),
            _ => None,
        }
    }
}

/// How stale data are handled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Policy {
    /// The paper's recommendation: a modality staler than `threshold_s`, or missing, is
    /// dropped (the stalest one); one stale below it is consumed.
    Threshold {
        /// Seconds (the paper: 150 ms).
        threshold_s: f64,
    },
    /// Consume whatever arrived, however stale; only a missing modality is dropped.
    Consume,
    /// Drop the stalest modality that is not on time (or missing).
    Drop,
    /// Drop this modality whenever it is not on time (or missing) and consume any other
    /// stale one: `drop-camera` keeps a late LiDAR sweep (eq. 2 moves its points to the
    /// on-time `T_C`) but not a late image (whose pixels cannot be moved).
    DropStale(Modality),
}

impl Policy {
    /// Parses `threshold`, `consume`, `drop` or `drop-<modality>`; `threshold_s` is the
    /// threshold's.
    pub fn from_name(name: &str, threshold_s: f64) -> Result<Self, String> {
        if let Some(m) = name.strip_prefix("drop-") {
            return [Modality::Camera, Modality::Lidar, Modality::Radar]
                .into_iter()
                .find(|c| c.name() == m)
                .map(Policy::DropStale)
                .ok_or_else(|| {
                    format!(
                        "unknown policy {name:?}: expected drop-camera, drop-lidar or drop-radar"
                    )
                });
        }
        match name {
            "threshold" if threshold_s.is_finite() && threshold_s >= 0.0 => {
                Ok(Policy::Threshold { threshold_s })
            }
            "threshold" => Err(format!("the threshold must be >= 0 s, got {threshold_s}")),
            "consume" => Ok(Policy::Consume),
            "drop" => Ok(Policy::Drop),
            other => Err(format!(
                "unknown policy {other:?}: expected threshold, consume, drop or drop-<modality>"
            )),
        }
    }

    /// The name in tables: `threshold-150ms`, `consume`, `drop` or `drop-camera`.
    pub fn name(&self) -> String {
        match self {
            Policy::Threshold { threshold_s } => format!("threshold-{:.0}ms", threshold_s * 1e3),
            Policy::Consume => "consume".into(),
            Policy::Drop => "drop".into(),
            Policy::DropStale(m) => format!("drop-{}", m.name()),
        }
    }

    /// The staleness above which modality `m` is dropped, seconds.
    fn threshold_s(&self, m: Modality) -> f64 {
        match *self {
            Policy::Threshold { threshold_s } => threshold_s,
            Policy::Consume => f64::INFINITY,
            Policy::Drop => ON_TIME_S,
            Policy::DropStale(d) if d == m => ON_TIME_S,
            Policy::DropStale(_) => f64::INFINITY,
        }
    }

    /// The choice for one sample of the given staleness.
    pub fn decide(&self, s: &Staleness) -> Branch {
        let staleness = [
            (Modality::Lidar, s.lidar_s),
            (Modality::Camera, Some(s.camera_s)),
            (Modality::Radar, s.radar_s),
        ];
        let mut worst: Option<(Modality, f64)> = None;
        let mut stale: Option<(Modality, f64)> = None;
        for (m, v) in staleness {
            // A missing modality is dropped under every policy: it counts as infinitely stale.
            let (v, over) = match v {
                Some(v) => (v, v > self.threshold_s(m)),
                None => (f64::INFINITY, true),
            };
            if over && worst.is_none_or(|(_, w)| v > w) {
                worst = Some((m, v));
            }
            if !over && v > ON_TIME_S && stale.is_none_or(|(_, w)| v > w) {
                stale = Some((m, v));
            }
        }
        match (worst, stale) {
            (Some((m, _)), _) => Branch::Drop(m),
            (None, Some((m, _))) => Branch::ConsumeStale(m),
            (None, None) => Branch::Fresh,
        }
    }
}

/// How old the data a sample's detections are made from are: the largest staleness among the
/// modalities present and not dropped (`drop`, which holds the set's and the policy's
/// dropped modalities), at least 0 (data newer than on time are not older); `None` when every
/// modality is dropped or missing. Seconds.
pub fn consumed_staleness(s: &Staleness, drop: &[Modality]) -> Option<f64> {
    [
        (Modality::Camera, Some(s.camera_s)),
        (Modality::Lidar, s.lidar_s),
        (Modality::Radar, s.radar_s),
    ]
    .into_iter()
    .filter(|(m, _)| !drop.contains(m))
    .filter_map(|(_, v)| v)
    .map(|v| v.max(0.0))
    .reduce(f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn st(camera_s: f64, lidar_s: Option<f64>, radar_s: Option<f64>) -> Staleness {
        Staleness {
            camera_s,
            lidar_s,
            radar_s,
        }
    }

    #[test]
    fn the_threshold_policy_consumes_below_and_drops_above_or_missing() {
        let p = Policy::Threshold { threshold_s: 0.15 };
        assert_eq!(p.decide(&st(0.0, Some(0.0), Some(0.01))), Branch::Fresh);
        assert_eq!(
            p.decide(&st(0.1, Some(0.0), Some(0.0))),
            Branch::ConsumeStale(Modality::Camera)
        );
        assert_eq!(
            p.decide(&st(0.2, Some(0.0), Some(0.0))),
            Branch::Drop(Modality::Camera)
        );
        assert_eq!(
            p.decide(&st(0.0, None, Some(0.0))),
            Branch::Drop(Modality::Lidar)
        );
        // Two modalities over the threshold: the stalest (a missing one counts as infinitely
        // stale) is dropped.
        assert_eq!(
            p.decide(&st(0.3, Some(0.2), None)),
            Branch::Drop(Modality::Radar)
        );
        assert_eq!(
            p.decide(&st(0.3, Some(0.2), Some(0.0))),
            Branch::Drop(Modality::Camera)
        );
        assert_eq!(Branch::Drop(Modality::Camera).name(), "drop-camera");
        assert_eq!(
            Branch::ConsumeStale(Modality::Lidar).name(),
            "consume-stale-lidar"
        );
        assert_eq!(p.name(), "threshold-150ms");
    }

    #[test]
    fn the_extremes_consume_everything_present_or_drop_everything_late() {
        let late = st(0.3, Some(0.0), Some(0.0));
        assert_eq!(
            Policy::Consume.decide(&late),
            Branch::ConsumeStale(Modality::Camera)
        );
        assert_eq!(Policy::Drop.decide(&late), Branch::Drop(Modality::Camera));
        let slightly = st(0.05, Some(0.0), Some(0.0));
        assert_eq!(
            Policy::Drop.decide(&slightly),
            Branch::Drop(Modality::Camera)
        );
        // Missing data cannot be consumed: dropped by every policy.
        let missing = st(0.0, None, Some(0.0));
        for p in [Policy::Consume, Policy::Drop] {
            assert_eq!(p.decide(&missing), Branch::Drop(Modality::Lidar));
        }
        // Within the on-time band: fresh under every policy.
        let fresh = st(0.01, Some(0.0), Some(0.015));
        for p in [
            Policy::Consume,
            Policy::Drop,
            Policy::Threshold { threshold_s: 0.15 },
        ] {
            assert_eq!(p.decide(&fresh), Branch::Fresh);
        }
        assert_eq!(Policy::from_name("drop", 0.15), Ok(Policy::Drop));
        assert_eq!(
            Policy::from_name("threshold", 0.1),
            Ok(Policy::Threshold { threshold_s: 0.1 })
        );
        assert!(Policy::from_name("threshold", -1.0).is_err());
        let e = Policy::from_name("sometimes", 0.1).unwrap_err();
        assert!(e.contains("sometimes") && e.contains("consume"), "{e}");
    }

    #[test]
    fn drop_camera_drops_a_late_image_and_consumes_a_late_sweep() {
        let p = Policy::from_name("drop-camera", 0.15).expect("policy");
        assert_eq!(p, Policy::DropStale(Modality::Camera));
        assert_eq!(p.name(), "drop-camera");
        // A late image (however little) is dropped, a late sweep of any age is consumed.
        assert_eq!(
            p.decide(&st(0.05, Some(0.0), Some(0.0))),
            Branch::Drop(Modality::Camera)
        );
        assert_eq!(
            p.decide(&st(0.0, Some(0.3), Some(0.0))),
            Branch::ConsumeStale(Modality::Lidar)
        );
        // Both late: the image goes, the sweep stays and is what the detections are made of.
        let both = st(0.1, Some(0.1), Some(0.0));
        assert_eq!(p.decide(&both), Branch::Drop(Modality::Camera));
        let d: Vec<Modality> = p.decide(&both).dropped().into_iter().collect();
        assert_eq!(consumed_staleness(&both, &d), Some(0.1));
        // A missing sweep is still dropped; an image in the on-time band is kept.
        assert_eq!(
            p.decide(&st(0.0, None, Some(0.0))),
            Branch::Drop(Modality::Lidar)
        );
        assert_eq!(p.decide(&st(0.01, Some(0.0), Some(0.0))), Branch::Fresh);
        assert_eq!(
            Policy::from_name("drop-lidar", 0.0),
            Ok(Policy::DropStale(Modality::Lidar))
        );
        let e = Policy::from_name("drop-sonar", 0.0).unwrap_err();
        assert!(e.contains("drop-sonar") && e.contains("drop-camera"), "{e}");
    }

    #[test]
    fn the_consumed_staleness_is_that_of_the_stalest_modality_kept() {
        let s = st(0.2, Some(0.05), Some(-0.03));
        assert_eq!(consumed_staleness(&s, &[]), Some(0.2));
        assert_eq!(consumed_staleness(&s, &[Modality::Camera]), Some(0.05));
        // Radar newer than on time counts as fresh, not as negative age.
        assert_eq!(
            consumed_staleness(&s, &[Modality::Camera, Modality::Lidar]),
            Some(0.0)
        );
        assert_eq!(
            consumed_staleness(&st(0.0, None, None), &[Modality::Camera]),
            None
        );
        // What a policy drops is what it does not consume.
        let p = Policy::Threshold { threshold_s: 0.15 };
        let d: Vec<Modality> = p.decide(&s).dropped().into_iter().collect();
        assert_eq!(consumed_staleness(&s, &d), Some(0.05));
        let d: Vec<Modality> = Policy::Consume.decide(&s).dropped().into_iter().collect();
        assert_eq!(consumed_staleness(&s, &d), Some(0.2));
    }
}
