//! The agent service: `run(parts, shutdown)` wires the control thread to the network.
//!
//! ```text
//!              ┌───────────── tokio (this task) ──────────────┐
//! desired  ──► │ watch_desired  ─► Slots ◄─ Loader jobs        │ ──► FleetStatus (periodic + on change)
//! (history)    │   (fetch → verify → load → probe, retried)    │ ──► liveliness token
//!              │ persist active/previous (atomic) · prune cache│ ──► CheckpointServer (cache → peers)
//!              └───────────────▲──────────────┬───────────────┘
//!                   Shared (mutex, notify)    │ stop flag
//!              ┌───────────────┴──────────────▼───────────────┐
//!              │ control thread: Environment ⇄ Pilot, Recorder │
//!              └──────────────────────────────────────────────┘
//! ```
//!
//! On start the agent reloads the last active (and previous) checkpoint from its cache, verified
//! again, so a robot that reboots offline drives at once. The shutdown future (SIGINT/SIGTERM in
//! the binary) sets the stop flag: the control thread finishes the running episode as
//! interrupted, its recording is finished for upload, and `run` returns after a last status.
//! `run` also returns when the control thread is done (`max_episodes`), or with the error that
//! stopped it (after publishing a `Failed` status).

use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use navifleet_protocol::transfer::{CheckpointFetcher, CheckpointServer, CheckpointStore};
use navifleet_protocol::{Keys, RobotId, watch_desired};
use tokio::sync::{mpsc, oneshot};
use tokio::task::JoinHandle;

use crate::config::AgentConfig;
use crate::control::{ControlReport, ControlSettings, Shared, SharedPilot, log_actions, run_control};
use crate::environment::Environment;
use crate::error::{AgentError, Result};
use crate::loader::Loader;
use crate::persist::PersistedState;
use crate::recorder::Recorder;
use crate::slots::{Action, Event, Slot, Slots};
use crate::spool::Spool;
use crate::status::{StatusInputs, StatusPublisher, build_status};

/// How often due fetch retries are checked.
const RETRY_POLL: Duration = Duration::from_millis(100);
/// Job events buffered between the loader and the supervisor.
const JOB_EVENTS: usize = 16;

/// What the agent runs with.
pub struct AgentParts {
    /// The validated configuration.
    pub config: AgentConfig,
    /// The deployment's key space.
    pub keys: Keys,
    /// An open Zenoh session.
    pub session: zenoh::Session,
    /// The robot (or simulator).
    pub environment: Box<dyn Environment>,
    /// Where episodes are recorded (`None`: nothing is recorded).
    pub spool: Option<Arc<Spool>>,
    /// Stop after this many episodes (0: run until shut down).
    pub max_episodes: u64,
}

impl std::fmt::Debug for AgentParts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AgentParts").field("robot", &self.config.agent.robot).finish_non_exhaustive()
    }
}

/// What a run did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AgentReport {
    /// The control loop's totals.
    pub control: ControlReport,
    /// Statuses published.
    pub statuses: u64,
    /// The active checkpoint at the end.
    pub active: Option<navifleet_protocol::CheckpointId>,
}

/// Runs the agent until `shutdown` resolves or the control loop is done (see the module docs).
pub async fn run(parts: AgentParts, shutdown: impl Future<Output = ()>) -> Result<AgentReport> {
    let AgentParts { config: cfg, keys, session, environment, spool, max_episodes } = parts;
    cfg.validate()?;
    let robot = cfg.robot_id()?;
    let trusted = cfg.trusted_keys()?;
    let device = cfg.device()?;
    let store = {
        let dir = cfg.checkpoints.cache_dir.clone();
        blocking(move || CheckpointStore::open(dir).map_err(AgentError::from)).await?
    };
    let fetcher = CheckpointFetcher::new(&session, keys.clone(), cfg.fetch());
    let loader =
        Arc::new(Loader::new(fetcher, trusted, store.clone(), device, cfg.navigator(), cfg.checkpoints.max_bytes));

    let mut slots: Slots<SharedPilot> = Slots::new(cfg.backoff());
    restore(&loader, cfg.checkpoints.state_file.clone(), &mut slots).await;
    let shared = Arc::new(Shared::new(slots, cfg.status.latency_window));

    let zerr = |op: &'static str| move |e: zenoh::Error| AgentError::Protocol(navifleet_protocol::Error::zenoh(op, e));
    let _token = session.liveliness().declare_token(keys.agent(&robot)).await.map_err(zerr("declare agent token"))?;
    let mut status = StatusPublisher::declare(&session, &keys, &robot).await?;
    let _server = if cfg.checkpoints.serve_peers {
        Some(CheckpointServer::start(&session, keys.clone(), Arc::new(store.clone())).await?)
    } else {
        None
    };
    let mut desired = watch_desired(&session, &keys, &robot).await?;
    tracing::info!(robot = %robot, groups = ?cfg.agent.groups, cache = %cfg.checkpoints.cache_dir.display(), "agent ready");

    // The control thread.
    let stop = Arc::new(AtomicBool::new(false));
    let (done_tx, mut done_rx) = oneshot::channel::<Result<ControlReport>>();
    let recording_spool = if cfg.recording.enabled { spool.clone() } else { None };
    let mut recorder =
        Recorder::new(recording_spool, robot.clone(), cfg.agent.groups.clone(), cfg.recording.jpeg_quality);
    let settings = ControlSettings::from_config(&cfg);
    let (thread_shared, thread_stop) = (shared.clone(), stop.clone());
    let mut env = environment;
    std::thread::Builder::new()
        .name("navifleet-control".into())
        .spawn(move || {
            let result =
                run_control(env.as_mut(), &thread_shared, &mut recorder, &settings, &thread_stop, max_episodes);
            if let Err(e) = &result {
                tracing::error!(error = %e, "the control loop stopped");
                thread_shared.metrics().failed = Some(e.to_string());
            }
            // Release the environment and the spool before `run` can return, so a caller may
            // reopen them at once.
            drop(recorder);
            drop(env);
            thread_shared.notify();
            let _ = done_tx.send(result);
        })
        .map_err(|e| AgentError::Task { reason: format!("cannot start the control thread: {e}") })?;

    let mut sup = Supervisor {
        shared: shared.clone(),
        loader,
        robot,
        groups: cfg.agent.groups.clone(),
        spool,
        state_file: cfg.checkpoints.state_file.clone(),
        keep_last: cfg.checkpoints.keep_last,
        persisted: None,
        referenced: Vec::new(),
        job: None,
        events: mpsc::channel(JOB_EVENTS),
    };
    sup.persist().await;
    status.publish(sup.status(&status), true).await;

    let mut periodic = tokio::time::interval(Duration::from_millis(cfg.status.interval_ms));
    let mut retry = tokio::time::interval(RETRY_POLL);
    let mut watching = true;
    tokio::pin!(shutdown);
    let mut stopping = false;
    let outcome = loop {
        tokio::select! {
            () = &mut shutdown, if !stopping => {
                stopping = true;
                stop.store(true, Ordering::Relaxed);
                tracing::info!("shutdown requested: finishing the running episode");
            }
            done = &mut done_rx => {
                break done.unwrap_or_else(|_| Err(AgentError::Task { reason: "the control thread died".into() }));
            }
            d = desired.next(), if watching => match d {
                Some(d) => {
                    tracing::info!(seq = d.seq, checkpoint = %d.checkpoint, rollout = %d.rollout, swap = ?d.swap, "desired state");
                    let actions = shared.handle(Event::Desired(d));
                    sup.execute(actions);
                }
                None => {
                    tracing::warn!("the desired-state subscriber closed");
                    watching = false;
                }
            },
            Some(event) = sup.events.1.recv() => {
                let actions = shared.handle(event);
                sup.execute(actions);
            }
            _ = retry.tick() => {
                let actions = shared.slots().handle(Event::Tick, std::time::Instant::now());
                if !actions.is_empty() {
                    log_actions(&actions);
                    shared.notify();
                    sup.execute(actions);
                }
            }
            () = shared.changed() => {
                sup.persist().await;
                status.publish(sup.status(&status), false).await;
            }
            _ = periodic.tick() => {
                status.publish(sup.status(&status), true).await;
            }
        }
    };
    if let Some(job) = sup.job.take() {
        job.abort();
    }
    sup.persist().await;
    status.publish(sup.status(&status), true).await;
    let active = shared.slots().active().map(|a| a.checkpoint.clone());
    let control = outcome?;
    tracing::info!(episodes = control.episodes, ticks = control.ticks, overruns = control.overruns, "agent stopped");
    Ok(AgentReport { control, statuses: status.sent(), active })
}

/// Runs blocking work off the runtime.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> Result<T> + Send + 'static) -> Result<T> {
    tokio::task::spawn_blocking(f).await.map_err(|e| AgentError::Task { reason: e.to_string() })?
}

/// Reloads the persisted active and previous checkpoints from the cache.
async fn restore(loader: &Arc<Loader>, state_file: PathBuf, slots: &mut Slots<SharedPilot>) {
    let state = {
        let path = state_file.clone();
        match blocking(move || PersistedState::load(&path)).await {
            Ok(Some(s)) => s,
            Ok(None) => return,
            Err(error) => {
                tracing::warn!(file = %state_file.display(), %error, "ignoring the saved agent state");
                return;
            }
        }
    };
    let load = |slot: Option<crate::persist::PersistedSlot>| {
        let loader = loader.clone();
        async move {
            let slot = slot?;
            let id = slot.checkpoint.clone();
            match blocking(move || loader.load_cached(&id)).await {
                Ok(model) => Some(Slot { checkpoint: slot.checkpoint, rollout: slot.rollout, model }),
                Err(error) => {
                    tracing::warn!(checkpoint = %slot.checkpoint, %error, "cannot reload a checkpoint from the cache");
                    None
                }
            }
        }
    };
    let active = load(state.active).await;
    let previous = load(state.previous).await;
    let (active, previous) = match (active, previous) {
        (None, Some(p)) => (Some(p), None),
        other => other,
    };
    if let Some(a) = &active {
        tracing::info!(checkpoint = %a.checkpoint, "reloaded the last active checkpoint from the cache");
    }
    slots.restore(active, previous, state.acted_seq, state.rejected);
}

/// The supervisor's own state.
struct Supervisor {
    shared: Arc<Shared>,
    loader: Arc<Loader>,
    robot: RobotId,
    groups: Vec<String>,
    spool: Option<Arc<Spool>>,
    state_file: PathBuf,
    keep_last: usize,
    persisted: Option<PersistedState>,
    referenced: Vec<navifleet_protocol::CheckpointId>,
    job: Option<JoinHandle<()>>,
    events: (mpsc::Sender<Event<SharedPilot>>, mpsc::Receiver<Event<SharedPilot>>),
}

impl Supervisor {
    fn execute(&mut self, actions: Vec<Action>) {
        for action in actions {
            match action {
                Action::Fetch { seq, checkpoint } => {
                    if let Some(old) = self.job.take() {
                        old.abort();
                    }
                    tracing::info!(seq, %checkpoint, "fetching checkpoint");
                    let (loader, tx) = (self.loader.clone(), self.events.0.clone());
                    self.job = Some(tokio::spawn(async move { loader.run_job(seq, checkpoint, tx).await }));
                }
                Action::CancelFetch => {
                    if let Some(old) = self.job.take() {
                        old.abort();
                        tracing::info!("cancelled the fetch of a checkpoint that is no longer desired");
                    }
                }
                Action::Activated { .. } | Action::Rejected { .. } | Action::Reverted { .. } => {}
            }
        }
    }

    fn status(&self, publisher: &StatusPublisher) -> navifleet_protocol::FleetStatus {
        let slots = self.shared.slots();
        let metrics = self.shared.metrics().clone();
        build_status(&StatusInputs {
            robot: &self.robot,
            groups: &self.groups,
            slots: &slots,
            metrics: &metrics,
            spool: self.spool.as_ref().map(|s| s.usage()),
            uptime_ms: publisher.uptime_ms(),
        })
    }

    /// Writes the persisted state if it changed, and prunes the cache when the set of
    /// checkpoints in use changed.
    async fn persist(&mut self) {
        let (state, referenced) = {
            let slots = self.shared.slots();
            (PersistedState::of(&slots), slots.referenced())
        };
        if self.persisted.as_ref() != Some(&state) {
            let path = self.state_file.clone();
            let s = state.clone();
            match blocking(move || s.save(&path)).await {
                Ok(()) => self.persisted = Some(state),
                Err(error) => tracing::error!(file = %self.state_file.display(), %error, "cannot save the agent state"),
            }
        }
        if referenced != self.referenced {
            let store = self.loader.store().clone();
            let keep = referenced.iter().cloned().collect();
            let keep_last = self.keep_last;
            match blocking(move || store.prune(keep_last, &keep).map_err(AgentError::from)).await {
                Ok(removed) => {
                    for id in removed {
                        tracing::info!(checkpoint = %id, "removed from the checkpoint cache");
                    }
                    self.referenced = referenced;
                }
                Err(error) => tracing::warn!(%error, "pruning the checkpoint cache failed"),
            }
        }
    }
}
