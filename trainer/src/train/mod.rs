//! The training loop: NaviBridger (any prior) or the DDPM baseline, with the CVAE pre-training
//! stage first when the prior is `cvae`.
//!
//! The loop is a pure function of (config, data order, step counter): every random draw of step
//! `s` (goal masks, σ, noise, priors, dropout) comes from an RNG seeded by `(seed, stage, s)`, and
//! the learning rate is `schedule.lr(s)`. A snapshot ([`state`]) therefore only needs weights,
//! optimiser moments, the EMA, the step and the loader cursor to make a resumed run take exactly
//! the steps an uninterrupted one would have taken. Networking, files for people and progress
//! bars live behind [`Hooks`], so the loop is tested in-process.
//!
//! | module | what |
//! |---|---|
//! | [`schedule`] | [`schedule::LrSchedule`]: warm-up + cosine, the reference's double-stepped variant |
//! | [`ema`] | [`ema::Ema`]: the power-0.75 EMA of the weights |
//! | [`state`] | resumable snapshots, atomic on disk |
//! | [`source`] | [`BatchSource`]: the loaders as seen by the loop |

pub mod ema;
pub mod schedule;
pub mod source;
pub mod state;

use std::time::Instant;

use anyhow::{Context, Result, bail};
use burn::grad_clipping::GradientClippingConfig;
use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device};
use navifleet_policy::checkpoint::{FORMAT_VERSION, PolicySidecar, encode_policy_blob};
use navifleet_policy::device::DeviceSpec;
use navifleet_policy::losses::cvae_loss;
use navifleet_policy::prior::cvae::{Cvae, KlSchedule};
use navifleet_policy::train_step::{data_parallel_gradients, mix64};
use navifleet_policy::{NaviBridge, Policy, PolicyConfig, PriorKind};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::config::{OptimConfig, TrainerConfig};
use crate::loader::LoaderState;
pub use source::BatchSource;
use state::{STATE_FORMAT, Snapshot, Stage, TrainProgress};

/// What one logged step reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepMetrics {
    /// Stage.
    pub stage: Stage,
    /// Optimiser steps taken in the stage, this one included.
    pub step: u64,
    /// Optimiser steps taken in the run, all stages, this one included.
    pub global_step: u64,
    /// Stage epoch.
    pub epoch: u64,
    /// Learning rate used.
    pub lr: f64,
    /// Optimised loss.
    pub loss: f32,
    /// Distance loss (policy stage).
    pub distance: f32,
    /// Bridge / DDPM action loss (policy stage), or the CVAE's reconstruction term.
    pub action: f32,
    /// States-head loss (rule prior), or the CVAE's β·KL term.
    pub states: f32,
    /// Samples in the batch.
    pub batch: usize,
    /// Samples trained on in the stage so far.
    pub samples: u64,
    /// Wall time of the step (forward, backward, optimiser, EMA), seconds.
    pub step_s: f64,
    /// Loader's data-wait fraction so far.
    pub data_wait: f64,
}

/// A checkpoint the loop wants published.
pub struct PublishRequest<'a> {
    /// The policy blob (EMA weights when the EMA is on).
    pub blob: Vec<u8>,
    /// Progress at the time (step, epoch, loader cursor, parent).
    pub progress: &'a TrainProgress,
    /// The model configuration.
    pub config: &'a PolicyConfig,
    /// Why now (`epoch`, `steps`, `final`).
    pub reason: &'static str,
}

/// What the loop asks of its host.
pub trait Hooks {
    /// A logged step (every `train.log_every_steps` and at epoch ends).
    fn on_step(&mut self, metrics: &StepMetrics) -> Result<()>;
    /// A resumable snapshot is ready: persist it.
    fn save_state(&mut self, snapshot: &Snapshot) -> Result<()>;
    /// Publish a checkpoint; returns its id (hex), which becomes the next one's parent.
    fn publish(&mut self, request: PublishRequest<'_>) -> Result<String>;
    /// An epoch of `stage` ended (after its state was saved).
    fn on_epoch_end(&mut self, stage: Stage, epoch: u64, progress: &TrainProgress) -> Result<()>;
    /// Checked between steps: true asks the loop to save its state and return.
    fn should_stop(&mut self) -> bool {
        false
    }
    /// Whether the host wants to measure the weights after this policy step ([`Hooks::diagnose`]).
    fn wants_diagnostics(&self, _global_step: u64, _last: bool) -> bool {
        false
    }
    /// Held-out diagnostics of the weights as they would be published now.
    fn diagnose(&mut self, _global_step: u64, _policy: &Policy) -> Result<()> {
        Ok(())
    }
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunEnd {
    /// Every stage finished.
    Finished,
    /// [`Hooks::should_stop`] asked to stop; the state was saved.
    Stopped,
}

/// A training run in memory.
pub struct Trainer {
    cfg: TrainerConfig,
    policy: PolicyConfig,
    device: Device,
    plain: Device,
    model: NaviBridge,
    optim: ModuleOptimizer,
    ema: ema::Ema<NaviBridge>,
    cvae: Option<Cvae>,
    cvae_optim: Option<ModuleOptimizer>,
    progress: TrainProgress,
}

fn adamw(o: &OptimConfig) -> ModuleOptimizer {
    AdamWConfig::new()
        .with_beta_1(o.beta1)
        .with_beta_2(o.beta2)
        .with_epsilon(o.eps)
        .with_weight_decay(o.weight_decay)
        .with_grad_clipping(o.grad_clip_norm.map(GradientClippingConfig::Norm))
        .init()
}

/// The seed of every random draw of step `step` of `stage`: SplitMix64 over the run seed, so
/// neighbouring steps get unrelated streams.
pub fn step_seed(seed: u64, stage: Stage, step: u64) -> u64 {
    mix64(seed ^ ((stage as u64 + 1) << 56) ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// sha256 of the model configuration, so a resume onto another model is refused.
pub fn model_digest(policy: &PolicyConfig) -> String {
    hex::encode(Sha256::digest(serde_json::to_vec(policy).unwrap_or_default()))
}

fn record_bytes<M: Module>(m: &M) -> Result<Vec<u8>> {
    Ok(m.clone().into_record().into_bytes().map_err(|e| anyhow::anyhow!("serialising weights: {e:?}"))?.to_vec())
}

fn load_module<M: Module>(m: M, snap: &Snapshot, file: &str) -> Result<M> {
    let bytes = snap.file(file).with_context(|| format!("the training state has no {file}"))?;
    let rec = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes.to_vec()))
        .map_err(|e| anyhow::anyhow!("reading {file}: {e:?}"))?;
    m.try_load_record(rec).map_err(|e| anyhow::anyhow!("loading {file}: {e:?}"))
}

fn load_optim(o: ModuleOptimizer, snap: &Snapshot, file: &str) -> Result<ModuleOptimizer> {
    let bytes = snap.file(file).with_context(|| format!("the training state has no {file}"))?;
    o.from_bytes(Bytes::from_bytes_vec(bytes.to_vec())).map_err(|e| anyhow::anyhow!("reading {file}: {e:?}"))
}

impl Trainer {
    /// A fresh run: weights initialised from `train.seed` on `device` (an autodiff device).
    pub fn new(cfg: TrainerConfig, device: Device) -> Result<Self> {
        cfg.validate()?;
        let policy = cfg.model.policy_config()?;
        let plain = device.clone().inner();
        device.seed(step_seed(cfg.train.seed, Stage::Policy, u64::MAX));
        let model = policy.init_model(&device)?;
        let cvae_stage = policy.prior.kind == PriorKind::Cvae;
        let cvae = if cvae_stage { Some(policy.init_cvae(&device)?) } else { None };
        let stage = if cvae_stage { Stage::Cvae } else { Stage::Policy };
        let progress = TrainProgress {
            format: STATE_FORMAT,
            stage,
            step: 0,
            global_step: 0,
            loader: LoaderState::fresh(cfg.loader.seed, 0),
            steps_per_epoch: 0,
            ema_updates: 0,
            kl: cvae_stage.then(|| KlSchedule::new(&policy.prior.cvae)),
            samples: 0,
            last_checkpoint: None,
            last_published_step: 0,
            model_digest: model_digest(&policy),
        };
        let ema = ema::Ema::new(model.valid(), 0);
        let optim = adamw(&cfg.optim);
        let cvae_optim = cvae_stage.then(|| adamw(&OptimConfig { lr: cfg.cvae.lr, ..cfg.optim.clone() }));
        Ok(Self { cfg, policy, device, plain, model, optim, ema, cvae, cvae_optim, progress })
    }

    /// Continues the run `snap` was taken of. Refuses a snapshot of another model.
    pub fn resume(cfg: TrainerConfig, device: Device, snap: &Snapshot) -> Result<Self> {
        let mut t = Self::new(cfg, device)?;
        if snap.progress.model_digest != t.progress.model_digest {
            bail!("the saved state was trained with another model configuration; start a new run (another run.name)");
        }
        t.model = load_module(t.model, snap, "model.bpk")?;
        t.optim = load_optim(t.optim, snap, "optim.bpk")?;
        t.ema = ema::Ema::new(load_module(t.ema.model, snap, "ema.bpk")?, snap.progress.ema_updates);
        if let Some(c) = t.cvae.take() {
            t.cvae = Some(load_module(c, snap, "cvae.bpk")?);
        }
        if snap.progress.stage == Stage::Cvae {
            if let Some(o) = t.cvae_optim.take() {
                t.cvae_optim = Some(load_optim(o, snap, "cvae_optim.bpk")?);
            }
        } else {
            t.cvae_optim = None;
        }
        t.progress = snap.progress.clone();
        Ok(t)
    }

    /// Starts this fresh run from a published policy blob (fine-tuning): the network (and the
    /// EMA) take the blob's weights, a CVAE prior is loaded and stays frozen, the CVAE
    /// pre-training stage is skipped, and `parent` becomes the parent of the first checkpoint
    /// this run publishes. The run's model configuration must be the blob's (the `finetune`
    /// command writes the blob's configuration as the run's model file).
    pub fn init_from_blob(&mut self, blob: &[u8], parent: &str) -> Result<()> {
        if self.progress.global_step != 0 {
            bail!("a fine-tune starts from a checkpoint only before its first step");
        }
        let sections = navifleet_policy::checkpoint::blob_sections(blob)?;
        let find = |name: &str| sections.iter().find(|(n, _)| n == name).map(|(_, b)| *b);
        let sidecar_bytes =
            find(navifleet_policy::checkpoint::SIDECAR_FILE).context("the checkpoint has no sidecar")?;
        let sidecar = PolicySidecar::from_json(sidecar_bytes, std::path::Path::new("policy.json"))?;
        if model_digest(&sidecar.config) != self.progress.model_digest {
            bail!("the checkpoint's model configuration differs from the run's; fine-tune with the checkpoint's own");
        }
        let weights = find(navifleet_policy::checkpoint::MODEL_FILE).context("the checkpoint has no weights")?;
        self.model = navifleet_policy::checkpoint::module_from_bytes(self.model.clone(), weights.to_vec())?;
        self.ema = ema::Ema::new(self.model.valid(), 0);
        self.cvae = match (self.cvae.take(), find(navifleet_policy::checkpoint::CVAE_FILE)) {
            (Some(c), Some(bytes)) => {
                Some(navifleet_policy::checkpoint::module_from_bytes(c, bytes.to_vec())?.no_grad())
            }
            (Some(_), None) => bail!("the run uses the CVAE prior but the checkpoint carries no CVAE"),
            (None, _) => None,
        };
        self.cvae_optim = None;
        self.progress.stage = Stage::Policy;
        self.progress.kl = None;
        self.progress.last_checkpoint = Some(parent.to_owned());
        Ok(())
    }

    /// Where the run stands.
    pub fn progress(&self) -> &TrainProgress {
        &self.progress
    }

    /// The model configuration.
    pub fn policy_config(&self) -> &PolicyConfig {
        &self.policy
    }

    /// Everything needed to resume, as bytes.
    pub fn snapshot(&self) -> Result<Snapshot> {
        let mut files = vec![
            ("model.bpk".to_owned(), record_bytes(&self.model)?),
            ("optim.bpk".to_owned(), self.optim.into_bytes().map_err(|e| anyhow::anyhow!("{e:?}"))?.to_vec()),
            ("ema.bpk".to_owned(), record_bytes(&self.ema.model)?),
        ];
        if let Some(c) = &self.cvae {
            files.push(("cvae.bpk".to_owned(), record_bytes(c)?));
        }
        if let Some(o) = &self.cvae_optim {
            files.push(("cvae_optim.bpk".to_owned(), o.into_bytes().map_err(|e| anyhow::anyhow!("{e:?}"))?.to_vec()));
        }
        Ok(Snapshot { progress: self.progress.clone(), files })
    }

    /// The current weights (the EMA when enabled) as an inference policy, as they would be published.
    pub fn current_policy(&self) -> Result<Policy> {
        let model = if self.cfg.ema.enabled { self.ema.model.clone() } else { self.model.valid() };
        Ok(Policy::new(self.policy.clone(), model, self.cvae.as_ref().map(|c| c.valid()))?)
    }

    /// The policy blob of the current weights (the EMA when enabled), as published.
    pub fn policy_blob(&self) -> Result<Vec<u8>> {
        let sidecar = PolicySidecar {
            format_version: FORMAT_VERSION,
            config: self.policy.clone(),
            prior: self.policy.prior.kind,
            has_cvae: self.cvae.is_some(),
            origin: None,
        };
        let model = if self.cfg.ema.enabled { self.ema.model.clone() } else { self.model.valid() };
        let cvae = self.cvae.as_ref().map(|c| c.valid());
        Ok(encode_policy_blob(&sidecar, &model, cvae.as_ref())?)
    }

    fn stage_epochs(&self) -> (u64, Option<u64>) {
        match self.progress.stage {
            Stage::Cvae => (self.cfg.cvae.epochs, self.cfg.cvae.max_steps),
            Stage::Policy => (self.cfg.train.epochs, self.cfg.train.max_steps),
        }
    }

    fn schedule(&self) -> schedule::LrSchedule {
        let (epochs, max_steps) = self.stage_epochs();
        let spe = self.progress.steps_per_epoch.max(1);
        let total = max_steps.unwrap_or(u64::MAX).min(epochs.saturating_mul(spe)).max(1);
        match self.progress.stage {
            Stage::Cvae => schedule::LrSchedule::new(self.cfg.cvae.schedule.clone(), self.cfg.cvae.lr, spe, total),
            Stage::Policy => schedule::LrSchedule::new(self.cfg.schedule.clone(), self.cfg.optim.lr, spe, total),
        }
    }

    /// Runs every remaining stage to its end (or until [`Hooks::should_stop`]).
    pub fn run(&mut self, source: &mut dyn BatchSource, hooks: &mut dyn Hooks) -> Result<RunEnd> {
        loop {
            if self.run_stage(source, hooks)? == RunEnd::Stopped {
                return Ok(RunEnd::Stopped);
            }
            match self.progress.stage {
                Stage::Cvae => {
                    tracing::info!(
                        steps = self.progress.step,
                        "CVAE pre-training done; training the policy with the CVAE frozen"
                    );
                    self.cvae = self.cvae.take().map(|c| c.no_grad());
                    self.cvae_optim = None;
                    self.progress.stage = Stage::Policy;
                    self.progress.step = 0;
                    self.progress.samples = 0;
                    self.progress.steps_per_epoch = 0;
                    self.progress.kl = None;
                    self.progress.loader = LoaderState::fresh(self.cfg.loader.seed, 0);
                    hooks.save_state(&self.snapshot()?)?;
                }
                Stage::Policy => {
                    if hooks.wants_diagnostics(self.progress.global_step, true) {
                        hooks.diagnose(self.progress.global_step, &self.current_policy()?)?;
                    }
                    let published = self.progress.last_checkpoint.is_some()
                        && self.progress.last_published_step == self.progress.global_step;
                    if !published {
                        self.publish(hooks, "final")?;
                        hooks.save_state(&self.snapshot()?)?;
                    }
                    return Ok(RunEnd::Finished);
                }
            }
        }
    }

    fn stage_done(&self) -> bool {
        let (epochs, max_steps) = self.stage_epochs();
        max_steps.is_some_and(|m| self.progress.step >= m) || self.progress.loader.continuation().epoch >= epochs
    }

    fn run_stage(&mut self, source: &mut dyn BatchSource, hooks: &mut dyn Hooks) -> Result<RunEnd> {
        while !self.stage_done() {
            let start = self.progress.loader.continuation();
            let info = source.begin(&start)?;
            if self.progress.steps_per_epoch == 0 {
                let b = self.cfg.loader.batch_size as u64;
                let spe = if self.cfg.loader.keep_last { info.samples.div_ceil(b) } else { info.samples / b };
                if spe == 0 {
                    bail!("the epoch has {} samples, fewer than one batch of {b}", info.samples);
                }
                self.progress.steps_per_epoch = spe;
            }
            tracing::info!(
                stage = self.progress.stage.name(),
                epoch = info.epoch,
                samples = info.samples,
                from = info.start,
                "epoch"
            );
            let mut last: Option<StepMetrics> = None;
            while let Some(batch) = source.next_batch()? {
                let metrics = self.step(&batch, source)?;
                self.progress.loader = source.state();
                let s = self.progress.step;
                if s.is_multiple_of(self.cfg.train.log_every_steps) {
                    hooks.on_step(&metrics)?;
                }
                last = Some(metrics);
                let max_reached = self.stage_epochs().1.is_some_and(|m| s >= m);
                if s.is_multiple_of(self.cfg.train.state_every_steps) && !max_reached {
                    hooks.save_state(&self.snapshot()?)?;
                }
                let every = self.cfg.train.publish_every_steps;
                if self.progress.stage == Stage::Policy && every > 0 && s.is_multiple_of(every) {
                    self.publish(hooks, "steps")?;
                }
                if self.progress.stage == Stage::Policy
                    && hooks.wants_diagnostics(self.progress.global_step, max_reached)
                {
                    hooks.diagnose(self.progress.global_step, &self.current_policy()?)?;
                }
                if max_reached {
                    break;
                }
                if hooks.should_stop() {
                    hooks.save_state(&self.snapshot()?)?;
                    return Ok(RunEnd::Stopped);
                }
            }
            if let Some(m) = last.filter(|m| !m.step.is_multiple_of(self.cfg.train.log_every_steps)) {
                hooks.on_step(&m)?;
            }
            let epoch = self.progress.loader.epoch;
            let epoch_done = self.progress.loader.epoch_done();
            if epoch_done && self.progress.stage == Stage::Policy {
                let every = self.cfg.train.publish_every_epochs;
                if every > 0 && (epoch + 1).is_multiple_of(every) && !self.stage_done() {
                    self.publish(hooks, "epoch")?;
                }
            }
            hooks.save_state(&self.snapshot()?)?;
            if epoch_done {
                hooks.on_epoch_end(self.progress.stage, epoch, &self.progress)?;
            }
        }
        Ok(RunEnd::Finished)
    }

    fn publish(&mut self, hooks: &mut dyn Hooks, reason: &'static str) -> Result<()> {
        let blob = self.policy_blob()?;
        let id = hooks.publish(PublishRequest { blob, progress: &self.progress, config: &self.policy, reason })?;
        self.progress.last_checkpoint = Some(id);
        self.progress.last_published_step = self.progress.global_step;
        Ok(())
    }

    /// One optimiser step on `batch`.
    fn step(&mut self, batch: &crate::loader::Batch, source: &dyn BatchSource) -> Result<StepMetrics> {
        let t0 = Instant::now();
        let stage = self.progress.stage;
        let s = self.progress.step;
        let seed = step_seed(self.cfg.train.seed, stage, s);
        // The CVAE stage's draws; the policy stage's come from its shards' own RNGs
        // (`data_parallel_gradients`).
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Dropout outside a policy step's shards draws from the backend's RNG: reseed it per step
        // so it is a function of the step too.
        self.device.seed(seed ^ 0x5DEE_CE66_D1CE_5EED);
        let lr = self.schedule().lr(s);
        let train_batch = batch.to_host_batch()?.to_device(&self.device)?;
        let (loss, distance, action, states) = match stage {
            Stage::Policy => {
                let step = data_parallel_gradients(
                    &self.model,
                    self.cvae.as_ref(),
                    &self.policy,
                    &train_batch,
                    self.cfg.train.goal_mask_prob,
                    seed,
                    self.shards(),
                )?;
                let total = step.total;
                check_finite(total, stage, s)?;
                self.model = self.optim.step(lr, self.model.clone(), step.grads);
                if self.cfg.ema.enabled {
                    self.ema.update(&self.model.valid(), &self.cfg.ema);
                }
                self.progress.ema_updates = self.ema.updates;
                (total, step.distance, step.action, step.states)
            }
            Stage::Cvae => {
                let (Some(cvae), Some(optim), Some(kl)) =
                    (self.cvae.take(), self.cvae_optim.as_mut(), self.progress.kl.as_mut())
                else {
                    bail!("CVAE stage without a CVAE (corrupt training state?)");
                };
                let beta = kl.advance();
                // The condition network (context conditioning) is the current encoder, frozen here.
                let encoder = self.model.clone().no_grad();
                let l = cvae_loss(&cvae, Some(&encoder), &self.policy, &train_batch, beta, &mut rng)?;
                let total: f32 = l.total.clone().detach().into_scalar();
                check_finite(total, stage, s)?;
                let (rec, klv): (f32, f32) =
                    (l.rec.clone().detach().into_scalar(), l.kl.clone().detach().into_scalar());
                let grads = GradientsParams::from_grads(l.total.backward(), &cvae);
                self.cvae = Some(optim.step(lr, cvae, grads));
                (total, 0.0, rec, klv)
            }
        };
        self.progress.step += 1;
        self.progress.global_step += 1;
        self.progress.samples += batch.len() as u64;
        let stats = source.stats();
        let elapsed = stats.elapsed.as_secs_f64();
        Ok(StepMetrics {
            stage,
            step: self.progress.step,
            global_step: self.progress.global_step,
            epoch: self.progress.loader.epoch,
            lr,
            loss,
            distance,
            action,
            states,
            batch: batch.len(),
            samples: self.progress.samples,
            step_s: t0.elapsed().as_secs_f64(),
            data_wait: if elapsed > 0.0 { stats.data_wait.as_secs_f64() / elapsed } else { 0.0 },
        })
    }

    /// Data-parallel shards per policy step: `train.shards`, else the device's default.
    fn shards(&self) -> usize {
        self.cfg
            .train
            .shards
            .unwrap_or_else(|| self.cfg.run.device.parse::<DeviceSpec>().map_or(1, DeviceSpec::default_train_shards))
    }

    /// The plain (inference) device of this run.
    pub fn plain_device(&self) -> &Device {
        &self.plain
    }
}

fn check_finite(loss: f32, stage: Stage, step: u64) -> Result<()> {
    if loss.is_finite() {
        Ok(())
    } else {
        bail!(
            "the {} loss is {loss} at step {step}: training diverged (lower optim.lr or set optim.grad_clip_norm); the last saved state is intact",
            stage.name()
        )
    }
}
