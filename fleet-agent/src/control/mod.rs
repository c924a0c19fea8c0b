//! The control loop: its own OS thread, never blocked by networking. It runs episodes on the
//! [`Environment`] with the active slot's [`Pilot`], records them, and reports to the slot state
//! machine (shared with the network side under a mutex that nobody holds across I/O).
//!
//! Per episode: wait for an active checkpoint → `env.begin()` → transform the map images like
//! training frames → a navigator → start recording → ticks → `env.end()` → finish the
//! recording → judge the episode's health → [`Event::EpisodeEnded`] (where `BetweenEpisodes`
//! swaps happen).
//!
//! Per tick: a generation change of the slots (a `NextTick` swap, or a revert after a
//! rejection) hands the running episode to the new active pilot, keeping the navigator's context
//! and localisation where the pilot can; then observe → [`tick::run_tick`] (frame transform,
//! inference, budget, limits) → `env.apply` → record → pace. A failed or non-finite inference
//! stops the robot and rejects the checkpoint at once ([`Event::Unhealthy`]); an overrun stops
//! the robot for that tick and is counted ([`Event::Overrun`]); more than
//! `max_overrun_fraction` of an episode's inferences overrunning rejects the checkpoint when the
//! episode ends.
//!
//! Stopping (the `stop` flag: SIGINT/SIGTERM) ends the running episode as interrupted
//! (`success = false`) so its recording is finished and uploaded, then returns.

pub mod tick;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use navifleet_dataset::{ControlSource, ImageSize, Outcome};
use navifleet_protocol::CheckpointId;
use rand::SeedableRng;
use rand::rngs::StdRng;

use crate::config::AgentConfig;
use crate::environment::{EndReason, Environment, EpisodeOutcome, EpisodeStart};
use crate::error::{AgentError, Result};
use crate::latency::LatencyWindow;
use crate::pilot::{Navigate, Pilot};
use crate::recorder::{EpisodeContext, EpisodeRecorder, NotRecorded, Recorder, TickRecord, unix_ms};
use crate::slots::{Action, Event, Slots};
use navifleet_dataset::camera::FrameTransform;
use tick::{TickLimits, run_tick};

/// What a model slot holds.
pub type SharedPilot = Arc<dyn Pilot>;

/// How the loop runs.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlSettings {
    /// One control period.
    pub period: Duration,
    /// Budget and limits of every tick.
    pub limits: TickLimits,
    /// An episode with more overrunning inferences than this fraction rejects the checkpoint.
    pub max_overrun_fraction: f64,
    /// Inferences before the fraction is judged.
    pub health_min_ticks: u32,
    /// Ticks per episode before the agent ends it (0: the environment decides).
    pub max_steps: u32,
    /// Sampler seed (episode n uses `seed + n`).
    pub seed: u64,
    /// JPEG round trip of model inputs (None: lossless).
    pub model_jpeg_quality: Option<u8>,
}

impl ControlSettings {
    /// The settings of `cfg`.
    pub fn from_config(cfg: &AgentConfig) -> Self {
        let c = &cfg.control;
        Self {
            period: cfg.control_period(),
            limits: TickLimits { budget: cfg.latency_budget(), max_v: c.max_v, max_w: c.max_w },
            max_overrun_fraction: c.max_overrun_fraction,
            health_min_ticks: c.health_min_ticks,
            max_steps: c.max_steps,
            seed: c.seed,
            model_jpeg_quality: (c.model_jpeg_quality > 0).then_some(c.model_jpeg_quality),
        }
    }
}

/// What the control loop shows the rest of the agent (status, health).
#[derive(Debug, Clone)]
pub struct ControlMetrics {
    /// Recent inference latencies of the active checkpoint.
    pub latency: LatencyWindow,
    /// The slots generation `latency` belongs to.
    pub latency_generation: u64,
    /// Ticks run.
    pub ticks: u64,
    /// Inferences run.
    pub inferences: u64,
    /// Inferences over budget (all checkpoints).
    pub overruns: u64,
    /// Episodes run.
    pub episodes: u64,
    /// Episodes recorded into the spool.
    pub recorded: u64,
    /// Episodes (or their tails) not recorded because the spool was full.
    pub skipped_full: u64,
    /// Recording failures other than a full spool.
    pub recording_errors: u64,
    /// The spool refused the last episode for lack of room (status: degraded).
    pub spool_full: bool,
    /// An episode is running.
    pub in_episode: bool,
    /// The control loop stopped on this error (status: failed).
    pub failed: Option<String>,
}

impl ControlMetrics {
    /// Empty metrics with a latency window of `window` inferences.
    pub fn new(window: usize) -> Self {
        Self {
            latency: LatencyWindow::new(window),
            latency_generation: 0,
            ticks: 0,
            inferences: 0,
            overruns: 0,
            episodes: 0,
            recorded: 0,
            skipped_full: 0,
            recording_errors: 0,
            spool_full: false,
            in_episode: false,
            failed: None,
        }
    }
}

/// State shared by the control thread and the network side.
pub struct Shared {
    slots: Mutex<Slots<SharedPilot>>,
    metrics: Mutex<ControlMetrics>,
    changed: tokio::sync::Notify,
}

impl std::fmt::Debug for Shared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Shared").finish_non_exhaustive()
    }
}

impl Shared {
    /// Shared state around `slots`, with a latency window of `window` inferences.
    pub fn new(slots: Slots<SharedPilot>, window: usize) -> Self {
        Self {
            slots: Mutex::new(slots),
            metrics: Mutex::new(ControlMetrics::new(window)),
            changed: tokio::sync::Notify::new(),
        }
    }

    /// The slot machine. Hold it only briefly and never across I/O.
    pub fn slots(&self) -> MutexGuard<'_, Slots<SharedPilot>> {
        // Every transition is applied whole before the guard drops, so a poisoned lock (a
        // panic elsewhere) still guards consistent state.
        self.slots.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The control metrics.
    pub fn metrics(&self) -> MutexGuard<'_, ControlMetrics> {
        self.metrics.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Tells the network side something changed (status, persistence).
    pub fn notify(&self) {
        self.changed.notify_one();
    }

    /// Resolves when [`Shared::notify`] was called since the last wait.
    pub async fn changed(&self) {
        self.changed.notified().await;
    }

    /// Applies `event` to the slots, logs what it caused, and notifies.
    pub fn handle(&self, event: Event<SharedPilot>) -> Vec<Action> {
        let actions = self.slots().handle(event, Instant::now());
        log_actions(&actions);
        self.notify();
        actions
    }

    fn active(&self) -> (u64, Option<SharedPilot>) {
        let slots = self.slots();
        (slots.generation(), slots.active().map(|a| a.model.clone()))
    }
}

/// Logs swaps and rejections (fetches are the network side's to log).
pub fn log_actions(actions: &[Action]) {
    for a in actions {
        match a {
            Action::Activated { checkpoint, previous } => {
                tracing::info!(%checkpoint, previous = ?previous.as_ref().map(CheckpointId::as_str), "checkpoint active")
            }
            Action::Rejected { checkpoint, reason } => tracing::warn!(%checkpoint, reason, "checkpoint rejected"),
            Action::Reverted { from, to } => {
                tracing::warn!(%from, to = ?to.as_ref().map(CheckpointId::as_str), "reverted the active checkpoint")
            }
            Action::Fetch { .. } | Action::CancelFetch => {}
        }
    }
}

/// What a control run did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ControlReport {
    /// Episodes run.
    pub episodes: u64,
    /// Of which reached the goal.
    pub successes: u64,
    /// Ticks run.
    pub ticks: u64,
    /// Inference overruns.
    pub overruns: u64,
    /// Episodes recorded.
    pub recorded: u64,
}

/// The environment's map, transformed for a model input size.
struct ModelMap {
    size: ImageSize,
    nodes: Vec<Vec<u8>>,
}

fn model_map(start: &EpisodeStart, size: ImageSize, jpeg: Option<u8>) -> Result<ModelMap> {
    let t = FrameTransform { size, jpeg_quality: jpeg };
    let last = start.goal_node.min(start.nodes.len().saturating_sub(1));
    if start.nodes.is_empty() {
        return Err(AgentError::environment(format!("map {} has no nodes", start.map_id)));
    }
    let nodes = start.nodes[..=last]
        .iter()
        .map(|n| t.apply(&n.image, start.width, start.height))
        .collect::<navifleet_dataset::Result<Vec<_>>>()?;
    Ok(ModelMap { size, nodes })
}

/// Runs episodes until `stop` is set or `max_episodes` (0: unlimited) have run. Returns `Err`
/// only when the environment fails (the agent then reports `Failed`).
pub fn run_control(
    env: &mut dyn Environment,
    shared: &Shared,
    recorder: &mut Recorder,
    settings: &ControlSettings,
    stop: &AtomicBool,
    max_episodes: u64,
) -> Result<ControlReport> {
    let mut report = ControlReport::default();
    let info = env.info();
    while !stop.load(Ordering::Relaxed) && (max_episodes == 0 || report.episodes < max_episodes) {
        let (_, Some(pilot)) = shared.active() else {
            std::thread::sleep(settings.period);
            continue;
        };
        let Some(start) = env.begin()? else {
            std::thread::sleep(settings.period);
            continue;
        };
        if stop.load(Ordering::Relaxed) {
            // Asked to stop while the episode was being set up: nothing was driven or recorded.
            env.end(&EndReason::Interrupted)?;
            break;
        }
        let mut episode = Episode::new(shared, recorder, settings, &info, &start, pilot, report.episodes);
        let result = episode.run(env, stop);
        report.ticks += episode.ticks;
        report.overruns += episode.overruns_total;
        report.recorded += u64::from(episode.recorded);
        report.episodes += 1;
        match result {
            Ok(success) => report.successes += u64::from(success),
            Err(error) => return Err(error),
        }
    }
    Ok(report)
}

/// One episode in progress.
struct Episode<'a> {
    shared: &'a Shared,
    recorder: &'a mut Recorder,
    settings: &'a ControlSettings,
    info: &'a crate::environment::EnvInfo,
    start: &'a EpisodeStart,
    pilot: SharedPilot,
    index: u64,
    ticks: u64,
    overruns_total: u64,
    /// Inferences and overruns of the current pilot in this episode.
    inferences: u32,
    overruns: u32,
    /// Takeovers by an operator or expert (runs of consecutive ticks they commanded).
    interventions: u32,
    /// The last tick was commanded by an operator or expert.
    intervening: bool,
    recorded: bool,
}

impl<'a> Episode<'a> {
    fn new(
        shared: &'a Shared,
        recorder: &'a mut Recorder,
        settings: &'a ControlSettings,
        info: &'a crate::environment::EnvInfo,
        start: &'a EpisodeStart,
        pilot: SharedPilot,
        index: u64,
    ) -> Self {
        Self {
            shared,
            recorder,
            settings,
            info,
            start,
            pilot,
            index,
            ticks: 0,
            overruns_total: 0,
            inferences: 0,
            overruns: 0,
            interventions: 0,
            intervening: false,
            recorded: false,
        }
    }

    /// Runs the episode to its end; `Ok(success)`.
    fn run(&mut self, env: &mut dyn Environment, stop: &AtomicBool) -> Result<bool> {
        self.shared.handle(Event::EpisodeStarted);
        self.shared.metrics().in_episode = true;
        let started_unix_ms = unix_ms();
        let settings = self.pilot.settings();
        let ctx = EpisodeContext {
            start: self.start,
            env: self.info,
            checkpoint: self.pilot.checkpoint(),
            settings: &settings,
            started_unix_ms,
        };
        let mut recording = match self.recorder.begin(&ctx) {
            Ok(r) => {
                self.shared.metrics().spool_full = false;
                Some(r)
            }
            Err(why) => {
                self.not_recorded(&why);
                None
            }
        };
        tracing::info!(
            episode = self.index,
            map = %self.start.map_id,
            checkpoint = %self.pilot.checkpoint(),
            recording = recording.as_ref().map(|r| r.episode().to_string()),
            "episode starts"
        );
        let (reason, error) = match self.drive(env, stop, &mut recording) {
            Ok(reason) => (reason, None),
            Err(e) => (EndReason::Error(e.to_string()), Some(e)),
        };
        let outcome = match env.end(&reason) {
            Ok(o) => o,
            Err(e) => {
                tracing::error!(error = %e, "the environment could not end the episode");
                EpisodeOutcome {
                    success: false,
                    collisions: 0,
                    path_length_m: 0.0,
                    termination: reason.name().into(),
                    extra: Default::default(),
                }
            }
        };
        let success = outcome.success && !matches!(reason, EndReason::Interrupted | EndReason::Error(_));
        if let Some(rec) = recording {
            let o = Outcome { success, collisions: outcome.collisions, path_length_m: outcome.path_length_m };
            match rec.finish(o, self.interventions, &outcome.termination, &outcome.extra) {
                Ok(spooled) => {
                    self.recorded = true;
                    self.shared.metrics().recorded += 1;
                    tracing::debug!(episode = %spooled.episode, bytes = spooled.size, "episode recorded");
                }
                Err(error) => {
                    self.shared.metrics().recording_errors += 1;
                    tracing::error!(%error, "finishing the episode's recording failed");
                }
            }
        }
        self.judge_health();
        tracing::info!(
            episode = self.index,
            termination = %outcome.termination,
            success,
            collisions = outcome.collisions,
            path_m = format!("{:.2}", outcome.path_length_m),
            ticks = self.ticks,
            overruns = self.overruns,
            interventions = self.interventions,
            "episode ended"
        );
        {
            let mut m = self.shared.metrics();
            m.episodes += 1;
            m.in_episode = false;
        }
        self.shared.handle(Event::EpisodeEnded {
            checkpoint: self.pilot.checkpoint().clone(),
            success,
            collisions: outcome.collisions,
            interventions: self.interventions,
        });
        match error {
            Some(e) => Err(e),
            None => Ok(success),
        }
    }

    fn not_recorded(&self, why: &NotRecorded) {
        let mut m = self.shared.metrics();
        match why {
            NotRecorded::Disabled => {}
            NotRecorded::Full { .. } => {
                m.skipped_full += 1;
                m.spool_full = true;
            }
            NotRecorded::Failed(_) => m.recording_errors += 1,
        }
        drop(m);
        self.shared.notify();
    }

    /// Rejects the pilot if too many of its inferences in this episode overran.
    fn judge_health(&mut self) {
        let s = self.settings;
        if self.inferences >= s.health_min_ticks.max(1) {
            let fraction = f64::from(self.overruns) / f64::from(self.inferences);
            if fraction > s.max_overrun_fraction {
                let reason = format!(
                    "{} of {} inferences ({:.0} %) overran the {:?} latency budget (limit {:.0} %)",
                    self.overruns,
                    self.inferences,
                    100.0 * fraction,
                    s.limits.budget,
                    100.0 * s.max_overrun_fraction
                );
                self.shared.handle(Event::Unhealthy { checkpoint: self.pilot.checkpoint().clone(), reason });
            }
        }
    }

    /// The tick loop; returns why the episode ended.
    fn drive(
        &mut self,
        env: &mut dyn Environment,
        stop: &AtomicBool,
        recording: &mut Option<EpisodeRecorder>,
    ) -> Result<EndReason> {
        let jpeg = self.settings.model_jpeg_quality;
        let mut map = model_map(self.start, self.pilot.input_size(), jpeg)?;
        let mut generation = self.shared.active().0;
        let mut rng = StdRng::seed_from_u64(self.settings.seed.wrapping_add(self.index));
        let mut nav: Box<dyn Navigate> = match self.pilot.navigator(&map.nodes) {
            Ok(n) => n,
            Err(e) => {
                let reason = format!("cannot drive map {}: {e}", self.start.map_id);
                self.shared.handle(Event::Unhealthy { checkpoint: self.pilot.checkpoint().clone(), reason });
                return Ok(EndReason::NoCheckpoint);
            }
        };
        let mut tick: u32 = 0;
        loop {
            let tick_started = Instant::now();
            if stop.load(Ordering::Relaxed) {
                return Ok(EndReason::Interrupted);
            }
            let (now_generation, active) = self.shared.active();
            if now_generation != generation {
                let Some(next) = active else { return Ok(EndReason::NoCheckpoint) };
                tracing::info!(from = %self.pilot.checkpoint(), to = %next.checkpoint(), tick, "checkpoint changed mid-episode");
                if next.input_size() != map.size {
                    map = model_map(self.start, next.input_size(), jpeg)?;
                }
                nav = match next.take_over(nav, &map.nodes) {
                    Ok(n) => n,
                    Err(e) => {
                        let reason = format!("cannot drive map {}: {e}", self.start.map_id);
                        self.shared.handle(Event::Unhealthy { checkpoint: next.checkpoint().clone(), reason });
                        return Ok(EndReason::NoCheckpoint);
                    }
                };
                self.pilot = next;
                generation = now_generation;
                (self.inferences, self.overruns) = (0, 0);
            }
            if self.settings.max_steps > 0 && tick >= self.settings.max_steps {
                return Ok(EndReason::StepCap);
            }
            let obs = env.observe()?;
            if let Some(t) = obs.done {
                return Ok(EndReason::Environment(t));
            }
            let (frame, odometry, time_s) = ((obs.frame, obs.width, obs.height), obs.odometry, obs.time_s);
            let transform = FrameTransform { size: map.size, jpeg_quality: jpeg };
            let record_quality =
                recording.as_ref().filter(|r| r.is_recording()).and_then(|_| self.recorder.jpeg_quality());
            let (decision, prepared) = run_tick(
                nav.as_mut(),
                &transform,
                frame,
                record_quality,
                &mut rng,
                &self.settings.limits,
                tick_started,
            )?;
            let applied = env.apply_decision(decision.command, decision.followed_waypoint())?;
            tick += 1;
            self.ticks += 1;
            // An intervention is a takeover: a run of consecutive ticks someone else commanded.
            let intervened = applied.source != ControlSource::Policy;
            if intervened && !self.intervening {
                self.interventions += 1;
            }
            self.intervening = intervened;
            self.account(&decision, generation);
            if let (Some(rec), Some(jpeg)) = (recording.as_mut(), prepared.jpeg) {
                let record = TickRecord {
                    time_s,
                    jpeg,
                    odometry,
                    applied,
                    waypoints: decision.waypoints(),
                    latency_ms: decision.latency.as_secs_f32() * 1e3,
                    checkpoint: self.pilot.checkpoint().clone(),
                };
                if let Some(why) = rec.record(&record) {
                    self.not_recorded(&why);
                }
            }
            if let Some(reason) = decision.unhealthy {
                tracing::error!(checkpoint = %self.pilot.checkpoint(), tick, reason, "stopping the robot");
                self.shared.handle(Event::Unhealthy { checkpoint: self.pilot.checkpoint().clone(), reason });
            } else if decision.at_goal() {
                return Ok(EndReason::PolicyAtGoal);
            }
            if self.info.realtime
                && let Some(rest) = self.settings.period.checked_sub(tick_started.elapsed())
            {
                std::thread::sleep(rest);
            }
        }
    }

    /// Counts a tick's inference, latency and overrun.
    fn account(&mut self, decision: &tick::TickDecision, generation: u64) {
        let checkpoint = self.pilot.checkpoint().clone();
        let mut m = self.shared.metrics();
        m.ticks += 1;
        if m.latency_generation != generation {
            m.latency.clear();
            m.latency_generation = generation;
        }
        if decision.inferred() {
            m.inferences += 1;
            m.latency.push(decision.latency);
            self.inferences += 1;
        }
        if decision.overrun {
            m.overruns += 1;
            self.overruns += 1;
            self.overruns_total += 1;
            drop(m);
            tracing::debug!(%checkpoint, latency = ?decision.latency, "inference overran the budget; robot stopped this tick");
            self.shared.handle(Event::Overrun { checkpoint });
        }
    }
}
