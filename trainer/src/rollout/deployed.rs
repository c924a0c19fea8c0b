//! The deployed set on disk: every checkpoint a robot runs or may be sent back to, written by
//! the rollout daemon into the checkpoint store as `.deployed.json`, read by the trainer's
//! retention ([`crate::publish::Publisher`]) in whatever process prunes the store, so that a
//! deployed checkpoint is never pruned, even by a training run that knows nothing of rollouts.
//! Hidden (a leading dot), so the store's listing ignores it.

use std::collections::{BTreeSet, HashSet};
use std::io::Read;
use std::path::{Path, PathBuf};

use navifleet_protocol::CheckpointId;

use super::error::{Result, RolloutError};

/// File name under the store root.
pub const DEPLOYED_FILE: &str = ".deployed.json";
/// Largest deployed file read (10 000 robots on distinct checkpoints are ~700 KiB).
const MAX_DEPLOYED_FILE: u64 = 16 << 20;

/// The deployed file of the store at `store_root`.
pub fn path(store_root: &Path) -> PathBuf {
    store_root.join(DEPLOYED_FILE)
}

/// Replaces the deployed set atomically.
pub fn save(store_root: &Path, ids: &BTreeSet<CheckpointId>) -> Result<()> {
    let p = path(store_root);
    let bytes =
        serde_json::to_vec(ids).map_err(|e| RolloutError::BadState { path: p.clone(), reason: e.to_string() })?;
    navifleet_dataset::write_atomic(&p, &bytes).map_err(|source| RolloutError::Write { path: p, source })
}

/// The deployed set; empty when no rollout daemon ever wrote one.
pub fn load(store_root: &Path) -> Result<HashSet<CheckpointId>> {
    let p = path(store_root);
    let file = match std::fs::File::open(&p) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(HashSet::new()),
        Err(source) => return Err(RolloutError::Io { op: "open", path: p, source }),
    };
    let mut bytes = Vec::new();
    file.take(MAX_DEPLOYED_FILE + 1).read_to_end(&mut bytes).map_err(|source| RolloutError::Io {
        op: "read",
        path: p.clone(),
        source,
    })?;
    if bytes.len() as u64 > MAX_DEPLOYED_FILE {
        return Err(RolloutError::BadState { path: p, reason: format!("larger than {MAX_DEPLOYED_FILE} bytes") });
    }
    serde_json::from_slice(&bytes).map_err(|e| RolloutError::BadState { path: p, reason: e.to_string() })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    #[test]
    fn round_trips_and_is_empty_when_absent() {
        let dir = tempfile::tempdir().unwrap();
        assert!(load(dir.path()).unwrap().is_empty());
        let ids: BTreeSet<CheckpointId> = [1u8, 2].iter().map(|b| CheckpointId::from_sha256(&[*b; 32])).collect();
        save(dir.path(), &ids).unwrap();
        assert_eq!(load(dir.path()).unwrap(), ids.iter().cloned().collect::<HashSet<_>>());
        std::fs::write(path(dir.path()), b"[\"not a/valid id\"]").unwrap();
        assert!(load(dir.path()).is_err());
    }
}
