//! Tests of the world generator against known answers: determinism, speed limits, kinematic
//! consistency, where agents drive and walk, no overlaps, constant-velocity mode, config errors.

use super::roads::{Grid, Zone};
use super::*;
use crate::scene::{Material, Motion, State};
use stalefusion_geom::{Class, Nanos};
use std::sync::OnceLock;

const T0: Nanos = 0;
const DURATION: f64 = 22.0;

/// The default world for seed 7, generated once for all tests that only read it.
fn default_world() -> &'static World {
    static W: OnceLock<World> = OnceLock::new();
    W.get_or_init(|| generate(&WorldConfig::default(), 7, T0, DURATION).unwrap())
}

fn moving(w: &World) -> impl Iterator<Item = (&Object, Class, &Trajectory)> {
    w.objects
        .iter()
        .filter_map(|o| match (&o.motion, o.class()) {
            (Motion::Moving(t), Some(c)) => Some((o, c, t.as_ref())),
            _ => None,
        })
}

fn footprint(o: &Object, t: Nanos) -> Rect {
    let b = o.label_box(t);
    Rect {
        c: [b.center.x, b.center.y],
        yaw: b.yaw_z(),
        hl: b.size.x / 2.0,
        hw: b.size.y / 2.0,
    }
}

fn ego_rect(config: &WorldConfig, w: &World, t: Nanos) -> Rect {
    let b = ego_footprint(config, &w.ego_pose(t));
    Rect {
        c: [b.center.x, b.center.y],
        yaw: b.yaw_z(),
        hl: b.size.x / 2.0,
        hw: b.size.y / 2.0,
    }
}

fn time_of(traj: &Trajectory, k: usize) -> Nanos {
    traj.t0 + k as u64 * traj.period_ns
}

#[test]
fn same_seed_same_world_other_seed_other_world() {
    let cfg = WorldConfig {
        moving_cars: 8,
        cyclists: 2,
        pedestrians: 10,
        ..WorldConfig::default()
    };
    let a = generate(&cfg, 11, T0, 8.0).unwrap();
    let b = generate(&cfg, 11, T0, 8.0).unwrap();
    let c = generate(&cfg, 12, T0, 8.0).unwrap();
    assert_eq!(
        a.objects, b.objects,
        "objects (parts, poses, trajectories) must be identical"
    );
    assert_eq!(a.ego, b.ego);
    assert_ne!(a.objects, c.objects);
    assert_ne!(a.ego, c.ego);
    // The ground too, probed on a lattice.
    for k in 0..2000 {
        let (x, y) = ((k % 50) as f64 * 3.1 - 70.0, (k / 50) as f64 * 3.7 - 70.0);
        assert_eq!(a.ground.surface(x, y), b.ground.surface(x, y));
    }
}

#[test]
fn world_has_everything_in_plausible_numbers() {
    let w = default_world();
    let cfg = WorldConfig::default();
    let count = |k: ObjectKind| w.objects.iter().filter(|o| o.kind == k).count();
    let moving_of = |c: Class| moving(w).filter(|(_, k, _)| *k == c).count();
    let (cars, cycs, peds) = (
        moving_of(Class::Car),
        moving_of(Class::Cyc),
        moving_of(Class::Ped),
    );
    // A few agents may be dropped (no room, or a conflict in the simulation) but not many.
    assert!(
        cars as f64 >= 0.7 * cfg.moving_cars as f64,
        "moving cars {cars}"
    );
    assert!(cycs >= 2, "cyclists {cycs}");
    assert!(
        peds as f64 >= 0.6 * cfg.pedestrians as f64 * 0.85,
        "walkers {peds}"
    );
    assert!(
        count(ObjectKind::Building) > 30,
        "buildings {}",
        count(ObjectKind::Building)
    );
    assert!(count(ObjectKind::Pole) > 20 && count(ObjectKind::Tree) > 20);
    let parked = w
        .objects
        .iter()
        .filter(|o| matches!(o.motion, Motion::Static(_)) && o.class() == Some(Class::Car))
        .count();
    assert!(parked > 20, "parked cars {parked}");
    // Track ids: every agent has one, all distinct; clutter has none.
    let mut ids: Vec<u64> = w.agents().map(|(_, id, _)| id).collect();
    let n = ids.len();
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), n);
    assert_eq!(n, w.objects.iter().filter(|o| o.class().is_some()).count());
    assert!(
        w.objects
            .iter()
            .all(|o| o.class().is_some() == o.track_id.is_some())
    );
    // Trajectories: start at t0, 10 ms apart, cover the duration.
    let want = (DURATION / 0.01).round() as usize + 1;
    assert_eq!(w.ego.states.len(), want);
    for (_, _, t) in moving(w) {
        assert_eq!((t.t0, t.period_ns, t.states.len()), (T0, PERIOD_NS, want));
    }
}

#[test]
fn bound_radius_covers_every_part() {
    let w = default_world();
    for o in &w.objects {
        assert!(o.bound_radius >= bodies::bound_radius(&o.parts) - 1e-12);
        // Rays towards every part's centre from around the object hit within the sphere.
        let pose = o.pose_at(T0);
        let origin = pose.translation.vector;
        for p in &o.parts {
            let target = pose * (p.offset * Point3::new(0.0, 0.0, 0.01));
            for k in 0..8 {
                let a = k as f64 * std::f64::consts::FRAC_PI_4;
                let from = Point3::from(origin) + Vector3::new(60.0 * a.cos(), 60.0 * a.sin(), 1.5);
                let d = (target - from).normalize();
                if let Some(h) = o.raycast(&from, &d, T0, 200.0) {
                    let hit = from + d * h.distance;
                    assert!(
                        (hit.coords - origin).norm() <= o.bound_radius + 1e-9,
                        "{:?}",
                        o.kind
                    );
                }
            }
        }
    }
}

#[test]
fn speeds_stay_within_class_limits() {
    let w = default_world();
    let cfg = WorldConfig::default();
    let tol = 1e-6;
    for (_, class, traj) in moving(w) {
        let max = traj.states.iter().map(|s| s.speed).fold(0.0, f64::max);
        let limit = match class {
            Class::Car => cfg.car_speed_max_mps,
            Class::Cyc => cfg.cyclist_speed_max_mps,
            Class::Ped => cfg.pedestrian_speed_max_mps,
        };
        assert!(max <= limit + tol, "{class}: {max} > {limit}");
        assert!(traj.states.iter().all(|s| s.speed >= 0.0));
        if class == Class::Cyc {
            // Cruising cyclists ride at 2-7 m/s (they slow down only to stop or turn).
            assert!(
                max >= 2.0 || traj.states.iter().all(|s| s.speed < 2.0),
                "cyclist max {max}"
            );
        }
    }
    let ego_max = w.ego.states.iter().map(|s| s.speed).fold(0.0, f64::max);
    assert!(ego_max <= cfg.ego_max_speed_mps + tol, "ego {ego_max}");
    assert!(ego_max > 5.0, "the ego should get going ({ego_max})");
}

/// `State::speed` and heading agree with `Trajectory::velocity_at` (from position differences).
fn check_velocity_consistency(traj: &Trajectory, what: &str) {
    for k in (1..traj.states.len() - 1).step_by(7) {
        let t = time_of(traj, k);
        let v = traj.velocity_at(t);
        let s = traj.states[k];
        // Differences over one period vs the instantaneous speed: off by at most a*dt.
        assert!(
            (v.norm() - s.speed).abs() < 0.1,
            "{what} step {k}: |v| {} vs speed {}",
            v.norm(),
            s.speed
        );
        if s.speed > 0.5 {
            let heading = v.y.atan2(v.x);
            let d = (heading - s.yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            assert!(
                d.abs() < 0.05,
                "{what} step {k}: heading {heading} vs yaw {}",
                s.yaw
            );
        }
    }
}

#[test]
fn velocities_match_position_differences() {
    let w = default_world();
    check_velocity_consistency(&w.ego, "ego");
    for (o, c, t) in moving(w) {
        check_velocity_consistency(t, &format!("{c} {:?}", o.track_id));
    }
}

#[test]
fn ego_turns_stops_and_stays_on_the_road() {
    // Over several seeds with the default config, every 20 s segment has a turn with a real
    // yaw rate, and the ego never leaves asphalt.
    let cfg = WorldConfig {
        moving_cars: 10,
        pedestrians: 12,
        ..WorldConfig::default()
    };
    for seed in [7, 1, 2, 3] {
        let w = if seed == 7 {
            None
        } else {
            Some(generate(&cfg, seed, T0, 20.0).unwrap())
        };
        let w = w.as_ref().unwrap_or_else(|| default_world());
        let ego = &w.ego;
        let n20 = 2001.min(ego.states.len());
        let max_rate = (1..n20 - 1)
            .map(|k| ego.yaw_rate_at(time_of(ego, k)).abs())
            .fold(0.0, f64::max);
        assert!(max_rate > 0.2, "seed {seed}: max yaw rate {max_rate}");
        for (k, s) in ego.states.iter().enumerate() {
            let (m, _) = w.ground.surface(s.x, s.y);
            assert!(
                matches!(m, Material::Asphalt | Material::LaneMarking),
                "seed {seed} step {k}: ego on {m:?}"
            );
        }
        // Accelerations stay within the configured limits, braking within emergency limits.
        for win in ego.states.windows(2) {
            let a = (win[1].speed - win[0].speed) / 0.01;
            assert!(
                a <= cfg.ego_max_accel_mps2 + 1e-6 && a >= -8.0 - 1e-6,
                "seed {seed}: a {a}"
            );
        }
    }
}

#[test]
fn agents_stay_on_their_surfaces() {
    let w = default_world();
    let grid = test_grid(w);
    for (o, class, traj) in moving(w) {
        for (k, s) in traj.states.iter().enumerate().step_by(5) {
            match class {
                Class::Car | Class::Cyc => {
                    // Every footprint corner on the road surface.
                    let b = o.label_box(time_of(traj, k));
                    for c in b.corners().iter().take(4) {
                        let z = grid.zone(c.x, c.y);
                        assert!(
                            z.is_road(),
                            "{class} {:?} step {k}: corner on {z:?}",
                            o.track_id
                        );
                    }
                }
                Class::Ped => {
                    let (m, _) = w.ground.surface(s.x, s.y);
                    if m != Material::Concrete {
                        // Off the sidewalk only to cross a road, on its crosswalk (next to
                        // the intersection, where the kerb is rounded).
                        let z = grid.zone(s.x, s.y);
                        let on_crosswalk = match z {
                            Zone::CornerRoad => true,
                            Zone::Road { from_node, .. } => (grid.half_road
                                ..=grid.half_road + grid.sidewalk_w)
                                .contains(&from_node),
                            _ => false,
                        };
                        assert!(on_crosswalk, "ped {:?} step {k} on {m:?} {z:?}", o.track_id);
                    }
                }
            }
        }
    }
    // Some pedestrians do cross.
    let crossing = moving(w)
        .filter(|(_, c, t)| {
            *c == Class::Ped && t.states.iter().any(|s| grid.zone(s.x, s.y).is_road())
        })
        .count();
    assert!(crossing >= 1, "no pedestrian crossed a road");
}

/// The grid behind a generated world's ground (re-generated from the same stream).
fn test_grid(_w: &World) -> Grid {
    // The default world uses seed 7 and the default config.
    let cfg = WorldConfig::default();
    Grid::generate(
        &cfg,
        grid_extent(&cfg, DURATION),
        &mut rng_for(7, stream::LAYOUT),
    )
}

#[test]
fn no_overlaps_at_t0() {
    let cfg = WorldConfig::default();
    let w = default_world();
    let agents: Vec<&Object> = w.objects.iter().filter(|o| o.class().is_some()).collect();
    let ego = ego_rect(&cfg, w, T0);
    let rects: Vec<Rect> = agents.iter().map(|o| footprint(o, T0)).collect();
    for (i, r) in rects.iter().enumerate() {
        assert!(
            !r.overlaps(&ego),
            "agent {:?} overlaps the ego at t0",
            agents[i].track_id
        );
        for j in 0..i {
            assert!(
                !r.overlaps(&rects[j]),
                "agents {:?} and {:?} overlap at t0",
                agents[i].track_id,
                agents[j].track_id
            );
        }
    }
    // Moving agents never overlap each other or the ego at any time (checked every 0.5 s).
    let movers: Vec<&Object> = moving(w).map(|(o, _, _)| o).collect();
    for k in (0..w.ego.states.len()).step_by(50) {
        let t = time_of(&w.ego, k);
        let ego = ego_rect(&cfg, w, t);
        let rs: Vec<Rect> = movers.iter().map(|o| footprint(o, t)).collect();
        for (i, r) in rs.iter().enumerate() {
            assert!(
                !r.overlaps(&ego),
                "agent {:?} overlaps the ego at step {k}",
                movers[i].track_id
            );
            assert!(
                !(0..i).any(|j| r.overlaps(&rs[j])),
                "agent {:?} overlaps another at step {k}",
                movers[i].track_id
            );
        }
    }
}

#[test]
fn agents_stay_near_the_route() {
    let w = default_world();
    let cfg = WorldConfig::default();
    let route: Vec<[f64; 2]> = w
        .ego
        .states
        .iter()
        .step_by(20)
        .map(|s| [s.x, s.y])
        .collect();
    let mut far = 0;
    let mut total = 0;
    for (_, _, t) in moving(w) {
        for s in t.states.iter().step_by(100) {
            total += 1;
            let d2 = spawn::nearest2(&route, [s.x, s.y]);
            far += (d2 > (cfg.spawn_radius_m + 60.0).powi(2)) as usize;
        }
    }
    assert!(
        (far as f64) < 0.1 * total as f64,
        "{far} of {total} agent samples far from the route"
    );
}

#[test]
fn traffic_has_stops_and_turns() {
    let w = default_world();
    // Some cars stop (signals, queues, random stops) and some turn.
    let cars: Vec<&Trajectory> = moving(w)
        .filter(|(_, c, _)| *c == Class::Car)
        .map(|(_, _, t)| t)
        .collect();
    let stopped = cars
        .iter()
        .filter(|t| t.states.iter().any(|s| s.speed < 0.1))
        .count();
    let turned = cars
        .iter()
        .filter(|t| {
            (1..t.states.len() - 1)
                .step_by(10)
                .any(|k| t.yaw_rate_at(time_of(t, k)).abs() > 0.15)
        })
        .count();
    assert!(stopped >= 2, "stopped cars {stopped} of {}", cars.len());
    assert!(turned >= 2, "turning cars {turned} of {}", cars.len());
}

#[test]
fn no_vehicle_is_stuck() {
    // Stops are for signals (at most ~19 s of red), queues, priority and random stops: nobody
    // waits the whole segment (a deadlock would).
    let w = default_world();
    for (o, c, t) in moving(w).filter(|(_, c, _)| *c != Class::Ped) {
        let (mut run, mut longest) = (0usize, 0usize);
        for s in &t.states {
            run = if s.speed < 0.1 { run + 1 } else { 0 };
            longest = longest.max(run);
        }
        assert!(
            longest < 2000,
            "{c} {:?} stopped for {} s",
            o.track_id,
            longest as f64 * 0.01
        );
    }
}

#[test]
fn constant_velocity_mode_is_exactly_linear() {
    let cfg = WorldConfig {
        kinematics: Kinematics::ConstantVelocity,
        ..WorldConfig::default()
    };
    let w = generate(&cfg, 5, T0, 10.0).unwrap();
    let mut n = 0;
    for (o, class, traj) in moving(&w) {
        n += 1;
        let s0: State = traj.states[0];
        let v0 = traj.velocity_at(time_of(traj, 1));
        let speed_ok = match class {
            Class::Car => (cfg.car_speed_min_mps..=cfg.car_speed_max_mps).contains(&s0.speed),
            Class::Cyc => {
                (cfg.cyclist_speed_min_mps..=cfg.cyclist_speed_max_mps).contains(&s0.speed)
            }
            Class::Ped => {
                (cfg.pedestrian_speed_min_mps..=cfg.pedestrian_speed_max_mps).contains(&s0.speed)
            }
        };
        assert!(speed_ok, "{class} speed {}", s0.speed);
        for (k, s) in traj.states.iter().enumerate() {
            let t = k as f64 * 0.01;
            let (x, y) = (
                s0.x + s0.speed * s0.yaw.cos() * t,
                s0.y + s0.speed * s0.yaw.sin() * t,
            );
            assert!(
                (s.x - x).abs() < 1e-6 && (s.y - y).abs() < 1e-6,
                "{:?} not linear at {k}",
                o.track_id
            );
            assert_eq!(s.yaw, s0.yaw);
            assert_eq!(s.speed, s0.speed);
            if k > 0 && k + 1 < traj.states.len() {
                assert!((traj.velocity_at(time_of(traj, k)) - v0).norm() < 1e-6);
            }
        }
    }
    assert!(n > 20, "moving agents in constant-velocity mode: {n}");
    // The ego still drives normally: it turns.
    let max_rate = (1..w.ego.states.len() - 1)
        .map(|k| w.ego.yaw_rate_at(time_of(&w.ego, k)).abs())
        .fold(0.0, f64::max);
    assert!(max_rate > 0.2);
}

#[test]
fn config_errors_name_the_field() {
    let bad = |f: fn(&mut WorldConfig)| {
        let mut c = WorldConfig::default();
        f(&mut c);
        generate(&c, 1, 0, 5.0)
            .err()
            .expect("invalid config accepted")
    };
    let field = |e: WorldError| match e {
        WorldError::Invalid { field, .. } => field,
        other => panic!("unexpected {other}"),
    };
    assert_eq!(field(bad(|c| c.lane_width_m = 0.0)), "lane_width_m");
    assert_eq!(
        field(bad(|c| c.lanes_per_direction = 0)),
        "lanes_per_direction"
    );
    assert_eq!(field(bad(|c| c.trees_per_100m = -1.0)), "trees_per_100m");
    assert_eq!(field(bad(|c| c.turn_probability = 1.5)), "turn_probability");
    assert_eq!(
        field(bad(|c| c.ego_max_speed_mps = f64::NAN)),
        "ego_max_speed_mps"
    );
    assert_eq!(
        field(bad(|c| c.block_size_min_m = 30.0)),
        "block_size_min_m"
    );
    assert_eq!(
        field(bad(|c| c.car_speed_max_mps = 1.0)),
        "car_speed_max_mps"
    );
    let e = bad(|c| c.sidewalk_width_m = 0.0);
    assert!(e.to_string().contains("sidewalk_width_m"), "{e}");
    assert!(matches!(
        generate(&WorldConfig::default(), 1, 0, -1.0),
        Err(WorldError::Duration { .. })
    ));
    assert!(matches!(
        generate(&WorldConfig::default(), 1, 0, f64::INFINITY),
        Err(WorldError::Duration { .. })
    ));
    // Negative counts cannot even be written: the config type rejects them, naming the key.
    let e = toml::from_str::<WorldConfig>("moving_cars = -3").unwrap_err();
    assert!(e.to_string().contains("moving_cars"), "{e}");
    let e = toml::from_str::<WorldConfig>("lane_widht_m = 3.0").unwrap_err();
    assert!(e.to_string().contains("lane_widht_m"), "{e}");
    let c: WorldConfig =
        toml::from_str("kinematics = \"constant_velocity\"\nmoving_cars = 3").unwrap();
    assert_eq!(
        (c.kinematics, c.moving_cars, c.lanes_per_direction),
        (Kinematics::ConstantVelocity, 3, 2)
    );
    assert_eq!(
        toml::from_str::<WorldConfig>(&toml::to_string(&WorldConfig::default()).unwrap()).unwrap(),
        WorldConfig::default()
    );
}

#[test]
fn zero_agents_and_no_clutter_is_fine() {
    let cfg = WorldConfig {
        moving_cars: 0,
        cyclists: 0,
        pedestrians: 0,
        buildings_per_100m: 0.0,
        poles_per_100m: 0.0,
        trees_per_100m: 0.0,
        parked_cars_per_100m: 0.0,
        signal_fraction: 0.0,
        parking_lane_width_m: 0.0,
        lanes_per_direction: 1,
        ..WorldConfig::default()
    };
    let w = generate(&cfg, 3, 1_000_000_000, 3.0).unwrap();
    assert!(w.objects.is_empty());
    assert_eq!(w.ego.t0, 1_000_000_000);
    assert_eq!(w.ego.states.len(), 301);
}

#[test]
fn ground_has_the_road_cross_section() {
    let w = default_world();
    let grid = test_grid(w);
    // Walk outwards from the centre line of the road along y at x = 0, mid-block.
    let y = (grid.ys[grid.ys.len() / 2] + grid.ys[grid.ys.len() / 2 + 1]) / 2.0;
    let mut seen = Vec::new();
    let mut x: f64 = 0.0;
    while x < grid.half_road + grid.sidewalk_w + 3.0 {
        let (m, _) = w.ground.surface(x, y);
        if seen.last() != Some(&m) {
            seen.push(m);
        }
        x += 0.01;
    }
    // Centre line, lane, lane line, lane, edge line, parking lane, sidewalk (kerb + slabs),
    // grass. Dashes may be in a gap at this y, so collapse markings.
    let core: Vec<Material> = seen
        .iter()
        .copied()
        .filter(|m| *m != Material::LaneMarking)
        .fold(Vec::new(), |mut v, m| {
            if v.last() != Some(&m) {
                v.push(m);
            }
            v
        });
    assert_eq!(
        core,
        vec![Material::Asphalt, Material::Concrete, Material::Grass],
        "{seen:?}"
    );
    assert!(
        seen.contains(&Material::LaneMarking),
        "the solid edge line is always there: {seen:?}"
    );
    // Somewhere along the centre line, dashes alternate with gaps.
    let marks = (0..900)
        .filter(|k| w.ground.surface(0.0, y + *k as f64 * 0.01 - 4.5).0 == Material::LaneMarking)
        .count();
    assert!((200..500).contains(&marks), "dash fraction {marks}/900");
    // Asphalt colour varies.
    let mut greys: Vec<u8> = (0..200)
        .map(|k| w.ground.surface(1.7, y + k as f64 * 0.37 - 37.0).1[0])
        .collect();
    greys.sort_unstable();
    greys.dedup();
    assert!(greys.len() > 5, "asphalt colour variation: {greys:?}");
}

#[test]
fn ground_lookup_covers_every_surface_and_is_cheap() {
    // Not a timed assertion (machines differ): the time per lookup is printed; a lookup is two
    // bucket reads, a few compares and table reads, no allocation (~40 ns in release on a
    // 2020s x86 core).
    let w = default_world();
    let start = std::time::Instant::now();
    let mut seen = [0usize; 4];
    let n = 600;
    for i in 0..n {
        for j in 0..n {
            let (x, y) = (i as f64 * 0.5 - 150.0, j as f64 * 0.5 - 150.0);
            let k = match w.ground.surface(x, y).0 {
                Material::Asphalt => 0,
                Material::LaneMarking => 1,
                Material::Concrete => 2,
                Material::Grass => 3,
                other => panic!("unexpected ground material {other:?}"),
            };
            seen[k] += 1;
        }
    }
    let per_call = start.elapsed().as_secs_f64() / (n * n) as f64;
    println!("{:.1} ns per ground lookup", per_call * 1e9);
    assert!(seen.iter().all(|&c| c > 100), "{seen:?}");
    // Roads take a fair share of a city grid, markings a small part of the road.
    let total = (n * n) as f64;
    let road = (seen[0] + seen[1]) as f64 / total;
    assert!((0.15..0.6).contains(&road), "road fraction {road}");
    assert!((seen[1] as f64) < 0.2 * (seen[0] + seen[1]) as f64);
}

/// Many seeds and config variations: no panics, and the core invariants hold
/// (`... world::tests::stress -- --ignored --nocapture`).
#[test]
#[ignore]
fn stress() {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
    let mut worst_turn = f64::INFINITY;
    for k in 0..120u64 {
        let mut cfg = WorldConfig::default();
        if k % 2 == 1 {
            cfg.lanes_per_direction = rng.random_range(1..=4);
            cfg.lane_width_m = rng.random_range(2.8..4.0);
            cfg.parking_lane_width_m = if rng.random_bool(0.3) {
                0.0
            } else {
                rng.random_range(2.0..3.0)
            };
            cfg.sidewalk_width_m = rng.random_range(1.5..5.0);
            cfg.corner_radius_m = cfg.sidewalk_width_m / 2.0 + rng.random_range(1.0..8.0);
            let min_block = 2.0 * (cfg.half_road() + cfg.corner_radius_m) + 20.0;
            cfg.block_size_min_m = min_block + rng.random_range(0.0..40.0);
            cfg.block_size_max_m = cfg.block_size_min_m + rng.random_range(0.0..60.0);
            cfg.moving_cars = rng.random_range(0..80);
            cfg.cyclists = rng.random_range(0..20);
            cfg.pedestrians = rng.random_range(0..80);
            cfg.signal_fraction = rng.random_range(0.0..1.0);
            cfg.turn_probability = rng.random_range(0.0..1.0);
            cfg.stop_probability = rng.random_range(0.0..1.0);
            cfg.ego_max_speed_mps = rng.random_range(3.0..20.0);
            cfg.ego_width_m = cfg.ego_width_m.min(cfg.lane_width_m);
            if rng.random_bool(0.2) {
                cfg.kinematics = Kinematics::ConstantVelocity;
            }
        }
        let dur = if k % 10 == 3 { 60.0 } else { 22.0 };
        let start = std::time::Instant::now();
        let w = generate(&cfg, k, 0, dur).unwrap_or_else(|e| panic!("{k}: {e}"));
        let ms = start.elapsed().as_secs_f64() * 1e3;
        let moving_n = moving(&w).count();
        let asked = cfg.moving_cars
            + cfg.cyclists
            + (cfg.pedestrians as f64 * (1.0 - cfg.pedestrian_standing_fraction)).round() as u32;
        for (i, s) in w.ego.states.iter().enumerate() {
            let (m, _) = w.ground.surface(s.x, s.y);
            assert!(
                matches!(m, Material::Asphalt | Material::LaneMarking),
                "{k}: ego off road at {i}: {m:?}"
            );
            assert!(s.speed <= cfg.ego_max_speed_mps + 1e-9);
        }
        let ego = ego_rect(&cfg, &w, 0);
        let agents: Vec<&Object> = w.objects.iter().filter(|o| o.class().is_some()).collect();
        let rects: Vec<Rect> = agents.iter().map(|o| footprint(o, 0)).collect();
        for (i, r) in rects.iter().enumerate() {
            assert!(!r.overlaps(&ego), "{k}: agent overlaps ego");
            assert!(
                !(0..i).any(|j| r.overlaps(&rects[j])),
                "{k}: agents overlap"
            );
        }
        let n20 = 2001.min(w.ego.states.len());
        let rate = (1..n20 - 1)
            .map(|i| w.ego.yaw_rate_at(time_of(&w.ego, i)).abs())
            .fold(0.0, f64::max);
        if k % 2 == 0 {
            worst_turn = worst_turn.min(rate);
        }
        let dist: f64 = w
            .ego
            .states
            .windows(2)
            .map(|p| (p[1].x - p[0].x).hypot(p[1].y - p[0].y))
            .sum();
        println!(
            "{k:3}: {ms:5.0} ms, {moving_n:3}/{asked:3} moving, {} objects, ego {dist:4.0} m, max yaw rate {rate:.2}",
            w.objects.len()
        );
    }
    println!("worst default max yaw rate {worst_turn:.2}");
    assert!(worst_turn > 0.2);
}

#[test]
#[ignore]
fn ground_profile() {
    let w = default_world();
    let g = test_grid(w);
    let ground = CityGround::new(g.clone(), 5);
    let n = 2_000_000;
    let pts: Vec<(f64, f64)> = (0..n)
        .map(|k| {
            (
                (k % 997) as f64 * 0.31 - 150.0,
                (k / 997) as f64 * 0.0029 - 30.0,
            )
        })
        .collect();
    let t = std::time::Instant::now();
    let mut acc = 0.0;
    for &(x, y) in &pts {
        let (u, v) = g.offsets(x, y);
        acc += u + v;
    }
    println!(
        "offsets {:.1} ns {acc}",
        t.elapsed().as_secs_f64() / n as f64 * 1e9
    );
    let t = std::time::Instant::now();
    let mut acc = 0.0;
    for &(x, y) in &pts {
        let (u, v) = ground.offsets(x, y);
        acc += u + v;
    }
    println!(
        "indexed offsets {:.1} ns {acc}",
        t.elapsed().as_secs_f64() / n as f64 * 1e9
    );
    let t = std::time::Instant::now();
    let mut acc = 0usize;
    for &(x, y) in &pts {
        acc += g.zone(x, y).is_road() as usize;
    }
    println!(
        "zone {:.1} ns {acc}",
        t.elapsed().as_secs_f64() / n as f64 * 1e9
    );
    let t = std::time::Instant::now();
    let mut acc = 0u64;
    for &(x, y) in &pts {
        acc += crate::scene::GroundMap::surface(&ground, x, y).1[1] as u64;
    }
    println!(
        "surface {:.1} ns {acc}",
        t.elapsed().as_secs_f64() / n as f64 * 1e9
    );
}
