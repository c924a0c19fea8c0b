//! The lease table: the leases a worker holds, what each has handed to the builders, built and
//! sent, and the credits that bound sending. It does no I/O and keeps no clock: the driver
//! (`net.rs`) steps it with decoded messages and builder results and drains [`Outgoing`]s to
//! publish, so every rule of the data plane's worker side is unit-tested here without a network.
//!
//! Accounting: a sample *reserves* a queue slot when a builder takes it and frees it when it is
//! sent or dropped, so built samples plus samples being built never exceed `max_queued`, and the
//! builders stop when the queue is full. Slots are kept per lease in `indices` order, so a batch
//! is always the next run of the lease's samples, whatever order the builders finish in.

use std::collections::{BTreeMap, VecDeque};

use navifleet_protocol::{
    Credit, LeaseDone, LeaseFailed, LeaseGrant, LeaseProgress, SampleBatch, ShardId, WireSample, WorkerId,
};

/// Most per-lease credits kept for leases not (yet) held, e.g. a credit that overtook its grant.
pub const MAX_PENDING_CREDITS: usize = 1024;
/// Bytes a sample adds to an encoded batch beyond its image and action buffers (ids, shapes,
/// length prefixes), rounded up generously.
const SAMPLE_OVERHEAD: usize = 128;

/// The table's bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TableLimits {
    /// Leases held at once; a grant beyond it is refused as retryable.
    pub max_leases: usize,
    /// Samples being built or waiting to be sent, all leases together.
    pub max_queued: usize,
    /// Largest encoded batch body, bytes (keeps every batch under the bulk size limit).
    pub max_batch_bytes: usize,
}

/// One sample for a builder to build.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Work {
    /// The lease it belongs to.
    pub lease: u64,
    /// Which acceptance of that lease id (a lease dropped and granted again under the same id
    /// must not receive the old one's samples).
    pub token: u64,
    /// Position within the lease's `indices`.
    pub pos: usize,
    /// The shard, for the sample's id.
    pub shard: ShardId,
    /// The shard's episode in the dataset.
    pub episode: usize,
    /// The sample index within the shard.
    pub index: u32,
    /// The lease's seed.
    pub seed: u64,
    /// The lease's epoch.
    pub epoch: u64,
}

/// Why a sample could not be built.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BuildFailure {
    /// What went wrong, for the trainer's log.
    pub reason: String,
    /// False when the same worker would fail again (the error is in the file).
    pub retryable: bool,
}

/// Something the driver must publish.
#[derive(Debug, Clone, PartialEq)]
pub enum Outgoing {
    /// Samples of a lease, on the lease's batch key.
    Batch(SampleBatch),
    /// A lease finished, on the progress key.
    Done(LeaseDone),
    /// A lease failed or was refused, on the progress key.
    Failed(LeaseFailed),
}

/// What became of a grant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GrantOutcome {
    /// The lease is held and its samples will be built.
    Accepted,
    /// Meant for another process under this worker id: ignored.
    WrongIncarnation,
    /// The lease is already held: ignored (grants are idempotent).
    Duplicate,
    /// Refused; a `LeaseFailed` is queued.
    Refused,
}

/// Totals since the worker started, for the heartbeat and the final report.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Leases accepted.
    pub leases_accepted: u64,
    /// Leases finished with `LeaseDone`.
    pub leases_done: u64,
    /// Leases that failed or were refused.
    pub leases_failed: u64,
    /// Leases revoked by the trainer or dropped because it left.
    pub leases_revoked: u64,
    /// Grants and credits ignored (other incarnation, duplicates).
    pub ignored: u64,
    /// Batches sent.
    pub batches_sent: u64,
    /// Samples sent, all leases (what the worker-level credit bounds).
    pub samples_sent: u64,
}

impl std::ops::AddAssign for Counters {
    /// Totals over the worker's serving periods (it restarts serving after a rescan).
    fn add_assign(&mut self, o: Counters) {
        self.leases_accepted += o.leases_accepted;
        self.leases_done += o.leases_done;
        self.leases_failed += o.leases_failed;
        self.leases_revoked += o.leases_revoked;
        self.ignored += o.ignored;
        self.batches_sent += o.batches_sent;
        self.samples_sent += o.samples_sent;
    }
}

/// One held lease.
#[derive(Debug)]
struct Lease {
    token: u64,
    shard: ShardId,
    episode: usize,
    indices: Vec<u32>,
    seed: u64,
    epoch: u64,
    max_batch: usize,
    /// Positions below this were handed to builders.
    next_build: usize,
    /// Positions below this were sent.
    next_send: usize,
    /// Positions `next_send..next_build`: built (`Some`) or being built (`None`).
    slots: VecDeque<Option<WireSample>>,
    /// Largest per-lease credit seen (`None`: none received, the lease scope does not apply).
    credit: Option<u64>,
    /// Seq of the next batch.
    seq: u32,
}

impl Lease {
    fn built(&self) -> usize {
        self.slots.iter().filter(|s| s.is_some()).count()
    }
}

/// Finished lease ids remembered to recognise late grant copies (a few minutes of leases).
const FINISHED_MEMORY: usize = 1024;

/// The worker's leases and credits (see the module docs).
#[derive(Debug)]
pub struct LeaseTable {
    worker: WorkerId,
    incarnation: u64,
    limits: TableLimits,
    leases: BTreeMap<u64, Lease>,
    /// Leases with samples left to hand out, round robin.
    build_order: VecDeque<u64>,
    /// The lease that sent last: sending resumes after it, so leases take turns.
    send_cursor: u64,
    /// Largest worker-level credit seen from the current trainer run (`None`: none received).
    worker_credit: Option<u64>,
    /// The trainer run the credits are from; a new one restarts the count.
    credit_trainer: Option<u64>,
    /// Samples sent before the current trainer run's first credit: its credits count from here.
    sent_base: u64,
    /// Per-lease credits for leases not held.
    pending_credits: BTreeMap<u64, u64>,
    /// Leases finished lately, oldest first (bounded by [`FINISHED_MEMORY`]): a late copy of
    /// their grant (the trainer never reuses a lease id) is a duplicate, not a new lease.
    finished: VecDeque<u64>,
    /// Samples being built or waiting to be sent.
    reserved: usize,
    next_token: u64,
    outbox: VecDeque<Outgoing>,
    counters: Counters,
}

impl LeaseTable {
    /// An empty table for worker process `incarnation`.
    pub fn new(worker: WorkerId, incarnation: u64, limits: TableLimits) -> Self {
        LeaseTable {
            worker,
            incarnation,
            limits,
            leases: BTreeMap::new(),
            build_order: VecDeque::new(),
            send_cursor: 0,
            worker_credit: None,
            credit_trainer: None,
            sent_base: 0,
            pending_credits: BTreeMap::new(),
            finished: VecDeque::new(),
            reserved: 0,
            next_token: 0,
            outbox: VecDeque::new(),
            counters: Counters::default(),
        }
    }

    /// Handles a grant. `lookup` gives the episode and sample count of a shard this worker serves.
    pub fn grant(&mut self, g: LeaseGrant, lookup: impl FnOnce(&ShardId) -> Option<(usize, u32)>) -> GrantOutcome {
        if g.incarnation != self.incarnation {
            self.counters.ignored += 1;
            return GrantOutcome::WrongIncarnation;
        }
        if self.leases.contains_key(&g.lease) || self.finished.contains(&g.lease) {
            self.counters.ignored += 1;
            return GrantOutcome::Duplicate;
        }
        let Some((episode, samples)) = lookup(&g.shard) else {
            return self.refuse(g.lease, format!("shard {} is not served by this worker", g.shard), false);
        };
        if let Some(&bad) = g.indices.iter().find(|&&i| i >= samples) {
            return self.refuse(
                g.lease,
                format!("index {bad} is out of range: shard {} has {samples}", g.shard),
                false,
            );
        }
        if self.leases.len() >= self.limits.max_leases {
            let reason = format!("worker holds {} leases already (its limit)", self.leases.len());
            return self.refuse(g.lease, reason, true);
        }
        let token = self.next_token;
        self.next_token += 1;
        let lease = Lease {
            token,
            shard: g.shard,
            episode,
            indices: g.indices,
            seed: g.seed,
            epoch: g.epoch,
            max_batch: usize::try_from(g.max_batch_samples).unwrap_or(usize::MAX).max(1),
            next_build: 0,
            next_send: 0,
            slots: VecDeque::new(),
            credit: self.pending_credits.remove(&g.lease),
            seq: 0,
        };
        self.leases.insert(g.lease, lease);
        self.build_order.push_back(g.lease);
        self.counters.leases_accepted += 1;
        GrantOutcome::Accepted
    }

    fn refuse(&mut self, lease: u64, reason: String, retryable: bool) -> GrantOutcome {
        self.counters.leases_failed += 1;
        self.outbox.push_back(Outgoing::Failed(LeaseFailed { lease, worker: self.worker.clone(), reason, retryable }));
        GrantOutcome::Refused
    }

    /// Withdraws a lease: nothing more is built or sent for it. False if it was not held.
    pub fn revoke(&mut self, lease: u64) -> bool {
        self.pending_credits.remove(&lease);
        if self.remove(lease) {
            self.counters.leases_revoked += 1;
            true
        } else {
            false
        }
    }

    /// Drops every lease (the trainer that granted them is gone); returns how many.
    pub fn drop_all(&mut self) -> usize {
        let ids: Vec<u64> = self.leases.keys().copied().collect();
        for &id in &ids {
            self.remove(id);
        }
        self.pending_credits.clear();
        self.counters.leases_revoked += ids.len() as u64;
        ids.len()
    }

    /// Removes a lease and frees its built samples' slots (slots being built are freed when
    /// their builder reports back).
    fn remove(&mut self, lease: u64) -> bool {
        let Some(l) = self.leases.remove(&lease) else { return false };
        self.reserved = self.reserved.saturating_sub(l.built());
        self.build_order.retain(|&id| id != lease);
        true
    }

    /// Handles a credit; false if it was ignored (meant for another incarnation).
    pub fn credit(&mut self, c: &Credit) -> bool {
        if c.incarnation != self.incarnation {
            self.counters.ignored += 1;
            return false;
        }
        if self.credit_trainer != Some(c.trainer) {
            // A new trainer run counts from zero: what was sent to its predecessor is not its
            // business, and its cumulative numbers start over.
            self.credit_trainer = Some(c.trainer);
            self.sent_base = self.counters.samples_sent;
            self.worker_credit = None;
            self.pending_credits.clear();
            for l in self.leases.values_mut() {
                l.credit = None;
            }
        }
        match c.lease {
            None => self.worker_credit = Some(self.worker_credit.unwrap_or(0).max(c.granted)),
            Some(id) => match self.leases.get_mut(&id) {
                Some(l) => l.credit = Some(l.credit.unwrap_or(0).max(c.granted)),
                None => {
                    let entry = self.pending_credits.entry(id).or_insert(0);
                    *entry = (*entry).max(c.granted);
                    while self.pending_credits.len() > MAX_PENDING_CREDITS {
                        self.pending_credits.pop_first();
                    }
                }
            },
        }
        true
    }

    /// The next sample to build, reserving its queue slot; `None` when the queue is full or
    /// nothing is left to build. Leases take turns; within a lease, `indices` order. A lease
    /// with a credit of its own is not built beyond it, so it cannot fill the queue that
    /// other leases need.
    pub fn take_work(&mut self) -> Option<Work> {
        if self.reserved >= self.limits.max_queued {
            return None;
        }
        for _ in 0..self.build_order.len() {
            let id = self.build_order.pop_front()?;
            let Some(l) = self.leases.get_mut(&id) else { continue };
            if l.next_build >= l.indices.len() {
                continue;
            }
            if l.credit.is_some_and(|c| l.next_build as u64 >= c) {
                self.build_order.push_back(id);
                continue;
            }
            let pos = l.next_build;
            l.next_build += 1;
            l.slots.push_back(None);
            self.reserved += 1;
            if l.next_build < l.indices.len() {
                self.build_order.push_back(id);
            }
            return Some(Work {
                lease: id,
                token: l.token,
                pos,
                shard: l.shard.clone(),
                episode: l.episode,
                index: l.indices[pos],
                seed: l.seed,
                epoch: l.epoch,
            });
        }
        None
    }

    /// A builder's result for `work`. A failure fails the whole lease; a result for a lease no
    /// longer held (revoked, failed) only frees its slot.
    pub fn built(&mut self, work: &Work, result: Result<WireSample, BuildFailure>) {
        let held = self.leases.get_mut(&work.lease).filter(|l| l.token == work.token);
        let Some(l) = held else {
            self.reserved = self.reserved.saturating_sub(1);
            return;
        };
        match result {
            Ok(sample) => {
                if let Some(slot) = work.pos.checked_sub(l.next_send).and_then(|i| l.slots.get_mut(i)) {
                    *slot = Some(sample);
                } else {
                    // Not a slot of this lease (cannot happen for work this table handed out).
                    self.reserved = self.reserved.saturating_sub(1);
                }
            }
            Err(f) => {
                self.reserved = self.reserved.saturating_sub(1);
                self.remove(work.lease);
                self.counters.leases_failed += 1;
                let reason = format!("sample {} of shard {}: {}", work.index, work.shard, f.reason);
                self.outbox.push_back(Outgoing::Failed(LeaseFailed {
                    lease: work.lease,
                    worker: self.worker.clone(),
                    reason: clip(reason),
                    retryable: f.retryable,
                }));
            }
        }
    }

    /// Fails a held lease from outside the table (e.g. a batch that could not be encoded).
    pub fn fail(&mut self, lease: u64, reason: String, retryable: bool) {
        if self.remove(lease) {
            self.refuse(lease, clip(reason), retryable);
        }
    }

    /// The next message to publish, if any: outcomes first, then a batch of whichever lease is
    /// next in turn and has one ready within credit.
    pub fn poll(&mut self) -> Option<Outgoing> {
        if let Some(out) = self.outbox.pop_front() {
            return Some(out);
        }
        let after = self.leases.range(self.send_cursor.saturating_add(1)..).map(|(&id, _)| id);
        let before = self.leases.range(..=self.send_cursor).map(|(&id, _)| id);
        let (id, n) = after.chain(before).find_map(|id| Some((id, self.sendable(&self.leases[&id])?)))?;
        self.send_cursor = id;
        let l = self.leases.get_mut(&id)?;
        let samples: Vec<WireSample> = l.slots.drain(..n).flatten().collect();
        l.next_send += n;
        let batch = SampleBatch { lease: id, worker: self.worker.clone(), seq: l.seq, samples };
        l.seq += 1;
        let (seq, sent, finished) = (l.seq, l.next_send as u64, l.next_send == l.indices.len());
        self.reserved = self.reserved.saturating_sub(n);
        self.counters.batches_sent += 1;
        self.counters.samples_sent += n as u64;
        if finished {
            self.remove(id);
            if self.finished.len() >= FINISHED_MEMORY {
                self.finished.pop_front();
            }
            self.finished.push_back(id);
            self.counters.leases_done += 1;
            let done = LeaseDone { lease: id, worker: self.worker.clone(), batches: seq, samples: sent };
            self.outbox.push_back(Outgoing::Done(done));
        }
        Some(Outgoing::Batch(batch))
    }

    /// Samples of `l` to send now, or `None`. A batch is the next run of built samples, as long
    /// as `max_batch_samples`, the rest of the lease and every credit that applies allow, and
    /// under the byte limit. It waits until that many are built, except when the queue is full:
    /// then what is built goes, so a queue smaller than a batch cannot stall.
    fn sendable(&self, l: &Lease) -> Option<usize> {
        let remaining = l.indices.len() - l.next_send;
        let target = l.max_batch.min(remaining).min(self.allowed(l));
        let (mut n, mut bytes, mut byte_limited) = (0, 0, false);
        for slot in l.slots.iter().take(target) {
            let Some(s) = slot else { break };
            let size = wire_size(s);
            if n > 0 && bytes + size > self.limits.max_batch_bytes {
                byte_limited = true;
                break;
            }
            bytes += size;
            n += 1;
        }
        let full = self.reserved >= self.limits.max_queued;
        (n > 0 && (n == target || byte_limited || full)).then_some(n)
    }

    /// Samples `l` may still send under every credit that applies: the worker-level one and its
    /// own, each once received. With neither received, none.
    fn allowed(&self, l: &Lease) -> usize {
        let sent = self.counters.samples_sent - self.sent_base;
        let worker = self.worker_credit.map(|c| c.saturating_sub(sent));
        let lease = l.credit.map(|c| c.saturating_sub(l.next_send as u64));
        let allowed = match (worker, lease) {
            (None, None) => 0,
            (Some(w), None) => w,
            (None, Some(l)) => l,
            (Some(w), Some(l)) => w.min(l),
        };
        usize::try_from(allowed).unwrap_or(usize::MAX)
    }

    /// Progress of every held lease (samples sent so far), for the heartbeat.
    pub fn progress(&self) -> Vec<LeaseProgress> {
        self.leases.iter().map(|(&lease, l)| LeaseProgress { lease, sent: l.next_send as u64 }).collect()
    }

    /// Samples built and waiting to be sent (the heartbeat's queue depth).
    pub fn queue_depth(&self) -> usize {
        self.leases.values().map(Lease::built).sum()
    }

    /// Samples being built or waiting to be sent.
    #[cfg(test)]
    pub fn reserved(&self) -> usize {
        self.reserved
    }

    /// Leases held.
    #[cfg(test)]
    pub fn held(&self) -> usize {
        self.leases.len()
    }

    /// Totals since the start.
    pub fn counters(&self) -> Counters {
        self.counters
    }
}

/// Bytes `s` adds to an encoded batch, at most.
pub fn wire_size(s: &WireSample) -> usize {
    s.obs.len() + s.goal.len() + 4 * s.actions.len() + SAMPLE_OVERHEAD
}

/// `reason` cut to the protocol's text limit, on a character boundary.
fn clip(mut reason: String) -> String {
    let max = navifleet_protocol::messages::data::MAX_TEXT_LEN;
    if reason.len() > max {
        let mut end = max;
        while !reason.is_char_boundary(end) {
            end -= 1;
        }
        reason.truncate(end);
    }
    reason
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use navifleet_protocol::SampleRef;

    use super::*;

    const INC: u64 = 77;

    fn shard() -> ShardId {
        ShardId::from_content_hash(&[1; 32])
    }

    fn table(max_queued: usize) -> LeaseTable {
        let limits = TableLimits { max_leases: 3, max_queued, max_batch_bytes: 1 << 20 };
        LeaseTable::new(WorkerId::new("w").unwrap(), INC, limits)
    }

    fn grant(lease: u64, indices: Vec<u32>, max_batch: u32) -> LeaseGrant {
        LeaseGrant {
            lease,
            incarnation: INC,
            epoch: 2,
            shard: shard(),
            indices,
            deadline_ms: 1000,
            seed: 9,
            max_batch_samples: max_batch,
        }
    }

    fn lookup(s: &ShardId) -> Option<(usize, u32)> {
        (*s == shard()).then_some((0, 100))
    }

    fn credit(lease: Option<u64>, granted: u64) -> Credit {
        Credit { incarnation: INC, trainer: 1, lease, granted }
    }

    fn sample(w: &Work) -> WireSample {
        WireSample {
            id: SampleRef { shard: w.shard.clone(), index: w.index },
            frames: 1,
            height: 1,
            width: 1,
            obs: vec![w.index as u8; 3],
            goal: vec![],
            waypoints: 1,
            actions: vec![0.0; 2],
            distance: 1,
            goal_is_negative: true,
            action_mask: 0.0,
            action_category: 0,
            goal_pos: [0.0; 2],
        }
    }

    /// Builds everything there is to build, in the order handed out.
    fn build_all(t: &mut LeaseTable) -> usize {
        let mut n = 0;
        while let Some(w) = t.take_work() {
            let s = sample(&w);
            t.built(&w, Ok(s));
            n += 1;
        }
        n
    }

    fn drain(t: &mut LeaseTable) -> Vec<Outgoing> {
        std::iter::from_fn(|| t.poll()).collect()
    }

    fn batch_indices(out: &[Outgoing]) -> Vec<(u64, u32, Vec<u32>)> {
        out.iter()
            .filter_map(|o| match o {
                Outgoing::Batch(b) => Some((b.lease, b.seq, b.samples.iter().map(|s| s.id.index).collect())),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn a_lease_is_sent_in_index_order_within_credit_then_done() {
        let mut t = table(64);
        assert_eq!(t.grant(grant(5, vec![9, 3, 7, 1, 0, 2], 4), lookup), GrantOutcome::Accepted);
        assert_eq!(build_all(&mut t), 6);
        assert!(drain(&mut t).is_empty(), "nothing is sent without credit");
        assert!(t.credit(&credit(None, 3)));
        assert_eq!(batch_indices(&drain(&mut t)), [(5, 0, vec![9, 3, 7])], "stops at exactly the credit");
        assert_eq!(t.queue_depth(), 3);
        t.credit(&credit(None, 2)); // smaller: changes nothing
        assert!(drain(&mut t).is_empty());
        t.credit(&credit(None, 100));
        let out = drain(&mut t);
        assert_eq!(batch_indices(&out), [(5, 1, vec![1, 0, 2])]);
        assert_eq!(
            out.last(),
            Some(&Outgoing::Done(LeaseDone { lease: 5, worker: WorkerId::new("w").unwrap(), batches: 2, samples: 6 }))
        );
        assert_eq!((t.held(), t.reserved(), t.counters().samples_sent), (0, 0, 6));
        // A late copy of the finished lease's grant is a duplicate, not a second lease.
        assert_eq!(t.grant(grant(5, vec![9, 3, 7, 1, 0, 2], 4), lookup), GrantOutcome::Duplicate);
        assert_eq!(t.held(), 0);
    }

    #[test]
    fn batches_wait_until_full_and_builders_finishing_out_of_order_change_nothing() {
        let mut t = table(64);
        t.grant(grant(1, (0..10).collect(), 4), lookup);
        t.credit(&credit(None, 1000));
        let works: Vec<Work> = std::iter::from_fn(|| t.take_work()).collect();
        assert_eq!(works.len(), 10);
        // Finish 3, 1, 2: the first batch needs 0..4, so nothing goes yet.
        for i in [3, 1, 2] {
            t.built(&works[i], Ok(sample(&works[i])));
        }
        assert!(t.poll().is_none());
        t.built(&works[0], Ok(sample(&works[0])));
        assert_eq!(batch_indices(&drain(&mut t)), [(1, 0, vec![0, 1, 2, 3])]);
        for w in works[4..].iter().rev() {
            t.built(w, Ok(sample(w)));
        }
        assert_eq!(batch_indices(&drain(&mut t)), [(1, 1, vec![4, 5, 6, 7]), (1, 2, vec![8, 9])]);
    }

    #[test]
    fn grants_are_checked() {
        let mut t = table(64);
        let mut wrong = grant(1, vec![0], 4);
        wrong.incarnation = INC + 1;
        assert_eq!(t.grant(wrong, lookup), GrantOutcome::WrongIncarnation);
        assert_eq!(t.grant(grant(1, vec![0], 4), lookup), GrantOutcome::Accepted);
        assert_eq!(t.grant(grant(1, vec![1], 4), lookup), GrantOutcome::Duplicate);
        let mut other = grant(2, vec![0], 4);
        other.shard = ShardId::from_content_hash(&[2; 32]);
        assert_eq!(t.grant(other, lookup), GrantOutcome::Refused);
        assert_eq!(t.grant(grant(3, vec![5, 100], 4), lookup), GrantOutcome::Refused);
        t.grant(grant(4, vec![0], 4), lookup);
        t.grant(grant(5, vec![0], 4), lookup);
        assert_eq!(t.grant(grant(6, vec![0], 4), lookup), GrantOutcome::Refused, "over max_leases");
        let failed: Vec<(u64, bool)> = drain(&mut t)
            .into_iter()
            .map(|o| match o {
                Outgoing::Failed(f) => (f.lease, f.retryable),
                other => panic!("{other:?}"),
            })
            .collect();
        assert_eq!(failed, [(2, false), (3, false), (6, true)]);
        assert_eq!(t.held(), 3);
        assert!(!t.credit(&Credit { incarnation: 1, trainer: 1, lease: None, granted: 5 }));
    }

    #[test]
    fn lease_credits_bound_their_lease_and_its_building() {
        let mut t = table(64);
        t.credit(&credit(Some(1), 2)); // before the grant: kept for it
        t.grant(grant(1, (0..10).collect(), 8), lookup);
        t.grant(grant(2, (10..14).collect(), 8), lookup);
        t.credit(&credit(None, 100));
        // Lease 1 builds only its 2 credited samples; lease 2 all 4.
        assert_eq!(build_all(&mut t), 6);
        assert_eq!(batch_indices(&drain(&mut t)), [(1, 0, vec![0, 1]), (2, 0, vec![10, 11, 12, 13])]);
        t.credit(&credit(Some(1), 5));
        assert_eq!(build_all(&mut t), 3);
        assert_eq!(batch_indices(&drain(&mut t)), [(1, 1, vec![2, 3, 4])]);
    }

    #[test]
    fn the_queue_bounds_building_and_flushes_when_full() {
        let mut t = table(3);
        t.grant(grant(1, (0..10).collect(), 8), lookup);
        assert_eq!(build_all(&mut t), 3, "the queue holds 3");
        assert!(t.take_work().is_none());
        assert!(t.poll().is_none(), "no credit yet");
        t.credit(&credit(None, 100));
        // A batch of 8 can never be built in a queue of 3: a full queue sends what it has.
        assert_eq!(batch_indices(&drain(&mut t)), [(1, 0, vec![0, 1, 2])]);
        assert_eq!(build_all(&mut t), 3);
        assert_eq!(batch_indices(&drain(&mut t)), [(1, 1, vec![3, 4, 5])]);
    }

    #[test]
    fn revoke_drops_queued_samples_and_late_results() {
        let mut t = table(8);
        t.grant(grant(1, (0..10).collect(), 4), lookup);
        let (a, b, d) = (t.take_work().unwrap(), t.take_work().unwrap(), t.take_work().unwrap());
        t.built(&a, Ok(sample(&a)));
        assert_eq!(t.reserved(), 3);
        assert!(t.revoke(1));
        assert!(!t.revoke(1));
        assert_eq!(t.reserved(), 2, "b and d are still being built");
        t.built(&b, Ok(sample(&b)));
        assert_eq!(t.reserved(), 1);
        assert!(t.take_work().is_none());
        t.credit(&credit(None, 100));
        assert!(drain(&mut t).is_empty());
        // The same id granted again is a new lease: the old lease's late result does not land in it.
        t.grant(grant(1, (0..2).collect(), 4), lookup);
        let c = t.take_work().unwrap();
        assert_eq!(t.reserved(), 2);
        t.built(&d, Ok(sample(&d)));
        t.built(&c, Ok(sample(&c)));
        assert_eq!(t.reserved(), 1, "only c is queued");
        assert!(t.poll().is_none(), "c alone is not a full batch of the 2-sample lease");
        let e = t.take_work().unwrap();
        t.built(&e, Ok(sample(&e)));
        assert_eq!(batch_indices(&drain(&mut t)), [(1, 0, vec![0, 1])]);
        assert_eq!(t.counters().leases_revoked, 1);
    }

    #[test]
    fn a_failed_sample_fails_the_lease() {
        let mut t = table(8);
        t.grant(grant(1, (0..4).collect(), 4), lookup);
        let works: Vec<Work> = std::iter::from_fn(|| t.take_work()).collect();
        t.built(&works[0], Ok(sample(&works[0])));
        t.built(&works[1], Err(BuildFailure { reason: "corrupt jpeg".into(), retryable: false }));
        t.built(&works[2], Ok(sample(&works[2])));
        t.built(&works[3], Ok(sample(&works[3])));
        t.credit(&credit(None, 100));
        let out = drain(&mut t);
        assert_eq!(out.len(), 1);
        let Outgoing::Failed(f) = &out[0] else { panic!("{out:?}") };
        assert!(!f.retryable && f.reason.contains("corrupt jpeg") && f.reason.contains("sample 1"), "{f:?}");
        assert_eq!((t.held(), t.reserved()), (0, 0));
    }

    #[test]
    fn batches_stay_under_the_byte_limit() {
        let limits = TableLimits { max_leases: 3, max_queued: 64, max_batch_bytes: 2 * (3 + 8 + SAMPLE_OVERHEAD) };
        let mut t = LeaseTable::new(WorkerId::new("w").unwrap(), INC, limits);
        t.grant(grant(1, (0..5).collect(), 100), lookup);
        t.credit(&credit(None, 100));
        build_all(&mut t);
        let sizes: Vec<usize> = batch_indices(&drain(&mut t)).iter().map(|b| b.2.len()).collect();
        assert_eq!(sizes, [2, 2, 1]);
    }

    #[test]
    fn leases_take_turns_and_drop_all_clears() {
        let mut t = table(64);
        t.grant(grant(1, (0..4).collect(), 2), lookup);
        t.grant(grant(2, (10..14).collect(), 2), lookup);
        let order: Vec<u64> = std::iter::from_fn(|| t.take_work()).map(|w| w.lease).collect();
        assert_eq!(order, [1, 2, 1, 2, 1, 2, 1, 2]);
        assert_eq!(t.drop_all(), 2);
        assert_eq!((t.held(), t.progress().len()), (0, 0));
    }
}
