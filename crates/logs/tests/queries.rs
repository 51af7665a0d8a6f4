//! Indexed time queries: closest frame, radar points in a window, what had arrived by a time,
//! lazy decoding, malformed payloads.

mod common;

use bytes::BufMut;
use common::*;
use foxglove::messages::{CompressedImage, FrameTransform, Vector3};
use stalefusion_logs::types::{CameraFrame, LidarSweep, names};
use stalefusion_logs::{IndexSource, LogError, LogReader, LogWriter, WriterOptions, codec};

fn frame(name: &str, t_c: u64, tag: u8) -> CameraFrame {
    CameraFrame {
        name: name.into(),
        t_c,
        jpeg: vec![0xFF, 0xD8, tag, 0xFF, 0xD9],
    }
}

#[test]
fn closest_camera_frame_at_ties_and_between_frames() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cam.mcap");
    let mut w = LogWriter::create(&path).unwrap();
    // Two frames share the capture time 200 ms; the one that arrived first (tag 2) wins ties.
    w.write_camera_frame(&frame("c", T0 + 100 * MS, 1), T0 + 140 * MS)
        .unwrap();
    w.write_camera_frame(&frame("c", T0 + 200 * MS, 3), T0 + 260 * MS)
        .unwrap();
    w.write_camera_frame(&frame("c", T0 + 200 * MS, 2), T0 + 250 * MS)
        .unwrap();
    w.write_camera_frame(&frame("c", T0 + 300 * MS, 4), T0 + 340 * MS)
        .unwrap();
    w.finish().unwrap();
    let r = LogReader::open(&path).unwrap();
    let tag = |t: u64| r.closest_camera_frame("c", t).unwrap().unwrap().jpeg[2];
    assert_eq!(tag(T0 + 150 * MS), 1, "equidistant: the earlier frame");
    assert_eq!(tag(T0 + 150 * MS + 1), 2);
    assert_eq!(
        tag(T0 + 200 * MS),
        2,
        "exact hit on duplicated capture time"
    );
    assert_eq!(tag(T0 + 249 * MS), 2);
    assert_eq!(
        tag(T0 + 250 * MS),
        2,
        "equidistant between 200 and 300: the earlier"
    );
    assert_eq!(tag(T0 + 251 * MS), 4);
    assert_eq!(tag(0), 1, "before all frames");
    assert_eq!(tag(u64::MAX), 4, "after all frames");
    assert!(r.closest_camera_frame("none", T0).unwrap().is_none());
    assert_eq!(r.camera_frames("c").len(), 4);
}

/// Scan times and per-point offsets exactly representable in f32, so times compare exactly.
const TS: [f32; 3] = [0.0, -0.0078125, -0.03125];

fn radar_log(path: &std::path::Path, options: WriterOptions) {
    let mut rng = Lcg(3);
    let mut w = LogWriter::create_with(path, options).unwrap();
    for k in [100u64, 150, 200] {
        w.write_radar(
            &radar_scan("a", T0 + k * MS, &TS, &mut rng),
            T0 + (k + 10) * MS,
        )
        .unwrap();
    }
    w.write_radar(
        &radar_scan("b", T0 + 170 * MS, &TS[..2], &mut rng),
        T0 + 175 * MS,
    )
    .unwrap();
    w.finish().unwrap();
}

#[test]
fn radar_points_in_window_filter_per_point_across_scans() {
    let dir = tempfile::tempdir().unwrap();
    for (i, write_index) in [true, false].into_iter().enumerate() {
        let path = dir.path().join(format!("radar{i}.mcap"));
        radar_log(
            &path,
            WriterOptions {
                write_index,
                ..Default::default()
            },
        );
        let r = LogReader::open(&path).unwrap();
        let expect_source = if write_index {
            IndexSource::Attachment
        } else {
            IndexSource::ChunkScan
        };
        assert_eq!(r.index_source(), expect_source);
        // [118.75 ms, 168.75 ms], both ends inclusive: the oldest point of scan 150 is at t0,
        // the oldest of scan 200 (captured after t1) is at t1.
        let (t0, t1) = (T0 + 118_750_000, T0 + 168_750_000);
        let pts = r.radar_points_in(&["a"], t0, t1).unwrap();
        let times: Vec<u64> = pts.iter().map(|p| p.t - T0).collect();
        assert_eq!(times, [150_000_000, 142_187_500, 118_750_000, 168_750_000]);
        assert!(pts.iter().all(|p| &*p.radar == "a"));
        // The point keeps its scan-relative time.
        assert_eq!(pts[3].point.t, -0.03125);
        // All radars: radar b's scan at 170 ms has its t = 0 point after t1, the other inside.
        let all = r.radar_points_in(&[], t0, t1).unwrap();
        assert_eq!(all.len(), 5);
        let b: Vec<u64> = all
            .iter()
            .filter(|p| &*p.radar == "b")
            .map(|p| p.t - T0)
            .collect();
        assert_eq!(b, [162_187_500]);
        // Empty and one-point windows.
        assert!(r.radar_points_in(&[], T0, T0 + 60 * MS).unwrap().is_empty());
        assert_eq!(r.radar_points_in(&["a"], t1, t1).unwrap().len(), 1);
        assert!(r.radar_points_in(&["missing"], t0, t1).unwrap().is_empty());
    }
}

#[test]
fn latest_arrived_ignores_messages_not_yet_arrived() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("late.mcap");
    let mut rng = Lcg(5);
    let sweep = |t: u64, rng: &mut Lcg| -> LidarSweep { lidar_sweep("top", T0 + t * MS, 5, rng) };
    let mut w = LogWriter::create(&path).unwrap();
    // Captured 100, 300, 200 ms; the 200 ms sweep arrives late, after the 300 ms one.
    w.write_lidar(&sweep(100, &mut rng), T0 + 130 * MS).unwrap();
    w.write_lidar(&sweep(300, &mut rng), T0 + 330 * MS).unwrap();
    w.write_lidar(&sweep(200, &mut rng), T0 + 450 * MS).unwrap();
    w.finish().unwrap();
    let r = LogReader::open(&path).unwrap();
    let topic = names::lidar_topic("top");
    let latest = |log_ms: u64| {
        r.latest_arrived(&topic, T0 + log_ms * MS)
            .map(|e| (e.publish_time - T0) / MS)
    };
    assert_eq!(latest(129), None);
    assert_eq!(
        latest(130),
        Some(100),
        "arrival exactly at the query time counts"
    );
    assert_eq!(
        latest(300),
        Some(100),
        "the 200 ms sweep has not arrived yet"
    );
    assert_eq!(latest(330), Some(300));
    assert_eq!(latest(449), Some(300));
    assert_eq!(
        latest(450),
        Some(300),
        "a late old sweep never beats a newer one"
    );
    let e = r.latest_arrived(&topic, T0 + 330 * MS).unwrap();
    assert_eq!(
        e.log_time - e.publish_time,
        30 * MS,
        "staleness from the entry's times"
    );
    assert!(r.latest_arrived("/nope", u64::MAX).is_none());
    // The capture-time index still has all three in capture order.
    let caps: Vec<u64> = r
        .lidar_sweeps("top")
        .iter()
        .map(|e| (e.publish_time - T0) / MS)
        .collect();
    assert_eq!(caps, [100, 200, 300]);
    // Cycle-bounded: at 400 ms, cycle 250 ms has only the 100 ms sweep (200 ms not arrived).
    let bounded = |log_ms: u64, bound_ms: u64| {
        r.latest_arrived_captured_by(&topic, T0 + log_ms * MS, T0 + bound_ms * MS)
            .map(|e| (e.publish_time - T0) / MS)
    };
    assert_eq!(bounded(400, 250), Some(100));
    assert_eq!(bounded(450, 250), Some(200));
    assert_eq!(bounded(450, 300), Some(300));
    assert_eq!(bounded(120, 300), None);
}

#[test]
fn only_requested_topics_are_decoded() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seg.mcap");
    synthetic().write(
        &path,
        WriterOptions {
            chunk_size: 8 << 10,
            ..Default::default()
        },
    );
    let r = LogReader::open(&path).unwrap();
    assert_eq!(r.chunks_decompressed(), 0, "opening decompresses nothing");
    let decoded = |r: &LogReader| -> Vec<(String, u64)> {
        r.topics()
            .into_iter()
            .map(|t| (t.topic.clone(), r.decoded_messages(&t.topic)))
            .filter(|(_, n)| *n > 0)
            .collect()
    };
    r.closest_camera_frame("front", T0 + 200 * MS)
        .unwrap()
        .unwrap();
    assert_eq!(decoded(&r), [("/cam_front/image".to_string(), 1)]);
    let pts = r
        .radar_points_in(&["left"], T0 + 100 * MS, T0 + 200 * MS)
        .unwrap();
    assert!(!pts.is_empty());
    let d = decoded(&r);
    assert_eq!(d.len(), 2);
    assert_eq!(d[1].0, "/radar_left");
    let _ = r.ego_track();
    assert_eq!(r.decoded_messages("/tf"), 57);
    assert_eq!(r.decoded_messages("/lidar_top"), 0);
    assert!(r.chunks_decompressed() > 0);
}

#[test]
fn ego_track_interpolates_between_logged_poses() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seg.mcap");
    let syn = synthetic();
    syn.write(&path, WriterOptions::default());
    let r = LogReader::open(&path).unwrap();
    let track = r.ego_track();
    // Logged x = 100 + 10 s: halfway between the 10 ms samples is x = 100 + 10 * 0.015.
    let p = track.at(T0 + 15 * MS).unwrap();
    // Tolerance: geom's PoseTrack::at forms alpha from absolute f64 nanoseconds (ulp 256 ns
    // at this 1.7e18 epoch), which costs ~3e-6 m here; exact samples are checked in roundtrip.
    assert!(
        (p.translation.x - 100.15).abs() < 1e-5,
        "{}",
        p.translation.x
    );
    assert!(track.at(T0 + 2_000 * MS).is_none());
}

/// Raw bytes under a schema name: lets a test write payloads the layout forbids.
struct Raw(&'static str, Vec<u8>);
impl foxglove::Encode for Raw {
    type Error = std::convert::Infallible;
    fn get_schema() -> Option<foxglove::Schema> {
        Some(foxglove::Schema::new(
            codec::schema::POINT_CLOUD,
            "protobuf",
            Vec::<u8>::new(),
        ))
    }
    fn get_message_encoding() -> String {
        "protobuf".into()
    }
    fn encode(&self, buf: &mut impl BufMut) -> Result<(), Self::Error> {
        let _ = self.0;
        buf.put_slice(&self.1);
        Ok(())
    }
}

#[test]
fn malformed_payloads_are_errors_naming_topic_file_and_offset() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.mcap");
    let mut rng = Lcg(9);
    let mut w = LogWriter::create(&path).unwrap();
    // Not protobuf at all.
    w.write_message("/lidar_garbage", &Raw("garbage", vec![0xFF; 40]), T0, T0)
        .unwrap();
    // A point cloud without the `t` field.
    let mut pc = codec::encode_lidar(&lidar_sweep("x", T0, 4, &mut rng)).unwrap();
    pc.fields.retain(|f| f.name != "t");
    w.write_message("/lidar_nofield", &pc, T0, T0).unwrap();
    // An image on a LiDAR topic.
    let img = CompressedImage {
        format: "jpeg".into(),
        ..Default::default()
    };
    w.write_message("/lidar_image", &img, T0, T0).unwrap();
    // A NaN ego pose among good ones.
    let mut ft: FrameTransform = codec::encode_transform(&stalefusion_logs::types::Transform {
        t: T0,
        parent: "world".into(),
        child: "ego".into(),
        pose: stalefusion_geom::Pose::identity(),
    })
    .unwrap();
    w.write_message("/tf", &ft, T0, T0).unwrap();
    ft.timestamp = Some(codec::timestamp(T0 + 10 * MS).unwrap());
    ft.translation = Some(Vector3 {
        x: f64::NAN,
        y: 0.0,
        z: 0.0,
    });
    w.write_message("/tf", &ft, T0 + 10 * MS, T0 + 10 * MS)
        .unwrap();
    w.finish().unwrap();

    let r = LogReader::open(&path).unwrap();
    for (topic, needle) in [
        ("/lidar_garbage", "protobuf decode failed"),
        ("/lidar_nofield", "\"t\" missing"),
        ("/lidar_image", "foxglove.CompressedImage"),
    ] {
        let e = r.topic_index(topic)[0];
        let err = r.lidar_sweep(&e).unwrap_err();
        assert!(matches!(err, LogError::Damaged(_)));
        let msg = err.to_string();
        assert!(msg.contains(topic) && msg.contains(needle), "{msg}");
        assert!(
            msg.contains(&path.display().to_string()) && msg.contains("byte offset"),
            "{msg}"
        );
    }
    // The NaN pose is skipped by the track and listed as damage.
    assert_eq!(r.ego_track().len(), 1);
    let damage = r.damage();
    assert_eq!(damage.len(), 4, "{damage:#?}");
    assert!(
        damage
            .iter()
            .any(|d| d.reason.contains("non-finite translation"))
    );
    // An entry used with the wrong query.
    let e = r.topic_index("/tf")[0];
    assert!(matches!(
        r.lidar_sweep(&e),
        Err(LogError::WrongTopic { .. })
    ));
}

#[test]
fn point_clouds_get_chunks_of_their_own() {
    // 5000 points x 22 bytes = 110 kB, above a quarter of the 64 KiB chunk target.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("iso.mcap");
    let mut rng = Lcg(2);
    let options = WriterOptions {
        chunk_size: 64 << 10,
        ..Default::default()
    };
    let mut w = LogWriter::create_with(&path, options).unwrap();
    for k in 0..30u64 {
        let t = T0 + k * 10 * MS;
        let tf = stalefusion_logs::types::Transform {
            t,
            parent: "world".into(),
            child: "ego".into(),
            pose: stalefusion_geom::planar_pose(k as f64, 0.0, 0.0, 0.0),
        };
        w.write_transform(&tf, t).unwrap();
        if k % 10 == 5 {
            w.write_lidar(&lidar_sweep("top", t, 5000, &mut rng), t + MS)
                .unwrap();
        }
    }
    w.finish().unwrap();
    let r = LogReader::open(&path).unwrap();
    let tf_chunks: Vec<_> = r
        .topic_index("/tf")
        .iter()
        .map(|e| r.record_range(e))
        .collect();
    for e in r.lidar_sweeps("top") {
        assert!(
            !tf_chunks.contains(&r.record_range(e)),
            "a sweep shares its chunk"
        );
    }
    // The ego track is read without decompressing a sweep: the /tf chunks are all there is.
    let mut distinct = tf_chunks.clone();
    distinct.dedup();
    assert_eq!(r.ego_track().len(), 30);
    assert_eq!(r.chunks_decompressed(), distinct.len() as u64);
    // Message order in the file is the order written (capture order here).
    let mut all: Vec<_> = r
        .topic_index("/tf")
        .iter()
        .chain(r.lidar_sweeps("top"))
        .copied()
        .collect();
    all.sort_by_key(|e| r.record_range(e).start);
    let times: Vec<u64> = all.iter().map(|e| e.log_time).collect();
    assert!(times.windows(2).all(|w| w[0] <= w[1]), "{times:?}");
}

#[test]
fn reader_is_shareable_across_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<LogReader>();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seg.mcap");
    synthetic().write(
        &path,
        WriterOptions {
            chunk_size: 8 << 10,
            ..Default::default()
        },
    );
    let r = LogReader::open(&path).unwrap();
    let counts: Vec<usize> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..4)
            .map(|_| {
                s.spawn(|| {
                    r.lidar_sweeps("top")
                        .iter()
                        .map(|e| r.lidar_sweep(e).unwrap().points.len())
                        .sum()
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(counts, [1200; 4]);
}
