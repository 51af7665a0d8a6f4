use bytes::Bytes;
use foxglove::messages::{
    PackedElementField, PointCloud, Pose as FxPose, Vector3 as FxVector3,
    packed_element_field::NumericType,
};
use stalefusion_geom::nalgebra::{Point3, Vector3};
use stalefusion_geom::{Box2, Box3, Class, Detection};

use super::*;
use crate::types::{Label, LabelSet, LidarPoint, LidarSweep, Transform};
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
