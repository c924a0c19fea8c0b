//! The training data plane: shard announcements, leases, credits, progress (issue 4).
//!
//! The trainer is the only authority on which sample goes where: it leases exact index lists and
//! workers build exactly those. Messages are idempotent where loss or duplication is possible
//! (announcements are full sets, credits are cumulative).

use serde::{Deserialize, Serialize};

use super::{check_len, invalid};
use crate::error::Result;
use crate::ids::{ShardId, WorkerId};
use crate::kind::{Kind, Validate};

/// Longest free-text field (episode ids, failure reasons), in bytes.
pub const MAX_TEXT_LEN: usize = 1024;
/// Most sample indices in one lease.
pub const MAX_LEASE_INDICES: usize = 1 << 18;

/// One shard a worker can serve.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardInfo {
    /// Content-derived id ([`ShardId::from_content_hash`]): two workers holding the same file
    /// announce the same shard, so the ledger counts it once and can lease it to either.
    pub shard: ShardId,
    /// Samples the shard yields under the deployment's sample config; the ledger plans epochs
    /// from these counts without reading any data.
    pub samples: u32,
    /// sha256 of the episode file, so the trainer can tell a changed file from the same one.
    #[serde(with = "serde_bytes")]
    pub content_hash: [u8; 32],
    /// The episode's id from its metadata (free text, may contain `/`), for logs and provenance.
    pub episode: String,
    /// File size, for balancing and progress estimates.
    pub bytes: u64,
}

/// Everything a worker serves, sent on join and on every change. Always the full set (not a
/// delta), so a lost or duplicated announcement is harmless.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardAnnouncement {
    /// The announcing worker (also in the key; checked to match by the receiver).
    pub worker: WorkerId,
    /// Random per worker process start: a restarted worker's announcements supersede the old
    /// process's even though its `seq` restarts at 0.
    pub incarnation: u64,
    /// Increases with every announcement of this incarnation; older ones are ignored.
    pub seq: u64,
    /// Digest of the sample configuration the counts were computed under (the dataset crate's
    /// `SampleConfig::digest`). The trainer ignores shards counted under a configuration other
    /// than its own: their counts and sample shapes would not be what it plans and trains on.
    #[serde(with = "serde_bytes")]
    pub sample_config: [u8; 32],
    /// The shards.
    pub shards: Vec<ShardInfo>,
}

impl Validate for ShardAnnouncement {
    fn validate(&self) -> Result<()> {
        match self.shards.iter().position(|s| s.episode.len() > MAX_TEXT_LEN) {
            Some(i) => Err(invalid(Kind::ShardAnnouncement, format!("shards[{i}].episode"), "is too long")),
            None => Ok(()),
        }
    }
}

/// A lease: build exactly these samples of this shard, in this order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LeaseGrant {
    /// Unique per trainer run; batches, credits and outcomes refer to it.
    pub lease: u64,
    /// The worker process the lease is for (its announcements' `incarnation`): a worker that
    /// restarted under the same id ignores grants meant for the process before it, whose
    /// leases the trainer has already reassigned.
    pub incarnation: u64,
    /// The epoch the samples belong to: the ledger accounts per epoch, and a late batch from an
    /// old epoch is recognised and dropped.
    pub epoch: u64,
    /// The shard to read.
    pub shard: ShardId,
    /// Sample indices within the shard, in the order to build them. The trainer's deterministic
    /// shuffle decides this, so a resumed run leases the same samples.
    pub indices: Vec<u32>,
    /// Milliseconds from receipt in which the lease must be done before the trainer may re-lease
    /// it elsewhere. Relative because worker and trainer clocks are not synchronised.
    pub deadline_ms: u64,
    /// Seed for the sample's random choices (goal, negatives, augmentation): samples are a
    /// function of (seed, shard, index), not of which worker builds them.
    pub seed: u64,
    /// Most samples per [`SampleBatch`](super::SampleBatch), so batches stay under the bulk limit.
    pub max_batch_samples: u32,
}

impl Validate for LeaseGrant {
    fn validate(&self) -> Result<()> {
        let bad = |field: &str, reason: String| Err(invalid(Kind::LeaseGrant, field, reason));
        if self.indices.is_empty() || self.indices.len() > MAX_LEASE_INDICES {
            return bad("indices", format!("must hold 1..={MAX_LEASE_INDICES} indices, has {}", self.indices.len()));
        }
        let mut sorted = self.indices.clone();
        sorted.sort_unstable();
        if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
            return bad("indices", format!("index {} appears twice", w[0]));
        }
        if self.max_batch_samples == 0 {
            return bad("max_batch_samples", "must be >= 1".into());
        }
        Ok(())
    }
}

/// Withdraws a lease (worker left the ledger's plan, epoch ended, deadline passed). The worker
/// stops building and sends nothing more for it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LeaseRevoke {
    /// The lease withdrawn.
    pub lease: u64,
    /// Why, for the worker's log.
    pub reason: String,
}

impl Validate for LeaseRevoke {
    fn validate(&self) -> Result<()> {
        check_len(Kind::LeaseRevoke, "reason", &self.reason, MAX_TEXT_LEN)
    }
}

/// Flow control: how many samples the worker may have sent in total. Cumulative within one
/// (worker process, trainer run) pair, so a duplicated or reordered credit changes nothing (the
/// worker keeps the maximum it has seen); a credit from a new trainer run restarts the count,
/// since that trainer cannot know what the worker sent to the one before it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Credit {
    /// The worker process the credit is for (its announcements' `incarnation`): cumulative
    /// counts restart with a new process, so a credit meant for an earlier one is ignored.
    pub incarnation: u64,
    /// The trainer run the credit comes from (random per loader start).
    pub trainer: u64,
    /// The lease this credit is for; `None` for the worker-level budget shared by all its leases.
    pub lease: Option<u64>,
    /// Total samples granted so far in this scope (not an increment).
    pub granted: u64,
}

impl Validate for Credit {}

/// Progress on one lease, inside a heartbeat.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LeaseProgress {
    /// The lease.
    pub lease: u64,
    /// Samples of it sent so far.
    pub sent: u64,
}

/// Periodic heartbeat: lets the trainer tell a slow worker from a stalled one (liveliness only
/// says the process is there) and see backpressure.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WorkerProgress {
    /// The worker.
    pub worker: WorkerId,
    /// Increases with every heartbeat; a stalled counter with live liveliness means a hang.
    pub seq: u64,
    /// Leases in progress and how far each is.
    pub leases: Vec<LeaseProgress>,
    /// Samples sent since the worker started, all leases.
    pub samples_sent: u64,
    /// Samples built and waiting for credit: high means the trainer is the bottleneck.
    pub queue_depth: u32,
    /// Milliseconds since the worker process started.
    pub uptime_ms: u64,
}

impl Validate for WorkerProgress {}

/// The worker sent every sample of a lease.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LeaseDone {
    /// The lease.
    pub lease: u64,
    /// The worker.
    pub worker: WorkerId,
    /// Batches sent (seq 0..batches): the trainer checks it has them all before closing the lease.
    pub batches: u32,
    /// Samples sent.
    pub samples: u64,
}

impl Validate for LeaseDone {}

/// The worker cannot finish a lease; the trainer re-leases the samples it has not received.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LeaseFailed {
    /// The lease.
    pub lease: u64,
    /// The worker.
    pub worker: WorkerId,
    /// What went wrong (file unreadable, out of memory, ...).
    pub reason: String,
    /// False if the same worker will fail again (e.g. a corrupt file): lease elsewhere.
    pub retryable: bool,
}

impl Validate for LeaseFailed {
    fn validate(&self) -> Result<()> {
        check_len(Kind::LeaseFailed, "reason", &self.reason, MAX_TEXT_LEN)
    }
}
