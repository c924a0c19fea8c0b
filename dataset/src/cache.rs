//! A byte-budgeted LRU of decoded, resized frames.
//!
//! Each frame is used by up to context_size + 2 samples of its episode (as context and as
//! goal), so when a worker walks its episodes the cache saves most JPEG decodes.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

/// (episode, frame).
type Key = (u32, u32);

/// (episode, frame) → CHW bytes, evicting the least recently used beyond `budget` bytes.
#[derive(Debug, Default)]
pub(crate) struct FrameCache {
    budget: usize,
    used: usize,
    tick: u64,
    map: HashMap<Key, (Arc<[u8]>, u64)>,
    order: BTreeMap<u64, (u32, u32)>,
}

impl FrameCache {
    pub fn new(budget: usize) -> Self {
        FrameCache { budget, ..FrameCache::default() }
    }

    pub fn get(&mut self, key: (u32, u32)) -> Option<Arc<[u8]>> {
        let (v, t) = self.map.get_mut(&key)?;
        self.order.remove(t);
        self.tick += 1;
        *t = self.tick;
        self.order.insert(self.tick, key);
        Some(v.clone())
    }

    pub fn insert(&mut self, key: (u32, u32), value: Arc<[u8]>) {
        if value.len() > self.budget {
            return;
        }
        if let Some((old, t)) = self.map.remove(&key) {
            self.order.remove(&t);
            self.used -= old.len();
        }
        while self.used + value.len() > self.budget {
            let Some((_, k)) = self.order.pop_first() else { break };
            if let Some((old, _)) = self.map.remove(&k) {
                self.used -= old.len();
            }
        }
        self.tick += 1;
        self.used += value.len();
        self.order.insert(self.tick, key);
        self.map.insert(key, (value, self.tick));
    }

    #[cfg(test)]
    pub fn len(&self) -> usize {
        self.map.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evicts_least_recently_used_within_budget() {
        let mut c = FrameCache::new(10);
        c.insert((0, 0), Arc::from(vec![0u8; 4]));
        c.insert((0, 1), Arc::from(vec![0u8; 4]));
        assert!(c.get((0, 0)).is_some());
        c.insert((0, 2), Arc::from(vec![0u8; 4]));
        assert!(c.get((0, 1)).is_none());
        assert!(c.get((0, 0)).is_some() && c.get((0, 2)).is_some());
        assert_eq!(c.len(), 2);
        c.insert((1, 0), Arc::from(vec![0u8; 11]));
        assert_eq!(c.len(), 2);
    }
}
