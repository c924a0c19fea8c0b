//! [`RunHost`]: what the training loop's [`Hooks`] do in a real run — append metrics (JSONL +
//! CSV) and redraw the loss charts, keep the progress bar, persist resumable snapshots, publish
//! signed checkpoints, and run evaluations on the workers every N epochs without stopping
//! training (the evaluation runs on the Tokio runtime; its report is written when it is done).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use navifleet_protocol::{CheckpointId, Keys};
use navifleet_trainer::config::TrainerConfig;
use navifleet_trainer::eval::{EvalOutcome, EvalRequest, SchedulerConfig, plan, run_evaluations};
use navifleet_trainer::publish::{Publisher, wire_prior};
use navifleet_trainer::report::diagnostics::HeldOutDiagnostics;
use navifleet_trainer::report::{MetricsLog, MetricsRecord, write_loss_charts};
use navifleet_trainer::train::state::{Snapshot, Stage, StateDir, TrainProgress};
use navifleet_trainer::train::{Hooks, PublishRequest, StepMetrics};
use tokio::task::JoinHandle;

use crate::evaluate;

/// A running evaluation: its requests and the task gathering its results.
struct PendingEval {
    requests: Vec<EvalRequest>,
    task: JoinHandle<Result<EvalOutcome>>,
}

/// The hooks of a `train` run.
pub struct RunHost {
    cfg: TrainerConfig,
    run_dir: PathBuf,
    state: StateDir,
    metrics: MetricsLog,
    publisher: Publisher,
    runtime: tokio::runtime::Handle,
    session: Option<(zenoh::Session, Keys)>,
    bar: ProgressBar,
    stop: Arc<AtomicBool>,
    started: Instant,
    wall_offset: f64,
    window: Option<(Instant, u64)>,
    pending: Option<PendingEval>,
    evals_started: u64,
    sim_config: String,
    /// Markdown tables of the evaluations finished in this process, for the final report.
    pub eval_tables: Vec<String>,
    /// Held-out diagnostics (`[diagnostics]`), when the run has held-out data.
    diagnostics: Option<(HeldOutDiagnostics, burn::tensor::Device)>,
}

impl RunHost {
    /// A host for the run in `run_dir`; `resume_step` is the global step the run resumes at.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        cfg: TrainerConfig,
        run_dir: PathBuf,
        state: StateDir,
        publisher: Publisher,
        runtime: tokio::runtime::Handle,
        session: Option<(zenoh::Session, Keys)>,
        stop: Arc<AtomicBool>,
        resume_step: Option<u64>,
        total_steps: Option<u64>,
    ) -> Result<Self> {
        let metrics = MetricsLog::open(&run_dir, resume_step)?;
        let wall_offset = metrics.records()?.last().map(|r| r.wall_time_s).unwrap_or(0.0);
        let bar = ProgressBar::with_draw_target(total_steps, ProgressDrawTarget::stderr());
        if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
            bar.set_draw_target(ProgressDrawTarget::hidden());
        }
        bar.set_style(
            ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} steps {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_position(resume_step.unwrap_or(0));
        let sim_config = cfg.sim_config_text()?;
        Ok(Self {
            cfg,
            run_dir,
            state,
            metrics,
            publisher,
            runtime,
            session,
            bar,
            stop,
            started: Instant::now(),
            wall_offset,
            window: None,
            pending: None,
            evals_started: 0,
            sim_config,
            eval_tables: Vec::new(),
            diagnostics: None,
        })
    }

    /// Measures the weights on held-out data as `[diagnostics]` asks, on `device`.
    pub fn with_diagnostics(mut self, diagnostics: Option<HeldOutDiagnostics>, device: burn::tensor::Device) -> Self {
        self.diagnostics = diagnostics.map(|d| (d, device));
        self
    }

    /// Starts evaluating `checkpoint` on the workers (no-op without a network session).
    pub fn start_eval(&mut self, checkpoint: CheckpointId) -> Result<()> {
        let Some((session, keys)) = self.session.clone() else {
            tracing::warn!("evaluation needs workers: this run has no network session");
            return Ok(());
        };
        if self.pending.is_some() {
            tracing::warn!(%checkpoint, "an evaluation is still running; this checkpoint is not evaluated");
            return Ok(());
        }
        let prior = wire_prior(self.cfg.model.prior);
        let base = (self.evals_started + 1) << 16 | (rand::random::<u64>() >> 24 << 32);
        let requests = plan(&self.cfg.eval, &checkpoint, prior, &self.sim_config, base);
        self.evals_started += 1;
        let sched = SchedulerConfig {
            episode_deadline: Duration::from_millis(self.cfg.eval.episode_deadline_ms),
            timeout: Duration::from_secs(self.cfg.eval.timeout_s),
            ..SchedulerConfig::default()
        };
        let reqs = requests.clone();
        let total: usize = requests.iter().map(|r| r.episodes.len()).sum();
        tracing::info!(%checkpoint, evaluations = requests.len(), episodes = total, "evaluation started");
        let task = self.runtime.spawn(async move {
            run_evaluations(&session, &keys, &reqs, &sched, |done, total| {
                tracing::debug!(done, total, "evaluation progress");
            })
            .await
        });
        self.pending = Some(PendingEval { requests, task });
        Ok(())
    }

    /// Writes the report of a finished evaluation; with `wait`, blocks until it finishes.
    pub fn poll_eval(&mut self, wait: bool) -> Result<()> {
        let Some(p) = self.pending.take() else { return Ok(()) };
        if !wait && !p.task.is_finished() {
            self.pending = Some(p);
            return Ok(());
        }
        let outcome = self.runtime.block_on(p.task).context("the evaluation task panicked")??;
        let Some(first) = p.requests.first() else { return Ok(()) };
        let dir = evaluate::report_dir(&self.run_dir, &first.checkpoint);
        let ddpm = self.cfg.model.method == navifleet_policy::Method::Ddpm;
        let trajectories = self.cfg.eval.trajectories;
        let table = evaluate::write_report(&outcome, &p.requests, ddpm, &dir, trajectories, Some(&mut self.publisher))?;
        self.bar.println(format!("evaluation of {} ({}):\n{table}", first.checkpoint, dir.display()));
        self.eval_tables.push(table);
        Ok(())
    }

    /// Finishes the run: waits for a running evaluation, redraws the charts, flushes the log.
    pub fn finish(&mut self) -> Result<()> {
        self.poll_eval(true)?;
        write_loss_charts(&self.metrics.records()?, &self.run_dir)?;
        self.metrics.flush_durable()?;
        self.bar.finish_and_clear();
        Ok(())
    }
}

impl Hooks for RunHost {
    fn on_step(&mut self, m: &StepMetrics) -> Result<()> {
        let now = Instant::now();
        let samples_per_s = match self.window {
            Some((t, samples)) if m.samples > samples => {
                (m.samples - samples) as f64 / now.duration_since(t).as_secs_f64().max(1e-9)
            }
            _ => m.batch as f64 / m.step_s.max(1e-9),
        };
        self.window = Some((now, m.samples));
        let (policy, cvae) = (m.stage == Stage::Policy, m.stage == Stage::Cvae);
        let record = MetricsRecord {
            step: m.global_step,
            epoch: m.epoch,
            stage: m.stage,
            lr: m.lr,
            loss_total: f64::from(m.loss),
            loss_distance: policy.then_some(f64::from(m.distance)),
            loss_action: Some(f64::from(m.action)),
            loss_states: (policy && m.states != 0.0).then_some(f64::from(m.states)),
            loss_kl: cvae.then_some(f64::from(m.states)),
            samples_per_s,
            data_wait_fraction: m.data_wait,
            wall_time_s: self.wall_offset + self.started.elapsed().as_secs_f64(),
        };
        self.metrics.append(&record)?;
        self.bar.set_position(m.global_step);
        self.bar.set_message(format!(
            "{} epoch {} loss {:.4} {:.1} samples/s data-wait {:.1}%",
            m.stage.name(),
            m.epoch,
            m.loss,
            samples_per_s,
            100.0 * m.data_wait
        ));
        tracing::debug!(step = m.global_step, loss = m.loss, lr = m.lr, "step");
        self.poll_eval(false)
    }

    fn save_state(&mut self, snapshot: &Snapshot) -> Result<()> {
        self.metrics.flush_durable()?;
        let dir = self.state.save(snapshot)?;
        tracing::debug!(dir = %dir.display(), "training state saved");
        Ok(())
    }

    fn publish(&mut self, req: PublishRequest<'_>) -> Result<String> {
        let manifest = self.publisher.publish(req)?;
        Ok(manifest.content.id.to_string())
    }

    fn on_epoch_end(&mut self, stage: Stage, epoch: u64, progress: &TrainProgress) -> Result<()> {
        write_loss_charts(&self.metrics.records()?, &self.run_dir)?;
        tracing::info!(stage = stage.name(), epoch, step = progress.global_step, "epoch done");
        let every = self.cfg.eval.every_epochs;
        if stage == Stage::Policy
            && every > 0
            && (epoch + 1).is_multiple_of(every)
            && let Some(id) = &progress.last_checkpoint
        {
            self.start_eval(CheckpointId::new(id.as_str())?)?;
        }
        Ok(())
    }

    fn should_stop(&mut self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    fn wants_diagnostics(&self, global_step: u64, last: bool) -> bool {
        self.diagnostics.as_ref().is_some_and(|(d, _)| d.wants(global_step, last))
    }

    fn diagnose(&mut self, global_step: u64, policy: &navifleet_policy::Policy) -> Result<()> {
        let Some((d, device)) = self.diagnostics.as_mut() else { return Ok(()) };
        let r = d.measure(global_step, policy, device)?;
        self.bar.println(format!(
            "step {global_step}: held-out distance MSE {:.2} (predict-the-mean {:.2}); action MSE {}",
            r.distance_mse,
            r.distance_baseline_mse,
            r.actions.iter().map(|a| format!("k={} {:.3}", a.0, a.1)).collect::<Vec<_>>().join(", ")
        ));
        Ok(())
    }
}
