//! Detections: 3D as `foxglove.SceneUpdate`, 2D as `foxglove.ImageAnnotations`.

use foxglove::messages::{
    Color, ImageAnnotations, Point2, PointsAnnotation, SceneUpdate, TextAnnotation,
    points_annotation,
};
use stalefusion_geom::{Box2, Detection, Nanos};

use crate::types::names;

use super::*;

/// Encodes one camera image's 3D detections as a `foxglove.SceneUpdate` in the camera frame
/// `cam_<camera>`: a delete-all at `t` (the image's capture time `T_C`), then one entity per
/// detection (id = its rank, one cube, metadata `class`, `score`, `vx`, `vy`, `vz`).
pub fn encode_detections_3d(
    t: Nanos,
    camera: &str,
    detections: &[Detection],
) -> Result<SceneUpdate> {
    let ts = timestamp(t)?;
    let entities = detections
        .iter()
        .enumerate()
        .map(|(i, d)| {
            let mut color = class_color(d.class);
            color.a = 0.3 + 0.5 * d.score.clamp(0.0, 1.0) as f64;
            box_entity(
                ts,
                names::camera_frame(camera),
                i.to_string(),
                &d.box3,
                color,
                vec![
                    kv("class", d.class.name().to_string()),
                    kv("score", d.score.to_string()),
                ],
            )
        })
        .collect();
    Ok(replace_all(ts, entities))
}

/// Encodes one camera image's 2D detections as `foxglove.ImageAnnotations`: a closed line
/// loop per box and a `class score` text at its top-left corner (pixels).
pub fn encode_detections_2d(t: Nanos, detections: &[Detection]) -> Result<ImageAnnotations> {
    let ts = timestamp(t)?;
    let point = |x: f64, y: f64| Point2 { x, y };
    let mut out = ImageAnnotations {
        timestamp: Some(ts),
        ..Default::default()
    };
    for d in detections {
        let Box2 { x1, y1, x2, y2 } = d.box2;
        let mut color = class_color(d.class);
        color.a = 1.0;
        out.points.push(PointsAnnotation {
            timestamp: Some(ts),
            r#type: points_annotation::Type::LineLoop as i32,
            points: vec![point(x1, y1), point(x2, y1), point(x2, y2), point(x1, y2)],
            outline_color: Some(color),
            thickness: 2.0,
            ..Default::default()
        });
        out.texts.push(TextAnnotation {
            timestamp: Some(ts),
            position: Some(point(x1, y1)),
            text: format!("{} {:.2}", d.class.name(), d.score),
            font_size: 10.0,
            text_color: Some(color),
            background_color: Some(Color {
                r: 0.0,
                g: 0.0,
                b: 0.0,
                a: 0.5,
            }),
            ..Default::default()
        });
    }
    Ok(out)
}

/// Decodes 3D detections written by [`encode_detections_3d`] (2D boxes are not part of the
/// scene update; they come back empty).
pub fn decode_detections_3d(update: &SceneUpdate) -> Result<Vec<Detection>> {
    update
        .entities
        .iter()
        .map(|e| {
            let class = entity_class(e)?;
            let score = meta_f64(e, "score")? as f32;
            Ok(Detection {
                class,
                score,
                box2: Box2::new(0.0, 0.0, 0.0, 0.0),
                box3: entity_box(e)?,
            })
        })
        .collect()
}
