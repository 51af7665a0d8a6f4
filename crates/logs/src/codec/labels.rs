//! Labels: 3D boxes as `foxglove.SceneUpdate` entities with their metadata.

use foxglove::messages::{
    Color, CubePrimitive, KeyValuePair, Pose as FxPose, SceneEntity, SceneEntityDeletion,
    SceneUpdate, Timestamp, scene_entity_deletion,
};
use stalefusion_geom::nalgebra::{Point3, Vector3};
use stalefusion_geom::{Box3, Class, Nanos};

use crate::types::{Label, LabelSet, names};

use super::*;

pub(super) fn class_color(c: Class) -> Color {
    let (r, g, b) = match c {
        Class::Car => (0.2, 0.5, 1.0),
        Class::Cyc => (1.0, 0.6, 0.1),
        Class::Ped => (1.0, 0.2, 0.2),
    };
    Color { r, g, b, a: 0.5 }
}

pub(super) fn kv(key: &str, value: String) -> KeyValuePair {
    KeyValuePair {
        key: key.to_string(),
        value,
    }
}

/// One entity holding a box as a cube, with `metadata` followed by the velocity (`vx`, `vy`,
/// `vz`).
pub(super) fn box_entity(
    ts: Timestamp,
    frame_id: String,
    id: String,
    b: &Box3,
    color: Color,
    mut metadata: Vec<KeyValuePair>,
) -> SceneEntity {
    metadata.extend([
        kv("vx", b.velocity.x.to_string()),
        kv("vy", b.velocity.y.to_string()),
        kv("vz", b.velocity.z.to_string()),
    ]);
    SceneEntity {
        timestamp: Some(ts),
        frame_id,
        id,
        lifetime: None,
        frame_locked: false,
        metadata,
        cubes: vec![CubePrimitive {
            pose: Some(FxPose {
                position: Some(fx_vector(&b.center.coords)),
                orientation: Some(fx_quaternion(&b.rotation)),
            }),
            size: Some(fx_vector(&b.size)),
            color: Some(color),
        }],
        ..Default::default()
    }
}

/// A scene update that deletes everything shown before `ts` and shows `entities`.
pub(super) fn replace_all(ts: Timestamp, entities: Vec<SceneEntity>) -> SceneUpdate {
    SceneUpdate {
        deletions: vec![SceneEntityDeletion {
            timestamp: Some(ts),
            r#type: scene_entity_deletion::Type::All as i32,
            id: String::new(),
        }],
        entities,
    }
}

/// The `class` metadata of an entity.
pub(super) fn entity_class(e: &SceneEntity) -> Result<Class> {
    let name = meta(e, "class")?;
    match Class::from_name(name) {
        Some(class) => Ok(class),
        None => layout(format!("entity {:?}: unknown class {name:?}", e.id)),
    }
}

/// The box of an entity written by [`box_entity`].
pub(super) fn entity_box(e: &SceneEntity) -> Result<Box3> {
    let Some(cube) = e.cubes.first() else {
        return layout(format!("entity {:?}: no cube primitive", e.id));
    };
    let pose = cube.pose.as_ref();
    let center = decode_translation(pose.and_then(|p| p.position.as_ref()))?;
    let rotation = decode_rotation(pose.and_then(|p| p.orientation.as_ref()))?;
    let size = decode_translation(cube.size.as_ref())?;
    let velocity = Vector3::new(meta_f64(e, "vx")?, meta_f64(e, "vy")?, meta_f64(e, "vz")?);
    Ok(Box3 {
        center: Point3::from(center),
        size,
        rotation,
        velocity,
    })
}

/// Encodes ground truth as a `foxglove.SceneUpdate`: a delete-all at the label time (so viewers
/// show only the current objects) and one entity per object (id = track id, frame `world`, one
/// cube, metadata `class`, `track_id`, `vx`, `vy`, `vz`). Floats are written with Rust's `{}`,
/// which prints the shortest string that parses back to the same f64.
pub fn encode_labels(labels: &LabelSet) -> Result<SceneUpdate> {
    let ts = timestamp(labels.t)?;
    let entities = labels
        .objects
        .iter()
        .map(|l| {
            box_entity(
                ts,
                names::WORLD.to_string(),
                l.track_id.to_string(),
                &l.box3,
                class_color(l.class),
                vec![
                    kv("class", l.class.name().to_string()),
                    kv("track_id", l.track_id.to_string()),
                ],
            )
        })
        .collect();
    Ok(replace_all(ts, entities))
}

pub(super) fn meta<'a>(e: &'a SceneEntity, key: &str) -> Result<&'a str> {
    e.metadata
        .iter()
        .find(|kv| kv.key == key)
        .map(|kv| kv.value.as_str())
        .ok_or_else(|| CodecError::Layout(format!("entity {:?}: metadata {key:?} missing", e.id)))
}

pub(super) fn meta_f64(e: &SceneEntity, key: &str) -> Result<f64> {
    let s = meta(e, key)?;
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => layout(format!(
            "entity {:?}: metadata {key:?} = {s:?} is not a finite number",
            e.id
        )),
    }
}

/// Decodes a `/labels` message. The label time is the entities' timestamp (else the
/// deletion's, else `publish_time` for an empty update).
pub fn decode_labels(update: &SceneUpdate, publish_time: Nanos) -> Result<LabelSet> {
    let t = update
        .entities
        .iter()
        .find_map(|e| e.timestamp.as_ref())
        .or_else(|| update.deletions.iter().find_map(|d| d.timestamp.as_ref()))
        .map_or(publish_time, nanos);
    let mut objects = Vec::with_capacity(update.entities.len());
    for e in &update.entities {
        if e.frame_id != names::WORLD {
            return layout(format!(
                "entity {:?}: frame {:?}, expected \"world\"",
                e.id, e.frame_id
            ));
        }
        let class = entity_class(e)?;
        let track = meta(e, "track_id").unwrap_or(&e.id);
        let Ok(track_id) = track.trim().parse::<u64>() else {
            return layout(format!(
                "entity {:?}: track id {track:?} is not an integer",
                e.id
            ));
        };
        objects.push(Label {
            track_id,
            class,
            box3: entity_box(e)?,
        });
    }
    Ok(LabelSet { t, objects })
}
