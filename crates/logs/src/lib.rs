//! The stalefusion sensor-log format: one MCAP file per drive segment with Foxglove protobuf
//! messages (`docs/log-format.md` is the contract), its writer ([`LogWriter`], used by the
//! simulator and by converters) and its indexed reader ([`LogReader`], used by sample assembly,
//! evaluation and tools).
//!
//! Time rules: every message's MCAP `publish_time` and its own `timestamp` are the capture time;
//! `log_time` is the arrival time at the perception computer. The reader's index keeps both,
//! so queries can be by capture time ("closest camera frame to t", "radar points captured in
//! [t0, t1]") or by arrival ("what had arrived by t", [`LogReader::latest_arrived`]).
//!
//! Damaged files (truncated, corrupt chunks) stay readable where they are intact; every error
//! from file content names the file and the byte offset of the record ([`Damage`]).

pub mod atomic;
pub mod codec;
mod error;
mod fastindex;
mod mcapfmt;
mod reader;
pub mod types;
mod writer;

pub use codec::CodecError;
pub use error::{Damage, LogError, Result};
pub use reader::{
    DEFAULT_MAX_SCAN_SPAN_NS, IndexEntry, IndexSource, LogReader, MetadataRecord, TimedRadarPoint,
    TopicInfo,
};
pub use writer::{ChunkCompression, LogWriter, PROFILE, WriterOptions, camera_metadata_name};
