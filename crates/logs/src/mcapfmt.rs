//! The MCAP records the reader needs: a damage-tolerant envelope of our own, record bodies
//! parsed by the `mcap` crate.
//!
//! Why not the `mcap` crate's readers: the reader must report the byte offset of every damaged
//! record, keep going past damage, decompress chunks lazily out of a memory map, and never panic
//! on arbitrary bytes. So the framing ([`record_at`]: opcode, length, bounds), the footer's
//! place, chunk decompression with its size cap and CRC, and the offsets stay here, and each
//! record *body* is handed to [`mcap::parse_record`] (as rerun's `re_mcap` does). One body is
//! still parsed here: the attachment, whose parser in `mcap` 0.26 slices `body.len() - 4`
//! before checking the length and so panics on a short attachment body (a truncated or
//! corrupt file); ours checks every length. Every function returns `Err(reason)` instead of
//! panicking; the caller attaches the file and offset.

use std::collections::BTreeMap;
use std::io::Read;

use mcap::records::Record;

/// MCAP magic bytes, at the start and end of a file.
pub const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// Record opcodes (MCAP spec).
pub mod op {
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const MESSAGE_INDEX: u8 = 0x07;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const ATTACHMENT: u8 = 0x09;
    pub const ATTACHMENT_INDEX: u8 = 0x0A;
    pub const METADATA: u8 = 0x0C;
    pub const METADATA_INDEX: u8 = 0x0D;
}

/// Size of the footer record (opcode, length, 8 + 8 + 4 bytes of body).
pub const FOOTER_RECORD_LEN: usize = 1 + 8 + 20;

/// Decompressed chunks larger than this are refused (a corrupt size field must not make the
/// reader allocate without bound). Chunks are ~1 MiB; one message may be larger.
pub const MAX_CHUNK_SIZE: u64 = 1 << 30;

pub type PResult<T> = Result<T, String>;

/// A cursor over a body of bytes; every read is bounds-checked (the attachment record and the
/// writer's index attachment).
pub struct Cur<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Cur<'a> {
    pub fn new(buf: &'a [u8]) -> Self {
        Self { buf, pos: 0 }
    }

    pub fn pos(&self) -> usize {
        self.pos
    }

    pub fn bytes(&mut self, n: u64) -> PResult<&'a [u8]> {
        let left = self.buf.len() - self.pos;
        if n > left as u64 {
            return Err(format!(
                "field of {n} bytes overruns the record ({left} bytes left)"
            ));
        }
        let s = &self.buf[self.pos..self.pos + n as usize];
        self.pos += n as usize;
        Ok(s)
    }

    fn array<const N: usize>(&mut self) -> PResult<[u8; N]> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.bytes(N as u64)?);
        Ok(a)
    }

    pub fn u16(&mut self) -> PResult<u16> {
        Ok(u16::from_le_bytes(self.array()?))
    }

    pub fn u32(&mut self) -> PResult<u32> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    pub fn u64(&mut self) -> PResult<u64> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    pub fn string(&mut self) -> PResult<String> {
        let n = self.u32()?;
        let b = self.bytes(n as u64)?;
        String::from_utf8(b.to_vec()).map_err(|_| "string is not UTF-8".to_string())
    }
}

/// A record body parsed by the `mcap` crate; `what` names the record in the error.
fn parse<'a>(opcode: u8, body: &'a [u8], what: &str) -> PResult<Record<'a>> {
    mcap::parse_record(opcode, body).map_err(|e| format!("{what} record: {e}"))
}

/// Where `part`, a slice of `body` (the parser borrows record data), starts in `body`.
fn offset_in(body: &[u8], part: &[u8]) -> PResult<usize> {
    let start = (part.as_ptr() as usize).wrapping_sub(body.as_ptr() as usize);
    if start <= body.len() && part.len() <= body.len() - start {
        Ok(start)
    } else {
        Err("record data not borrowed from the record".to_string())
    }
}

/// One record: where it starts, its opcode and body.
#[derive(Debug, Clone, Copy)]
pub struct Rec<'a> {
    pub opcode: u8,
    pub body: &'a [u8],
    /// Offset just past the record.
    pub end: usize,
}

/// The record starting at `offset` of `buf`.
pub fn record_at(buf: &[u8], offset: usize) -> PResult<Rec<'_>> {
    if offset.checked_add(9).is_none_or(|e| e > buf.len()) {
        return Err("record header cut off (file truncated?)".to_string());
    }
    let opcode = buf[offset];
    let mut len = [0u8; 8];
    len.copy_from_slice(&buf[offset + 1..offset + 9]);
    let len = u64::from_le_bytes(len);
    let left = (buf.len() - offset - 9) as u64;
    if len > left {
        return Err(format!(
            "record (opcode {opcode:#04x}) of {len} bytes extends past the end ({left} bytes left; file truncated?)"
        ));
    }
    let end = offset + 9 + len as usize;
    Ok(Rec {
        opcode,
        body: &buf[offset + 9..end],
        end,
    })
}

/// The record at `offset`, which must have opcode `want`.
pub fn record_of(buf: &[u8], offset: u64, want: u8) -> PResult<Rec<'_>> {
    let offset = usize::try_from(offset).map_err(|_| "offset out of range".to_string())?;
    let r = record_at(buf, offset)?;
    if r.opcode != want {
        return Err(format!(
            "expected record opcode {want:#04x}, found {:#04x}",
            r.opcode
        ));
    }
    Ok(r)
}

pub struct Schema {
    pub id: u16,
    pub name: String,
    pub encoding: String,
}

pub fn schema(body: &[u8]) -> PResult<Schema> {
    match parse(op::SCHEMA, body, "schema")? {
        Record::Schema { header, .. } => Ok(Schema {
            id: header.id,
            name: header.name,
            encoding: header.encoding,
        }),
        _ => Err("not a schema record".to_string()),
    }
}

pub struct Channel {
    pub id: u16,
    pub schema_id: u16,
    pub topic: String,
    pub message_encoding: String,
}

pub fn channel(body: &[u8]) -> PResult<Channel> {
    match parse(op::CHANNEL, body, "channel")? {
        Record::Channel(c) => Ok(Channel {
            id: c.id,
            schema_id: c.schema_id,
            topic: c.topic,
            message_encoding: c.message_encoding,
        }),
        _ => Err("not a channel record".to_string()),
    }
}

#[derive(Debug, Clone, Copy)]
pub struct MessageHeader {
    pub channel_id: u16,
    pub log_time: u64,
    pub publish_time: u64,
}

/// A message record body: header and payload.
pub fn message(body: &[u8]) -> PResult<(MessageHeader, &[u8])> {
    match parse(op::MESSAGE, body, "message")? {
        Record::Message { header, data } => {
            let h = MessageHeader {
                channel_id: header.channel_id,
                log_time: header.log_time,
                publish_time: header.publish_time,
            };
            Ok((h, &body[offset_in(body, &data)?..]))
        }
        _ => Err("not a message record".to_string()),
    }
}

/// Compression of a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    None,
    Zstd,
    Lz4,
}

/// A chunk record, located in the file.
#[derive(Debug, Clone, Copy)]
pub struct ChunkRef {
    /// Offset of the chunk record.
    pub offset: u64,
    /// Length of the whole record.
    pub record_len: u64,
    /// Range of the compressed records in the file.
    pub data_start: usize,
    pub data_len: usize,
    pub uncompressed_size: u64,
    pub uncompressed_crc: u32,
    pub compression: Compression,
}

/// Parses the chunk record at `offset` (a record already framed by the caller as `rec`).
pub fn chunk(offset: u64, rec: &Rec<'_>) -> PResult<ChunkRef> {
    let Record::Chunk { header, data } = parse(op::CHUNK, rec.body, "chunk")? else {
        return Err("not a chunk record".to_string());
    };
    let compression = match header.compression.as_str() {
        "" => Compression::None,
        "zstd" => Compression::Zstd,
        "lz4" => Compression::Lz4,
        other => return Err(format!("unsupported chunk compression {other:?}")),
    };
    let body_start = offset_in(rec.body, &data)?;
    let (n, uncompressed_size, uncompressed_crc) = (
        data.len(),
        header.uncompressed_size,
        header.uncompressed_crc,
    );
    if uncompressed_size > MAX_CHUNK_SIZE {
        return Err(format!(
            "uncompressed chunk size {uncompressed_size} is implausible"
        ));
    }
    Ok(ChunkRef {
        offset,
        record_len: (rec.end as u64).saturating_sub(offset),
        data_start: offset as usize + 9 + body_start,
        data_len: n,
        uncompressed_size,
        uncompressed_crc,
        compression,
    })
}

/// Decompresses a chunk's records and checks their CRC.
pub fn decompress(file: &[u8], c: &ChunkRef) -> PResult<Vec<u8>> {
    let data = file
        .get(c.data_start..c.data_start.saturating_add(c.data_len))
        .ok_or_else(|| "chunk data outside the file".to_string())?;
    let want = c.uncompressed_size;
    // Read at most one byte more than declared, so a lying size field is caught, not obeyed.
    let mut out = Vec::with_capacity(want.min(64 << 20) as usize);
    let res = match c.compression {
        Compression::None => {
            out.extend_from_slice(data);
            Ok(())
        }
        Compression::Zstd => zstd::stream::read::Decoder::with_buffer(data)
            .and_then(|d| d.take(want + 1).read_to_end(&mut out).map(|_| ())),
        Compression::Lz4 => {
            lz4::Decoder::new(data).and_then(|d| d.take(want + 1).read_to_end(&mut out).map(|_| ()))
        }
    };
    res.map_err(|e| format!("decompression failed: {e}"))?;
    if out.len() as u64 != want {
        return Err(format!(
            "decompressed to {} bytes, header says {want}",
            out.len()
        ));
    }
    if c.uncompressed_crc != 0 {
        let crc = crc32fast::hash(&out);
        if crc != c.uncompressed_crc {
            return Err(format!(
                "CRC mismatch (stored {:08x}, computed {crc:08x})",
                c.uncompressed_crc
            ));
        }
    }
    Ok(out)
}

pub struct Footer {
    pub summary_start: u64,
    pub summary_crc: u32,
}

/// The footer, if the file ends with one followed by the magic.
pub fn footer(file: &[u8]) -> PResult<Footer> {
    if file.len() < MAGIC.len() * 2 + FOOTER_RECORD_LEN {
        return Err("file too short for a footer".to_string());
    }
    if !file.ends_with(MAGIC) {
        return Err("no end magic (file truncated?)".to_string());
    }
    let at = file.len() - MAGIC.len() - FOOTER_RECORD_LEN;
    let r = record_of(file, at as u64, op::FOOTER)?;
    if r.end != file.len() - MAGIC.len() {
        return Err("footer record has the wrong length".to_string());
    }
    match parse(op::FOOTER, r.body, "footer")? {
        Record::Footer(f) => Ok(Footer {
            summary_start: f.summary_start,
            summary_crc: f.summary_crc,
        }),
        _ => Err("not a footer record".to_string()),
    }
}

pub struct ChunkIndex {
    pub chunk_start_offset: u64,
    pub chunk_length: u64,
    pub message_index_offsets: Vec<(u16, u64)>,
}

pub fn chunk_index(body: &[u8]) -> PResult<ChunkIndex> {
    match parse(op::CHUNK_INDEX, body, "chunk index")? {
        Record::ChunkIndex(ci) => Ok(ChunkIndex {
            chunk_start_offset: ci.chunk_start_offset,
            chunk_length: ci.chunk_length,
            message_index_offsets: ci.message_index_offsets.into_iter().collect(),
        }),
        _ => Err("not a chunk index record".to_string()),
    }
}

/// A message index record: channel and `(log_time, offset in the decompressed chunk)` pairs.
pub fn message_index(body: &[u8]) -> PResult<(u16, Vec<(u64, u64)>)> {
    match parse(op::MESSAGE_INDEX, body, "message index")? {
        Record::MessageIndex(mi) => Ok((
            mi.channel_id,
            mi.records.iter().map(|e| (e.log_time, e.offset)).collect(),
        )),
        _ => Err("not a message index record".to_string()),
    }
}

pub struct OffsetIndex {
    pub offset: u64,
    pub name: String,
}

/// An attachment index: offset, name.
pub fn attachment_index(body: &[u8]) -> PResult<OffsetIndex> {
    match parse(op::ATTACHMENT_INDEX, body, "attachment index")? {
        Record::AttachmentIndex(ai) => Ok(OffsetIndex {
            offset: ai.offset,
            name: ai.name,
        }),
        _ => Err("not an attachment index record".to_string()),
    }
}

/// A metadata index: offset, name.
pub fn metadata_index(body: &[u8]) -> PResult<OffsetIndex> {
    match parse(op::METADATA_INDEX, body, "metadata index")? {
        Record::MetadataIndex(mi) => Ok(OffsetIndex {
            offset: mi.offset,
            name: mi.name,
        }),
        _ => Err("not a metadata index record".to_string()),
    }
}

/// A metadata record: name and map.
pub fn metadata(body: &[u8]) -> PResult<(String, BTreeMap<String, String>)> {
    match parse(op::METADATA, body, "metadata")? {
        Record::Metadata(m) => Ok((m.name, m.metadata)),
        _ => Err("not a metadata record".to_string()),
    }
}

/// An attachment record: name and data, CRC-checked when it has a CRC.
pub fn attachment(body: &[u8]) -> PResult<(String, &[u8])> {
    let mut c = Cur::new(body);
    let _log_time = c.u64()?;
    let _create_time = c.u64()?;
    let name = c.string()?;
    let _media_type = c.string()?;
    let n = c.u64()?;
    let data = c.bytes(n)?;
    let covered = c.pos();
    let crc = c.u32()?;
    if crc != 0 {
        let computed = crc32fast::hash(&body[..covered]);
        if computed != crc {
            return Err(format!(
                "attachment CRC mismatch (stored {crc:08x}, computed {computed:08x})"
            ));
        }
    }
    Ok((name, data))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn framing_rejects_overruns_without_panicking() {
        let mut buf = vec![op::MESSAGE];
        buf.extend_from_slice(&100u64.to_le_bytes());
        buf.extend_from_slice(&[0; 10]);
        assert!(record_at(&buf, 0).unwrap_err().contains("past the end"));
        assert!(record_at(&buf, 15).is_err());
        assert!(record_at(&buf, usize::MAX).is_err());
        let mut c = Cur::new(&[1, 0, 0, 0]);
        assert!(c.string().is_err());
        let mut c = Cur::new(&[0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff]);
        assert!(c.u64().is_ok());
        assert!(c.bytes(u64::MAX).is_err());
        // Short bodies are errors from the `mcap` parser too, never panics.
        for opcode in [
            op::FOOTER,
            op::SCHEMA,
            op::CHANNEL,
            op::MESSAGE,
            op::CHUNK,
            op::MESSAGE_INDEX,
            op::CHUNK_INDEX,
            op::ATTACHMENT_INDEX,
            op::METADATA,
            op::METADATA_INDEX,
        ] {
            for len in 0..40 {
                let body = vec![0xffu8; len];
                let _ = parse(opcode, &body, "test");
            }
        }
        assert!(attachment(&[0u8; 30]).is_err());
    }
}
