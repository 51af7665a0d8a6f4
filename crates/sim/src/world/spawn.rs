//! Placing the ego and the agents: the ego near the origin a little before an intersection;
//! cars, cyclists and pedestrians on lanes and sidewalks along the ego's planned route (both
//! directions, ahead and behind), never overlapping each other or the ego.

use super::bodies::{self, Body};
use super::path::{Geom, Path, Piece, RouteStart, build_route};
use super::roads::{Dir, Grid, Node, Turn};
use super::traffic::{Control, Idm, Mover, NodeControl, Role, StopEvent};
use super::{Kinematics, Rect, WorldConfig};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use stalefusion_geom::Class;

/// A spawned agent's looks and class, parallel to its mover.
#[derive(Debug, Clone)]
pub(crate) struct AgentLook {
    pub body: Body,
    pub class: Class,
}

/// A pedestrian standing still on a sidewalk.
#[derive(Debug, Clone)]
pub(crate) struct Standing {
    pub body: Body,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// A turn choice at an intersection: turn with probability `p_turn` when the lane allows one.
fn random_turn(rng: &mut ChaCha8Rng, options: &[Turn], p_turn: f64) -> Turn {
    let turns: Vec<Turn> = options
        .iter()
        .copied()
        .filter(|&t| t != Turn::Straight)
        .collect();
    let straight = options.contains(&Turn::Straight);
    if !turns.is_empty() && (!straight || rng.random_bool(p_turn)) {
        turns[rng.random_range(0..turns.len())]
    } else if straight {
        Turn::Straight
    } else {
        options[0]
    }
}

/// The intersection nearest the origin.
fn origin_node(grid: &Grid) -> Node {
    let nearest = |v: &[f64]| {
        (0..v.len())
            .min_by(|&a, &b| v[a].abs().total_cmp(&v[b].abs()))
            .unwrap_or(0)
    };
    Node {
        i: nearest(&grid.xs),
        j: nearest(&grid.ys),
    }
}

/// An unscheduled stop on a straight piece of `path` ahead of `s`, if `p` says so.
fn random_stop(
    rng: &mut ChaCha8Rng,
    path: &Path,
    s: f64,
    reach: f64,
    after: f64,
    p: f64,
    dur: (f64, f64),
) -> Option<StopEvent> {
    if !rng.random_bool(p) {
        return None;
    }
    let pieces: Vec<&Piece> = path
        .pieces
        .iter()
        .filter(|pc| {
            // Straight road only: not in an intersection, not in a lane change.
            matches!(pc.geom, Geom::Line { .. })
                && pc.junction.is_none()
                && pc.len >= 8.0
                && pc.s0 + pc.len > after.max(s + 8.0)
                && pc.s0 < s + reach
        })
        .collect();
    if pieces.is_empty() {
        return None;
    }
    let pc = pieces[rng.random_range(0..pieces.len())];
    let lo = (pc.s0 + 0.2 * pc.len).max(after).max(s + 8.0);
    let hi = (pc.s0 + 0.8 * pc.len).max(lo + 0.1);
    Some(StopEvent {
        s: rng.random_range(lo..hi),
        duration: rng.random_range(dur.0..dur.1),
        waited: 0.0,
        done: false,
    })
}

/// The ego: on the road leading into the intersection nearest the origin, 15-45 m before its
/// stop line, turning right there (if `ego_first_turn`, from the kerb-side lane, with priority
/// over the crossing road).
pub(crate) fn ego(
    config: &WorldConfig,
    grid: &Grid,
    control: &mut Control,
    rng: &mut ChaCha8Rng,
    duration: f64,
) -> Mover {
    let b = origin_node(grid);
    let mut d = Dir::ALL[rng.random_range(0..4)];
    for _ in 0..4 {
        if grid.neighbour(b, d.opposite()).is_some() {
            break;
        }
        d = d.left_turn();
    }
    let a = grid.neighbour(b, d.opposite()).unwrap_or(b);
    let n = grid.lanes;
    // A first right turn from the kerb-side lane: it needs no gap in oncoming traffic, so it
    // reliably happens within the first seconds.
    let lane = if config.ego_first_turn {
        n - 1
    } else {
        rng.random_range(0..n)
    };
    let first = Turn::Right;
    let length = config.ego_length_m;
    let center_ahead = length / 2.0 - config.ego_rear_overhang_m;
    let edge_len = grid.edge_len(a, d).unwrap_or(50.0);
    let stop_s = edge_len + grid.reach() - grid.stop_line_dist();
    let to_stop = rng.random_range(15.0..45.0_f64).min(edge_len - 2.0);
    let s = (stop_s - to_stop - center_ahead - length / 2.0).max(0.0);
    let v_max = config.ego_max_speed_mps;
    let mut calls = 0;
    let p_turn = config.ego_turn_probability;
    let forced = config.ego_first_turn;
    let start = RouteStart {
        node: a,
        dir: d,
        offset: grid.lane_offset(lane),
        lane: Some(lane),
        walker: false,
        lane_changes: true,
    };
    let path = build_route(
        grid,
        start,
        s + v_max * duration + 200.0,
        |_, _, options| {
            calls += 1;
            if calls == 1 && forced && options.contains(&first) {
                first
            } else {
                random_turn(rng, options, p_turn)
            }
        },
    );
    if forced {
        // No signal there: the ego's road has priority, so nothing but a crossing pedestrian
        // can hold the turn up.
        control
            .overrides
            .push((b, NodeControl::Priority { major: d.axis() }));
    }
    // The unscheduled stop comes after the first intersection, so it cannot delay the turn.
    let after_first = path
        .pieces
        .iter()
        .find(|p| p.junction.is_some())
        .map_or(0.0, |p| p.s0 + p.len + 5.0);
    // Within the distance the ego typically covers in the segment.
    let reach = (0.35 * v_max * duration).max(after_first - s + 40.0);
    let stop = random_stop(
        rng,
        &path,
        s,
        reach,
        after_first,
        config.ego_stop_probability,
        (1.5, 5.0),
    );
    Mover {
        role: Role::Ego,
        path,
        s,
        v: rng.random_range(0.0..0.8) * v_max,
        idm: Idm {
            v0: v_max,
            a: config.ego_max_accel_mps2,
            b: config.ego_comfort_decel_mps2,
            t: 1.4,
            s0: 2.0,
        },
        length,
        width: config.ego_width_m,
        center_ahead,
        constant_velocity: false,
        stop,
        cursor: 0,
        committed: None,
        halted: None,
        states: Vec::new(),
    }
}

/// Points along the ego's planned route (5 m apart) from a little behind its start to about as
/// far as it may get in the segment.
pub(crate) fn route_samples(ego: &Mover, ahead: f64) -> Vec<[f64; 2]> {
    let mut out = Vec::new();
    let mut s = (ego.s - 40.0).max(0.0);
    let end = (ego.s + ahead).min(ego.path.len());
    let mut hint = 0;
    while s <= end {
        hint = ego.path.locate(s, hint);
        let (x, y, _) = ego.path.pieces[hint].at(s);
        out.push([x, y]);
        s += 5.0;
    }
    out
}

/// Squared distance from `p` to the nearest of `pts`.
pub(crate) fn nearest2(pts: &[[f64; 2]], p: [f64; 2]) -> f64 {
    pts.iter()
        .map(|q| (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2))
        .fold(f64::INFINITY, f64::min)
}

/// Straight roads (as `(node, E or N, length)`) with some point within `radius` of `pts`.
pub(crate) fn edges_near(grid: &Grid, pts: &[[f64; 2]], radius: f64) -> Vec<(Node, Dir, f64)> {
    let mut out = Vec::new();
    if pts.is_empty() {
        return out;
    }
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for p in pts {
        x0 = x0.min(p[0]);
        x1 = x1.max(p[0]);
        y0 = y0.min(p[1]);
        y1 = y1.max(p[1]);
    }
    let pad = radius + 2.0 * grid.reach() + 1000.0_f64.min(radius + 200.0);
    let i0 = grid.xs.partition_point(|&x| x < x0 - pad);
    let i1 = grid.xs.partition_point(|&x| x <= x1 + pad);
    let j0 = grid.ys.partition_point(|&y| y < y0 - pad);
    let j1 = grid.ys.partition_point(|&y| y <= y1 + pad);
    let r2 = radius * radius;
    for i in i0..i1 {
        for j in j0..j1 {
            let n = Node { i, j };
            for d in [Dir::E, Dir::N] {
                let Some(len) = grid.edge_len(n, d) else {
                    continue;
                };
                let steps = (len / 8.0).ceil().max(1.0) as usize;
                let near = (0..=steps).any(|k| {
                    let p = grid.edge_point(n, d, len * k as f64 / steps as f64, 0.0);
                    nearest2(pts, p) <= r2
                });
                if near {
                    out.push((n, d, len));
                }
            }
        }
    }
    out
}

/// Where agents go.
pub(crate) struct Spawner<'a> {
    pub grid: &'a Grid,
    pub config: &'a WorldConfig,
    pub route: Vec<[f64; 2]>,
    pub edges: Vec<(Node, Dir, f64)>,
    cumulative: Vec<f64>,
    /// Footprints (inflated by a clearance) of everything placed so far.
    pub occupied: Vec<Rect>,
    pub duration: f64,
}

impl<'a> Spawner<'a> {
    pub fn new(
        grid: &'a Grid,
        config: &'a WorldConfig,
        route: Vec<[f64; 2]>,
        duration: f64,
    ) -> Self {
        let edges = edges_near(grid, &route, config.spawn_radius_m);
        let mut acc = 0.0;
        let cumulative = edges
            .iter()
            .map(|e| {
                acc += e.2;
                acc
            })
            .collect();
        Spawner {
            grid,
            config,
            route,
            edges,
            cumulative,
            occupied: Vec::new(),
            duration,
        }
    }

    /// A random straight road near the route, weighted by length, in a random direction:
    /// `(start node, heading, length)`.
    fn pick_edge(&self, rng: &mut ChaCha8Rng) -> Option<(Node, Dir, f64)> {
        let total = *self.cumulative.last()?;
        let x = rng.random_range(0.0..total);
        let k = self
            .cumulative
            .partition_point(|&c| c <= x)
            .min(self.edges.len() - 1);
        let (n, d, len) = self.edges[k];
        if rng.random_bool(0.5) {
            let m = self.grid.neighbour(n, d)?;
            Some((m, d.opposite(), len))
        } else {
            Some((n, d, len))
        }
    }

    /// The footprint `rect` at `rect.c` if that point is within the spawn radius of the ego's
    /// route and the footprint overlaps nothing placed yet.
    fn free_near_route(&self, rect: Rect) -> Option<Rect> {
        let near = nearest2(&self.route, rect.c) <= self.config.spawn_radius_m.powi(2);
        (near && self.free(&rect)).then_some(rect)
    }

    fn free(&self, r: &Rect) -> bool {
        !self.occupied.iter().any(|o| o.overlaps(r))
    }

    /// Places one vehicle (car or cyclist); `None` when no free spot turned up.
    pub fn vehicle(&mut self, rng: &mut ChaCha8Rng, role: Role) -> Option<(Mover, AgentLook)> {
        let cfg = self.config;
        let g = self.grid;
        let k = self.vehicle_kind(rng, role);
        let (l, w) = (k.body.size.x, k.body.size.y);
        for _ in 0..60 {
            let (n, d, len) = self.pick_edge(rng)?;
            if len < l + 6.5 {
                continue;
            }
            let s = rng.random_range(l / 2.0 + 3.0..len - l / 2.0 - 3.0);
            let p = g.edge_point(n, d, s, k.offset);
            let Some(rect) = self.free_near_route(Rect {
                c: p,
                yaw: d.yaw(),
                hl: l / 2.0 + 3.0,
                hw: w / 2.0 + 0.2,
            }) else {
                continue;
            };
            self.occupied.push(rect);
            let cv = cfg.kinematics == Kinematics::ConstantVelocity;
            let (path, s_path, stop) = if cv {
                let line = Path::line(p, d.yaw(), k.idm.v0 * self.duration + 50.0);
                (line, 0.0, None)
            } else {
                let start = RouteStart {
                    node: n,
                    dir: d,
                    offset: k.offset,
                    lane: Some(k.lane),
                    walker: false,
                    lane_changes: role == Role::Car,
                };
                let path = self.route_near_ego(rng, start, s + k.idm.v0 * self.duration + 150.0);
                let stop = random_stop(
                    rng,
                    &path,
                    s,
                    k.idm.v0 * self.duration * 0.4,
                    0.0,
                    cfg.stop_probability,
                    (1.0, 6.0),
                );
                (path, s, stop)
            };
            let v = if cv {
                k.idm.v0
            } else {
                k.idm.v0 * rng.random_range(0.5..1.0)
            };
            let mover = Mover {
                role,
                path,
                s: s_path,
                v,
                idm: k.idm,
                length: l,
                width: w,
                center_ahead: 0.0,
                constant_velocity: cv,
                stop,
                cursor: 0,
                committed: None,
                halted: None,
                states: Vec::new(),
            };
            return Some((
                mover,
                AgentLook {
                    body: k.body,
                    class: k.class,
                },
            ));
        }
        None
    }

    /// A vehicle's body, lane, lateral offset and driver (IDM parameters), drawn for `role`.
    fn vehicle_kind(&self, rng: &mut ChaCha8Rng, role: Role) -> VehicleKind {
        let cfg = self.config;
        let g = self.grid;
        match role {
            Role::Car => {
                let lane = rng.random_range(0..g.lanes);
                let v0 = rng.random_range(cfg.car_speed_min_mps..=cfg.car_speed_max_mps);
                let body = bodies::car(rng, g.lane_w - 0.3);
                let (a, b, t, s0) = (
                    rng.random_range(1.4..2.6),
                    rng.random_range(2.0..3.2),
                    rng.random_range(1.0..1.8),
                    rng.random_range(1.5..2.5),
                );
                VehicleKind {
                    body,
                    class: Class::Car,
                    lane,
                    offset: g.lane_offset(lane),
                    idm: Idm { v0, a, b, t, s0 },
                }
            }
            _ => {
                let v0 = rng.random_range(cfg.cyclist_speed_min_mps..=cfg.cyclist_speed_max_mps);
                let body = bodies::cyclist(rng);
                VehicleKind {
                    body,
                    class: Class::Cyc,
                    lane: g.lanes - 1,
                    // At the kerb side of the kerb lane, leaving room for cars to pass.
                    offset: g.lanes as f64 * g.lane_w - 0.4,
                    idm: Idm {
                        v0,
                        a: 1.0,
                        b: 1.5,
                        t: 1.0,
                        s0: 1.0,
                    },
                }
            }
        }
    }

    /// A route of at least `min_len` metres from `start` whose turns prefer to keep the agent
    /// near the ego's route, so the agents stay around the ego instead of driving off.
    fn route_near_ego(&self, rng: &mut ChaCha8Rng, start: RouteStart, min_len: f64) -> Path {
        let g = self.grid;
        let route = &self.route;
        let p_turn = self.config.turn_probability;
        let stay2 = (self.config.spawn_radius_m + 20.0).powi(2);
        build_route(g, start, min_len, |node, approach, opts| {
            let keep: Vec<Turn> = opts
                .iter()
                .copied()
                .filter(|&t| {
                    g.neighbour(node, approach.after(t))
                        .is_some_and(|m| nearest2(route, g.node_pos(m)) <= stay2)
                })
                .collect();
            random_turn(rng, if keep.is_empty() { opts } else { &keep }, p_turn)
        })
    }

    /// Lateral offset band of walkers: they keep right, one direction on each half of the
    /// sidewalk, so walkers meeting head-on pass without touching.
    fn walker_offset(&self, rng: &mut ChaCha8Rng, side: f64) -> f64 {
        let g = self.grid;
        let m = rng.random_range(0.38..0.52) * g.sidewalk_w / 3.0;
        side * (g.half_road + g.sidewalk_w / 2.0) + m
    }

    /// Places one walking pedestrian; crossers start a few metres before an intersection and
    /// go straight over it.
    pub fn walker(&mut self, rng: &mut ChaCha8Rng, crosser: bool) -> Option<(Mover, AgentLook)> {
        let cfg = self.config;
        let g = self.grid;
        let body = bodies::pedestrian(rng, true);
        let (l, w) = (body.size.x, body.size.y);
        let v0 = rng.random_range(cfg.pedestrian_speed_min_mps..=cfg.pedestrian_speed_max_mps);
        for _ in 0..60 {
            let (n, d, len) = self.pick_edge(rng)?;
            let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let o = self.walker_offset(rng, side);
            let s = if crosser {
                len - rng.random_range(1.0..12.0_f64.min(len - 1.0).max(1.5))
            } else {
                rng.random_range(1.0..len - 1.0)
            };
            let p = g.edge_point(n, d, s, o);
            let Some(rect) = self.free_near_route(Rect {
                c: p,
                yaw: d.yaw(),
                hl: l / 2.0 + 0.8,
                hw: w / 2.0 + 0.05,
            }) else {
                continue;
            };
            if crosser && g.neighbour(n, d).and_then(|m| g.neighbour(m, d)).is_none() {
                continue;
            }
            self.occupied.push(rect);
            let cv = cfg.kinematics == Kinematics::ConstantVelocity;
            let (path, s_path) = if cv {
                (Path::line(p, d.yaw(), v0 * self.duration + 50.0), 0.0)
            } else {
                let mut first = true;
                let around = if side > 0.0 { Turn::Right } else { Turn::Left };
                let path = build_route(
                    g,
                    RouteStart {
                        node: n,
                        dir: d,
                        offset: o,
                        lane: None,
                        walker: true,
                        lane_changes: false,
                    },
                    s + v0 * self.duration + 60.0,
                    |_, _, opts| {
                        let want = if first && crosser {
                            Turn::Straight
                        } else {
                            around
                        };
                        first = false;
                        if opts.contains(&want) { want } else { opts[0] }
                    },
                );
                (path, s)
            };
            let mover = Mover {
                role: Role::Walker,
                path,
                s: s_path,
                v: v0,
                idm: Idm {
                    v0,
                    a: 1.0,
                    b: 1.5,
                    t: 0.6,
                    s0: 0.4,
                },
                length: l,
                width: w,
                center_ahead: 0.0,
                constant_velocity: cv,
                stop: None,
                cursor: 0,
                committed: None,
                halted: None,
                states: Vec::new(),
            };
            return Some((
                mover,
                AgentLook {
                    body,
                    class: Class::Ped,
                },
            ));
        }
        None
    }

    /// Places one standing pedestrian at the lot side of a sidewalk, out of the walkers' way,
    /// facing along the sidewalk.
    pub fn standing(&mut self, rng: &mut ChaCha8Rng) -> Option<Standing> {
        let g = self.grid;
        let body = bodies::pedestrian(rng, false);
        let (l, w) = (body.size.x, body.size.y);
        for _ in 0..60 {
            let (n, d, len) = self.pick_edge(rng)?;
            let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let o = side * (g.half_road + g.sidewalk_w - 0.22);
            let s = rng.random_range(1.0..len - 1.0);
            let p = g.edge_point(n, d, s, o);
            if nearest2(&self.route, p) > self.config.spawn_radius_m.powi(2) {
                continue;
            }
            let yaw = d.yaw()
                + if rng.random_bool(0.5) {
                    0.0
                } else {
                    std::f64::consts::PI
                }
                + rng.random_range(-0.2..0.2);
            let rect = Rect {
                c: p,
                yaw,
                hl: l / 2.0 + 0.1,
                hw: w / 2.0 + 0.1,
            };
            if !self.free(&rect) {
                continue;
            }
            self.occupied.push(rect);
            return Some(Standing {
                body,
                x: p[0],
                y: p[1],
                yaw,
            });
        }
        None
    }
}

/// What [`Spawner::vehicle`] draws before it looks for a spot.
struct VehicleKind {
    body: Body,
    class: Class,
    lane: usize,
    /// Lateral offset from the road's centre line, metres.
    offset: f64,
    idm: Idm,
}
