//! Membership: which workers are live, what each serves, whether it is keeping up.
//!
//! A worker counts when its liveliness token is present *and* its latest announcement (highest
//! `(incarnation, seq)`) was made under the trainer's sample configuration. Heartbeats tell a
//! frozen process (token still there until the link lease runs out) from a busy one.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::time::{Duration, Instant};

use navifleet_protocol::{ShardAnnouncement, ShardId, WorkerId};

/// What the loader knows about one worker.
#[derive(Debug)]
pub struct Worker {
    /// Its liveliness token is present.
    pub live: bool,
    /// Its process (from announcements); `None` until the first valid announcement.
    pub incarnation: Option<u64>,
    /// Seq of the announcement in force.
    pub seq: u64,
    /// The shards it serves and their sample counts (empty if announced under another sample
    /// configuration).
    pub shards: HashMap<ShardId, u32>,
    /// Last heartbeat (or the moment it was first seen).
    pub last_beat: Instant,
    /// No heartbeat for the stall timeout: no new leases until it beats again.
    pub stalled: bool,
    /// Samples leased to it and not yet delivered.
    pub outstanding: usize,
    /// Samples received from its current incarnation (credits are relative to these).
    pub received: u64,
    /// Highest credit sent to its current incarnation.
    pub credit_sent: u64,
    /// When the last credit was sent (credits are re-sent periodically).
    pub credit_at: Option<Instant>,
    /// Shards it reported it cannot serve (non-retryable failure).
    pub refused: HashSet<ShardId>,
}

impl Worker {
    fn new(now: Instant) -> Self {
        Self {
            live: false,
            incarnation: None,
            seq: 0,
            shards: HashMap::new(),
            last_beat: now,
            stalled: false,
            outstanding: 0,
            received: 0,
            credit_sent: 0,
            credit_at: None,
            refused: HashSet::new(),
        }
    }

    /// Live, announced, beating: may get leases.
    pub fn eligible(&self) -> bool {
        self.live && self.incarnation.is_some() && !self.stalled
    }

    /// May get a lease on `shard`.
    pub fn serves(&self, shard: &ShardId) -> bool {
        self.eligible() && self.shards.contains_key(shard) && !self.refused.contains(shard)
    }
}

/// What an announcement changed.
#[derive(Debug, PartialEq, Eq)]
pub enum Announced {
    /// Older than the one in force: ignored.
    Stale,
    /// Same process, newer list.
    Updated,
    /// A new process under this id: the old one's leases are void.
    NewIncarnation,
}

/// Every worker seen, by id (ordered, so ties break the same way on every run).
#[derive(Debug, Default)]
pub struct Workers {
    map: BTreeMap<WorkerId, Worker>,
}

impl Workers {
    /// The worker `id`, created on first sight.
    pub fn entry(&mut self, id: &WorkerId, now: Instant) -> &mut Worker {
        self.map.entry(id.clone()).or_insert_with(|| Worker::new(now))
    }

    /// The worker `id`, if seen.
    pub fn get(&self, id: &WorkerId) -> Option<&Worker> {
        self.map.get(id)
    }

    /// Mutable access to a known worker.
    pub fn get_mut(&mut self, id: &WorkerId) -> Option<&mut Worker> {
        self.map.get_mut(id)
    }

    /// All workers.
    pub fn iter(&self) -> impl Iterator<Item = (&WorkerId, &Worker)> {
        self.map.iter()
    }

    /// All workers, mutably.
    pub fn iter_mut(&mut self) -> impl Iterator<Item = (&WorkerId, &mut Worker)> {
        self.map.iter_mut()
    }

    /// Live workers.
    pub fn live(&self) -> usize {
        self.map.values().filter(|w| w.live).count()
    }

    /// Applies an announcement; `config_ok` says whether it was made under our sample config.
    pub fn announce(&mut self, a: ShardAnnouncement, config_ok: bool, now: Instant) -> Announced {
        let w = self.entry(&a.worker, now);
        let outcome = match w.incarnation {
            Some(i) if i == a.incarnation && a.seq <= w.seq => return Announced::Stale,
            Some(i) if i == a.incarnation => Announced::Updated,
            _ => Announced::NewIncarnation,
        };
        if outcome == Announced::NewIncarnation {
            w.received = 0;
            w.credit_sent = 0;
            w.credit_at = None;
            w.outstanding = 0;
            w.refused.clear();
            w.last_beat = now;
            w.stalled = false;
        }
        w.incarnation = Some(a.incarnation);
        w.seq = a.seq;
        w.shards = if config_ok {
            a.shards.into_iter().filter(|s| s.samples > 0).map(|s| (s.shard, s.samples)).collect()
        } else {
            HashMap::new()
        };
        outcome
    }

    /// Marks workers whose last heartbeat is older than `timeout` as stalled; returns those that
    /// just stalled.
    pub fn check_stalls(&mut self, now: Instant, timeout: Duration) -> Vec<WorkerId> {
        let mut stalled = Vec::new();
        for (id, w) in &mut self.map {
            if w.live && !w.stalled && now.duration_since(w.last_beat) > timeout {
                w.stalled = true;
                stalled.push(id.clone());
            }
        }
        stalled
    }

    /// The eligible worker serving `shard` with the fewest outstanding samples below `limit`.
    pub fn pick(&self, shard: &ShardId, limit: usize) -> Option<&WorkerId> {
        self.map
            .iter()
            .filter(|(_, w)| w.serves(shard) && w.outstanding < limit)
            .min_by_key(|(_, w)| w.outstanding)
            .map(|(id, _)| id)
    }

    /// True if some eligible worker (live, beating) serves `shard`: otherwise it is unreachable.
    pub fn anyone_holds(&self, shard: &ShardId) -> bool {
        self.map.values().any(|w| w.serves(shard))
    }
}
