//! What the loader did: counts for logs and reports, and the training loop's data-wait time.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use serde::Serialize;

/// Counters of one loader since it started.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LoaderStats {
    /// Batches handed to the training loop.
    pub batches: u64,
    /// Samples handed to the training loop.
    pub samples: u64,
    /// Image bytes handed to the training loop.
    pub image_bytes: u64,
    /// Samples received over the network (first copies).
    pub received: u64,
    /// First copies received, per worker id.
    pub delivered_by: BTreeMap<String, u64>,
    /// Copies of samples already received or used, dropped.
    pub duplicates: u64,
    /// Messages dropped as malformed, per reason.
    pub malformed: BTreeMap<String, u64>,
    /// Leases granted.
    pub leases_granted: u64,
    /// Leases taken back (worker gone, stalled, timed out, failed) and their samples re-leased.
    pub leases_reassigned: u64,
    /// Workers that went away or stalled, with the reason.
    pub worker_losses: BTreeMap<String, u64>,
    /// Time the training loop spent waiting for the next batch.
    pub data_wait: Duration,
    /// Time from the first request for a batch to the last batch handed out.
    pub elapsed: Duration,
}

impl LoaderStats {
    /// Counts one malformed message.
    pub fn malformed(&mut self, reason: impl Into<String>) {
        *self.malformed.entry(reason.into()).or_default() += 1;
    }

    /// All malformed messages.
    pub fn malformed_total(&self) -> u64 {
        self.malformed.values().sum()
    }

    /// Fraction of the elapsed time the training loop waited for data (0 before any batch).
    pub fn data_wait_fraction(&self) -> f64 {
        let total = self.elapsed.as_secs_f64();
        if total > 0.0 { self.data_wait.as_secs_f64() / total } else { 0.0 }
    }
}

/// Measures the consumer side: time inside `next_batch` vs total.
#[derive(Debug, Default)]
pub(crate) struct WaitClock {
    first: Option<Instant>,
    waited: Duration,
}

impl WaitClock {
    /// Runs `f` (which blocks until data is there) and books its time as waiting.
    pub(crate) fn wait<T>(&mut self, f: impl FnOnce() -> T) -> T {
        let start = Instant::now();
        self.first.get_or_insert(start);
        let out = f();
        self.waited += start.elapsed();
        out
    }

    /// Books an already-measured wait that started at `start`.
    pub(crate) fn waited_since(&mut self, start: Instant) {
        self.first.get_or_insert(start);
        self.waited += start.elapsed();
    }

    /// (waited, elapsed since the first request).
    pub(crate) fn read(&self) -> (Duration, Duration) {
        (self.waited, self.first.map(|t| t.elapsed()).unwrap_or_default())
    }
}
