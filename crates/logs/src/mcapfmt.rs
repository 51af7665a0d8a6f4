//! A small, bounds-checked parser for the MCAP records the reader needs.
//!
//! Why not the `mcap` crate's readers: the reader must report the byte offset of every damaged
//! record, keep going past damage, decompress chunks lazily out of a memory map, and never panic
//! on arbitrary bytes. Every function here returns `Err(reason)` instead of panicking; the
//! caller attaches the file and offset. (The writer does use the `mcap` crate.)

use std::collections::BTreeMap;
use std::io::Read;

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

/// A cursor over a record body; every read is bounds-checked.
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

    pub fn string_map(&mut self) -> PResult<BTreeMap<String, String>> {
        let n = self.u32()?;
        let mut inner = Cur::new(self.bytes(n as u64)?);
        let mut map = BTreeMap::new();
        while inner.pos < inner.buf.len() {
            let k = inner.string()?;
            let v = inner.string()?;
            map.insert(k, v);
        }
        Ok(map)
    }

    pub fn rest(&mut self) -> &'a [u8] {
        let s = &self.buf[self.pos..];
        self.pos = self.buf.len();
        s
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
    let mut c = Cur::new(body);
    Ok(Schema {
        id: c.u16()?,
        name: c.string()?,
        encoding: c.string()?,
    })
}

pub struct Channel {
    pub id: u16,
    pub schema_id: u16,
    pub topic: String,
    pub message_encoding: String,
}

pub fn channel(body: &[u8]) -> PResult<Channel> {
    let mut c = Cur::new(body);
    let ch = Channel {
        id: c.u16()?,
        schema_id: c.u16()?,
        topic: c.string()?,
        message_encoding: c.string()?,
    };
    c.string_map()?;
    Ok(ch)
}

#[derive(Debug, Clone, Copy)]
pub struct MessageHeader {
    pub channel_id: u16,
    pub log_time: u64,
    pub publish_time: u64,
}

/// A message record body: header and payload.
pub fn message(body: &[u8]) -> PResult<(MessageHeader, &[u8])> {
    let mut c = Cur::new(body);
    let channel_id = c.u16()?;
    let _sequence = c.u32()?;
    let h = MessageHeader {
        channel_id,
        log_time: c.u64()?,
        publish_time: c.u64()?,
    };
    Ok((h, c.rest()))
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
    let mut c = Cur::new(rec.body);
    let _start = c.u64()?;
    let _end = c.u64()?;
    let uncompressed_size = c.u64()?;
    let uncompressed_crc = c.u32()?;
    let compression = match c.string()?.as_str() {
        "" => Compression::None,
        "zstd" => Compression::Zstd,
        "lz4" => Compression::Lz4,
        other => return Err(format!("unsupported chunk compression {other:?}")),
    };
    let n = c.u64()?;
    let body_start = c.pos();
    c.bytes(n)?;
    if uncompressed_size > MAX_CHUNK_SIZE {
        return Err(format!(
            "uncompressed chunk size {uncompressed_size} is implausible"
        ));
    }
    Ok(ChunkRef {
        offset,
        record_len: (rec.end as u64).saturating_sub(offset),
        data_start: offset as usize + 9 + body_start,
        data_len: n as usize,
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
    let mut c = Cur::new(r.body);
    let summary_start = c.u64()?;
    let _summary_offset_start = c.u64()?;
    Ok(Footer {
        summary_start,
        summary_crc: c.u32()?,
    })
}

pub struct ChunkIndex {
    pub chunk_start_offset: u64,
    pub chunk_length: u64,
    pub message_index_offsets: Vec<(u16, u64)>,
}

pub fn chunk_index(body: &[u8]) -> PResult<ChunkIndex> {
    let mut c = Cur::new(body);
    let _start = c.u64()?;
    let _end = c.u64()?;
    let chunk_start_offset = c.u64()?;
    let chunk_length = c.u64()?;
    let n = c.u32()?;
    let mut inner = Cur::new(c.bytes(n as u64)?);
    let mut message_index_offsets = Vec::new();
    while inner.pos < inner.buf.len() {
        message_index_offsets.push((inner.u16()?, inner.u64()?));
    }
    Ok(ChunkIndex {
        chunk_start_offset,
        chunk_length,
        message_index_offsets,
    })
}

/// A message index record: channel and `(log_time, offset in the decompressed chunk)` pairs.
pub fn message_index(body: &[u8]) -> PResult<(u16, Vec<(u64, u64)>)> {
    let mut c = Cur::new(body);
    let channel = c.u16()?;
    let n = c.u32()?;
    let mut inner = Cur::new(c.bytes(n as u64)?);
    let mut entries = Vec::with_capacity(n as usize / 16);
    while inner.pos < inner.buf.len() {
        entries.push((inner.u64()?, inner.u64()?));
    }
    Ok((channel, entries))
}

pub struct OffsetIndex {
    pub offset: u64,
    pub name: String,
}

/// An attachment index: offset, name.
pub fn attachment_index(body: &[u8]) -> PResult<OffsetIndex> {
    let mut c = Cur::new(body);
    let offset = c.u64()?;
    let _length = c.u64()?;
    let _log_time = c.u64()?;
    let _create_time = c.u64()?;
    let _data_size = c.u64()?;
    Ok(OffsetIndex {
        offset,
        name: c.string()?,
    })
}

/// A metadata index: offset, name.
pub fn metadata_index(body: &[u8]) -> PResult<OffsetIndex> {
    let mut c = Cur::new(body);
    let offset = c.u64()?;
    let _length = c.u64()?;
    Ok(OffsetIndex {
        offset,
        name: c.string()?,
    })
}

/// A metadata record: name and map.
pub fn metadata(body: &[u8]) -> PResult<(String, BTreeMap<String, String>)> {
    let mut c = Cur::new(body);
    Ok((c.string()?, c.string_map()?))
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
    }
}
