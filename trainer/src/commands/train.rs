//! `train`: one training run, from data workers over Zenoh (default) or local episode files.
//!
//! The run lives in `<out_dir>/<name>/`: `config.toml` (the effective config), `state/`
//! (resumable snapshots), `checkpoints/` (the signed store, served to the deployment),
//! `metrics.jsonl` + `metrics.csv`, `loss.png` + `lr.png`, and `eval/<id>/` reports.
//! `--resume` continues from the newest snapshot: the same batches, random draws and learning
//! rates as if the run had never stopped. SIGINT/SIGTERM save a snapshot and exit cleanly.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result, bail};
use navifleet_policy::device::DeviceSpec;
use navifleet_protocol::transfer::{CheckpointServer, CheckpointStore};
use navifleet_protocol::{CheckpointId, NetworkArgs, Role};
use navifleet_trainer::config::{DataSource, TrainerConfig};
use navifleet_trainer::loader::{DataMix, DistributedLoader, LocalLoader};
use navifleet_trainer::publish::Publisher;
use navifleet_trainer::report::diagnostics::HeldOutDiagnostics;
use navifleet_trainer::train::state::StateDir;
use navifleet_trainer::train::{BatchSource, RunEnd, Trainer};

use crate::host::RunHost;

/// Flags of `train`; each overrides the matching `trainer.toml` field.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// The run's trainer.toml (defaults: the `small` preset, data from workers).
    #[arg(long, env = "NAVIFLEET_TRAINER_CONFIG")]
    pub config: Option<PathBuf>,
    /// Continue the run from its newest snapshot.
    #[arg(long)]
    pub resume: bool,
    /// Run name (`run.name`).
    #[arg(long)]
    pub name: Option<String>,
    /// Parent folder of runs (`run.out_dir`).
    #[arg(long, env = "NAVIFLEET_RUNS")]
    pub out_dir: Option<PathBuf>,
    /// Compute device (`run.device`): flex, tch, tch-cuda:N, cuda:N.
    #[arg(long, env = "NAVIFLEET_DEVICE")]
    pub device: Option<String>,
    /// Train from these local episode folders instead of workers (`data.source = "local"`).
    #[arg(long = "local-data", value_name = "DIR")]
    pub local_data: Vec<PathBuf>,
    /// Policy-stage step cap (`train.max_steps`).
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Policy-stage epochs (`train.epochs`).
    #[arg(long)]
    pub epochs: Option<u64>,
    /// The signing key (`checkpoint.key`).
    #[arg(long, env = "NAVIFLEET_TRAINER_KEY")]
    pub key: Option<PathBuf>,
    /// Network flags (the trainer is the hub by default).
    #[command(flatten)]
    pub net: NetworkArgs,
}

/// Defaults < file < flags.
pub fn resolve(args: &TrainArgs) -> Result<TrainerConfig> {
    let mut cfg = match &args.config {
        Some(p) => TrainerConfig::load(p)?,
        None => TrainerConfig::default(),
    };
    if let Some(n) = &args.name {
        cfg.run.name = n.clone();
    }
    if let Some(d) = &args.out_dir {
        cfg.run.out_dir = d.clone();
    }
    if let Some(d) = &args.device {
        cfg.run.device = d.clone();
    }
    if !args.local_data.is_empty() {
        cfg.data.source = DataSource::Local;
        cfg.data.local = args.local_data.clone();
    }
    if args.max_steps.is_some() {
        cfg.train.max_steps = args.max_steps;
    }
    if let Some(e) = args.epochs {
        cfg.train.epochs = e;
    }
    if let Some(k) = &args.key {
        cfg.checkpoint.key = k.clone();
    }
    let base = cfg.network.clone().unwrap_or_else(|| navifleet_protocol::NetworkConfig::for_role(Role::Hub));
    cfg.network = Some(args.net.apply(base));
    cfg.validate()?;
    Ok(cfg)
}

/// Runs (or resumes) the training run.
pub fn run(args: &TrainArgs) -> Result<String> {
    let cfg = resolve(args)?;
    // A fine-tune's folder resumed as a plain run would lose its mix and frozen selection.
    if navifleet_trainer::finetune::FinetuneRecord::load(&cfg.run_dir())?.is_some() {
        bail!(
            "{} holds a fine-tune; continue it with `navifleet-trainer finetune --name {} --resume`",
            cfg.run_dir().display(),
            cfg.run.name
        );
    }
    Ok(execute(cfg, args, None)?.report)
}

/// What a finished (or stopped) run leaves: what to print, and the facts callers act on.
pub struct RunOutcome {
    /// The report `train` prints.
    pub report: String,
    /// The run folder.
    pub run_dir: PathBuf,
    /// The last checkpoint published, if any.
    pub last_checkpoint: Option<CheckpointId>,
    /// Whether the run reached its end (rather than being stopped by a signal).
    pub finished: bool,
}

/// What makes a run a fine-tune (see `commands::finetune`).
pub struct FinetunePlan {
    /// The starting checkpoint's blob, for a fresh run (a resumed one has its own state).
    pub blob: Option<Vec<u8>>,
    /// Its id: the parent of the run's first checkpoint.
    pub parent: CheckpointId,
    /// Fleet and base groups, weighted.
    pub mix: DataMix,
    /// The fleet episodes folder (read directly when training from local files).
    pub fleet_dir: PathBuf,
}

/// Runs (or resumes) a run of `cfg`, a fine-tune when `finetune` is given.
pub fn execute(cfg: TrainerConfig, args: &TrainArgs, finetune: Option<FinetunePlan>) -> Result<RunOutcome> {
    let run_dir = cfg.run_dir();
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let state = StateDir::open(&run_dir)?;
    let snapshot = state.load_latest()?;
    match (&snapshot, args.resume) {
        (Some(_), false) => {
            bail!("{} already holds a run; pass --resume to continue it, or choose another --name", run_dir.display())
        }
        (None, true) => tracing::warn!("--resume: no saved state in {}, starting fresh", run_dir.display()),
        _ => {}
    }
    navifleet_dataset::write_atomic(&run_dir.join("config.toml"), toml::to_string(&cfg)?.as_bytes())?;

    let device = cfg.run.device.parse::<DeviceSpec>()?.training_device()?;
    let mut trainer = match &snapshot {
        Some(s) => Trainer::resume(cfg.clone(), device, s)?,
        None => Trainer::new(cfg.clone(), device)?,
    };
    if snapshot.is_none()
        && let Some(FinetunePlan { blob: Some(blob), parent, .. }) = &finetune
    {
        trainer.init_from_blob(blob, parent.as_str())?;
        tracing::info!(parent = %parent, "fine-tuning from the checkpoint's weights");
    }
    let resume_step = snapshot.as_ref().map(|s| s.progress.global_step);
    if let Some(s) = &snapshot {
        tracing::info!(
            stage = s.progress.stage.name(),
            step = s.progress.global_step,
            epoch = s.progress.loader.epoch,
            cursor = s.progress.loader.cursor,
            "resuming"
        );
    }

    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let net = cfg.network.clone().unwrap_or_else(|| navifleet_protocol::NetworkConfig::for_role(Role::Hub));
    let keys = args.net.keys()?;
    let session = runtime.block_on(navifleet_protocol::open_session(&net)).context("opening the Zenoh session")?;
    let key = super::load_key(&cfg.checkpoint.key)?;
    tracing::info!(public_key = %key.public(), run = %run_dir.display(), "trainer starting");
    let store = Arc::new(CheckpointStore::open(cfg.store_dir())?);
    let server = runtime.block_on(CheckpointServer::start(&session, keys.clone(), store.clone()))?;
    let publisher = Publisher::new(
        store,
        key,
        Some((server, runtime.handle().clone())),
        cfg.checkpoint.chunk_size,
        cfg.checkpoint.keep_last,
    );

    let stop = Arc::new(AtomicBool::new(false));
    runtime.spawn(watch_signals(stop.clone()));

    let mix = finetune.as_ref().map(|f| f.mix.clone());
    let mut source: Box<dyn BatchSource> = match cfg.data.source {
        DataSource::Local => {
            let dataset = navifleet_dataset::DatasetConfig {
                sample: cfg.data.sample.clone(),
                seed: cfg.loader.seed,
                ..Default::default()
            };
            let mut dirs = cfg.data.local.clone();
            if let Some(f) = &finetune
                && f.fleet_dir.exists()
                && !dirs.contains(&f.fleet_dir)
            {
                dirs.push(f.fleet_dir.clone());
            }
            let mut local = LocalLoader::open(&dirs, dataset, cfg.loader.clone(), cfg.data.threads)?;
            if let Some(mix) = &mix {
                local.set_mix(mix);
                log_mix(&local.catalogue().mix_counts(), mix);
            }
            Box::new(local)
        }
        DataSource::Workers => {
            let _inside = runtime.enter();
            Box::new(DistributedLoader::start_mixed(
                session.clone(),
                keys.clone(),
                cfg.loader.clone(),
                &cfg.data.sample,
                mix,
            )?)
        }
    };
    let total = cfg.train.max_steps;
    let mut host = RunHost::new(
        cfg.clone(),
        run_dir.clone(),
        state,
        publisher,
        runtime.handle().clone(),
        Some((session.clone(), keys)),
        stop.clone(),
        resume_step,
        total,
    )?
    .with_diagnostics(
        HeldOutDiagnostics::open(&cfg, trainer.policy_config(), &run_dir, resume_step)?,
        trainer.plain_device().clone(),
    );
    let end = trainer.run(source.as_mut(), &mut host)?;
    let progress = trainer.progress().clone();
    if end == RunEnd::Finished
        && cfg.eval.at_end
        && let Some(id) = &progress.last_checkpoint
    {
        host.start_eval(CheckpointId::new(id.as_str())?)?;
    }
    host.finish()?;
    drop(source);
    let mut out = format!(
        "{} after {} steps ({} samples in the last stage); run folder {}\nlast checkpoint: {}",
        if end == RunEnd::Finished { "finished" } else { "stopped (resume with --resume)" },
        progress.global_step,
        progress.samples,
        run_dir.display(),
        progress.last_checkpoint.as_deref().unwrap_or("none")
    );
    for t in &host.eval_tables {
        out.push_str("\n\n");
        out.push_str(t);
    }
    drop(host);
    runtime.block_on(async { session.close().await.ok() });
    let last_checkpoint = progress.last_checkpoint.as_deref().map(CheckpointId::new).transpose()?;
    Ok(RunOutcome { report: out, run_dir, last_checkpoint, finished: end == RunEnd::Finished })
}

/// One log line per mix group: samples available and taken per epoch.
fn log_mix(counts: &[(u64, u64)], mix: &DataMix) {
    for (name, (available, taken)) in mix.names().iter().zip(counts) {
        tracing::info!(group = %name, available, per_epoch = taken, "fine-tune mix");
    }
}

/// Sets `stop` on SIGINT or SIGTERM: the loop then saves a snapshot and returns.
async fn watch_signals(stop: Arc<AtomicBool>) {
    use tokio::signal::unix::{SignalKind, signal};
    let (Ok(mut term), Ok(mut int)) = (signal(SignalKind::terminate()), signal(SignalKind::interrupt())) else {
        tracing::warn!("cannot watch SIGINT/SIGTERM");
        return;
    };
    tokio::select! {
        _ = term.recv() => {},
        _ = int.recv() => {},
    }
    tracing::info!("stop requested: saving the training state");
    stop.store(true, Ordering::Relaxed);
}
