//! The shards a worker serves: every finished episode file under its data directories, hashed
//! (the shard id is content-derived, so two workers holding the same file announce one shard)
//! and indexed under the sample configuration, which fixes each shard's sample count.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use anyhow::{Context, Result, bail};
use navifleet_dataset::{Dataset, DatasetConfig, EpisodeReader, file_sha256, find_episodes};
use navifleet_protocol::messages::data::MAX_TEXT_LEN;
use navifleet_protocol::{ShardId, ShardInfo};

use crate::pool;

/// The served episodes: what the announcement lists, and the dataset the builders fork.
#[derive(Debug)]
pub struct Catalogue {
    /// One entry per episode, in the dataset's episode order (sorted by path).
    pub shards: Vec<ShardInfo>,
    /// The episodes, indexed; builders take one [`Dataset::fork`] each.
    pub dataset: Dataset,
    /// Shard id → episode index in `dataset`, to route a lease to its file.
    episode_of: HashMap<ShardId, usize>,
    /// Files found but not served (cut off, unreadable, duplicate), for the startup log.
    pub skipped: usize,
}

/// What a scan saw of the data directories: every finished episode file with its size and
/// modification time. Polling compares fingerprints to notice new, changed or removed files
/// without hashing anything.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Fingerprint(Vec<(PathBuf, u64, Option<SystemTime>)>);

impl Fingerprint {
    /// Lists `dirs` (no file is read).
    pub fn of(dirs: &[PathBuf]) -> Result<Self> {
        let found = find_episodes(dirs).context("listing the data directories")?;
        let mut files = Vec::with_capacity(found.episodes.len());
        for path in found.episodes {
            // A file that vanished between the listing and the stat is simply not listed.
            if let Ok(m) = std::fs::metadata(&path) {
                files.push((path, m.len(), m.modified().ok()));
            }
        }
        Ok(Self(files))
    }
}

/// sha256 of files already hashed, keyed by (size, mtime): a rescan hashes only new or changed
/// files.
#[derive(Debug, Default)]
pub struct HashCache(HashMap<PathBuf, (u64, Option<SystemTime>, [u8; 32])>);

impl HashCache {
    fn hash(&self, path: &Path) -> Result<[u8; 32], String> {
        let meta = std::fs::metadata(path).map_err(|e| e.to_string())?;
        let (len, mtime) = (meta.len(), meta.modified().ok());
        if let Some((l, t, h)) = self.0.get(path)
            && (*l, *t) == (len, mtime)
        {
            return Ok(*h);
        }
        file_sha256(path).map_err(|e| e.to_string())
    }

    fn remember(&mut self, path: &Path, hash: [u8; 32]) {
        if let Ok(meta) = std::fs::metadata(path) {
            self.0.insert(path.to_owned(), (meta.len(), meta.modified().ok(), hash));
        }
    }
}

/// What probing one file found.
enum Probe {
    /// A readable episode.
    Episode { path: PathBuf, hash: [u8; 32], episode: String, bytes: u64 },
    /// Not servable, with the reason for the log.
    Skipped { path: PathBuf, reason: String },
}

impl Catalogue {
    /// Finds, hashes and indexes every `*.mcap` under `dirs` on `threads` threads, reusing (and
    /// filling) `cache`. Cut-off (`.partial`), unreadable and duplicate files are skipped with a
    /// warning; no servable episode at all is an error unless `allow_empty` (a rescanning worker
    /// waiting for fleet episodes to arrive serves an empty catalogue).
    pub fn scan_cached(
        dirs: &[PathBuf],
        config: DatasetConfig,
        threads: usize,
        allow_empty: bool,
        cache: &mut HashCache,
    ) -> Result<Self> {
        let found = find_episodes(dirs).context("scanning the data directories")?;
        for p in &found.partial {
            tracing::warn!("skipping cut-off recording {} (run `navifleet-worker recover` on it)", p.display());
        }
        let limits = config.limits.clone();
        let known = &*cache;
        let probes =
            pool::map_ordered(found.episodes.len(), threads, |i| Ok(probe(&found.episodes[i], &limits, known)))?;
        for p in &probes {
            if let Probe::Episode { path, hash, .. } = p {
                cache.remember(path, *hash);
            }
        }
        let mut skipped = found.partial.len();
        let (mut seen_hash, mut seen_id) = (HashSet::new(), HashSet::new());
        let mut kept = Vec::new();
        for p in probes {
            match p {
                Probe::Skipped { path, reason } => {
                    tracing::warn!("skipping {}: {reason}", path.display());
                    skipped += 1;
                }
                Probe::Episode { path, hash, .. } if !seen_hash.insert(hash) => {
                    tracing::warn!("skipping {}: same content as another file already served", path.display());
                    skipped += 1;
                }
                Probe::Episode { path, episode, .. } if seen_id.contains(&episode) => {
                    tracing::warn!("skipping {}: another file already holds episode {episode:?}", path.display());
                    skipped += 1;
                }
                Probe::Episode { path, hash, episode, bytes } => {
                    seen_id.insert(episode.clone());
                    kept.push((path, hash, episode, bytes));
                }
            }
        }
        if kept.is_empty() && allow_empty {
            let dataset = Dataset::open(&[], config).context("indexing the episodes")?;
            return Ok(Catalogue { shards: Vec::new(), dataset, episode_of: HashMap::new(), skipped });
        }
        if kept.is_empty() {
            let dirs: Vec<_> = dirs.iter().map(|d| d.display().to_string()).collect();
            bail!("no servable episode (*.mcap) under {}", dirs.join(", "));
        }
        let paths: Vec<PathBuf> = kept.iter().map(|k| k.0.clone()).collect();
        let dataset = Dataset::open(&paths, config).context("indexing the episodes")?;
        let mut shards = Vec::with_capacity(kept.len());
        let mut episode_of = HashMap::with_capacity(kept.len());
        for (e, (path, hash, episode, bytes)) in kept.into_iter().enumerate() {
            let samples = u32::try_from(dataset.index().samples_of(e).len())
                .with_context(|| format!("{} has more than u32::MAX samples", path.display()))?;
            let shard = ShardId::from_content_hash(&hash);
            episode_of.insert(shard.clone(), e);
            shards.push(ShardInfo { shard, samples, content_hash: hash, episode: clip(episode), bytes });
        }
        Ok(Catalogue { shards, dataset, episode_of, skipped })
    }

    /// The episode index and sample count of `shard`, if this worker serves it.
    pub fn lookup(&self, shard: &ShardId) -> Option<(usize, u32)> {
        self.episode_of.get(shard).map(|&e| (e, self.shards[e].samples))
    }

    /// Samples over every shard.
    pub fn samples(&self) -> u64 {
        self.shards.iter().map(|s| u64::from(s.samples)).sum()
    }
}

/// Hashes and opens one file (index only, no image decoded).
fn probe(path: &Path, limits: &navifleet_dataset::ReadLimits, cache: &HashCache) -> Probe {
    let skipped = |reason: String| Probe::Skipped { path: path.to_owned(), reason };
    let hash = match cache.hash(path) {
        Ok(h) => h,
        Err(e) => return skipped(e),
    };
    let reader = match EpisodeReader::open_with(path, limits) {
        Ok(r) => r,
        Err(e) => return skipped(e.to_string()),
    };
    let bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    Probe::Episode { path: path.to_owned(), hash, episode: reader.meta().episode_id.clone(), bytes }
}

/// The episode id cut to the announcement's text limit, on a character boundary.
fn clip(mut s: String) -> String {
    if s.len() > MAX_TEXT_LEN {
        let mut end = MAX_TEXT_LEN;
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        s.truncate(end);
    }
    s
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn long_ids_are_clipped_on_char_boundaries() {
        assert_eq!(clip("abc".into()), "abc");
        let s = "é".repeat(MAX_TEXT_LEN);
        let c = clip(s);
        assert!(c.len() <= MAX_TEXT_LEN && c.len() >= MAX_TEXT_LEN - 1);
    }

    #[test]
    fn nothing_servable_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("junk.mcap"), b"not an episode").unwrap();
        std::fs::write(dir.path().join("cut.mcap.partial"), b"cut").unwrap();
        let scan = |dirs: &[PathBuf], empty_ok| {
            Catalogue::scan_cached(dirs, DatasetConfig::default(), 2, empty_ok, &mut HashCache::default())
        };
        let err = scan(&[dir.path().to_path_buf()], false).unwrap_err();
        assert!(err.to_string().contains("no servable episode"), "{err:#}");
        assert!(scan(&[dir.path().join("missing")], false).is_err());
        // A rescanning worker serves nothing until episodes arrive; a missing folder still fails.
        let empty = scan(&[dir.path().to_path_buf()], true).unwrap();
        assert!(empty.shards.is_empty() && empty.skipped == 2);
        assert!(scan(&[dir.path().join("missing")], true).is_err());
    }

    #[test]
    fn fingerprints_notice_new_changed_and_removed_files_only() {
        let dir = tempfile::tempdir().unwrap();
        let dirs = [dir.path().to_path_buf()];
        let a = Fingerprint::of(&dirs).unwrap();
        std::fs::write(dir.path().join("x.mcap.partial"), b"cut").unwrap();
        assert_eq!(Fingerprint::of(&dirs).unwrap(), a, "recordings in progress are not episodes");
        std::fs::write(dir.path().join("x.mcap"), b"1").unwrap();
        let b = Fingerprint::of(&dirs).unwrap();
        assert_ne!(a, b);
        std::fs::write(dir.path().join("x.mcap"), b"12").unwrap();
        let c = Fingerprint::of(&dirs).unwrap();
        assert_ne!(b, c, "a size change is a change");
        std::fs::remove_file(dir.path().join("x.mcap")).unwrap();
        assert_eq!(Fingerprint::of(&dirs).unwrap(), a);
    }
}
