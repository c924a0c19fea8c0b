//! The resumable training state: everything `train --resume` needs to continue exactly where a
//! killed trainer stopped — weights, optimiser moments, EMA, the step counter (which also fixes
//! every random draw and the learning rate), the KL ramp and the loader's cursor.
//!
//! Layout: `<run>/state/step-<stage>-<step>/` holds `train.json` plus burnpack files
//! (`model.bpk`, `optim.bpk`, `ema.bpk`, `cvae.bpk`, `cvae_optim.bpk`, as the stage needs), and
//! `<run>/state/LATEST` names the newest complete snapshot. A snapshot is written into a temp
//! folder, every file fsynced, the folder renamed into place and the parent fsynced; only then is
//! `LATEST` replaced (temp file, fsync, rename, fsync). A crash at any point leaves `LATEST`
//! naming a complete snapshot. Burnpack (not safetensors) is used because it keeps parameter
//! ids, which key the optimiser state.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use navifleet_policy::prior::cvae::KlSchedule;
use serde::{Deserialize, Serialize};

use crate::loader::LoaderState;

/// Version of `train.json`.
pub const STATE_FORMAT: u32 = 1;
/// Snapshots kept besides the newest (a fallback if the newest is damaged on disk).
const KEEP_OLDER: usize = 1;

/// Which stage a run is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Pre-training the CVAE prior.
    Cvae,
    /// Training NaviBridger (or the DDPM baseline).
    Policy,
}

impl Stage {
    /// Short name for logs, files and metrics.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Cvae => "cvae",
            Stage::Policy => "policy",
        }
    }
}

/// `train.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainProgress {
    /// [`STATE_FORMAT`].
    pub format: u32,
    /// The stage in progress.
    pub stage: Stage,
    /// Optimiser steps taken in this stage.
    pub step: u64,
    /// Optimiser steps taken in the run, all stages (monotonic: metrics are keyed by it).
    pub global_step: u64,
    /// Where the stage's loader stands (its epoch is the stage's epoch).
    pub loader: LoaderState,
    /// Optimiser steps per epoch, fixed at the stage's first epoch (the lr schedule needs it).
    pub steps_per_epoch: u64,
    /// Updates of the EMA so far.
    pub ema_updates: u64,
    /// The CVAE's KL ramp (CVAE stage).
    pub kl: Option<KlSchedule>,
    /// Samples trained on in this stage.
    pub samples: u64,
    /// The newest published checkpoint (the parent of the next).
    pub last_checkpoint: Option<String>,
    /// Global step at which `last_checkpoint` was published (so a finished run that is resumed
    /// again does not publish the same weights twice).
    #[serde(default)]
    pub last_published_step: u64,
    /// sha256 of the model configuration JSON: a resume with another model is refused.
    pub model_digest: String,
}

/// A snapshot as bytes: `train.json` plus named burnpack blobs.
#[derive(Debug, Clone)]
pub struct Snapshot {
    /// The progress record.
    pub progress: TrainProgress,
    /// `(file name, bytes)` of each module / optimiser record.
    pub files: Vec<(String, Vec<u8>)>,
}

impl Snapshot {
    /// The bytes of `name`, if the snapshot has it.
    pub fn file(&self, name: &str) -> Option<&[u8]> {
        self.files.iter().find(|(n, _)| n == name).map(|(_, b)| b.as_slice())
    }
}

/// The `state/` folder of a run.
#[derive(Debug, Clone)]
pub struct StateDir {
    root: PathBuf,
}

impl StateDir {
    /// `<run>/state`, created if missing; stale temp folders of a crashed write are removed.
    pub fn open(run_dir: &Path) -> Result<Self> {
        let root = run_dir.join("state");
        fs::create_dir_all(&root).with_context(|| format!("creating {}", root.display()))?;
        for entry in fs::read_dir(&root)?.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with(".tmp-") {
                let _ = fs::remove_dir_all(entry.path()).or_else(|_| fs::remove_file(entry.path()));
            }
        }
        Ok(Self { root })
    }

    /// Writes `snap` as the newest snapshot, atomically, and prunes old ones.
    pub fn save(&self, snap: &Snapshot) -> Result<PathBuf> {
        let name = format!("step-{}-{:012}", snap.progress.stage.name(), snap.progress.step);
        let tmp = self.root.join(format!(".tmp-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&tmp);
        fs::create_dir_all(&tmp)?;
        let json = serde_json::to_vec_pretty(&snap.progress)?;
        for (file, bytes) in
            snap.files.iter().map(|(n, b)| (n.as_str(), b.as_slice())).chain([("train.json", &json[..])])
        {
            let mut f = fs::File::create(tmp.join(file)).with_context(|| format!("writing {file}"))?;
            f.write_all(bytes)?;
            f.sync_all()?;
        }
        fsync_dir(&tmp)?;
        let dest = self.root.join(&name);
        if dest.exists() {
            // The same step saved twice (e.g. an epoch end that is also a state step).
            fs::remove_dir_all(&dest)?;
        }
        fs::rename(&tmp, &dest)?;
        fsync_dir(&self.root)?;
        navifleet_dataset::write_atomic(&self.root.join("LATEST"), name.as_bytes())?;
        self.prune(&name)?;
        Ok(dest)
    }

    /// The newest complete snapshot, if any.
    pub fn load_latest(&self) -> Result<Option<Snapshot>> {
        let latest = self.root.join("LATEST");
        let name = match fs::read_to_string(&latest) {
            Ok(n) => n.trim().to_owned(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("reading {}", latest.display())),
        };
        if name.is_empty() || name.contains(['/', '\\']) || name.starts_with('.') {
            bail!("{} names {name:?}, not a snapshot folder", latest.display());
        }
        let dir = self.root.join(&name);
        let json = fs::read(dir.join("train.json")).with_context(|| format!("reading {}/train.json", dir.display()))?;
        let progress: TrainProgress =
            serde_json::from_slice(&json).with_context(|| format!("parsing {}/train.json", dir.display()))?;
        if progress.format != STATE_FORMAT {
            bail!("training state format {} (this build reads {STATE_FORMAT})", progress.format);
        }
        progress.loader.validate()?;
        let mut files = Vec::new();
        for entry in fs::read_dir(&dir)?.flatten() {
            let file = entry.file_name().to_string_lossy().into_owned();
            if file.ends_with(".bpk") {
                files.push((file, fs::read(entry.path())?));
            }
        }
        files.sort();
        Ok(Some(Snapshot { progress, files }))
    }

    fn prune(&self, newest: &str) -> Result<()> {
        let mut snaps: Vec<String> = fs::read_dir(&self.root)?
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with("step-") && n != newest)
            .collect();
        snaps.sort_by_key(|n| fs::metadata(self.root.join(n)).and_then(|m| m.modified()).ok());
        let excess = snaps.len().saturating_sub(KEEP_OLDER);
        for old in &snaps[..excess] {
            let _ = fs::remove_dir_all(self.root.join(old));
        }
        Ok(())
    }
}

fn fsync_dir(dir: &Path) -> Result<()> {
    fs::File::open(dir).and_then(|d| d.sync_all()).with_context(|| format!("fsync {}", dir.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn progress(step: u64) -> TrainProgress {
        TrainProgress {
            format: STATE_FORMAT,
            stage: Stage::Policy,
            step,
            global_step: step,
            loader: LoaderState::fresh(0, 0),
            steps_per_epoch: 10,
            ema_updates: step,
            kl: None,
            samples: step * 4,
            last_checkpoint: None,
            last_published_step: 0,
            model_digest: "x".into(),
        }
    }

    #[test]
    fn latest_names_the_newest_complete_snapshot_and_old_ones_are_pruned() {
        let dir = tempfile::tempdir().unwrap();
        let state = StateDir::open(dir.path()).unwrap();
        assert!(state.load_latest().unwrap().is_none());
        for step in [5, 10, 15] {
            state
                .save(&Snapshot { progress: progress(step), files: vec![("model.bpk".into(), vec![step as u8; 3])] })
                .unwrap();
        }
        let snap = state.load_latest().unwrap().unwrap();
        assert_eq!(snap.progress.step, 15);
        assert_eq!(snap.file("model.bpk"), Some(&[15u8; 3][..]));
        let kept = fs::read_dir(dir.path().join("state"))
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with("step-"))
            .count();
        assert_eq!(kept, 1 + KEEP_OLDER);
    }

    #[test]
    fn a_torn_write_is_invisible_and_cleaned() {
        let dir = tempfile::tempdir().unwrap();
        let state = StateDir::open(dir.path()).unwrap();
        state.save(&Snapshot { progress: progress(5), files: vec![] }).unwrap();
        // A crash half way through the next save: the temp folder exists, LATEST is untouched.
        let torn = dir.path().join("state/.tmp-step-policy-000000000010-999");
        fs::create_dir_all(&torn).unwrap();
        fs::write(torn.join("train.json"), b"{\"format\": 1, \"sta").unwrap();
        let state = StateDir::open(dir.path()).unwrap();
        assert!(!torn.exists());
        assert_eq!(state.load_latest().unwrap().unwrap().progress.step, 5);
        // A LATEST pointing outside the folder is refused.
        fs::write(dir.path().join("state/LATEST"), b"../elsewhere").unwrap();
        assert!(state.load_latest().is_err());
    }
}
