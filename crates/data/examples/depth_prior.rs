//! How close the LiDAR depth map's value under an object's 2D box centre is to the object's
//! depth (the start of the 3D head's depth, `[head] depth_from_points`): the nearest pillar
//! point among the centre cell and its eight neighbours, against the box centre's `z`.
//!
//! `cargo run --release -p stalefusion-data --example depth_prior -- <log.mcap>... [--every N]`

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
    for i in (0..ds.len()).step_by(every.max(1)) {
        let s = ds.sample_at(i, 1, 0)?;
        let p = &s.lidar_pillars;
        let (gh, gw) = (p.grid_h, p.grid_w);
        let mut nearest = vec![f64::INFINITY; gh * gw];
        let mut zs: Vec<Vec<f64>> = vec![Vec::new(); gh * gw];
        for (slot, &cell) in p.cells.iter().enumerate() {
            for k in 0..p.max_points {
                let j = slot * p.max_points + k;
                let z = f64::from(p.features[j * p.num_features + 2]);
                if p.mask[j] == 1 && z > 0.0 {
                    let c = &mut nearest[cell as usize];
                    *c = c.min(z);
                    zs[cell as usize].push(z);
                }
            }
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
    Ok(())
}
