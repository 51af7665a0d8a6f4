//! The procedural world generator: a grid city with lanes, markings, kerbs, sidewalks and lots;
//! static clutter along the ego's route; labelled agents (cars, cyclists, pedestrians) moving
//! in simulated traffic; and the ego's own drive. [`generate`] turns a [`WorldConfig`] and a
//! seed into a [`World`], deterministically (same config and seed: identical world).
//!
//! How it is built:
//! 1. A road grid with random block sizes ([`CityGround`] is its ground surface).
//! 2. The ego starts near the origin, 15-45 m before an intersection where (by default) it
//!    turns right, with priority over the crossing road; later it changes lanes and turns at
//!    random, and stops for signals, leaders, crossing pedestrians and once at random.
//! 3. Cars, cyclists and walking pedestrians spawn on lanes and sidewalks within
//!    `spawn_radius_m` of the ego's planned route, in both directions; standing pedestrians
//!    on the sidewalks.
//! 4. Everyone moves together in a 10 ms step traffic simulation (IDM car following,
//!    signals or priority intersections, yielding; see `traffic.rs`). An agent whose box would ever overlap another's or the ego's is
//!    dropped, so the truth never shows a collision.
//! 5. Buildings, poles, trees, signals and parked cars are placed within `clutter_radius_m` of
//!    where the ego actually drove.
//!
//! The ego is not an object of the world: its trajectory is [`World::ego`] (`world <- ego`,
//! origin under the rear axle); [`ego_footprint`] gives its box.

mod bodies;
mod clutter;
mod config;
mod noise;
mod path;
mod roads;
mod spawn;
mod traffic;

#[cfg(test)]
mod tests;

pub use config::{Kinematics, WorldConfig};
pub use roads::CityGround;

use crate::scene::{Motion, Object, ObjectKind, Trajectory, World};
use clutter::ClutterKind;
use nalgebra::{Point3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use roads::Grid;
use stalefusion_config::seed::splitmix64;
use stalefusion_geom::{Box3, Class, Nanos, Pose, planar_pose};
use std::sync::Arc;
use traffic::{Control, DT, Role, SimContext};

/// Sampling period of every trajectory: 10 ms (the ego's 100 Hz pose rate).
pub const PERIOD_NS: Nanos = 10_000_000;

/// Why a world could not be generated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WorldError {
    /// A config field has a value outside its valid range.
    #[error("world config: `{field}` {reason}")]
    Invalid {
        /// The field's name as written in the config.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// The requested segment duration cannot be simulated.
    #[error("world duration_s must be a finite number in (0, {max}] seconds (got {got})")]
    Duration {
        /// The duration asked for.
        got: f64,
        /// The longest supported.
        max: f64,
    },
}

/// The ego's box at `ego_pose` (`world <- ego`, origin under the rear axle): the configured
/// length and width, 1.6 m tall, standing on the ground.
pub fn ego_footprint(config: &WorldConfig, ego_pose: &Pose) -> Box3 {
    let ahead = config.ego_length_m / 2.0 - config.ego_rear_overhang_m;
    let c = ego_pose * Point3::new(ahead, 0.0, 0.8);
    let yaw = ego_pose.rotation.euler_angles().2;
    Box3::upright(
        c,
        Vector3::new(config.ego_length_m, config.ego_width_m, 1.6),
        yaw,
        Vector3::zeros(),
    )
}

/// A planar oriented rectangle (footprints, for overlap tests).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Rect {
    pub c: [f64; 2],
    pub yaw: f64,
    /// Half length (along the heading).
    pub hl: f64,
    /// Half width.
    pub hw: f64,
}

impl Rect {
    /// Whether two rectangles overlap (separating axis test).
    pub fn overlaps(&self, o: &Rect) -> bool {
        let (dx, dy) = (o.c[0] - self.c[0], o.c[1] - self.c[1]);
        let reach = self.hl.hypot(self.hw) + o.hl.hypot(o.hw);
        if dx * dx + dy * dy > reach * reach {
            return false;
        }
        let axes = |r: &Rect| {
            let (c, s) = (r.yaw.cos(), r.yaw.sin());
            [[c, s], [-s, c]]
        };
        let (a, b) = (axes(self), axes(o));
        for ax in a.iter().chain(b.iter()) {
            let proj = |r: &Rect, rx: &[[f64; 2]; 2]| {
                r.hl * (rx[0][0] * ax[0] + rx[0][1] * ax[1]).abs()
                    + r.hw * (rx[1][0] * ax[0] + rx[1][1] * ax[1]).abs()
            };
            let dist = (dx * ax[0] + dy * ax[1]).abs();
            if dist > proj(self, &a) + proj(o, &b) {
                return false;
            }
        }
        true
    }
}

/// RNG streams, one per purpose, so changing how much one part draws leaves the others alone.
mod stream {
    pub const LAYOUT: u64 = 1;
    pub const EGO: u64 = 2;
    pub const AGENTS: u64 = 3;
    pub const CLUTTER: u64 = 4;
    pub const GROUND: u64 = 5;
    pub const SIGNALS: u64 = 6;
}

fn rng_for(seed: u64, stream: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(splitmix64(
        seed ^ splitmix64(stream.wrapping_mul(0xA24B_AED4_963E_E407)),
    ))
}

/// Generates the world of one segment: trajectories start at `t0` and are sampled every 10 ms
/// over `duration_s` seconds (plus the final sample). Deterministic in `(config, seed)`.
pub fn generate(
    config: &WorldConfig,
    seed: u64,
    t0: Nanos,
    duration_s: f64,
) -> Result<World, WorldError> {
    config.validate()?;
    if !(duration_s.is_finite() && duration_s > 0.0 && duration_s <= config::MAX_DURATION_S) {
        return Err(WorldError::Duration {
            got: duration_s,
            max: config::MAX_DURATION_S,
        });
    }
    let steps = (duration_s / DT - 1e-9).ceil().max(1.0) as usize;
    let grid = Grid::generate(
        config,
        grid_extent(config, duration_s),
        &mut rng_for(seed, stream::LAYOUT),
    );

    let mut control = Control {
        signal_fraction: config.signal_fraction,
        cycle: config.signal_cycle_s,
        salt: splitmix64(seed ^ stream::SIGNALS),
        overrides: Vec::new(),
    };
    let ego = spawn::ego(
        config,
        &grid,
        &mut control,
        &mut rng_for(seed, stream::EGO),
        duration_s,
    );
    let ahead = 0.45 * config.ego_max_speed_mps * duration_s + 30.0;
    let route = spawn::route_samples(&ego, ahead);
    let ego_rect = {
        // Keep spawns well clear behind the ego and ahead of it up to its first intersection,
        // so no leader can hold it up before its first turn.
        let behind = ego.s + ego.center_ahead - ego.length / 2.0 - 12.0;
        let first_junction = ego.path.pieces.get(1).map_or(0.0, |p| p.s0 + 8.0);
        let ahead = (ego.s + ego.center_ahead + ego.length / 2.0 + 12.0).max(first_junction);
        // The ego starts on a straight road: extrapolate along its heading.
        let (x, y, yaw) = ego.path.at(ego.s, 0);
        let mid = (behind + ahead) / 2.0 - ego.s;
        Rect {
            c: [x + mid * yaw.cos(), y + mid * yaw.sin()],
            yaw,
            hl: (ahead - behind) / 2.0,
            hw: ego.width / 2.0 + 0.3,
        }
    };

    let mut rng = rng_for(seed, stream::AGENTS);
    let mut spawner = spawn::Spawner::new(&grid, config, route, duration_s);
    spawner.occupied.push(ego_rect);
    let mut movers = vec![ego];
    let mut looks = vec![None];
    let walkers_total = config.pedestrians as f64 * (1.0 - config.pedestrian_standing_fraction);
    let walkers = walkers_total.round() as u32;
    let standing_n = config.pedestrians.saturating_sub(walkers);
    let crossers = (walkers as f64 * config.pedestrian_crossing_fraction).round() as u32;
    for _ in 0..config.moving_cars {
        if let Some((m, l)) = spawner.vehicle(&mut rng, Role::Car) {
            movers.push(m);
            looks.push(Some(l));
        }
    }
    for _ in 0..config.cyclists {
        if let Some((m, l)) = spawner.vehicle(&mut rng, Role::Cyclist) {
            movers.push(m);
            looks.push(Some(l));
        }
    }
    for k in 0..walkers {
        if let Some((m, l)) = spawner.walker(&mut rng, k < crossers) {
            movers.push(m);
            looks.push(Some(l));
        }
    }
    let mut standing = Vec::new();
    for _ in 0..standing_n {
        standing.extend(spawner.standing(&mut rng));
    }

    let ctx = SimContext {
        control,
        lateral_accel: config.turn_lateral_accel_mps2,
    };
    traffic::settle_initial_speeds(&mut movers, &ctx);
    traffic::simulate(&mut movers, &ctx, steps);

    let keep = collision_free(config, &movers, &standing, steps);

    let ego_traj = Arc::new(Trajectory {
        t0,
        period_ns: PERIOD_NS,
        states: std::mem::take(&mut movers[0].states),
    });
    let driven: Vec<[f64; 2]> = ego_traj
        .states
        .iter()
        .step_by(25)
        .map(|s| [s.x, s.y])
        .collect();
    let items = clutter::generate(
        config,
        &grid,
        &driven,
        &ctx.control,
        &mut rng_for(seed, stream::CLUTTER),
    );

    let mut objects = Vec::new();
    let mut track_id = 0u64;
    let mut next_id = || {
        track_id += 1;
        Some(track_id)
    };
    for (k, (m, look)) in movers.iter_mut().zip(looks).enumerate().skip(1) {
        let Some(look) = look else { continue };
        if !keep.movers[k] {
            continue;
        }
        let traj = Arc::new(Trajectory {
            t0,
            period_ns: PERIOD_NS,
            states: std::mem::take(&mut m.states),
        });
        objects.push(agent_object(
            look.body,
            look.class,
            Motion::Moving(traj),
            next_id(),
        ));
    }
    for (k, s) in standing.into_iter().enumerate() {
        if keep.standing[k] {
            objects.push(agent_object(
                s.body,
                Class::Ped,
                Motion::Static(planar_pose(s.x, s.y, 0.0, s.yaw)),
                next_id(),
            ));
        }
    }
    for item in items.iter().filter(|i| i.kind == ClutterKind::ParkedCar) {
        let pose = planar_pose(item.x, item.y, 0.0, item.yaw);
        objects.push(agent_object(
            item.body.clone(),
            Class::Car,
            Motion::Static(pose),
            next_id(),
        ));
    }
    for kind in [ClutterKind::Building, ClutterKind::Pole, ClutterKind::Tree] {
        for item in items.iter().filter(|i| i.kind == kind) {
            let kind = match kind {
                ClutterKind::Building => ObjectKind::Building,
                ClutterKind::Pole => ObjectKind::Pole,
                _ => ObjectKind::Tree,
            };
            let pose = planar_pose(item.x, item.y, 0.0, item.yaw);
            objects.push(Object {
                kind,
                track_id: None,
                bound_radius: bodies::bound_radius(&item.body.parts),
                parts: item.body.parts.clone(),
                label_size: item.body.size,
                motion: Motion::Static(pose),
            });
        }
    }
    let ground = CityGround::new(grid, splitmix64(seed ^ stream::GROUND));
    Ok(World {
        ground: Box::new(ground),
        objects,
        ego: ego_traj,
    })
}

/// Half the side of the square the road grid covers: as far as anyone can drive in the segment,
/// plus the spawn and clutter radii and a margin, so no route runs off the grid.
fn grid_extent(config: &WorldConfig, duration_s: f64) -> f64 {
    let fastest = config
        .ego_max_speed_mps
        .max(config.car_speed_max_mps)
        .max(config.cyclist_speed_max_mps);
    fastest * duration_s
        + config.spawn_radius_m
        + config.clutter_radius_m
        + 2.0 * config.block_size_max_m
        + 300.0
}

fn agent_object(body: bodies::Body, class: Class, motion: Motion, track_id: Option<u64>) -> Object {
    Object {
        kind: ObjectKind::Agent(class),
        track_id,
        bound_radius: bodies::bound_radius(&body.parts),
        parts: body.parts,
        label_size: body.size,
        motion,
    }
}

/// Which agents to keep: checking every 0.1 s, an agent whose footprint overlaps the ego's or
/// an earlier-spawned agent's is dropped (the ego is never dropped).
struct Keep {
    movers: Vec<bool>,
    standing: Vec<bool>,
}

fn collision_free(
    config: &WorldConfig,
    movers: &[traffic::Mover],
    standing: &[spawn::Standing],
    steps: usize,
) -> Keep {
    let mut keep = Keep {
        movers: vec![true; movers.len()],
        standing: vec![true; standing.len()],
    };
    let fixed: Vec<Rect> = standing
        .iter()
        .map(|s| Rect {
            c: [s.x, s.y],
            yaw: s.yaw,
            hl: s.body.size.x / 2.0,
            hw: s.body.size.y / 2.0,
        })
        .collect();
    let ahead = config.ego_length_m / 2.0 - config.ego_rear_overhang_m;
    let mut rects: Vec<Rect> = Vec::with_capacity(movers.len());
    let mut k = 0;
    loop {
        rects.clear();
        for (i, m) in movers.iter().enumerate() {
            let st = m.states[k.min(m.states.len() - 1)];
            let off = if i == 0 { ahead } else { 0.0 };
            let c = [st.x + off * st.yaw.cos(), st.y + off * st.yaw.sin()];
            rects.push(Rect {
                c,
                yaw: st.yaw,
                hl: m.length / 2.0,
                hw: m.width / 2.0,
            });
        }
        for i in 1..movers.len() {
            if !keep.movers[i] {
                continue;
            }
            if (0..i).any(|j| keep.movers[j] && rects[i].overlaps(&rects[j])) {
                keep.movers[i] = false;
            }
        }
        for (s, r) in fixed.iter().enumerate() {
            if keep.standing[s]
                && ((0..movers.len()).any(|j| keep.movers[j] && r.overlaps(&rects[j]))
                    || (0..s).any(|t| keep.standing[t] && r.overlaps(&fixed[t])))
            {
                keep.standing[s] = false;
            }
        }
        if k >= steps {
            break;
        }
        k = (k + 10).min(steps);
    }
    keep
}
