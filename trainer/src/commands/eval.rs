//! `eval`: evaluate a stored checkpoint on the deployment's workers now. The trainer process
//! serves the checkpoint (workers fetch and verify it), schedules the episodes, and writes the
//! report to `<run>/eval/<id>/` (or `--out`). With the signing key at hand, the summary is also
//! recorded in the checkpoint's manifest.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use navifleet_protocol::transfer::{CheckpointServer, CheckpointStore};
use navifleet_protocol::{CheckpointId, EvalOracle, NetworkArgs, Role};
use navifleet_trainer::config::TrainerConfig;
use navifleet_trainer::eval::{SchedulerConfig, plan, run_evaluations};
use navifleet_trainer::publish::Publisher;

use crate::evaluate;

/// Flags of `eval`; each overrides the matching `[eval]` field of `--config`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Checkpoint id (64 hex digits) or `latest` (the newest in the store).
    #[arg(long, default_value = "latest")]
    pub checkpoint: String,
    /// The run's trainer.toml: its `[eval]` section and checkpoint store.
    #[arg(long, env = "NAVIFLEET_TRAINER_CONFIG")]
    pub config: Option<PathBuf>,
    /// Checkpoint store (default: the config's).
    #[arg(long)]
    pub store: Option<PathBuf>,
    /// Sampler steps to evaluate, comma-separated (0 = the prior alone).
    #[arg(long, value_delimiter = ',')]
    pub k: Vec<u32>,
    /// Episodes per (scene, world, task).
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Scene families, comma-separated (indoor, outdoor).
    #[arg(long, value_delimiter = ',')]
    pub scenes: Vec<String>,
    /// Task kinds, comma-separated (basic, adaptation).
    #[arg(long, value_delimiter = ',')]
    pub tasks: Vec<String>,
    /// World seeds, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub world_seeds: Vec<u64>,
    /// Control-step cap per episode.
    #[arg(long)]
    pub max_steps: Option<u32>,
    /// Oracle evaluations beside the normal one, comma-separated: `true_localisation`,
    /// `expert_actions` (which part of the policy fails; `none` clears the config's list).
    #[arg(long, value_delimiter = ',', value_parser = parse_oracle)]
    pub oracle: Vec<EvalOracle>,
    /// Simulator config (TOML) the workers run with.
    #[arg(long)]
    pub sim_config: Option<PathBuf>,
    /// Report folder (default `<run>/eval/<id>/`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Signing key, to record the result in the manifest (default: the config's, if present).
    #[arg(long, env = "NAVIFLEET_TRAINER_KEY")]
    pub key: Option<PathBuf>,
    /// Network flags (hub by default: the workers connect here).
    #[command(flatten)]
    pub net: NetworkArgs,
}

/// An oracle by its config name (`none`, `true_localisation`, `expert_actions`).
fn parse_oracle(s: &str) -> std::result::Result<EvalOracle, String> {
    let s = s.trim();
    EvalOracle::ALL
        .into_iter()
        .find(|o| o.name() == s || (s == "true_localization" && *o == EvalOracle::TrueLocalisation))
        .ok_or_else(|| format!("unknown oracle {s:?} (expected none, true_localisation or expert_actions)"))
}

/// Runs the evaluation and prints the table.
pub fn run(args: &EvalArgs) -> Result<String> {
    let mut cfg = match &args.config {
        Some(p) => TrainerConfig::load(p)?,
        None => TrainerConfig::default(),
    };
    let e = &mut cfg.eval;
    if !args.k.is_empty() {
        e.source = args.k.contains(&0);
        e.k = args.k.iter().copied().filter(|&k| k > 0).collect();
    }
    if let Some(n) = args.episodes {
        e.episodes = n;
    }
    if !args.scenes.is_empty() {
        e.scenes = args.scenes.clone();
    }
    if !args.tasks.is_empty() {
        e.tasks = args.tasks.clone();
    }
    if !args.world_seeds.is_empty() {
        e.world_seeds = args.world_seeds.clone();
    }
    if let Some(m) = args.max_steps {
        e.max_steps = m;
    }
    if !args.oracle.is_empty() {
        e.oracle = args.oracle.iter().copied().filter(|o| *o != EvalOracle::None).collect();
    }
    if let Some(s) = &args.sim_config {
        e.sim_config = Some(s.clone());
    }
    if let Some(k) = &args.key {
        cfg.checkpoint.key = k.clone();
    }
    cfg.validate()?;
    let store = Arc::new(CheckpointStore::open(args.store.clone().unwrap_or_else(|| cfg.store_dir()))?);
    let manifest = if args.checkpoint == "latest" {
        store.list()?.pop().context("the checkpoint store is empty")?
    } else {
        store.manifest(&CheckpointId::new(args.checkpoint.as_str())?)?
    };
    let id = manifest.content.id.clone();
    let sim_config = cfg.sim_config_text()?;
    let requests = plan(&cfg.eval, &id, manifest.content.prior, &sim_config, rand::random::<u64>() >> 8);
    let total: usize = requests.iter().map(|r| r.episodes.len()).sum();
    if total == 0 {
        bail!("the evaluation has no episodes");
    }

    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let net =
        args.net.apply(cfg.network.clone().unwrap_or_else(|| navifleet_protocol::NetworkConfig::for_role(Role::Hub)));
    let keys = args.net.keys()?;
    let session = runtime.block_on(navifleet_protocol::open_session(&net)).context("opening the Zenoh session")?;
    let server = runtime.block_on(CheckpointServer::start(&session, keys.clone(), store.clone()))?;
    let sched = SchedulerConfig {
        episode_deadline: Duration::from_millis(cfg.eval.episode_deadline_ms),
        timeout: Duration::from_secs(cfg.eval.timeout_s),
        ..SchedulerConfig::default()
    };
    let bar = ProgressBar::with_draw_target(Some(total as u64), ProgressDrawTarget::stderr());
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} episodes")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    tracing::info!(checkpoint = %id, episodes = total, "evaluating");
    let outcome = runtime
        .block_on(run_evaluations(&session, &keys, &requests, &sched, |done, _| bar.set_position(done as u64)))?;
    bar.finish_and_clear();
    let mut publisher = match super::load_key(&cfg.checkpoint.key) {
        Ok(key) => Some(Publisher::new(
            store,
            key,
            Some((server, runtime.handle().clone())),
            cfg.checkpoint.chunk_size,
            usize::MAX,
        )),
        Err(e) => {
            tracing::warn!("not recording the result in the manifest: {e:#}");
            None
        }
    };
    let dir = args.out.clone().unwrap_or_else(|| evaluate::report_dir(&cfg.run_dir(), &id));
    let ddpm = evaluate::is_ddpm(&manifest.content.model_config_json);
    let table = evaluate::write_report(&outcome, &requests, ddpm, &dir, cfg.eval.trajectories, publisher.as_mut())?;
    drop(publisher);
    runtime.block_on(async { session.close().await.ok() });
    Ok(format!("{table}\nreport: {}", dir.display()))
}
