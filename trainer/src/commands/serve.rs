//! `serve`: the long-running control-plane daemon of a deployment. On one Zenoh session (the
//! hub by default) it serves the run's checkpoint store (robots and workers fetch from it), runs
//! the rollout controller (fleet membership, every robot's status, desired states, the admin
//! queryable the `rollout` and `fleet` commands talk to), evaluates checkpoints on the workers
//! when a rollout needs it, and ingests the episodes robots upload into `fleet.episodes_dir`.
//! SIGINT/SIGTERM stop every component and wait for them.
//!
//! [`Services`] is the composition: [`Services::start`] declares the components on a session,
//! [`Services::spawn`] adds another one (a task that ends when told to stop), and
//! [`Services::run`] waits for the stop signal and drains them.

use std::collections::BTreeSet;
use std::future::Future;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use navifleet_protocol::transfer::{CheckpointServer, CheckpointStore};
use navifleet_protocol::{CheckpointId, EvalOracle, EvalResult, EvalSummary, Keys, NetworkArgs, NetworkConfig, Role};
use navifleet_trainer::config::TrainerConfig;
use navifleet_trainer::eval::{SchedulerConfig, plan, run_evaluations};
use navifleet_trainer::ingest::{EpisodeIngest, IngestConfig};
use navifleet_trainer::publish::Publisher;
use navifleet_trainer::report::eval_summary;
use navifleet_trainer::rollout::driver;
use navifleet_trainer::rollout::{DriverConfig, DriverDeps, EvalFuture, Evaluator};
use tokio::signal::unix::{SignalKind, signal};
use tokio::sync::watch;
use tokio::task::JoinSet;

use crate::evaluate;

/// How long stopping components may take before they are abandoned.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(10);

/// Flags of `serve`.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// The run's trainer.toml: its checkpoint store, `[rollout]`, `[eval]` and `[network]`.
    #[arg(long, env = "NAVIFLEET_TRAINER_CONFIG")]
    pub config: Option<PathBuf>,
    /// Checkpoint store (default: the config's).
    #[arg(long)]
    pub store: Option<PathBuf>,
    /// Signing key: evaluations the daemon runs are recorded in the manifests, deployed
    /// checkpoints are pinned against retention (default: the config's, if present).
    #[arg(long, env = "NAVIFLEET_TRAINER_KEY")]
    pub key: Option<PathBuf>,
    /// Network flags (the hub by default: robots, workers and the admin CLI connect here).
    #[command(flatten)]
    pub net: NetworkArgs,
}

/// Runs the daemon until SIGINT or SIGTERM.
pub fn run(args: &ServeArgs) -> Result<String> {
    let mut cfg = match &args.config {
        Some(p) => TrainerConfig::load(p)?,
        None => TrainerConfig::default(),
    };
    if let Some(k) = &args.key {
        cfg.checkpoint.key = k.clone();
    }
    if let Some(s) = &args.store {
        cfg.checkpoint.store = Some(s.clone());
    }
    cfg.validate()?;
    let net = args.net.apply(cfg.network.clone().unwrap_or_else(|| NetworkConfig::for_role(Role::Hub)));
    net.validate()?;
    let keys = args.net.keys()?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("nf-serve")
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async {
        let shutdown = shutdown_signal()?;
        let session = navifleet_protocol::open_session(&net).await.context("opening the Zenoh session")?;
        let services = Services::start(&session, &cfg, keys).await?;
        let report = services.run(shutdown).await;
        session.close().await.ok();
        report
    })
}

/// Resolves on the first SIGINT or SIGTERM.
fn shutdown_signal() -> Result<impl Future<Output = ()>> {
    let mut term = signal(SignalKind::terminate()).context("installing the SIGTERM handler")?;
    let mut int = signal(SignalKind::interrupt()).context("installing the SIGINT handler")?;
    Ok(async move {
        let why = tokio::select! {
            _ = term.recv() => "SIGTERM",
            _ = int.recv() => "SIGINT",
        };
        tracing::info!("{why}: stopping");
    })
}

/// The daemon's components on one session.
pub struct Services {
    stop: watch::Sender<bool>,
    tasks: JoinSet<(&'static str, Result<String>)>,
    /// Serves the store when the signing key is at hand (it owns the server then).
    _publisher: Option<Arc<Mutex<Publisher>>>,
    /// Serves the store otherwise.
    _server: Option<CheckpointServer>,
}

impl Services {
    /// Starts serving the checkpoint store and the rollout controller on `session`.
    pub async fn start(session: &zenoh::Session, cfg: &TrainerConfig, keys: Keys) -> Result<Self> {
        let store_dir = cfg.store_dir();
        let store = Arc::new(
            CheckpointStore::open(&store_dir).with_context(|| format!("opening the store {}", store_dir.display()))?,
        );
        let server = CheckpointServer::start(session, keys.clone(), store.clone()).await?;
        let (publisher, server) = match super::load_key(&cfg.checkpoint.key) {
            Ok(key) => {
                let handle = tokio::runtime::Handle::current();
                let (chunk, keep) = (cfg.checkpoint.chunk_size, cfg.checkpoint.keep_last);
                let p = Publisher::new(store.clone(), key, Some((server, handle)), chunk, keep);
                (Some(Arc::new(Mutex::new(p))), None)
            }
            Err(e) => {
                tracing::warn!("evaluations will not be recorded in manifests: {e:#}");
                (None, Some(server))
            }
        };
        tracing::info!(store = %store_dir.display(), deployment = %keys.deployment(), "serving checkpoints");

        let evaluator = Arc::new(WorkerEvaluator {
            session: session.clone(),
            keys: keys.clone(),
            cfg: Arc::new(cfg.clone()),
            store: store.clone(),
            publisher: publisher.clone(),
        });
        let on_deployed = publisher.clone().map(|p| -> driver::DeployedHook {
            Box::new(move |ids: &BTreeSet<CheckpointId>| match p.lock() {
                Ok(mut p) => ids.iter().for_each(|id| p.pin(id.clone())),
                Err(_) => tracing::error!("the checkpoint publisher is poisoned: deployed checkpoints not pinned"),
            })
        });
        let driver_cfg = DriverConfig {
            keys: keys.clone(),
            controller: cfg.rollout.controller()?,
            state_path: cfg.rollout.state_path(&cfg.run_dir()),
            tick: Duration::from_millis(cfg.rollout.tick_ms),
        };
        let deps = DriverDeps { store, evaluator, on_deployed };
        let (stop, _) = watch::channel(false);
        let mut services = Self { stop, tasks: JoinSet::new(), _publisher: publisher, _server: server };
        let rollout_session = session.clone();
        services.spawn("rollout", move |stopped| async move {
            let report = driver::run(driver_cfg, deps, rollout_session, stopped).await?;
            Ok(format!(
                "rollout: {} admin requests, {} statuses, {} desired states published, {} malformed dropped",
                report.admin_requests, report.statuses, report.desired_published, report.malformed
            ))
        });
        // Episode ingest: robots' recorded episodes into `fleet.episodes_dir`, acknowledged once
        // durable (a worker serving that folder with --rescan-ms makes them trainable).
        let ingest_cfg = IngestConfig {
            dir: cfg.fleet.episodes_dir.clone(),
            max_episode_bytes: cfg.fleet.max_episode_mb.saturating_mul(1 << 20),
            ..IngestConfig::default()
        };
        let ingest =
            EpisodeIngest::start(session, keys.clone(), ingest_cfg).await.context("starting episode ingest")?;
        tracing::info!(dir = %cfg.fleet.episodes_dir.display(), "ingesting fleet episodes");
        services.spawn("ingest", move |stopped| async move {
            stopped.await;
            let s = ingest.stats();
            ingest.shutdown().await;
            Ok(format!(
                "ingest: {} episodes stored, {} duplicate offers re-acked, {} refused, {} conflicts, {} paused transfers",
                s.ingested, s.duplicates, s.refused, s.conflicts, s.transfer_failures
            ))
        });
        Ok(services)
    }

    /// Adds a component: `task` gets a future that resolves when the daemon stops, and returns
    /// a one-line summary for the final report.
    pub fn spawn<F, Fut>(&mut self, name: &'static str, task: F)
    where
        F: FnOnce(std::pin::Pin<Box<dyn Future<Output = ()> + Send>>) -> Fut,
        Fut: Future<Output = Result<String>> + Send + 'static,
    {
        let mut rx = self.stop.subscribe();
        let stopped = Box::pin(async move {
            let _ = rx.wait_for(|stop| *stop).await;
        });
        let fut = task(stopped);
        self.tasks.spawn(async move { (name, fut.await) });
    }

    /// Waits for `shutdown` (or for a component to fail), then stops and drains every component.
    pub async fn run(mut self, shutdown: impl Future<Output = ()>) -> Result<String> {
        let mut lines = Vec::new();
        let mut failure = None;
        tokio::select! {
            () = shutdown => {}
            Some(done) = self.tasks.join_next() => match done {
                Ok((name, Ok(line))) => {
                    tracing::warn!("{name} stopped on its own");
                    lines.push(line);
                }
                Ok((name, Err(e))) => failure = Some(e.context(format!("{name} failed"))),
                Err(e) => failure = Some(anyhow::anyhow!("a component panicked: {e}")),
            },
        }
        let _ = self.stop.send(true);
        let drained = tokio::time::timeout(DRAIN_TIMEOUT, async {
            while let Some(done) = self.tasks.join_next().await {
                match done {
                    Ok((_, Ok(line))) => lines.push(line),
                    Ok((name, Err(e))) => {
                        tracing::error!("{name} failed while stopping: {e:#}");
                        failure.get_or_insert(e.context(format!("{name} failed")));
                    }
                    Err(e) => tracing::error!("a component panicked while stopping: {e}"),
                }
            }
        })
        .await;
        if drained.is_err() {
            tracing::warn!("components still running after {DRAIN_TIMEOUT:?}: abandoned");
        }
        match failure {
            Some(e) => Err(e),
            None => Ok(format!("serve: stopped\n{}", lines.join("\n"))),
        }
    }
}

/// Evaluates a checkpoint on the deployment's workers like the `eval` command: the `[eval]`
/// plan, the report under `<run>/eval/<id>/`, and (with the key) the summary recorded in the
/// manifest and the checkpoint pinned.
struct WorkerEvaluator {
    session: zenoh::Session,
    keys: Keys,
    cfg: Arc<TrainerConfig>,
    store: Arc<CheckpointStore>,
    publisher: Option<Arc<Mutex<Publisher>>>,
}

impl Evaluator for WorkerEvaluator {
    fn evaluate(&self, checkpoint: CheckpointId) -> EvalFuture {
        let (session, keys, cfg, store, publisher) =
            (self.session.clone(), self.keys.clone(), self.cfg.clone(), self.store.clone(), self.publisher.clone());
        Box::pin(async move {
            evaluate_on_workers(session, keys, cfg, store, publisher, checkpoint).await.map_err(|e| format!("{e:#}"))
        })
    }
}

async fn evaluate_on_workers(
    session: zenoh::Session,
    keys: Keys,
    cfg: Arc<TrainerConfig>,
    store: Arc<CheckpointStore>,
    publisher: Option<Arc<Mutex<Publisher>>>,
    id: CheckpointId,
) -> Result<EvalSummary> {
    let s = store.clone();
    let lookup = id.clone();
    let manifest = tokio::task::spawn_blocking(move || s.manifest(&lookup)).await??;
    let sim_config = cfg.sim_config_text()?;
    let requests = plan(&cfg.eval, &id, manifest.content.prior, &sim_config, rand::random::<u64>() >> 8);
    if requests.iter().all(|r| r.episodes.is_empty()) {
        bail!("[eval] describes no episodes");
    }
    let sched = SchedulerConfig {
        episode_deadline: Duration::from_millis(cfg.eval.episode_deadline_ms),
        timeout: Duration::from_secs(cfg.eval.timeout_s),
        ..SchedulerConfig::default()
    };
    let outcome = run_evaluations(&session, &keys, &requests, &sched, |_, _| {}).await?;
    // The gate judges the policy itself: oracle rows (part of it replaced by ground truth) are
    // diagnostics only.
    let bridge: Vec<EvalResult> = outcome
        .results
        .iter()
        .filter(|r| r.k > 0 && r.error.is_none() && r.oracle == EvalOracle::None)
        .cloned()
        .collect();
    if bridge.is_empty() {
        bail!("no evaluation episode of the bridge (k > 0, no oracle) finished without an error");
    }
    let summary = eval_summary(&bridge);
    let dir = evaluate::report_dir(&cfg.run_dir(), &id);
    let ddpm = evaluate::is_ddpm(&manifest.content.model_config_json);
    let trajectories = cfg.eval.trajectories;
    tokio::task::spawn_blocking(move || -> Result<()> {
        let mut guard = match &publisher {
            Some(p) => Some(p.lock().map_err(|_| anyhow::anyhow!("the checkpoint publisher is poisoned"))?),
            None => None,
        };
        evaluate::write_report(&outcome, &requests, ddpm, &dir, trajectories, guard.as_deref_mut())?;
        Ok(())
    })
    .await??;
    Ok(summary)
}
