//! `synth.json` and `sim-config.json`: what a run was asked to do and what it produced.
//!
//! The manifest holds only values that follow from the parameters (no timings, no thread count),
//! so two runs with the same parameters write byte-identical manifests. A folder that already
//! holds a manifest with other parameters is refused, so episodes of different runs never mix;
//! one with the same parameters is resumed. The manifest is written (incomplete, without
//! episodes) before the first episode, so an interrupted run is recognised too.

use std::fmt;
use std::path::Path;

use anyhow::{Context, Result, bail};
use navifleet_sim::SimConfig;
use serde::Serialize;

use super::record::{EpisodeEntry, Status};
use super::{SceneChoice, SynthArgs};
use crate::simargs::{ImageSize, TaskArg};

/// File name of the manifest in the output folder.
pub const MANIFEST: &str = "synth.json";
/// File name of the effective simulator config (loadable with `--sim-config`).
pub const SIM_CONFIG: &str = "sim-config.json";
/// Version of the manifest layout; bump when a field changes meaning.
const MANIFEST_VERSION: u32 = 1;

/// The parameters that determine a run's output (not `--out`, not `--threads`).
#[derive(Debug, Clone, Serialize)]
pub struct Params {
    /// `--scene`.
    pub scene: SceneChoice,
    /// `--episodes`.
    pub episodes: u32,
    /// `--episodes-per-world`.
    pub episodes_per_world: u32,
    /// `--seed`.
    pub seed: u64,
    /// `--task`.
    pub task: TaskArg,
    /// Effective steering noise (the flag or the config's), rad/s.
    pub steering_noise_rad_s: f64,
    /// `--image-size`.
    pub image_size: ImageSize,
    /// `--jpeg-quality`.
    pub jpeg_quality: u8,
    /// The full effective simulator config.
    pub sim_config: SimConfig,
}

impl Params {
    /// The parameters of `args` run with `cfg`.
    pub fn new(args: &SynthArgs, cfg: &SimConfig) -> Params {
        Params {
            scene: args.scene,
            episodes: args.episodes,
            episodes_per_world: args.episodes_per_world,
            seed: args.seed,
            task: args.task,
            steering_noise_rad_s: cfg.expert.noise_std_rad_s,
            image_size: args.image_size,
            jpeg_quality: args.jpeg_quality,
            sim_config: cfg.clone(),
        }
    }

    /// The command line that reproduces the run, `DIR` standing for the folder of the manifest
    /// (kept symbolic so that the manifest does not change when the folder moves; run in that
    /// same folder it verifies and completes the run).
    fn command(&self) -> String {
        let scene =
            serde_json::to_value(self.scene).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default();
        format!(
            "navifleet-worker synth --out DIR --scene {scene} --episodes {} --episodes-per-world {} --seed {} \
             --task {} --steering-noise {} --image-size {} --jpeg-quality {} --sim-config DIR/{SIM_CONFIG}",
            self.episodes,
            self.episodes_per_world,
            self.seed,
            self.task.name(),
            self.steering_noise_rad_s,
            self.image_size,
            self.jpeg_quality,
        )
    }
}

/// Skipped attempts by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct SkipCounts {
    /// Task (or world) could not be sampled.
    pub sampling_failed: usize,
    /// Task could not be prepared or driven.
    pub prepare_failed: usize,
    /// The expert did not reach the goal.
    pub expert_failed: usize,
}

impl SkipCounts {
    /// Counts the skipped entries.
    pub fn of(entries: &[EpisodeEntry]) -> SkipCounts {
        let n = |s: Status| entries.iter().filter(|e| e.status == s).count();
        SkipCounts {
            sampling_failed: n(Status::SamplingFailed),
            prepare_failed: n(Status::PrepareFailed),
            expert_failed: n(Status::ExpertFailed),
        }
    }

    /// All skipped attempts.
    pub fn total(&self) -> usize {
        self.sampling_failed + self.prepare_failed + self.expert_failed
    }
}

impl fmt::Display for SkipCounts {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "expert failed {}, sampling failed {}, prepare failed {}",
            self.expert_failed, self.sampling_failed, self.prepare_failed
        )
    }
}

/// The manifest file.
#[derive(Serialize)]
struct Manifest<'a> {
    version: u32,
    /// False while the run is in progress (or was interrupted): `episodes` is then empty.
    complete: bool,
    generator: String,
    command: String,
    params: &'a Params,
    written: usize,
    skipped: SkipCounts,
    frames: u64,
    bytes: u64,
    episodes: &'a [EpisodeEntry],
}

/// Checks an existing manifest in `dir`: `Ok(true)` when it has the same parameters (resume),
/// `Ok(false)` when there is none, an error when it describes a different run.
pub fn check_existing(dir: &Path, params: &Params) -> Result<bool> {
    let path = dir.join(MANIFEST);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let old: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))?;
    let new = serde_json::to_value(params).context("serialising the parameters")?;
    if old.get("params") != Some(&new) {
        bail!(
            "{} already holds a synth run with other parameters ({}); use another --out or remove the folder",
            dir.display(),
            path.display()
        );
    }
    Ok(true)
}

/// Writes `sim-config.json` and `synth.json` atomically; `complete` once `entries` lists every
/// attempt of the run.
pub fn write(dir: &Path, params: &Params, cfg: &SimConfig, entries: &[EpisodeEntry], complete: bool) -> Result<()> {
    let written: Vec<&EpisodeEntry> = entries.iter().filter(|e| e.status == Status::Written).collect();
    let manifest = Manifest {
        version: MANIFEST_VERSION,
        complete,
        generator: format!("navifleet-worker {}", env!("CARGO_PKG_VERSION")),
        command: params.command(),
        params,
        written: written.len(),
        skipped: SkipCounts::of(entries),
        frames: written.iter().map(|e| e.frames).sum(),
        bytes: written.iter().map(|e| e.bytes).sum(),
        episodes: entries,
    };
    // Serialised straight from the structs, so fields keep their declared (readable) order.
    let files =
        [(SIM_CONFIG, serde_json::to_string_pretty(cfg)?), (MANIFEST, serde_json::to_string_pretty(&manifest)?)];
    for (name, text) in files {
        let text = text + "\n";
        let path = dir.join(name);
        navifleet_dataset::write_atomic(&path, text.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
