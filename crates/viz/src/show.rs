//! The paper's Figure 1: a camera image with the LiDAR points projected into it (coloured by
//! `-log(range)`) and the ground-truth boxes drawn. Points and boxes are always placed at the
//! synchronized camera time of the chosen sweep; the image may be a stale frame, so staleness
//! shows as misalignment.

use crate::draw::{class_color, draw_box2, draw_box3, draw_point, turbo};
use image::RgbImage;
use stalefusion_data::{CameraAtTc, project_sweep, targets_at};
use stalefusion_geom::{Nanos, to_nanos};
use stalefusion_logs::LogReader;
use stalefusion_logs::types::names;

/// What to show.
#[derive(Debug, Clone)]
pub struct ShowOptions {
    /// Seconds from the first ego pose of the log.
    pub time_s: f64,
    /// Camera name.
    pub camera: String,
    /// Camera staleness `t^s_C`, seconds: the image shown is the frame captured this long
    /// before the synchronized one (0 = synchronized).
    pub camera_staleness_s: f64,
    /// Draw ground-truth boxes.
    pub boxes: bool,
}

/// Errors of `show`.
#[derive(Debug, thiserror::Error)]
pub enum ShowError {
    /// The log lacks what is needed.
    #[error("{0}")]
    Missing(String),
    /// Reading the log failed.
    #[error(transparent)]
    Log(#[from] stalefusion_logs::LogError),
    /// The JPEG could not be decoded.
    #[error("camera frame at T_C = {t_c} ns does not decode: {source}")]
    Image {
        /// Frame time.
        t_c: Nanos,
        /// Why.
        source: image::ImageError,
    },
}

/// What was drawn.
#[derive(Debug, Clone)]
pub struct ShowReport {
    /// The LiDAR sweep time `T_L`, ns.
    pub t_l: Nanos,
    /// The synchronized camera time, ns.
    pub t_c_sync: Nanos,
    /// The time of the frame shown, ns.
    pub t_c_shown: Nanos,
    /// Points projected into the image.
    pub points: usize,
    /// Boxes drawn.
    pub boxes: usize,
}

/// Renders the picture.
pub fn render(reader: &LogReader, opts: &ShowOptions) -> Result<(RgbImage, ShowReport), ShowError> {
    let lidars = reader.lidars();
    let lidar = lidars.first().ok_or_else(|| {
        ShowError::Missing(format!(
            "{}: the log has no LiDAR topic",
            reader.path().display()
        ))
    })?;
    let cam = &opts.camera;
    let info = reader.camera_info(cam)?.ok_or_else(|| {
        ShowError::Missing(format!(
            "{}: no calibration for camera {cam:?} (cameras in the log: {})",
            reader.path().display(),
            reader.cameras().join(", ")
        ))
    })?;
    let cam_frame = names::camera_frame(cam);
    let ego_from_camera = reader
        .extrinsic(&cam_frame)
        .ok_or_else(|| ShowError::Missing(format!("no extrinsic for {cam_frame} on /tf")))?;
    let ego_track = reader.ego_track();
    let (start, _) = ego_track
        .span()
        .ok_or_else(|| ShowError::Missing("the log has no ego poses on /tf".into()))?;
    let t = start + to_nanos(opts.time_s);

    let sweep_entry = reader
        .closest(&names::lidar_topic(lidar), t)
        .ok_or_else(|| ShowError::Missing(format!("no sweeps of LiDAR {lidar}")))?;
    let t_l = sweep_entry.publish_time;
    let frames = reader.camera_frames(cam);
    // The synchronized frame of this sweep is the newest one captured no later than T_L.
    let sync_idx = frames.partition_point(|e| e.publish_time <= t_l);
    let sync = frames
        .get(
            sync_idx
                .checked_sub(1)
                .ok_or_else(|| ShowError::Missing(format!("no frame of {cam} before T_L")))?,
        )
        .copied()
        .ok_or_else(|| ShowError::Missing(format!("no frames of camera {cam}")))?;
    let t_c_sync = sync.publish_time;
    let target =
        (t_c_sync as i128 - (opts.camera_staleness_s * 1e9).round() as i128).max(0) as Nanos;
    let shown = reader
        .closest(&names::camera_image_topic(cam), target)
        .ok_or_else(|| ShowError::Missing(format!("no frames of camera {cam}")))?;
    let frame = reader.camera_frame(&shown)?;
    let mut img = image::load_from_memory_with_format(&frame.jpeg, image::ImageFormat::Jpeg)
        .map_err(|source| ShowError::Image {
            t_c: frame.t_c,
            source,
        })?
        .to_rgb8();

    // Motion compensation and projection are the data pipeline's (paper eq. 2).
    let cam_at = CameraAtTc::new(ego_track, &ego_from_camera, info.model, t_c_sync)
        .ok_or_else(|| ShowError::Missing("no ego pose at the synchronized camera time".into()))?;
    let mut npoints = 0;
    for name in &lidars {
        let Some(e) = reader.closest(&names::lidar_topic(name), t_l) else {
            continue;
        };
        let Some(ego_from_lidar) = reader.extrinsic(&names::lidar_frame(name)) else {
            continue;
        };
        let sweep = reader.lidar_sweep(&e)?;
        let (pts, _) = project_sweep(&sweep, &ego_from_lidar, ego_track, &cam_at, false);
        // Feature column 4 is the range from the camera.
        let nf = pts.num_features();
        for (i, uv) in pts.uv.iter().enumerate() {
            let range = pts.features[i * nf + 4] as f64;
            // Colour by -log(range), scaled over 2..80 m.
            let x =
                ((80f64.ln() - range.max(1e-3).ln()) / (80f64.ln() - 2f64.ln())).clamp(0.0, 1.0);
            draw_point(&mut img, uv[0] as f64, uv[1] as f64, 1.0, turbo(1.0 - x));
        }
        npoints += pts.len();
    }
    let mut nboxes = 0;
    if opts.boxes
        && let Some(labels) = reader.labels_closest(t_l)?
    {
        let rule = stalefusion_data::IgnoreRule::default();
        for t in targets_at(&labels, &cam_at, &rule, Default::default()) {
            draw_box3(&mut img, &info.model, &t.box3, class_color(t.class.index()));
            nboxes += 1;
        }
    }
    Ok((
        img,
        ShowReport {
            t_l,
            t_c_sync,
            t_c_shown: frame.t_c,
            points: npoints,
            boxes: nboxes,
        },
    ))
}

/// Draws an assembled sample (from `stalefusion-data`) on its camera image: LiDAR points
/// coloured by `dt = T_C - T_i` over [-0.2, 0.2] s (blue = captured after the image, red =
/// before), radar points as larger dots with a white rim, targets as 3D boxes (class colours;
/// ignore-flagged ones grey).
pub fn render_sample(
    sample: &stalefusion_data::Sample,
    jpeg: &[u8],
) -> Result<RgbImage, ShowError> {
    let mut img = image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)
        .map_err(|source| ShowError::Image {
            t_c: sample.meta.t_c,
            source,
        })?
        .to_rgb8();
    let colour = |dt: f32| turbo(((0.2 - dt as f64) / 0.4).clamp(0.0, 1.0));
    for (uv, &dt) in sample.lidar.uv.iter().zip(&sample.lidar.dt) {
        draw_point(&mut img, uv[0] as f64, uv[1] as f64, 1.0, colour(dt));
    }
    for (uv, &dt) in sample.radar.uv.iter().zip(&sample.radar.dt) {
        draw_point(&mut img, uv[0] as f64, uv[1] as f64, 3.0, [255, 255, 255]);
        draw_point(&mut img, uv[0] as f64, uv[1] as f64, 2.0, colour(dt));
    }
    for t in &sample.targets {
        let c = if t.ignore {
            [150, 150, 150]
        } else {
            class_color(t.class.index())
        };
        draw_box3(&mut img, &sample.camera, &t.box3, c);
    }
    Ok(img)
}

/// Draws detections on an assembled sample's camera image: the 2D boxes in class colours and
/// the 3D boxes projected with the sample's camera model in a lighter shade.
pub fn render_detections(
    sample: &stalefusion_data::Sample,
    jpeg: &[u8],
    detections: &[stalefusion_geom::Detection],
) -> Result<RgbImage, ShowError> {
    let mut img = image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)
        .map_err(|source| ShowError::Image {
            t_c: sample.meta.t_c,
            source,
        })?
        .to_rgb8();
    for d in detections {
        let c = class_color(d.class.index());
        let light = c.map(|v| ((v as u16 + 255) / 2) as u8);
        draw_box3(&mut img, &sample.camera, &d.box3, light);
        draw_box2(&mut img, &d.box2, c);
    }
    Ok(img)
}
