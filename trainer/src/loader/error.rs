//! The loader's error type: every way an epoch can fail to be delivered, named.

use navifleet_protocol::ShardId;

/// Result alias of the loader.
pub type Result<T, E = LoaderError> = std::result::Result<T, E>;

/// Why the loader cannot go on.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LoaderError {
    /// A config field is out of range.
    #[error("loader config: {field} {reason}")]
    Config {
        /// The field.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// No live worker held these shards for the unreachable timeout: the epoch cannot finish.
    #[error(
        "epoch {epoch}: {} shard(s) with {missing} undelivered sample(s) have had no live worker for {waited_ms} ms: {}",
        shards.len(),
        shards.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
    )]
    ShardsUnreachable {
        /// The epoch.
        epoch: u64,
        /// The shards no live worker holds.
        shards: Vec<ShardId>,
        /// Samples of the epoch not yet delivered from them.
        missing: u64,
        /// How long the loader waited.
        waited_ms: u64,
    },
    /// The catalogue did not settle (or had too few workers) in time.
    #[error("no catalogue to start epoch {epoch}: {reason}")]
    NoCatalogue {
        /// The epoch.
        epoch: u64,
        /// What was missing.
        reason: String,
    },
    /// A resumed run sees different shards from the run it resumes, so the saved cursor does
    /// not name the same samples.
    #[error("cannot resume epoch {epoch}: the catalogue changed ({reason})")]
    CatalogueChanged {
        /// The epoch.
        epoch: u64,
        /// Which shards are missing or differ.
        reason: String,
    },
    /// The saved loader state is inconsistent.
    #[error("invalid loader state: {0}")]
    BadState(String),
    /// A batch could not be assembled from received samples (shapes disagree).
    #[error("batch assembly: {0}")]
    Assembly(String),
    /// The Zenoh side failed.
    #[error(transparent)]
    Protocol(#[from] navifleet_protocol::Error),
    /// An episode could not be read (in-process loader).
    #[error(transparent)]
    Dataset(#[from] navifleet_dataset::Error),
    /// The loader task is gone (it failed earlier or was shut down).
    #[error("the loader task stopped: {0}")]
    Stopped(String),
}
