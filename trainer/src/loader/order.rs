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

use super::mix::{DataMix, group_takes};

/// Group index of a shard a mix excludes.
const EXCLUDED: u16 = u16::MAX;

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
    /// With a [`DataMix`]: each entry's group ([`EXCLUDED`] when the mix leaves it out).
    groups: Vec<u16>,
    /// With a mix: the group weights as f64 bits (bits, so the catalogue stays `Eq`).
    weights: Vec<u64>,
    /// With a mix: the digest of its weights and names.
    mix_digest: Option<[u8; 32]>,
}

impl Catalogue {
    /// A catalogue of `entries` (any order; duplicates of the same shard collapse, keeping the
    /// first count seen — a shard's count is a function of its content).
    pub fn new(mut entries: Vec<CatalogueEntry>) -> Self {
        entries.sort();
        entries.dedup_by(|a, b| a.shard == b.shard);
        entries.retain(|e| e.samples > 0);
        Self { entries, ..Self::default() }
    }

    /// This catalogue under `mix`: each shard gets its group and epochs sample groups by weight
    /// (see [`super::mix`]). The entries (and their indices) are unchanged.
    pub fn mixed(mut self, mix: &DataMix) -> Self {
        self.groups = self.entries.iter().map(|e| mix.group_of(&e.shard).unwrap_or(EXCLUDED)).collect();
        self.weights = (0..mix.len()).map(|g| mix.weight_at(g as u16).to_bits()).collect();
        let mut h = Sha256::new();
        mix.hash_weights(&mut h);
        self.mix_digest = Some(super::mix::finish(h));
        self
    }

    /// With a mix: per group, (samples available, samples an epoch takes), in the mix's group
    /// order; empty without a mix.
    pub fn mix_counts(&self) -> Vec<(u64, u64)> {
        let available = self.group_samples();
        let takes = group_takes(&available, &self.weight_values());
        available.into_iter().zip(takes).collect()
    }

    fn weight_values(&self) -> Vec<f64> {
        self.weights.iter().map(|&b| f64::from_bits(b)).collect()
    }

    fn group_samples(&self) -> Vec<u64> {
        let mut n = vec![0u64; self.weights.len()];
        for (e, &g) in self.entries.iter().zip(&self.groups) {
            if let Some(slot) = n.get_mut(usize::from(g)) {
                *slot += u64::from(e.samples);
            }
        }
        n
    }

    /// The entries, sorted by shard id.
    pub fn entries(&self) -> &[CatalogueEntry] {
        &self.entries
    }

    /// Samples per epoch: all of them, or with a mix the sum of each group's take.
    pub fn samples(&self) -> u64 {
        if self.mix_digest.is_some() {
            return self.mix_counts().iter().map(|&(_, take)| take).sum();
        }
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
        // Without a mix the digest is what it always was, so older runs resume.
        if let Some(mix) = &self.mix_digest {
            h.update(mix);
            for g in &self.groups {
                h.update(g.to_le_bytes());
            }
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

/// The sample order of `epoch`: every sample of the catalogue exactly once (with a mix: every
/// sample the epoch's per-group subsets keep, each once).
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
    let keep = catalogue.mix_digest.is_some().then(|| mix_keep(catalogue, &mut rng));
    for s in shards {
        let n = catalogue.entries[s as usize].samples;
        match &keep {
            None => order.extend((0..n).map(|index| Slot { shard: s, index })),
            Some(keep) => order.extend(
                keep[s as usize]
                    .iter()
                    .enumerate()
                    .filter(|(_, k)| **k)
                    .map(|(i, _)| Slot { shard: s, index: i as u32 }),
            ),
        }
    }
    for block in order.chunks_mut(shuffle_block.max(1)) {
        fisher_yates(block, &mut rng);
    }
    order
}

/// Per entry, per sample: whether this epoch's subset of its group keeps it. Each group's
/// samples are enumerated in entry order and a uniformly random `take` of them kept (a partial
/// Fisher–Yates over the group's positions).
fn mix_keep(catalogue: &Catalogue, rng: &mut ChaCha8Rng) -> Vec<Vec<bool>> {
    let available = catalogue.group_samples();
    let takes = group_takes(&available, &catalogue.weight_values());
    let mut keep: Vec<Vec<bool>> = catalogue.entries.iter().map(|e| vec![false; e.samples as usize]).collect();
    for (g, (&n, &take)) in available.iter().zip(&takes).enumerate() {
        if take == 0 {
            continue;
        }
        let members: Vec<usize> =
            (0..catalogue.entries.len()).filter(|&e| usize::from(catalogue.groups[e]) == g).collect();
        if take == n {
            for &e in &members {
                keep[e].fill(true);
            }
            continue;
        }
        let mut positions: Vec<(u32, u32)> =
            members.iter().flat_map(|&e| (0..catalogue.entries[e].samples).map(move |i| (e as u32, i))).collect();
        let len = positions.len();
        for i in 0..take as usize {
            let j = i + below(rng, (len - i) as u64) as usize;
            positions.swap(i, j);
            let (e, s) = positions[i];
            keep[e as usize][s as usize] = true;
        }
    }
    keep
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
    fn a_mix_keeps_the_scarce_group_whole_and_subsamples_the_rest() {
        // Shards 0, 1 are fleet (10 + 20 samples), 2..6 base (100 each), 6 filtered out.
        let c = cat(&[10, 20, 100, 100, 100, 100, 50]);
        let mut mix = DataMix::parse("fleet=0.3,base=0.7").unwrap();
        let ids: Vec<ShardId> = c.entries().iter().map(|e| e.shard.clone()).collect();
        let fleet_ids = [ShardId::from_content_hash(&[0; 32]), ShardId::from_content_hash(&[1; 32])];
        for f in &fleet_ids {
            mix.assign(f.clone(), "fleet").unwrap();
        }
        mix.set_default("base").unwrap();
        mix.exclude(ShardId::from_content_hash(&[6; 32]), "filtered").unwrap();
        let m = c.clone().mixed(&mix);
        assert_eq!(m.mix_counts(), vec![(30, 30), (400, 70), (50, 0)]);
        assert_eq!(m.samples(), 100);
        assert_ne!(m.digest(), c.digest(), "the mix is part of the digest");
        let a = epoch_order(&m, 5, 0, 16);
        assert_eq!(a.len(), 100);
        assert_eq!(a.iter().collect::<HashSet<_>>().len(), 100, "no sample twice");
        let group = |s: &Slot| {
            let id = &ids[s.shard as usize];
            if fleet_ids.contains(id) {
                0
            } else if *id == ShardId::from_content_hash(&[6; 32]) {
                2
            } else {
                1
            }
        };
        let counts = a.iter().fold([0; 3], |mut n, s| {
            n[group(s)] += 1;
            n
        });
        assert_eq!(counts, [30, 70, 0]);
        assert_eq!(a, epoch_order(&m, 5, 0, 16), "deterministic");
        let b = epoch_order(&m, 5, 1, 16);
        let base = |o: &[Slot]| o.iter().filter(|s| group(s) == 1).copied().collect::<HashSet<_>>();
        assert_ne!(base(&a), base(&b), "each epoch draws its own base subset");
        // Without a mix nothing changed.
        assert_eq!(epoch_order(&c, 5, 0, 16).len(), 480);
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
