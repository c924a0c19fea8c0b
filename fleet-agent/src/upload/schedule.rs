//! [`OfferSchedule`]: which pending episodes to offer now. No I/O and no clock of its own: the
//! uploader's loop hands it the pending list and the time, and publishes what it returns.
//!
//! A new episode is offered at once. Each further offer of the same episode waits twice as long
//! as the one before (`offer_interval`, 2×, 4×, ... up to `max_offer_interval`), so an episode
//! the trainer cannot take (offline, refusing it) costs less and less, and at most
//! `max_offers_per_round` offers go out per round, oldest episode first, so a full spool after a
//! long outage does not flood the network. Acknowledged episodes leave the pending list and are
//! forgotten.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use navifleet_protocol::EpisodeId;

/// Per-episode offer state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Entry {
    next: Instant,
    offers: u32,
}

/// Offer timing for every pending episode (see the module docs).
#[derive(Debug, Clone)]
pub struct OfferSchedule {
    interval: Duration,
    max_interval: Duration,
    per_round: usize,
    entries: HashMap<EpisodeId, Entry>,
}

impl OfferSchedule {
    /// A schedule re-offering after `interval`, doubling up to `max_interval`, at most
    /// `per_round` offers per [`due`](Self::due) call.
    pub fn new(interval: Duration, max_interval: Duration, per_round: usize) -> Self {
        Self {
            interval,
            max_interval: max_interval.max(interval),
            per_round: per_round.max(1),
            entries: HashMap::new(),
        }
    }

    /// The episodes of `pending` (oldest first) to offer at `now`, at most `per_round`; each
    /// returned episode is counted as offered and rescheduled. Episodes no longer pending are
    /// forgotten.
    pub fn due<'p>(&mut self, now: Instant, pending: impl IntoIterator<Item = &'p EpisodeId>) -> Vec<EpisodeId> {
        let mut out = Vec::new();
        let mut live = HashMap::with_capacity(self.entries.len());
        for episode in pending {
            let mut entry = self.entries.get(episode).copied().unwrap_or(Entry { next: now, offers: 0 });
            if out.len() < self.per_round && entry.next <= now {
                entry.offers = entry.offers.saturating_add(1);
                entry.next = now + self.backoff(entry.offers);
                out.push(episode.clone());
            }
            live.insert(episode.clone(), entry);
        }
        self.entries = live;
        out
    }

    /// Offers sent so far for `episode`.
    pub fn offers(&self, episode: &EpisodeId) -> u32 {
        self.entries.get(episode).map_or(0, |e| e.offers)
    }

    /// Forgets every backoff, so each pending episode is offered again as soon as the round
    /// limit allows (the trainer came back).
    pub fn reset(&mut self, now: Instant) {
        for e in self.entries.values_mut() {
            e.next = now;
            e.offers = 0;
        }
    }

    /// Wait after the `offers`-th offer: interval × 2^(offers-1), capped.
    fn backoff(&self, offers: u32) -> Duration {
        let factor = 1u32.checked_shl(offers.saturating_sub(1).min(31)).unwrap_or(u32::MAX);
        self.interval.saturating_mul(factor).min(self.max_interval)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids(n: usize) -> Vec<EpisodeId> {
        (0..n).map(|i| EpisodeId::new(format!("r1-1000-{i}")).unwrap()).collect()
    }

    #[test]
    fn new_episodes_go_at_once_then_back_off() {
        let mut s = OfferSchedule::new(Duration::from_secs(1), Duration::from_secs(4), 10);
        let t0 = Instant::now();
        let e = ids(1);
        assert_eq!(s.due(t0, &e), e);
        assert!(s.due(t0 + Duration::from_millis(999), &e).is_empty());
        assert_eq!(s.due(t0 + Duration::from_secs(1), &e), e); // 2nd offer, next wait 2 s
        assert!(s.due(t0 + Duration::from_millis(2999), &e).is_empty());
        assert_eq!(s.due(t0 + Duration::from_secs(3), &e), e); // 3rd, next wait 4 s (cap)
        assert!(s.due(t0 + Duration::from_millis(6999), &e).is_empty());
        assert_eq!(s.due(t0 + Duration::from_secs(7), &e), e); // 4th, still 4 s
        assert!(s.due(t0 + Duration::from_millis(10_999), &e).is_empty());
        assert_eq!(s.due(t0 + Duration::from_secs(11), &e), e);
        assert_eq!(s.offers(&e[0]), 5);
    }

    #[test]
    fn a_round_is_bounded_and_oldest_first() {
        let mut s = OfferSchedule::new(Duration::from_secs(10), Duration::from_secs(10), 3);
        let t0 = Instant::now();
        let e = ids(7);
        assert_eq!(s.due(t0, &e), e[0..3]);
        assert_eq!(s.due(t0, &e), e[3..6]);
        assert_eq!(s.due(t0, &e), e[6..7]);
        assert!(s.due(t0, &e).is_empty());
    }

    #[test]
    fn acked_episodes_are_forgotten_and_reset_restarts() {
        let mut s = OfferSchedule::new(Duration::from_secs(1), Duration::from_secs(60), 10);
        let t0 = Instant::now();
        let e = ids(2);
        s.due(t0, &e);
        s.due(t0 + Duration::from_secs(1), &e);
        assert_eq!(s.offers(&e[0]), 2);
        assert_eq!(s.due(t0 + Duration::from_secs(1), &e[1..]), Vec::<EpisodeId>::new());
        assert_eq!(s.offers(&e[0]), 0, "no longer pending: forgotten");
        let t1 = t0 + Duration::from_secs(2);
        assert!(s.due(t1, &e[1..]).is_empty());
        s.reset(t1);
        assert_eq!(s.due(t1, &e[1..]), e[1..]);
        assert_eq!(s.offers(&e[1]), 1);
    }
}
