//! `serve`: the worker's side of the training data plane (docs/data-plane.md, "Worker"). It
//! announces the episode files under its data directories as shards, builds exactly the
//! samples the trainer leases, and sends them in batches as far as the trainer's credit allows,
//! until SIGINT or SIGTERM.
//!
//! | file | concept |
//! |---|---|
//! | `mod.rs` | flags, the report, wiring: config → scan → runtime → session → serve |
//! | [`config`] | defaults < `--config` TOML < flags, validated |
//! | [`shards`] | scanning, hashing and indexing the episode files |
//! | [`leases`] | the lease table: grants, credits, revokes, the bounded queue (no I/O) |
//! | [`builder`] | the threads that build samples (JPEG decoding happens there, off the runtime) |
//! | [`net`] | the Zenoh side: token, announcements, subscribers, sender, heartbeat |
//!
//! With `--trusted-key`, the same process also runs evaluation jobs ([`crate::eval::net`]).

mod builder;
mod config;
mod leases;
mod net;
mod shards;

use std::fmt;
use std::path::PathBuf;

use anyhow::{Context, Result};
use navifleet_dataset::DatasetConfig;
use navifleet_protocol::NetworkArgs;
use tokio::signal::unix::{SignalKind, signal};

use config::ServeConfig;
use shards::{Catalogue, Fingerprint, HashCache};

/// Flags of `serve`; each overrides the `--config` file's value, which overrides the default.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// Serve config (TOML: top-level settings, `[sample]`, `[network]`; see worker/config/serve.toml).
    #[arg(long, value_name = "FILE", env = "NAVIFLEET_SERVE_CONFIG")]
    pub config: Option<PathBuf>,
    /// Data directory (or episode file), scanned recursively for `*.mcap`; repeatable or
    /// comma-separated. At least one, from here or the config file.
    #[arg(long = "data", value_name = "DIR", env = "NAVIFLEET_SERVE_DATA", value_delimiter = ',')]
    pub data: Vec<PathBuf>,
    /// Worker id (`[A-Za-z0-9_-]{1,64}`). Default: `<hostname>-<pid>`.
    #[arg(long, value_name = "ID", env = "NAVIFLEET_WORKER_ID")]
    pub id: Option<String>,
    /// Sample-building threads. Default: every core.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096), env = "NAVIFLEET_THREADS")]
    pub threads: Option<u32>,
    /// Shard announcement period, milliseconds. Default 1000.
    #[arg(long, value_name = "MS", env = "NAVIFLEET_SERVE_ANNOUNCE_INTERVAL_MS")]
    pub announce_interval_ms: Option<u64>,
    /// Heartbeat period, milliseconds. Default 250.
    #[arg(long, value_name = "MS", env = "NAVIFLEET_SERVE_HEARTBEAT_MS")]
    pub heartbeat_ms: Option<u64>,
    /// Samples being built or waiting for credit, at most. Default 256.
    #[arg(long, value_name = "N", env = "NAVIFLEET_SERVE_MAX_QUEUED_SAMPLES")]
    pub max_queued_samples: Option<usize>,
    /// Decoded-frame cache of the whole worker, MiB, split over the threads. Default 256.
    #[arg(long, value_name = "MIB", env = "NAVIFLEET_SERVE_FRAME_CACHE_MB")]
    pub frame_cache_mb: Option<usize>,
    /// Leases held at once (1..=256); more are refused as retryable. Default 64.
    #[arg(long, value_name = "N", env = "NAVIFLEET_SERVE_MAX_LEASES")]
    pub max_leases: Option<usize>,
    /// Poll the data directories every MS milliseconds and serve new episodes (e.g. ingested
    /// fleet episodes) without a restart; 0 = scan once.
    #[arg(long, value_name = "MS", env = "NAVIFLEET_SERVE_RESCAN_MS")]
    pub rescan_ms: Option<u64>,
    /// Stop when the process that started this one exits (for supervisors and test harnesses
    /// that may die without a chance to stop their children).
    #[arg(long, env = "NAVIFLEET_SERVE_EXIT_WITH_PARENT")]
    pub exit_with_parent: bool,
    /// Public key file of a trainer whose checkpoints this worker evaluates (repeatable). With
    /// at least one, the worker also runs evaluation jobs (`eval/workers/<id>`).
    #[arg(long = "trusted-key", value_name = "FILE", env = "NAVIFLEET_TRUSTED_KEYS", value_delimiter = ',')]
    pub trusted_keys: Vec<PathBuf>,
    /// Where evaluated checkpoints are cached (and served to peers from). Default
    /// `navifleet-checkpoints` in the working directory.
    #[arg(long, value_name = "DIR", env = "NAVIFLEET_CHECKPOINT_CACHE", default_value = "navifleet-checkpoints")]
    pub checkpoint_cache: PathBuf,
    /// Device evaluation rollouts run on: flex (CPU), tch, tch-cuda:N, cuda:N (cargo features).
    #[arg(long, value_name = "DEVICE", env = "NAVIFLEET_EVAL_DEVICE", default_value = "flex")]
    pub eval_device: String,
    /// Where evaluation episodes run: `sim` (the built-in simulator) or `zenoh` (an outside
    /// simulator serving the environment protocol; `[eval.zenoh]`). Default: the config's, else sim.
    #[arg(long, value_enum, value_name = "KIND", env = "NAVIFLEET_EVAL_ENVIRONMENT")]
    pub eval_environment: Option<config::EvalEnvironmentKind>,
    /// The environment server's id for `--eval-environment zenoh` (`[eval.zenoh] env`).
    #[arg(long, value_name = "ID", env = "NAVIFLEET_EVAL_ENV_ID")]
    pub eval_env_id: Option<String>,
    /// Network settings.
    #[command(flatten)]
    pub net: NetworkArgs,
}

/// What a serving run did, printed when it stops.
#[derive(Debug)]
pub struct ServeReport {
    /// The worker id.
    pub id: String,
    /// Shards served.
    pub shards: usize,
    /// What happened.
    served: net::Served,
}

impl fmt::Display for ServeReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let c = &self.served.counters;
        write!(
            f,
            "serve: worker {} stopped after {:.1} s; {} shards; {} leases ({} done, {} failed, {} revoked); \
             {} samples in {} batches; {} malformed messages dropped",
            self.id,
            self.served.uptime.as_secs_f64(),
            self.shards,
            c.leases_accepted,
            c.leases_done,
            c.leases_failed,
            c.leases_revoked,
            c.samples_sent,
            c.batches_sent,
            self.served.malformed
        )
    }
}

/// Runs `serve` until SIGINT or SIGTERM.
pub fn run(args: &ServeArgs) -> Result<ServeReport> {
    let config = ServeConfig::resolve(args)?;
    let eval = if args.trusted_keys.is_empty() {
        None
    } else {
        let trusted = navifleet_protocol::transfer::TrustedKeys::load(&args.trusted_keys, &[] as &[&str])
            .context("loading --trusted-key")?;
        let device = args.eval_device.parse::<navifleet_policy::device::DeviceSpec>()?.device()?;
        Some(crate::eval::net::EvalService {
            trusted,
            cache: args.checkpoint_cache.clone(),
            device,
            environment: config.eval_environment.clone(),
        })
    };
    // Zenoh runs its own runtimes; this one only drives the worker's few tasks.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("nf-serve")
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(serve(config, eval))
}

async fn serve(config: ServeConfig, eval: Option<crate::eval::net::EvalService>) -> Result<ServeReport> {
    // Registered before the (possibly long) scan, so a stop request during it is not lost.
    let shutdown = shutdown_signal(config.exit_with_parent)?;
    tokio::pin!(shutdown);
    let (mut fingerprint, (mut catalogue, mut cache)) = scan(&config, HashCache::default()).await?;
    let session = navifleet_protocol::open_session(&config.network).await.context("opening the Zenoh session")?;
    let evaluator = eval.map(|svc| {
        let (session, keys, id) = (session.clone(), config.keys.clone(), config.id.clone());
        tokio::spawn(async move {
            if let Err(e) = crate::eval::net::run(session, keys, id, svc).await {
                tracing::error!("evaluation service stopped: {e:#}");
            }
        })
    });
    let mut total: Option<net::Served> = None;
    let result = loop {
        let shards = catalogue.shards.len();
        let stop = async {
            tokio::select! {
                why = &mut shutdown => why,
                () = changed(&config, &fingerprint) => net::RESCAN,
            }
        };
        let served = match net::serve(&config, catalogue, &session, stop).await {
            Ok(s) => s,
            Err(e) => break Err(e),
        };
        let why = served.why;
        total = Some(match total.take() {
            None => served,
            Some(mut t) => {
                t.counters += served.counters;
                t.malformed += served.malformed;
                t.uptime += served.uptime;
                t.why = served.why;
                t
            }
        });
        if why != net::RESCAN {
            break Ok(shards);
        }
        match scan(&config, cache).await {
            Ok((f, (c, back))) => {
                (fingerprint, catalogue, cache) = (f, c, back);
            }
            Err(e) => break Err(e),
        }
    };
    if let Some(task) = evaluator {
        task.abort();
    }
    if let Err(e) = session.close().await {
        tracing::warn!("closing the session: {e}");
    }
    let shards = result?;
    let served = total.ok_or_else(|| anyhow::anyhow!("the worker never served"))?;
    Ok(ServeReport { id: config.id.to_string(), shards, served })
}

/// Lists and indexes the data directories on a blocking thread: the fingerprint taken before the
/// scan (so a file that lands during it is noticed by the next poll), the catalogue, and the
/// hash cache back.
async fn scan(config: &ServeConfig, mut cache: HashCache) -> Result<(Fingerprint, (Catalogue, HashCache))> {
    let dataset = DatasetConfig {
        sample: config.sample.clone(),
        frame_cache_bytes: config.frame_cache_bytes_per_thread,
        ..DatasetConfig::default()
    };
    let (data, threads, allow_empty) = (config.data.clone(), config.threads, config.rescan.is_some());
    let (fingerprint, catalogue) = tokio::task::spawn_blocking(move || -> Result<_> {
        let fingerprint = Fingerprint::of(&data)?;
        let catalogue = Catalogue::scan_cached(&data, dataset, threads, allow_empty, &mut cache)?;
        Ok((fingerprint, (catalogue, cache)))
    })
    .await
    .context("scanning the data directories")??;
    let c = &catalogue.0;
    tracing::info!(
        shards = c.shards.len(),
        samples = c.samples(),
        skipped = c.skipped,
        "indexed {}",
        config.data.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(", ")
    );
    Ok((fingerprint, catalogue))
}

/// Resolves once the data directories no longer match `seen` (polled every `config.rescan`);
/// never without rescanning. A listing error is logged and polled again.
async fn changed(config: &ServeConfig, seen: &Fingerprint) {
    let Some(period) = config.rescan else { return std::future::pending().await };
    let mut tick = tokio::time::interval_at(tokio::time::Instant::now() + period, period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let data = config.data.clone();
        match tokio::task::spawn_blocking(move || Fingerprint::of(&data)).await {
            Ok(Ok(now)) if now != *seen => {
                tracing::info!("the data directories changed: scanning them again");
                return;
            }
            Ok(Ok(_)) => {}
            Ok(Err(e)) => tracing::warn!("polling the data directories: {e:#}"),
            Err(e) => tracing::warn!("polling the data directories: {e}"),
        }
    }
}

/// Resolves on the first SIGINT or SIGTERM, naming it, or (with `watch_parent`) when the parent
/// process is gone (this process was re-parented).
fn shutdown_signal(watch_parent: bool) -> Result<impl std::future::Future<Output = &'static str>> {
    let mut term = signal(SignalKind::terminate()).context("installing the SIGTERM handler")?;
    let mut int = signal(SignalKind::interrupt()).context("installing the SIGINT handler")?;
    let parent = std::os::unix::process::parent_id();
    Ok(async move {
        let orphaned = async {
            if !watch_parent {
                return std::future::pending().await;
            }
            let mut tick = tokio::time::interval(std::time::Duration::from_millis(250));
            while std::os::unix::process::parent_id() == parent {
                tick.tick().await;
            }
        };
        tokio::select! {
            _ = term.recv() => "SIGTERM",
            _ = int.recv() => "SIGINT",
            () = orphaned => "the parent process exited",
        }
    })
}
