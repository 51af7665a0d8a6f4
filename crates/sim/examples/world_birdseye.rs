//! Draws a bird's-eye view of a generated world: the ground, every object's parts from above
//! at the start and (agents, lighter) at 21 s, the agents' trajectories (magenta) and the
//! ego's (cyan).
//!
//! ```text
//! cargo run --release -p stalefusion-sim --example world_birdseye -- [OUT.png]
//! ```
//!
//! Environment: `SEED` (default 7), `SCALE` metres per pixel (0.25), `CX`, `CY` the centre
//! (the ego's start); the image is 1200 x 1200 pixels, written to `OUT.png` (default
//! `world.png`).

use nalgebra::Point3;
use stalefusion_geom::Nanos;
use stalefusion_sim::scene::{Motion, Shape};
use stalefusion_sim::world::{WorldConfig, generate};

fn main() {
    let seed: u64 = std::env::var("SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(7);
    let out = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "world.png".into());
    let scale: f64 = std::env::var("SCALE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0.25);
    let w = generate(&WorldConfig::default(), seed, 0, 22.0).expect("the default config is valid");
    let s0 = w.ego.states[0];
    let env = |k: &str, d: f64| {
        std::env::var(k)
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(d)
    };
    let (cx, cy) = (env("CX", s0.x), env("CY", s0.y));
    let n = 1200u32;
    let half = n as f64 * scale / 2.0;
    let mut img = image::RgbImage::new(n, n);
    for py in 0..n {
        for px in 0..n {
            let x = cx - half + (px as f64 + 0.5) * scale;
            let y = cy + half - (py as f64 + 0.5) * scale;
            img.put_pixel(px, py, image::Rgb(w.ground.surface(x, y).1));
        }
    }
    let to_px = |x: f64, y: f64| {
        (
            ((x - cx + half) / scale) as i64,
            ((cy + half - y) / scale) as i64,
        )
    };
    let put = |img: &mut image::RgbImage, x: f64, y: f64, c: [u8; 3]| {
        let (px, py) = to_px(x, y);
        if px >= 0 && py >= 0 && px < n as i64 && py < n as i64 {
            img.put_pixel(px as u32, py as u32, image::Rgb(c));
        }
    };
    let ts: Vec<Nanos> = vec![0, 21_000_000_000];
    for o in &w.objects {
        let times: &[Nanos] = if matches!(o.motion, Motion::Moving(_)) {
            &ts
        } else {
            &ts[..1]
        };
        for &t in times {
            let pose = o.pose_at(t);
            for p in &o.parts {
                let (hx, hy) = match p.shape {
                    Shape::Cuboid { size } => (size.x / 2.0, size.y / 2.0),
                    Shape::Cylinder { radius, .. } | Shape::Sphere { radius } => (radius, radius),
                };
                let round = !matches!(p.shape, Shape::Cuboid { .. });
                let mut c = p.color;
                if t > 0 {
                    c = c.map(|v| v / 2 + 64);
                }
                let step = scale * 0.5;
                let mut u = -hx;
                while u <= hx {
                    let mut v = -hy;
                    while v <= hy {
                        if !round || u * u + v * v <= hx * hx {
                            let q = pose * (p.offset * Point3::new(u, v, 0.0));
                            put(&mut img, q.x, q.y, c);
                        }
                        v += step;
                    }
                    u += step;
                }
            }
        }
        if let Motion::Moving(traj) = &o.motion {
            for s in traj.states.iter().step_by(10) {
                put(&mut img, s.x, s.y, [255, 0, 255]);
            }
        }
    }
    for s in w.ego.states.iter().step_by(5) {
        put(&mut img, s.x, s.y, [0, 255, 255]);
    }
    if let Err(e) = img.save(&out) {
        eprintln!("writing {out}: {e}");
        std::process::exit(1);
    }
    println!("wrote {out}");
}
