//! [`TransferError`]: every failure of signing, the checkpoint store, serving and fetching.
//!
//! Kept apart from [`crate::Error`] (the wire contract's errors, which it wraps) because a
//! fetcher must tell "nobody has it" ([`TransferError::ManifestUnavailable`],
//! [`TransferError::ChunkUnavailable`]: retry later or elsewhere) from "somebody lies"
//! ([`TransferError::UnknownSigner`], [`TransferError::BadSignature`],
//! [`TransferError::IdMismatch`], [`TransferError::ChunkCorrupt`]: alert) from local trouble
//! ([`TransferError::Io`]).

use std::path::PathBuf;
use std::time::Duration;

use crate::ids::CheckpointId;

/// A failure of the transfer module.
#[derive(Debug, thiserror::Error)]
pub enum TransferError {
    /// A wire-contract failure: decoding, validation, key parsing, a Zenoh declaration.
    #[error(transparent)]
    Protocol(#[from] crate::Error),
    /// A filesystem operation failed.
    #[error("{op} {}: {source}", path.display())]
    Io {
        /// What was being done (`create`, `fsync`, `rename`, ...).
        op: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A key file is not in the expected format.
    #[error("key file {}: {reason}", path.display())]
    KeyFile {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// Refused to overwrite an existing key file.
    #[error("key file {} already exists; refusing to overwrite it", path.display())]
    KeyFileExists {
        /// The file.
        path: PathBuf,
    },
    /// A hex public key does not parse (wrong length, not hex, not a curve point).
    #[error("invalid public key: {reason}")]
    InvalidPublicKey {
        /// What is wrong with it.
        reason: String,
    },
    /// The OS random number generator failed.
    #[error("cannot draw random bytes for a key: {reason}")]
    Random {
        /// getrandom's message.
        reason: String,
    },
    /// The manifest is signed by a key that is not in the trusted set.
    #[error("checkpoint {id} is signed by untrusted key {signer}")]
    UnknownSigner {
        /// The checkpoint.
        id: CheckpointId,
        /// The signer's public key, hex.
        signer: String,
    },
    /// The signature does not verify against the manifest's signer.
    #[error("checkpoint {id}: manifest signature does not verify")]
    BadSignature {
        /// The checkpoint.
        id: CheckpointId,
    },
    /// A manifest or chunk was for another checkpoint than the one asked for.
    #[error("asked for checkpoint {expected}, got one for {got}")]
    IdMismatch {
        /// The id asked for.
        expected: CheckpointId,
        /// The id received.
        got: CheckpointId,
    },
    /// The manifest's layout version is newer than this build reads.
    #[error("checkpoint {id} has format version {got}; this build reads up to {supported}")]
    UnsupportedFormat {
        /// The checkpoint.
        id: CheckpointId,
        /// Its format version.
        got: u32,
        /// [`crate::CHECKPOINT_FORMAT_VERSION`].
        supported: u32,
    },
    /// `latest` was asked of a store that holds no checkpoint.
    #[error("the checkpoint store {} is empty", root.display())]
    EmptyStore {
        /// The store's folder.
        root: PathBuf,
    },
    /// The checkpoint is not in the store.
    #[error("checkpoint {id} is not in the store")]
    NotFound {
        /// The checkpoint.
        id: CheckpointId,
    },
    /// A chunk index beyond the manifest's chunk count.
    #[error("checkpoint {id} has {chunks} chunks; chunk {index} does not exist")]
    ChunkOutOfRange {
        /// The checkpoint.
        id: CheckpointId,
        /// The index asked for.
        index: u64,
        /// The manifest's chunk count.
        chunks: u64,
    },
    /// Stored or assembled bytes disagree with the manifest (size or sha256).
    #[error("checkpoint {id}: {reason}")]
    BlobMismatch {
        /// The checkpoint.
        id: CheckpointId,
        /// What disagrees.
        reason: String,
    },
    /// `update_manifest` tried to change a field that is fixed by the blob.
    #[error("checkpoint {id}: `{field}` is fixed by the blob and cannot be changed")]
    ImmutableField {
        /// The checkpoint.
        id: CheckpointId,
        /// The field.
        field: &'static str,
    },
    /// No holder answered the manifest query with an acceptable manifest.
    #[error("no holder answered for the manifest of checkpoint {id} ({attempts} attempts)")]
    ManifestUnavailable {
        /// The checkpoint.
        id: CheckpointId,
        /// Queries made.
        attempts: u32,
    },
    /// No holder answered for a chunk.
    #[error("chunk {index} of checkpoint {id}: no reply in {attempts} attempts")]
    ChunkUnavailable {
        /// The checkpoint.
        id: CheckpointId,
        /// The chunk index.
        index: u32,
        /// Queries made.
        attempts: u32,
    },
    /// Every reply for a chunk failed verification (wrong length or sha256).
    #[error("chunk {index} of checkpoint {id}: {corrupt} corrupt replies in {attempts} attempts")]
    ChunkCorrupt {
        /// The checkpoint.
        id: CheckpointId,
        /// The chunk index.
        index: u32,
        /// Queries made.
        attempts: u32,
        /// Corrupt replies received.
        corrupt: u32,
    },
    /// The fetch did not finish within its total deadline (the verified chunks are kept).
    #[error("fetch of checkpoint {id} did not finish within {deadline:?}")]
    Deadline {
        /// The checkpoint.
        id: CheckpointId,
        /// The configured deadline.
        deadline: Duration,
    },
    /// A background task panicked or was cancelled.
    #[error("background task failed: {reason}")]
    Task {
        /// The join error.
        reason: String,
    },
}

/// `Result` with [`TransferError`].
pub type Result<T, E = TransferError> = std::result::Result<T, E>;

impl TransferError {
    /// A [`TransferError::Io`].
    pub(crate) fn io(op: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        TransferError::Io { op, path: path.into(), source }
    }

    /// True for failures where asking again later (or another holder) may succeed: nobody
    /// answered, or the deadline passed. False for refusals (untrusted or corrupt data) and local
    /// errors.
    pub fn is_retryable(&self) -> bool {
        matches!(
            self,
            TransferError::ManifestUnavailable { .. }
                | TransferError::ChunkUnavailable { .. }
                | TransferError::Deadline { .. }
        )
    }
}

impl From<tokio::task::JoinError> for TransferError {
    fn from(e: tokio::task::JoinError) -> Self {
        TransferError::Task { reason: e.to_string() }
    }
}
