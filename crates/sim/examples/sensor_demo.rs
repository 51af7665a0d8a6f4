//! The sensor models on the demo street: the six camera images of the default rig (the front
//! one with the LiDAR points overlaid, coloured by depth) and a bird's-eye view (LiDAR grey by
//! height, radar detections red for objects, blue for ghosts, green for clutter, agent boxes
//! yellow), as PNG.
//!
//! ```text
//! cargo run --release -p stalefusion-sim --example sensor_demo -- [OUT_DIR]
//! ```
//!
//! `OUT_DIR` defaults to `sensor-demo`.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use stalefusion_sim::sensors::demo::{demo_time, demo_world};
use stalefusion_sim::sensors::{self, default_rig, render_image, simulate_sweep};

fn save(img: &image::RgbImage, path: String) {
    if let Err(e) = img.save(&path) {
        eprintln!("writing {path}: {e}");
        std::process::exit(1);
    }
}

fn main() {
    let dir = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "sensor-demo".to_string());
    if let Err(e) = std::fs::create_dir_all(&dir) {
        eprintln!("creating {dir}: {e}");
        std::process::exit(1);
    }
    let w = demo_world(1, 2.0);
    let (lidars, cameras, radars) = default_rig();
    let t = demo_time(2.0);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let lidar = &lidars[0];
    let sweep = simulate_sweep(&w, lidar, &lidar.mount.pose(), t, &mut rng);
    for cam in &cameras {
        let mut img = render_image(&w, cam, &cam.mount.camera_pose(), t, &mut rng).rgb;
        if cam.name == "front" {
            let model = cam.model();
            let c_from_l = cam.mount.camera_pose().inverse() * lidar.mount.pose();
            for p in &sweep.points {
                let q = c_from_l
                    * nalgebra::Point3::new(p.xyz[0] as f64, p.xyz[1] as f64, p.xyz[2] as f64);
                if let Ok((u, v)) = model.project(&q) {
                    let g = (255.0 * (1.0 - (q.z / 40.0).min(1.0))) as u8;
                    img.put_pixel(u as u32, v as u32, image::Rgb([255, g, 0]));
                }
            }
        }
        save(&img, format!("{dir}/{}.png", cam.name));
    }
    // Bird's-eye view, 0.2 m per pixel, ego at the centre (x up): LiDAR grey by height,
    // radar detections red (objects), blue (ghosts), green (clutter), agent boxes yellow.
    let (size, res) = (600u32, 0.2);
    let mut bev = image::RgbImage::new(size, size);
    let ego = w.ego_pose(t);
    let mut plot = |p: nalgebra::Point3<f64>, c: [u8; 3]| {
        let q = ego.inverse() * p;
        let (u, v) = (size as f64 / 2.0 - q.y / res, size as f64 / 2.0 - q.x / res);
        if (0.0..size as f64).contains(&u) && (0.0..size as f64).contains(&v) {
            bev.put_pixel(u as u32, v as u32, image::Rgb(c));
        }
    };
    let world_from_lidar = ego * lidar.mount.pose();
    for p in &sweep.points {
        let q = world_from_lidar
            * nalgebra::Point3::new(p.xyz[0] as f64, p.xyz[1] as f64, p.xyz[2] as f64);
        let g = (80.0 + 40.0 * q.z).clamp(60.0, 230.0) as u8;
        plot(q, [g, g, g]);
    }
    for (i, _, _) in w.agents() {
        let b = w.objects[i].label_box(t);
        for (a, c) in stalefusion_geom::Box3::EDGES {
            let (pa, pb) = (b.corners()[a], b.corners()[c]);
            for s in 0..20 {
                plot(pa + (pb - pa) * (s as f64 / 20.0), [230, 220, 0]);
            }
        }
    }
    for r in &radars {
        let (scan, origins) =
            sensors::simulate_scan_with_truth(&w, r, &r.mount.pose(), t, &mut rng);
        let world_from_radar = ego * r.mount.pose();
        for (p, o) in scan.points.iter().zip(&origins) {
            let c = match o {
                sensors::RadarOrigin::Object(_) => [255, 40, 40],
                sensors::RadarOrigin::Ghost(_) => [60, 120, 255],
                sensors::RadarOrigin::Clutter => [40, 255, 40],
            };
            let q = world_from_radar
                * nalgebra::Point3::new(p.xyz[0] as f64, p.xyz[1] as f64, p.xyz[2] as f64);
            for (du, dv) in [(0.0, 0.0), (0.2, 0.0), (0.0, 0.2), (0.2, 0.2)] {
                plot(q + nalgebra::Vector3::new(du, dv, 0.0), c);
            }
        }
    }
    save(&bev, format!("{dir}/bev.png"));
    println!("wrote the six camera images and bev.png to {dir}");
}
