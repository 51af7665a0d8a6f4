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
//!
//! Files: `index` builds the index (all three ways); this module holds the reader, opening
//! and the generic queries by topic and time; `queries` holds the typed queries, one block
//! per message kind.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fs::File;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};

use memmap2::Mmap;
use stalefusion_geom::{Nanos, Pose, PoseTrack};

use crate::codec::{self};
use crate::error::{Damage, LogError, Result};
use crate::mcapfmt::{self as fmt, ChunkRef, MAGIC, op};
use crate::types::RadarPoint;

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

mod index;
mod queries;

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
        // writes a `.tmp` file beside it and renames). A file truncated by another process while mapped
        // would fault; that is the usual memory-map caveat, documented in docs/log-format.md.
        let map = unsafe { Mmap::map(&file) }.map_err(io)?;
        if !map.starts_with(MAGIC) {
            return Err(LogError::NotMcap {
                path: path.to_path_buf(),
                reason: "no MCAP magic at the start".to_string(),
            });
        }
        let (source, built) = index::build(path, &map, verify)?;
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

    /// The primary LiDAR the segment metadata names (`primary_lidar`), if it names one.
    pub fn primary_lidar(&self) -> Option<&str> {
        self.metadata_named("stalefusion.segment")
            .and_then(|m| m.get("primary_lidar"))
            .map(String::as_str)
    }

    /// Whether the messages' `log_time`s are arrival times, as a vehicle saw them. A log
    /// converted from a dataset that has capture times only says it has none with the
    /// segment metadata `arrival_times = none` (its `log_time` then copies `publish_time`).
    pub fn has_arrival_times(&self) -> bool {
        self.metadata_named("stalefusion.segment")
            .and_then(|m| m.get("arrival_times"))
            .is_none_or(|v| v != "none")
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
}
