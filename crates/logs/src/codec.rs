//! Conversions between the plain message types of [`crate::types`] and the Foxglove protobuf
//! messages stored in a log. The writer and reader use these; they are public so that other
//! writers (e.g. inference outputs) build the same messages.
//!
//! Decoding is strict about the layout (`docs/log-format.md`): missing fields, wrong field types
//! and non-finite poses or label values are errors. Point values (including NaN) pass through.

use bytes::Bytes;
use foxglove::messages::{
    CameraCalibration, Color, CompressedImage, CubePrimitive, FrameTransform, ImageAnnotations,
    KeyValuePair, PackedElementField, Point2, PointCloud, PointsAnnotation, Pose as FxPose,
    Quaternion as FxQuaternion, SceneEntity, SceneEntityDeletion, SceneUpdate, TextAnnotation,
    Timestamp, Vector3 as FxVector3, packed_element_field::NumericType, points_annotation,
    scene_entity_deletion,
};
use stalefusion_geom::nalgebra::{Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use stalefusion_geom::{Box2, Box3, CameraModel, Class, Detection, Nanos, Pose};

use crate::types::{
    CameraFrame, CameraInfo, Label, LabelSet, LidarPoint, LidarSweep, RadarPoint, RadarScan,
    Transform, names,
};

/// Why a message could not be encoded or decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    /// A time does not fit Foxglove's `Timestamp` (u32 seconds).
    #[error("time {0} ns does not fit a Foxglove timestamp (seconds must fit in u32)")]
    TimeRange(Nanos),
    /// A sensor name that cannot be part of a topic.
    #[error("invalid sensor name {0:?} (use ASCII letters, digits, '_' or '-')")]
    Name(String),
    /// The payload is not a valid protobuf message of the expected schema.
    #[error("protobuf decode failed: {0}")]
    Protobuf(String),
    /// The message decodes but does not follow the layout.
    #[error("{0}")]
    Layout(String),
}

type Result<T> = std::result::Result<T, CodecError>;

fn layout<T>(msg: impl Into<String>) -> Result<T> {
    Err(CodecError::Layout(msg.into()))
}

/// Schema names (`foxglove.X`) the layout uses, as stored in the MCAP schema records.
pub mod schema {
    /// `/lidar_*` and `/radar_*`.
    pub const POINT_CLOUD: &str = "foxglove.PointCloud";
    /// `/cam_*/image`.
    pub const COMPRESSED_IMAGE: &str = "foxglove.CompressedImage";
    /// `/cam_*/camera_info`.
    pub const CAMERA_CALIBRATION: &str = "foxglove.CameraCalibration";
    /// `/tf`.
    pub const FRAME_TRANSFORM: &str = "foxglove.FrameTransform";
    /// `/labels`.
    pub const SCENE_UPDATE: &str = "foxglove.SceneUpdate";
}

/// A log time as a Foxglove timestamp.
pub fn timestamp(t: Nanos) -> Result<Timestamp> {
    let sec = t / 1_000_000_000;
    let sec = u32::try_from(sec).map_err(|_| CodecError::TimeRange(t))?;
    Timestamp::new_checked(sec, (t % 1_000_000_000) as u32).ok_or(CodecError::TimeRange(t))
}

/// A Foxglove timestamp as nanoseconds (un-normalized nanoseconds are carried over).
pub fn nanos(ts: &Timestamp) -> Nanos {
    ts.total_nanos()
}

fn required_time(ts: &Option<Timestamp>) -> Result<Nanos> {
    match ts {
        Some(ts) => Ok(nanos(ts)),
        None => layout("missing timestamp"),
    }
}

/// Checks a sensor name can be embedded in topics and frame ids.
pub fn check_name(name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(CodecError::Name(name.to_string()))
    }
}

// ---------------------------------------------------------------------------------------------
// Point clouds

/// A packed point field: name, byte offset, type.
type FieldSpec = (&'static str, u32, NumericType);

/// LiDAR point layout: x, y, z, intensity, t (f32), ring (u16); 22-byte stride.
pub const LIDAR_FIELDS: [FieldSpec; 6] = [
    ("x", 0, NumericType::Float32),
    ("y", 4, NumericType::Float32),
    ("z", 8, NumericType::Float32),
    ("intensity", 12, NumericType::Float32),
    ("t", 16, NumericType::Float32),
    ("ring", 20, NumericType::Uint16),
];
/// Bytes per LiDAR point.
pub const LIDAR_STRIDE: u32 = 22;

/// Radar point layout: x, y, z, rcs, snr, doppler, doppler_interval, t (all f32); 32-byte stride.
pub const RADAR_FIELDS: [FieldSpec; 8] = [
    ("x", 0, NumericType::Float32),
    ("y", 4, NumericType::Float32),
    ("z", 8, NumericType::Float32),
    ("rcs", 12, NumericType::Float32),
    ("snr", 16, NumericType::Float32),
    ("doppler", 20, NumericType::Float32),
    ("doppler_interval", 24, NumericType::Float32),
    ("t", 28, NumericType::Float32),
];
/// Bytes per radar point.
pub const RADAR_STRIDE: u32 = 32;

fn fields(spec: &[FieldSpec]) -> Vec<PackedElementField> {
    spec.iter()
        .map(|&(name, offset, ty)| PackedElementField {
            name: name.to_string(),
            offset,
            r#type: ty as i32,
        })
        .collect()
}

fn identity_pose() -> FxPose {
    FxPose {
        position: Some(FxVector3 {
            x: 0.0,
            y: 0.0,
            z: 0.0,
        }),
        orientation: Some(FxQuaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    }
}

/// Encodes a LiDAR sweep as a `foxglove.PointCloud` (frame `lidar_<name>`, timestamp `T_L`).
pub fn encode_lidar(sweep: &LidarSweep) -> Result<PointCloud> {
    check_name(&sweep.name)?;
    let mut data = Vec::with_capacity(sweep.points.len() * LIDAR_STRIDE as usize);
    for p in &sweep.points {
        for v in [p.xyz[0], p.xyz[1], p.xyz[2], p.intensity, p.t] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend_from_slice(&p.ring.to_le_bytes());
    }
    Ok(PointCloud {
        timestamp: Some(timestamp(sweep.t_l)?),
        frame_id: names::lidar_frame(&sweep.name),
        pose: Some(identity_pose()),
        point_stride: LIDAR_STRIDE,
        fields: fields(&LIDAR_FIELDS),
        data: Bytes::from(data),
    })
}

/// Encodes a radar scan as a `foxglove.PointCloud` (frame `radar_<name>`, timestamp `T_R`).
pub fn encode_radar(scan: &RadarScan) -> Result<PointCloud> {
    check_name(&scan.name)?;
    let mut data = Vec::with_capacity(scan.points.len() * RADAR_STRIDE as usize);
    for p in &scan.points {
        for v in [
            p.xyz[0],
            p.xyz[1],
            p.xyz[2],
            p.rcs,
            p.snr,
            p.doppler,
            p.doppler_interval,
            p.t,
        ] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    Ok(PointCloud {
        timestamp: Some(timestamp(scan.t_r)?),
        frame_id: names::radar_frame(&scan.name),
        pose: Some(identity_pose()),
        point_stride: RADAR_STRIDE,
        fields: fields(&RADAR_FIELDS),
        data: Bytes::from(data),
    })
}

/// Reads one named field of each packed point, whatever its numeric type.
#[derive(Debug, Clone, Copy)]
struct FieldReader {
    offset: usize,
    ty: NumericType,
}

impl FieldReader {
    fn find(cloud: &PointCloud, name: &str, required: bool) -> Result<Option<Self>> {
        let Some(f) = cloud.fields.iter().find(|f| f.name == name) else {
            return if required {
                layout(format!("point field {name:?} missing"))
            } else {
                Ok(None)
            };
        };
        let ty = NumericType::try_from(f.r#type)
            .ok()
            .filter(|t| *t != NumericType::Unknown);
        let Some(ty) = ty else {
            return layout(format!(
                "point field {name:?} has unknown type {}",
                f.r#type
            ));
        };
        let end = f.offset as u64 + type_size(ty) as u64;
        if end > cloud.point_stride as u64 {
            return layout(format!(
                "point field {name:?} (offset {}, {} bytes) overruns the point stride {}",
                f.offset,
                type_size(ty),
                cloud.point_stride
            ));
        }
        Ok(Some(Self {
            offset: f.offset as usize,
            ty,
        }))
    }

    /// The value as f32; FLOAT32 fields are copied bit for bit (NaN payloads included).
    fn f32(&self, point: &[u8]) -> f32 {
        match self.ty {
            NumericType::Float32 => f32::from_le_bytes(self.bytes(point)),
            _ => self.f64(point) as f32,
        }
    }

    fn f64(&self, point: &[u8]) -> f64 {
        let o = self.offset;
        match self.ty {
            NumericType::Uint8 => point[o] as f64,
            NumericType::Int8 => point[o] as i8 as f64,
            NumericType::Uint16 => u16::from_le_bytes(self.bytes(point)) as f64,
            NumericType::Int16 => i16::from_le_bytes(self.bytes(point)) as f64,
            NumericType::Uint32 => u32::from_le_bytes(self.bytes(point)) as f64,
            NumericType::Int32 => i32::from_le_bytes(self.bytes(point)) as f64,
            NumericType::Float32 => f32::from_le_bytes(self.bytes(point)) as f64,
            NumericType::Float64 => f64::from_le_bytes(self.bytes(point)),
            NumericType::Unknown => f64::NAN,
        }
    }

    fn u16(&self, point: &[u8]) -> u16 {
        match self.ty {
            NumericType::Uint16 => u16::from_le_bytes(self.bytes(point)),
            // `as` saturates (and maps NaN to 0), which is what a ring index wants.
            _ => self.f64(point) as u16,
        }
    }

    fn bytes<const N: usize>(&self, point: &[u8]) -> [u8; N] {
        let mut b = [0u8; N];
        b.copy_from_slice(&point[self.offset..self.offset + N]);
        b
    }
}

fn type_size(ty: NumericType) -> usize {
    match ty {
        NumericType::Uint8 | NumericType::Int8 => 1,
        NumericType::Uint16 | NumericType::Int16 => 2,
        NumericType::Uint32 | NumericType::Int32 | NumericType::Float32 => 4,
        NumericType::Float64 => 8,
        NumericType::Unknown => 0,
    }
}

/// The points of a cloud as `stride`-byte slices, after checking the data length, plus the
/// cloud's pose if it is not the identity (points are then moved into `frame_id`).
fn points_of(cloud: &PointCloud) -> Result<(std::slice::ChunksExact<'_, u8>, Option<Pose>)> {
    let stride = cloud.point_stride as usize;
    if stride == 0 {
        return layout("point_stride is 0");
    }
    if !cloud.data.len().is_multiple_of(stride) {
        return layout(format!(
            "point data length {} is not a multiple of point_stride {stride}",
            cloud.data.len()
        ));
    }
    let pose = match &cloud.pose {
        None => None,
        Some(p) => {
            let pose = decode_pose(p.position.as_ref(), p.orientation.as_ref())?;
            (pose != Pose::identity()).then_some(pose)
        }
    };
    Ok((cloud.data.chunks_exact(stride), pose))
}

fn moved(pose: &Option<Pose>, xyz: [f32; 3]) -> [f32; 3] {
    match pose {
        None => xyz,
        Some(pose) => {
            let p = pose * Point3::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64);
            [p.x as f32, p.y as f32, p.z as f32]
        }
    }
}

/// Decodes a `/lidar_<name>` point cloud. Fields are found by name (any numeric type is
/// accepted; `ring` is optional and 0 when absent).
pub fn decode_lidar(name: &str, cloud: &PointCloud) -> Result<LidarSweep> {
    let t_l = required_time(&cloud.timestamp)?;
    let f = |n| FieldReader::find(cloud, n, true);
    let (x, y, z, intensity, t) = (f("x")?, f("y")?, f("z")?, f("intensity")?, f("t")?);
    let (Some(x), Some(y), Some(z), Some(intensity), Some(t)) = (x, y, z, intensity, t) else {
        return layout("point fields missing");
    };
    let ring = FieldReader::find(cloud, "ring", false)?;
    let (chunks, pose) = points_of(cloud)?;
    let points = chunks
        .map(|b| LidarPoint {
            xyz: moved(&pose, [x.f32(b), y.f32(b), z.f32(b)]),
            intensity: intensity.f32(b),
            t: t.f32(b),
            ring: ring.map_or(0, |r| r.u16(b)),
        })
        .collect();
    Ok(LidarSweep {
        name: name.to_string(),
        t_l,
        points,
    })
}

/// Decodes a `/radar_<name>` point cloud (fields by name, any numeric type).
pub fn decode_radar(name: &str, cloud: &PointCloud) -> Result<RadarScan> {
    let t_r = required_time(&cloud.timestamp)?;
    let mut r = [None; 8];
    for (slot, (field, _, _)) in r.iter_mut().zip(RADAR_FIELDS.iter()) {
        *slot = FieldReader::find(cloud, field, true)?;
    }
    let [
        Some(x),
        Some(y),
        Some(z),
        Some(rcs),
        Some(snr),
        Some(dop),
        Some(di),
        Some(t),
    ] = r
    else {
        return layout("point fields missing");
    };
    let (chunks, pose) = points_of(cloud)?;
    let points = chunks
        .map(|b| RadarPoint {
            xyz: moved(&pose, [x.f32(b), y.f32(b), z.f32(b)]),
            rcs: rcs.f32(b),
            snr: snr.f32(b),
            doppler: dop.f32(b),
            doppler_interval: di.f32(b),
            t: t.f32(b),
        })
        .collect();
    Ok(RadarScan {
        name: name.to_string(),
        t_r,
        points,
    })
}

// ---------------------------------------------------------------------------------------------
// Cameras

/// Encodes a camera frame as a `foxglove.CompressedImage` (format `jpeg`, frame `cam_<name>`).
pub fn encode_camera_frame(frame: &CameraFrame) -> Result<CompressedImage> {
    check_name(&frame.name)?;
    Ok(CompressedImage {
        timestamp: Some(timestamp(frame.t_c)?),
        frame_id: names::camera_frame(&frame.name),
        data: Bytes::from(frame.jpeg.clone()),
        format: "jpeg".to_string(),
    })
}

/// Decodes a `/cam_<name>/image` message; the format must be JPEG.
pub fn decode_camera_frame(name: &str, img: &CompressedImage) -> Result<CameraFrame> {
    let t_c = required_time(&img.timestamp)?;
    if !(img.format.eq_ignore_ascii_case("jpeg") || img.format.eq_ignore_ascii_case("jpg")) {
        return layout(format!("image format {:?}, expected \"jpeg\"", img.format));
    }
    Ok(CameraFrame {
        name: name.to_string(),
        t_c,
        jpeg: img.data.to_vec(),
    })
}

/// Encodes a camera's intrinsics as a `foxglove.CameraCalibration` (`plumb_bob`, zero
/// distortion, R = identity, P = [K | 0]). Rolling-shutter timing is not part of the schema; the
/// writer stores it in the `stalefusion.camera.<name>` metadata record.
pub fn encode_camera_info(info: &CameraInfo) -> Result<CameraCalibration> {
    check_name(&info.name)?;
    let m = &info.model;
    Ok(CameraCalibration {
        timestamp: Some(timestamp(info.t)?),
        frame_id: names::camera_frame(&info.name),
        width: m.width,
        height: m.height,
        distortion_model: "plumb_bob".to_string(),
        d: vec![0.0; 5],
        k: m.k().to_vec(),
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![
            m.fx, 0.0, m.cx, 0.0, //
            0.0, m.fy, m.cy, 0.0, //
            0.0, 0.0, 1.0, 0.0,
        ],
    })
}

/// Decodes a `/cam_<name>/camera_info` message; the timing comes from metadata.
pub fn decode_camera_info(
    name: &str,
    cal: &CameraCalibration,
    row_time_s: f64,
    exposure_s: f64,
) -> Result<CameraInfo> {
    let t = required_time(&cal.timestamp)?;
    if cal.k.len() != 9 {
        return layout(format!("K has {} values, expected 9", cal.k.len()));
    }
    if cal.d.iter().any(|&d| d != 0.0) {
        // The simulator renders ideal pinhole images; real data must be undistorted first.
        return layout("non-zero distortion (undistort images before converting)");
    }
    let (fx, cx, fy, cy) = (cal.k[0], cal.k[2], cal.k[4], cal.k[5]);
    if ![fx, cx, fy, cy].iter().all(|v| v.is_finite()) || fx <= 0.0 || fy <= 0.0 {
        return layout(format!(
            "invalid intrinsics fx={fx} fy={fy} cx={cx} cy={cy}"
        ));
    }
    if cal.width == 0 || cal.height == 0 {
        return layout(format!("image size {}x{}", cal.width, cal.height));
    }
    Ok(CameraInfo {
        name: name.to_string(),
        t,
        model: CameraModel {
            width: cal.width,
            height: cal.height,
            fx,
            fy,
            cx,
            cy,
            row_time_s,
            exposure_s,
        },
    })
}

// ---------------------------------------------------------------------------------------------
// Transforms

fn fx_vector(v: &Vector3<f64>) -> FxVector3 {
    FxVector3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn fx_quaternion(q: &UnitQuaternion<f64>) -> FxQuaternion {
    FxQuaternion {
        x: q.i,
        y: q.j,
        z: q.k,
        w: q.w,
    }
}

/// A unit quaternion from stored components; values already of unit norm (to 1e-9) are taken
/// as they are so that a write/read round trip is bit-exact.
fn decode_rotation(q: Option<&FxQuaternion>) -> Result<UnitQuaternion<f64>> {
    let Some(q) = q else {
        return Ok(UnitQuaternion::identity());
    };
    let quat = Quaternion::new(q.w, q.x, q.y, q.z);
    let norm = quat.norm();
    if !norm.is_finite() || norm < 1e-9 {
        return layout(format!(
            "invalid rotation quaternion (x={}, y={}, z={}, w={})",
            q.x, q.y, q.z, q.w
        ));
    }
    if (norm - 1.0).abs() < 1e-9 {
        Ok(UnitQuaternion::new_unchecked(quat))
    } else {
        Ok(UnitQuaternion::new_normalize(quat))
    }
}

fn decode_translation(v: Option<&FxVector3>) -> Result<Vector3<f64>> {
    let v = v.map_or(Vector3::zeros(), |v| Vector3::new(v.x, v.y, v.z));
    if v.iter().all(|c| c.is_finite()) {
        Ok(v)
    } else {
        layout(format!("non-finite translation {:?}", v.as_slice()))
    }
}

fn decode_pose(t: Option<&FxVector3>, q: Option<&FxQuaternion>) -> Result<Pose> {
    Ok(Pose::from_parts(
        Translation3::from(decode_translation(t)?),
        decode_rotation(q)?,
    ))
}

/// Encodes a transform as a `foxglove.FrameTransform` (translation/rotation = pose of the child
/// in the parent frame).
pub fn encode_transform(tf: &Transform) -> Result<FrameTransform> {
    Ok(FrameTransform {
        timestamp: Some(timestamp(tf.t)?),
        parent_frame_id: tf.parent.clone(),
        child_frame_id: tf.child.clone(),
        translation: Some(fx_vector(&tf.pose.translation.vector)),
        rotation: Some(fx_quaternion(&tf.pose.rotation)),
    })
}

/// Decodes a `/tf` message.
pub fn decode_transform(ft: &FrameTransform) -> Result<Transform> {
    let t = required_time(&ft.timestamp)?;
    if ft.parent_frame_id.is_empty() || ft.child_frame_id.is_empty() {
        return layout("empty parent or child frame id");
    }
    Ok(Transform {
        t,
        parent: ft.parent_frame_id.clone(),
        child: ft.child_frame_id.clone(),
        pose: decode_pose(ft.translation.as_ref(), ft.rotation.as_ref())?,
    })
}

// ---------------------------------------------------------------------------------------------
// Labels

fn class_color(c: Class) -> Color {
    let (r, g, b) = match c {
        Class::Car => (0.2, 0.5, 1.0),
        Class::Cyc => (1.0, 0.6, 0.1),
        Class::Ped => (1.0, 0.2, 0.2),
    };
    Color { r, g, b, a: 0.5 }
}

fn kv(key: &str, value: String) -> KeyValuePair {
    KeyValuePair {
        key: key.to_string(),
        value,
    }
}

/// One entity holding a box as a cube, with `metadata` followed by the velocity (`vx`, `vy`,
/// `vz`).
fn box_entity(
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
fn replace_all(ts: Timestamp, entities: Vec<SceneEntity>) -> SceneUpdate {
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
fn entity_class(e: &SceneEntity) -> Result<Class> {
    let name = meta(e, "class")?;
    match Class::from_name(name) {
        Some(class) => Ok(class),
        None => layout(format!("entity {:?}: unknown class {name:?}", e.id)),
    }
}

/// The box of an entity written by [`box_entity`].
fn entity_box(e: &SceneEntity) -> Result<Box3> {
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

fn meta<'a>(e: &'a SceneEntity, key: &str) -> Result<&'a str> {
    e.metadata
        .iter()
        .find(|kv| kv.key == key)
        .map(|kv| kv.value.as_str())
        .ok_or_else(|| CodecError::Layout(format!("entity {:?}: metadata {key:?} missing", e.id)))
}

fn meta_f64(e: &SceneEntity, key: &str) -> Result<f64> {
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

// ---------------------------------------------------------------------------------------------
// Detections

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

#[cfg(test)]
mod tests {
    use super::*;
    use stalefusion_geom::planar_pose;

    #[test]
    fn detections_round_trip_through_a_scene_update_and_annotate_the_image() {
        let d = Detection {
            class: Class::Cyc,
            score: 0.75,
            box2: Box2::new(10.0, 20.0, 50.0, 80.0),
            box3: Box3::in_camera(
                Point3::new(1.0, 1.2, 14.0),
                Vector3::new(1.8, 0.6, 1.7),
                0.4,
                Vector3::new(0.5, 0.0, 3.0),
            ),
        };
        let update = encode_detections_3d(5_000_000_000, "front", &[d]).unwrap();
        assert_eq!(update.entities[0].frame_id, "cam_front");
        let back = decode_detections_3d(&update).unwrap();
        assert_eq!(back.len(), 1);
        assert_eq!((back[0].class, back[0].score), (Class::Cyc, 0.75));
        assert!((back[0].box3.center - d.box3.center).norm() < 1e-12);
        assert!((back[0].box3.rotation_y() - 0.4).abs() < 1e-9);
        assert_eq!(back[0].box3.velocity, d.box3.velocity);
        let ann = encode_detections_2d(5_000_000_000, &[d]).unwrap();
        let corners: Vec<(f64, f64)> = ann.points[0].points.iter().map(|p| (p.x, p.y)).collect();
        assert_eq!(
            corners,
            [(10.0, 20.0), (50.0, 20.0), (50.0, 80.0), (10.0, 80.0)]
        );
        assert_eq!(ann.texts[0].text, "Cyc 0.75");
    }

    #[test]
    fn timestamps_round_trip_and_reject_overflow() {
        let t = 1_700_000_000_123_456_789;
        assert_eq!(nanos(&timestamp(t).unwrap()), t);
        assert_eq!(timestamp(u64::MAX), Err(CodecError::TimeRange(u64::MAX)));
    }

    #[test]
    fn names_are_checked() {
        assert!(check_name("front_left-2").is_ok());
        assert!(check_name("").is_err());
        assert!(check_name("a/b").is_err());
    }

    #[test]
    fn lidar_layout_is_packed_little_endian() {
        let sweep = LidarSweep {
            name: "top".into(),
            t_l: 5,
            points: vec![LidarPoint {
                xyz: [1.0, -2.0, 3.5],
                intensity: 0.25,
                t: -0.05,
                ring: 513,
            }],
        };
        let pc = encode_lidar(&sweep).unwrap();
        assert_eq!(pc.point_stride, 22);
        assert_eq!(pc.data.len(), 22);
        assert_eq!(&pc.data[0..4], &1.0f32.to_le_bytes());
        assert_eq!(&pc.data[20..22], &[1, 2]);
        assert_eq!(decode_lidar("top", &pc).unwrap(), sweep);
    }

    #[test]
    fn foreign_point_layouts_decode_by_field_name() {
        // float64 x/y/z in another order, intensity as uint8, no ring; translated pose.
        let mut data = Vec::new();
        for v in [3.0f64, 1.0, 2.0] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.push(200u8);
        data.extend_from_slice(&(-0.01f32).to_le_bytes());
        let pc = PointCloud {
            timestamp: Some(timestamp(7).unwrap()),
            frame_id: "lidar_x".into(),
            pose: Some(FxPose {
                position: Some(FxVector3 {
                    x: 10.0,
                    y: 0.0,
                    z: 0.0,
                }),
                orientation: None,
            }),
            point_stride: 29,
            fields: vec![
                PackedElementField {
                    name: "z".into(),
                    offset: 0,
                    r#type: NumericType::Float64 as i32,
                },
                PackedElementField {
                    name: "x".into(),
                    offset: 8,
                    r#type: NumericType::Float64 as i32,
                },
                PackedElementField {
                    name: "y".into(),
                    offset: 16,
                    r#type: NumericType::Float64 as i32,
                },
                PackedElementField {
                    name: "intensity".into(),
                    offset: 24,
                    r#type: NumericType::Uint8 as i32,
                },
                PackedElementField {
                    name: "t".into(),
                    offset: 25,
                    r#type: NumericType::Float32 as i32,
                },
            ],
            data: Bytes::from(data),
        };
        let s = decode_lidar("x", &pc).unwrap();
        assert_eq!(s.points[0].xyz, [11.0, 2.0, 3.0]);
        assert_eq!(s.points[0].intensity, 200.0);
        assert_eq!(s.points[0].ring, 0);
    }

    #[test]
    fn malformed_clouds_are_errors() {
        let sweep = LidarSweep {
            name: "top".into(),
            t_l: 5,
            points: vec![],
        };
        let mut pc = encode_lidar(&sweep).unwrap();
        pc.data = Bytes::from(vec![0u8; 23]);
        assert!(matches!(
            decode_lidar("top", &pc),
            Err(CodecError::Layout(_))
        ));
        pc.data = Bytes::new();
        pc.fields.retain(|f| f.name != "t");
        let err = decode_lidar("top", &pc).unwrap_err().to_string();
        assert!(err.contains("\"t\""), "{err}");
        let mut pc = encode_lidar(&sweep).unwrap();
        pc.fields[0].offset = 20; // x (4 bytes) at 20 overruns the 22-byte stride
        assert!(decode_lidar("top", &pc).is_err());
        pc.point_stride = 0;
        assert!(decode_lidar("top", &pc).is_err());
    }

    #[test]
    fn transforms_and_labels_round_trip_exactly() {
        let tf = Transform {
            t: 3,
            parent: "world".into(),
            child: "ego".into(),
            pose: planar_pose(1.0 / 3.0, -2.5, 0.1, 0.7),
        };
        assert_eq!(
            decode_transform(&encode_transform(&tf).unwrap()).unwrap(),
            tf
        );
        let labels = LabelSet {
            t: 9,
            objects: vec![Label {
                track_id: 42,
                class: Class::Cyc,
                box3: Box3::upright(
                    Point3::new(1.0 / 7.0, 2.0, 0.9),
                    Vector3::new(1.8, 0.6, 1.7),
                    -1.2,
                    Vector3::new(0.1 + 0.2, 1e-300, -4.0),
                ),
            }],
        };
        let back = decode_labels(&encode_labels(&labels).unwrap(), 0).unwrap();
        assert_eq!(back, labels);
        let mut nan = encode_transform(&tf).unwrap();
        nan.translation = Some(FxVector3 {
            x: f64::NAN,
            y: 0.0,
            z: 0.0,
        });
        assert!(decode_transform(&nan).is_err());
    }
}
