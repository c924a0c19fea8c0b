//! The loader's engine: one task that owns all state (membership, leases, the ledger) and reacts
//! to Zenoh messages, ticks and commands from the training loop's handle.
//!
//! Single ownership keeps the exactly-once logic free of locks: every change to the ledger
//! happens here, in message order. The handle ([`super::DistributedLoader`]) only sends commands
//! and receives finished batches over a bounded channel (the prefetch depth).

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};
use tracing::{debug, info, warn};
use zenoh::sample::SampleKind;

use navifleet_protocol::{
    AnyMessage, Credit, Keys, LeaseGrant, LeaseRevoke, SampleBatch, ShardAnnouncement, ShardId, TrafficClass,
    WireSample, WorkerId, WorkerProgress, decode, decode_any, encode,
};

use super::batch::Batch;
use super::config::LoaderConfig;
use super::error::{LoaderError, Result};
use super::ledger::{Accepted, Ledger};
use super::mix::DataMix;
use super::order::{Catalogue, CatalogueEntry, epoch_order};
use super::stats::LoaderStats;
use super::workers::{Announced, Workers};

/// Sample shape every delivered sample must have (from the trainer's sample config).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shape {
    /// Observation frames (context + current).
    pub frames: u8,
    /// Image height.
    pub height: u16,
    /// Image width.
    pub width: u16,
    /// Waypoints.
    pub waypoints: u8,
}

/// An epoch as started: what the handle learns before the first batch.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpochInfo {
    /// The epoch.
    pub epoch: u64,
    /// Samples in it.
    pub samples: u64,
    /// Shards in its catalogue.
    pub shards: usize,
    /// Hex sha256 of the catalogue.
    pub catalogue: String,
    /// First position delivered (the resume cursor; 0 for a fresh epoch).
    pub start: u64,
}

/// What the handle asks the engine.
pub(crate) enum Command {
    /// Freeze the catalogue, compute the order and deliver from `start`. With `expect`, the
    /// catalogue digest must match (a resume).
    Start { epoch: u64, start: u64, expect: Option<String>, reply: oneshot::Sender<Result<EpochInfo>> },
}

/// What the engine hands the training loop.
pub(crate) enum Delivery {
    Batch(Batch),
    EpochEnd,
    Failed(LoaderError),
}

struct Lease {
    worker: WorkerId,
    incarnation: u64,
    epoch: u64,
    shard: ShardId,
    /// Sample index → position, for the samples this lease named.
    positions: HashMap<u32, u64>,
    /// Positions it is still responsible for (leased to it, not yet received).
    pending: usize,
    last_progress: Instant,
    /// When the worker said it sent everything (`LeaseDone`).
    done_at: Option<Instant>,
    active: bool,
}

/// How long after `LeaseDone` the last batches may still be in flight: outcomes travel at
/// control priority and overtake bulk batches, so "done" routinely arrives first.
const DONE_GRACE: Duration = Duration::from_millis(1000);

struct Epoch {
    number: u64,
    catalogue: Catalogue,
    ledger: Ledger,
    unreachable_since: HashMap<u32, Instant>,
}

enum Phase {
    Idle,
    Settling {
        epoch: u64,
        start: u64,
        expect: Option<String>,
        reply: oneshot::Sender<Result<EpochInfo>>,
        since: Instant,
    },
    Running(Box<Epoch>),
}

pub(crate) struct Engine {
    session: zenoh::Session,
    keys: Keys,
    cfg: LoaderConfig,
    shape: Shape,
    sample_config: [u8; 32],
    workers: Workers,
    leases: HashMap<u64, Lease>,
    next_lease: u64,
    /// This loader run's id, in credits (workers restart their counts for a new run).
    run: u64,
    phase: Phase,
    catalogue_changed: Instant,
    last_tick: Instant,
    emitted: u64,
    stats: Arc<Mutex<LoaderStats>>,
    out: mpsc::Sender<Delivery>,
    /// Weighted groups the epochs sample by (fine-tuning), if any.
    mix: Option<DataMix>,
}

impl Engine {
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        session: zenoh::Session,
        keys: Keys,
        cfg: LoaderConfig,
        shape: Shape,
        sample_config: [u8; 32],
        stats: Arc<Mutex<LoaderStats>>,
        out: mpsc::Sender<Delivery>,
        lease_base: u64,
        mix: Option<DataMix>,
    ) -> Self {
        Self {
            session,
            keys,
            cfg,
            shape,
            sample_config,
            workers: Workers::default(),
            leases: HashMap::new(),
            next_lease: lease_base,
            run: rand::random(),
            phase: Phase::Idle,
            catalogue_changed: Instant::now(),
            last_tick: Instant::now(),
            emitted: 0,
            stats,
            out,
            mix,
        }
    }

    fn stats(&self) -> std::sync::MutexGuard<'_, LoaderStats> {
        self.stats.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn malformed(&self, reason: &'static str, detail: impl std::fmt::Display) {
        let mut stats = self.stats();
        stats.malformed(reason);
        let n = stats.malformed.get(reason).copied().unwrap_or(0);
        // Log the first few of each reason and then every power of two, so a hostile peer
        // cannot flood the log.
        if n <= 3 || n.is_power_of_two() {
            warn!(reason, count = n, "dropped malformed message: {detail}");
        }
    }

    /// Runs until the handle is dropped.
    pub(crate) async fn run(mut self, mut commands: mpsc::Receiver<Command>) -> Result<()> {
        let tokens = self
            .session
            .liveliness()
            .declare_subscriber(self.keys.workers())
            .history(true)
            .await
            .map_err(|e| navifleet_protocol::Error::zenoh("subscribe worker liveliness", e))?;
        let shards = self.subscribe(self.keys.all_shards()).await?;
        let batches = self.subscribe(self.keys.all_batches()).await?;
        let progress = self.subscribe(self.keys.all_progress()).await?;
        let _token = self
            .session
            .liveliness()
            .declare_token(self.keys.trainer())
            .await
            .map_err(|e| navifleet_protocol::Error::zenoh("declare trainer token", e))?;
        let mut tick = tokio::time::interval(Duration::from_millis(50));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                cmd = commands.recv() => match cmd {
                    Some(Command::Start { epoch, start, expect, reply }) => {
                        self.phase = Phase::Settling { epoch, start, expect, reply, since: Instant::now() };
                    }
                    None => return Ok(()),
                },
                Ok(s) = tokens.recv_async() => self.on_token(s.key_expr().as_str(), s.kind()).await,
                Ok(s) = shards.recv_async() => self.on_shards(s.key_expr().as_str(), &s.payload().to_bytes()),
                Ok(s) = batches.recv_async() => self.on_batch(s.key_expr().as_str(), &s.payload().to_bytes()).await,
                Ok(s) = progress.recv_async() => self.on_progress(s.key_expr().as_str(), &s.payload().to_bytes()).await,
                _ = tick.tick() => self.on_tick().await,
            }
            self.step().await;
        }
    }

    async fn subscribe(
        &self,
        key: String,
    ) -> Result<zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>> {
        Ok(self
            .session
            .declare_subscriber(key.clone())
            .await
            .map_err(|e| navifleet_protocol::Error::zenoh(format!("subscribe {key}"), e))?)
    }

    async fn put(&self, class: TrafficClass, key: String, bytes: Vec<u8>) {
        if let Err(e) = class.apply(self.session.put(key.clone(), bytes)).await {
            warn!(%key, "publish failed: {e}");
        }
    }

    // ---- inputs -------------------------------------------------------------------------

    async fn on_token(&mut self, key: &str, kind: SampleKind) {
        let id = match self.keys.parse_worker(key) {
            Ok(id) => id,
            Err(e) => return self.malformed("token/key", e),
        };
        let now = Instant::now();
        match kind {
            SampleKind::Put => {
                info!(worker = %id, "worker joined");
                let w = self.workers.entry(&id, now);
                w.live = true;
                w.last_beat = now;
                w.stalled = false;
                self.catalogue_changed = now;
            }
            SampleKind::Delete => {
                info!(worker = %id, "worker left (liveliness lost)");
                if let Some(w) = self.workers.get_mut(&id) {
                    w.live = false;
                }
                self.catalogue_changed = now;
                self.take_back(&id, "left", false).await;
            }
        }
    }

    fn on_shards(&mut self, key: &str, bytes: &[u8]) {
        let sender = match self.keys.parse_shards(key) {
            Ok(id) => id,
            Err(e) => return self.malformed("shards/key", e),
        };
        let a: ShardAnnouncement = match decode(bytes) {
            Ok(a) => a,
            Err(e) => return self.malformed("shards/decode", e),
        };
        if a.worker != sender {
            return self.malformed("shards/sender", format!("{} announced on {sender}'s key", a.worker));
        }
        let config_ok = a.sample_config == self.sample_config;
        let now = Instant::now();
        let before = self.workers.get(&sender).map(|w| (w.incarnation, w.shards.len()));
        let (worker, incarnation, count) = (a.worker.clone(), a.incarnation, a.shards.len());
        match self.workers.announce(a, config_ok, now) {
            Announced::Stale => {}
            outcome => {
                if !config_ok {
                    warn!(worker = %worker, "ignoring shards announced under another sample configuration");
                }
                if outcome == Announced::NewIncarnation {
                    info!(worker = %worker, incarnation, shards = count, "worker announced");
                    self.void_incarnation(&worker, incarnation);
                }
                let after = self.workers.get(&sender).map(|w| (w.incarnation, w.shards.len()));
                if before != after {
                    self.catalogue_changed = now;
                }
            }
        }
    }

    async fn on_progress(&mut self, key: &str, bytes: &[u8]) {
        let sender = match self.keys.parse_progress(key) {
            Ok(id) => id,
            Err(e) => return self.malformed("progress/key", e),
        };
        let msg = match decode_any(bytes) {
            Ok(m) => m,
            Err(e) => return self.malformed("progress/decode", e),
        };
        let now = Instant::now();
        match msg {
            AnyMessage::WorkerProgress(WorkerProgress { worker, .. }) if worker == sender => {
                if let Some(w) = self.workers.get_mut(&sender) {
                    w.last_beat = now;
                    if w.stalled {
                        info!(worker = %sender, "worker beats again");
                        w.stalled = false;
                    }
                }
            }
            AnyMessage::LeaseDone(done) if done.worker == sender => {
                if let Some(l) = self.leases.get_mut(&done.lease)
                    && l.worker == sender
                    && l.active
                {
                    // Batches may still be on their way (see DONE_GRACE); the tick re-leases
                    // whatever has not arrived by then.
                    l.done_at.get_or_insert(now);
                }
            }
            AnyMessage::LeaseFailed(failed) if failed.worker == sender => {
                if let Some(l) = self.leases.get(&failed.lease)
                    && l.worker == sender
                {
                    warn!(worker = %sender, lease = failed.lease, retryable = failed.retryable, "lease failed: {}", failed.reason);
                    let shard = l.shard.clone();
                    if !failed.retryable
                        && let Some(w) = self.workers.get_mut(&sender)
                    {
                        w.refused.insert(shard);
                    }
                    self.revoke(failed.lease, "failed", false).await;
                }
            }
            other => self.malformed("progress/kind", format!("{} on {sender}'s progress key", other.kind().name())),
        }
    }

    async fn on_batch(&mut self, key: &str, bytes: &[u8]) {
        let (sender, lease_id) = match self.keys.parse_batch(key) {
            Ok(v) => v,
            Err(e) => return self.malformed("batch/key", e),
        };
        let batch: SampleBatch = match decode(bytes) {
            Ok(b) => b,
            Err(e) => return self.malformed("batch/decode", e),
        };
        if batch.worker != sender || batch.lease != lease_id {
            return self.malformed("batch/sender", format!("batch of {}/{} on key {key}", batch.worker, batch.lease));
        }
        let n = batch.samples.len() as u64;
        // Credit is relative to what the worker sent, whether or not we keep it.
        if let Some(w) = self.workers.get_mut(&sender) {
            w.received += n;
        }
        let Some(lease) = self.leases.get(&lease_id) else {
            self.stats().duplicates += n;
            debug!(lease = lease_id, "batch of an unknown lease dropped");
            return;
        };
        if lease.worker != sender {
            return self.malformed("batch/sender", format!("{sender} sent a batch of {}'s lease", lease.worker));
        }
        let (lease_epoch, lease_shard) = (lease.epoch, lease.shard.clone());
        let mut accepted = Vec::new();
        for s in batch.samples {
            if let Some(reason) = self.misfit(&s, &lease_shard) {
                self.malformed("batch/sample", format!("lease {lease_id}: {reason}"));
                continue;
            }
            match self.leases.get(&lease_id).and_then(|l| l.positions.get(&s.id.index)) {
                Some(&p) => accepted.push((p, s)),
                None => self.malformed("batch/sample", format!("lease {lease_id} never named index {}", s.id.index)),
            }
        }
        if let Some(l) = self.leases.get_mut(&lease_id) {
            l.last_progress = Instant::now();
        }
        let Phase::Running(epoch) = &mut self.phase else { return };
        if epoch.number != lease_epoch {
            self.stats().duplicates += accepted.len() as u64;
            return;
        }
        let mut new = 0u64;
        let mut dup = 0u64;
        let mut settle: Vec<u64> = Vec::new();
        for (p, s) in accepted {
            match epoch.ledger.accept(p, s) {
                Accepted::New { held_by } => {
                    new += 1;
                    settle.extend(held_by);
                }
                Accepted::Duplicate | Accepted::OutOfWindow => dup += 1,
            }
        }
        for holder in settle {
            if let Some(l) = self.leases.get_mut(&holder) {
                l.pending = l.pending.saturating_sub(1);
                let worker = l.worker.clone();
                if l.pending == 0 {
                    l.active = false;
                }
                if let Some(w) = self.workers.get_mut(&worker) {
                    w.outstanding = w.outstanding.saturating_sub(1);
                }
            }
        }
        {
            let mut stats = self.stats();
            stats.received += new;
            stats.duplicates += dup;
            if new > 0 {
                *stats.delivered_by.entry(sender.to_string()).or_default() += new;
            }
        }
        self.send_credit(&sender, false).await;
    }

    /// Why a delivered sample cannot be used, if it cannot.
    fn misfit(&self, s: &WireSample, shard: &ShardId) -> Option<String> {
        let shape = Shape { frames: s.frames, height: s.height, width: s.width, waypoints: s.waypoints };
        if shape != self.shape {
            return Some(format!("shape {shape:?}, the trainer's config needs {:?}", self.shape));
        }
        if &s.id.shard != shard {
            return Some(format!("sample of shard {} in a lease of {shard}", s.id.shard));
        }
        None
    }

    // ---- leases -------------------------------------------------------------------------

    /// A new incarnation of `worker` appeared: the old process's leases will never finish.
    fn void_incarnation(&mut self, worker: &WorkerId, incarnation: u64) {
        let stale: Vec<u64> = self
            .leases
            .iter()
            .filter(|(_, l)| l.active && &l.worker == worker && l.incarnation != incarnation)
            .map(|(&id, _)| id)
            .collect();
        for id in stale {
            self.release_lease(id);
        }
    }

    /// Takes every active lease of `worker` back (gone or stalled), revoking them on the wire
    /// when the worker may still hear it.
    async fn take_back(&mut self, worker: &WorkerId, why: &'static str, notify: bool) {
        let ids: Vec<u64> =
            self.leases.iter().filter(|(_, l)| l.active && &l.worker == worker).map(|(&id, _)| id).collect();
        *self.stats().worker_losses.entry(why.to_owned()).or_default() += 1;
        if !ids.is_empty() {
            info!(worker = %worker, leases = ids.len(), "taking leases back: worker {why}");
        }
        for id in ids {
            self.revoke(id, why, notify).await;
        }
    }

    /// Ends lease `id` and returns its undelivered positions to the pool.
    async fn revoke(&mut self, id: u64, why: &str, notify: bool) {
        let Some(l) = self.leases.get(&id) else { return };
        if !l.active {
            return;
        }
        let worker = l.worker.clone();
        self.release_lease(id);
        self.stats().leases_reassigned += 1;
        if notify {
            let msg = LeaseRevoke { lease: id, reason: why.to_owned() };
            if let Ok(bytes) = encode(&msg) {
                self.put(TrafficClass::Control, self.keys.lease(&worker), bytes).await;
            }
        }
    }

    fn release_lease(&mut self, id: u64) {
        let Some(l) = self.leases.get_mut(&id) else { return };
        l.active = false;
        let pending = std::mem::take(&mut l.pending);
        let positions: Vec<u64> = l.positions.values().copied().collect();
        let worker = l.worker.clone();
        if let Some(w) = self.workers.get_mut(&worker) {
            w.outstanding = w.outstanding.saturating_sub(pending);
        }
        if let Phase::Running(epoch) = &mut self.phase {
            for p in positions {
                epoch.ledger.release(p, id);
            }
        }
    }

    /// Leases unleased positions of the window to workers with room.
    async fn lease_out(&mut self) {
        let Phase::Running(epoch) = &mut self.phase else { return };
        if epoch.ledger.unleased().next().is_none() {
            return; // the common case after a delivery: nothing to lease, nothing to allocate
        }
        // Group unleased positions by shard, in window order.
        let mut groups: BTreeMap<u64, (u32, Vec<u64>)> = BTreeMap::new();
        let mut first_of: HashMap<u32, u64> = HashMap::new();
        for p in epoch.ledger.unleased() {
            let Some(slot) = epoch.ledger.slot(p) else { continue };
            let first = *first_of.entry(slot.shard).or_insert(p);
            groups.entry(first).or_insert_with(|| (slot.shard, Vec::new())).1.push(p);
        }
        let now = Instant::now();
        let mut grants = Vec::new();
        for (_, (shard_idx, positions)) in groups {
            let shard = epoch.catalogue.entries()[shard_idx as usize].shard.clone();
            if !self.workers.anyone_holds(&shard) {
                epoch.unreachable_since.entry(shard_idx).or_insert(now);
                continue;
            }
            epoch.unreachable_since.remove(&shard_idx);
            let mut rest = &positions[..];
            while !rest.is_empty() {
                let Some(id) = self.workers.pick(&shard, self.cfg.worker_outstanding).cloned() else { break };
                let Some(w) = self.workers.get_mut(&id) else { break };
                let room = self.cfg.worker_outstanding - w.outstanding;
                let take = room.min(rest.len());
                let (now_leased, later) = rest.split_at(take);
                rest = later;
                let lease_id = self.next_lease;
                self.next_lease += 1;
                let mut map = HashMap::with_capacity(take);
                let mut indices = Vec::with_capacity(take);
                for &p in now_leased {
                    if epoch.ledger.lease(p, lease_id)
                        && let Some(slot) = epoch.ledger.slot(p)
                    {
                        map.insert(slot.index, p);
                        indices.push(slot.index);
                    }
                }
                w.outstanding += indices.len();
                let incarnation = w.incarnation.unwrap_or_default();
                self.leases.insert(
                    lease_id,
                    Lease {
                        worker: id.clone(),
                        incarnation,
                        epoch: epoch.number,
                        shard: shard.clone(),
                        positions: map,
                        pending: indices.len(),
                        last_progress: now,
                        done_at: None,
                        active: true,
                    },
                );
                grants.push((
                    id,
                    LeaseGrant {
                        lease: lease_id,
                        incarnation,
                        epoch: epoch.number,
                        shard: shard.clone(),
                        indices,
                        deadline_ms: self.cfg.lease_timeout_ms,
                        seed: self.cfg.seed,
                        max_batch_samples: self.cfg.max_batch_samples,
                    },
                ));
            }
        }
        self.stats().leases_granted += grants.len() as u64;
        for (worker, grant) in grants {
            debug!(worker = %worker, lease = grant.lease, samples = grant.indices.len(), "lease granted");
            self.send_credit(&worker, false).await;
            match encode(&grant) {
                Ok(bytes) => self.put(TrafficClass::Control, self.keys.lease(&worker), bytes).await,
                Err(e) => warn!("cannot encode lease: {e}"),
            }
        }
    }

    /// Sends `worker` its credit if it grew (or, with `again`, if it was sent a while ago).
    async fn send_credit(&mut self, worker: &WorkerId, again: bool) {
        let credit = self.cfg.worker_credit as u64;
        let Some(w) = self.workers.get_mut(worker) else { return };
        let Some(incarnation) = w.incarnation else { return };
        let granted = w.received + credit;
        let stale = w.credit_at.is_none_or(|t| t.elapsed() > Duration::from_secs(1));
        if granted <= w.credit_sent && !(again && stale) {
            return;
        }
        w.credit_sent = w.credit_sent.max(granted);
        w.credit_at = Some(Instant::now());
        let msg = Credit { incarnation, trainer: self.run, lease: None, granted: w.credit_sent };
        if let Ok(bytes) = encode(&msg) {
            self.put(TrafficClass::Control, self.keys.credit(worker), bytes).await;
        }
    }

    // ---- time ---------------------------------------------------------------------------

    async fn on_tick(&mut self) {
        let now = Instant::now();
        let stall = LoaderConfig::ms(self.cfg.stall_timeout_ms);
        // If this task itself did not run for a while (a starved process), heartbeats may be
        // waiting unread: judging stalls now would blame the workers for our own delay.
        let we_ran = now.duration_since(self.last_tick) < stall / 2;
        self.last_tick = now;
        if we_ran {
            for id in self.workers.check_stalls(now, stall) {
                warn!(worker = %id, "worker stalled: no heartbeat for {} ms", self.cfg.stall_timeout_ms);
                self.take_back(&id, "stalled", true).await;
            }
        }
        let timeout = LoaderConfig::ms(self.cfg.lease_timeout_ms);
        let late: Vec<u64> = self
            .leases
            .iter()
            .filter(|(_, l)| l.active && now.duration_since(l.last_progress) > timeout)
            .map(|(&id, _)| id)
            .collect();
        for id in late {
            warn!(lease = id, "lease timed out: nothing delivered for {} ms", self.cfg.lease_timeout_ms);
            self.revoke(id, "timed out", true).await;
        }
        let short: Vec<(u64, usize)> = self
            .leases
            .iter()
            .filter(|(_, l)| l.active && l.done_at.is_some_and(|t| now.duration_since(t) > DONE_GRACE))
            .map(|(&id, l)| (id, l.pending))
            .collect();
        for (id, missing) in short {
            // Sent but never arrived (a batch lost with a broken link): lease those again.
            warn!(lease = id, missing, "lease done but samples missing; leasing them again");
            self.revoke(id, "done with samples missing", false).await;
        }
        let ids: Vec<WorkerId> = self.workers.iter().filter(|(_, w)| w.eligible()).map(|(id, _)| id.clone()).collect();
        for id in ids {
            self.send_credit(&id, true).await;
        }
        if let Phase::Running(epoch) = &self.phase
            && let Some(err) = self.unreachable(epoch, now)
        {
            self.fail(err).await;
        }
    }

    /// The epoch's failure if a needed shard has had no eligible worker for the timeout. The
    /// error names every shard with undelivered samples that no one serves now, not just the
    /// ones the window has reached, so the operator sees the whole loss at once.
    fn unreachable(&self, epoch: &Epoch, now: Instant) -> Option<LoaderError> {
        let limit = LoaderConfig::ms(self.cfg.unreachable_timeout_ms);
        let waited = epoch.unreachable_since.values().map(|t| now.duration_since(*t)).max()?;
        if waited < limit {
            return None;
        }
        let orphan: Vec<bool> =
            epoch.catalogue.entries().iter().map(|e| !self.workers.anyone_holds(&e.shard)).collect();
        let mut missing_per_shard = vec![0u64; orphan.len()];
        for p in epoch.ledger.base()..epoch.ledger.len() {
            if let Some(slot) = epoch.ledger.slot(p)
                && orphan[slot.shard as usize]
                && !matches!(epoch.ledger.entry(p), Some(super::ledger::Entry::Received(_)))
            {
                missing_per_shard[slot.shard as usize] += 1;
            }
        }
        let shards: Vec<ShardId> = missing_per_shard
            .iter()
            .enumerate()
            .filter(|(_, n)| **n > 0)
            .map(|(i, _)| epoch.catalogue.entries()[i].shard.clone())
            .collect();
        Some(LoaderError::ShardsUnreachable {
            epoch: epoch.number,
            shards,
            missing: missing_per_shard.iter().sum(),
            waited_ms: u64::try_from(waited.as_millis()).unwrap_or(u64::MAX),
        })
    }

    async fn fail(&mut self, err: LoaderError) {
        warn!("epoch failed: {err}");
        let active: Vec<u64> = self.leases.iter().filter(|(_, l)| l.active).map(|(&id, _)| id).collect();
        for id in active {
            self.revoke(id, "epoch failed", true).await;
        }
        self.phase = Phase::Idle;
        let _ = self.out.send(Delivery::Failed(err)).await;
    }

    // ---- progress -----------------------------------------------------------------------

    /// After any input: start a settled epoch, lease, emit ready batches.
    async fn step(&mut self) {
        if matches!(self.phase, Phase::Settling { .. }) {
            self.try_start();
        }
        if matches!(self.phase, Phase::Running(_)) {
            self.lease_out().await;
            self.emit().await;
        }
    }

    /// The catalogue of eligible workers, as it stands.
    fn current_catalogue(&self) -> Catalogue {
        let catalogue = Catalogue::new(
            self.workers
                .iter()
                .filter(|(_, w)| w.live)
                .flat_map(|(_, w)| w.shards.iter())
                .map(|(shard, &samples)| CatalogueEntry { shard: shard.clone(), samples })
                .collect(),
        );
        match &self.mix {
            Some(mix) => catalogue.mixed(mix),
            None => catalogue,
        }
    }

    fn try_start(&mut self) {
        let Phase::Settling { since, epoch, .. } = &self.phase else { return };
        let (since, epoch_no) = (*since, *epoch);
        let settled = self.catalogue_changed.elapsed() >= LoaderConfig::ms(self.cfg.catalogue_settle_ms);
        let live = self.workers.live();
        let catalogue = self.current_catalogue();
        let ready = settled && live >= self.cfg.min_workers && !catalogue.is_empty();
        if !ready {
            if since.elapsed() > LoaderConfig::ms(self.cfg.catalogue_timeout_ms)
                && let Phase::Settling { reply, .. } = std::mem::replace(&mut self.phase, Phase::Idle)
            {
                let reason = format!(
                    "{live} live worker(s) (need {}), {} shard(s), settled: {settled}",
                    self.cfg.min_workers,
                    catalogue.entries().len()
                );
                let _ = reply.send(Err(LoaderError::NoCatalogue { epoch: epoch_no, reason }));
            }
            return;
        }
        let Phase::Settling { epoch, start, expect, reply, .. } = std::mem::replace(&mut self.phase, Phase::Idle)
        else {
            return;
        };
        let digest = hex::encode(catalogue.digest());
        if let Some(expect) = expect
            && expect != digest
        {
            let reason = format!("saved {expect}, now {digest} over {} shard(s)", catalogue.entries().len());
            let _ = reply.send(Err(LoaderError::CatalogueChanged { epoch, reason }));
            return;
        }
        let mut order = epoch_order(&catalogue, self.cfg.seed, epoch, self.cfg.shuffle_block);
        if !self.cfg.keep_last {
            order.truncate(order.len() - order.len() % self.cfg.batch_size);
        }
        let samples = order.len() as u64;
        if start > samples {
            let _ = reply.send(Err(LoaderError::BadState(format!("cursor {start} beyond {samples} samples"))));
            return;
        }
        let info = EpochInfo { epoch, samples, shards: catalogue.entries().len(), catalogue: digest, start };
        info!(epoch, samples, shards = info.shards, start, "epoch starts");
        let ledger = Ledger::new(order, start, self.cfg.window);
        // Every earlier lease refers to positions of another ledger: void them all (late
        // batches of them are counted as duplicates), and with them every worker's backlog.
        self.leases.clear();
        for (_, w) in self.workers.iter_mut() {
            w.outstanding = 0;
        }
        self.phase =
            Phase::Running(Box::new(Epoch { number: epoch, catalogue, ledger, unreachable_since: HashMap::new() }));
        let _ = reply.send(Ok(info));
    }

    /// Hands finished batches to the training loop while there is room in the prefetch queue.
    async fn emit(&mut self) {
        loop {
            let Phase::Running(epoch) = &mut self.phase else { return };
            if epoch.ledger.finished() {
                let number = epoch.number;
                self.phase = Phase::Idle;
                self.leases.retain(|_, l| l.active);
                info!(epoch = number, "epoch delivered");
                let _ = self.out.send(Delivery::EpochEnd).await;
                return;
            }
            let remaining = epoch.ledger.len() - epoch.ledger.base();
            let want = usize::try_from(remaining).unwrap_or(usize::MAX).min(self.cfg.batch_size);
            // One slot stays free for the end-of-epoch or failure marker, so sending it never
            // blocks this task.
            if epoch.ledger.ready() < want || self.out.capacity() <= 1 {
                return;
            }
            let first = epoch.ledger.base();
            let samples = epoch.ledger.take(want);
            let number = epoch.number;
            self.emitted += 1;
            if self.emitted.is_multiple_of(64) {
                // Forget finished leases whose samples were all used: late copies of them
                // would be duplicates anyway, and are counted as such.
                let base = first + want as u64;
                self.leases.retain(|_, l| l.active || l.positions.values().any(|&p| p >= base));
            }
            match Batch::assemble(number, first, samples) {
                Ok(batch) => {
                    if self.out.send(Delivery::Batch(batch)).await.is_err() {
                        return;
                    }
                }
                Err(e) => return self.fail(e).await,
            }
        }
    }
}
