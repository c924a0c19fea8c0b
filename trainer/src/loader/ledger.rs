//! The exactly-once ledger of one epoch: for every position of the order inside the window,
//! whether it is unleased, leased (to which lease) or received.
//!
//! Positions before the window's base were handed to the training loop; positions past its end
//! are not yet admitted. Only the window is held, so memory is bounded by its size whatever
//! the epoch length. A sample is accepted the first time its position arrives, whichever lease
//! brings it; any later copy is a duplicate.

use std::collections::{BTreeSet, VecDeque};

use navifleet_protocol::WireSample;

use super::order::Slot;

/// The state of one position.
#[derive(Debug)]
pub enum Entry {
    /// Waiting for a lease.
    Unleased,
    /// Lease `0` is responsible for it.
    Leased(u64),
    /// Arrived; waiting to be batched.
    Received(Box<WireSample>),
}

/// What [`Ledger::accept`] did with a sample.
#[derive(Debug, PartialEq, Eq)]
pub enum Accepted {
    /// First copy; it was leased to this lease (if any), whose pending count drops.
    New {
        /// The lease that held the position (not necessarily the one that delivered it).
        held_by: Option<u64>,
    },
    /// Already received or already used.
    Duplicate,
    /// Past the window's end: never leased, so not a real delivery.
    OutOfWindow,
}

/// The window over an epoch's order.
#[derive(Debug)]
pub struct Ledger {
    order: Vec<Slot>,
    base: u64,
    entries: VecDeque<Entry>,
    unleased: BTreeSet<u64>,
    capacity: usize,
}

impl Ledger {
    /// A ledger over `order` starting at `cursor` (earlier positions count as used), holding
    /// at most `capacity` positions at once.
    pub fn new(order: Vec<Slot>, cursor: u64, capacity: usize) -> Self {
        let mut ledger = Self { order, base: cursor, entries: VecDeque::new(), unleased: BTreeSet::new(), capacity };
        ledger.admit();
        ledger
    }

    /// Samples in the epoch.
    pub fn len(&self) -> u64 {
        self.order.len() as u64
    }

    /// True for an empty epoch.
    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }

    /// Positions handed out so far.
    pub fn base(&self) -> u64 {
        self.base
    }

    /// True when every position was handed out.
    pub fn finished(&self) -> bool {
        self.base >= self.len()
    }

    /// The slot (shard, index) at `position`.
    pub fn slot(&self, position: u64) -> Option<Slot> {
        self.order.get(usize::try_from(position).ok()?).copied()
    }

    /// Admits positions up to the capacity.
    fn admit(&mut self) {
        while self.entries.len() < self.capacity {
            let p = self.base + self.entries.len() as u64;
            if p >= self.len() {
                break;
            }
            self.entries.push_back(Entry::Unleased);
            self.unleased.insert(p);
        }
    }

    fn entry_mut(&mut self, position: u64) -> Option<&mut Entry> {
        let offset = usize::try_from(position.checked_sub(self.base)?).ok()?;
        self.entries.get_mut(offset)
    }

    /// The entry at `position`, if inside the window.
    pub fn entry(&self, position: u64) -> Option<&Entry> {
        let offset = usize::try_from(position.checked_sub(self.base)?).ok()?;
        self.entries.get(offset)
    }

    /// Unleased positions in order.
    pub fn unleased(&self) -> impl Iterator<Item = u64> + '_ {
        self.unleased.iter().copied()
    }

    /// Marks `position` leased to `lease`; false if it was not unleased.
    pub fn lease(&mut self, position: u64, lease: u64) -> bool {
        match self.entry_mut(position) {
            Some(e @ Entry::Unleased) => {
                *e = Entry::Leased(lease);
                self.unleased.remove(&position);
                true
            }
            _ => false,
        }
    }

    /// Returns `position` to the unleased pool if `lease` still holds it; true if it did.
    pub fn release(&mut self, position: u64, lease: u64) -> bool {
        let Some(e) = self.entry_mut(position) else { return false };
        if !matches!(e, Entry::Leased(l) if *l == lease) {
            return false;
        }
        *e = Entry::Unleased;
        self.unleased.insert(position);
        true
    }

    /// Records the arrival of the sample for `position`.
    pub fn accept(&mut self, position: u64, sample: WireSample) -> Accepted {
        if position < self.base {
            return Accepted::Duplicate;
        }
        let Some(e) = self.entry_mut(position) else { return Accepted::OutOfWindow };
        let held_by = match e {
            Entry::Received(_) => return Accepted::Duplicate,
            Entry::Leased(l) => Some(*l),
            Entry::Unleased => None,
        };
        *e = Entry::Received(Box::new(sample));
        self.unleased.remove(&position);
        Accepted::New { held_by }
    }

    /// Received positions ready at the front of the window.
    pub fn ready(&self) -> usize {
        self.entries.iter().take_while(|e| matches!(e, Entry::Received(_))).count()
    }

    /// Takes up to `n` received samples from the front (fewer if not ready), moving the base
    /// on and admitting new positions.
    pub fn take(&mut self, n: usize) -> Vec<WireSample> {
        let mut out = Vec::with_capacity(n);
        while out.len() < n {
            match self.entries.front() {
                Some(Entry::Received(_)) => {}
                _ => break,
            }
            if let Some(Entry::Received(s)) = self.entries.pop_front() {
                out.push(*s);
            }
            self.base += 1;
        }
        self.admit();
        out
    }
}

#[cfg(test)]
mod tests {
    use navifleet_protocol::{SampleRef, ShardId};

    use super::*;

    fn order(n: u32) -> Vec<Slot> {
        (0..n).map(|index| Slot { shard: 0, index }).collect()
    }

    fn s(index: u32) -> WireSample {
        WireSample {
            id: SampleRef { shard: ShardId::from_content_hash(&[0; 32]), index },
            frames: 1,
            height: 1,
            width: 1,
            obs: vec![0; 3],
            goal: vec![0; 3],
            waypoints: 1,
            actions: vec![0.0; 2],
            distance: 1,
            goal_is_negative: false,
            action_mask: 1.0,
            action_category: 0,
            goal_pos: [0.0; 2],
        }
    }

    #[test]
    fn window_admits_leases_accepts_once_and_slides() {
        let mut l = Ledger::new(order(10), 2, 4);
        assert_eq!(l.unleased().collect::<Vec<_>>(), [2, 3, 4, 5]);
        assert!(l.lease(2, 7));
        assert!(!l.lease(2, 8), "already leased");
        assert_eq!(l.accept(3, s(3)), Accepted::New { held_by: None });
        assert_eq!(l.accept(3, s(3)), Accepted::Duplicate);
        assert_eq!(l.accept(1, s(1)), Accepted::Duplicate, "before the base = already used");
        assert_eq!(l.accept(9, s(9)), Accepted::OutOfWindow);
        assert_eq!(l.ready(), 0, "position 2 not there yet");
        assert!(!l.release(2, 8), "only the holder releases");
        assert_eq!(l.accept(2, s(2)), Accepted::New { held_by: Some(7) });
        assert_eq!(l.ready(), 2);
        let got = l.take(5);
        assert_eq!(got.iter().map(|s| s.id.index).collect::<Vec<_>>(), [2, 3]);
        assert_eq!(l.base(), 4);
        assert_eq!(l.unleased().collect::<Vec<_>>(), [4, 5, 6, 7]);
        assert!(l.lease(4, 9) && l.release(4, 9));
        assert!(l.unleased().any(|p| p == 4));
    }

    #[test]
    fn a_late_copy_from_a_revoked_lease_still_counts_once() {
        let mut l = Ledger::new(order(3), 0, 3);
        assert!(l.lease(0, 1));
        assert!(l.release(0, 1)); // lease 1 revoked
        assert!(l.lease(0, 2)); // re-leased to 2
        assert_eq!(l.accept(0, s(0)), Accepted::New { held_by: Some(2) }); // 1's late copy wins
        assert_eq!(l.accept(0, s(0)), Accepted::Duplicate); // 2's copy is dropped
    }
}
