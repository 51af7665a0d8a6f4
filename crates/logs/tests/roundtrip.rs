//! Write a log with every message type, read it back: identical content.

mod common;

use common::*;
use stalefusion_logs::types::names;
use stalefusion_logs::{ChunkCompression, IndexSource, LogReader, LogWriter, WriterOptions};

fn check_round_trip(options: WriterOptions, expect_source: IndexSource) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seg.mcap");
    let syn = synthetic();
    syn.write(&path, options);
    let r = LogReader::open(&path).unwrap();
    assert_eq!(r.index_source(), expect_source);
    assert!(r.damage().is_empty(), "{:?}", r.damage());

    // Topics and counts.
    let topics: Vec<String> = r.topics().into_iter().map(|t| t.topic).collect();
    assert_eq!(topics, syn.topics());
    for t in r.topics() {
        assert_eq!(t.message_count, syn.count(&t.topic), "{}", t.topic);
        assert!(t.schema.starts_with("foxglove."), "{}", t.schema);
    }
    assert_eq!(r.message_count("/tf"), 7 + 50);
    assert_eq!(r.lidars(), ["rear", "top"]);
    assert_eq!(r.radars(), ["front", "left", "rear"]);
    assert_eq!(r.cameras(), ["back", "front"]);

    // Every message, in the index's order (capture time, then arrival, then write order), with
    // its times and content.
    for topic in syn.topics() {
        let mut expected: Vec<(u64, &Msg)> = syn
            .messages
            .iter()
            .filter(|(_, m)| m.topic() == topic)
            .map(|(l, m)| (*l, m))
            .collect();
        expected.sort_by_key(|(l, m)| (m.capture_time(), *l));
        let entries = r.topic_index(&topic);
        assert_eq!(entries.len(), expected.len(), "{topic}");
        for (e, (log, m)) in entries.iter().zip(expected) {
            assert_eq!(
                (e.publish_time, e.log_time),
                (m.capture_time(), log),
                "{topic}"
            );
            match m {
                Msg::Lidar(x) => {
                    let back = r.lidar_sweep(e).unwrap();
                    assert_eq!((back.name.as_str(), back.t_l), (x.name.as_str(), x.t_l));
                    let a: Vec<_> = back.points.iter().map(lidar_bits).collect();
                    let b: Vec<_> = x.points.iter().map(lidar_bits).collect();
                    assert_eq!(a, b);
                }
                Msg::Radar(x) => {
                    let back = r.radar_scan(e).unwrap();
                    assert_eq!((back.name.as_str(), back.t_r), (x.name.as_str(), x.t_r));
                    let a: Vec<_> = back.points.iter().map(radar_bits).collect();
                    let b: Vec<_> = x.points.iter().map(radar_bits).collect();
                    assert_eq!(a, b);
                }
                Msg::Camera(x) => assert_eq!(&r.camera_frame(e).unwrap(), x),
                Msg::CameraInfo(_) => {}
                Msg::Transform(x) => {
                    let back = r.transform(e).unwrap();
                    assert_eq!(
                        (back.t, &back.parent, &back.child),
                        (x.t, &x.parent, &x.child)
                    );
                    assert!(
                        (back.pose.translation.vector - x.pose.translation.vector).norm() < 1e-12
                    );
                    assert!(back.pose.rotation.angle_to(&x.pose.rotation) < 1e-12);
                }
                Msg::Labels(x) => assert_eq!(&r.label_set(e).unwrap(), x),
            }
        }
    }

    // Calibration with rolling-shutter timing from metadata.
    for name in ["front", "back"] {
        let info = r.camera_info(name).unwrap().unwrap();
        assert_eq!(info.model, camera_model());
        assert_eq!(info.t, T0);
    }
    assert!(r.camera_info("nope").unwrap().is_none());

    // Metadata records: the segment record and one per camera.
    assert_eq!(r.metadata_named("stalefusion.segment"), Some(&syn.segment));
    let names: Vec<&str> = r.metadata().iter().map(|m| m.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "stalefusion.segment",
            "stalefusion.camera.front",
            "stalefusion.camera.back"
        ]
    );
    let cam = r.metadata_named("stalefusion.camera.front").unwrap();
    assert_eq!(cam["row_time_s"].parse::<f64>().unwrap(), 25e-6);
    assert_eq!(cam["exposure_s"].parse::<f64>().unwrap(), 0.008);

    // Ego track and extrinsics.
    let track = r.ego_track();
    assert_eq!(track.len(), 50);
    let (t_first, t_last) = track.span().unwrap();
    assert_eq!((t_first, t_last), (T0, T0 + 490 * MS));
    let ext = r.extrinsic(&names::lidar_frame("rear")).unwrap();
    assert!((ext.translation.x - 1.1).abs() < 1e-12);
    assert_eq!(r.extrinsics().len(), 7);
    assert!(r.extrinsic("lidar_nope").is_none());
}

#[test]
fn round_trip_every_message_type() {
    check_round_trip(WriterOptions::default(), IndexSource::Attachment);
}

#[test]
fn round_trip_small_chunks_lz4_and_uncompressed() {
    for compression in [
        ChunkCompression::Zstd,
        ChunkCompression::Lz4,
        ChunkCompression::None,
    ] {
        let options = WriterOptions {
            compression,
            chunk_size: 8 << 10,
            ..Default::default()
        };
        check_round_trip(options, IndexSource::Attachment);
    }
}

#[test]
fn round_trip_without_index_attachment_scans_chunks() {
    // As a file from another tool: summary and chunk indexes, no stalefusion.index.
    let options = WriterOptions {
        write_index: false,
        chunk_size: 16 << 10,
        ..Default::default()
    };
    check_round_trip(options, IndexSource::ChunkScan);
}

#[test]
fn open_verified_builds_the_same_index() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seg.mcap");
    let syn = synthetic();
    syn.write(
        &path,
        WriterOptions {
            chunk_size: 8 << 10,
            ..Default::default()
        },
    );
    let fast = LogReader::open(&path).unwrap();
    let slow = LogReader::open_strict(&path).unwrap();
    assert_eq!(fast.index_source(), IndexSource::Attachment);
    assert_eq!(slow.index_source(), IndexSource::ChunkScan);
    assert_eq!(fast.topics(), slow.topics());
    for t in fast.topics() {
        assert_eq!(
            fast.topic_index(&t.topic),
            slow.topic_index(&t.topic),
            "{}",
            t.topic
        );
    }
}

#[test]
fn writing_is_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    let syn = synthetic();
    let (a, b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    syn.write(&a, WriterOptions::default());
    syn.write(&b, WriterOptions::default());
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

/// The `.tmp` files in `dir`.
fn tmp_files(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "tmp"))
        .collect()
}

#[test]
fn unfinished_writer_leaves_no_log() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seg.mcap");
    let syn = synthetic();
    {
        let mut w = LogWriter::create(&path).unwrap();
        for (log, m) in syn.messages.iter().take(20) {
            w.write(m, *log).unwrap();
        }
        // While writing, only the .tmp exists.
        assert!(tmp_files(dir.path()).len() == 1 && !path.exists());
    }
    assert!(tmp_files(dir.path()).is_empty() && !path.exists());
    syn.write(&path, WriterOptions::default());
    assert!(path.exists() && tmp_files(dir.path()).is_empty());
}

/// Two writers of one path at once (two runs simulating the same missing segment) each write
/// a file of their own: both finish, and the log is whole, not the two interleaved.
#[test]
fn two_writers_of_one_path_both_finish_a_whole_log() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seg.mcap");
    let syn = synthetic();
    let mut a = LogWriter::create(&path).unwrap();
    let mut b = LogWriter::create(&path).unwrap();
    for w in [&mut a, &mut b] {
        w.write_metadata("stalefusion.segment", &syn.segment)
            .unwrap();
    }
    for (log, m) in &syn.messages {
        a.write(m, *log).unwrap();
        b.write(m, *log).unwrap();
    }
    a.finish().unwrap();
    b.finish().unwrap();
    assert!(tmp_files(dir.path()).is_empty());
    let alone = dir.path().join("alone.mcap");
    syn.write(&alone, WriterOptions::default());
    assert_eq!(
        std::fs::read(&path).unwrap(),
        std::fs::read(&alone).unwrap()
    );
}

#[test]
fn bad_names_and_times_are_write_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seg.mcap");
    let mut w = LogWriter::create(&path).unwrap();
    let mut rng = Lcg(1);
    let sweep = lidar_sweep("bad/name", T0, 3, &mut rng);
    let err = w.write_lidar(&sweep, T0).unwrap_err().to_string();
    assert!(
        err.contains("bad/name") && err.contains("seg.mcap"),
        "{err}"
    );
    let sweep = lidar_sweep("top", u64::MAX, 3, &mut rng);
    let err = w.write_lidar(&sweep, T0).unwrap_err().to_string();
    assert!(err.contains("does not fit"), "{err}");
    w.finish().unwrap();
    // A log with no messages is valid and empty.
    let r = LogReader::open_strict(&path).unwrap();
    assert!(r.topics().is_empty());
}
