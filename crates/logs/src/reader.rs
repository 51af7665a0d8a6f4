//! Reads a stalefusion log through a memory map and a per-topic time index.
//!
//! Opening builds, for every message, `(publish_time, log_time, location)`; payloads are
//! decompressed and decoded only when a query asks for them, and only for the topics asked
//! for. How the index is built (see `docs/log-format.md`, "Reader index"):
//!
//! 1. [`IndexSource::Attachment`]: the summary's chunk and message indexes give every message's
//!    location and `log_time`; the writer's `stalefusion.index` attachment gives the
//!    `publish_time`s. Nothing is decompressed. Chunk CRCs are then checked on first use.
//! 2. [`IndexSource::ChunkScan`]: a summary without that attachment (a file from another tool),
//!    or [`LogReader::open_verified`]: every chunk found through the chunk indexes is
//!    decompressed once, CRC-checked, and only its message headers are kept. A damaged chunk is
//!    skipped; the others stay readable.
//! 3. [`IndexSource::LinearScan`]: no readable summary (truncated or corrupt file): records are
//!    read from the start until the end or the first record whose framing is broken.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fs::File;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};

use foxglove::messages::{
    CameraCalibration, CompressedImage, FrameTransform, PointCloud, SceneUpdate,
};
use memmap2::Mmap;
use stalefusion_geom::{Nanos, Pose, PoseTrack};

use crate::codec::{self, schema};
use crate::error::{Damage, LogError, Result};
use crate::fastindex;
use crate::mcapfmt::{self as fmt, ChunkRef, MAGIC, op};
use crate::types::{
    CameraFrame, CameraInfo, LabelSet, LidarSweep, RadarPoint, RadarScan, Transform, names,
};
use crate::writer::camera_metadata_name;

/// How many decompressed chunks a reader keeps (about 1 MiB each): enough for queries that
/// read neighbouring messages, small enough for a loader holding 100 readers.
const CHUNK_CACHE: usize = 4;

/// Assumed span of a radar scan's points when the file does not record it (no
/// `stalefusion.index`): [`LogReader::radar_points_in`] looks at scans up to this much after
/// the window. Converters must keep scans shorter (see `docs/log-format.md`).
pub const DEFAULT_MAX_SCAN_SPAN_NS: Nanos = 1_000_000_000;

/// How the reader built its index.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IndexSource {
    /// Summary plus the `stalefusion.index` attachment; no chunk decompressed on open.
    Attachment,
    /// Summary chunk indexes; every chunk decompressed once on open.
    ChunkScan,
    /// No usable summary; records read from the start of the file.
    LinearScan,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Loc {
    /// Offset of the message record in the decompressed chunk `chunk`.
    Chunk { chunk: u32, offset: u64 },
    /// File offset of a message record outside chunks.
    Raw { offset: u64 },
}

/// One message in a topic's time index.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IndexEntry {
    /// Capture time, ns (MCAP `publish_time`).
    pub publish_time: Nanos,
    /// Arrival time at the perception computer, ns (MCAP `log_time`).
    pub log_time: Nanos,
    topic: u32,
    channel: u16,
    loc: Loc,
}

/// A topic, its schema and message count.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    /// Topic name.
    pub topic: String,
    /// Schema name (`foxglove.X`) of its channel, empty if it has none.
    pub schema: String,
    /// Number of indexed messages.
    pub message_count: usize,
}

/// One MCAP metadata record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MetadataRecord {
    /// Record name, e.g. `stalefusion.segment`.
    pub name: String,
    /// Its key/value pairs.
    pub map: BTreeMap<String, String>,
    /// Byte offset of the record in the file.
    pub offset: u64,
}

/// A radar point with its absolute capture time and its radar's name.
#[derive(Debug, Clone, PartialEq)]
pub struct TimedRadarPoint {
    /// Radar name (frame `radar_<name>`).
    pub radar: Arc<str>,
    /// The point's own capture time `T_R + t`, ns.
    pub t: Nanos,
    /// The point as stored (sensor frame, `t` relative to its scan).
    pub point: RadarPoint,
}

struct ChannelInfo {
    topic: u32,
    schema: String,
    schema_encoding: String,
    message_encoding: String,
}

struct TopicData {
    name: String,
    schema: String,
    /// Sorted by (publish_time, log_time, write order).
    entries: Vec<IndexEntry>,
    /// Indices into `entries`, sorted by (log_time, publish_time).
    by_log: Vec<u32>,
    /// `best[k]`: index of the newest capture among `by_log[..=k]` (earliest arrival on ties).
    best: Vec<u32>,
    max_point_age_ns: Option<u64>,
    decoded: AtomicU64,
}

struct TfCache {
    ego: PoseTrack,
    extrinsics: BTreeMap<String, Pose>,
}

/// A memory-mapped, indexed stalefusion log. Cheap to keep open: it holds the index and a few
/// decompressed chunks, not the file. `Send + Sync`; queries take `&self`.
pub struct LogReader {
    path: PathBuf,
    map: Mmap,
    topics: Vec<TopicData>,
    topic_ids: HashMap<String, u32>,
    channels: HashMap<u16, ChannelInfo>,
    chunks: Vec<ChunkRef>,
    metadata: Vec<MetadataRecord>,
    source: IndexSource,
    damage: Mutex<Vec<Damage>>,
    cache: Mutex<VecDeque<(u32, Arc<Vec<u8>>)>>,
    chunks_decompressed: AtomicU64,
    tf: OnceLock<TfCache>,
}

impl std::fmt::Debug for LogReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LogReader")
            .field("path", &self.path)
            .field("source", &self.source)
            .field("topics", &self.topics.len())
            .field("chunks", &self.chunks.len())
            .finish_non_exhaustive()
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic elsewhere while holding the lock leaves plain data; keep using it.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

// ---------------------------------------------------------------------------------------------
// Building the index

struct RawEntry {
    channel: u16,
    log_time: u64,
    publish_time: u64,
    loc: Loc,
}

struct Summary {
    schemas: HashMap<u16, fmt::Schema>,
    channels: Vec<fmt::Channel>,
    chunk_indexes: Vec<fmt::ChunkIndex>,
    attachments: Vec<fmt::OffsetIndex>,
    metadata: Vec<fmt::OffsetIndex>,
}

struct Builder<'a> {
    path: &'a Path,
    file: &'a [u8],
    schemas: HashMap<u16, fmt::Schema>,
    channels: HashMap<u16, fmt::Channel>,
    chunks: Vec<ChunkRef>,
    raw: Vec<RawEntry>,
    metadata: Vec<MetadataRecord>,
    damage: Vec<Damage>,
    max_age: HashMap<u16, u64>,
}

impl<'a> Builder<'a> {
    fn damage(&mut self, offset: u64, what: impl Into<String>, reason: impl Into<String>) {
        let d = Damage::new(self.path, offset, what, reason);
        if !self.damage.contains(&d) {
            self.damage.push(d);
        }
    }

    fn add_schema(&mut self, s: fmt::Schema) {
        self.schemas.insert(s.id, s);
    }

    fn add_channel(&mut self, c: fmt::Channel) {
        self.channels.insert(c.id, c);
    }

    /// The summary section, if the file has a footer pointing at a readable one.
    fn summary(&mut self) -> Option<Summary> {
        let footer = fmt::footer(self.file).ok()?;
        if footer.summary_start == 0 {
            return None;
        }
        let footer_at = self.file.len() - MAGIC.len() - fmt::FOOTER_RECORD_LEN;
        let start = footer.summary_start;
        if start < MAGIC.len() as u64 || start > footer_at as u64 {
            self.damage(
                footer_at as u64,
                "footer",
                format!("summary start {start} outside the file"),
            );
            return None;
        }
        let start = start as usize;
        if footer.summary_crc != 0 {
            // Covers the summary up to and including the footer's summary_offset_start field.
            let crc = crc32fast::hash(&self.file[start..footer_at + 1 + 8 + 16]);
            if crc != footer.summary_crc {
                self.damage(
                    start as u64,
                    "summary section",
                    format!(
                        "CRC mismatch (stored {:08x}, computed {crc:08x})",
                        footer.summary_crc
                    ),
                );
                return None;
            }
        }
        let region = &self.file[..footer_at];
        let mut s = Summary {
            schemas: HashMap::new(),
            channels: Vec::new(),
            chunk_indexes: Vec::new(),
            attachments: Vec::new(),
            metadata: Vec::new(),
        };
        let mut pos = start;
        while pos < footer_at {
            let parsed = fmt::record_at(region, pos).and_then(|r| {
                match r.opcode {
                    op::SCHEMA => {
                        let x = fmt::schema(r.body)?;
                        s.schemas.insert(x.id, x);
                    }
                    op::CHANNEL => s.channels.push(fmt::channel(r.body)?),
                    op::CHUNK_INDEX => s.chunk_indexes.push(fmt::chunk_index(r.body)?),
                    op::ATTACHMENT_INDEX => s.attachments.push(fmt::attachment_index(r.body)?),
                    op::METADATA_INDEX => s.metadata.push(fmt::metadata_index(r.body)?),
                    _ => {}
                }
                Ok(r.end)
            });
            match parsed {
                Ok(end) => pos = end,
                Err(reason) => {
                    self.damage(pos as u64, "summary record", reason);
                    return None;
                }
            }
        }
        Some(s)
    }

    /// Reads the metadata records the summary indexes.
    fn metadata_from(&mut self, idx: &[fmt::OffsetIndex]) {
        for m in idx {
            match fmt::record_of(self.file, m.offset, op::METADATA)
                .and_then(|r| fmt::metadata(r.body))
            {
                Ok((name, map)) => self.metadata.push(MetadataRecord {
                    name,
                    map,
                    offset: m.offset,
                }),
                Err(reason) => {
                    self.damage(m.offset, format!("metadata record {:?}", m.name), reason)
                }
            }
        }
        self.metadata.sort_by_key(|m| m.offset);
    }

    /// The `stalefusion.index` attachment, if the summary lists one and it parses.
    fn attachment(&mut self, s: &Summary) -> Option<Vec<fastindex::ChannelTimes>> {
        let att = s.attachments.iter().find(|a| a.name == fastindex::NAME)?;
        let parsed = fmt::record_of(self.file, att.offset, op::ATTACHMENT)
            .and_then(|r| fmt::attachment(r.body))
            .and_then(|(_, data)| fastindex::decode(data));
        match parsed {
            Ok(i) => Some(i),
            Err(reason) => {
                // Not fatal: a chunk scan rebuilds everything; but say so.
                self.damage(att.offset, "stalefusion.index attachment", reason);
                None
            }
        }
    }

    /// Fast path: message indexes + the `stalefusion.index` attachment. Returns false (with
    /// nothing changed) when anything is missing or inconsistent.
    fn index_from_attachment(&mut self, s: &Summary) -> bool {
        let Some(index) = self.attachment(s) else {
            return false;
        };
        let mut order: Vec<&fmt::ChunkIndex> = s.chunk_indexes.iter().collect();
        order.sort_by_key(|c| c.chunk_start_offset);
        let mut chunks = Vec::with_capacity(order.len());
        // Per channel: (chunk ordinal, offset in chunk, log_time).
        let mut found: HashMap<u16, Vec<(u32, u64, u64)>> = HashMap::new();
        for (ord, ci) in order.iter().enumerate() {
            let Ok(cref) = fmt::record_of(self.file, ci.chunk_start_offset, op::CHUNK)
                .and_then(|r| fmt::chunk(ci.chunk_start_offset, &r))
            else {
                return false;
            };
            if cref.record_len != ci.chunk_length {
                return false;
            }
            chunks.push(cref);
            for &(ch, off) in &ci.message_index_offsets {
                let parsed = fmt::record_of(self.file, off, op::MESSAGE_INDEX)
                    .and_then(|r| fmt::message_index(r.body))
                    .and_then(|(id, entries)| {
                        if id == ch {
                            Ok(entries)
                        } else {
                            Err(format!("channel {id}, the chunk index says {ch}"))
                        }
                    });
                let entries = match parsed {
                    Ok(e) => e,
                    Err(reason) => {
                        // Chunk damage is reported by the scan that follows; this record is
                        // outside the chunk, so report it here.
                        self.damage(off, "message index", reason);
                        return false;
                    }
                };
                found
                    .entry(ch)
                    .or_default()
                    .extend(entries.into_iter().map(|(log, o)| (ord as u32, o, log)));
            }
        }
        let mut raw = Vec::new();
        let mut max_age = HashMap::new();
        for ch in &index {
            let Some(summary_channel) = s.channels.iter().find(|c| c.id == ch.id) else {
                return false;
            };
            if summary_channel.topic != ch.topic {
                return false;
            }
            let mut list = found.remove(&ch.id).unwrap_or_default();
            // Offsets grow in write order within a chunk, chunks in file order.
            list.sort_by_key(|&(ord, o, _)| (ord, o));
            if list.len() != ch.times.len() || list.iter().zip(&ch.times).any(|(a, b)| a.2 != b.0) {
                return false;
            }
            for ((ord, o, log), &(_, publish)) in list.into_iter().zip(&ch.times) {
                raw.push(RawEntry {
                    channel: ch.id,
                    log_time: log,
                    publish_time: publish,
                    loc: Loc::Chunk {
                        chunk: ord,
                        offset: o,
                    },
                });
            }
            max_age.insert(ch.id, ch.max_point_age_ns);
        }
        if !found.is_empty() {
            return false; // messages on channels the attachment does not know
        }
        self.chunks = chunks;
        self.raw = raw;
        self.max_age = max_age;
        true
    }

    /// Point ages from the attachment for channels whose message count it gets right (the
    /// scan cannot know them without decoding every point cloud).
    fn ages_from_attachment(&mut self, s: &Summary) {
        let Some(index) = self.attachment(s) else {
            return;
        };
        let mut counts: HashMap<u16, usize> = HashMap::new();
        for r in &self.raw {
            *counts.entry(r.channel).or_default() += 1;
        }
        for ch in index {
            let topic_ok = self
                .channels
                .get(&ch.id)
                .is_some_and(|c| c.topic == ch.topic);
            if topic_ok && counts.get(&ch.id).copied().unwrap_or(0) == ch.times.len() {
                self.max_age.insert(ch.id, ch.max_point_age_ns);
            }
        }
    }

    /// Decompresses chunk `idx` and indexes its records.
    fn scan_chunk(&mut self, idx: u32) {
        let c = self.chunks[idx as usize];
        let data = match fmt::decompress(self.file, &c) {
            Ok(d) => d,
            Err(reason) => return self.damage(c.offset, "chunk", reason),
        };
        let mut pos = 0usize;
        let mut raw = Vec::new();
        while pos < data.len() {
            let rec = match fmt::record_at(&data, pos) {
                Ok(r) => r,
                Err(reason) => {
                    self.damage(
                        c.offset,
                        "chunk",
                        format!("record at offset {pos} in the chunk: {reason}"),
                    );
                    break;
                }
            };
            let res = match rec.opcode {
                op::SCHEMA => fmt::schema(rec.body).map(|s| self.add_schema(s)),
                op::CHANNEL => fmt::channel(rec.body).map(|ch| self.add_channel(ch)),
                op::MESSAGE => fmt::message(rec.body).map(|(h, _)| {
                    raw.push(RawEntry {
                        channel: h.channel_id,
                        log_time: h.log_time,
                        publish_time: h.publish_time,
                        loc: Loc::Chunk {
                            chunk: idx,
                            offset: pos as u64,
                        },
                    })
                }),
                _ => Ok(()),
            };
            if let Err(reason) = res {
                self.damage(
                    c.offset,
                    "chunk",
                    format!("record at offset {pos} in the chunk: {reason}"),
                );
                break;
            }
            pos = rec.end;
        }
        self.raw.extend(raw);
    }

    /// Indexes every chunk the summary lists.
    fn scan_indexed_chunks(&mut self, s: &Summary) {
        let mut order: Vec<&fmt::ChunkIndex> = s.chunk_indexes.iter().collect();
        order.sort_by_key(|c| c.chunk_start_offset);
        for ci in order {
            let parsed = fmt::record_of(self.file, ci.chunk_start_offset, op::CHUNK)
                .and_then(|r| fmt::chunk(ci.chunk_start_offset, &r));
            match parsed {
                Ok(c) => {
                    self.chunks.push(c);
                    self.scan_chunk(self.chunks.len() as u32 - 1);
                }
                Err(reason) => self.damage(ci.chunk_start_offset, "chunk", reason),
            }
        }
    }

    /// Reads the file record by record from the start.
    fn linear(&mut self) {
        let mut pos = MAGIC.len();
        loop {
            if pos >= self.file.len() {
                self.damage(pos as u64, "end of file", "no footer (file truncated?)");
                return;
            }
            let rec = match fmt::record_at(self.file, pos) {
                Ok(r) => r,
                Err(reason) => return self.damage(pos as u64, "record", reason),
            };
            let at = pos as u64;
            let res = match rec.opcode {
                op::SCHEMA => fmt::schema(rec.body).map(|s| self.add_schema(s)),
                op::CHANNEL => fmt::channel(rec.body).map(|c| self.add_channel(c)),
                op::MESSAGE => fmt::message(rec.body).map(|(h, _)| {
                    self.raw.push(RawEntry {
                        channel: h.channel_id,
                        log_time: h.log_time,
                        publish_time: h.publish_time,
                        loc: Loc::Raw { offset: at },
                    })
                }),
                op::CHUNK => fmt::chunk(at, &rec).map(|c| {
                    self.chunks.push(c);
                    self.scan_chunk(self.chunks.len() as u32 - 1);
                }),
                op::METADATA => fmt::metadata(rec.body).map(|(name, map)| {
                    self.metadata.push(MetadataRecord {
                        name,
                        map,
                        offset: at,
                    })
                }),
                op::FOOTER => return,
                _ => Ok(()),
            };
            if let Err(reason) = res {
                let what = match rec.opcode {
                    op::CHUNK => "chunk",
                    op::METADATA => "metadata record",
                    op::MESSAGE => "message record",
                    _ => "record",
                };
                // The framing is intact, so the next record can still be read.
                self.damage(at, what, reason);
            }
            pos = rec.end;
        }
    }

    fn finish(mut self) -> Built {
        let mut topics: Vec<TopicData> = Vec::new();
        let mut topic_ids: HashMap<String, u32> = HashMap::new();
        let mut channels: HashMap<u16, ChannelInfo> = HashMap::new();
        let mut ids: Vec<u16> = self.channels.keys().copied().collect();
        ids.sort_unstable();
        for id in ids {
            let c = &self.channels[&id];
            let (schema, schema_encoding) = self
                .schemas
                .get(&c.schema_id)
                .map_or((String::new(), String::new()), |s| {
                    (s.name.clone(), s.encoding.clone())
                });
            let t = *topic_ids.entry(c.topic.clone()).or_insert_with(|| {
                topics.push(TopicData {
                    name: c.topic.clone(),
                    schema: schema.clone(),
                    entries: Vec::new(),
                    by_log: Vec::new(),
                    best: Vec::new(),
                    max_point_age_ns: None,
                    decoded: AtomicU64::new(0),
                });
                topics.len() as u32 - 1
            });
            if let Some(&age) = self.max_age.get(&id) {
                let slot = &mut topics[t as usize].max_point_age_ns;
                *slot = Some(slot.unwrap_or(0).max(age));
            }
            channels.insert(
                id,
                ChannelInfo {
                    topic: t,
                    schema,
                    schema_encoding,
                    message_encoding: c.message_encoding.clone(),
                },
            );
        }
        let mut unknown: BTreeMap<u16, (u64, usize)> = BTreeMap::new();
        for r in self.raw.drain(..) {
            let Some(ch) = channels.get(&r.channel) else {
                let at = match r.loc {
                    Loc::Chunk { chunk, .. } => self.chunks[chunk as usize].offset,
                    Loc::Raw { offset } => offset,
                };
                unknown.entry(r.channel).or_insert((at, 0)).1 += 1;
                continue;
            };
            topics[ch.topic as usize].entries.push(IndexEntry {
                publish_time: r.publish_time,
                log_time: r.log_time,
                topic: ch.topic,
                channel: r.channel,
                loc: r.loc,
            });
        }
        for (id, (at, n)) in unknown {
            self.damage(
                at,
                "message record",
                format!("{n} message(s) on unknown channel {id}"),
            );
        }
        for t in &mut topics {
            // Stable sort: equal times keep write order.
            t.entries.sort_by_key(|e| (e.publish_time, e.log_time));
            let mut by_log: Vec<u32> = (0..t.entries.len() as u32).collect();
            by_log.sort_by_key(|&i| {
                (
                    t.entries[i as usize].log_time,
                    t.entries[i as usize].publish_time,
                )
            });
            let mut best = Vec::with_capacity(by_log.len());
            let mut cur: Option<u32> = None;
            for &i in &by_log {
                let newer = cur.is_none_or(|c| {
                    t.entries[i as usize].publish_time > t.entries[c as usize].publish_time
                });
                if newer {
                    cur = Some(i);
                }
                best.push(cur.unwrap_or(i));
            }
            t.by_log = by_log;
            t.best = best;
        }
        Built {
            topics,
            topic_ids,
            channels,
            chunks: self.chunks,
            metadata: self.metadata,
            damage: self.damage,
        }
    }
}

/// The index, built while the file is borrowed, before the map moves into the reader.
struct Built {
    topics: Vec<TopicData>,
    topic_ids: HashMap<String, u32>,
    channels: HashMap<u16, ChannelInfo>,
    chunks: Vec<ChunkRef>,
    metadata: Vec<MetadataRecord>,
    damage: Vec<Damage>,
}

// ---------------------------------------------------------------------------------------------
// Topic names

fn lidar_name(topic: &str) -> Option<&str> {
    topic
        .strip_prefix("/lidar_")
        .filter(|n| !n.is_empty() && !n.contains('/'))
}

fn radar_name(topic: &str) -> Option<&str> {
    topic
        .strip_prefix("/radar_")
        .filter(|n| !n.is_empty() && !n.contains('/'))
}

fn camera_name<'a>(topic: &'a str, suffix: &str) -> Option<&'a str> {
    topic
        .strip_prefix("/cam_")?
        .strip_suffix(suffix)
        .filter(|n| !n.is_empty() && !n.contains('/'))
}

impl LogReader {
    /// Opens a log; fails only when nothing in it is readable (e.g. not MCAP). Damage found
    /// while opening, and later while decoding, is listed by [`LogReader::damage`]. Chunk CRCs
    /// are checked when a chunk is first used.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        Self::open_impl(path.as_ref(), false)
    }

    /// Like [`LogReader::open`], but decompresses and CRC-checks every chunk now, so damaged
    /// chunks are left out of the index instead of failing later.
    pub fn open_verified(path: impl AsRef<Path>) -> Result<Self> {
        Self::open_impl(path.as_ref(), true)
    }

    /// Like [`LogReader::open_verified`], but any damage is an error (the first found).
    pub fn open_strict(path: impl AsRef<Path>) -> Result<Self> {
        let r = Self::open_verified(path)?;
        let first = lock(&r.damage).first().cloned();
        match first {
            Some(d) => Err(LogError::Damaged(d)),
            None => Ok(r),
        }
    }

    fn open_impl(path: &Path, verify: bool) -> Result<Self> {
        let io = |source| LogError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        if len < MAGIC.len() as u64 {
            return Err(LogError::NotMcap {
                path: path.to_path_buf(),
                reason: format!("file is {len} bytes long"),
            });
        }
        // SAFETY: the map is read-only and the writer never modifies a finished log in place (it
        // writes `<path>.tmp` and renames). A file truncated by another process while mapped
        // would fault; that is the usual memory-map caveat, documented in docs/log-format.md.
        let map = unsafe { Mmap::map(&file) }.map_err(io)?;
        if !map.starts_with(MAGIC) {
            return Err(LogError::NotMcap {
                path: path.to_path_buf(),
                reason: "no MCAP magic at the start".to_string(),
            });
        }
        let mut b = Builder {
            path,
            file: &map,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            chunks: Vec::new(),
            raw: Vec::new(),
            metadata: Vec::new(),
            damage: Vec::new(),
            max_age: HashMap::new(),
        };
        let source = match b.summary() {
            Some(s) if !s.chunk_indexes.is_empty() => {
                b.schemas.extend(s.schemas.iter().map(|(&id, x)| {
                    (
                        id,
                        fmt::Schema {
                            id,
                            name: x.name.clone(),
                            encoding: x.encoding.clone(),
                        },
                    )
                }));
                for c in &s.channels {
                    b.add_channel(fmt::Channel {
                        id: c.id,
                        schema_id: c.schema_id,
                        topic: c.topic.clone(),
                        message_encoding: c.message_encoding.clone(),
                    });
                }
                b.metadata_from(&s.metadata);
                if !verify && b.index_from_attachment(&s) {
                    IndexSource::Attachment
                } else {
                    b.scan_indexed_chunks(&s);
                    b.ages_from_attachment(&s);
                    IndexSource::ChunkScan
                }
            }
            _ => {
                b.linear();
                IndexSource::LinearScan
            }
        };
        let nothing = b.raw.is_empty() && b.metadata.is_empty() && b.channels.is_empty();
        if nothing && let Some(d) = b.damage.first() {
            return Err(LogError::Damaged(d.clone()));
        }
        let built = b.finish();
        Ok(LogReader {
            path: path.to_path_buf(),
            map,
            topics: built.topics,
            topic_ids: built.topic_ids,
            channels: built.channels,
            chunks: built.chunks,
            metadata: built.metadata,
            source,
            damage: Mutex::new(built.damage),
            cache: Mutex::new(VecDeque::new()),
            chunks_decompressed: AtomicU64::new(0),
            tf: OnceLock::new(),
        })
    }

    /// The log file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// How the index was built.
    pub fn index_source(&self) -> IndexSource {
        self.source
    }

    /// Every damaged or malformed record found so far (while opening and by later queries).
    pub fn damage(&self) -> Vec<Damage> {
        lock(&self.damage).clone()
    }

    /// Records damage (once) and turns it into an error.
    fn fail(&self, d: Damage) -> LogError {
        let mut g = lock(&self.damage);
        if !g.contains(&d) {
            g.push(d.clone());
        }
        LogError::Damaged(d)
    }

    // -----------------------------------------------------------------------------------------
    // Topics and metadata

    fn topic(&self, topic: &str) -> Option<&TopicData> {
        self.topic_ids.get(topic).map(|&i| &self.topics[i as usize])
    }

    /// All topics, sorted by name, with schema and message count.
    pub fn topics(&self) -> Vec<TopicInfo> {
        let mut v: Vec<TopicInfo> = self
            .topics
            .iter()
            .map(|t| TopicInfo {
                topic: t.name.clone(),
                schema: t.schema.clone(),
                message_count: t.entries.len(),
            })
            .collect();
        v.sort_by(|a, b| a.topic.cmp(&b.topic));
        v
    }

    /// Number of indexed messages on `topic` (0 if absent).
    pub fn message_count(&self, topic: &str) -> usize {
        self.topic(topic).map_or(0, |t| t.entries.len())
    }

    /// The time index of `topic`, sorted by capture time (ties: arrival, then write order).
    pub fn topic_index(&self, topic: &str) -> &[IndexEntry] {
        self.topic(topic).map_or(&[], |t| &t.entries)
    }

    fn names_by(&self, f: impl Fn(&str) -> Option<&str>) -> Vec<String> {
        let mut v: Vec<String> = self
            .topics
            .iter()
            .filter_map(|t| f(&t.name).map(str::to_string))
            .collect();
        v.sort();
        v.dedup();
        v
    }

    /// Camera names (from `/cam_<name>/image` and `/cam_<name>/camera_info`), sorted.
    pub fn cameras(&self) -> Vec<String> {
        self.names_by(|t| camera_name(t, "/image").or_else(|| camera_name(t, "/camera_info")))
    }

    /// LiDAR names (from `/lidar_<name>`), sorted.
    pub fn lidars(&self) -> Vec<String> {
        self.names_by(lidar_name)
    }

    /// Radar names (from `/radar_<name>`), sorted.
    pub fn radars(&self) -> Vec<String> {
        self.names_by(radar_name)
    }

    /// All metadata records, in file order.
    pub fn metadata(&self) -> &[MetadataRecord] {
        &self.metadata
    }

    /// The last metadata record called `name`.
    pub fn metadata_named(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata
            .iter()
            .rev()
            .find(|m| m.name == name)
            .map(|m| &m.map)
    }

    /// The topic of an index entry.
    pub fn topic_of(&self, e: &IndexEntry) -> &str {
        self.topics
            .get(e.topic as usize)
            .map_or("", |t| t.name.as_str())
    }

    /// Byte range in the file of the record holding the message (its chunk, or the message
    /// record itself when it is not in a chunk).
    pub fn record_range(&self, e: &IndexEntry) -> Range<u64> {
        match e.loc {
            Loc::Chunk { chunk, .. } => {
                let c = &self.chunks[chunk as usize];
                c.offset..c.offset + c.record_len
            }
            Loc::Raw { offset } => {
                let end =
                    fmt::record_at(&self.map, offset as usize).map_or(offset, |r| r.end as u64);
                offset..end
            }
        }
    }

    /// How many messages of `topic` have been decoded so far (payloads are decoded lazily).
    pub fn decoded_messages(&self, topic: &str) -> u64 {
        self.topic(topic)
            .map_or(0, |t| t.decoded.load(Ordering::Relaxed))
    }

    /// How many chunk decompressions queries have done so far.
    pub fn chunks_decompressed(&self) -> u64 {
        self.chunks_decompressed.load(Ordering::Relaxed)
    }

    // -----------------------------------------------------------------------------------------
    // Time queries on the index (no decoding)

    /// The message of `topic` whose capture time is closest to `t`; on a tie, the earlier one.
    pub fn closest(&self, topic: &str, t: Nanos) -> Option<IndexEntry> {
        let e = self.topic_index(topic);
        let i = e.partition_point(|x| x.publish_time < t);
        let after = e.get(i);
        // The first of the entries sharing the latest capture time before t.
        let before = i.checked_sub(1).map(|j| {
            let p = e[j].publish_time;
            &e[e.partition_point(|x| x.publish_time < p)]
        });
        match (before, after) {
            (Some(b), Some(a)) => Some(if a.publish_time - t < t - b.publish_time {
                *a
            } else {
                *b
            }),
            (b, a) => b.or(a).copied(),
        }
    }

    /// Among the messages of `topic` that had arrived by `log_time` (`log_time <=` it), the one
    /// with the newest capture time (on a tie, the first to arrive). A late-arriving old message
    /// is not visible before its own `log_time`.
    pub fn latest_arrived(&self, topic: &str, log_time: Nanos) -> Option<IndexEntry> {
        let t = self.topic(topic)?;
        let k = t
            .by_log
            .partition_point(|&i| t.entries[i as usize].log_time <= log_time);
        let best = *t.best.get(k.checked_sub(1)?)?;
        t.entries.get(best as usize).copied()
    }

    /// Like [`LogReader::latest_arrived`], among the messages captured no later than
    /// `capture_bound`: the newest capture `<= capture_bound` that had arrived by `log_time`.
    /// An on-vehicle assembler working cycle by cycle uses it to take cycle `k`'s data if it
    /// has arrived and an older one (stale) if not, never the next cycle's.
    pub fn latest_arrived_captured_by(
        &self,
        topic: &str,
        log_time: Nanos,
        capture_bound: Nanos,
    ) -> Option<IndexEntry> {
        let e = self.topic_index(topic);
        let end = e.partition_point(|x| x.publish_time <= capture_bound);
        // Entries are in capture order; the first arrived one walking back is the newest.
        e[..end]
            .iter()
            .rev()
            .find(|x| x.log_time <= log_time)
            .copied()
    }

    // -----------------------------------------------------------------------------------------
    // Payloads

    fn chunk_data(&self, idx: u32) -> std::result::Result<Arc<Vec<u8>>, Damage> {
        {
            let mut cache = lock(&self.cache);
            if let Some(pos) = cache.iter().position(|(i, _)| *i == idx) {
                let hit = cache.remove(pos);
                if let Some(hit) = hit {
                    let data = hit.1.clone();
                    cache.push_front(hit);
                    return Ok(data);
                }
            }
        }
        let Some(c) = self.chunks.get(idx as usize) else {
            return Err(Damage::new(
                &self.path,
                0,
                "chunk",
                format!("no chunk #{idx}"),
            ));
        };
        // Decompress outside the lock so other threads keep reading cached chunks.
        let data = fmt::decompress(&self.map, c)
            .map(Arc::new)
            .map_err(|reason| Damage::new(&self.path, c.offset, "chunk", reason))?;
        self.chunks_decompressed.fetch_add(1, Ordering::Relaxed);
        let mut cache = lock(&self.cache);
        cache.push_front((idx, data.clone()));
        cache.truncate(CHUNK_CACHE);
        Ok(data)
    }

    fn what(&self, e: &IndexEntry) -> (u64, String) {
        let topic = self.topic_of(e);
        match e.loc {
            Loc::Chunk { chunk, offset } => (
                self.chunks.get(chunk as usize).map_or(0, |c| c.offset),
                format!("message on {topic} (offset {offset} in the chunk)"),
            ),
            Loc::Raw { offset } => (offset, format!("message on {topic}")),
        }
    }

    fn damage_at(&self, e: &IndexEntry, reason: impl Into<String>) -> LogError {
        let (offset, what) = self.what(e);
        self.fail(Damage::new(&self.path, offset, what, reason))
    }

    /// Runs `f` on the message's payload bytes.
    fn with_payload<T>(&self, e: &IndexEntry, f: impl FnOnce(&[u8]) -> T) -> Result<T> {
        let check =
            |rec: fmt::PResult<fmt::Rec<'_>>| -> fmt::PResult<(fmt::MessageHeader, usize, usize)> {
                let rec = rec?;
                if rec.opcode != op::MESSAGE {
                    return Err(format!(
                        "expected a message record, found opcode {:#04x}",
                        rec.opcode
                    ));
                }
                let (h, payload) = fmt::message(rec.body)?;
                let start = rec.end - payload.len();
                Ok((h, start, rec.end))
            };
        let run = |buf: &[u8], offset: u64| -> Result<T> {
            let offset = usize::try_from(offset).unwrap_or(usize::MAX);
            let (h, start, end) =
                check(fmt::record_at(buf, offset)).map_err(|r| self.damage_at(e, r))?;
            if h.channel_id != e.channel || h.log_time != e.log_time {
                return Err(self.damage_at(e, "index points at a different message"));
            }
            Ok(f(&buf[start..end]))
        };
        match e.loc {
            Loc::Chunk { chunk, offset } => {
                let data = self.chunk_data(chunk).map_err(|d| self.fail(d))?;
                run(&data, offset)
            }
            Loc::Raw { offset } => run(&self.map, offset),
        }
    }

    /// The raw payload bytes of a message.
    pub fn payload(&self, e: &IndexEntry) -> Result<Vec<u8>> {
        self.with_payload(e, <[u8]>::to_vec)
    }

    /// Decodes any protobuf message (e.g. a topic this crate has no query for).
    pub fn decode<M: prost::Message + Default>(&self, e: &IndexEntry) -> Result<M> {
        let ch = self.channels.get(&e.channel);
        if let Some(ch) = ch
            && (ch.message_encoding != "protobuf"
                || !(ch.schema_encoding.is_empty() || ch.schema_encoding == "protobuf"))
        {
            let reason = format!(
                "message encoding {:?} / schema encoding {:?}, expected protobuf",
                ch.message_encoding, ch.schema_encoding
            );
            return Err(self.damage_at(e, reason));
        }
        let res = self.with_payload(e, |b| M::decode(b))?;
        if let Some(t) = self.topics.get(e.topic as usize) {
            t.decoded.fetch_add(1, Ordering::Relaxed);
        }
        res.map_err(|err| self.damage_at(e, format!("protobuf decode failed: {err}")))
    }

    fn decode_as<M: prost::Message + Default>(
        &self,
        e: &IndexEntry,
        schema_name: &str,
    ) -> Result<M> {
        if let Some(ch) = self.channels.get(&e.channel)
            && ch.schema != schema_name
        {
            let reason = format!("schema {:?}, expected {schema_name:?}", ch.schema);
            return Err(self.damage_at(e, reason));
        }
        self.decode(e)
    }

    fn wrong_topic(&self, e: &IndexEntry, expected: &'static str) -> LogError {
        LogError::WrongTopic {
            path: self.path.clone(),
            topic: self.topic_of(e).to_string(),
            expected,
        }
    }

    fn decoded<T>(
        &self,
        e: &IndexEntry,
        r: std::result::Result<T, codec::CodecError>,
    ) -> Result<T> {
        r.map_err(|err| self.damage_at(e, err.to_string()))
    }

    // -----------------------------------------------------------------------------------------
    // LiDAR

    /// The sweeps of LiDAR `name`, by capture time `T_L`.
    pub fn lidar_sweeps(&self, name: &str) -> &[IndexEntry] {
        self.topic_index(&names::lidar_topic(name))
    }

    /// Decodes one LiDAR sweep.
    pub fn lidar_sweep(&self, e: &IndexEntry) -> Result<LidarSweep> {
        let Some(name) = lidar_name(self.topic_of(e)) else {
            return Err(self.wrong_topic(e, "LiDAR"));
        };
        let pc: PointCloud = self.decode_as(e, schema::POINT_CLOUD)?;
        self.decoded(e, codec::decode_lidar(name, &pc))
    }

    /// The sweep of LiDAR `name` whose `T_L` is closest to `t`.
    pub fn lidar_sweep_closest(&self, name: &str, t: Nanos) -> Result<Option<LidarSweep>> {
        self.closest(&names::lidar_topic(name), t)
            .map(|e| self.lidar_sweep(&e))
            .transpose()
    }

    // -----------------------------------------------------------------------------------------
    // Radar

    /// The scans of radar `name`, by scan time `T_R`.
    pub fn radar_scans(&self, name: &str) -> &[IndexEntry] {
        self.topic_index(&names::radar_topic(name))
    }

    /// Decodes one radar scan.
    pub fn radar_scan(&self, e: &IndexEntry) -> Result<RadarScan> {
        let Some(name) = radar_name(self.topic_of(e)) else {
            return Err(self.wrong_topic(e, "radar"));
        };
        let pc: PointCloud = self.decode_as(e, schema::POINT_CLOUD)?;
        self.decoded(e, codec::decode_radar(name, &pc))
    }

    /// Every radar point whose own capture time `T_R + t` lies in `[t0, t1]`, from the radars
    /// named (all radars if `radars` is empty). Points are filtered one by one, not by scan, so
    /// a window may take part of a scan. Order: by radar as given (or sorted), then scan
    /// capture time, then point order. Points with a non-finite `t` have no time and are left
    /// out; other NaN values pass through.
    pub fn radar_points_in(
        &self,
        radars: &[&str],
        t0: Nanos,
        t1: Nanos,
    ) -> Result<Vec<TimedRadarPoint>> {
        let all;
        let list: Vec<&str> = if radars.is_empty() {
            all = self.radars();
            all.iter().map(String::as_str).collect()
        } else {
            radars.to_vec()
        };
        // Candidate scans of every radar, decoded in file order so that each chunk is
        // decompressed once even when the window spans more chunks than the cache holds.
        let mut todo: Vec<(usize, IndexEntry)> = Vec::new();
        let mut radar_names: Vec<Arc<str>> = Vec::new();
        for name in list {
            let Some(topic) = self.topic(&names::radar_topic(name)) else {
                continue;
            };
            radar_names.push(Arc::from(name));
            let span = topic.max_point_age_ns.unwrap_or(DEFAULT_MAX_SCAN_SPAN_NS);
            // Every point is at or before its scan time: scans before t0 hold nothing in the
            // window, scans later than t1 + span neither.
            let e = &topic.entries;
            let lo = e.partition_point(|x| x.publish_time < t0);
            let hi = e.partition_point(|x| x.publish_time <= t1.saturating_add(span));
            todo.extend(
                e[lo..hi.max(lo)]
                    .iter()
                    .map(|x| (radar_names.len() - 1, *x)),
            );
        }
        let order = |l: &Loc| match *l {
            Loc::Chunk { chunk, offset } => (0, chunk as u64, offset),
            Loc::Raw { offset } => (1, offset, 0),
        };
        let mut by_file: Vec<usize> = (0..todo.len()).collect();
        by_file.sort_by_key(|&i| order(&todo[i].1.loc));
        let mut scans: Vec<Option<RadarScan>> = vec![None; todo.len()];
        for i in by_file {
            scans[i] = Some(self.radar_scan(&todo[i].1)?);
        }
        let mut out = Vec::new();
        for ((radar, _), scan) in todo.iter().zip(scans) {
            let Some(scan) = scan else { continue };
            for p in &scan.points {
                if !p.t.is_finite() {
                    continue;
                }
                let ti = scan.t_r as i128 + (p.t as f64 * 1e9).round() as i128;
                if ti >= t0 as i128 && ti <= t1 as i128 {
                    out.push(TimedRadarPoint {
                        radar: radar_names[*radar].clone(),
                        t: ti as Nanos,
                        point: *p,
                    });
                }
            }
        }
        Ok(out)
    }

    // -----------------------------------------------------------------------------------------
    // Cameras

    /// The frames of camera `name`, by capture time `T_C`.
    pub fn camera_frames(&self, name: &str) -> &[IndexEntry] {
        self.topic_index(&names::camera_image_topic(name))
    }

    /// Decodes one camera frame.
    pub fn camera_frame(&self, e: &IndexEntry) -> Result<CameraFrame> {
        let Some(name) = camera_name(self.topic_of(e), "/image") else {
            return Err(self.wrong_topic(e, "camera image"));
        };
        let img: CompressedImage = self.decode_as(e, schema::COMPRESSED_IMAGE)?;
        self.decoded(e, codec::decode_camera_frame(name, &img))
    }

    /// The frame of camera `name` whose `T_C` is closest to `t` (on a tie, the earlier one).
    pub fn closest_camera_frame(&self, name: &str, t: Nanos) -> Result<Option<CameraFrame>> {
        self.closest(&names::camera_image_topic(name), t)
            .map(|e| self.camera_frame(&e))
            .transpose()
    }

    /// Camera `name`'s intrinsics (its newest calibration message) with the rolling-shutter
    /// timing of the `stalefusion.camera.<name>` metadata (0 when the record is absent:
    /// a global-shutter camera).
    pub fn camera_info(&self, name: &str) -> Result<Option<CameraInfo>> {
        let Some(e) = self
            .topic_index(&names::camera_info_topic(name))
            .last()
            .copied()
        else {
            return Ok(None);
        };
        let meta_name = camera_metadata_name(name);
        let (mut row_time_s, mut exposure_s) = (0.0, 0.0);
        if let Some(rec) = self.metadata.iter().rev().find(|m| m.name == meta_name) {
            for (key, slot) in [
                ("row_time_s", &mut row_time_s),
                ("exposure_s", &mut exposure_s),
            ] {
                let Some(v) = rec.map.get(key) else { continue };
                match v.trim().parse::<f64>() {
                    Ok(x) if x.is_finite() && x >= 0.0 => *slot = x,
                    _ => {
                        let what = format!("metadata record {meta_name:?}");
                        let reason = format!("{key} = {v:?} is not a non-negative number");
                        return Err(self.fail(Damage::new(&self.path, rec.offset, what, reason)));
                    }
                }
            }
        }
        let cal: CameraCalibration = self.decode_as(&e, schema::CAMERA_CALIBRATION)?;
        self.decoded(
            &e,
            codec::decode_camera_info(name, &cal, row_time_s, exposure_s),
        )
        .map(Some)
    }

    // -----------------------------------------------------------------------------------------
    // Transforms

    /// Decodes one `/tf` message.
    pub fn transform(&self, e: &IndexEntry) -> Result<Transform> {
        if self.topic_of(e) != names::TF {
            return Err(self.wrong_topic(e, "/tf"));
        }
        let ft: FrameTransform = self.decode_as(e, schema::FRAME_TRANSFORM)?;
        self.decoded(e, codec::decode_transform(&ft))
    }

    fn tf(&self) -> &TfCache {
        self.tf.get_or_init(|| {
            let mut ego = Vec::new();
            let mut extrinsics = BTreeMap::new();
            for e in self.topic_index(names::TF) {
                // Unreadable transforms are skipped here; `transform` recorded them in damage().
                let Ok(tf) = self.transform(e) else { continue };
                if tf.parent == names::WORLD && tf.child == names::EGO {
                    ego.push((tf.t, tf.pose));
                } else if tf.parent == names::EGO {
                    // Entries are in capture order: the newest extrinsic wins.
                    extrinsics.insert(tf.child, tf.pose);
                }
            }
            TfCache {
                ego: PoseTrack::from_samples(ego),
                extrinsics,
            }
        })
    }

    /// The ego trajectory `world <- ego` from `/tf` (decoded once, then cached). Unreadable
    /// transforms are skipped and listed in [`LogReader::damage`].
    pub fn ego_track(&self) -> &PoseTrack {
        &self.tf().ego
    }

    /// The static extrinsic `ego <- frame` (e.g. `lidar_top`, `cam_front`), if logged.
    pub fn extrinsic(&self, frame: &str) -> Option<Pose> {
        self.tf().extrinsics.get(frame).copied()
    }

    /// All static extrinsics `ego <- frame`, by frame id.
    pub fn extrinsics(&self) -> &BTreeMap<String, Pose> {
        &self.tf().extrinsics
    }

    // -----------------------------------------------------------------------------------------
    // Labels

    /// The label sets, by label time.
    pub fn labels(&self) -> &[IndexEntry] {
        self.topic_index(names::LABELS)
    }

    /// Decodes one label set.
    pub fn label_set(&self, e: &IndexEntry) -> Result<LabelSet> {
        if self.topic_of(e) != names::LABELS {
            return Err(self.wrong_topic(e, "/labels"));
        }
        let su: SceneUpdate = self.decode_as(e, schema::SCENE_UPDATE)?;
        self.decoded(e, codec::decode_labels(&su, e.publish_time))
    }

    /// The label set whose time is closest to `t` (on a tie, the earlier one).
    pub fn labels_closest(&self, t: Nanos) -> Result<Option<LabelSet>> {
        self.closest(names::LABELS, t)
            .map(|e| self.label_set(&e))
            .transpose()
    }
}
