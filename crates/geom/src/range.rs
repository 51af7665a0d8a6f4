//! Range buckets: the distances at which detections and objects are reported separately.

use nalgebra::Point3;

/// Upper edges of the range buckets, metres of ground-plane distance from the camera; the last
/// bucket (above the last edge) is open.
pub const RANGE_EDGES_M: [f64; 2] = [20.0, 40.0];

/// Number of range buckets.
pub const RANGE_BUCKETS: usize = RANGE_EDGES_M.len() + 1;

/// Ground-plane distance of a point in a camera frame (OpenCV axes: over x and z), metres.
pub fn ground_range_m(p: &Point3<f64>) -> f64 {
    p.x.hypot(p.z)
}

/// The bucket of a distance: `0` below the first edge, ..., `RANGE_BUCKETS - 1` at or above
/// the last (lower edges closed).
pub fn range_bucket(range_m: f64) -> usize {
    RANGE_EDGES_M
        .iter()
        .position(|&edge| range_m < edge)
        .unwrap_or(RANGE_EDGES_M.len())
}

/// A bucket's label, e.g. `0-20 m` or `>40 m`.
pub fn range_label(bucket: usize) -> String {
    let lo = if bucket == 0 {
        0.0
    } else {
        RANGE_EDGES_M[bucket - 1]
    };
    match RANGE_EDGES_M.get(bucket) {
        Some(hi) => format!("{lo}-{hi} m"),
        None => format!(">{lo} m"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_have_closed_lower_edges() {
        assert_eq!(range_bucket(0.0), 0);
        assert_eq!(range_bucket(19.99), 0);
        assert_eq!(range_bucket(20.0), 1);
        assert_eq!(range_bucket(40.0), 2);
        assert_eq!(range_label(0), "0-20 m");
        assert_eq!(range_label(1), "20-40 m");
        assert_eq!(range_label(2), ">40 m");
        assert_eq!(ground_range_m(&Point3::new(3.0, -7.0, 4.0)), 5.0);
    }
}
