//! [`DataMix`]: training on a weighted mixture of datasets, e.g. fine-tuning on
//! `fleet=0.3,base=0.7`.
//!
//! Each shard belongs to one named group (fleet episodes are recognised by content hash, the
//! rest fall into a default group) and each group has a weight. An epoch keeps **every** sample
//! of the group that is scarcest relative to its weight and a fresh random subset of the others,
//! sized so the epoch's samples split by the weights. Subsampling, not repetition: no sample
//! appears twice in an epoch, so the ledger's exactly-once accounting is unchanged, and over
//! epochs the subsets rotate through all of a large base dataset (each epoch draws its own).
//! A group of weight 0 is excluded (fine-tuning filters fleet episodes this way).

use std::collections::HashMap;

use sha2::{Digest, Sha256};

use navifleet_protocol::ShardId;

use super::error::{LoaderError, Result};

/// Longest group name.
const MAX_GROUP_NAME: usize = 64;
/// Most groups in a mix.
const MAX_GROUPS: usize = 16;

/// Named, weighted groups of shards.
#[derive(Debug, Clone, PartialEq)]
pub struct DataMix {
    names: Vec<String>,
    weights: Vec<f64>,
    member: HashMap<ShardId, u16>,
    default: Option<u16>,
}

fn bad(reason: String) -> LoaderError {
    LoaderError::Config { field: "mix", reason }
}

impl DataMix {
    /// Parses `name=weight,...` (weights ≥ 0, finite, at least one > 0; they need not sum to 1).
    pub fn parse(spec: &str) -> Result<Self> {
        let mut names = Vec::new();
        let mut weights = Vec::new();
        for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (name, w) = part.split_once('=').ok_or_else(|| bad(format!("`{part}` is not name=weight")))?;
            let name = name.trim();
            let ok = !name.is_empty()
                && name.len() <= MAX_GROUP_NAME
                && name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
            if !ok {
                return Err(bad(format!("group name `{name}` must be 1-{MAX_GROUP_NAME} of [A-Za-z0-9_-]")));
            }
            let w: f64 = w.trim().parse().map_err(|_| bad(format!("weight of `{name}` is not a number: `{w}`")))?;
            if !(w.is_finite() && w >= 0.0) {
                return Err(bad(format!("weight of `{name}` must be finite and >= 0, got {w}")));
            }
            if names.contains(&name.to_owned()) {
                return Err(bad(format!("group `{name}` appears twice")));
            }
            names.push(name.to_owned());
            weights.push(w);
        }
        if names.is_empty() || names.len() > MAX_GROUPS {
            return Err(bad(format!("needs 1-{MAX_GROUPS} groups, got {}", names.len())));
        }
        if weights.iter().all(|&w| w == 0.0) {
            return Err(bad("every weight is 0".into()));
        }
        Ok(Self { names, weights, member: HashMap::new(), default: None })
    }

    /// The group names, in the order given.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// The weight of `group`.
    pub fn weight(&self, group: &str) -> Option<f64> {
        self.index(group).ok().map(|g| self.weights[usize::from(g)])
    }

    fn index(&self, group: &str) -> Result<u16> {
        self.names
            .iter()
            .position(|n| n == group)
            .map(|i| i as u16)
            .ok_or_else(|| bad(format!("no group `{group}` (the mix has {})", self.names.join(", "))))
    }

    /// Shards not assigned to any group belong to `group`; without a default they are excluded.
    pub fn set_default(&mut self, group: &str) -> Result<()> {
        self.default = Some(self.index(group)?);
        Ok(())
    }

    /// Puts `shard` into `group` (the last assignment wins).
    pub fn assign(&mut self, shard: ShardId, group: &str) -> Result<()> {
        let g = self.index(group)?;
        self.member.insert(shard, g);
        Ok(())
    }

    /// Adds a group of weight 0 named `group` (if missing) and puts `shard` in it: the shard is
    /// never trained on, wherever it is served.
    pub fn exclude(&mut self, shard: ShardId, group: &str) -> Result<()> {
        if self.index(group).is_err() {
            if self.names.len() >= MAX_GROUPS {
                return Err(bad(format!("more than {MAX_GROUPS} groups")));
            }
            self.names.push(group.to_owned());
            self.weights.push(0.0);
        }
        self.assign(shard, group)
    }

    /// The group of `shard`, or `None` when it is excluded.
    pub fn group_of(&self, shard: &ShardId) -> Option<u16> {
        self.member.get(shard).copied().or(self.default)
    }

    /// Weight of group `g` (index).
    pub(crate) fn weight_at(&self, g: u16) -> f64 {
        self.weights.get(usize::from(g)).copied().unwrap_or(0.0)
    }

    /// Number of groups.
    pub(crate) fn len(&self) -> usize {
        self.names.len()
    }

    /// Hashes the weights (bit-exact) into `h`: part of the catalogue digest, so a resume under
    /// other weights is noticed.
    pub(crate) fn hash_weights(&self, h: &mut Sha256) {
        h.update(b"navifleet-mix-v1");
        h.update((self.names.len() as u64).to_le_bytes());
        for (n, w) in self.names.iter().zip(&self.weights) {
            h.update((n.len() as u64).to_le_bytes());
            h.update(n.as_bytes());
            h.update(w.to_bits().to_le_bytes());
        }
    }
}

/// How many samples of each group an epoch takes, given each group's available samples: the
/// scarcest group (relative to its weight) is taken whole, the others scaled to match.
pub fn group_takes(available: &[u64], weights: &[f64]) -> Vec<u64> {
    let live: Vec<usize> = (0..available.len()).filter(|&g| weights[g] > 0.0 && available[g] > 0).collect();
    let total_w: f64 = live.iter().map(|&g| weights[g]).sum();
    let scale = live.iter().map(|&g| available[g] as f64 / (weights[g] / total_w)).fold(f64::INFINITY, f64::min);
    (0..available.len())
        .map(|g| {
            if !live.contains(&g) {
                return 0;
            }
            let want = (scale * weights[g] / total_w).round();
            (want as u64).min(available[g])
        })
        .collect()
}

/// sha256 over a digest so far: used when the catalogue carries a mix.
pub(crate) fn finish(h: Sha256) -> [u8; 32] {
    h.finalize().into()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_rejects() {
        let m = DataMix::parse("fleet=0.3, base=0.7").unwrap();
        assert_eq!(m.names(), ["fleet", "base"]);
        assert_eq!(m.weight("base"), Some(0.7));
        for bad in ["", "fleet", "fleet=x", "fleet=-1", "a=0,b=0", "a=1,a=2", "a b=1", "a=inf"] {
            assert!(DataMix::parse(bad).is_err(), "{bad}");
        }
        let e = DataMix::parse("fleet=0.3").unwrap().assign(ShardId::from_content_hash(&[1; 32]), "base");
        assert!(e.unwrap_err().to_string().contains("no group `base`"));
    }

    #[test]
    fn groups_default_and_exclusion() {
        let mut m = DataMix::parse("fleet=1,base=3").unwrap();
        let (a, b, c) = (
            ShardId::from_content_hash(&[1; 32]),
            ShardId::from_content_hash(&[2; 32]),
            ShardId::from_content_hash(&[3; 32]),
        );
        m.assign(a.clone(), "fleet").unwrap();
        assert_eq!(m.group_of(&b), None, "no default: excluded");
        m.set_default("base").unwrap();
        assert_eq!((m.group_of(&a), m.group_of(&b)), (Some(0), Some(1)));
        m.exclude(c.clone(), "filtered").unwrap();
        assert_eq!(m.group_of(&c), Some(2));
        assert_eq!(m.weight("filtered"), Some(0.0));
    }

    #[test]
    fn takes_follow_the_weights() {
        // 30 fleet, 1000 base at 0.3/0.7: all 30 fleet, 70 base.
        assert_eq!(group_takes(&[30, 1000], &[0.3, 0.7]), vec![30, 70]);
        // Fleet is plentiful: base is the scarce one.
        assert_eq!(group_takes(&[1000, 70], &[0.3, 0.7]), vec![30, 70]);
        // An empty group is ignored, the rest taken whole; weight 0 takes nothing.
        assert_eq!(group_takes(&[0, 50], &[0.3, 0.7]), vec![0, 50]);
        assert_eq!(group_takes(&[10, 50, 40], &[1.0, 1.0, 0.0]), vec![10, 10, 0]);
        assert_eq!(group_takes(&[0, 0], &[1.0, 1.0]), vec![0, 0]);
    }
}
