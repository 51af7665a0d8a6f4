//! The road grid: road centre lines, the cross-section (lanes, parking lane, kerb, sidewalk,
//! lot), intersection geometry, and the ground surface ([`CityGround`]) the sensors see.
//!
//! Roads run along x ("horizontal", at the `ys` lines) and along y ("vertical", at the `xs`
//! lines). Traffic keeps right. Seen from a road's centre line, one side holds, outwards:
//! `lanes` travel lanes, the parking lane, the kerb, the sidewalk, then the lot (grass, where
//! buildings and trees stand). At intersections the kerb is rounded with `corner_radius`.

use super::WorldConfig;
use super::noise;
use crate::scene::{GroundMap, Material};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;

/// A heading along the grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Dir {
    /// +x.
    E,
    /// +y.
    N,
    /// -x.
    W,
    /// -y.
    S,
}

impl Dir {
    pub const ALL: [Dir; 4] = [Dir::E, Dir::N, Dir::W, Dir::S];

    /// Unit vector.
    pub fn vec(self) -> [f64; 2] {
        match self {
            Dir::E => [1.0, 0.0],
            Dir::N => [0.0, 1.0],
            Dir::W => [-1.0, 0.0],
            Dir::S => [0.0, -1.0],
        }
    }

    /// Unit vector to the right of the heading (where its lanes are).
    pub fn right(self) -> [f64; 2] {
        let [x, y] = self.vec();
        [y, -x]
    }

    /// Heading angle about +z.
    pub fn yaw(self) -> f64 {
        use std::f64::consts::FRAC_PI_2;
        match self {
            Dir::E => 0.0,
            Dir::N => FRAC_PI_2,
            Dir::W => std::f64::consts::PI,
            Dir::S => -FRAC_PI_2,
        }
    }

    fn index(self) -> usize {
        self as usize
    }

    fn from_index(i: usize) -> Dir {
        Dir::ALL[i % 4]
    }

    pub fn left_turn(self) -> Dir {
        Dir::from_index(self.index() + 1)
    }

    pub fn right_turn(self) -> Dir {
        Dir::from_index(self.index() + 3)
    }

    pub fn opposite(self) -> Dir {
        Dir::from_index(self.index() + 2)
    }

    /// 0 for roads along x, 1 for roads along y (the signal phase it belongs to).
    pub fn axis(self) -> usize {
        self.index() % 2
    }

    /// The heading after `turn`.
    pub fn after(self, turn: Turn) -> Dir {
        match turn {
            Turn::Straight => self,
            Turn::Left => self.left_turn(),
            Turn::Right => self.right_turn(),
        }
    }
}

/// What an agent does at an intersection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Turn {
    Straight,
    Left,
    Right,
}

/// An intersection, by the indices of its two road lines.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Node {
    pub i: usize,
    pub j: usize,
}

/// The road network and its cross-section.
#[derive(Debug, Clone)]
pub(crate) struct Grid {
    /// x of the roads running along y, ascending.
    pub xs: Vec<f64>,
    /// y of the roads running along x, ascending.
    pub ys: Vec<f64>,
    pub lanes: usize,
    pub lane_w: f64,
    pub parking_w: f64,
    pub sidewalk_w: f64,
    pub corner_r: f64,
    /// Centre line to kerb.
    pub half_road: f64,
}

impl Grid {
    /// Road lines spaced by uniform draws in the block size range, covering `[-extent, extent]`
    /// in both axes, with one line of each axis through the origin so the ego starts near it.
    pub fn generate(config: &WorldConfig, extent: f64, rng: &mut ChaCha8Rng) -> Grid {
        let lines = |rng: &mut ChaCha8Rng| {
            let (lo, hi) = (config.block_size_min_m, config.block_size_max_m);
            let mut pos = vec![0.0];
            let mut x = 0.0;
            while x < extent {
                x += if hi > lo {
                    rng.random_range(lo..hi)
                } else {
                    lo
                };
                pos.push(x);
            }
            let mut x = 0.0;
            while x > -extent {
                x -= if hi > lo {
                    rng.random_range(lo..hi)
                } else {
                    lo
                };
                pos.push(x);
            }
            pos.sort_by(f64::total_cmp);
            pos
        };
        let xs = lines(rng);
        let ys = lines(rng);
        Grid {
            xs,
            ys,
            lanes: config.lanes_per_direction as usize,
            lane_w: config.lane_width_m,
            parking_w: config.parking_lane_width_m,
            sidewalk_w: config.sidewalk_width_m,
            corner_r: config.corner_radius_m,
            half_road: config.half_road(),
        }
    }

    /// Centre of an intersection.
    pub fn node_pos(&self, n: Node) -> [f64; 2] {
        [self.xs[n.i], self.ys[n.j]]
    }

    /// The neighbouring intersection in direction `d`, if the grid has one.
    pub fn neighbour(&self, n: Node, d: Dir) -> Option<Node> {
        let (i, j) = (n.i as isize, n.j as isize);
        let (i, j) = match d {
            Dir::E => (i + 1, j),
            Dir::N => (i, j + 1),
            Dir::W => (i - 1, j),
            Dir::S => (i, j - 1),
        };
        (i >= 0 && j >= 0 && (i as usize) < self.xs.len() && (j as usize) < self.ys.len())
            .then_some(Node {
                i: i as usize,
                j: j as usize,
            })
    }

    /// Distance from an intersection centre to where turning paths start (the end of the
    /// corner kerb arcs).
    pub fn reach(&self) -> f64 {
        self.half_road + self.corner_r
    }

    /// Length of the straight road between the intersection `n` and its neighbour in `d`
    /// (between the two junction zones).
    pub fn edge_len(&self, n: Node, d: Dir) -> Option<f64> {
        let m = self.neighbour(n, d)?;
        let [ax, ay] = self.node_pos(n);
        let [bx, by] = self.node_pos(m);
        Some((bx - ax).abs() + (by - ay).abs() - 2.0 * self.reach())
    }

    /// The point at along-distance `s` and signed lateral offset `o` (to the right of `d`) on
    /// the straight road leaving `n` in direction `d`.
    pub fn edge_point(&self, n: Node, d: Dir, s: f64, o: f64) -> [f64; 2] {
        let c = self.node_pos(n);
        let v = d.vec();
        let r = d.right();
        let along = self.reach() + s;
        [
            c[0] + v[0] * along + r[0] * o,
            c[1] + v[1] * along + r[1] * o,
        ]
    }

    /// Lateral offset of the centre of travel lane `k` (0 next to the centre line).
    pub fn lane_offset(&self, k: usize) -> f64 {
        (k as f64 + 0.5) * self.lane_w
    }

    /// Lateral offset of the parking lane's centre.
    pub fn parking_offset(&self) -> f64 {
        self.lanes as f64 * self.lane_w + self.parking_w / 2.0
    }

    /// Distance from an intersection centre, along the road, of the stop line's far edge.
    pub fn stop_line_dist(&self) -> f64 {
        self.half_road + self.sidewalk_w + 0.7
    }

    /// Along-road distance from the intersection centre at which a walker at lateral offset
    /// `o` (outside the kerb) reaches the road surface, given the rounded kerb.
    pub fn kerb_dist_at(&self, o: f64) -> f64 {
        let a = o.abs() - self.half_road;
        let rc = self.corner_r;
        if a >= rc || a < 0.0 {
            return self.half_road;
        }
        let b = rc - (rc * rc - (rc - a) * (rc - a)).max(0.0).sqrt();
        self.half_road + b
    }

    /// Signed offset of `v` from the nearest line of a sorted list (binary search; the
    /// reference for [`CityGround`]'s constant-time index).
    #[cfg(test)]
    fn nearest(lines: &[f64], v: f64) -> f64 {
        let k = lines.partition_point(|&l| l < v);
        let hi = if k < lines.len() {
            lines[k] - v
        } else {
            f64::INFINITY
        };
        let lo = if k > 0 {
            v - lines[k - 1]
        } else {
            f64::INFINITY
        };
        if hi < lo { -hi } else { lo }
    }

    /// Signed offsets of `(x, y)` from the nearest road of each axis: `(x - X_near, y - Y_near)`.
    #[cfg(test)]
    pub fn offsets(&self, x: f64, y: f64) -> (f64, f64) {
        (Grid::nearest(&self.xs, x), Grid::nearest(&self.ys, y))
    }

    /// What the ground is at `(x, y)`, without colour.
    #[cfg(test)]
    pub fn zone(&self, x: f64, y: f64) -> Zone {
        let (u, v) = self.offsets(x, y);
        self.zone_from_offsets(u, v)
    }

    #[inline]
    fn zone_from_offsets(&self, u: f64, v: f64) -> Zone {
        let h = self.half_road;
        let (du, dv) = (u.abs(), v.abs());
        if du <= h && dv <= h {
            return Zone::Junction;
        }
        if du <= h {
            // On a road along y: lateral offset u, distance from the intersection dv.
            return Zone::Road {
                lateral: u,
                from_node: dv,
                along_sign: v.signum(),
                axis: 1,
            };
        }
        if dv <= h {
            return Zone::Road {
                lateral: v,
                from_node: du,
                along_sign: u.signum(),
                axis: 0,
            };
        }
        let (a, b) = (du - h, dv - h);
        let rc = self.corner_r;
        let kerb = if a < rc && b < rc {
            rc - ((rc - a) * (rc - a) + (rc - b) * (rc - b)).sqrt()
        } else {
            a.min(b)
        };
        if kerb < 0.0 {
            Zone::CornerRoad
        } else if kerb <= self.sidewalk_w {
            Zone::Sidewalk { from_kerb: kerb }
        } else {
            Zone::Lot
        }
    }
}

/// A coarse classification of the ground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Zone {
    /// Inside an intersection box.
    Junction,
    /// The widened road inside a rounded corner.
    CornerRoad,
    /// On a road between intersections (including the crosswalk and stop-line zone).
    Road {
        /// Signed offset from the centre line (x offset for roads along y, y offset for roads
        /// along x).
        lateral: f64,
        /// Distance from the nearest intersection centre along the road.
        from_node: f64,
        /// Side of the intersection the point is on, along the road (+1 or -1).
        along_sign: f64,
        /// 0: road along x, 1: road along y.
        axis: usize,
    },
    /// On a sidewalk.
    Sidewalk {
        /// Distance from the kerb.
        from_kerb: f64,
    },
    /// Lot (grass, buildings).
    Lot,
}

#[cfg(test)]
impl Zone {
    /// Road surface (asphalt or markings).
    pub fn is_road(self) -> bool {
        matches!(self, Zone::Junction | Zone::CornerRoad | Zone::Road { .. })
    }
}

/// The ground surface of the city: asphalt with colour patches, lane markings (dashed centre
/// and lane lines, solid edge lines, stop lines, zebra crossings), concrete sidewalks with slab
/// joints and a lighter kerb, grass lots. Allocation-free; a lookup is two binary searches over
/// the road lines and a few integer hashes.
#[derive(Debug, Clone)]
pub struct CityGround {
    grid: Grid,
    texture: noise::Texture,
    xs: LineIndex,
    ys: LineIndex,
}

/// Constant-time nearest-line lookup: the sorted line positions bucketed finer than their
/// spacing, each bucket remembering the first line at or after its start.
#[derive(Debug, Clone)]
struct LineIndex {
    lines: Vec<f64>,
    origin: f64,
    inv_bucket: f64,
    first: Vec<u32>,
}

impl LineIndex {
    fn new(lines: &[f64]) -> Self {
        let lines = lines.to_vec();
        let (lo, hi) = (lines[0], lines[lines.len() - 1]);
        let min_gap = lines
            .windows(2)
            .map(|w| w[1] - w[0])
            .fold(f64::INFINITY, f64::min);
        // Buckets no wider than half the closest spacing hold at most one line each.
        let bucket = (min_gap / 2.0).clamp(1.0, 100.0);
        let n = (((hi - lo) / bucket).ceil() as usize + 1).min(1 << 20);
        let first = (0..n)
            .map(|b| lines.partition_point(|&l| l < lo + b as f64 * bucket) as u32)
            .collect();
        LineIndex {
            lines,
            origin: lo,
            inv_bucket: 1.0 / bucket,
            first,
        }
    }

    /// Signed offset of `v` from the nearest line.
    #[inline]
    fn offset(&self, v: f64) -> f64 {
        let b = ((v - self.origin) * self.inv_bucket).max(0.0) as usize;
        let k = self.first[b.min(self.first.len() - 1)] as usize;
        let n = self.lines.len();
        let mut best = f64::INFINITY;
        for idx in k.saturating_sub(1)..(k + 2).min(n) {
            let d = v - self.lines[idx];
            if d.abs() < best.abs() {
                best = d;
            }
        }
        best
    }
}

/// Dash pattern of centre and lane lines: 3 m painted every 9 m.
const DASH_PERIOD: f64 = 9.0;
const DASH_LEN: f64 = 3.0;
const LINE_HALF: f64 = 0.075;
const STOP_LINE_WIDTH: f64 = 0.4;

impl CityGround {
    /// Signed offsets from the nearest road of each axis (constant time).
    #[inline]
    pub(crate) fn offsets(&self, x: f64, y: f64) -> (f64, f64) {
        (self.xs.offset(x), self.ys.offset(y))
    }

    pub(crate) fn new(grid: Grid, salt: u64) -> Self {
        let (xs, ys) = (LineIndex::new(&grid.xs), LineIndex::new(&grid.ys));
        Self {
            grid,
            texture: noise::Texture::new(salt),
            xs,
            ys,
        }
    }

    /// Whether a point on the road at (`lateral`, `from_node`, `along`) is painted.
    #[inline]
    fn marking(
        &self,
        lateral: f64,
        from_node: f64,
        along_sign: f64,
        axis: usize,
        along: f64,
    ) -> bool {
        let g = &self.grid;
        let h = g.half_road;
        let dl = lateral.abs();
        let cw_lo = h;
        let cw_hi = h + g.sidewalk_w;
        if from_node < cw_lo {
            return false;
        }
        if from_node <= cw_hi {
            // Zebra crossing: 0.5 m stripes along the road, 0.5 m gaps, inset from the kerb.
            return from_node > cw_lo + 0.25
                && from_node < cw_hi - 0.25
                && dl < h - 0.3
                && crate::num::ifloor((lateral + h) * 2.0) & 1 == 0;
        }
        let travel = g.lanes as f64 * g.lane_w;
        let stop_far = g.stop_line_dist();
        if from_node <= stop_far {
            // Stop line across the approaching lanes only. Approaching traffic keeps right:
            // on a road along y north of the node (along_sign > 0) it drives south, its lanes
            // at negative x; on a road along x east of the node it drives west, lanes at +y.
            let approaching = if axis == 1 {
                lateral * along_sign < 0.0
            } else {
                lateral * along_sign > 0.0
            };
            return from_node >= stop_far - STOP_LINE_WIDTH && approaching && dl <= travel;
        }
        let dashed = noise::wrap_mod(along, DASH_PERIOD) < DASH_LEN;
        if dl < LINE_HALF {
            return dashed;
        }
        for k in 1..g.lanes {
            if (dl - k as f64 * g.lane_w).abs() < LINE_HALF * 0.8 {
                return dashed;
            }
        }
        // Solid edge line: between the travel lanes and the parking lane, or just inside the
        // kerb without parking.
        if g.parking_w > 0.0 {
            dl >= travel && dl <= travel + 2.0 * LINE_HALF
        } else {
            dl >= h - 0.35 && dl <= h - 0.2
        }
    }
}

#[inline]
fn shade(base: [f32; 3], delta: f32) -> [u8; 3] {
    [
        (base[0] + delta).clamp(0.0, 255.0) as u8,
        (base[1] + delta).clamp(0.0, 255.0) as u8,
        (base[2] + delta).clamp(0.0, 255.0) as u8,
    ]
}

impl GroundMap for CityGround {
    fn surface(&self, x: f64, y: f64) -> (Material, [u8; 3]) {
        let g = &self.grid;
        let (u, v) = self.offsets(x, y);
        let zone = g.zone_from_offsets(u, v);
        let tex = &self.texture;
        match zone {
            Zone::Junction | Zone::CornerRoad | Zone::Road { .. } => {
                if let Zone::Road {
                    lateral,
                    from_node,
                    along_sign,
                    axis,
                } = zone
                {
                    let along = if axis == 1 { y } else { x };
                    if self.marking(lateral, from_node, along_sign, axis, along) {
                        // Worn paint: a little of the asphalt shows through in places.
                        let wear = tex.value(x, y, 1.0 / 0.7, 1);
                        return (
                            Material::LaneMarking,
                            shade([226.0, 226.0, 218.0], -28.0 * wear * wear),
                        );
                    }
                }
                // Large-scale tone, repair patches on a 6 m cell grid, fine grain.
                let tone = tex.value(x, y, 1.0 / 5.0, 2) - 0.5;
                let patch = tex.cell(x, y, 1.0 / 6.0, 3);
                let patch_delta = if patch < 0.06 {
                    -9.0
                } else if patch > 0.97 {
                    8.0
                } else {
                    0.0
                };
                let grain = tex.cell(x, y, 4.0, 4);
                let d = 14.0 * tone + patch_delta + 5.0 * (grain - 0.5);
                (Material::Asphalt, shade([66.0, 66.0, 69.0], d))
            }
            Zone::Sidewalk { from_kerb } => {
                if from_kerb < 0.25 {
                    return (Material::Concrete, shade([192.0, 190.0, 184.0], 0.0));
                }
                // Slab joints every 1.5 m in both directions.
                let (a, b) = (u.abs(), v.abs());
                let joint = (noise::wrap_mod(a, 1.5) < 0.04) || (noise::wrap_mod(b, 1.5) < 0.04);
                let tone = tex.value(x, y, 1.0 / 3.0, 5) - 0.5;
                let d = 12.0 * tone - if joint { 22.0 } else { 0.0 };
                (Material::Concrete, shade([168.0, 166.0, 158.0], d))
            }
            Zone::Lot => {
                let tone = tex.value(x, y, 1.0 / 4.0, 6) - 0.5;
                let dry = tex.value(x, y, 1.0 / 13.0, 7);
                let grain = tex.cell(x, y, 3.0, 8);
                let g0 = 100.0 + 30.0 * tone + 6.0 * (grain - 0.5);
                let r0 = 58.0 + 40.0 * dry * dry + 5.0 * tone;
                let c = [
                    r0.clamp(0.0, 255.0) as u8,
                    g0.clamp(0.0, 255.0) as u8,
                    (40.0 + 8.0 * tone) as u8,
                ];
                (Material::Grass, c)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn line_index_matches_binary_search() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let grid = Grid::generate(&WorldConfig::default(), 700.0, &mut rng);
        let index = LineIndex::new(&grid.xs);
        for k in 0..100_000 {
            let x = -1500.0 + k as f64 * 0.0317;
            assert_eq!(
                index.offset(x).abs(),
                Grid::nearest(&grid.xs, x).abs(),
                "x = {x}"
            );
        }
    }
}
