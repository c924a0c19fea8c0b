//! Inference latency over a recent window: the p50 / p99 the status reports, a regression
//! signal the rollout controller compares across checkpoints. The window is a fixed-size ring
//! (bounded memory whatever the uptime) and is cleared when the active checkpoint changes, so
//! the numbers always describe the checkpoint that is driving.

use std::collections::VecDeque;
use std::time::Duration;

/// The last `capacity` inference latencies, in microseconds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LatencyWindow {
    samples: VecDeque<u32>,
    capacity: usize,
}

impl LatencyWindow {
    /// A window of `capacity` samples (at least 1).
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Self { samples: VecDeque::with_capacity(capacity), capacity }
    }

    /// Adds one latency (saturating at `u32::MAX` µs, about 71 minutes).
    pub fn push(&mut self, latency: Duration) {
        if self.samples.len() == self.capacity {
            self.samples.pop_front();
        }
        self.samples.push_back(u32::try_from(latency.as_micros()).unwrap_or(u32::MAX));
    }

    /// Forgets every sample.
    pub fn clear(&mut self) {
        self.samples.clear();
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether no sample is held.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// `(p50, p99)` in microseconds by the nearest-rank method; `(0, 0)` when empty.
    pub fn percentiles(&self) -> (u32, u32) {
        if self.samples.is_empty() {
            return (0, 0);
        }
        let mut sorted: Vec<u32> = self.samples.iter().copied().collect();
        sorted.sort_unstable();
        let rank = |p: usize| {
            let r = (p * sorted.len()).div_ceil(100).max(1);
            sorted[r - 1]
        };
        (rank(50), rank(99))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles_over_a_bounded_window() {
        let mut w = LatencyWindow::new(100);
        assert_eq!(w.percentiles(), (0, 0));
        for us in 1..=100u64 {
            w.push(Duration::from_micros(us));
        }
        assert_eq!(w.percentiles(), (50, 99));
        // 100 more: the first hundred fall out.
        for us in 1001..=1100u64 {
            w.push(Duration::from_micros(us));
        }
        assert_eq!((w.len(), w.percentiles()), (100, (1050, 1099)));
        let mut one = LatencyWindow::new(0);
        one.push(Duration::from_millis(3));
        one.push(Duration::from_millis(7));
        assert_eq!(one.percentiles(), (7000, 7000));
        one.push(Duration::from_secs(u64::MAX / 2));
        assert_eq!(one.percentiles().1, u32::MAX);
        one.clear();
        assert!(one.is_empty());
    }
}
