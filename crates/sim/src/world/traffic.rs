//! The traffic simulation: every mover (the ego, cars, cyclists, walkers) advances along its
//! path at 10 ms steps with longitudinal dynamics from the Intelligent Driver Model (IDM).
//!
//! What a mover reacts to:
//! - leaders: any other agent whose body lies in the corridor swept by its path ahead (found by
//!   projecting the other's centre onto the path), so queues form behind the ego, turning cars,
//!   cyclists and crossing pedestrians alike;
//! - curves: the cruise speed drops to `sqrt(a_lat R)` on arcs, with braking ahead of them;
//! - intersection control: signals (vehicles stop at the stop line unless they cannot stop
//!   comfortably) or priority (minor-road vehicles stop, then go when the major road is clear);
//! - yielding: left turns wait inside the junction for oncoming traffic; walkers wait at the
//!   kerb until no vehicle is about to cross their crossing;
//! - one optional random stop.
//!
//! All decisions read a snapshot of the previous step (updates are simultaneous), and every
//! loop runs in index order, so the result is deterministic.

use super::noise;
use super::path::{Junction, Path};
use super::roads::{Node, Turn};
use crate::scene::State;

/// Simulation step, seconds (the ego's 100 Hz pose rate).
pub(crate) const DT: f64 = 0.01;
/// Hardest braking anyone ever does (emergency), m/s².
const MAX_BRAKE: f64 = 8.0;
/// Amber plus all-red at the end of each green, seconds.
const CLEARANCE_S: f64 = 4.0;

/// What kind of mover.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Role {
    Ego,
    Car,
    Cyclist,
    Walker,
}

impl Role {
    fn is_vehicle(self) -> bool {
        !matches!(self, Role::Walker)
    }
}

/// IDM parameters.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Idm {
    /// Cruise speed, m/s (never exceeded).
    pub v0: f64,
    /// Maximum acceleration.
    pub a: f64,
    /// Comfortable deceleration.
    pub b: f64,
    /// Time headway, s.
    pub t: f64,
    /// Standstill gap, m.
    pub s0: f64,
}

/// An unscheduled stop: the mover stops with its front at `s` and waits `duration` seconds.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StopEvent {
    pub s: f64,
    pub duration: f64,
    pub waited: f64,
    pub done: bool,
}

/// One moving agent in the simulation.
#[derive(Debug, Clone)]
pub(crate) struct Mover {
    pub role: Role,
    pub path: Path,
    /// Path position of the reference point (the ego's rear axle, the others' centre).
    pub s: f64,
    pub v: f64,
    pub idm: Idm,
    pub length: f64,
    pub width: f64,
    /// Body centre ahead of the reference point (non-zero for the ego only).
    pub center_ahead: f64,
    /// Constant-velocity mover: no reactions, constant speed.
    pub constant_velocity: bool,
    pub stop: Option<StopEvent>,
    pub cursor: usize,
    /// Index of the junction piece this vehicle has committed to cross (past its stop line, or
    /// too close to stop when the light changed).
    pub committed: Option<usize>,
    /// Index of the junction piece at whose stop line this vehicle has come to a halt (minor
    /// roads stop before entering).
    pub halted: Option<usize>,
    pub states: Vec<State>,
}

impl Mover {
    fn front(&self) -> f64 {
        self.s + self.center_ahead + self.length / 2.0
    }

    /// The first junction piece ahead whose stop point (for left turns: yield point) the front
    /// has not passed by more than half a metre.
    fn upcoming_junction(&self) -> Option<(usize, Junction)> {
        let front = self.front();
        let pieces = &self.path.pieces;
        let mut k = self.cursor;
        while k < pieces.len() && pieces[k].s0 < front + 150.0 {
            if let Some(j) = pieces[k].junction {
                let limit = if j.turn == Turn::Left {
                    j.yield_s.max(j.stop_s)
                } else {
                    j.stop_s
                };
                if front < limit + 0.5 {
                    return Some((k, j));
                }
            }
            k += 1;
        }
        None
    }

    /// The junction the mover is on, else the upcoming one; with whether it is on it.
    fn current_or_upcoming_junction(&self) -> Option<(Junction, bool)> {
        match self.path.pieces.get(self.cursor).and_then(|p| p.junction) {
            Some(j) => Some((j, true)),
            None => self.upcoming_junction().map(|(_, j)| (j, false)),
        }
    }
}

/// Where a mover was at the last step.
#[derive(Debug, Clone, Copy)]
struct Snap {
    /// Body centre.
    c: [f64; 2],
    yaw: f64,
    v: f64,
    length: f64,
    width: f64,
    role: Role,
    /// Next (or current) junction: node, approach, turn, front-to-stop-line gap, inside.
    junction: Option<(Node, super::roads::Dir, Turn, f64, bool)>,
}

/// How an intersection is controlled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum NodeControl {
    /// Two-phase traffic signal (one phase per road axis) with this cycle offset, seconds.
    Signal { offset: f64 },
    /// No signal: the `major` axis (0: roads along x, 1: along y) has priority; traffic on
    /// the other axis stops at the stop line, then goes when the major road is clear.
    Priority { major: usize },
}

/// Intersection control for the whole grid, hashed from the node so it needs no storage.
#[derive(Debug, Clone)]
pub(crate) struct Control {
    /// Fraction of intersections with signals.
    pub signal_fraction: f64,
    pub cycle: f64,
    pub salt: u64,
    /// Intersections with a fixed control (the ego's first one).
    pub overrides: Vec<(Node, NodeControl)>,
}

impl Control {
    /// The control at `n`.
    pub fn at(&self, n: Node) -> NodeControl {
        if let Some(&(_, c)) = self.overrides.iter().find(|(m, _)| *m == n) {
            return c;
        }
        let (i, j) = (n.i as i64, n.j as i64);
        if noise::hash_unit(i, j, self.salt) < self.signal_fraction {
            NodeControl::Signal {
                offset: noise::hash_unit(i, j, self.salt ^ 0x0FF5) * self.cycle,
            }
        } else {
            NodeControl::Priority {
                major: (noise::hash_unit(i, j, self.salt ^ 0x3A) < 0.5) as usize,
            }
        }
    }

    /// Whether traffic of road axis `axis` has green at `node` at simulation time `t` (always
    /// true without a signal).
    pub fn green(&self, node: Node, axis: usize, t: f64) -> bool {
        match self.at(node) {
            NodeControl::Signal { offset } => {
                let phase = (t + offset).rem_euclid(self.cycle);
                let start = if axis == 0 { 0.0 } else { self.cycle / 2.0 };
                (0.0..self.cycle / 2.0 - CLEARANCE_S).contains(&(phase - start))
            }
            NodeControl::Priority { .. } => true,
        }
    }
}

/// Everything the simulation needs besides the movers.
pub(crate) struct SimContext {
    pub control: Control,
    pub lateral_accel: f64,
}

/// A leader in the corridor ahead: bumper-to-body gap and speed along the path.
#[derive(Debug, Clone, Copy)]
struct Leader {
    index: usize,
    gap: f64,
    v: f64,
}

fn idm_accel(idm: &Idm, v: f64, v_des: f64, leader: Option<(f64, f64, f64)>) -> f64 {
    let v_des = v_des.max(0.05);
    let mut a = idm.a * (1.0 - (v / v_des).powi(4));
    if let Some((gap, v_lead, s0)) = leader {
        if gap <= 0.05 {
            return -MAX_BRAKE;
        }
        let dv = v - v_lead;
        let s_star = s0 + (v * idm.t + v * dv / (2.0 * (idm.a * idm.b).sqrt())).max(0.0);
        a -= idm.a * (s_star / gap).powi(2);
    }
    a
}

fn dist_to_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (abx, aby) = (b[0] - a[0], b[1] - a[1]);
    let (apx, apy) = (p[0] - a[0], p[1] - a[1]);
    let l2 = abx * abx + aby * aby;
    let t = if l2 > 0.0 {
        ((apx * abx + apy * aby) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (apx - t * abx).hypot(apy - t * aby)
}

/// Snapshot of every mover at its current position.
fn snapshot(movers: &[Mover]) -> Vec<Snap> {
    movers
        .iter()
        .map(|m| {
            let (x, y, yaw) = m.path.at(m.s, m.cursor);
            let c = [
                x + m.center_ahead * yaw.cos(),
                y + m.center_ahead * yaw.sin(),
            ];
            let junction = if m.role.is_vehicle() && !m.constant_velocity {
                m.current_or_upcoming_junction()
                    .map(|(j, inside)| (j.node, j.approach, j.turn, j.stop_s - m.front(), inside))
            } else {
                None
            };
            Snap {
                c,
                yaw,
                v: m.v,
                length: m.length,
                width: m.width,
                role: m.role,
                junction,
            }
        })
        .collect()
}

/// The nearest agent in `i`'s corridor ahead.
fn find_leader(i: usize, movers: &[Mover], snaps: &[Snap]) -> Option<Leader> {
    let me = &movers[i];
    let sn = &snaps[i];
    let walker = me.role == Role::Walker;
    let look = if walker {
        2.5 + 2.0 * me.v
    } else {
        (me.v * me.v / (2.0 * me.idm.b) + me.v * me.idm.t + 15.0).clamp(15.0, 100.0)
    };
    let s_c = me.s + me.center_ahead;
    let reach2 = (look + me.length + 8.0).powi(2);
    let margin = if walker { 0.05 } else { 0.15 };
    let mut best: Option<Leader> = None;
    for (j, o) in snaps.iter().enumerate() {
        if j == i {
            continue;
        }
        if walker {
            // Walkers only queue behind walkers going their way; others pass on their side.
            if o.role != Role::Walker || (o.yaw - sn.yaw).cos() < 0.3 {
                continue;
            }
        }
        let (dx, dy) = (o.c[0] - sn.c[0], o.c[1] - sn.c[1]);
        if dx * dx + dy * dy > reach2 {
            continue;
        }
        let max_lat = me.width / 2.0 + o.length.max(o.width) / 2.0 + margin;
        let mut k = me.cursor;
        while k < me.path.pieces.len() && me.path.pieces[k].s0 < s_c + look {
            let piece = &me.path.pieces[k];
            k += 1;
            let Some(p) = piece.project(o.c, max_lat, 0.3) else {
                continue;
            };
            if p.s <= s_c {
                continue;
            }
            let rel = o.yaw - p.heading;
            let (cr, sr) = (rel.cos().abs(), rel.sin().abs());
            let ext_along = cr * o.length / 2.0 + sr * o.width / 2.0;
            let ext_lat = sr * o.length / 2.0 + cr * o.width / 2.0;
            if p.lateral > me.width / 2.0 + ext_lat + margin {
                continue;
            }
            let gap = p.s - s_c - me.length / 2.0 - ext_along;
            if gap > look {
                break;
            }
            let v_along = (o.v * rel.cos()).max(0.0);
            if best.is_none_or(|b| gap < b.gap) {
                best = Some(Leader {
                    index: j,
                    gap,
                    v: v_along,
                });
            }
            break;
        }
    }
    best
}

/// Speed limit from the curves within braking distance ahead.
fn curve_limit(m: &Mover, lateral_accel: f64) -> f64 {
    let mut lim = m.idm.v0;
    let look = m.v * m.v / (2.0 * m.idm.b) + 10.0;
    let mut k = m.cursor;
    while k < m.path.pieces.len() && m.path.pieces[k].s0 < m.s + look {
        let p = &m.path.pieces[k];
        k += 1;
        let r = p.radius();
        if r.is_finite() {
            let v_arc = (lateral_accel * r).sqrt();
            let d = (p.s0 - m.front()).max(0.0);
            lim = lim.min((v_arc * v_arc + 2.0 * m.idm.b * d).sqrt());
        }
    }
    lim
}

/// Whether oncoming traffic conflicts with a left turn at `node` from `approach`.
fn oncoming_conflict(i: usize, node: Node, approach: super::roads::Dir, snaps: &[Snap]) -> bool {
    let opposite = approach.opposite();
    snaps.iter().enumerate().any(|(j, o)| {
        j != i
            && o.junction.is_some_and(|(n, d, turn, gap, inside)| {
                n == node
                    && d == opposite
                    && turn != Turn::Left
                    && (inside
                        || (o.v > 1.0 && gap < 6.0 * o.v && gap < 70.0)
                        || (o.v > 0.3 && gap < 4.0))
            })
    })
}

/// Whether a vehicle is in the junction or approaching it on the major road, so that a
/// minor-road vehicle must wait.
fn priority_conflict(i: usize, node: Node, major: usize, snaps: &[Snap]) -> bool {
    snaps.iter().enumerate().any(|(j, o)| {
        j != i
            && o.junction.is_some_and(|(n, d, _, gap, inside)| {
                n == node
                    && (inside
                        || (d.axis() == major && o.v > 1.0 && gap < 5.0 * o.v + 5.0 && gap < 80.0))
            })
    })
}

/// Whether a vehicle is on, or about to drive over, the walker crossing from `a` to `b`.
fn crossing_conflict(a: [f64; 2], b: [f64; 2], movers: &[Mover], snaps: &[Snap]) -> bool {
    for (m, o) in movers.iter().zip(snaps) {
        if !o.role.is_vehicle() {
            continue;
        }
        if dist_to_segment(o.c, a, b) < o.length / 2.0 + 0.8 {
            return true;
        }
        if o.v < 0.5 {
            continue;
        }
        // Sample the vehicle's path over the next ~5 s.
        let start = m.front();
        let end = start + o.v * 5.0 + 3.0;
        let mut s = start;
        let mut hint = m.cursor;
        while s < end.min(start + 80.0) {
            hint = m.path.locate(s, hint);
            let (x, y, _) = m.path.pieces[hint].at(s);
            if dist_to_segment([x, y], a, b) < o.width / 2.0 + 1.0 {
                return true;
            }
            s += 1.0;
        }
    }
    false
}

/// Runs the simulation for `steps` steps, appending `steps + 1` states to every mover.
pub(crate) fn simulate(movers: &mut [Mover], ctx: &SimContext, steps: usize) {
    for m in movers.iter_mut() {
        m.cursor = m.path.locate(m.s, 0);
        m.states.clear();
        m.states.reserve(steps + 1);
        record(m);
    }
    for step in 0..steps {
        let t = step as f64 * DT;
        let snaps = snapshot(movers);
        let mut leaders: Vec<Option<Leader>> = (0..movers.len())
            .map(|i| {
                if movers[i].constant_velocity {
                    None
                } else {
                    find_leader(i, movers, &snaps)
                }
            })
            .collect();
        // Two agents each in the other's corridor are already touching: the one deeper in
        // (smaller gap) drives on so they cannot deadlock.
        for i in 0..leaders.len() {
            if let Some(li) = leaders[i]
                && let Some(lj) = leaders[li.index]
                && lj.index == i
                && li.gap <= lj.gap
            {
                leaders[i] = None;
            }
        }
        let accels: Vec<f64> = (0..movers.len())
            .map(|i| accel(i, movers, &snaps, leaders[i], ctx, t))
            .collect();
        for (m, a) in movers.iter_mut().zip(accels) {
            advance(m, a);
        }
    }
}

fn record(m: &mut Mover) {
    let (x, y, yaw) = m.path.at(m.s, m.cursor);
    m.states.push(State {
        x,
        y,
        yaw,
        speed: m.v,
    });
}

fn advance(m: &mut Mover, a: f64) {
    if m.constant_velocity {
        m.s += m.v * DT;
    } else {
        let v_new = (m.v + a * DT).clamp(0.0, m.idm.v0);
        m.s += 0.5 * (m.v + v_new) * DT;
        m.v = v_new;
        // Never run off the end of the path.
        m.s = m.s.min(m.path.len());
        let front = m.s + m.center_ahead + m.length / 2.0;
        if let Some(stop) = &mut m.stop
            && !stop.done
            && m.v < 0.3
            && stop.s - front < 2.5
        {
            stop.waited += DT;
            stop.done = stop.waited >= stop.duration;
        }
    }
    m.cursor = m.path.locate(m.s, m.cursor);
    record(m);
}

/// The acceleration of mover `i` for the next step.
fn accel(
    i: usize,
    movers: &mut [Mover],
    snaps: &[Snap],
    leader: Option<Leader>,
    ctx: &SimContext,
    t: f64,
) -> f64 {
    if movers[i].constant_velocity {
        return 0.0;
    }
    let m = &movers[i];
    let idm = m.idm;
    let v = m.v;
    let v_des = curve_limit(m, ctx.lateral_accel);
    let mut a = idm_accel(&idm, v, v_des, leader.map(|l| (l.gap, l.v, idm.s0)));
    let front = m.front();
    // Virtual stationary obstacles with the front stopping `s0` short of them.
    let mut obstacle = |s_obs: f64, s0: f64| {
        a = a.min(idm_accel(&idm, v, v_des, Some((s_obs - front, 0.0, s0))));
    };
    obstacle(m.path.len() - 0.5, 1.0);
    if let Some(stop) = m.stop
        && !stop.done
        && stop.s - front > -1.0
    {
        obstacle(stop.s, 0.3);
    }
    let Some((k, j)) = m.upcoming_junction() else {
        return a.clamp(-MAX_BRAKE, idm.a);
    };
    if m.role == Role::Walker {
        if j.turn == Turn::Straight {
            let gap = j.stop_s - front;
            if (-0.2..4.0).contains(&gap) {
                let piece = &m.path.pieces[k];
                let (ax, ay, _) = piece.at(piece.s0);
                let (bx, by, _) = piece.at(piece.s0 + piece.len);
                if crossing_conflict([ax, ay], [bx, by], movers, snaps) {
                    obstacle(j.stop_s, 0.2);
                }
            }
        }
        return a.clamp(-MAX_BRAKE, idm.a);
    }
    let gap = j.stop_s - front;
    let past_stop = gap < 0.0;
    let mut committed = movers[i].committed == Some(k) || past_stop;
    let mut must_stop = false;
    match ctx.control.at(j.node) {
        NodeControl::Signal { .. } => {
            let green = ctx.control.green(j.node, j.approach.axis(), t);
            if !green && !committed {
                let b_stop = idm.b.max(3.5);
                if gap >= v * v / (2.0 * b_stop) - 0.5 {
                    must_stop = true;
                } else {
                    committed = true;
                }
            }
        }
        NodeControl::Priority { major } => {
            if j.approach.axis() != major && !committed {
                // Minor road: a full stop at the line, then go when the major road is clear.
                if movers[i].halted != Some(k) && v < 0.3 && gap < 1.5 {
                    movers[i].halted = Some(k);
                }
                must_stop =
                    movers[i].halted != Some(k) || priority_conflict(i, j.node, major, snaps);
            }
        }
    }
    if committed {
        movers[i].committed = Some(k);
    }
    let m = &movers[i];
    if must_stop && gap < 150.0 {
        obstacle(j.stop_s, 0.8);
    }
    if !must_stop
        && j.turn == Turn::Left
        && j.yield_s - m.front() > -0.3
        && oncoming_conflict(i, j.node, j.approach, snaps)
    {
        obstacle(j.yield_s, 0.3);
    }
    a.clamp(-MAX_BRAKE, idm.a)
}

/// Caps initial speeds so nobody starts out closer to a leader, a red light or a curve than it
/// could handle: the speed at which IDM's desired gap equals the actual one.
pub(crate) fn settle_initial_speeds(movers: &mut [Mover], ctx: &SimContext) {
    for m in movers.iter_mut() {
        m.cursor = m.path.locate(m.s, 0);
    }
    let snaps = snapshot(movers);
    for i in 0..movers.len() {
        if movers[i].constant_velocity {
            continue;
        }
        let leader = find_leader(i, movers, &snaps);
        let m = &movers[i];
        let mut v = m.v.min(curve_limit(m, ctx.lateral_accel));
        if let Some(l) = leader {
            v = v.min(((l.gap - m.idm.s0) / m.idm.t).max(0.0));
        }
        if let Some((_, j)) = m.upcoming_junction()
            && m.role.is_vehicle()
            && !ctx.control.green(j.node, j.approach.axis(), 0.0)
        {
            let gap = j.stop_s - m.front();
            if gap > 0.0 {
                v = v.min((2.0 * m.idm.b * (gap - 1.0).max(0.0)).sqrt());
            }
        }
        movers[i].v = v.max(0.0);
    }
}
