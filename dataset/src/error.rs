//! The crate's one error type.
//!
//! Every variant names the operation that failed and carries what a person needs to find the
//! problem (the file, the byte offset, the frame, the config field). Corrupt or hostile input
//! always ends up here, never in a panic.

use std::path::PathBuf;

/// Result alias used by every fallible function of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong while writing, reading, recovering, importing or sampling
/// episodes.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// An operating-system call failed; `op` says which (open, read, rename, fsync, ...).
    #[error("{op} {path}: {source}")]
    Io {
        /// The operation, e.g. "open", "rename", "fsync".
        op: &'static str,
        /// The file or folder it was applied to.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },

    /// The file does not start with the MCAP magic bytes.
    #[error("{path}: not an MCAP file (bad magic bytes)")]
    NotMcap {
        /// The file.
        path: PathBuf,
    },

    /// The MCAP structure is broken at `offset` (bad record, CRC mismatch, undecodable chunk).
    #[error("{path}: malformed MCAP at byte {offset}: {reason}")]
    Malformed {
        /// The file.
        path: PathBuf,
        /// Byte offset of the record that could not be used.
        offset: u64,
        /// What was wrong.
        reason: String,
    },

    /// The file ends before its footer: a writer crashed or the copy was cut short.
    #[error(
        "{path}: episode file is incomplete (valid up to byte {valid_up_to}, then: {reason}); \
         run navifleet_dataset::recover on it to keep every complete chunk"
    )]
    Incomplete {
        /// The file.
        path: PathBuf,
        /// End of the last record that could be read completely.
        valid_up_to: u64,
        /// Why reading stopped there.
        reason: String,
    },

    /// A declared or actual size is above the configured limit; nothing was allocated for it.
    #[error("{path}: {what} of {size} bytes exceeds the limit of {limit}")]
    TooLarge {
        /// The file (or a description of the in-memory source).
        path: PathBuf,
        /// What was too large ("record", "chunk", "message", "image", ...).
        what: &'static str,
        /// The declared size.
        size: u64,
        /// The limit in force (see [`crate::ReadLimits`]).
        limit: u64,
    },

    /// The episode was written in a format version this build cannot read.
    #[error("{path}: episode format version {found} is not supported (this build reads {supported}); {hint}")]
    UnsupportedVersion {
        /// The file.
        path: PathBuf,
        /// The version string found in the metadata.
        found: String,
        /// The version this build reads and writes.
        supported: u32,
        /// What to do about it.
        hint: &'static str,
    },

    /// The episode metadata record is missing or one of its fields cannot be parsed.
    #[error("{path}: episode metadata field `{key}`: {reason}")]
    BadMeta {
        /// The file.
        path: PathBuf,
        /// The metadata key (or record name when the whole record is missing).
        key: String,
        /// What was wrong.
        reason: String,
    },

    /// A message on `topic` could not be decoded or does not fit the episode layout.
    #[error("{path}: topic {topic}: {reason}")]
    BadMessage {
        /// The file.
        path: PathBuf,
        /// The topic of the message.
        topic: String,
        /// What was wrong.
        reason: String,
    },

    /// A ROS 2 payload could not be encoded or decoded, or a definition is wrong.
    #[error(transparent)]
    Ros(#[from] navifleet_ros2::Error),

    /// An image could not be decoded, encoded or converted.
    #[error("image {context}: {reason}")]
    Image {
        /// Where the image came from (file and frame).
        context: String,
        /// What was wrong.
        reason: String,
    },

    /// A pickle (GNM `traj_data.pkl`) could not be parsed or lacks the expected arrays.
    #[error("{path}: pickle at byte {offset}: {reason}")]
    Pickle {
        /// The file.
        path: PathBuf,
        /// Byte offset of the opcode that failed (0 when the problem is the content).
        offset: u64,
        /// What was wrong.
        reason: String,
    },

    /// A source dataset (GNM folder, ROS 2 bag) cannot be imported as asked.
    #[error("import {path}: {reason}")]
    Import {
        /// The trajectory folder or bag file.
        path: PathBuf,
        /// What was wrong.
        reason: String,
    },

    /// A configuration value is out of range.
    #[error("invalid {config}.{field}: {reason}")]
    Config {
        /// The config struct, e.g. "SampleConfig".
        config: &'static str,
        /// The field name.
        field: &'static str,
        /// Why the value is rejected.
        reason: String,
    },

    /// An episode step or episode-level value handed to the writer is invalid.
    #[error("episode {episode}: {reason}")]
    Episode {
        /// The episode id.
        episode: String,
        /// What was wrong.
        reason: String,
    },

    /// An index (sample, frame) is outside its range.
    #[error("{what} index {index} out of range (len {len})")]
    OutOfRange {
        /// What was indexed ("sample", "frame", "episode").
        what: &'static str,
        /// The index asked for.
        index: usize,
        /// The number of items.
        len: usize,
    },

    /// A sample cannot travel in the data plane's wire format (feature `wire`).
    #[error("sample {sample} cannot be sent: {reason}")]
    Wire {
        /// The sample (`episode@curr`).
        sample: String,
        /// What is out of bounds.
        reason: String,
    },
}

impl Error {
    /// Builds an [`Error::Io`]; used by every file operation so the path is never lost.
    pub(crate) fn io(op: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { op, path: path.into(), source }
    }

    /// Builds an [`Error::Config`].
    pub(crate) fn config(config: &'static str, field: &'static str, reason: impl Into<String>) -> Self {
        Error::Config { config, field, reason: reason.into() }
    }
}
