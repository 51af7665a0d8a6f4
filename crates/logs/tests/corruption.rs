//! Truncated and corrupted logs: errors name the file and the offset, what is intact stays
//! readable, nothing panics.

mod common;

use std::ops::Range;
use std::path::{Path, PathBuf};

use common::*;
use stalefusion_logs::{IndexEntry, IndexSource, LogError, LogReader, WriterOptions};

struct Fixture {
    _dir: tempfile::TempDir,
    _path: PathBuf,
    bytes: Vec<u8>,
    /// Every message's containing record (its chunk) in the intact file.
    ranges: Vec<Range<u64>>,
    /// The distinct chunk ranges, in file order.
    chunks: Vec<Range<u64>>,
}

fn fixture() -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seg.mcap");
    let options = WriterOptions {
        chunk_size: 8 << 10,
        ..Default::default()
    };
    synthetic().write(&path, options);
    let r = LogReader::open_strict(&path).unwrap();
    let ranges: Vec<Range<u64>> = all_entries(&r).iter().map(|e| r.record_range(e)).collect();
    let mut chunks = ranges.clone();
    chunks.sort_by_key(|c| c.start);
    chunks.dedup();
    assert!(
        chunks.len() >= 6,
        "want several chunks, got {}",
        chunks.len()
    );
    let bytes = std::fs::read(&path).unwrap();
    Fixture {
        _dir: dir,
        _path: path,
        bytes,
        ranges,
        chunks,
    }
}

fn all_entries(r: &LogReader) -> Vec<IndexEntry> {
    r.topics()
        .iter()
        .flat_map(|t| r.topic_index(&t.topic).to_vec())
        .collect()
}

/// Decodes every indexed message with the query for its topic; returns how many succeeded.
fn decode_all(r: &LogReader) -> usize {
    all_entries(r)
        .iter()
        .filter(|e| {
            let topic = r.topic_of(e).to_string();
            if topic.starts_with("/lidar_") {
                r.lidar_sweep(e).is_ok()
            } else if topic.starts_with("/radar_") {
                r.radar_scan(e).is_ok()
            } else if topic.ends_with("/image") {
                r.camera_frame(e).is_ok()
            } else if topic == "/tf" {
                r.transform(e).is_ok()
            } else if topic == "/labels" {
                r.label_set(e).is_ok()
            } else {
                r.payload(e).is_ok()
            }
        })
        .count()
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn assert_names_file_and_offset(msg: &str, path: &Path, offset: Option<u64>) {
    assert!(
        msg.contains(&path.display().to_string()),
        "no path in: {msg}"
    );
    match offset {
        Some(o) => assert!(
            msg.contains(&format!("byte offset {o}:")),
            "no offset {o} in: {msg}"
        ),
        None => assert!(msg.contains("byte offset "), "no offset in: {msg}"),
    }
}

#[test]
fn truncated_files_keep_every_complete_chunk() {
    let f = fixture();
    let dir = f._dir.path();
    let total = f.ranges.len();
    let c = &f.chunks[2];
    let mid_chunk = (c.start + c.end) / 2;
    let mid_summary = f.bytes.len() as u64 - 100;
    for (cut, damaged_at) in [(mid_chunk, Some(c.start)), (mid_summary, None)] {
        let p = write(dir, "cut.mcap", &f.bytes[..cut as usize]);
        let r = LogReader::open(&p).unwrap();
        assert_eq!(r.index_source(), IndexSource::LinearScan);
        let expected = f.ranges.iter().filter(|x| x.end <= cut).count();
        assert_eq!(all_entries(&r).len(), expected, "cut at {cut}");
        if damaged_at.is_none() {
            assert_eq!(expected, total);
        }
        assert_eq!(decode_all(&r), expected, "intact messages decode");
        let damage = r.damage();
        assert_eq!(damage.len(), 1, "{damage:#?}");
        assert_names_file_and_offset(&damage[0].to_string(), &p, damaged_at);
        assert!(damage[0].reason.contains("truncated"), "{}", damage[0]);
        let strict = LogReader::open_strict(&p).unwrap_err().to_string();
        assert_names_file_and_offset(&strict, &p, damaged_at);
    }
    // Nothing readable: only the magic and part of the header.
    let p = write(dir, "stub.mcap", &f.bytes[..12]);
    let err = LogReader::open(&p).unwrap_err().to_string();
    assert_names_file_and_offset(&err, &p, Some(8));
}

#[test]
fn truncation_at_any_offset_never_panics_and_keeps_complete_chunks() {
    let f = fixture();
    let dir = f._dir.path();
    let mut cut = 9u64;
    while cut < f.bytes.len() as u64 {
        let p = write(dir, "cut.mcap", &f.bytes[..cut as usize]);
        if let Ok(r) = LogReader::open(&p) {
            let expected = f.ranges.iter().filter(|x| x.end <= cut).count();
            assert_eq!(all_entries(&r).len(), expected, "cut at {cut}");
            assert_eq!(decode_all(&r), expected, "cut at {cut}");
            assert!(!r.damage().is_empty());
        }
        cut += 397;
    }
}

fn flip(bytes: &[u8], at: u64) -> Vec<u8> {
    let mut b = bytes.to_vec();
    b[at as usize] ^= 0x5A;
    b
}

#[test]
fn corrupt_chunk_fails_alone() {
    let f = fixture();
    let dir = f._dir.path();
    let total = f.ranges.len();
    let c = f.chunks[3].clone();
    let in_chunk = f.ranges.iter().filter(|x| **x == c).count();
    assert!(in_chunk > 0);
    // Inside the compressed data (the header is ~53 bytes).
    let p = write(
        dir,
        "flip.mcap",
        &flip(&f.bytes, (c.start + 60 + c.end) / 2),
    );

    // Lazy open: the index comes from the summary; the chunk fails when it is read.
    let r = LogReader::open(&p).unwrap();
    assert_eq!(r.index_source(), IndexSource::Attachment);
    assert_eq!(all_entries(&r).len(), total);
    assert_eq!(decode_all(&r), total - in_chunk);
    let bad = all_entries(&r)
        .into_iter()
        .find(|e| r.record_range(e) == c)
        .unwrap();
    let err = r.payload(&bad).unwrap_err();
    assert!(matches!(err, LogError::Damaged(_)));
    assert_names_file_and_offset(&err.to_string(), &p, Some(c.start));
    let damage = r.damage();
    assert_eq!(damage.len(), 1, "{damage:#?}");
    assert_eq!(damage[0].offset, c.start);

    // Verified open: the damaged chunk is left out, the rest is indexed.
    let r = LogReader::open_verified(&p).unwrap();
    assert_eq!(r.index_source(), IndexSource::ChunkScan);
    assert_eq!(all_entries(&r).len(), total - in_chunk);
    assert_eq!(decode_all(&r), total - in_chunk);
    assert_eq!(r.damage().len(), 1);
    assert_names_file_and_offset(&r.damage()[0].to_string(), &p, Some(c.start));

    let err = LogReader::open_strict(&p).unwrap_err();
    assert_names_file_and_offset(&err.to_string(), &p, Some(c.start));

    // The same chunk damaged in a file that also lost its summary: the scan skips it and goes on.
    let mut cut = flip(&f.bytes, (c.start + 60 + c.end) / 2);
    cut.truncate(f.bytes.len() - 50);
    let p = write(dir, "flipcut.mcap", &cut);
    let r = LogReader::open(&p).unwrap();
    assert_eq!(r.index_source(), IndexSource::LinearScan);
    assert_eq!(all_entries(&r).len(), total - in_chunk);
    assert_eq!(r.damage().len(), 2, "the chunk and the truncation");
}

#[test]
fn corrupt_chunk_header_falls_back_to_a_scan() {
    let f = fixture();
    let c = f.chunks[1].clone();
    let in_chunk = f.ranges.iter().filter(|x| **x == c).count();
    // Byte 9 + 28 + 4 is the first letter of the compression name ("zstd" -> something else).
    let p = write(f._dir.path(), "hdr.mcap", &flip(&f.bytes, c.start + 41));
    let r = LogReader::open(&p).unwrap();
    assert_eq!(r.index_source(), IndexSource::ChunkScan);
    assert_eq!(all_entries(&r).len(), f.ranges.len() - in_chunk);
    assert_eq!(r.damage().len(), 1);
    assert!(
        r.damage()[0].reason.contains("compression"),
        "{}",
        r.damage()[0]
    );
    assert_names_file_and_offset(&r.damage()[0].to_string(), &p, Some(c.start));
}

#[test]
fn corrupt_summary_falls_back_to_a_linear_scan() {
    let f = fixture();
    let p = write(
        f._dir.path(),
        "sum.mcap",
        &flip(&f.bytes, f.bytes.len() as u64 - 200),
    );
    let r = LogReader::open(&p).unwrap();
    assert_eq!(r.index_source(), IndexSource::LinearScan);
    assert_eq!(all_entries(&r).len(), f.ranges.len());
    assert_eq!(decode_all(&r), f.ranges.len());
    let d = r.damage();
    assert_eq!(d.len(), 1);
    assert!(d[0].what.contains("summary"), "{}", d[0]);
    assert_names_file_and_offset(&d[0].to_string(), &p, None);
    assert_eq!(r.metadata().len(), 3, "metadata found by the scan");
}

#[test]
fn random_byte_flips_never_panic() {
    let f = fixture();
    let dir = f._dir.path();
    let mut rng = Lcg(11);
    for i in 0..120 {
        let at = ((rng.next_f32() + 1.0) / 2.0 * (f.bytes.len() - 1) as f32) as u64;
        let mut b = flip(&f.bytes, at);
        b[(at as usize + 7 * i) % f.bytes.len()] ^= 0x81;
        let p = write(dir, "fuzz.mcap", &b);
        for r in [LogReader::open(&p), LogReader::open_verified(&p)]
            .into_iter()
            .flatten()
        {
            decode_all(&r);
            let _ = r.ego_track();
            let _ = r.radar_points_in(&[], 0, u64::MAX);
            let _ = r.camera_info("front");
        }
    }
}

#[test]
fn non_mcap_files_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    for (name, bytes) in [
        ("text.mcap", &b"hello, this is not a log at all"[..]),
        ("empty.mcap", &b""[..]),
    ] {
        let p = write(dir.path(), name, bytes);
        let err = LogReader::open(&p).unwrap_err();
        assert!(matches!(err, LogError::NotMcap { .. }), "{err}");
        assert!(err.to_string().contains(&p.display().to_string()));
    }
    let missing = dir.path().join("missing.mcap");
    let err = LogReader::open(&missing).unwrap_err();
    assert!(matches!(err, LogError::Io { .. }));
    assert!(err.to_string().contains("missing.mcap"));
}
