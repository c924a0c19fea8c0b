//! `trainer.toml`: every setting of a training run, with defaults that train the `small` preset
//! on one machine. Layers: built-in defaults < the TOML file (`--config`) < flags / `NAVIFLEET_*`
//! environment variables (applied in `main.rs`). Unknown fields are errors, so a typo is never
//! silently ignored; [`TrainerConfig::validate`] names the first bad field.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use navifleet_dataset::SampleConfig;
use navifleet_dataset::image_io::DEFAULT_JPEG_QUALITY;
use navifleet_policy::config::{DistanceMask, SigmaSampler};
use navifleet_policy::{Method, PolicyConfig, PriorKind, SamplerKind};
use navifleet_protocol::NetworkConfig;
use serde::{Deserialize, Serialize};

use crate::loader::LoaderConfig;
use crate::train::ema::EmaConfig;
use crate::train::schedule::{ScheduleConfig, ScheduleKind};

/// The whole run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct TrainerConfig {
    /// Where the run lives and what it computes on.
    pub run: RunConfig,
    /// What is trained.
    pub model: ModelConfig,
    /// AdamW.
    pub optim: OptimConfig,
    /// Learning-rate schedule of the policy stage.
    pub schedule: ScheduleConfig,
    /// EMA of the policy weights.
    pub ema: EmaConfig,
    /// Loop length and cadence.
    pub train: LoopConfig,
    /// The CVAE pre-training stage (prior `cvae` only).
    pub cvae: CvaeStageConfig,
    /// Where samples come from.
    pub data: DataConfig,
    /// The distributed loader (batch size, seed, timeouts).
    pub loader: LoaderConfig,
    /// Checkpoint signing, storage and retention.
    pub checkpoint: CheckpointConfig,
    /// Periodic evaluation on workers.
    pub eval: EvalConfig,
    /// Held-out diagnostics during training (where the policy loses, per step).
    pub diagnostics: DiagnosticsConfig,
    /// Fleet episodes: where ingest stores them, how fine-tuning mixes and selects them.
    pub fleet: FleetConfig,
    /// Staged rollouts to robot groups: defaults of `rollout start`, stage timeout, state file.
    pub rollout: crate::rollout::RolloutConfig,
    /// The Zenoh session (defaults: the hub role, listening on the well-known loopback port).
    pub network: Option<NetworkConfig>,
}

/// `[run]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Run name: the folder under `out_dir`.
    pub name: String,
    /// Parent folder of runs.
    pub out_dir: PathBuf,
    /// Compute device: `flex` (CPU, default), `tch`, `tch-cuda:N`, `cuda:N` (features).
    pub device: String,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self { name: "run".into(), out_dir: PathBuf::from("runs"), device: "flex".into() }
    }
}

/// `[model]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// `small` (CPU-trainable) or `reference` (the paper's network).
    pub preset: String,
    /// `bridge` (NaviBridger) or `ddpm` (the NoMaD baseline).
    pub method: Method,
    /// Prior of the bridge: `gaussian`, `rule` or `cvae`.
    pub prior: PriorKind,
    /// A full `PolicyConfig` JSON file used instead of the preset (method, prior and the
    /// overrides below still apply).
    pub config_file: Option<PathBuf>,
    /// Overrides `bridge.sampler`: `heun` (the reference), `euler`, `ancestral`, `dbim`.
    pub sampler: Option<SamplerKind>,
    /// Overrides `bridge.sampler_sigma_min`, the last nonzero σ of the sampling grid.
    pub sampler_sigma_min: Option<f64>,
    /// Overrides the training σ distribution (`bridge.sigma_sampler`), e.g.
    /// `{ kind = "log_normal", p_mean = -1.2, p_std = 1.2 }`.
    pub sigma_sampler: Option<SigmaSampler>,
    /// Overrides the distance-loss weight α (`loss.alpha`).
    pub alpha: Option<f64>,
    /// Overrides which samples the distance loss regresses (`reference`, `goal_visible`).
    pub distance_mask: Option<DistanceMask>,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            preset: "small".into(),
            method: Method::Bridge,
            prior: PriorKind::Gaussian,
            config_file: None,
            sampler: None,
            sampler_sigma_min: None,
            sigma_sampler: None,
            alpha: None,
            distance_mask: None,
        }
    }
}

impl ModelConfig {
    /// The policy configuration this section describes.
    pub fn policy_config(&self) -> Result<PolicyConfig> {
        let mut cfg = match &self.config_file {
            Some(path) => {
                let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
                serde_json::from_str(&text).with_context(|| format!("parsing policy config {}", path.display()))?
            }
            None => PolicyConfig::preset(&self.preset)?,
        };
        cfg.method = self.method;
        cfg.prior.kind = self.prior;
        if let Some(k) = self.sampler {
            cfg.bridge.sampler = k;
        }
        if let Some(s) = self.sampler_sigma_min {
            cfg.bridge.sampler_sigma_min = Some(s);
        }
        if let Some(s) = self.sigma_sampler {
            cfg.bridge.sigma_sampler = s;
        }
        if let Some(a) = self.alpha {
            cfg.loss.alpha = a;
        }
        if let Some(m) = self.distance_mask {
            cfg.loss.distance_mask = m;
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

/// `[optim]`: AdamW with the reference's (torch's) defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimConfig {
    /// Base learning rate (reference 1e-4).
    pub lr: f64,
    /// β₁ (0.9).
    pub beta1: f32,
    /// β₂ (0.999).
    pub beta2: f32,
    /// ε (torch default 1e-8).
    pub eps: f32,
    /// Decoupled weight decay (torch default 0.01).
    pub weight_decay: f32,
    /// Clip the global gradient norm to this value; none (the reference) by default.
    pub grad_clip_norm: Option<f32>,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self { lr: 1e-4, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01, grad_clip_norm: None }
    }
}

/// `[train]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoopConfig {
    /// Epochs of the policy stage (reference 30).
    pub epochs: u64,
    /// Stop after this many optimiser steps of the policy stage, whatever the epoch count.
    pub max_steps: Option<u64>,
    /// Seed of every random draw of the loop (goal masks, σ, noise, priors, dropout).
    pub seed: u64,
    /// Probability that a sample's goal is masked (reference 0.5).
    pub goal_mask_prob: f64,
    /// Data-parallel shards per step, each forward + backward on its own thread (gradients
    /// summed); unset: one per core on flex (at most 8), one on LibTorch and CUDA. A step is a
    /// function of (weights, batch, seed, shards): changing it changes the random draws.
    pub shards: Option<usize>,
    /// Write a metrics record every N steps.
    pub log_every_steps: u64,
    /// Save the resumable training state every N steps (and at every epoch end).
    pub state_every_steps: u64,
    /// Publish a signed checkpoint every N epochs (0: only at the end).
    pub publish_every_epochs: u64,
    /// Also publish every N steps (0: off); useful for short runs.
    pub publish_every_steps: u64,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self {
            epochs: 30,
            max_steps: None,
            seed: 0,
            goal_mask_prob: 0.5,
            shards: None,
            log_every_steps: 10,
            state_every_steps: 200,
            publish_every_epochs: 1,
            publish_every_steps: 0,
        }
    }
}

/// `[cvae]`: the pre-training stage (spec §4.3): its own loss, lr and schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CvaeStageConfig {
    /// Epochs (reference 30).
    pub epochs: u64,
    /// Stop after this many steps.
    pub max_steps: Option<u64>,
    /// Learning rate (reference 5e-6).
    pub lr: f64,
    /// Schedule (reference: StepLR(1000, 0.99) stepped per epoch, i.e. constant).
    pub schedule: ScheduleConfig,
}

impl Default for CvaeStageConfig {
    fn default() -> Self {
        Self {
            epochs: 30,
            max_steps: None,
            lr: 5e-6,
            schedule: ScheduleConfig { kind: ScheduleKind::Constant, ..ScheduleConfig::default() },
        }
    }
}

/// Where samples come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum DataSource {
    /// Data workers over Zenoh (the distributed loader).
    #[default]
    Workers,
    /// Episode files on this machine (`data.local`), same order and batches.
    Local,
}

/// `[data]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DataConfig {
    /// Workers or local files.
    pub source: DataSource,
    /// Episode folders for `source = "local"`.
    pub local: Vec<PathBuf>,
    /// Sample-building threads for `source = "local"`.
    pub threads: usize,
    /// How samples are built; workers must use the same (their announcements carry its digest).
    pub sample: SampleConfig,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self { source: DataSource::Workers, local: Vec::new(), threads: 2, sample: SampleConfig::default() }
    }
}

/// `[checkpoint]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CheckpointConfig {
    /// The trainer's secret key (`navifleet-trainer keygen`). Relative to the run folder's
    /// parent when relative. Default `trainer.key`.
    pub key: PathBuf,
    /// Checkpoint store; default `<run>/checkpoints`.
    pub store: Option<PathBuf>,
    /// Published checkpoints kept (older ones are pruned unless evaluated best or promoted).
    pub keep_last: usize,
    /// Bytes per transfer chunk.
    pub chunk_size: u32,
}

impl Default for CheckpointConfig {
    fn default() -> Self {
        Self { key: PathBuf::from("trainer.key"), store: None, keep_last: 5, chunk_size: 1 << 20 }
    }
}

/// Which fleet episodes fine-tuning trains on (any that matches one of the rules).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FleetSelect {
    /// Episodes that reached their goal.
    Success,
    /// Episodes in which an operator (or the simulator's expert) took over at least once: the
    /// corrective (HG-DAgger style) data.
    Intervention,
    /// Every ingested episode.
    All,
}

/// `[fleet]`: episodes recorded by robots.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FleetConfig {
    /// Where ingested fleet episodes are stored (`<dir>/<robot>/<episode>.mcap`). A worker
    /// serving this folder with `--rescan-ms` makes new episodes trainable without a restart.
    pub episodes_dir: PathBuf,
    /// Largest fleet episode ingest accepts, MiB.
    pub max_episode_mb: u64,
    /// Fine-tuning mix over the groups `fleet` (selected fleet episodes) and `base` (everything
    /// else the run's data source serves), e.g. `fleet=0.3,base=0.7`.
    pub mix: String,
    /// Which fleet episodes fine-tuning trains on.
    pub select: Vec<FleetSelect>,
}

impl Default for FleetConfig {
    fn default() -> Self {
        Self {
            episodes_dir: PathBuf::from("runs/fleet-episodes"),
            max_episode_mb: 1024,
            mix: "fleet=0.3,base=0.7".into(),
            select: vec![FleetSelect::Success, FleetSelect::Intervention],
        }
    }
}

/// `[diagnostics]`: every `every_steps` policy steps (and at the end), the weights as they would be
/// published are measured on held-out episodes ([`crate::offline`]): action error, the denoising
/// error at the σ values the sampler queries, the distance head against the predict-the-mean
/// baseline. Written to `diagnostics.jsonl` / `diagnostics.csv` and plotted under `plots/`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DiagnosticsConfig {
    /// Held-out episode folders (local files; none: diagnostics off).
    pub data: Vec<PathBuf>,
    /// Policy steps between two measurements (0: only at the end).
    pub every_steps: u64,
    /// Held-out samples with an expert action per measurement.
    pub max_samples: usize,
    /// Sampler steps k of the action error.
    pub k: Vec<usize>,
    /// Action chunks per observation (N of the minimum-over-N error).
    pub num_samples: usize,
}

impl Default for DiagnosticsConfig {
    fn default() -> Self {
        Self { data: Vec::new(), every_steps: 100, max_samples: 128, k: vec![10, 4, 2], num_samples: 4 }
    }
}

/// `[eval]`: what an evaluation runs (the paper's Table 1/3 protocol on the built-in simulator).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    /// Evaluate every N epochs during `train` (0: never).
    pub every_epochs: u64,
    /// Evaluate the final checkpoint when `train` ends (and wait for it).
    pub at_end: bool,
    /// Scene families (`indoor`, `outdoor`).
    pub scenes: Vec<String>,
    /// World seeds per scene.
    pub world_seeds: Vec<u64>,
    /// Task kinds (`basic`, `adaptation`).
    pub tasks: Vec<String>,
    /// Episodes (task seeds `first_seed..first_seed + episodes`) per (scene, world, task).
    pub episodes: u64,
    /// First task seed (pick seeds no training episode used to evaluate on unseen routes).
    pub first_seed: u64,
    /// Sampler steps k to evaluate.
    pub k: Vec<u32>,
    /// Also run the prior alone (k = 0, the paper's "source" row).
    pub source: bool,
    /// Oracle evaluations beside the normal one, to tell which part of the policy fails:
    /// `true_localisation` (the policy's actions from the map node nearest the exact pose: tests
    /// the action generator) and `expert_actions` (the learned localisation, the simulator's
    /// expert driving to its sub-goal: tests the distance head). Empty: the policy alone.
    pub oracle: Vec<navifleet_protocol::EvalOracle>,
    /// Candidate chunks per control step.
    pub num_samples: u32,
    /// Control-step cap per episode.
    pub max_steps: u32,
    /// Simulator config (TOML) sent with every job; default: the simulator's defaults.
    pub sim_config: Option<PathBuf>,
    /// JPEG quality of the round trip evaluation frames take, like the recordings the policy
    /// trained on (`navifleet-worker synth` records at 90); 0 feeds rendered frames losslessly.
    pub jpeg_quality: u8,
    /// Milliseconds a worker may hold an episode before it is run elsewhere.
    pub episode_deadline_ms: u64,
    /// Trajectories drawn in the report's PNG.
    pub trajectories: usize,
    /// Wait at most this long for workers to finish an evaluation, seconds.
    pub timeout_s: u64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            every_epochs: 0,
            at_end: false,
            scenes: vec!["indoor".into()],
            world_seeds: vec![1],
            tasks: vec!["basic".into()],
            episodes: 10,
            first_seed: 0,
            k: vec![10],
            source: false,
            oracle: Vec::new(),
            num_samples: 8,
            max_steps: 600,
            sim_config: None,
            jpeg_quality: DEFAULT_JPEG_QUALITY,
            episode_deadline_ms: 600_000,
            trajectories: 4,
            timeout_s: 3600,
        }
    }
}

impl TrainerConfig {
    /// Reads a TOML file; relative paths in it are taken relative to its folder.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let mut cfg: Self = toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        let rebase = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        rebase(&mut cfg.run.out_dir);
        rebase(&mut cfg.checkpoint.key);
        cfg.checkpoint.store.iter_mut().for_each(rebase);
        cfg.data.local.iter_mut().for_each(rebase);
        cfg.diagnostics.data.iter_mut().for_each(rebase);
        cfg.eval.sim_config.iter_mut().for_each(rebase);
        cfg.model.config_file.iter_mut().for_each(rebase);
        rebase(&mut cfg.fleet.episodes_dir);
        cfg.rollout.state_file.iter_mut().for_each(rebase);
        Ok(cfg)
    }

    /// The run folder.
    pub fn run_dir(&self) -> PathBuf {
        self.run.out_dir.join(&self.run.name)
    }

    /// The checkpoint store folder.
    pub fn store_dir(&self) -> PathBuf {
        self.checkpoint.store.clone().unwrap_or_else(|| self.run_dir().join("checkpoints"))
    }

    /// The simulator configuration text evaluation jobs carry.
    pub fn sim_config_text(&self) -> Result<String> {
        match &self.eval.sim_config {
            Some(p) => std::fs::read_to_string(p).with_context(|| format!("reading sim config {}", p.display())),
            None => {
                // The simulator's defaults with the camera `navifleet-worker synth` records with
                // (160x120), so evaluation frames look like the training data's.
                let mut sim = navifleet_sim::SimConfig::default();
                sim.camera.width = 160;
                sim.camera.height = 120;
                toml::to_string(&sim).context("serialising the default sim config")
            }
        }
    }

    /// Names the first bad setting.
    pub fn validate(&self) -> Result<()> {
        let policy = self.model.policy_config()?;
        if self.run.name.is_empty() || self.run.name.contains(['/', '\\']) || self.run.name.starts_with('.') {
            bail!("run.name {:?} must be a plain folder name", self.run.name);
        }
        self.run.device.parse::<navifleet_policy::device::DeviceSpec>()?;
        let d = &self.diagnostics;
        if !d.data.is_empty() {
            if d.k.is_empty() || d.k.iter().any(|k| *k == 0 || *k > 1000) {
                bail!("diagnostics.k must list step counts within 1..=1000");
            }
            if d.num_samples == 0 || d.num_samples > 256 || d.max_samples == 0 || d.max_samples > 100_000 {
                bail!("diagnostics.num_samples must be within 1..=256 and max_samples within 1..=100000");
            }
        }
        if !(self.optim.lr > 0.0 && self.optim.lr < 1.0) {
            bail!("optim.lr is {}, must be in (0, 1)", self.optim.lr);
        }
        if let Some(c) = self.optim.grad_clip_norm
            && !(c > 0.0 && c.is_finite())
        {
            bail!("optim.grad_clip_norm is {c}, must be positive");
        }
        if !(0.0..=1.0).contains(&self.train.goal_mask_prob) {
            bail!("train.goal_mask_prob is {}, must be in [0, 1]", self.train.goal_mask_prob);
        }
        if let Some(n) = self.train.shards
            && !(1..=navifleet_policy::train_step::MAX_SHARDS).contains(&n)
        {
            bail!("train.shards is {n}, must be within 1..={}", navifleet_policy::train_step::MAX_SHARDS);
        }
        if self.train.epochs == 0 && self.train.max_steps.is_none() {
            bail!("train.epochs is 0 and no train.max_steps: nothing to train");
        }
        if self.train.log_every_steps == 0 || self.train.state_every_steps == 0 {
            bail!("train.log_every_steps and train.state_every_steps must be at least 1");
        }
        if !(0.0..1.0).contains(&self.ema.max_decay) || self.ema.power <= 0.0 {
            bail!("ema.max_decay must be in [0, 1) and ema.power positive");
        }
        if self.schedule.warmup_epochs < 0.0 || self.schedule.reference_t_max <= 0.0 {
            bail!("schedule.warmup_epochs must be >= 0 and schedule.reference_t_max > 0");
        }
        if self.data.source == DataSource::Local && self.data.local.is_empty() {
            bail!("data.source is local but data.local lists no folder");
        }
        self.data.sample.validate()?;
        if self.data.sample.context_size != policy.context_size
            || self.data.sample.len_traj_pred != policy.len_traj_pred
            || [self.data.sample.image_size.width as usize, self.data.sample.image_size.height as usize]
                != policy.image_size
        {
            bail!(
                "data.sample (context {}, {} waypoints, {}x{}) does not match the model (context {}, {} waypoints, {:?})",
                self.data.sample.context_size,
                self.data.sample.len_traj_pred,
                self.data.sample.image_size.height,
                self.data.sample.image_size.width,
                policy.context_size,
                policy.len_traj_pred,
                policy.image_size
            );
        }
        self.loader.validate()?;
        if self.checkpoint.chunk_size == 0 || self.checkpoint.chunk_size > navifleet_protocol::MAX_CHUNK_SIZE {
            bail!("checkpoint.chunk_size must be 1..={}", navifleet_protocol::MAX_CHUNK_SIZE);
        }
        if self.checkpoint.keep_last == 0 {
            bail!("checkpoint.keep_last must be at least 1");
        }
        let e = &self.eval;
        if e.scenes.is_empty() || e.world_seeds.is_empty() || e.tasks.is_empty() || e.episodes == 0 {
            bail!("eval needs at least one scene, world seed, task and episode");
        }
        if e.k.is_empty() && !e.source {
            bail!("eval.k is empty and eval.source is off: nothing to evaluate");
        }
        if e.jpeg_quality > 100 {
            bail!("eval.jpeg_quality is {}, must be 0 (lossless) or 1..=100", e.jpeg_quality);
        }
        if e.num_samples == 0 || e.max_steps == 0 {
            bail!("eval.num_samples and eval.max_steps must be at least 1");
        }
        self.rollout.validate()?;
        let f = &self.fleet;
        let mix = crate::loader::DataMix::parse(&f.mix).map_err(|e| anyhow::anyhow!("fleet.mix: {e}"))?;
        if let Some(other) = mix.names().iter().find(|n| !["fleet", "base"].contains(&n.as_str())) {
            bail!("fleet.mix names group `{other}`; the groups are `fleet` and `base`");
        }
        if f.select.is_empty() {
            bail!("fleet.select is empty: no fleet episode would ever be trained on");
        }
        if f.max_episode_mb == 0 || f.max_episode_mb > 64 * 1024 {
            bail!("fleet.max_episode_mb is {}, must be 1..=65536", f.max_episode_mb);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_round_trip_through_toml() {
        let cfg = TrainerConfig::default();
        cfg.validate().unwrap();
        let text = toml::to_string(&cfg).unwrap();
        let back: TrainerConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, cfg);
    }

    /// `trainer/config/trainer.toml` is the documented default configuration: it must parse and
    /// equal the built-in defaults, so the two never drift apart.
    #[test]
    fn the_shipped_trainer_toml_is_the_defaults() {
        let text = include_str!("../config/trainer.toml");
        let cfg: TrainerConfig = toml::from_str(text).unwrap();
        assert_eq!(cfg, TrainerConfig::default());
    }

    #[test]
    fn model_overrides_reach_the_policy_config_and_bad_ones_are_refused() {
        let text = r#"
[model]
preset = "small"
sampler = "heun"
sampler_sigma_min = 0.05
alpha = 0.2
distance_mask = "reference"
sigma_sampler = { kind = "integers", num_timesteps = 10 }
"#;
        let cfg: TrainerConfig = toml::from_str(text).unwrap();
        let p = cfg.model.policy_config().unwrap();
        assert_eq!(p.bridge.sampler, SamplerKind::Heun);
        assert_eq!(p.bridge.sampler_sigma_min, Some(0.05));
        assert_eq!(p.bridge.sigma_sampler, SigmaSampler::Integers { num_timesteps: 10 });
        assert_eq!(p.loss.alpha, 0.2);
        assert_eq!(p.loss.distance_mask, DistanceMask::Reference);
        // Unset overrides leave the preset's values.
        let p = ModelConfig::default().policy_config().unwrap();
        assert_eq!(p, PolicyConfig::small());
        let bad: TrainerConfig = toml::from_str(
            "[model]
sampler_sigma_min = 20.0
",
        )
        .unwrap();
        assert!(format!("{:#}", bad.validate().unwrap_err()).contains("sampler_sigma_min"));
        let e = toml::from_str::<TrainerConfig>(
            "[model]
sampler = \"rk4\"
",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("rk4") || e.contains("unknown variant"), "{e}");
        let bad: TrainerConfig = toml::from_str(
            "[diagnostics]
data = [\"held\"]
k = [0]
",
        )
        .unwrap();
        assert!(format!("{:#}", bad.validate().unwrap_err()).contains("diagnostics.k"));
    }

    #[test]
    fn typos_and_bad_values_are_named() {
        let e = toml::from_str::<TrainerConfig>("[optim]\nlearning_rate = 1e-3\n").unwrap_err().to_string();
        assert!(e.contains("learning_rate"), "{e}");
        let mut cfg = TrainerConfig::default();
        cfg.optim.lr = 0.0;
        assert!(cfg.validate().unwrap_err().to_string().contains("optim.lr"));
        let mut cfg = TrainerConfig::default();
        cfg.data.sample.context_size = 5;
        assert!(cfg.validate().unwrap_err().to_string().contains("does not match the model"));
        let mut cfg = TrainerConfig::default();
        cfg.model.preset = "huge".into();
        assert!(cfg.validate().unwrap_err().to_string().contains("preset"));
    }
}
