//! [`SpoolError`]: every way the episode spool can refuse or fail, named with the episode or
//! file it concerns.

use std::path::PathBuf;

use navifleet_protocol::EpisodeId;

/// Result alias of the spool.
pub type Result<T, E = SpoolError> = std::result::Result<T, E>;

/// Why a spool operation did not happen.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SpoolError {
    /// Recording (or one more step of it) would take the spool past its limit. The caller
    /// applies its policy: the agent keeps driving without recording and reports the skip.
    #[error("episode spool full: {used} bytes used (with the new episode's reserve), limit {limit}")]
    Full {
        /// Bytes the spool would hold: pending + recording, plus what was asked for.
        used: u64,
        /// [`SpoolConfig::limit_bytes`](super::SpoolConfig::limit_bytes).
        limit: u64,
    },
    /// A file-system call failed.
    #[error("spool: {op} {path}: {source}")]
    Io {
        /// The operation: open, read, remove, fsync, ...
        op: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The dataset crate refused to write, finish, recover or read an episode file.
    #[error("spool: episode {episode}: {source}")]
    Episode {
        /// The episode id (as in its metadata or file name).
        episode: String,
        /// What the dataset crate said.
        #[source]
        source: navifleet_dataset::Error,
    },
    /// The metadata handed to [`Spool::begin`](super::Spool::begin) cannot be spooled: its
    /// episode id is not a valid key segment, or its checkpoint is not a checkpoint id.
    #[error("spool: cannot record episode {episode:?}: {field} {reason}")]
    InvalidMeta {
        /// The episode id as given.
        episode: String,
        /// The offending field.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// An episode with this id is already recording or waiting for upload: ids must be unique
    /// (the agent builds them as `<robot>-<unix_ms>-<n>`).
    #[error("spool: episode {episode} already exists")]
    Duplicate {
        /// The episode.
        episode: EpisodeId,
    },
    /// The episode is not (or no longer) waiting for upload.
    #[error("spool: episode {episode} is not pending")]
    NotPending {
        /// The episode.
        episode: EpisodeId,
    },
    /// A chunk read asked for bytes outside the file, or more than one chunk may hold.
    #[error("spool: episode {episode}: bytes {offset}+{len} outside its {size} bytes (or over the chunk limit)")]
    OutOfRange {
        /// The episode.
        episode: EpisodeId,
        /// Requested offset.
        offset: u64,
        /// Requested length.
        len: u32,
        /// File size.
        size: u64,
    },
    /// Another process (or another `Spool` in this one) holds the spool folder.
    #[error("spool: {dir} is in use by another spool (lock file held)")]
    Locked {
        /// The spool folder.
        dir: PathBuf,
    },
    /// A config field is out of range.
    #[error("spool config: {field} {reason}")]
    Config {
        /// The field.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
}

impl SpoolError {
    /// An [`SpoolError::Io`] for `op` on `path`.
    pub(crate) fn io(op: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        SpoolError::Io { op, path: path.into(), source }
    }

    /// An [`SpoolError::Episode`] wrapping a dataset error.
    pub(crate) fn episode(episode: impl Into<String>, source: navifleet_dataset::Error) -> Self {
        SpoolError::Episode { episode: episode.into(), source }
    }
}
