//! Errors of the log writer and reader. Every error that comes from file content names the file
//! and the byte offset of the record it concerns, so a user can find (and cut out) the damage.

use std::fmt;
use std::path::{Path, PathBuf};

use crate::codec::CodecError;

/// A damaged or malformed part of a log file: where it is and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Damage {
    /// The log file.
    pub path: PathBuf,
    /// Byte offset in the file of the damaged record (for a message inside a chunk: of the chunk).
    pub offset: u64,
    /// What the record is, e.g. `chunk` or `message on /lidar_top (offset 1234 in the chunk)`.
    pub what: String,
    /// What is wrong with it.
    pub reason: String,
}

impl Damage {
    pub(crate) fn new(
        path: &Path,
        offset: u64,
        what: impl Into<String>,
        reason: impl Into<String>,
    ) -> Self {
        Self {
            path: path.to_path_buf(),
            offset,
            what: what.into(),
            reason: reason.into(),
        }
    }
}

impl fmt::Display for Damage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}: {} at byte offset {}: {}",
            self.path.display(),
            self.what,
            self.offset,
            self.reason
        )
    }
}

impl std::error::Error for Damage {}

/// Anything that can go wrong writing or reading a log.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// The file could not be created, opened, mapped, written or renamed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not an MCAP file at all (nothing in it is readable).
    #[error("{}: not an MCAP log: {reason}", path.display())]
    NotMcap {
        /// The file.
        path: PathBuf,
        /// Why not.
        reason: String,
    },
    /// A damaged record, or a message whose payload does not follow the layout.
    #[error("{0}")]
    Damaged(Damage),
    /// The MCAP writer failed.
    #[error("{}: writing MCAP: {source}", path.display())]
    Write {
        /// The file being written.
        path: PathBuf,
        /// The `mcap` crate's error.
        #[source]
        source: mcap::McapError,
    },
    /// A message could not be encoded (bad name, time out of range, ...).
    #[error("{}: {topic}: {source}", path.display())]
    Encode {
        /// The file being written.
        path: PathBuf,
        /// The topic of the message.
        topic: String,
        /// What is wrong with the message.
        #[source]
        source: CodecError,
    },
    /// An index entry was passed to a query for another kind of topic.
    #[error("{}: topic {topic} is not a {expected} topic", path.display())]
    WrongTopic {
        /// The file.
        path: PathBuf,
        /// The entry's topic.
        topic: String,
        /// The kind the query reads.
        expected: &'static str,
    },
}

impl From<Damage> for LogError {
    fn from(d: Damage) -> Self {
        LogError::Damaged(d)
    }
}

/// Result with a [`LogError`].
pub type Result<T, E = LogError> = std::result::Result<T, E>;
