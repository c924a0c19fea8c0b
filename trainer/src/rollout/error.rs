//! The rollout module's error type: what can stop the daemon or fail an admin call, named with
//! the operation and the file or key involved.

use std::path::PathBuf;

use super::gate::GateError;

/// Result alias of the rollout module.
pub type Result<T, E = RolloutError> = std::result::Result<T, E>;

/// Why the rollout controller, its daemon or an admin call failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RolloutError {
    /// A `[rollout]` setting is out of range.
    #[error("rollout config: `{field}` {reason}")]
    Config {
        /// The field (`rollout.waves`, ...).
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// A gate expression does not parse.
    #[error(transparent)]
    Gate(#[from] GateError),
    /// Reading or writing the controller's state failed.
    #[error("{op} {}: {source}", path.display())]
    Io {
        /// What was being done.
        op: &'static str,
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The persisted state exists but cannot be used; it is never silently replaced, because the
    /// per-robot sequence numbers in it are what agents order desired states by.
    #[error("rollout state {}: {reason} (move the file away to start with an empty state)", path.display())]
    BadState {
        /// The state file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// Writing a file atomically failed.
    #[error("writing {}: {source}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// The dataset crate's error (it owns the atomic write).
        #[source]
        source: navifleet_dataset::Error,
    },
    /// A message could not be encoded or decoded.
    #[error(transparent)]
    Protocol(#[from] navifleet_protocol::Error),
    /// The checkpoint store failed.
    #[error(transparent)]
    Store(#[from] navifleet_protocol::TransferError),
    /// No rollout daemon answered an admin request.
    #[error(
        "no rollout daemon answered on {key} within {waited_ms} ms \
         (is `navifleet-trainer serve` running for this deployment, and is this node connected to it?)"
    )]
    NoDaemon {
        /// The admin key that was queried.
        key: String,
        /// How long the client waited.
        waited_ms: u64,
    },
    /// A daemon answered with something that is not a rollout reply.
    #[error("the rollout daemon's reply on {key} is not valid: {reason}")]
    BadReply {
        /// The admin key.
        key: String,
        /// What was wrong.
        reason: String,
    },
    /// A background task of the daemon failed to run.
    #[error("rollout daemon task: {0}")]
    Task(String),
}

impl RolloutError {
    /// A [`RolloutError::Config`].
    pub(crate) fn config(field: &'static str, reason: impl Into<String>) -> Self {
        RolloutError::Config { field, reason: reason.into() }
    }
}
