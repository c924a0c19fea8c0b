//! The epoch's sample order: a function of (seed, epoch, catalogue) only.
//!
//! Neither the number of workers nor who serves what enters it, so one worker and three give
//! the same sequence (the bar MosaicML Streaming sets with its elastic determinism). The
//! shuffle is two-level, like Streaming's block shuffles: shards in random order, then samples
//! shuffled within blocks of `shuffle_block` consecutive samples. Blocks keep each window of the
//! order within a few shards, so leases stay large; the block size trades that against mixing.
//!
//! The RNG and the Fisher–Yates reduction are written out here rather than taken from `rand`'s
//! `shuffle`, whose algorithm may change between releases: a resumed run must compute the
//! exact order of the run it resumes, even after an upgrade.

use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};

use navifleet_protocol::ShardId;

/// One shard of the catalogue: its id and how many samples it yields.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct CatalogueEntry {
    /// The shard.
    pub shard: ShardId,
    /// Its sample count.
    pub samples: u32,
}

/// The shards an epoch draws from, sorted by id: the input of the order besides seed and epoch.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Catalogue {
    entries: Vec<CatalogueEntry>,
}

impl Catalogue {
    /// A catalogue of `entries` (any order; duplicates of the same shard collapse, keeping the
    /// first count seen — a shard's count is a function of its content).
    pub fn new(mut entries: Vec<CatalogueEntry>) -> Self {
        entries.sort();
        entries.dedup_by(|a, b| a.shard == b.shard);
        entries.retain(|e| e.samples > 0);
        Self { entries }
    }

    /// The entries, sorted by shard id.
    pub fn entries(&self) -> &[CatalogueEntry] {
        &self.entries
    }

    /// Total samples per epoch.
    pub fn samples(&self) -> u64 {
        self.entries.iter().map(|e| u64::from(e.samples)).sum()
    }

    /// True when no shard has samples.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// sha256 over the sorted entries: a resumed run checks it sees the catalogue it saved.
    pub fn digest(&self) -> [u8; 32] {
        let mut h = Sha256::new();
        h.update(b"navifleet-catalogue-v1");
        h.update((self.entries.len() as u64).to_le_bytes());
        for e in &self.entries {
            h.update((e.shard.as_str().len() as u64).to_le_bytes());
            h.update(e.shard.as_str().as_bytes());
            h.update(e.samples.to_le_bytes());
        }
        h.finalize().into()
    }
}

/// One sample of the order: catalogue entry index and sample index within that shard.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Slot {
    /// Index into [`Catalogue::entries`].
    pub shard: u32,
    /// Sample index within the shard.
    pub index: u32,
}

/// The sample order of `epoch`: every sample of the catalogue exactly once.
pub fn epoch_order(catalogue: &Catalogue, seed: u64, epoch: u64, shuffle_block: usize) -> Vec<Slot> {
    let mut h = Sha256::new();
    h.update(b"navifleet-epoch-order-v1");
    h.update(seed.to_le_bytes());
    h.update(epoch.to_le_bytes());
    h.update(catalogue.digest());
    let mut rng = ChaCha8Rng::from_seed(h.finalize().into());

    let mut shards: Vec<u32> = (0..catalogue.entries.len() as u32).collect();
    fisher_yates(&mut shards, &mut rng);
    let total = usize::try_from(catalogue.samples()).unwrap_or(usize::MAX);
    let mut order = Vec::with_capacity(total);
    for s in shards {
        let n = catalogue.entries[s as usize].samples;
        order.extend((0..n).map(|index| Slot { shard: s, index }));
    }
    for block in order.chunks_mut(shuffle_block.max(1)) {
        fisher_yates(block, &mut rng);
    }
    order
}

/// Uniform in `0..n` (n ≥ 1) by Lemire's widening multiply with rejection: unbiased and fixed.
fn below(rng: &mut ChaCha8Rng, n: u64) -> u64 {
    let threshold = n.wrapping_neg() % n;
    loop {
        let m = u128::from(rng.next_u64()) * u128::from(n);
        if (m as u64) >= threshold {
            return (m >> 64) as u64;
        }
    }
}

fn fisher_yates<T>(items: &mut [T], rng: &mut ChaCha8Rng) {
    for i in (1..items.len()).rev() {
        let j = below(rng, i as u64 + 1) as usize;
        items.swap(i, j);
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashSet;

    use super::*;

    fn cat(counts: &[u32]) -> Catalogue {
        Catalogue::new(
            counts
                .iter()
                .enumerate()
                .map(|(i, &samples)| CatalogueEntry { shard: ShardId::from_content_hash(&[i as u8; 32]), samples })
                .collect(),
        )
    }

    #[test]
    fn every_sample_once_and_deterministic() {
        let c = cat(&[5, 17, 0, 9, 40]);
        let a = epoch_order(&c, 7, 3, 16);
        assert_eq!(a.len(), 71);
        assert_eq!(a.iter().collect::<HashSet<_>>().len(), 71);
        assert_eq!(a, epoch_order(&c, 7, 3, 16));
        assert_ne!(a, epoch_order(&c, 7, 4, 16), "epochs differ");
        assert_ne!(a, epoch_order(&c, 8, 3, 16), "seeds differ");
    }

    #[test]
    fn order_ignores_how_the_catalogue_was_assembled() {
        let c = cat(&[3, 4, 5]);
        let mut shuffled = c.entries().to_vec();
        shuffled.reverse();
        shuffled.push(shuffled[0].clone());
        let d = Catalogue::new(shuffled);
        assert_eq!(c.digest(), d.digest());
        assert_eq!(epoch_order(&c, 1, 0, 4), epoch_order(&d, 1, 0, 4));
        assert_ne!(c.digest(), cat(&[3, 4, 6]).digest());
    }

    #[test]
    fn blocks_keep_windows_within_few_shards() {
        let c = cat(&[100; 20]);
        let order = epoch_order(&c, 0, 0, 100);
        // A block of 100 samples spans at most two shards' runs.
        for w in order.chunks(100) {
            assert!(w.iter().map(|s| s.shard).collect::<HashSet<_>>().len() <= 2);
        }
    }

    #[test]
    fn below_is_in_range_and_covers_it() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut seen = [0u32; 7];
        for _ in 0..7000 {
            seen[below(&mut rng, 7) as usize] += 1;
        }
        assert!(seen.iter().all(|&n| (800..1200).contains(&n)), "{seen:?}");
    }
}
