//! Time offsets and the velocities of sensors and object points (Doppler, motion blur).

use crate::scene::World;
use nalgebra::{Point3, Vector3};
use stalefusion_geom::{Nanos, Pose};

/// `t + dt_s` in nanoseconds, clamped at 0 (the log epoch).
pub(crate) fn offset_time(t: Nanos, dt_s: f64) -> Nanos {
    let dt = (dt_s * 1e9).round();
    if dt >= 0.0 {
        t.saturating_add(dt as u64)
    } else {
        t.saturating_sub((-dt) as u64)
    }
}

/// The sensor's world-frame velocity at `t`: the ego's velocity plus the yaw-rate lever arm
/// `omega x r` of the mount offset `r` (rotated into the world).
pub(crate) fn sensor_velocity(world: &World, ego_from_sensor: &Pose, t: Nanos) -> Vector3<f64> {
    let v = world.ego.velocity_at(t);
    let omega = world.ego.yaw_rate_at(t);
    let r = world.ego_pose(t).rotation * ego_from_sensor.translation.vector;
    v + Vector3::new(-omega * r.y, omega * r.x, 0.0)
}

/// World-frame velocity of the point `p` of object `i` at `t` (translation plus the object's
/// own yaw rate about its origin).
pub(crate) fn object_point_velocity(
    world: &World,
    i: usize,
    p: &Point3<f64>,
    t: Nanos,
) -> Vector3<f64> {
    use crate::scene::Motion;
    let obj = &world.objects[i];
    match &obj.motion {
        Motion::Static(_) => Vector3::zeros(),
        Motion::Moving(traj) => {
            let omega = traj.yaw_rate_at(t);
            let c = obj.pose_at(t).translation.vector;
            let r = p.coords - c;
            traj.velocity_at(t) + Vector3::new(-omega * r.y, omega * r.x, 0.0)
        }
    }
}
