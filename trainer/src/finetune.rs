//! Fine-tuning on fleet episodes: which checkpoint a fine-tune starts from, which fleet episodes
//! it trains on, and the weighted mix of those with the base data.
//!
//! The selection is frozen when the fine-tune starts and saved as `finetune.json` in the run
//! folder (atomically), so a resumed fine-tune trains on exactly the episodes it started with,
//! even while robots keep uploading; the record is also the run's provenance (parent checkpoint,
//! every fleet episode considered and why it was or was not used).
//!
//! Shards are recognised by content: a fleet episode's shard id is the sha256 of its file, which
//! is what the workers serving the fleet folder announce. Everything else the run's data source
//! serves is the `base` group.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use navifleet_dataset::{EpisodeReader, file_sha256, find_episodes};
use navifleet_protocol::transfer::CheckpointStore;
use navifleet_protocol::{CheckpointId, ShardId};
use serde::{Deserialize, Serialize};

use crate::config::FleetSelect;
use crate::loader::DataMix;

/// Name of the record in the run folder.
pub const RECORD_FILE: &str = "finetune.json";
/// Group of fleet episodes the fine-tune does not train on (filtered out, or arrived after it
/// started).
const EXCLUDED_GROUP: &str = "excluded";

/// One ingested fleet episode as the fine-tune saw it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FleetEpisode {
    /// Episode id from the file's metadata.
    pub episode: String,
    /// The robot that recorded it.
    pub robot: Option<String>,
    /// The checkpoint that drove it.
    pub checkpoint: Option<String>,
    /// sha256 of the file (hex): its shard id.
    pub sha256: String,
    /// File, relative to the fleet folder.
    pub file: PathBuf,
    /// The robot reached the goal.
    pub success: bool,
    /// Control ticks an operator or expert commanded.
    pub interventions: u32,
    /// Ticks recorded.
    pub frames: usize,
    /// Whether the fine-tune trains on it.
    pub selected: bool,
}

impl FleetEpisode {
    /// The shard id workers announce for this file.
    pub fn shard(&self) -> Result<ShardId> {
        let bytes = hex::decode(&self.sha256).context("fleet episode hash")?;
        let hash: [u8; 32] = bytes.try_into().map_err(|_| anyhow::anyhow!("fleet episode hash is not 32 bytes"))?;
        Ok(ShardId::from_content_hash(&hash))
    }
}

/// Whether `e` matches any of `rules`.
pub fn selects(rules: &[FleetSelect], success: bool, interventions: u32) -> bool {
    rules.iter().any(|r| match r {
        FleetSelect::All => true,
        FleetSelect::Success => success,
        FleetSelect::Intervention => interventions > 0,
    })
}

/// Reads every finished episode under `dir` (a missing folder has none) and applies `rules`.
/// Unreadable files are skipped with a warning, never trained on.
pub fn scan_fleet(dir: &Path, rules: &[FleetSelect]) -> Result<Vec<FleetEpisode>> {
    if !dir.exists() {
        return Ok(Vec::new());
    }
    let found = find_episodes(&[dir.to_path_buf()]).with_context(|| format!("listing {}", dir.display()))?;
    let mut out = Vec::with_capacity(found.episodes.len());
    for path in found.episodes {
        let read = || -> Result<FleetEpisode> {
            let sha = file_sha256(&path)?;
            let reader = EpisodeReader::open(&path)?;
            let meta = reader.meta();
            let interventions =
                reader.frames().iter().filter(|f| f.policy.as_ref().is_some_and(|p| p.intervention)).count();
            let success = meta.outcome.is_some_and(|o| o.success);
            let interventions = u32::try_from(interventions).unwrap_or(u32::MAX);
            Ok(FleetEpisode {
                episode: meta.episode_id.clone(),
                robot: meta.robot_id.clone(),
                checkpoint: meta.checkpoint_id.clone(),
                sha256: hex::encode(sha),
                file: path.strip_prefix(dir).unwrap_or(&path).to_path_buf(),
                success,
                interventions,
                frames: reader.len(),
                selected: selects(rules, success, interventions),
            })
        };
        match read() {
            Ok(e) => out.push(e),
            Err(e) => tracing::warn!("fine-tune: skipping fleet episode {}: {e:#}", path.display()),
        }
    }
    Ok(out)
}

/// What a fine-tune started from and trains on; `finetune.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FinetuneRecord {
    /// The checkpoint the weights came from: the parent of every checkpoint the run publishes.
    pub parent: String,
    /// The mix (`fleet=…,base=…`).
    pub mix: String,
    /// The selection rules.
    pub select: Vec<FleetSelect>,
    /// The fleet folder.
    pub fleet_dir: PathBuf,
    /// Every fleet episode present when the fine-tune started.
    pub fleet: Vec<FleetEpisode>,
    /// Unix time the fine-tune started, ms.
    pub started_at_ms: u64,
}

impl FinetuneRecord {
    /// Selected fleet episodes.
    pub fn selected(&self) -> impl Iterator<Item = &FleetEpisode> {
        self.fleet.iter().filter(|e| e.selected)
    }

    /// Writes the record atomically into `run_dir`.
    pub fn save(&self, run_dir: &Path) -> Result<()> {
        let json = serde_json::to_vec_pretty(self)?;
        navifleet_dataset::write_atomic(&run_dir.join(RECORD_FILE), &json)?;
        Ok(())
    }

    /// Reads `run_dir`'s record, if any.
    pub fn load(run_dir: &Path) -> Result<Option<Self>> {
        let path = run_dir.join(RECORD_FILE);
        match std::fs::read(&path) {
            Ok(bytes) => {
                Ok(Some(serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", path.display()))?))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
        }
    }

    /// The loader mix: selected episodes are `fleet`; fleet episodes not selected, and any file
    /// in the fleet folder now that the record does not list (it arrived later), are excluded;
    /// every other shard is `base`.
    pub fn data_mix(&self) -> Result<DataMix> {
        let mut mix = DataMix::parse(&self.mix)?;
        if mix.names().iter().any(|n| n == "base") {
            mix.set_default("base")?;
        }
        for e in &self.fleet {
            if e.selected {
                mix.assign(e.shard()?, "fleet")?;
            } else {
                mix.exclude(e.shard()?, EXCLUDED_GROUP)?;
            }
        }
        if self.fleet_dir.exists() {
            let known: std::collections::HashSet<&str> = self.fleet.iter().map(|e| e.sha256.as_str()).collect();
            let found = find_episodes(std::slice::from_ref(&self.fleet_dir))?;
            for path in found.episodes {
                let sha = hex::encode(file_sha256(&path)?);
                if !known.contains(sha.as_str()) {
                    mix.exclude(ShardId::from_content_hash(&hex_to_hash(&sha)?), EXCLUDED_GROUP)?;
                }
            }
        }
        Ok(mix)
    }
}

fn hex_to_hash(hex_str: &str) -> Result<[u8; 32]> {
    hex::decode(hex_str)?.try_into().map_err(|_| anyhow::anyhow!("not a sha256"))
}

/// Finds checkpoint `spec` (a full id or a unique prefix of one) in `store` if given, else in the
/// store of every run under `out_dir` (`<out_dir>/*/checkpoints`). Its blob is verified against
/// its id before it is returned.
pub fn find_checkpoint(
    spec: &str,
    store: Option<&Path>,
    out_dir: &Path,
) -> Result<(Arc<CheckpointStore>, CheckpointId)> {
    let spec = spec.trim();
    if spec.is_empty() || !spec.bytes().all(|b| b.is_ascii_hexdigit()) {
        bail!("--from `{spec}` is not a checkpoint id (hex) or a prefix of one");
    }
    let dirs: Vec<PathBuf> = match store {
        Some(s) => vec![s.to_path_buf()],
        None => {
            let mut d = Vec::new();
            if let Ok(runs) = std::fs::read_dir(out_dir) {
                for r in runs.flatten() {
                    let c = r.path().join("checkpoints");
                    if c.is_dir() {
                        d.push(c);
                    }
                }
            }
            d.sort();
            d
        }
    };
    let mut hits: Vec<(PathBuf, CheckpointId)> = Vec::new();
    for dir in &dirs {
        let s = CheckpointStore::open(dir)?;
        for m in s.list()? {
            if m.content.id.as_str().starts_with(&spec.to_ascii_lowercase())
                && !hits.iter().any(|(_, id)| *id == m.content.id)
            {
                hits.push((dir.clone(), m.content.id.clone()));
            }
        }
    }
    match hits.as_slice() {
        [] => bail!(
            "no checkpoint {spec} in {}",
            if dirs.is_empty() {
                format!("any run under {}", out_dir.display())
            } else {
                dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(", ")
            }
        ),
        [(dir, id)] => {
            let s = Arc::new(CheckpointStore::open(dir)?);
            s.verify_blob(id).with_context(|| format!("checkpoint {id} in {} is damaged", dir.display()))?;
            Ok((s, id.clone()))
        }
        many => bail!("--from {spec} is ambiguous: {} checkpoints match", many.len()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rules_select_successes_and_interventions() {
        let both = [FleetSelect::Success, FleetSelect::Intervention];
        assert!(selects(&both, true, 0));
        assert!(selects(&both, false, 3));
        assert!(!selects(&both, false, 0));
        assert!(!selects(&[FleetSelect::Success], false, 3));
        assert!(selects(&[FleetSelect::All], false, 0));
    }

    #[test]
    fn the_mix_puts_selected_episodes_in_fleet_and_excludes_the_rest() {
        let dir = tempfile::tempdir().unwrap();
        let ep = |n: u8, selected| FleetEpisode {
            episode: format!("e{n}"),
            robot: Some("r1".into()),
            checkpoint: None,
            sha256: hex::encode([n; 32]),
            file: PathBuf::from(format!("r1/e{n}.mcap")),
            success: selected,
            interventions: 0,
            frames: 10,
            selected,
        };
        let record = FinetuneRecord {
            parent: "ab".repeat(32),
            mix: "fleet=0.3,base=0.7".into(),
            select: vec![FleetSelect::Success],
            fleet_dir: dir.path().join("missing"),
            fleet: vec![ep(1, true), ep(2, false)],
            started_at_ms: 1,
        };
        let mix = record.data_mix().unwrap();
        let id = |n: u8| ShardId::from_content_hash(&[n; 32]);
        assert_eq!(mix.group_of(&id(1)), Some(0), "fleet");
        assert_eq!(mix.group_of(&id(3)), Some(1), "anything else is base");
        assert_eq!(mix.weight(&mix.names()[usize::from(mix.group_of(&id(2)).unwrap())]), Some(0.0), "excluded");
        record.save(dir.path()).unwrap();
        assert_eq!(FinetuneRecord::load(dir.path()).unwrap(), Some(record));
        assert_eq!(FinetuneRecord::load(&dir.path().join("none")).unwrap(), None);
    }

    #[test]
    fn bad_checkpoint_specs_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        for spec in ["", "latest", "xyz"] {
            assert!(find_checkpoint(spec, None, dir.path()).is_err(), "{spec}");
        }
        let e = find_checkpoint("abc", None, dir.path()).unwrap_err().to_string();
        assert!(e.contains("no checkpoint abc"), "{e}");
    }
}
