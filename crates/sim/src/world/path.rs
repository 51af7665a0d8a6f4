//! Paths agents follow: chains of straight lines and circular arcs, parameterised by arc
//! length, built along the road grid (lanes, turning arcs at intersections, sidewalk loops).

use super::roads::{Dir, Grid, Node, Turn};
use std::f64::consts::{FRAC_PI_2, PI, TAU};

fn wrap(a: f64) -> f64 {
    (a + PI).rem_euclid(TAU) - PI
}

/// The shape of one path piece.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Geom {
    /// From `start` along unit `dir`.
    Line { start: [f64; 2], dir: [f64; 2] },
    /// Around `center` with `radius`, from polar angle `angle0`; `sign` +1 is counter-clockwise
    /// (a left turn), -1 clockwise.
    Arc {
        center: [f64; 2],
        radius: f64,
        angle0: f64,
        sign: f64,
    },
}

/// What an intersection crossing is, for signals and yielding.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Junction {
    pub node: Node,
    /// Heading when entering.
    pub approach: Dir,
    pub turn: Turn,
    /// Path position where a vehicle's front stops for a red light, or where a walker waits
    /// before stepping onto the road.
    pub stop_s: f64,
    /// Path position where a left-turning vehicle's front waits for oncoming traffic.
    pub yield_s: f64,
}

/// One piece of a path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Piece {
    pub geom: Geom,
    /// Path position of the piece's start.
    pub s0: f64,
    pub len: f64,
    /// Set on the pieces that cross an intersection.
    pub junction: Option<Junction>,
}

/// Where a point lies relative to a path piece.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Projection {
    /// Path position of the foot point.
    pub s: f64,
    /// Unsigned distance from the path.
    pub lateral: f64,
    /// Path heading at the foot point.
    pub heading: f64,
}

impl Piece {
    /// Position and heading at path position `s` (clamped to the piece).
    #[inline]
    pub fn at(&self, s: f64) -> (f64, f64, f64) {
        let t = (s - self.s0).clamp(0.0, self.len);
        match self.geom {
            Geom::Line { start, dir } => (
                start[0] + dir[0] * t,
                start[1] + dir[1] * t,
                dir[1].atan2(dir[0]),
            ),
            Geom::Arc {
                center,
                radius,
                angle0,
                sign,
            } => {
                let a = angle0 + sign * t / radius;
                (
                    center[0] + radius * a.cos(),
                    center[1] + radius * a.sin(),
                    wrap(a + sign * FRAC_PI_2),
                )
            }
        }
    }

    /// The foot point of `p` on this piece if it falls within the piece (with `slack` metres of
    /// tolerance at the ends) and within `max_lateral` of it.
    #[inline]
    pub fn project(&self, p: [f64; 2], max_lateral: f64, slack: f64) -> Option<Projection> {
        match self.geom {
            Geom::Line { start, dir } => {
                let (dx, dy) = (p[0] - start[0], p[1] - start[1]);
                let lateral = (dir[0] * dy - dir[1] * dx).abs();
                if lateral > max_lateral {
                    return None;
                }
                let t = dx * dir[0] + dy * dir[1];
                (t >= -slack && t <= self.len + slack).then(|| Projection {
                    s: self.s0 + t,
                    lateral,
                    heading: dir[1].atan2(dir[0]),
                })
            }
            Geom::Arc {
                center,
                radius,
                angle0,
                sign,
            } => {
                let (dx, dy) = (p[0] - center[0], p[1] - center[1]);
                let r = dx.hypot(dy);
                let lateral = (r - radius).abs();
                if lateral > max_lateral {
                    return None;
                }
                let a = dy.atan2(dx);
                let t = wrap(a - angle0) * sign * radius;
                (t >= -slack && t <= self.len + slack).then(|| Projection {
                    s: self.s0 + t,
                    lateral,
                    heading: wrap(a + sign * FRAC_PI_2),
                })
            }
        }
    }

    /// Radius of curvature (infinite for lines).
    pub fn radius(&self) -> f64 {
        match self.geom {
            Geom::Line { .. } => f64::INFINITY,
            Geom::Arc { radius, .. } => radius,
        }
    }
}

/// A chain of pieces.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Path {
    pub pieces: Vec<Piece>,
}

impl Path {
    /// A single straight line.
    pub fn line(start: [f64; 2], yaw: f64, len: f64) -> Path {
        Path {
            pieces: vec![Piece {
                geom: Geom::Line {
                    start,
                    dir: [yaw.cos(), yaw.sin()],
                },
                s0: 0.0,
                len,
                junction: None,
            }],
        }
    }

    /// Total length.
    pub fn len(&self) -> f64 {
        self.pieces.last().map_or(0.0, |p| p.s0 + p.len)
    }

    /// Index of the piece holding `s`, searching forward from `hint` (agents only move forward).
    #[inline]
    pub fn locate(&self, s: f64, hint: usize) -> usize {
        let mut k = hint.min(self.pieces.len().saturating_sub(1));
        while k + 1 < self.pieces.len() && s >= self.pieces[k].s0 + self.pieces[k].len {
            k += 1;
        }
        while k > 0 && s < self.pieces[k].s0 {
            k -= 1;
        }
        k
    }

    /// Position and heading at `s`.
    #[inline]
    pub fn at(&self, s: f64, hint: usize) -> (f64, f64, f64) {
        self.pieces[self.locate(s, hint)].at(s)
    }

    fn push(&mut self, geom: Geom, len: f64, junction: Option<Junction>) {
        let s0 = self.len();
        self.pieces.push(Piece {
            geom,
            s0,
            len,
            junction,
        });
    }
}

/// The turns an agent in a lane at lateral offset `o` may make at an intersection: right turns
/// from the kerb-side lane, left turns from the lane next to the centre line, straight on from
/// any lane; only towards roads the grid has.
pub(crate) fn allowed_turns(grid: &Grid, node: Node, d: Dir, lane: Option<usize>) -> Vec<Turn> {
    let mut out = Vec::with_capacity(3);
    for turn in [Turn::Straight, Turn::Left, Turn::Right] {
        let ok_lane = match (lane, turn) {
            (None, _) | (_, Turn::Straight) => true,
            (Some(k), Turn::Left) => k == 0,
            (Some(k), Turn::Right) => k + 1 == grid.lanes,
        };
        if ok_lane && grid.neighbour(node, d.after(turn)).is_some() {
            out.push(turn);
        }
    }
    if out.is_empty() {
        // A lane restriction at the grid's edge: any existing road rather than a dead end.
        out = [Turn::Straight, Turn::Left, Turn::Right]
            .into_iter()
            .filter(|&t| grid.neighbour(node, d.after(t)).is_some())
            .collect();
    }
    out
}

/// Where a route starts and how it may turn.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RouteStart {
    /// The route begins at the start of the straight road leaving this intersection...
    pub node: Node,
    /// ...in this direction.
    pub dir: Dir,
    /// Lateral offset to the right of the travel direction (lane or sidewalk line).
    pub offset: f64,
    /// The travel lane, restricting turns as [`allowed_turns`]; `None` allows any (walkers).
    pub lane: Option<usize>,
    /// A sidewalk path: its wait point at crossings is at the kerb, not a stop line.
    pub walker: bool,
    /// May change lanes on the way to turn where its lane does not allow it.
    pub lane_changes: bool,
}

/// A route along the grid from `start`, going on through intersections chosen by
/// `choose(node, approach, allowed)` until it is at least `min_len` long or reaches the grid's
/// edge.
pub(crate) fn build_route(
    grid: &Grid,
    start: RouteStart,
    min_len: f64,
    mut choose: impl FnMut(Node, Dir, &[Turn]) -> Turn,
) -> Path {
    let RouteStart {
        node: start,
        dir,
        offset: mut o,
        mut lane,
        walker,
        lane_changes,
    } = start;
    let mut path = Path { pieces: Vec::new() };
    let (mut node, mut d) = (start, dir);
    let mut first_edge = true;
    while let (Some(len), Some(next)) = (grid.edge_len(node, d), grid.neighbour(node, d)) {
        // Decide the turn at the end of this road first: a lane change on the way may be
        // needed (never on the first road, where the agent was placed on its lane).
        let can_change =
            lane_changes && !first_edge && lane.is_some() && len >= LANE_CHANGE_MIN + 15.0;
        let options = allowed_turns(grid, next, d, if can_change { None } else { lane });
        let turn = if options.is_empty() {
            None
        } else {
            let t = choose(next, d, &options);
            Some(if options.contains(&t) { t } else { options[0] })
        };
        let target = match (lane, turn) {
            (Some(_), Some(Turn::Left)) if can_change => Some(0),
            (Some(_), Some(Turn::Right)) if can_change => Some(grid.lanes - 1),
            _ => lane,
        };
        match (lane, target) {
            (Some(from), Some(to)) if from != to => {
                let o_to = grid.lane_offset(to);
                push_lane_change(&mut path, grid, node, d, o, o_to, len);
                o = o_to;
            }
            _ => path.push(
                Geom::Line {
                    start: grid.edge_point(node, d, 0.0, o),
                    dir: d.vec(),
                },
                len,
                None,
            ),
        }
        lane = target;
        first_edge = false;
        let Some(turn) = turn else { break };
        if path.len() >= min_len {
            break;
        }
        let (geom, len, junction) = junction_piece(grid, next, d, turn, o, path.len(), walker);
        path.push(geom, len, Some(junction));
        node = next;
        d = d.after(turn);
    }
    path
}

/// The piece through intersection `next`, approached in direction `d` at lateral offset `o`
/// and left by `turn`, starting at arc length `s_entry` of the route: its geometry, length
/// and the junction's stop and yield points (a walker waits at the kerb, not a stop line).
#[allow(clippy::too_many_arguments)]
fn junction_piece(
    grid: &Grid,
    next: Node,
    d: Dir,
    turn: Turn,
    o: f64,
    s_entry: f64,
    walker: bool,
) -> (Geom, f64, Junction) {
    let reach = grid.reach();
    let c = grid.node_pos(next);
    let (v, r) = (d.vec(), d.right());
    let entry = [
        c[0] - v[0] * reach + r[0] * o,
        c[1] - v[1] * reach + r[1] * o,
    ];
    let stop_s = if walker {
        s_entry + reach - (grid.kerb_dist_at(o) + 0.1)
    } else {
        s_entry + reach - grid.stop_line_dist()
    };
    let (geom, len, yield_s) = match turn {
        Turn::Straight => (
            Geom::Line {
                start: entry,
                dir: v,
            },
            2.0 * reach,
            stop_s,
        ),
        Turn::Right => {
            // Concentric with the kerb arc of the corner on the right.
            let center = [c[0] + (r[0] - v[0]) * reach, c[1] + (r[1] - v[1]) * reach];
            let radius = reach - o;
            let angle0 = (-r[1]).atan2(-r[0]);
            (
                Geom::Arc {
                    center,
                    radius,
                    angle0,
                    sign: -1.0,
                },
                radius * FRAC_PI_2,
                stop_s,
            )
        }
        Turn::Left => {
            let center = [c[0] + (-r[0] - v[0]) * reach, c[1] + (-r[1] - v[1]) * reach];
            let radius = reach + o;
            let angle0 = r[1].atan2(r[0]);
            // Wait just before the arc reaches the centre line, where oncoming lanes begin.
            let to_centre = radius * (reach / radius).clamp(-1.0, 1.0).acos();
            (
                Geom::Arc {
                    center,
                    radius,
                    angle0,
                    sign: 1.0,
                },
                radius * FRAC_PI_2,
                s_entry + to_centre - 0.8,
            )
        }
    };
    let junction = Junction {
        node: next,
        approach: d,
        turn,
        stop_s,
        yield_s,
    };
    (geom, len, junction)
}

/// Shortest straight length over which a lane change is made.
const LANE_CHANGE_MIN: f64 = 20.0;
/// Straight run after leaving an intersection before a lane change begins.
const LANE_CHANGE_LEAD: f64 = 4.0;

/// An arc of `radius` turning by `angle` (`sign` +1 left, -1 right) from `p` at `heading`:
/// the geometry, its end point.
fn arc_from(p: [f64; 2], heading: f64, radius: f64, sign: f64, angle: f64) -> (Geom, [f64; 2]) {
    let (sh, ch) = heading.sin_cos();
    let center = [p[0] - sign * radius * sh, p[1] + sign * radius * ch];
    let angle0 = heading - sign * FRAC_PI_2;
    let a1 = angle0 + sign * angle;
    let end = [center[0] + radius * a1.cos(), center[1] + radius * a1.sin()];
    (
        Geom::Arc {
            center,
            radius,
            angle0,
            sign,
        },
        end,
    )
}

/// The straight road leaving `node` in `d` (length `len`), changing from lateral offset
/// `o_from` to `o_to` on the way: a short straight, an S-curve of two equal arcs (exact arc
/// length, gentle yaw rate), and the rest straight on the new lane.
fn push_lane_change(
    path: &mut Path,
    grid: &Grid,
    node: Node,
    d: Dir,
    o_from: f64,
    o_to: f64,
    len: f64,
) {
    let change = (len - LANE_CHANGE_LEAD - 12.0).clamp(LANE_CHANGE_MIN, 40.0);
    let shift = o_to - o_from;
    // Two arcs turning by theta and back: lateral 2R(1 - cos theta), along 2R sin theta.
    let theta = 2.0 * (shift.abs() / change).atan();
    let radius = change / (2.0 * theta.sin());
    let arc_len = radius * theta;
    let sign = if shift > 0.0 { -1.0 } else { 1.0 }; // positive offsets are to the right
    path.push(
        Geom::Line {
            start: grid.edge_point(node, d, 0.0, o_from),
            dir: d.vec(),
        },
        LANE_CHANGE_LEAD,
        None,
    );
    let heading = d.yaw();
    let p0 = grid.edge_point(node, d, LANE_CHANGE_LEAD, o_from);
    let (g1, p1) = arc_from(p0, heading, radius, sign, theta);
    path.push(g1, arc_len, None);
    let (g2, _) = arc_from(p1, heading + sign * theta, radius, -sign, theta);
    path.push(g2, arc_len, None);
    let done = LANE_CHANGE_LEAD + change;
    path.push(
        Geom::Line {
            start: grid.edge_point(node, d, done, o_to),
            dir: d.vec(),
        },
        len - done,
        None,
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::WorldConfig;
    use rand::SeedableRng;

    fn grid() -> Grid {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        Grid::generate(&WorldConfig::default(), 500.0, &mut rng)
    }

    #[test]
    fn routes_are_continuous_in_position_and_heading() {
        let g = grid();
        let start = Node { i: 3, j: 3 };
        for (k, turns) in [
            [Turn::Right, Turn::Left, Turn::Straight],
            [Turn::Left, Turn::Right, Turn::Right],
        ]
        .iter()
        .enumerate()
        {
            let mut n = 0;
            let lane = if k == 0 { 1 } else { 0 };
            let o = g.lane_offset(lane);
            // Unrestricted lanes so every turn is taken as asked.
            let path = build_route(
                &g,
                RouteStart {
                    node: start,
                    dir: Dir::N,
                    offset: o,
                    lane: None,
                    walker: false,
                    lane_changes: false,
                },
                400.0,
                |_, _, _| {
                    n += 1;
                    turns[(n - 1) % 3]
                },
            );
            assert!(path.len() >= 400.0);
            for w in path.pieces.windows(2) {
                let (a, b) = (&w[0], &w[1]);
                let e = a.at(a.s0 + a.len);
                let s = b.at(b.s0);
                assert!((e.0 - s.0).hypot(e.1 - s.1) < 1e-9, "gap {e:?} {s:?}");
                assert!(wrap(e.2 - s.2).abs() < 1e-9, "kink {e:?} {s:?}");
                assert!((a.s0 + a.len - b.s0).abs() < 1e-9);
            }
            // Points on the path project back onto it.
            for p in &path.pieces {
                let s = p.s0 + 0.37 * p.len;
                let (x, y, h) = p.at(s);
                let pr = p.project([x, y], 0.1, 0.0).unwrap();
                assert!(
                    (pr.s - s).abs() < 1e-9
                        && pr.lateral < 1e-9
                        && wrap(pr.heading - h).abs() < 1e-9
                );
            }
        }
    }

    #[test]
    fn lane_changes_are_smooth_and_end_on_the_new_lane() {
        let g = grid();
        let start = Node { i: 3, j: 3 };
        let turns = [
            Turn::Right,
            Turn::Left,
            Turn::Left,
            Turn::Right,
            Turn::Straight,
        ];
        let mut n = 0;
        let start = RouteStart {
            node: start,
            dir: Dir::E,
            offset: g.lane_offset(1),
            lane: Some(1),
            walker: false,
            lane_changes: true,
        };
        let path = build_route(&g, start, 600.0, |_, _, _| {
            n += 1;
            turns[(n - 1) % turns.len()]
        });
        let mut changes = 0;
        for w in path.pieces.windows(2) {
            let (a, b) = (&w[0], &w[1]);
            let e = a.at(a.s0 + a.len);
            let s = b.at(b.s0);
            assert!((e.0 - s.0).hypot(e.1 - s.1) < 1e-9, "gap {e:?} {s:?}");
            assert!(wrap(e.2 - s.2).abs() < 1e-9, "kink {e:?} {s:?}");
            changes += (a.junction.is_none() && a.radius().is_finite()) as usize;
        }
        // Right from lane 1, then a left needs lane 0: one change (two arcs); the next left
        // stays; the right after needs lane 1 again.
        assert!(changes >= 4, "lane-change arcs: {changes}");
        // Every turn is taken from the lane that allows it.
        for p in &path.pieces {
            if let Some(j) = p.junction {
                let (x, y, _) = p.at(p.s0);
                let c = g.node_pos(j.node);
                let (v, r) = (j.approach.vec(), j.approach.right());
                let lateral = (x - c[0]) * r[0] + (y - c[1]) * r[1];
                let _ = v;
                match j.turn {
                    Turn::Left => assert!((lateral - g.lane_offset(0)).abs() < 1e-9),
                    Turn::Right => assert!((lateral - g.lane_offset(1)).abs() < 1e-9),
                    Turn::Straight => {}
                }
            }
        }
    }

    #[test]
    fn lane_restrictions_hold() {
        let g = grid();
        let n = Node { i: 3, j: 3 };
        assert_eq!(
            allowed_turns(&g, n, Dir::E, Some(0)),
            vec![Turn::Straight, Turn::Left]
        );
        assert_eq!(
            allowed_turns(&g, n, Dir::E, Some(1)),
            vec![Turn::Straight, Turn::Right]
        );
        // At the grid's corner, heading out of the grid: only the turns that stay in it.
        let corner = Node {
            i: g.xs.len() - 1,
            j: g.ys.len() - 1,
        };
        assert_eq!(allowed_turns(&g, corner, Dir::E, None), vec![Turn::Right]);
    }
}
