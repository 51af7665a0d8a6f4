//! Point clouds: the LiDAR and radar layouts of `foxglove.PointCloud`.

use bytes::Bytes;
use foxglove::messages::{
    PackedElementField, PointCloud, Pose as FxPose, Quaternion as FxQuaternion,
    Vector3 as FxVector3, packed_element_field::NumericType,
};
use stalefusion_geom::Pose;
use stalefusion_geom::nalgebra::Point3;

use crate::types::{LidarPoint, LidarSweep, RadarPoint, RadarScan, names};

use super::*;

/// A packed point field: name, byte offset, type.
pub(super) type FieldSpec = (&'static str, u32, NumericType);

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

pub(super) fn fields(spec: &[FieldSpec]) -> Vec<PackedElementField> {
    spec.iter()
        .map(|&(name, offset, ty)| PackedElementField {
            name: name.to_string(),
            offset,
            r#type: ty as i32,
        })
        .collect()
}

pub(super) fn identity_pose() -> FxPose {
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
pub(super) struct FieldReader {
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

pub(super) fn type_size(ty: NumericType) -> usize {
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
pub(super) fn points_of(
    cloud: &PointCloud,
) -> Result<(std::slice::ChunksExact<'_, u8>, Option<Pose>)> {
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

pub(super) fn moved(pose: &Option<Pose>, xyz: [f32; 3]) -> [f32; 3] {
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
