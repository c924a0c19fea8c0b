//! The distributed side of evaluation, run inside `serve` when the worker trusts a trainer key:
//! it declares `eval/workers/<id>` (the trainer's scheduler sends jobs only to such workers),
//! takes jobs from `eval/jobs/<id>` one at a time, fetches and verifies each job's checkpoint
//! (signed manifest, per-chunk and whole-blob sha256, resumable) into its checkpoint cache,
//! runs the episodes on a blocking thread and publishes one `EvalResult` per episode on
//! `eval/results/<id>`. The cache is also served to peers, so any holder can feed another.
//!
//! A job whose checkpoint cannot be fetched or loaded is answered with an errored result per
//! episode, so the trainer reports it at once instead of waiting for the deadline.
//!
//! The episodes run in the built-in simulator with the job's simulator config, or, with
//! [`EvalEnvironment::Zenoh`], on an outside simulator serving the environment protocol
//! ([`super::remote`]); the job and its results are the same either way.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use burn::tensor::Device;
use navifleet_policy::Policy;
use navifleet_policy::checkpoint::decode_policy_blob;
use navifleet_protocol::transfer::{CheckpointFetcher, CheckpointServer, CheckpointStore, FetchConfig, TrustedKeys};
use navifleet_protocol::{
    CheckpointId, EnvClient, EnvClientConfig, EvalEpisodeSpec, EvalJob, EvalResult, Keys, TrafficClass, Validate,
    WorkerId, decode, encode,
};
use navifleet_sim::SimConfig;
use tokio::sync::mpsc;

use super::episode::{EpisodeParams, blank_result, run_episode};
use super::remote::run_remote_episode;

/// Jobs waiting behind the running one; more are dropped (the trainer re-sends on its deadline).
const MAX_QUEUED_JOBS: usize = 16;

/// What the evaluation service needs besides the session.
#[derive(Debug, Clone)]
pub struct EvalService {
    /// Only checkpoints signed by these keys are ever loaded.
    pub trusted: TrustedKeys,
    /// Where fetched checkpoints are kept (and served from).
    pub cache: PathBuf,
    /// The device policies are loaded onto (`--eval-device`).
    pub device: Device,
    /// Where the episodes run.
    pub environment: EvalEnvironment,
}

/// Where evaluation episodes run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EvalEnvironment {
    /// The built-in simulator, configured by each job's `sim_config`.
    Sim,
    /// An environment server (outside simulator) on the deployment's network; jobs'
    /// `sim_config` is not used.
    Zenoh(EnvClientConfig),
}

/// What an episode runs in once a job is prepared.
#[derive(Clone)]
enum World {
    Sim(Arc<SimConfig>),
    Remote(Arc<Mutex<EnvClient>>),
}

/// Runs until the session closes or the task is aborted.
pub async fn run(session: zenoh::Session, keys: Keys, worker: WorkerId, svc: EvalService) -> Result<()> {
    let zerr = |op: &'static str| move |e: zenoh::Error| navifleet_protocol::Error::zenoh(op, e);
    let store = Arc::new(CheckpointStore::open(&svc.cache).context("opening the checkpoint cache")?);
    let _server = CheckpointServer::start(&session, keys.clone(), store.clone()).await?;
    let (tx, mut rx) = mpsc::channel::<EvalJob>(MAX_QUEUED_JOBS);
    let subscriber = session
        .declare_subscriber(keys.eval_jobs(&worker))
        .callback(move |sample| match decode::<EvalJob>(&sample.payload().to_bytes()) {
            Ok(job) => {
                if tx.try_send(job).is_err() {
                    tracing::warn!("eval job queue full; dropping a job (the trainer will re-send it)");
                }
            }
            Err(e) => tracing::warn!("dropped malformed eval job: {e}"),
        })
        .await
        .map_err(zerr("subscribe eval jobs"))?;
    // Declared after the subscriber: a scheduler that sees the token can send at once.
    let _token =
        session.liveliness().declare_token(keys.eval_worker(&worker)).await.map_err(zerr("declare eval token"))?;
    tracing::info!(worker = %worker, cache = %svc.cache.display(), "evaluation service ready");
    let fetcher = CheckpointFetcher::new(&session, keys.clone(), FetchConfig::default());
    let remote = match &svc.environment {
        EvalEnvironment::Sim => None,
        EvalEnvironment::Zenoh(cfg) => {
            let (s, k, c) = (session.clone(), keys.clone(), cfg.clone());
            let client = tokio::task::spawn_blocking(move || EnvClient::new(&s, &k, &c))
                .await
                .context("setting up the environment client")?
                .context("the evaluation's environment client")?;
            tracing::info!(env = %client.env(), "evaluation episodes run on an environment server");
            Some(Arc::new(Mutex::new(client)))
        }
    };
    let mut loaded: Option<(CheckpointId, Policy)> = None;
    let results_key = keys.eval_results(&worker);
    while let Some(job) = rx.recv().await {
        tracing::info!(job = job.job, eval = job.eval, checkpoint = %job.checkpoint, episodes = job.episodes.len(), k = job.k, "eval job");
        let params = EpisodeParams::from_job(&job, worker.clone());
        let setup = prepare(&job, &fetcher, &svc, &store, &mut loaded, remote.as_ref()).await;
        for spec in &job.episodes {
            let result = match &setup {
                Ok((policy, world)) => {
                    let (policy, world, s, params) = (policy.clone(), world.clone(), spec.clone(), params.clone());
                    tokio::task::spawn_blocking(move || match world {
                        World::Sim(sim) => run_episode(&policy, &sim, &s, &params),
                        World::Remote(client) => {
                            let mut client = client.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                            run_remote_episode(&policy, &mut client, &s, &params)
                        }
                    })
                    .await
                    .unwrap_or_else(|e| errored_for(&job, spec, &worker, format!("episode task failed: {e}")))
                }
                Err(reason) => errored_for(&job, spec, &worker, reason.clone()),
            };
            let bytes = match result.validate().and_then(|()| encode(&result)) {
                Ok(b) => b,
                Err(e) => {
                    tracing::error!("cannot encode eval result: {e}");
                    continue;
                }
            };
            if let Err(e) = TrafficClass::Control.apply(session.put(results_key.clone(), bytes)).await {
                tracing::warn!("publishing eval result failed: {e}");
            }
        }
    }
    drop(subscriber);
    Ok(())
}

/// The job's policy (fetched, verified, loaded; reused across jobs of one checkpoint) and what
/// its episodes run in (the job's simulator configuration, or the environment server), or why
/// they are not available.
async fn prepare(
    job: &EvalJob,
    fetcher: &CheckpointFetcher,
    svc: &EvalService,
    store: &Arc<CheckpointStore>,
    loaded: &mut Option<(CheckpointId, Policy)>,
    remote: Option<&Arc<Mutex<EnvClient>>>,
) -> std::result::Result<(Policy, World), String> {
    let world = match remote {
        Some(client) => World::Remote(client.clone()),
        None => {
            let sim: SimConfig =
                toml::from_str(&job.sim_config).map_err(|e| format!("the job's sim config does not parse: {e}"))?;
            sim.validate().map_err(|e| format!("the job's sim config is invalid: {e}"))?;
            World::Sim(Arc::new(sim))
        }
    };
    if let Some((id, policy)) = loaded.as_ref()
        && *id == job.checkpoint
    {
        return Ok((policy.clone(), world));
    }
    let outcome = fetcher
        .fetch(&job.checkpoint, &svc.trusted, store, |p| {
            tracing::debug!(done = p.bytes_done, total = p.bytes_total, "fetching checkpoint");
        })
        .await
        .map_err(|e| format!("fetching checkpoint {}: {e}", job.checkpoint))?;
    tracing::info!(
        checkpoint = %job.checkpoint,
        fetched = outcome.chunks_fetched,
        reused = outcome.chunks_reused,
        refetched = outcome.corrupt_chunks_refetched,
        "checkpoint verified"
    );
    let path = store.blob_path(&job.checkpoint).map_err(|e| e.to_string())?;
    let device = svc.device.clone();
    let policy = tokio::task::spawn_blocking(move || -> std::result::Result<Policy, String> {
        let blob = std::fs::read(&path).map_err(|e| format!("reading {}: {e}", path.display()))?;
        decode_policy_blob(&blob, &device).map(|(_, p)| p).map_err(|e| format!("loading the checkpoint: {e}"))
    })
    .await
    .map_err(|e| format!("loading task failed: {e}"))??;
    *loaded = Some((job.checkpoint.clone(), policy.clone()));
    Ok((policy, world))
}

/// A result that says the episode could not be run, and why.
fn errored_for(job: &EvalJob, spec: &EvalEpisodeSpec, worker: &WorkerId, reason: String) -> EvalResult {
    tracing::warn!(job = job.job, episode = spec.index, "episode not run: {reason}");
    let mut reason = reason;
    let mut cut = reason.len().min(navifleet_protocol::MAX_TEXT_LEN);
    while !reason.is_char_boundary(cut) {
        cut -= 1;
    }
    reason.truncate(cut);
    let mut result = blank_result(spec, &EpisodeParams::from_job(job, worker.clone()));
    result.termination = "error".into();
    result.error = Some(reason);
    result
}
