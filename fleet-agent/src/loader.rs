//! Getting a checkpoint into a slot: fetch (chunked, resumable, sha256 + ed25519 verified, by
//! `navifleet_protocol::CheckpointFetcher` into the cache store), load
//! (`navifleet_policy::checkpoint::decode_policy_blob` on a blocking thread; the manifest gives
//! the prior unless the config overrides it) and probe ([`crate::pilot::probe`]).
//!
//! A job reports to the slot machine: [`Event::Fetched`] once the blob is verified, then
//! [`Event::Ready`] with the loaded pilot, or [`Event::FetchFailed`] (worth retrying: nobody
//! answered, a deadline, local disk trouble) or [`Event::Refused`] (never for this seq: an
//! untrusted signer, a bad signature or hash, an unsupported format, a blob that does not load or
//! fails its probe, one over `checkpoints.max_bytes`).
//!
//! [`Loader::load_cached`] is the restart path: a checkpoint already in the cache is verified
//! again (trusted signer, every chunk re-hashed) before it is loaded, so bit rot or a planted file
//! is refused like a bad download.

use std::sync::Arc;

use burn::tensor::Device;
use navifleet_policy::checkpoint::decode_policy_blob;
use navifleet_policy::navigate::NavigatorConfig;
use navifleet_protocol::transfer::{CheckpointFetcher, CheckpointStore, TransferError, TrustedKeys};
use navifleet_protocol::{CheckpointId, CheckpointManifest};
use tokio::sync::mpsc;

use crate::control::SharedPilot;
use crate::error::{AgentError, Result, one_line};
use crate::pilot::{PolicyPilot, prior_kind, probe};
use crate::slots::Event;

/// Longest reason kept for a status message.
const MAX_REASON: usize = 400;

/// Whether a failed fetch should be retried.
pub fn retryable(e: &TransferError) -> bool {
    matches!(
        e,
        TransferError::ManifestUnavailable { .. }
            | TransferError::ChunkUnavailable { .. }
            | TransferError::Deadline { .. }
            | TransferError::Io { .. }
            | TransferError::Task { .. }
            | TransferError::Protocol(navifleet_protocol::Error::Zenoh { .. })
    )
}

/// Fetches, verifies, loads and probes checkpoints for the slots.
#[derive(Debug, Clone)]
pub struct Loader {
    fetcher: CheckpointFetcher,
    trusted: TrustedKeys,
    store: CheckpointStore,
    device: Device,
    navigator: NavigatorConfig,
    max_bytes: u64,
}

impl Loader {
    /// A loader fetching with `fetcher` into `store`, trusting `trusted`, loading onto `device`
    /// with the navigation settings `navigator` (its `prior` is the override, or `None`).
    pub fn new(
        fetcher: CheckpointFetcher,
        trusted: TrustedKeys,
        store: CheckpointStore,
        device: Device,
        navigator: NavigatorConfig,
        max_bytes: u64,
    ) -> Self {
        Self { fetcher, trusted, store, device, navigator, max_bytes }
    }

    /// The cache store.
    pub fn store(&self) -> &CheckpointStore {
        &self.store
    }

    /// Runs one job for desired `seq` and reports every step on `events`.
    pub async fn run_job(&self, seq: u64, checkpoint: CheckpointId, events: mpsc::Sender<Event<SharedPilot>>) {
        let event = match self.fetch_and_load(seq, &checkpoint, &events).await {
            Ok(model) => Event::Ready { seq, model },
            Err((true, reason)) => {
                tracing::warn!(%checkpoint, seq, reason, "checkpoint fetch failed; will retry");
                Event::FetchFailed { seq, reason }
            }
            Err((false, reason)) => {
                tracing::error!(%checkpoint, seq, reason, "checkpoint refused");
                Event::Refused { seq, reason }
            }
        };
        // The receiver is gone only when the agent is shutting down.
        let _ = events.send(event).await;
    }

    /// `Err((retry, reason))`.
    async fn fetch_and_load(
        &self,
        seq: u64,
        checkpoint: &CheckpointId,
        events: &mpsc::Sender<Event<SharedPilot>>,
    ) -> std::result::Result<SharedPilot, (bool, String)> {
        let fetched = self
            .fetcher
            .fetch(checkpoint, &self.trusted, &self.store, |p| {
                tracing::debug!(%checkpoint, done = p.bytes_done, total = p.bytes_total, "fetching checkpoint");
            })
            .await;
        let outcome = match fetched {
            Ok(o) => o,
            Err(e) => return Err((retryable(&e), one_line(&e, MAX_REASON))),
        };
        tracing::info!(
            %checkpoint,
            fetched = outcome.chunks_fetched,
            reused = outcome.chunks_reused,
            refetched = outcome.corrupt_chunks_refetched,
            cached = outcome.already_present,
            "checkpoint verified"
        );
        let _ = events.send(Event::Fetched { seq }).await;
        let this = self.clone();
        let id = checkpoint.clone();
        let manifest = outcome.manifest;
        match tokio::task::spawn_blocking(move || this.load(&id, &manifest)).await {
            Ok(Ok(pilot)) => Ok(pilot),
            Ok(Err(e @ AgentError::Io { .. })) => Err((true, one_line(&e, MAX_REASON))),
            Ok(Err(e)) => Err((false, one_line(&e, MAX_REASON))),
            Err(e) => Err((true, format!("loading task failed: {e}"))),
        }
    }

    /// Loads a checkpoint already in the cache after verifying it again (blocking).
    pub fn load_cached(&self, checkpoint: &CheckpointId) -> Result<SharedPilot> {
        let manifest = self.store.verify_blob(checkpoint)?;
        self.trusted.verify(&manifest)?;
        self.load(checkpoint, &manifest)
    }

    /// Decodes the verified blob of `checkpoint` and probes it (blocking).
    fn load(&self, checkpoint: &CheckpointId, manifest: &CheckpointManifest) -> Result<SharedPilot> {
        let size = manifest.content.total_size;
        if size > self.max_bytes {
            return Err(AgentError::config(
                "checkpoints.max_bytes",
                format!("checkpoint {checkpoint} is {size} bytes, the limit is {}", self.max_bytes),
            ));
        }
        let path = self.store.blob_path(checkpoint)?;
        let blob = std::fs::read(&path).map_err(|e| AgentError::io("read", &path, e))?;
        if blob.len() as u64 != size {
            return Err(AgentError::Transfer(TransferError::BlobMismatch {
                id: checkpoint.clone(),
                reason: format!("blob is {} bytes, the manifest says {size}", blob.len()),
            }));
        }
        let (_sidecar, policy) = decode_policy_blob(&blob, &self.device)?;
        let navigator = NavigatorConfig {
            prior: Some(self.navigator.prior.unwrap_or(prior_kind(manifest.content.prior))),
            ..self.navigator.clone()
        };
        let pilot = PolicyPilot::new(checkpoint.clone(), policy, navigator)?;
        probe(&pilot)?;
        tracing::info!(%checkpoint, step = manifest.content.step, "checkpoint loaded and probed");
        Ok(Arc::new(pilot))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refusals_are_final_and_unavailability_is_retried() {
        let id = CheckpointId::from_sha256(&[1; 32]);
        assert!(retryable(&TransferError::ManifestUnavailable { id: id.clone(), attempts: 3 }));
        assert!(retryable(&TransferError::Deadline { id: id.clone(), deadline: std::time::Duration::from_secs(1) }));
        assert!(!retryable(&TransferError::UnknownSigner { id: id.clone(), signer: "ab".into() }));
        assert!(!retryable(&TransferError::BadSignature { id: id.clone() }));
        assert!(!retryable(&TransferError::ChunkCorrupt { id, index: 0, attempts: 3, corrupt: 3 }));
    }
}
