//! Turning the loop's [`PublishRequest`]s into signed checkpoints: the blob goes into the
//! content-addressed store (atomic, signed manifest), the newest is announced on `ckpt/latest`
//! (with history, so late joiners see it), and old ones are pruned (keep the last N plus every
//! pinned one: promoted, evaluated best, or a parent still in use).

use std::collections::HashSet;
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use navifleet_policy::PriorKind;
use navifleet_protocol::transfer::{CheckpointServer, CheckpointStore, ManifestDraft, TrainerKey};
use navifleet_protocol::{
    CheckpointAnnouncement, CheckpointId, CheckpointManifest, EvalSummary, WireActionStats, WirePrior,
};

use crate::train::PublishRequest;

/// The prior on the wire.
pub fn wire_prior(p: PriorKind) -> WirePrior {
    match p {
        PriorKind::Gaussian => WirePrior::Gaussian,
        PriorKind::Rule => WirePrior::Rule,
        PriorKind::Cvae => WirePrior::Cvae,
    }
}

/// Unix time in milliseconds.
pub fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

/// The trainer's checkpoint side: store, key, server and retention.
pub struct Publisher {
    store: Arc<CheckpointStore>,
    key: TrainerKey,
    server: Option<CheckpointServer>,
    runtime: Option<tokio::runtime::Handle>,
    chunk_size: u32,
    keep_last: usize,
    pinned: HashSet<CheckpointId>,
}

impl Publisher {
    /// A publisher over `store`, signing with `key`. With a server (and the runtime it runs on),
    /// every checkpoint is also announced on `ckpt/latest`.
    pub fn new(
        store: Arc<CheckpointStore>,
        key: TrainerKey,
        server: Option<(CheckpointServer, tokio::runtime::Handle)>,
        chunk_size: u32,
        keep_last: usize,
    ) -> Self {
        let (server, runtime) = match server {
            Some((s, h)) => (Some(s), Some(h)),
            None => (None, None),
        };
        Self { store, key, server, runtime, chunk_size, keep_last, pinned: HashSet::new() }
    }

    /// The store.
    pub fn store(&self) -> &Arc<CheckpointStore> {
        &self.store
    }

    /// Keeps `id` through pruning (promoted or evaluated checkpoints).
    pub fn pin(&mut self, id: CheckpointId) {
        self.pinned.insert(id);
    }

    /// Signs, stores, announces and prunes. Call from a plain thread (not the runtime).
    pub fn publish(&mut self, req: PublishRequest<'_>) -> Result<CheckpointManifest> {
        let stats = req.config.action_stats;
        let parent = match &req.progress.last_checkpoint {
            Some(id) => Some(CheckpointId::new(id.as_str()).context("the run's last checkpoint id is not valid")?),
            None => None,
        };
        let draft = ManifestDraft {
            parent,
            model_config_json: serde_json::to_string(req.config)?,
            action_stats: WireActionStats { min: stats.min, max: stats.max },
            prior: wire_prior(req.config.prior.kind),
            step: req.progress.global_step,
            epoch: req.progress.loader.epoch,
            loader_cursor: req.progress.loader.to_json().into_bytes(),
            eval: None,
            created_at_ms: now_ms(),
        };
        let manifest = self.store.publish(&req.blob, draft, self.chunk_size, &self.key)?;
        let c = &manifest.content;
        tracing::info!(id = %c.id, step = c.step, bytes = c.total_size, reason = req.reason, "published checkpoint");
        self.announce(&manifest, None)?;
        let mut keep = self.pinned.clone();
        keep.insert(c.id.clone());
        // What robots run or may roll back to (written by the rollout daemon, possibly another
        // process) is never pruned; when that set cannot be read, nothing is.
        match crate::rollout::deployed::load(self.store.root()) {
            Ok(deployed) => {
                keep.extend(deployed);
                for gone in self.store.prune(self.keep_last, &keep)? {
                    tracing::info!(id = %gone, "pruned checkpoint");
                }
            }
            Err(e) => tracing::warn!("not pruning checkpoints: the deployed set is unreadable: {e}"),
        }
        Ok(manifest)
    }

    /// Records an evaluation summary in a checkpoint's manifest (re-signed, same id) and
    /// announces it again so rollout controllers see the result.
    pub fn record_eval(&mut self, id: &CheckpointId, summary: EvalSummary) -> Result<CheckpointManifest> {
        let manifest = self.store.manifest(id)?;
        let mut content = manifest.content.clone();
        content.eval = Some(summary.clone());
        let manifest = self.store.update_manifest(id, content, &self.key)?;
        self.announce(&manifest, Some(summary))?;
        Ok(manifest)
    }

    fn announce(&self, m: &CheckpointManifest, eval: Option<EvalSummary>) -> Result<()> {
        let (Some(server), Some(rt)) = (&self.server, &self.runtime) else { return Ok(()) };
        let c = &m.content;
        let ann = CheckpointAnnouncement {
            id: c.id.clone(),
            parent: c.parent.clone(),
            step: c.step,
            epoch: c.epoch,
            total_size: c.total_size,
            created_at_ms: c.created_at_ms,
            eval: eval.or_else(|| c.eval.clone()),
        };
        rt.block_on(server.announce(&ann))?;
        Ok(())
    }
}
