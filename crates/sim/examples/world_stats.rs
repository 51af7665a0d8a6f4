//! Prints generated worlds, to see what the world generator makes of a config without
//! rendering anything.
//!
//! ```text
//! cargo run --release -p stalefusion-sim --example world_stats            # 24 seeds, one line each
//! cargo run --release -p stalefusion-sim --example world_stats -- 7       # seed 7, every agent
//! ```
//!
//! Per seed: generation time, object counts per class, the ego's top speed, time stopped,
//! largest yaw rates, first turn, distance and end point, the cars' mean speed. With a seed,
//! the ego and every moving agent: start, end and speed every second.

use stalefusion_geom::{Class, Nanos};
use stalefusion_sim::scene::{Motion, Object, Trajectory, World};
use stalefusion_sim::world::{WorldConfig, generate};

fn moving(w: &World) -> impl Iterator<Item = (&Object, Class, &Trajectory)> {
    w.objects
        .iter()
        .filter_map(|o| match (&o.motion, o.class()) {
            (Motion::Moving(t), Some(c)) => Some((o, c, t.as_ref())),
            _ => None,
        })
}

fn time_of(traj: &Trajectory, k: usize) -> Nanos {
    traj.t0 + k as u64 * traj.period_ns
}

fn main() {
    match std::env::args().nth(1).map(|s| s.parse::<u64>()) {
        Some(Ok(seed)) => detail(seed),
        Some(Err(e)) => {
            eprintln!("world_stats [SEED]: {e}");
            std::process::exit(2);
        }
        None => stats(),
    }
}

/// One world's ego and agents.
fn detail(seed: u64) {
    let w = generate(&WorldConfig::default(), seed, 0, 22.0).expect("the default config is valid");
    let line = |t: &Trajectory| {
        (0..=22)
            .map(|k| format!("{:4.1}", t.states[(k * 100).min(t.states.len() - 1)].speed))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let (a, b) = (w.ego.states[0], *w.ego.states.last().unwrap());
    println!(
        "ego ({:6.1},{:6.1},{:4.2})->({:6.1},{:6.1},{:4.2}) {}",
        a.x,
        a.y,
        a.yaw,
        b.x,
        b.y,
        b.yaw,
        line(&w.ego)
    );
    for (o, c, t) in moving(&w) {
        let s = t.states[0];
        let e = t.states.last().unwrap();
        println!(
            "{c} {:3?} ({:6.1},{:6.1})->({:6.1},{:6.1}) {}",
            o.track_id,
            s.x,
            s.y,
            e.x,
            e.y,
            line(t)
        );
    }
}

/// One line per seed.
fn stats() {
    let cfg = WorldConfig::default();
    for seed in 0..24 {
        let start = std::time::Instant::now();
        let w = generate(&cfg, seed, 0, 22.0).expect("the default config is valid");
        let el = start.elapsed();
        let count = |c: Class| moving(&w).filter(|(_, k, _)| *k == c).count();
        let ego = &w.ego;
        let vmax = ego.states.iter().map(|s| s.speed).fold(0.0, f64::max);
        let stopped = ego.states.iter().filter(|s| s.speed < 0.1).count() as f64 * 0.01;
        let rate = (1..ego.states.len() - 1)
            .map(|k| ego.yaw_rate_at(time_of(ego, k)))
            .fold(0.0, f64::max);
        let right = (1..ego.states.len() - 1)
            .map(|k| -ego.yaw_rate_at(time_of(ego, k)))
            .fold(0.0, f64::max);
        let rate = format!("+{rate:.2}/-{right:.2}");
        let first_turn = (1..ego.states.len() - 1)
            .find(|&k| ego.yaw_rate_at(time_of(ego, k)).abs() > 0.1)
            .map(|k| k as f64 * 0.01);
        let last = ego.states.last().unwrap();
        let dist: f64 = ego
            .states
            .windows(2)
            .map(|p| (p[1].x - p[0].x).hypot(p[1].y - p[0].y))
            .sum();
        let car_mean: f64 = {
            let v: Vec<f64> = moving(&w)
                .filter(|(_, c, _)| *c == Class::Car)
                .map(|(_, _, t)| {
                    t.states.iter().map(|s| s.speed).sum::<f64>() / t.states.len() as f64
                })
                .collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        println!(
            "seed {seed}: {:.0} ms, objects {}, cars {} cyc {} ped {} | ego vmax {vmax:.1} stopped {stopped:.1}s yaw rate {rate} first turn {first_turn:?} dist {dist:.0} end ({:.0},{:.0}) | car mean speed {car_mean:.1}",
            el.as_secs_f64() * 1e3,
            w.objects.len(),
            count(Class::Car),
            count(Class::Cyc),
            count(Class::Ped),
            last.x,
            last.y,
        );
    }
}
