//! Building the index while the file is borrowed: from the summary and the writer's index
//! attachment, by scanning the indexed chunks, or by a linear scan of a damaged file.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::atomic::AtomicU64;

use crate::error::{Damage, LogError, Result};
use crate::fastindex;
use crate::mcapfmt::{self as fmt, ChunkRef, MAGIC, op};

use super::*;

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
pub(super) struct Built {
    pub(super) topics: Vec<TopicData>,
    pub(super) topic_ids: HashMap<String, u32>,
    pub(super) channels: HashMap<u16, ChannelInfo>,
    pub(super) chunks: Vec<ChunkRef>,
    pub(super) metadata: Vec<MetadataRecord>,
    pub(super) damage: Vec<Damage>,
}

/// Builds the index of the mapped log `file` (see the [module docs](super)); `verify` scans
/// and CRC-checks every chunk even where the writer's index attachment would do. Fails only
/// when nothing in the file is readable.
pub(super) fn build(path: &Path, file: &[u8], verify: bool) -> Result<(IndexSource, Built)> {
    let mut b = Builder {
        path,
        file,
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
    Ok((source, b.finish()))
}
