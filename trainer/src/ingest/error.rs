//! [`IngestError`]: why an episode was not ingested or the ingest could not start, naming the
//! robot, episode or file concerned.

use std::path::PathBuf;

use navifleet_protocol::{EpisodeId, RobotId};

/// Result alias of the ingest.
pub type Result<T, E = IngestError> = std::result::Result<T, E>;

/// Everything that can stop an episode from being ingested (or the service from starting).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum IngestError {
    /// A config field is out of range.
    #[error("ingest config: {field} {reason}")]
    Config {
        /// The field.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// A file-system call failed.
    #[error("ingest: {op} {path}: {source}")]
    Io {
        /// The operation.
        op: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// An index record cannot be used.
    #[error("ingest index: {path}: {reason}")]
    BadRecord {
        /// The record file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// Another ingest holds the folder.
    #[error("ingest: {dir} is in use by another ingest (lock file held)")]
    Locked {
        /// The ingest folder.
        dir: PathBuf,
    },
    /// No valid reply for a chunk after every attempt (agent gone, timeouts, bad replies).
    #[error("ingest: robot {robot} episode {episode}: chunk {index} unavailable after {attempts} attempt(s)")]
    ChunkUnavailable {
        /// The robot.
        robot: RobotId,
        /// The episode.
        episode: EpisodeId,
        /// The chunk.
        index: u32,
        /// Queries sent for it.
        attempts: u32,
    },
    /// The reassembled file is not what was offered (sha256 or size): never stored, never acked.
    #[error("ingest: robot {robot} episode {episode} failed verification: {reason}")]
    Verification {
        /// The robot.
        robot: RobotId,
        /// The episode.
        episode: EpisodeId,
        /// What did not match.
        reason: String,
    },
    /// The reassembled file has the offered hash but is not a readable navifleet episode.
    #[error("ingest: robot {robot} episode {episode} is not a valid episode file: {source}")]
    NotAnEpisode {
        /// The robot.
        robot: RobotId,
        /// The episode.
        episode: EpisodeId,
        /// What the episode reader said.
        #[source]
        source: Box<navifleet_dataset::Error>,
    },
    /// The dataset crate failed on a file the ingest owns (hashing, atomic write).
    #[error("ingest: {0}")]
    Dataset(Box<navifleet_dataset::Error>),
    /// Declaring or using a Zenoh entity failed.
    #[error(transparent)]
    Protocol(#[from] navifleet_protocol::Error),
    /// A blocking or spawned task failed, or no tokio runtime.
    #[error("ingest task: {0}")]
    Task(String),
}

impl IngestError {
    /// An [`IngestError::Io`] for `op` on `path`.
    pub(crate) fn io(op: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        IngestError::Io { op, path: path.into(), source }
    }
}

impl From<navifleet_dataset::Error> for IngestError {
    fn from(e: navifleet_dataset::Error) -> Self {
        IngestError::Dataset(Box::new(e))
    }
}

impl From<tokio::task::JoinError> for IngestError {
    fn from(e: tokio::task::JoinError) -> Self {
        IngestError::Task(e.to_string())
    }
}
