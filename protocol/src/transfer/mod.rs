//! Checkpoint transfer: signing, the on-disk store, serving and fetching. Used by the trainer
//! (publish, serve, announce), workers (fetch before evaluating) and robot agents (fetch, verify,
//! resume, store, serve to peers). The weight blob is opaque bytes here; the policy crate owns
//! its format.
//!
//! | module | what |
//! |---|---|
//! | [`signing`] | [`TrainerKey`], [`PublicKey`], [`TrustedKeys`]: ed25519 over [`CheckpointManifest::signing_bytes`] |
//! | [`store`] | [`CheckpointStore`]: `<root>/<id>/{manifest.bin,blob}`, atomic publish, retention |
//! | [`serve`] | [`CheckpointServer`] (queryables + `ckpt/latest` announcer), [`watch_latest`] |
//! | [`fetch`] | [`CheckpointFetcher`]: verified, resumable, bounded-concurrency pull |
//! | [`error`] | [`TransferError`] |
//!
//! # Why it works this way
//!
//! **Content addressing.** A checkpoint's id is the sha256 of its blob. An id therefore names
//! exactly one sequence of bytes: any holder (trainer, worker, another robot) can serve it, a
//! fetcher never needs to trust the holder, publishing twice is a no-op, and an id in an eval
//! job or a desired-state message pins the weights, not a file name.
//!
//! **Signed manifests.** The trainer signs the manifest (id, chunk hashes, training metadata);
//! a fetcher accepts only manifests from keys it trusts. One signature thus authenticates every
//! chunk from every holder.
//!
//! **Per-chunk hashes.** With only the whole-blob hash, a single flipped bit would surface after
//! the last byte and cost the whole transfer. With a hash per chunk, each chunk is verified as
//! it arrives and only a bad chunk is fetched again (from the same or another holder).
//!
//! **Resume by re-hashing.** A partial transfer is just `blob.part` at full size. On restart
//! every chunk that already hashes right is kept. There is no progress bitmap that could claim
//! a chunk whose bytes never reached the disk (a crash between the data write and the bitmap
//! write, or writeback reordering): the data is its own record.
//!
//! **Low priority.** Chunks travel as [`TrafficClass::Bulk`](crate::TrafficClass::Bulk): Zenoh
//! serves priorities strictly per link, so leases, credits, heartbeats and fleet commands are
//! never stuck behind a gigabyte of weights.
//!
//! **Pull, bounded.** Fetchers ask for chunks (a few in flight), so a slow robot link paces
//! itself, a dropped connection costs only the chunks in flight, and a holder never pushes more
//! than it was asked for.

pub mod error;
pub mod fetch;
mod fsutil;
pub mod serve;
pub mod signing;
pub mod store;

pub use error::{Result, TransferError};
pub use fetch::{CheckpointFetcher, FetchConfig, FetchOutcome, FetchProgress};
pub use serve::{CheckpointServer, LatestWatcher, ServerStats, watch_latest};
pub use signing::{PublicKey, TrainerKey, TrustedKeys};
pub use store::{CheckpointStore, DEFAULT_CHUNK_SIZE, ManifestDraft, chunk_hashes, chunk_range};

#[cfg(doc)]
use crate::messages::CheckpointManifest;
