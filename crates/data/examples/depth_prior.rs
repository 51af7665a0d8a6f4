//! How close a LiDAR depth start under an object's 2D box is to the object's depth (the start
//! of the 3D head's depth, `[head] depth_from_points`), against the box centre's `z`, for
//! five candidates: the nearest pillar point of the centre cell (the model's), of the centre
//! cell and its eight neighbours, the median point of the centre cell, and the median and
//! lower quartile of the cells' nearest points under a 3 x 3 pattern of the box's inner half
//! (centre, `±w/4`, `±h/4`). Signed errors: negative is in front of the centre.
//!
//! A second table reads finer grids, built from the kept pillar points' pixels (the cell
//! centre plus `du, dv`), per class and range bucket: the nearest point of the stride-4 or
//! stride-2 cell under the centre (the next coarser grid where that cell is empty), the
//! nearest point inside the box's inner half, and the stride chosen by the box's size (its
//! shorter side, the detector's `depth_fine_cells`, or its height alone). Its columns:
//! `|error|` median and p90, and the share within the class's BEV radius (Car 2 m, Cyc and
//! Ped 1 m) once the class's median signed error (the per-class offset a head learns) is
//! removed.
//!
//! `cargo build --release --workspace --example depth_prior`, then
//! `target/release/examples/depth_prior <log.mcap>... [--every N]`

use std::path::PathBuf;

use stalefusion_data::{Dataset, SampleConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut logs = Vec::new();
    let mut every = 20usize;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        if a == "--every" {
            every = args.next().ok_or("--every N")?.parse()?;
        } else {
            logs.push(PathBuf::from(a));
        }
    }
    let ds = Dataset::open(&logs, SampleConfig::default())?;
    // Per class: (signed error of the map, |error| of the map, no point near) per object.
    let mut errs: [Vec<f64>; 3] = Default::default();
    let mut none = [0usize; 3];
    let mut cell_only: [Vec<f64>; 3] = Default::default();
    let mut medians: [Vec<f64>; 3] = Default::default();
    let mut empty_cell = [0usize; 3];
    // The 3 x 3 samples of the box's inner half (centre, +-w/4, +-h/4): the median and the
    // lower quartile of the cells' nearest points, over the samples that hit a point.
    let mut box_median: [Vec<f64>; 3] = Default::default();
    let mut box_q25: [Vec<f64>; 3] = Default::default();
    let mut box_empty = [0usize; 3];
    // Per class, range bucket and fine read: the signed errors.
    let mut fine: Vec<[[Vec<f64>; FINE_READS.len()]; 3]> = vec![Default::default(); 3];
    for i in (0..ds.len()).step_by(every.max(1)) {
        let s = ds.sample_at(i, 1, 0)?;
        let p = &s.lidar_pillars;
        let (gh, gw) = (p.grid_h, p.grid_w);
        let nearest = p.nearest_per_cell(2);
        // Every real point's depth per cell, for the cell's median.
        let mut zs: Vec<Vec<f64>> = vec![Vec::new(); gh * gw];
        for (slot, &cell) in p.cells.iter().enumerate() {
            let real = (0..p.max_points).filter(|&k| p.mask[slot * p.max_points + k] == 1);
            let depths = real
                .map(|k| f64::from(p.slot(slot, k)[2]))
                .filter(|z| *z > 0.0);
            zs[cell as usize].extend(depths);
        }
        for t in s.targets.iter().filter(|t| !t.ignore) {
            let (cx, cy) = ((t.box2.x1 + t.box2.x2) / 2.0, (t.box2.y1 + t.box2.y2) / 2.0);
            let (r, c) = ((cy / 8.0) as usize, (cx / 8.0) as usize);
            let (r, c) = (r.min(gh - 1), c.min(gw - 1));
            let mut best = f64::INFINITY;
            for rr in r.saturating_sub(1)..(r + 2).min(gh) {
                for cc in c.saturating_sub(1)..(c + 2).min(gw) {
                    best = best.min(nearest[rr * gw + cc]);
                }
            }
            let k = t.class_index();
            let z = t.box3.center.z;
            let bucket = RANGES.iter().position(|&r| z < r).unwrap_or(RANGES.len());
            let (w, h) = (t.box2.width(), t.box2.height());
            for (j, d) in fine_reads(p, &nearest, [cx, cy], w, h).iter().enumerate() {
                if let Some(d) = d {
                    fine[k][bucket][j].push(d - z);
                }
            }
            let mut hits = Vec::new();
            for dy in [-0.25, 0.0, 0.25] {
                for dx in [-0.25, 0.0, 0.25] {
                    let (x, y) = (cx + dx * w, cy + dy * h);
                    let rr = ((y / 8.0).max(0.0) as usize).min(gh - 1);
                    let cc = ((x / 8.0).max(0.0) as usize).min(gw - 1);
                    let d = nearest[rr * gw + cc];
                    if d.is_finite() {
                        hits.push(d);
                    }
                }
            }
            if hits.is_empty() {
                box_empty[k] += 1;
            } else {
                hits.sort_by(f64::total_cmp);
                box_median[k].push(hits[hits.len() / 2] - z);
                box_q25[k].push(hits[hits.len() / 4] - z);
            }
            if best.is_finite() {
                errs[k].push(best - z);
            } else {
                none[k] += 1;
            }
            if nearest[r * gw + c].is_finite() {
                cell_only[k].push(nearest[r * gw + c] - z);
                let mut v = zs[r * gw + c].clone();
                v.sort_by(f64::total_cmp);
                medians[k].push(v[v.len() / 2] - z);
            } else {
                empty_cell[k] += 1;
            }
        }
    }
    let q = |v: &mut Vec<f64>, f: f64| -> f64 {
        if v.is_empty() {
            return f64::NAN;
        }
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * f) as usize]
    };
    let summary = |v: &[f64]| {
        let mut signed = v.to_vec();
        let mut abs: Vec<f64> = v.iter().map(|e| e.abs()).collect();
        format!(
            "{:+.2} {:.2} {:.2} (signed p10 {:+.1} p90 {:+.1})",
            q(&mut signed, 0.5),
            q(&mut abs, 0.5),
            q(&mut abs, 0.9),
            q(&mut signed, 0.1),
            q(&mut signed, 0.9)
        )
    };
    println!(
        "class | centre cell | box 3x3 median: bias |err| median p90 | box 3x3 lower quartile | empty"
    );
    for (k, name) in ["Car", "Cyc", "Ped"].iter().enumerate() {
        println!(
            "{name} | {} | {} | {} | {}",
            summary(&cell_only[k]),
            summary(&box_median[k]),
            summary(&box_q25[k]),
            box_empty[k]
        );
    }
    println!(
        "class objects none | 3x3: bias(median) |err| median p90 within1m | cell min: bias |err| median p90, empty | cell median: bias |err| median p90"
    );
    for (k, name) in ["Car", "Cyc", "Ped"].iter().enumerate() {
        let mut signed = errs[k].clone();
        let mut abs: Vec<f64> = errs[k].iter().map(|e| e.abs()).collect();
        let mut cabs: Vec<f64> = cell_only[k].iter().map(|e| e.abs()).collect();
        let mut csigned = cell_only[k].clone();
        let mut msigned = medians[k].clone();
        let mut mabs: Vec<f64> = medians[k].iter().map(|e| e.abs()).collect();
        let within = abs.iter().filter(|e| **e <= 1.0).count() as f64 / abs.len().max(1) as f64;
        println!(
            "{name} {} {} | {:+.2} | {:.2} {:.2} {:.0}% | {:+.2} {:.2} {:.2} {} | {:+.2} {:.2} {:.2}",
            errs[k].len() + none[k],
            none[k],
            q(&mut signed, 0.5),
            q(&mut abs, 0.5),
            q(&mut abs, 0.9),
            100.0 * within,
            q(&mut csigned, 0.5),
            q(&mut cabs, 0.5),
            q(&mut cabs, 0.9),
            empty_cell[k],
            q(&mut msigned, 0.5),
            q(&mut mabs, 0.5),
            q(&mut mabs, 0.9),
        );
    }
    println!(
        "\nfine reads: |error| median / p90 (m), share within the BEV radius after the class offset"
    );
    println!("class range | {}", FINE_READS.join(" | "));
    for (k, name) in ["Car", "Cyc", "Ped"].iter().enumerate() {
        let radius = if k == 0 { 2.0 } else { 1.0 };
        for (bucket, label) in ["0-20 m", "20-40 m", "> 40 m"].iter().enumerate() {
            let cols: Vec<String> = fine[k][bucket]
                .iter()
                .map(|v| {
                    let mut signed = v.clone();
                    let offset = q(&mut signed, 0.5);
                    let mut abs: Vec<f64> = v.iter().map(|e| e.abs()).collect();
                    let within = v.iter().filter(|e| (*e - offset).abs() <= radius).count();
                    format!(
                        "{:.2} / {:.1} {:.0}% (n {})",
                        q(&mut abs, 0.5),
                        q(&mut abs, 0.9),
                        100.0 * within as f64 / v.len().max(1) as f64,
                        v.len()
                    )
                })
                .collect();
            println!("{name} {label} | {}", cols.join(" | "));
        }
    }
    Ok(())
}

/// Upper ends of the range buckets (the box centre's `z`, m); the last bucket is open.
const RANGES: [f64; 2] = [20.0, 40.0];

const FINE_READS: [&str; 6] = [
    "stride-8 cell",
    "stride-4 cell, else 8",
    "stride-2, else 4, else 8",
    "nearest in the inner half, else the stride-8 cell",
    "by box size: the coarsest stride <= half the shorter side, else coarser",
    "by box height: the coarsest stride <= half the height, else coarser",
];

/// The depth reads of [`FINE_READS`] for a box of centre `c` and size `w x h` (px); `None`
/// where none of a read's cells holds a point.
fn fine_reads(
    p: &stalefusion_data::Pillars,
    nearest8: &[f64],
    c: [f64; 2],
    w: f64,
    h: f64,
) -> [Option<f64>; 6] {
    let (gh, gw) = (p.grid_h, p.grid_w);
    let d = p.num_features;
    let cell8 = |x: f64, y: f64| {
        let r = ((y / 8.0).max(0.0) as usize).min(gh - 1);
        let cc = ((x / 8.0).max(0.0) as usize).min(gw - 1);
        nearest8[r * gw + cc]
    };
    // Every kept point's pixel and depth.
    let mut near = [f64::INFINITY; 3];
    let in_cell = |u: f64, v: f64, s: f64| {
        (u / s).floor() == (c[0] / s).floor() && (v / s).floor() == (c[1] / s).floor()
    };
    for (pi, &cell) in p.cells.iter().enumerate() {
        let (row, col) = ((cell as usize) / gw, (cell as usize) % gw);
        for slot in 0..p.max_points {
            if p.mask[pi * p.max_points + slot] == 0 {
                continue;
            }
            let f = p.slot(pi, slot);
            let z = f64::from(f[2]);
            if z <= 0.0 {
                continue;
            }
            let u = (col as f64 + 0.5) * 8.0 + f64::from(f[d - 2]);
            let v = (row as f64 + 0.5) * 8.0 + f64::from(f[d - 1]);
            if in_cell(u, v, 4.0) {
                near[0] = near[0].min(z);
            }
            if in_cell(u, v, 2.0) {
                near[1] = near[1].min(z);
            }
            if (u - c[0]).abs() <= w / 4.0 && (v - c[1]).abs() <= h / 4.0 {
                near[2] = near[2].min(z);
            }
        }
    }
    let finite = |x: f64| x.is_finite().then_some(x);
    let s8 = cell8(c[0], c[1]);
    let s4 = finite(near[0]).or(finite(s8));
    let s2 = finite(near[1]).or(s4);
    let by_side = |side: f64| {
        if side >= 16.0 {
            finite(s8)
        } else if side >= 8.0 {
            s4
        } else {
            s2
        }
    };
    [
        finite(s8),
        s4,
        s2,
        finite(near[2]).or(finite(s8)),
        by_side(w.min(h)),
        by_side(h),
    ]
}
