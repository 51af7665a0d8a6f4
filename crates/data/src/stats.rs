//! Dataset statistics (for `stalefusion dataset stats`): samples, objects per class (with their
//! range buckets and depths), points per sample, staleness per modality, and the
//! `T_C - T_L` / `T_R - T_L` offsets of paper Fig. 2.

use std::fmt;

use stalefusion_geom::range::{RANGE_BUCKETS, ground_range_m, range_bucket, range_label};
use stalefusion_geom::{Class, secs_between};

use crate::sample::Sample;

/// A running summary of numbers: count, mean, min, max and quantiles.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Summary {
    values: Vec<f64>,
}

impl Summary {
    /// Adds a value (non-finite values are ignored).
    pub fn add(&mut self, v: f64) {
        if v.is_finite() {
            self.values.push(v);
        }
    }

    /// Number of values.
    pub fn count(&self) -> usize {
        self.values.len()
    }

    /// Mean (NaN when empty).
    pub fn mean(&self) -> f64 {
        self.values.iter().sum::<f64>() / self.values.len() as f64
    }

    /// `exp(mean ln v)` of the positive values (NaN when there is none): e.g. the depth prior
    /// of a 3D head that regresses `ln z`.
    pub fn geometric_mean(&self) -> f64 {
        let logs: Vec<f64> = self
            .values
            .iter()
            .filter(|&&v| v > 0.0)
            .map(|v| v.ln())
            .collect();
        (logs.iter().sum::<f64>() / logs.len() as f64).exp()
    }

    /// The `q` quantile (`0..=1`, nearest rank; NaN when empty).
    pub fn quantile(&self, q: f64) -> f64 {
        if self.values.is_empty() {
            return f64::NAN;
        }
        let mut v = self.values.clone();
        v.sort_by(f64::total_cmp);
        let i = ((v.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
        v[i]
    }

    /// Fraction of values above `x`.
    pub fn fraction_above(&self, x: f64) -> f64 {
        if self.values.is_empty() {
            return 0.0;
        }
        self.values.iter().filter(|&&v| v > x).count() as f64 / self.values.len() as f64
    }
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.values.is_empty() {
            return write!(f, "-");
        }
        write!(
            f,
            "mean {:.3}, min {:.3}, p50 {:.3}, p95 {:.3}, max {:.3}",
            self.mean(),
            self.quantile(0.0),
            self.quantile(0.5),
            self.quantile(0.95),
            self.quantile(1.0)
        )
    }
}

/// Statistics over assembled samples.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Stats {
    /// Samples added.
    pub samples: usize,
    /// Samples with at least one warning.
    pub with_warnings: usize,
    /// Positive (not ignored) objects per class, in [`Class::ALL`] order.
    pub positives: [usize; 3],
    /// Ignored objects per class.
    pub ignored: [usize; 3],
    /// Positive objects per class and range bucket ([`stalefusion_geom::range`]).
    pub positives_by_range: [[usize; RANGE_BUCKETS]; 3],
    /// Depth `z` of the positive objects' centres per class, metres (camera frame).
    pub depth_m: [Summary; 3],
    /// LiDAR points in view per sample.
    pub lidar_points: Summary,
    /// Radar points in view per sample.
    pub radar_points: Summary,
    /// Non-empty LiDAR pillars per sample.
    pub lidar_pillars: Summary,
    /// Camera staleness, seconds.
    pub camera_staleness_s: Summary,
    /// LiDAR staleness, seconds.
    pub lidar_staleness_s: Summary,
    /// Radar staleness, seconds.
    pub radar_staleness_s: Summary,
    /// `T_C - T_L` (used frame, used sweep), seconds.
    pub t_c_minus_t_l_s: Summary,
    /// `T_R - T_L` (radar buffer end, used sweep), seconds.
    pub t_r_minus_t_l_s: Summary,
}

impl Stats {
    /// Adds one sample.
    pub fn add(&mut self, s: &Sample) {
        self.samples += 1;
        self.with_warnings += usize::from(!s.warnings.is_empty());
        for t in &s.targets {
            let c = t.class.index();
            if t.ignore {
                self.ignored[c] += 1;
            } else {
                self.positives[c] += 1;
                let centre = &t.box3.center;
                self.positives_by_range[c][range_bucket(ground_range_m(centre))] += 1;
                self.depth_m[c].add(centre.z);
            }
        }
        self.lidar_points.add(s.lidar.len() as f64);
        self.radar_points.add(s.radar.len() as f64);
        self.lidar_pillars.add(s.lidar_pillars.len() as f64);
        let st = &s.meta.staleness;
        self.camera_staleness_s.add(st.camera_s);
        if let Some(x) = st.lidar_s {
            self.lidar_staleness_s.add(x);
        }
        if let Some(x) = st.radar_s {
            self.radar_staleness_s.add(x);
        }
        if let Some(t_l) = s.meta.lidar_t_l {
            self.t_c_minus_t_l_s.add(secs_between(s.meta.t_c, t_l));
            if let Some(t_r) = s.meta.t_r {
                self.t_r_minus_t_l_s.add(secs_between(t_r, t_l));
            }
        }
    }
}

impl fmt::Display for Stats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "samples: {} ({} with warnings)",
            self.samples, self.with_warnings
        )?;
        for c in Class::ALL {
            let i = c.index();
            write!(
                f,
                "  {c}: {} objects ({} ignored); positives by range:",
                self.positives[i] + self.ignored[i],
                self.ignored[i]
            )?;
            for (b, n) in self.positives_by_range[i].iter().enumerate() {
                write!(f, " {} {n},", range_label(b))?;
            }
            writeln!(
                f,
                " depth z (m) {}, geometric mean {:.1}",
                self.depth_m[i],
                self.depth_m[i].geometric_mean()
            )?;
        }
        writeln!(f, "LiDAR points / sample: {}", self.lidar_points)?;
        writeln!(f, "radar points / sample: {}", self.radar_points)?;
        writeln!(f, "LiDAR pillars / sample: {}", self.lidar_pillars)?;
        let stale = |s: &Summary| 100.0 * s.fraction_above(0.05);
        writeln!(
            f,
            "camera staleness (s): {} ({:.1} % > 50 ms)",
            self.camera_staleness_s,
            stale(&self.camera_staleness_s)
        )?;
        writeln!(
            f,
            "LiDAR staleness (s):  {} ({:.1} % > 50 ms)",
            self.lidar_staleness_s,
            stale(&self.lidar_staleness_s)
        )?;
        writeln!(
            f,
            "radar staleness (s):  {} ({:.1} % > 50 ms)",
            self.radar_staleness_s,
            stale(&self.radar_staleness_s)
        )?;
        writeln!(f, "T_C - T_L (s): {}", self.t_c_minus_t_l_s)?;
        write!(f, "T_R - T_L (s): {}", self.t_r_minus_t_l_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_quantiles() {
        let mut s = Summary::default();
        for v in [3.0, 1.0, 2.0, f64::NAN, 4.0, 5.0] {
            s.add(v);
        }
        assert_eq!(s.count(), 5);
        assert_eq!(s.mean(), 3.0);
        assert_eq!(s.quantile(0.5), 3.0);
        assert_eq!(s.quantile(1.0), 5.0);
        assert_eq!(s.fraction_above(3.5), 0.4);
        assert!((s.geometric_mean() - 120f64.powf(0.2)).abs() < 1e-12);
        assert_eq!(Summary::default().to_string(), "-");
    }
}
