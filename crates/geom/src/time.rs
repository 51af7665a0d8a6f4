//! Time stamps: `u64` nanoseconds since an arbitrary epoch in logs, seconds in features.

/// A capture or arrival time in nanoseconds since the log's epoch.
pub type Nanos = u64;

/// Nanoseconds to seconds.
pub fn secs(t: Nanos) -> f64 {
    t as f64 * 1e-9
}

/// Seconds to nanoseconds, rounded to the nearest nanosecond; negative times clamp to 0.
pub fn to_nanos(t_s: f64) -> Nanos {
    if t_s <= 0.0 {
        0
    } else {
        (t_s * 1e9).round() as Nanos
    }
}

/// `a - b` in seconds, exact for differences below 2^53 ns (about 104 days).
pub fn secs_between(a: Nanos, b: Nanos) -> f64 {
    if a >= b {
        (a - b) as f64 * 1e-9
    } else {
        -((b - a) as f64 * 1e-9)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_difference() {
        assert_eq!(to_nanos(1.5), 1_500_000_000);
        assert_eq!(to_nanos(-3.0), 0);
        assert!((secs(2_500_000_000) - 2.5).abs() < 1e-12);
        // Large epochs keep nanosecond resolution in differences.
        let a = 1_700_000_000_000_000_123u64;
        let b = 1_700_000_000_000_000_000u64;
        assert!((secs_between(a, b) - 123e-9).abs() < 1e-15);
        assert!((secs_between(b, a) + 123e-9).abs() < 1e-15);
    }
}
