//! The effective settings of `serve`: built-in defaults, then the optional TOML file (`--config`),
//! then the flags, each layer overriding the one before; validated once, before anything starts.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use navifleet_dataset::SampleConfig;
use navifleet_protocol::messages::sample::{MAX_FRAMES, MAX_IMAGE_SIDE, MAX_WAYPOINTS};
use navifleet_protocol::{EnvClientConfig, Keys, NetworkConfig, Role, WorkerId};
use serde::Deserialize;

use super::ServeArgs;
use crate::eval::net::EvalEnvironment;
use crate::pool;

/// Default period of the full shard announcement, milliseconds.
pub const DEFAULT_ANNOUNCE_INTERVAL_MS: u64 = 1000;
/// Default heartbeat (`WorkerProgress`) period, milliseconds.
pub const DEFAULT_HEARTBEAT_MS: u64 = 250;
/// Default bound on samples being built or waiting for credit.
pub const DEFAULT_MAX_QUEUED_SAMPLES: usize = 256;
/// Default decoded-frame cache of the whole worker, MiB (split evenly over the build threads).
pub const DEFAULT_FRAME_CACHE_MB: usize = 256;
/// Default cap on leases held at once; a grant beyond it is refused as retryable.
pub const DEFAULT_MAX_LEASES: usize = 64;

/// The `--config` file. Every field is optional; unknown fields are errors, so a typo is not
/// silently ignored. Relative `data` paths are taken relative to the file's folder.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServeFile {
    /// Data directories (or episode files), scanned recursively for `*.mcap`.
    pub data: Vec<PathBuf>,
    /// Worker id (`[A-Za-z0-9_-]{1,64}`).
    pub id: Option<String>,
    /// Announcement period, milliseconds.
    pub announce_interval_ms: Option<u64>,
    /// Heartbeat period, milliseconds.
    pub heartbeat_ms: Option<u64>,
    /// Samples being built or waiting for credit, at most.
    pub max_queued_samples: Option<usize>,
    /// Sample-building threads.
    pub threads: Option<usize>,
    /// Decoded-frame cache of the whole worker, MiB.
    pub frame_cache_mb: Option<usize>,
    /// Leases held at once, at most.
    pub max_leases: Option<usize>,
    /// Poll the data directories this often (ms) and serve new or changed episodes without a
    /// restart; 0 or absent = scan once at start.
    pub rescan_ms: Option<u64>,
    /// How samples are built; must match the trainer's (the announcement carries its digest).
    pub sample: SampleConfig,
    /// Where evaluation episodes run (`[eval]`).
    pub eval: EvalFile,
    /// The Zenoh session (mode, endpoints, lease, TLS/ACL file).
    pub network: Option<NetworkConfig>,
}

/// Where evaluation episodes run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum EvalEnvironmentKind {
    /// The built-in simulator, with each job's simulator config.
    #[default]
    Sim,
    /// An environment server on the deployment's network (`[eval.zenoh]`, `--eval-env-id`).
    Zenoh,
}

/// `[eval]` of the serve config.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalFile {
    /// `sim` (default) or `zenoh`.
    pub environment: EvalEnvironmentKind,
    /// The environment server and the client's patience, for `environment = "zenoh"`.
    pub zenoh: EnvClientConfig,
}

impl ServeFile {
    /// Reads and parses `path`, making relative data paths relative to its folder.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading serve config {}", path.display()))?;
        let mut file: ServeFile =
            toml::from_str(&text).with_context(|| format!("parsing serve config {}", path.display()))?;
        let base = path.parent().unwrap_or_else(|| Path::new("."));
        for d in &mut file.data {
            if d.is_relative() {
                *d = base.join(&*d);
            }
        }
        Ok(file)
    }
}

/// Everything `serve` runs with, after defaults, file and flags were merged.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeConfig {
    /// Data directories (or files) to serve.
    pub data: Vec<PathBuf>,
    /// This worker's id: its liveliness token and every per-worker key.
    pub id: WorkerId,
    /// The deployment's key space.
    pub keys: Keys,
    /// Announcement period.
    pub announce_interval: Duration,
    /// Heartbeat period.
    pub heartbeat: Duration,
    /// Samples being built or waiting for credit, at most (bounds the worker's memory).
    pub max_queued_samples: usize,
    /// Sample-building threads (each with its own dataset handle and frame cache).
    pub threads: usize,
    /// Decoded-frame cache per build thread, bytes.
    pub frame_cache_bytes_per_thread: usize,
    /// Leases held at once, at most.
    pub max_leases: usize,
    /// Poll period of the data directories; `None` scans once. With it, an empty directory is
    /// served (as no shards) until episodes arrive.
    pub rescan: Option<Duration>,
    /// How samples are built.
    pub sample: SampleConfig,
    /// Where evaluation episodes run.
    pub eval_environment: EvalEnvironment,
    /// The Zenoh session.
    pub network: NetworkConfig,
    /// Stop when the parent process exits (`--exit-with-parent`; flag only).
    pub exit_with_parent: bool,
}

impl ServeConfig {
    /// Defaults < file (`--config`) < flags, validated.
    pub fn resolve(args: &ServeArgs) -> Result<Self> {
        let file = match &args.config {
            Some(path) => ServeFile::load(path)?,
            None => ServeFile::default(),
        };
        let data = if args.data.is_empty() { file.data.clone() } else { args.data.clone() };
        let id = match args.id.as_ref().or(file.id.as_ref()) {
            Some(id) => WorkerId::new(id.as_str()).context("invalid worker id (--id)")?,
            None => default_worker_id()?,
        };
        let threads = args.threads.map(|t| t as usize).or(file.threads).unwrap_or_else(pool::default_threads);
        let frame_cache_mb = args.frame_cache_mb.or(file.frame_cache_mb).unwrap_or(DEFAULT_FRAME_CACHE_MB);
        let network = args.net.apply(file.network.clone().unwrap_or_else(|| NetworkConfig::for_role(Role::Member)));
        let eval_environment = match args.eval_environment.unwrap_or(file.eval.environment) {
            EvalEnvironmentKind::Sim => EvalEnvironment::Sim,
            EvalEnvironmentKind::Zenoh => {
                let mut client = file.eval.zenoh.clone();
                if let Some(id) = &args.eval_env_id {
                    client.env = id.clone();
                }
                EvalEnvironment::Zenoh(client)
            }
        };
        let config = ServeConfig {
            data,
            id,
            keys: args.net.keys().context("invalid --deployment")?,
            announce_interval: Duration::from_millis(
                args.announce_interval_ms.or(file.announce_interval_ms).unwrap_or(DEFAULT_ANNOUNCE_INTERVAL_MS),
            ),
            heartbeat: Duration::from_millis(args.heartbeat_ms.or(file.heartbeat_ms).unwrap_or(DEFAULT_HEARTBEAT_MS)),
            max_queued_samples: args
                .max_queued_samples
                .or(file.max_queued_samples)
                .unwrap_or(DEFAULT_MAX_QUEUED_SAMPLES),
            threads,
            frame_cache_bytes_per_thread: frame_cache_mb.saturating_mul(1 << 20) / threads.max(1),
            max_leases: args.max_leases.or(file.max_leases).unwrap_or(DEFAULT_MAX_LEASES),
            rescan: args.rescan_ms.or(file.rescan_ms).filter(|&ms| ms > 0).map(Duration::from_millis),
            sample: file.sample,
            eval_environment,
            network,
            exit_with_parent: args.exit_with_parent,
        };
        config.validate()?;
        Ok(config)
    }

    /// Names the first bad setting.
    pub fn validate(&self) -> Result<()> {
        if self.data.is_empty() {
            bail!("no data directory: pass --data DIR (or `data = [...]` in --config)");
        }
        let ms = |d: Duration| d.as_millis();
        if !(10..=3_600_000).contains(&ms(self.announce_interval)) {
            bail!("announce_interval_ms is {}, must be 10..=3600000", ms(self.announce_interval));
        }
        if !(10..=60_000).contains(&ms(self.heartbeat)) {
            bail!("heartbeat_ms is {}, must be 10..=60000", ms(self.heartbeat));
        }
        if !(1..=65_536).contains(&self.max_queued_samples) {
            bail!("max_queued_samples is {}, must be 1..=65536", self.max_queued_samples);
        }
        if !(1..=4096).contains(&self.threads) {
            bail!("threads is {}, must be 1..=4096", self.threads);
        }
        // Every held lease is listed in each heartbeat (a control message of at most 64 KiB) and
        // may hold up to 2^18 indices (1 MiB): the cap bounds both.
        if !(1..=256).contains(&self.max_leases) {
            bail!("max_leases is {}, must be 1..=256", self.max_leases);
        }
        if let Some(r) = self.rescan
            && !(100..=86_400_000).contains(&ms(r))
        {
            bail!("rescan_ms is {}, must be 0 (off) or 100..=86400000", ms(r));
        }
        self.sample.validate().context("invalid [sample] settings")?;
        // The wire format bounds what a sample may hold; refuse at start what could never be sent.
        let s = &self.sample;
        if s.context_size + 1 > usize::from(MAX_FRAMES) {
            bail!("[sample] context_size is {}, the wire format carries at most {} frames", s.context_size, MAX_FRAMES);
        }
        if s.len_traj_pred > usize::from(MAX_WAYPOINTS) {
            bail!("[sample] len_traj_pred is {}, the wire format carries at most {MAX_WAYPOINTS}", s.len_traj_pred);
        }
        let side = u32::from(MAX_IMAGE_SIDE);
        if s.image_size.width > side || s.image_size.height > side {
            bail!("[sample] image_size is over the wire format's {side} pixels per side");
        }
        if let EvalEnvironment::Zenoh(client) = &self.eval_environment {
            client.validate().context("invalid [eval.zenoh] settings (--eval-env-id)")?;
        }
        self.network.validate().context("invalid network settings")?;
        Ok(())
    }
}

/// `<hostname>-<pid>`, reduced to the characters a worker id allows: unique per process on a
/// host, and readable in the trainer's logs.
pub fn default_worker_id() -> Result<WorkerId> {
    let host = ["/proc/sys/kernel/hostname", "/etc/hostname"]
        .iter()
        .find_map(|p| std::fs::read_to_string(p).ok())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_default();
    let id = sanitise_id(host.trim(), std::process::id());
    WorkerId::new(id).context("deriving a worker id from the hostname; pass --id")
}

/// `host` with every character outside `[A-Za-z0-9_-]` replaced by `-`, cut so that
/// `<host>-<pid>` fits the 64-character id limit; `worker` when nothing is left.
pub fn sanitise_id(host: &str, pid: u32) -> String {
    let suffix = format!("-{pid}");
    let keep = navifleet_protocol::ids::MAX_SEGMENT_LEN - suffix.len();
    let mut clean: String = host
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '_' || c == '-' { c } else { '-' })
        .take(keep)
        .collect();
    if clean.trim_matches('-').is_empty() {
        clean = "worker".to_owned();
    }
    clean + &suffix
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use clap::Parser;

    use super::*;

    /// The documented example config: every key it shows must load and mean the defaults.
    const EXAMPLE: &str = include_str!("../../config/serve.toml");

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        serve: ServeArgs,
    }

    fn args(extra: &[&str]) -> ServeArgs {
        Cli::try_parse_from(std::iter::once("serve").chain(extra.iter().copied())).unwrap().serve
    }

    #[test]
    fn ids_are_sanitised_and_bounded() {
        assert_eq!(sanitise_id("gpu.lab.example", 42), "gpu-lab-example-42");
        assert_eq!(sanitise_id("", 7), "worker-7");
        let long = sanitise_id(&"h".repeat(200), u32::MAX);
        assert_eq!(long.len(), 64);
        assert!(WorkerId::new(long).is_ok());
        assert!(default_worker_id().is_ok());
    }

    #[test]
    fn the_example_file_is_the_defaults() {
        let file: ServeFile = toml::from_str(EXAMPLE).unwrap();
        assert_eq!(file.announce_interval_ms, Some(DEFAULT_ANNOUNCE_INTERVAL_MS));
        assert_eq!(file.heartbeat_ms, Some(DEFAULT_HEARTBEAT_MS));
        assert_eq!(file.max_queued_samples, Some(DEFAULT_MAX_QUEUED_SAMPLES));
        assert_eq!(file.frame_cache_mb, Some(DEFAULT_FRAME_CACHE_MB));
        assert_eq!(file.max_leases, Some(DEFAULT_MAX_LEASES));
        assert_eq!(file.sample, SampleConfig::default());
        assert_eq!(file.eval, EvalFile::default());
        assert_eq!(file.network, Some(NetworkConfig::for_role(Role::Member)));
    }

    #[test]
    fn flags_override_the_file_which_overrides_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("serve.toml");
        std::fs::write(
            &path,
            "data = [\"eps\"]\nheartbeat_ms = 100\nthreads = 3\n[sample]\ncontext_size = 2\n\
             [network]\nlease_ms = 5000\n",
        )
        .unwrap();
        let p = path.to_str().unwrap();
        let c = ServeConfig::resolve(&args(&["--config", p, "--id", "w1"])).unwrap();
        assert_eq!(c.data, [dir.path().join("eps")]);
        assert_eq!(c.heartbeat, Duration::from_millis(100));
        assert_eq!(c.announce_interval, Duration::from_millis(DEFAULT_ANNOUNCE_INTERVAL_MS));
        assert_eq!(c.threads, 3);
        assert_eq!(c.sample.context_size, 2);
        assert_eq!(c.network.lease_ms, 5000);
        assert_eq!(c.network.connect, NetworkConfig::for_role(Role::Member).connect);

        let c = ServeConfig::resolve(&args(&[
            "--config",
            p,
            "--id",
            "w1",
            "--data",
            "/srv/a",
            "--heartbeat-ms",
            "50",
            "--threads",
            "1",
            "--connect",
            "tcp/10.0.0.1:7447",
        ]))
        .unwrap();
        assert_eq!(c.data, [PathBuf::from("/srv/a")]);
        assert_eq!(c.heartbeat, Duration::from_millis(50));
        assert_eq!(c.threads, 1);
        assert_eq!(c.frame_cache_bytes_per_thread, DEFAULT_FRAME_CACHE_MB << 20);
        assert_eq!(c.network.connect, ["tcp/10.0.0.1:7447"]);
        assert_eq!(c.network.lease_ms, 5000, "the file's network settings stay under the flags");
    }

    #[test]
    fn the_eval_environment_comes_from_the_file_and_the_flags() {
        let c = ServeConfig::resolve(&args(&["--data", "d", "--id", "w"])).unwrap();
        assert_eq!(c.eval_environment, EvalEnvironment::Sim);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("serve.toml");
        std::fs::write(&path, "[eval]\nenvironment = \"zenoh\"\n[eval.zenoh]\nenv = \"habitat\"\nattempts = 5\n")
            .unwrap();
        let p = path.to_str().unwrap();
        let c = ServeConfig::resolve(&args(&["--data", "d", "--id", "w", "--config", p])).unwrap();
        let want = EnvClientConfig { env: "habitat".into(), attempts: 5, ..EnvClientConfig::default() };
        assert_eq!(c.eval_environment, EvalEnvironment::Zenoh(want.clone()));
        let c = ServeConfig::resolve(&args(&["--data", "d", "--id", "w", "--config", p, "--eval-env-id", "isaac"]))
            .unwrap();
        assert_eq!(c.eval_environment, EvalEnvironment::Zenoh(EnvClientConfig { env: "isaac".into(), ..want }));
        let c = ServeConfig::resolve(&args(&["--data", "d", "--id", "w", "--config", p, "--eval-environment", "sim"]))
            .unwrap();
        assert_eq!(c.eval_environment, EvalEnvironment::Sim);
        let bad = ["--data", "d", "--id", "w", "--eval-environment", "zenoh", "--eval-env-id", "a/b"];
        assert!(format!("{:#}", ServeConfig::resolve(&args(&bad)).unwrap_err()).contains("[eval.zenoh]"));
    }

    #[test]
    fn bad_settings_are_named() {
        let err = |a: &[&str]| format!("{:#}", ServeConfig::resolve(&args(a)).unwrap_err());
        assert!(err(&["--id", "w"]).contains("--data"));
        assert!(err(&["--data", "d", "--id", "a/b"]).contains("worker id"));
        assert!(err(&["--data", "d", "--id", "w", "--heartbeat-ms", "1"]).contains("heartbeat_ms"));
        assert!(err(&["--data", "d", "--id", "w", "--max-queued-samples", "0"]).contains("max_queued_samples"));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.toml");
        std::fs::write(&path, "[sample]\ncontext_size = 20\n").unwrap();
        assert!(err(&["--data", "d", "--id", "w", "--config", path.to_str().unwrap()]).contains("context_size"));
        std::fs::write(&path, "heartbeat = 3\n").unwrap();
        assert!(err(&["--data", "d", "--config", path.to_str().unwrap()]).contains("unknown field"));
    }
}
