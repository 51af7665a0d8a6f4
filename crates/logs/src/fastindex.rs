//! The `stalefusion.index` attachment: every message's capture time, so a reader can build its
//! time index from the summary without decompressing a single chunk.
//!
//! MCAP message indexes carry only `log_time` and the offset in the decompressed chunk. This
//! attachment adds, per channel and in write order, `(log_time, publish_time)` for every
//! message. The reader lines the two up (message-index entries sorted by chunk position and
//! offset are exactly the write order) and checks every `log_time` matches; on any mismatch it
//! falls back to scanning the chunks. Layout (little-endian):
//!
//! ```text
//! magic  b"SFINDEX1"
//! u32    channel count
//! per channel:
//!   u16  channel id
//!   u32  topic length, topic bytes (UTF-8)
//!   u64  max point age in ns (the largest -t of any point; 0 for non-point-cloud topics)
//!   u64  message count n
//!   n x (u64 log_time, u64 publish_time)
//! ```

use crate::mcapfmt::{Cur, PResult};

/// Attachment name.
pub const NAME: &str = "stalefusion.index";
/// Attachment media type.
pub const MEDIA_TYPE: &str = "application/x-stalefusion-index";
const MAGIC: &[u8; 8] = b"SFINDEX1";

/// One channel's entries.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ChannelTimes {
    /// MCAP channel id.
    pub id: u16,
    /// Topic (checked against the summary's channel).
    pub topic: String,
    /// Largest age of a point relative to its message timestamp, ns.
    pub max_point_age_ns: u64,
    /// `(log_time, publish_time)` in write order.
    pub times: Vec<(u64, u64)>,
}

/// Serializes the attachment.
pub fn encode(channels: &[ChannelTimes]) -> Vec<u8> {
    let n: usize = channels
        .iter()
        .map(|c| 30 + c.topic.len() + 16 * c.times.len())
        .sum();
    let mut out = Vec::with_capacity(12 + n);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(channels.len() as u32).to_le_bytes());
    for c in channels {
        out.extend_from_slice(&c.id.to_le_bytes());
        out.extend_from_slice(&(c.topic.len() as u32).to_le_bytes());
        out.extend_from_slice(c.topic.as_bytes());
        out.extend_from_slice(&c.max_point_age_ns.to_le_bytes());
        out.extend_from_slice(&(c.times.len() as u64).to_le_bytes());
        for &(log, publish) in &c.times {
            out.extend_from_slice(&log.to_le_bytes());
            out.extend_from_slice(&publish.to_le_bytes());
        }
    }
    out
}

/// Parses the attachment.
pub fn decode(data: &[u8]) -> PResult<Vec<ChannelTimes>> {
    let mut c = Cur::new(data);
    if c.bytes(8)? != MAGIC {
        return Err("not a stalefusion index (bad magic)".to_string());
    }
    let n = c.u32()?;
    let mut channels = Vec::new();
    for _ in 0..n {
        let id = c.u16()?;
        let topic = c.string()?;
        let max_point_age_ns = c.u64()?;
        let count = c.u64()?;
        // Bounded by the bytes actually present before allocating.
        let raw = c.bytes(count.saturating_mul(16))?;
        let times = raw
            .chunks_exact(16)
            .map(|b| {
                let mut l = [0u8; 8];
                let mut p = [0u8; 8];
                l.copy_from_slice(&b[..8]);
                p.copy_from_slice(&b[8..]);
                (u64::from_le_bytes(l), u64::from_le_bytes(p))
            })
            .collect();
        channels.push(ChannelTimes {
            id,
            topic,
            max_point_age_ns,
            times,
        });
    }
    Ok(channels)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_rejects_garbage() {
        let chans = vec![ChannelTimes {
            id: 3,
            topic: "/radar_front".into(),
            max_point_age_ns: 12,
            times: vec![(5, 1), (9, 7)],
        }];
        let bytes = encode(&chans);
        assert_eq!(decode(&bytes).unwrap(), chans);
        assert!(decode(&bytes[..bytes.len() - 1]).is_err());
        assert!(decode(b"garbage!garbage!").is_err());
    }
}
