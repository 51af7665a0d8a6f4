//! Static clutter along the ego's route: buildings on the lots, street lights and sign poles at
//! the kerb, trees on the verges, traffic signals at intersections, parked cars in the parking
//! lanes. Only what lies within `clutter_radius_m` of the ego's driven route is placed.

use super::bodies::{self, Body};
use super::roads::{Dir, Grid, Node};
use super::spawn::{edges_near, nearest2};
use super::traffic::{Control, NodeControl};
use super::{Rect, WorldConfig};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;

/// What a clutter item is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ClutterKind {
    Building,
    Pole,
    Tree,
    ParkedCar,
}

/// A placed static item: body and planar pose.
#[derive(Debug, Clone)]
pub(crate) struct Item {
    pub kind: ClutterKind,
    pub body: Body,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// Positions along `[0, len]` with mean spacing `100 / per_100m`, jittered.
fn spaced(rng: &mut ChaCha8Rng, len: f64, per_100m: f64, margin: f64) -> Vec<f64> {
    let mut out = Vec::new();
    if per_100m <= 0.0 {
        return out;
    }
    let pitch = 100.0 / per_100m;
    let mut s = margin + rng.random_range(0.0..pitch);
    while s < len - margin {
        out.push(s);
        s += pitch * rng.random_range(0.6..1.4);
    }
    out
}

/// Every clutter item near the route `pts` (the ego's driven positions).
pub(crate) fn generate(
    config: &WorldConfig,
    grid: &Grid,
    pts: &[[f64; 2]],
    control: &Control,
    rng: &mut ChaCha8Rng,
) -> Vec<Item> {
    let mut items = Vec::new();
    let radius = config.clutter_radius_m;
    if pts.is_empty() || radius <= 0.0 {
        return items;
    }
    let r2 = radius * radius;
    let near = |p: [f64; 2]| nearest2(pts, p) <= r2;
    let h = grid.half_road;
    let sw = grid.sidewalk_w;
    for (n, d, len) in edges_near(grid, pts, radius) {
        for side in [1.0, -1.0] {
            let r = d.right();
            // Travel direction of the lanes on this side.
            let travel = if side > 0.0 { d } else { d.opposite() };
            if grid.parking_w > 0.0 && config.parked_cars_per_100m > 0.0 {
                let o = side * grid.parking_offset();
                let pitch = 100.0 / config.parked_cars_per_100m.max(1e-9);
                let mut s = 4.0 + rng.random_range(0.0..pitch.min(30.0));
                loop {
                    let body = bodies::car(rng, grid.parking_w - 0.15);
                    let l = body.size.x;
                    if s + l > len - 4.0 {
                        break;
                    }
                    let p = grid.edge_point(n, d, s + l / 2.0, o);
                    if near(p) {
                        let yaw = travel.yaw() + rng.random_range(-0.02..0.02);
                        items.push(Item {
                            kind: ClutterKind::ParkedCar,
                            body,
                            x: p[0],
                            y: p[1],
                            yaw,
                        });
                    }
                    // Gaps exponential around the mean pitch, at least a manoeuvring gap.
                    let u: f64 = rng.random_range(1e-6..1.0);
                    s += l + (-(u.ln()) * (pitch - l).max(0.5)).max(0.8);
                }
            }
            for s in spaced(rng, len, config.poles_per_100m, 3.0) {
                let p = grid.edge_point(n, d, s, side * (h + 0.25));
                if !near(p) {
                    continue;
                }
                let (body, light) = bodies::pole(rng);
                // Lamp arms reach over the road; sign plates face the traffic.
                let yaw = if light {
                    (-side * r[1]).atan2(-side * r[0])
                } else {
                    travel.yaw()
                };
                items.push(Item {
                    kind: ClutterKind::Pole,
                    body,
                    x: p[0],
                    y: p[1],
                    yaw,
                });
            }
            for s in spaced(rng, len, config.trees_per_100m, 2.0) {
                let p = grid.edge_point(n, d, s, side * (h + sw + rng.random_range(0.9..1.5)));
                if near(p) {
                    let yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
                    items.push(Item {
                        kind: ClutterKind::Tree,
                        body: bodies::tree(rng),
                        x: p[0],
                        y: p[1],
                        yaw,
                    });
                }
            }
        }
    }
    signal_poles(grid, &near, control, rng, &mut items);
    buildings(config, grid, &near, pts, rng, &mut items);
    items
}

/// One signal per approach of each signalised intersection, on the kerb band of the sidewalk just before the stop line.
fn signal_poles(
    grid: &Grid,
    near: &dyn Fn([f64; 2]) -> bool,
    control: &Control,
    rng: &mut ChaCha8Rng,
    items: &mut Vec<Item>,
) {
    let h = grid.half_road;
    for i in 0..grid.xs.len() {
        for j in 0..grid.ys.len() {
            let n = Node { i, j };
            let c = grid.node_pos(n);
            if !near(c) || !matches!(control.at(n), NodeControl::Signal { .. }) {
                continue;
            }
            for d in Dir::ALL {
                if grid.neighbour(n, d.opposite()).is_none() {
                    continue;
                }
                let (v, r) = (d.vec(), d.right());
                let along = h + grid.sidewalk_w + 1.0;
                let lat = h + 0.3;
                let p = [
                    c[0] - v[0] * along + r[0] * lat,
                    c[1] - v[1] * along + r[1] * lat,
                ];
                items.push(Item {
                    kind: ClutterKind::Pole,
                    body: bodies::signal_pole(rng),
                    x: p[0],
                    y: p[1],
                    yaw: d.opposite().yaw(),
                });
            }
        }
    }
}

/// Buildings along the four sides of each block near the route, set back from the sidewalk.
fn buildings(
    config: &WorldConfig,
    grid: &Grid,
    near: &dyn Fn([f64; 2]) -> bool,
    pts: &[[f64; 2]],
    rng: &mut ChaCha8Rng,
    items: &mut Vec<Item>,
) {
    if config.buildings_per_100m <= 0.0 {
        return;
    }
    let inset = grid.half_road + grid.sidewalk_w;
    let pitch = 100.0 / config.buildings_per_100m;
    let reach = config.clutter_radius_m + config.block_size_max_m;
    for i in 0..grid.xs.len().saturating_sub(1) {
        for j in 0..grid.ys.len().saturating_sub(1) {
            let (x0, x1) = (grid.xs[i] + inset, grid.xs[i + 1] - inset);
            let (y0, y1) = (grid.ys[j] + inset, grid.ys[j + 1] - inset);
            let centre = [(x0 + x1) / 2.0, (y0 + y1) / 2.0];
            if nearest2(pts, centre) > reach * reach || x1 - x0 < 12.0 || y1 - y0 < 12.0 {
                continue;
            }
            let block_height = rng.random_range(0.0..1.0_f64);
            let mut placed: Vec<Rect> = Vec::new();
            // Sides: (start corner, along direction, outward normal, side length, depth room).
            let sides = [
                ([x0, y0], Dir::E, Dir::S, x1 - x0, y1 - y0),
                ([x1, y0], Dir::N, Dir::E, y1 - y0, x1 - x0),
                ([x1, y1], Dir::W, Dir::N, x1 - x0, y1 - y0),
                ([x0, y1], Dir::S, Dir::W, y1 - y0, x1 - x0),
            ];
            for (corner, along, out, side_len, room) in sides {
                let (a, nrm) = (along.vec(), out.vec());
                let mut s = rng.random_range(0.5..0.5 + pitch * 0.5);
                loop {
                    let frontage = (pitch * rng.random_range(0.55..0.95))
                        .clamp(6.0, 60.0)
                        .min(side_len - 1.0);
                    if s + frontage > side_len - 0.5 || frontage < 5.0 {
                        break;
                    }
                    let setback = rng.random_range(2.5..6.0);
                    let depth = rng
                        .random_range(8.0..22.0_f64)
                        .min(room / 2.0 - setback - 0.5);
                    let mid = s + frontage / 2.0;
                    s += frontage + (pitch - frontage).max(0.5) * rng.random_range(0.5..1.5);
                    if depth < 5.0 {
                        continue;
                    }
                    let back = setback + depth / 2.0;
                    let c = [
                        corner[0] + a[0] * mid - nrm[0] * back,
                        corner[1] + a[1] * mid - nrm[1] * back,
                    ];
                    let yaw = (-nrm[0]).atan2(nrm[1]);
                    let rect = Rect {
                        c,
                        yaw,
                        hl: frontage / 2.0 + 0.5,
                        hw: depth / 2.0 + 0.5,
                    };
                    if placed.iter().any(|o| o.overlaps(&rect)) || !near(c) {
                        continue;
                    }
                    let (lo, hi) = (config.building_height_min_m, config.building_height_max_m);
                    let height =
                        lo + (hi - lo) * rng.random_range(0.0..1.0) * (0.35 + 0.65 * block_height);
                    placed.push(rect);
                    items.push(Item {
                        kind: ClutterKind::Building,
                        body: bodies::building(rng, frontage, depth, height),
                        x: c[0],
                        y: c[1],
                        yaw,
                    });
                }
            }
        }
    }
}
