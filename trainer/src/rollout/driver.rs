//! The controller's I/O: a thin async loop that turns Zenoh samples, queries and timers into
//! [`Input`]s and [`Command`]s for the [`Controller`] and carries out its [`Output`]s.
//!
//! | wire | direction | what the driver does |
//! |---|---|---|
//! | `fleet/agents/*` (liveliness, with history) | agents → | `Online` / `Offline` |
//! | `fleet/status/*` | agents → | decode, check the robot against the key, `Status` |
//! | `fleet/desired/<robot>` | → agent | one advanced publisher per robot, one-sample cache (a robot that reboots learns its desired state) |
//! | `rollout/admin` (queryable) | CLI ↔ | decode, resolve checkpoint references in the store, `command`, reply |
//! | `eval/...` | → workers | through the [`Evaluator`] when a manifest has no evaluation |
//!
//! **Write-ahead.** An output's state is persisted before any of its desired states is
//! published, and before an admin reply is sent: a robot never holds a `seq` the state file
//! does not know, and an acknowledged command survives a crash. A state that cannot be
//! persisted stops the driver (it must not act on what it cannot remember).
//!
//! Malformed samples are logged, counted and dropped; inputs are buffered in a bounded queue
//! (statuses are periodic: one dropped under overload is replaced by the next).

use std::collections::{BTreeSet, HashMap, HashSet};
use std::future::Future;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use navifleet_protocol::{
    AdminErrorKind, CheckpointId, CheckpointStore, DesiredPublisher, EvalSummary, FleetDesired, FleetStatus, Keys,
    RobotId, RolloutCommand, RolloutReply, RolloutRequest, TrafficClass, decode, encode,
};
use tokio::sync::mpsc;
use tokio::task::JoinSet;
use zenoh::query::Query;
use zenoh::sample::SampleKind;

use super::admin::decode_request;
use super::controller::{Command, Controller, ControllerConfig, Input, Output, StartRequest};
use super::error::{Result, RolloutError};
use super::resolve::resolve;
use super::{deployed, state};

/// Inputs buffered between the Zenoh callbacks and the loop.
pub const EVENT_BUFFER: usize = 4096;
/// Admin requests buffered; more are refused as busy.
pub const ADMIN_BUFFER: usize = 64;

/// A running evaluation: its summary, or why there is none.
pub type EvalFuture = Pin<Box<dyn Future<Output = std::result::Result<EvalSummary, String>> + Send>>;

/// Runs an evaluation of a checkpoint whose manifest has none (the `serve` command evaluates on
/// the workers and records the summary in the manifest; tests script it).
pub trait Evaluator: Send + Sync {
    /// Evaluates `checkpoint`.
    fn evaluate(&self, checkpoint: CheckpointId) -> EvalFuture;
}

/// Called with the deployed set whenever it changes (the `serve` command pins them in its
/// checkpoint publisher; the set is also written into the store for other processes).
pub type DeployedHook = Box<dyn Fn(&BTreeSet<CheckpointId>) + Send + Sync>;

/// The driver's settings.
#[derive(Debug, Clone)]
pub struct DriverConfig {
    /// The deployment's keys.
    pub keys: Keys,
    /// The controller.
    pub controller: ControllerConfig,
    /// The state file.
    pub state_path: PathBuf,
    /// Judge stages this often.
    pub tick: Duration,
}

/// What the driver needs besides its settings.
pub struct DriverDeps {
    /// The checkpoint store (resolving references, reading manifests' evaluations).
    pub store: Arc<CheckpointStore>,
    /// Runs evaluations.
    pub evaluator: Arc<dyn Evaluator>,
    /// Told about the deployed set.
    pub on_deployed: Option<DeployedHook>,
}

/// What a driver did, returned when it stops.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DriverReport {
    /// Admin requests answered.
    pub admin_requests: u64,
    /// Statuses received.
    pub statuses: u64,
    /// Desired states published.
    pub desired_published: u64,
    /// Samples and queries dropped as malformed.
    pub malformed: u64,
}

enum Event {
    Input(Input),
    Admin(Box<RolloutRequest>, Query),
}

type AdminRequest = (Box<RolloutRequest>, Query);

struct Driver {
    cfg: DriverConfig,
    deps: DriverDeps,
    session: zenoh::Session,
    controller: Controller,
    publishers: HashMap<RobotId, DesiredPublisher>,
    evals: JoinSet<()>,
    evaluating: HashSet<CheckpointId>,
    events: mpsc::Sender<Event>,
    deployed: Option<BTreeSet<CheckpointId>>,
    report: DriverReport,
}

/// Runs the rollout controller on `session` until `shutdown` resolves: loads the state (or
/// starts empty), republishes every robot's desired state, then serves. Returns when stopped,
/// or with an error when the state cannot be loaded or persisted or a declaration fails.
pub async fn run(
    config: DriverConfig,
    deps: DriverDeps,
    session: zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<DriverReport> {
    config.controller.validate()?;
    if config.tick.is_zero() {
        return Err(RolloutError::config("driver.tick", "must be positive"));
    }
    let path = config.state_path.clone();
    let loaded = tokio::task::spawn_blocking(move || state::load(&path))
        .await
        .map_err(|e| RolloutError::Task(format!("loading the state: {e}")))??;
    match &loaded {
        Some(s) => tracing::info!(
            path = %config.state_path.display(),
            robots = s.robots.len(),
            rollouts = s.rollouts.len(),
            "rollout state loaded"
        ),
        None => tracing::info!(path = %config.state_path.display(), "no rollout state yet: starting empty"),
    }
    let controller = Controller::new(config.controller.clone(), loaded.unwrap_or_default());
    let (tx, mut rx) = mpsc::channel(EVENT_BUFFER);
    let malformed = Arc::new(AtomicU64::new(0));
    let keys = config.keys.clone();
    let zerr =
        |op: &'static str| move |e: zenoh::Error| RolloutError::Protocol(navifleet_protocol::Error::zenoh(op, e));

    let (t, k, bad) = (tx.clone(), keys.clone(), malformed.clone());
    let _agents = session
        .liveliness()
        .declare_subscriber(keys.agents())
        .history(true)
        .callback(move |s| match k.parse_agent(s.key_expr().as_str()) {
            Ok(robot) => {
                let input = if s.kind() == SampleKind::Put { Input::Online(robot) } else { Input::Offline(robot) };
                if t.try_send(Event::Input(input)).is_err() {
                    tracing::warn!(key = %s.key_expr(), "liveliness change dropped: the controller is overloaded");
                }
            }
            Err(error) => {
                bad.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(%error, "ignoring a malformed agent token");
            }
        })
        .await
        .map_err(zerr("subscribe agent liveliness"))?;
    let (t, k, bad) = (tx.clone(), keys.clone(), malformed.clone());
    let _statuses = session
        .declare_subscriber(keys.all_status())
        .callback(move |s| {
            let key = s.key_expr().as_str();
            let parsed = k.parse_status(key).map_err(|e| e.to_string()).and_then(|robot| {
                let status: FleetStatus = decode(&s.payload().to_bytes()).map_err(|e| e.to_string())?;
                if status.robot != robot {
                    return Err(format!("status of {} published on {robot}'s key", status.robot));
                }
                Ok(status)
            });
            match parsed {
                Ok(status) => {
                    if t.try_send(Event::Input(Input::Status(Box::new(status)))).is_err() {
                        tracing::debug!(key, "status dropped: the controller is overloaded");
                    }
                }
                Err(error) => {
                    bad.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(key, %error, "dropping a malformed fleet status");
                }
            }
        })
        .await
        .map_err(zerr("subscribe fleet status"))?;
    let (admin_tx, mut admin_rx) = mpsc::channel::<AdminRequest>(ADMIN_BUFFER);
    let runtime = tokio::runtime::Handle::current();
    let bad = malformed.clone();
    let _admin = session
        .declare_queryable(keys.rollout_admin())
        .callback(move |query| {
            let payload = query.payload().map(|p| p.to_bytes().into_owned());
            let (reply, query) = match decode_request(payload.as_deref()) {
                Ok(req) => match admin_tx.try_send((Box::new(req), query)) {
                    Ok(()) => return,
                    Err(
                        mpsc::error::TrySendError::Full((_, query)) | mpsc::error::TrySendError::Closed((_, query)),
                    ) => {
                        let reply = RolloutReply::Failed {
                            kind: AdminErrorKind::Busy,
                            message: "the rollout daemon is busy or stopping: try again".into(),
                        };
                        (reply, query)
                    }
                },
                Err(reply) => {
                    bad.fetch_add(1, Ordering::Relaxed);
                    (reply, query)
                }
            };
            runtime.spawn(async move { send_reply(query, &reply).await });
        })
        .await
        .map_err(zerr("declare the admin queryable"))?;
    tracing::info!(key = %keys.rollout_admin(), "rollout controller serving");

    let mut driver = Driver {
        cfg: config,
        deps,
        session,
        controller,
        publishers: HashMap::new(),
        evals: JoinSet::new(),
        evaluating: HashSet::new(),
        events: tx,
        deployed: None,
        report: DriverReport::default(),
    };
    let restored = driver.controller.restored(crate::publish::now_ms());
    driver.apply(restored, true).await?;
    let mut tick = tokio::time::interval(driver.cfg.tick);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tokio::pin!(shutdown);
    loop {
        let event = tokio::select! {
            () = &mut shutdown => break,
            Some(e) = rx.recv() => e,
            Some((req, query)) = admin_rx.recv() => Event::Admin(req, query),
            _ = tick.tick() => Event::Input(Input::Tick),
        };
        match event {
            Event::Input(input) => {
                if matches!(input, Input::Status(_)) {
                    driver.report.statuses += 1;
                }
                if let Input::EvalFinished { checkpoint, .. } = &input {
                    driver.evaluating.remove(checkpoint);
                }
                let out = driver.controller.handle(input, crate::publish::now_ms());
                driver.apply(out, false).await?;
            }
            Event::Admin(req, query) => driver.admin(*req, query).await?,
        }
    }
    tracing::info!("rollout controller stopping");
    driver.report.malformed = malformed.load(Ordering::Relaxed);
    Ok(driver.report)
}

/// Replies to an admin query (errors are logged: the client then reports that no daemon answered).
async fn send_reply(query: Query, reply: &RolloutReply) {
    let payload = match encode(reply) {
        Ok(p) => p,
        Err(error) => {
            tracing::error!(%error, "admin reply cannot be encoded; sending a refusal instead");
            let fallback = RolloutReply::Failed {
                kind: AdminErrorKind::Internal,
                message: format!("the reply cannot be sent: {error}"),
            };
            match encode(&fallback) {
                Ok(p) => p,
                Err(_) => return,
            }
        }
    };
    if let Err(error) = TrafficClass::Control.apply(query.reply(query.key_expr().clone(), payload)).await {
        tracing::warn!(%error, "sending an admin reply failed");
    }
}

impl Driver {
    /// Carries out an output: persist, publish, evaluate (see the module docs).
    async fn apply(&mut self, out: Output, force_deployed: bool) -> Result<()> {
        if out.persist || force_deployed {
            self.persist(force_deployed).await?;
        }
        for d in out.desired {
            self.publish(d).await;
        }
        for checkpoint in out.evaluate {
            self.evaluate(checkpoint);
        }
        Ok(())
    }

    async fn persist(&mut self, force_deployed: bool) -> Result<()> {
        let snapshot = self.controller.state().clone();
        let path = self.cfg.state_path.clone();
        tokio::task::spawn_blocking(move || state::save(&path, &snapshot))
            .await
            .map_err(|e| RolloutError::Task(format!("saving the state: {e}")))??;
        let now = self.controller.deployed();
        if force_deployed || self.deployed.as_ref() != Some(&now) {
            let (root, ids) = (self.deps.store.root().to_owned(), now.clone());
            tokio::task::spawn_blocking(move || deployed::save(&root, &ids))
                .await
                .map_err(|e| RolloutError::Task(format!("saving the deployed set: {e}")))??;
            if let Some(hook) = &self.deps.on_deployed {
                hook(&now);
            }
            self.deployed = Some(now);
        }
        Ok(())
    }

    async fn publish(&mut self, d: FleetDesired) {
        if !self.publishers.contains_key(&d.robot) {
            match DesiredPublisher::declare(&self.session, &self.cfg.keys, &d.robot).await {
                Ok(p) => {
                    self.publishers.insert(d.robot.clone(), p);
                }
                Err(error) => {
                    tracing::error!(robot = %d.robot, %error, "cannot declare the desired-state publisher");
                    return;
                }
            }
        }
        let Some(publisher) = self.publishers.get(&d.robot) else { return };
        match publisher.put(&d).await {
            Ok(()) => {
                self.report.desired_published += 1;
                tracing::info!(
                    robot = %d.robot,
                    seq = d.seq,
                    checkpoint = %d.checkpoint,
                    rollout = %d.rollout,
                    stage = ?d.stage,
                    "desired state published"
                );
            }
            Err(error) => tracing::error!(robot = %d.robot, %error, "publishing a desired state failed"),
        }
    }

    /// Starts an evaluation of `checkpoint` unless one runs: the manifest's summary if it has
    /// one by now (recorded by an `eval` run meanwhile), the evaluator's otherwise.
    fn evaluate(&mut self, checkpoint: CheckpointId) {
        if !self.evaluating.insert(checkpoint.clone()) {
            return;
        }
        let (store, evaluator, events) = (self.deps.store.clone(), self.deps.evaluator.clone(), self.events.clone());
        tracing::info!(%checkpoint, "evaluating for the rollout's eval gate");
        self.evals.spawn(async move {
            let id = checkpoint.clone();
            let recorded = match tokio::task::spawn_blocking(move || store.manifest(&id)).await {
                Ok(Ok(m)) => m.content.eval,
                _ => None,
            };
            let result = match recorded {
                Some(summary) => Ok(summary),
                None => evaluator.evaluate(checkpoint.clone()).await,
            };
            if events.send(Event::Input(Input::EvalFinished { checkpoint, result })).await.is_err() {
                tracing::debug!("evaluation finished after the controller stopped");
            }
        });
    }

    async fn admin(&mut self, req: RolloutRequest, query: Query) -> Result<()> {
        self.report.admin_requests += 1;
        tracing::info!(request = ?req.command, "admin request");
        let command = match self.resolve(req.command).await {
            Ok(c) => c,
            Err(reply) => {
                send_reply(query, &reply).await;
                return Ok(());
            }
        };
        let (reply, out) = self.controller.command(command, crate::publish::now_ms());
        if let Err(e) = self.apply(out, false).await {
            let reply = RolloutReply::Failed { kind: AdminErrorKind::Internal, message: e.to_string() };
            send_reply(query, &reply).await;
            return Err(e);
        }
        send_reply(query, &reply).await;
        Ok(())
    }

    /// Resolves the checkpoint references of a request against the store.
    async fn resolve(&self, command: RolloutCommand) -> std::result::Result<Command, RolloutReply> {
        let needs_store = matches!(command, RolloutCommand::Start(_) | RolloutCommand::Pin { .. });
        let manifests = if needs_store {
            let store = self.deps.store.clone();
            match tokio::task::spawn_blocking(move || store.list()).await {
                Ok(Ok(m)) => m,
                Ok(Err(e)) => {
                    return Err(RolloutReply::Failed { kind: AdminErrorKind::Internal, message: e.to_string() });
                }
                Err(e) => return Err(RolloutReply::Failed { kind: AdminErrorKind::Internal, message: e.to_string() }),
            }
        } else {
            Vec::new()
        };
        let find = |r| resolve(&manifests, r).map_err(|(kind, message)| RolloutReply::Failed { kind, message });
        Ok(match command {
            RolloutCommand::Start(spec) => {
                let m = find(&spec.checkpoint)?;
                Command::Start(StartRequest {
                    checkpoint: m.content.id.clone(),
                    eval: m.content.eval.clone(),
                    group: spec.group,
                    canary: spec.canary,
                    waves: spec.waves,
                    gate: spec.gate,
                    min_episodes: spec.min_episodes,
                })
            }
            RolloutCommand::Pin { target, checkpoint } => {
                Command::Pin { target, checkpoint: find(&checkpoint)?.content.id.clone() }
            }
            RolloutCommand::Status { rollout } => Command::Status(rollout),
            RolloutCommand::Pause { rollout } => Command::Pause(rollout),
            RolloutCommand::Resume { rollout } => Command::Resume(rollout),
            RolloutCommand::Abort { rollout } => Command::Abort(rollout),
            RolloutCommand::Rollback { rollout } => Command::Rollback(rollout),
            RolloutCommand::Unpin { target } => Command::Unpin(target),
            RolloutCommand::Fleet => Command::Fleet,
        })
    }
}
