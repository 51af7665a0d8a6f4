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
        offset: o,
        lane,
        walker,
    } = start;
    let mut path = Path { pieces: Vec::new() };
    let (mut node, mut d) = (start, dir);
    let reach = grid.reach();
    while let (Some(len), Some(next)) = (grid.edge_len(node, d), grid.neighbour(node, d)) {
        path.push(
            Geom::Line {
                start: grid.edge_point(node, d, 0.0, o),
                dir: d.vec(),
            },
            len,
            None,
        );
        if path.len() >= min_len {
            break;
        }
        let options = allowed_turns(grid, next, d, lane);
        if options.is_empty() {
            break;
        }
        let turn = choose(next, d, &options);
        let turn = if options.contains(&turn) {
            turn
        } else {
            options[0]
        };
        let c = grid.node_pos(next);
        let (v, r) = (d.vec(), d.right());
        let entry = [
            c[0] - v[0] * reach + r[0] * o,
            c[1] - v[1] * reach + r[1] * o,
        ];
        let s_entry = path.len();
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
        path.push(geom, len, Some(junction));
        node = next;
        d = d.after(turn);
    }
    path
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
