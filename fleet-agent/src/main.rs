//! `navifleet-agent`: what runs on each robot.
//!
//! | command | does |
//! |---|---|
//! | `run` | drives the robot (the built-in simulator, a ROS 2 robot or an outside simulator) with the rollout controller's checkpoint, records and uploads episodes, until SIGINT/SIGTERM or `--episodes N` |
//! | `config` | prints the effective configuration (defaults < `--config` file < flags / env) and exits |
//! | `topomap record` | saves a route's topological map (`0.png … N.png`) from a ROS 2 robot's camera while it is driven |
//!
//! This file parses, sets up logging and the resources (session, spool, uploader, environment)
//! and calls `navifleet_agent::agent::run`; the behaviour lives in the library. Logs go to
//! stderr, the final report to stdout. Exit status 0 on success (also after SIGINT/SIGTERM), 1
//! with one `error:` line on failure.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use navifleet_agent::agent::{AgentParts, run};
use navifleet_agent::config::{AgentConfig, EnvironmentKind};
use navifleet_agent::environment::Environment;
use navifleet_agent::ros2env::Ros2Environment;
use navifleet_agent::ros2env::record::RecordSettings;
use navifleet_agent::simenv::SimEnvironment;
use navifleet_agent::spool::Spool;
use navifleet_agent::upload::Uploader;
use navifleet_agent::zenohenv::ZenohEnvironment;
use navifleet_protocol::{NetworkArgs, Role};
use tracing_subscriber::EnvFilter;

/// The command line.
#[derive(Debug, Parser)]
#[command(name = "navifleet-agent", version, about = "navifleet fleet agent: runs the desired checkpoint on a robot")]
struct Cli {
    /// Log filter (e.g. `debug`, `navifleet_agent=trace`); overrides RUST_LOG. Default `info`.
    #[arg(long, global = true, env = "NAVIFLEET_LOG_LEVEL")]
    log_level: Option<String>,
    /// What to do.
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the agent until SIGINT/SIGTERM (or `--episodes N`).
    Run(Box<AgentArgs>),
    /// Print the effective configuration as TOML and exit.
    Config(Box<AgentArgs>),
    /// Topological maps for `environment.kind = "ros2"`.
    #[command(subcommand)]
    Topomap(TopomapCommand),
}

#[derive(Debug, Subcommand)]
enum TopomapCommand {
    /// Record a route's map from the robot's camera while it is driven (joystick, teleop): one
    /// node every `--every-m` metres or `--every-s` seconds, until SIGINT/SIGTERM.
    Record(Box<RecordArgs>),
}

/// Flags of `topomap record` (plus those of `run`, for the robot's `[environment.ros2]`).
#[derive(Debug, Clone, clap::Args)]
struct RecordArgs {
    /// The map folder to create (it must not hold a map yet).
    #[arg(long)]
    out: PathBuf,
    /// A node every this many metres driven (0: off).
    #[arg(long, default_value_t = 1.0)]
    every_m: f64,
    /// A node every this many seconds (0: off).
    #[arg(long, default_value_t = 0.0)]
    every_s: f64,
    /// Stop after this many nodes.
    #[arg(long, default_value_t = 1000)]
    max_nodes: usize,
    /// Stop after this many seconds (default: at SIGINT/SIGTERM).
    #[arg(long)]
    duration_s: Option<f64>,
    /// The agent's configuration and flags.
    #[command(flatten)]
    agent: AgentArgs,
}

/// Flags of `run` / `config`; each overrides the matching `agent.toml` field.
#[derive(Debug, Clone, clap::Args)]
struct AgentArgs {
    /// The agent.toml (defaults: see fleet-agent/config/agent.toml).
    #[arg(long, env = "NAVIFLEET_AGENT_CONFIG")]
    config: Option<PathBuf>,
    /// Robot id (`agent.robot`).
    #[arg(long, env = "NAVIFLEET_AGENT_ROBOT")]
    robot: Option<String>,
    /// Groups, repeatable or comma-separated (`agent.groups`).
    #[arg(long = "group", env = "NAVIFLEET_AGENT_GROUPS", value_delimiter = ',')]
    groups: Vec<String>,
    /// Trusted trainer public key files, repeatable (`checkpoints.trusted_keys`).
    #[arg(long = "trusted-key", env = "NAVIFLEET_AGENT_TRUSTED_KEYS", value_delimiter = ',')]
    trusted_keys: Vec<PathBuf>,
    /// Inference device (`agent.device`): flex, tch, tch-cuda:N, cuda:N.
    #[arg(long, env = "NAVIFLEET_AGENT_DEVICE")]
    device: Option<String>,
    /// Checkpoint cache folder (`checkpoints.cache_dir`).
    #[arg(long, env = "NAVIFLEET_AGENT_CACHE_DIR")]
    cache_dir: Option<PathBuf>,
    /// State file (`checkpoints.state_file`).
    #[arg(long, env = "NAVIFLEET_AGENT_STATE_FILE")]
    state_file: Option<PathBuf>,
    /// Episode spool folder (`spool.dir`).
    #[arg(long, env = "NAVIFLEET_AGENT_SPOOL_DIR")]
    spool_dir: Option<PathBuf>,
    /// Spool size limit in bytes (`spool.limit_bytes`).
    #[arg(long, env = "NAVIFLEET_AGENT_SPOOL_LIMIT_BYTES")]
    spool_limit_bytes: Option<u64>,
    /// Inference budget per tick, ms (`control.latency_budget_ms`).
    #[arg(long, env = "NAVIFLEET_AGENT_LATENCY_BUDGET_MS")]
    latency_budget_ms: Option<u64>,
    /// Pace simulated ticks by the wall clock (`environment.sim.realtime`).
    #[arg(long, env = "NAVIFLEET_AGENT_REALTIME")]
    realtime: Option<bool>,
    /// Simulate the HG-DAgger operator (`environment.sim.operator.enabled`).
    #[arg(long, env = "NAVIFLEET_AGENT_OPERATOR")]
    operator: Option<bool>,
    /// The environment (`environment.kind`): `sim`, `ros2` or `zenoh`.
    #[arg(long, env = "NAVIFLEET_AGENT_ENVIRONMENT")]
    environment: Option<String>,
    /// The environment server's id for `--environment zenoh` (`environment.zenoh.env`).
    #[arg(long, env = "NAVIFLEET_AGENT_ENV_ID")]
    env_id: Option<String>,
    /// The robot's rmw_zenoh router (`environment.ros2.router`).
    #[arg(long, env = "NAVIFLEET_AGENT_ROS_ROUTER")]
    ros_router: Option<String>,
    /// ROS domain id (`environment.ros2.domain_id`); ROS_DOMAIN_ID is read too.
    #[arg(long, env = "ROS_DOMAIN_ID")]
    ros_domain_id: Option<u32>,
    /// The node's namespace (`environment.ros2.namespace`).
    #[arg(long, env = "NAVIFLEET_AGENT_ROS_NAMESPACE")]
    ros_namespace: Option<String>,
    /// The route's topological map folder (`environment.ros2.topomap`).
    #[arg(long, env = "NAVIFLEET_AGENT_TOPOMAP")]
    topomap: Option<PathBuf>,
    /// Do not record episodes (`recording.enabled = false`).
    #[arg(long, env = "NAVIFLEET_AGENT_NO_RECORD")]
    no_record: bool,
    /// Stop after N episodes (0: run until SIGINT/SIGTERM).
    #[arg(long, default_value_t = 0, env = "NAVIFLEET_AGENT_EPISODES")]
    episodes: u64,
    /// Stop (as on SIGTERM) when the parent process exits: for a supervisor that starts agents
    /// as its children, such as `navifleet-trainer demo`.
    #[arg(long)]
    exit_with_parent: bool,
    /// Network flags (the agent is a member by default: it connects to the hub).
    #[command(flatten)]
    net: NetworkArgs,
}

/// Defaults < file < flags.
fn resolve(args: &AgentArgs) -> Result<AgentConfig> {
    let mut cfg = match &args.config {
        Some(p) => AgentConfig::load(p)?,
        None => AgentConfig::default(),
    };
    let set = |target: &mut PathBuf, v: &Option<PathBuf>| {
        if let Some(v) = v {
            *target = v.clone();
        }
    };
    if let Some(r) = &args.robot {
        cfg.agent.robot = r.clone();
    }
    if !args.groups.is_empty() {
        cfg.agent.groups = args.groups.clone();
    }
    if !args.trusted_keys.is_empty() {
        cfg.checkpoints.trusted_keys = args.trusted_keys.clone();
    }
    if let Some(d) = &args.device {
        cfg.agent.device = d.clone();
    }
    set(&mut cfg.checkpoints.cache_dir, &args.cache_dir);
    set(&mut cfg.checkpoints.state_file, &args.state_file);
    set(&mut cfg.spool.dir, &args.spool_dir);
    if let Some(l) = args.spool_limit_bytes {
        cfg.spool.limit_bytes = l;
    }
    if args.latency_budget_ms.is_some() {
        cfg.control.latency_budget_ms = args.latency_budget_ms;
    }
    if let Some(r) = args.realtime {
        cfg.environment.sim.realtime = r;
    }
    if let Some(o) = args.operator {
        cfg.environment.sim.operator.enabled = o;
    }
    if args.no_record {
        cfg.recording.enabled = false;
    }
    if let Some(e) = &args.environment {
        cfg.environment.kind = match e.as_str() {
            "sim" => EnvironmentKind::Sim,
            "ros2" => EnvironmentKind::Ros2,
            "zenoh" => EnvironmentKind::Zenoh,
            other => anyhow::bail!("--environment {other:?}: expected sim, ros2 or zenoh"),
        };
    }
    if let Some(id) = &args.env_id {
        cfg.environment.zenoh.env = id.clone();
    }
    let ros = &mut cfg.environment.ros2;
    if let Some(r) = &args.ros_router {
        ros.router = r.clone();
    }
    if let Some(d) = args.ros_domain_id {
        ros.domain_id = d;
    }
    if let Some(n) = &args.ros_namespace {
        ros.namespace = n.clone();
    }
    set(&mut ros.topomap, &args.topomap);
    let base = cfg.network.clone().unwrap_or_else(|| navifleet_protocol::NetworkConfig::for_role(Role::Member));
    cfg.network = Some(args.net.apply(base));
    cfg.validate()?;
    Ok(cfg)
}

fn init_logging(level: Option<&str>) -> Result<()> {
    let filter = match level {
        Some(l) => EnvFilter::try_new(l).with_context(|| format!("invalid --log-level {l:?}"))?,
        None => EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
    };
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init()
        .map_err(|e| anyhow::anyhow!("setting up logging: {e}"))
}

/// The error and its causes on one line (a cause the line already ends with is left out).
fn one_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if !line.ends_with(&text) {
            if !line.is_empty() {
                line.push_str(": ");
            }
            line.push_str(&text);
        }
    }
    line.replace('\n', " ")
}

/// Resolves on SIGINT or SIGTERM, or with `watch_parent` when the parent process exits.
async fn signals(watch_parent: bool) {
    use tokio::signal::unix::{SignalKind, signal};
    let (Ok(mut term), Ok(mut int)) = (signal(SignalKind::terminate()), signal(SignalKind::interrupt())) else {
        tracing::warn!("cannot watch SIGINT/SIGTERM");
        return std::future::pending().await;
    };
    let parent = std::os::unix::process::parent_id();
    let orphaned = async {
        if !watch_parent {
            return std::future::pending().await;
        }
        let mut tick = tokio::time::interval(Duration::from_millis(250));
        while std::os::unix::process::parent_id() == parent {
            tick.tick().await;
        }
    };
    tokio::select! {
        _ = term.recv() => tracing::info!("SIGTERM"),
        _ = int.recv() => tracing::info!("SIGINT"),
        () = orphaned => tracing::info!("the parent process exited"),
    }
}

/// `run`: sets up the resources and runs the agent.
fn run_agent(args: &AgentArgs) -> Result<String> {
    let cfg = resolve(args)?;
    // Refuse to start without a trust anchor before anything touches the network.
    cfg.trusted_keys().context("loading the trusted trainer keys")?;
    let keys = args.net.keys()?;
    let robot = cfg.robot_id()?;
    // An outside simulator is reached over the deployment's session, so it is set up once the
    // session is open.
    let local: Option<Box<dyn Environment>> = match cfg.environment.kind {
        EnvironmentKind::Sim => Some(Box::new(SimEnvironment::new(&cfg.environment.sim, cfg.control.rate_hz)?)),
        EnvironmentKind::Ros2 => Some(Box::new(
            Ros2Environment::new(&cfg.environment.ros2, cfg.control.rate_hz)
                .context("joining the robot's ROS 2 graph")?,
        )),
        EnvironmentKind::Zenoh => None,
    };
    let spool = if cfg.recording.enabled {
        Some(Spool::open(&cfg.spool.dir, cfg.spool_config()).context("opening the episode spool")?)
    } else {
        None
    };
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let net = cfg.network.clone().unwrap_or_else(|| navifleet_protocol::NetworkConfig::for_role(Role::Member));
    let grace = Duration::from_millis(cfg.agent.shutdown_upload_grace_ms);
    runtime.block_on(async move {
        let session = navifleet_protocol::open_session(&net).await.context("opening the Zenoh session")?;
        let environment: Box<dyn Environment> = match local {
            Some(env) => env,
            None => {
                let (zcfg, s, k) = (cfg.environment.zenoh.clone(), session.clone(), keys.clone());
                let (rate, max_v) = (cfg.control.rate_hz, cfg.control.max_v);
                let env = tokio::task::spawn_blocking(move || ZenohEnvironment::new(&zcfg, &s, &k, rate, max_v))
                    .await
                    .context("setting up the environment client")?
                    .context("connecting to the environment server")?;
                Box::new(env)
            }
        };
        let uploader = match &spool {
            Some(s) => Some(
                Uploader::start(&session, keys.clone(), robot.clone(), s.clone(), cfg.upload.clone())
                    .await
                    .context("starting the episode uploader")?,
            ),
            None => None,
        };
        let parts = AgentParts {
            config: cfg,
            keys,
            session: session.clone(),
            environment,
            spool: spool.clone(),
            max_episodes: args.episodes,
        };
        let result = run(parts, signals(args.exit_with_parent)).await;
        if let (Some(uploader), Some(spool)) = (uploader, &spool) {
            let until = Instant::now() + grace;
            while !spool.pending().is_empty() && Instant::now() < until {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            let left = spool.pending().len();
            if left > 0 {
                tracing::info!(episodes = left, "episodes stay in the spool for the next start");
            }
            let stats = uploader.stats();
            uploader.shutdown().await;
            tracing::info!(offered = stats.offered, acked = stats.acked, "uploader stopped");
        }
        session.close().await.ok();
        let report = result?;
        Ok(format!(
            "{} episodes ({} reached the goal), {} ticks, {} overruns, {} recorded; active checkpoint: {}",
            report.control.episodes,
            report.control.successes,
            report.control.ticks,
            report.control.overruns,
            report.control.recorded,
            report.active.as_ref().map_or("none", |c| c.as_str())
        ))
    })
}

/// `topomap record`: records until SIGINT/SIGTERM, `--duration-s` or `--max-nodes`.
fn record_topomap(args: &RecordArgs) -> Result<String> {
    // The map is for a ROS 2 robot: `[environment.ros2]` applies whatever `kind` says.
    let mut agent = args.agent.clone();
    agent.environment = Some("ros2".into());
    let cfg = resolve(&agent)?;
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    std::thread::Builder::new().name("signals".into()).spawn(move || {
        if let Ok(rt) = tokio::runtime::Builder::new_current_thread().enable_all().build() {
            rt.block_on(signals(false));
            flag.store(true, Ordering::Relaxed);
        }
    })?;
    let duration = match args.duration_s {
        Some(s) if !(s.is_finite() && s > 0.0) => anyhow::bail!("--duration-s must be > 0"),
        Some(s) => Some(Duration::from_secs_f64(s)),
        None => None,
    };
    let settings = RecordSettings { every_m: args.every_m, every_s: args.every_s, max_nodes: args.max_nodes, duration };
    let nodes = navifleet_agent::ros2env::record::record_topomap(&cfg.environment.ros2, &args.out, &settings, &stop)
        .context("recording the topological map")?;
    Ok(format!("{nodes} nodes saved in {}", args.out.display()))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Err(e) = init_logging(cli.log_level.as_deref()) {
        eprintln!("error: {}", one_line(&e));
        return ExitCode::FAILURE;
    }
    let out = match &cli.command {
        Command::Run(args) => run_agent(args),
        Command::Config(args) => resolve(args).and_then(|c| toml::to_string(&c).context("printing the config")),
        Command::Topomap(TopomapCommand::Record(args)) => record_topomap(args),
    };
    match out {
        Ok(text) => {
            println!("{text}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> AgentArgs {
        let cli = Cli::try_parse_from(["navifleet-agent", "config"].iter().chain(args)).unwrap();
        match cli.command {
            Command::Config(a) | Command::Run(a) => *a,
            Command::Topomap(TopomapCommand::Record(a)) => a.agent,
        }
    }

    #[test]
    fn flags_override_the_file_and_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("agent.toml");
        std::fs::write(&file, "[agent]\nrobot = \"from-file\"\ngroups = [\"a\"]\n[control]\nrate_hz = 4.0\n").unwrap();
        let f = file.to_str().unwrap();
        let cfg = resolve(&parse(&["--config", f])).unwrap();
        assert_eq!((cfg.agent.robot.as_str(), cfg.agent.groups.clone()), ("from-file", vec!["a".to_string()]));
        let cfg = resolve(&parse(&[
            "--config",
            f,
            "--robot",
            "r9",
            "--group",
            "canary,site-b",
            "--realtime",
            "false",
            "--operator",
            "true",
            "--latency-budget-ms",
            "40",
            "--no-record",
            "--connect",
            "tcp/10.0.0.1:7447",
        ]))
        .unwrap();
        assert_eq!(cfg.agent.robot, "r9");
        assert_eq!(cfg.agent.groups, ["canary", "site-b"]);
        assert!(!cfg.environment.sim.realtime && cfg.environment.sim.operator.enabled && !cfg.recording.enabled);
        assert_eq!(cfg.latency_budget(), Duration::from_millis(40));
        assert_eq!(cfg.network.unwrap().connect, ["tcp/10.0.0.1:7447"]);
        let defaults = resolve(&parse(&[])).unwrap();
        assert_eq!(AgentConfig { network: None, ..defaults }, AgentConfig::default());
    }

    #[test]
    fn ros2_flags_select_and_configure_the_robot() {
        let cfg = resolve(&parse(&[
            "--environment",
            "ros2",
            "--ros-router",
            "tcp/192.168.1.20:7447",
            "--ros-domain-id",
            "7",
            "--ros-namespace",
            "/robot1",
            "--topomap",
            "/maps/hall",
        ]))
        .unwrap();
        let r = &cfg.environment.ros2;
        assert_eq!(cfg.environment.kind, EnvironmentKind::Ros2);
        assert_eq!((r.router.as_str(), r.domain_id, r.namespace.as_str()), ("tcp/192.168.1.20:7447", 7, "/robot1"));
        assert_eq!(r.topomap, PathBuf::from("/maps/hall"));
        let e = resolve(&parse(&["--environment", "gazebo"])).unwrap_err();
        assert!(one_line(&e).contains("expected sim, ros2 or zenoh"), "{}", one_line(&e));
        let e = resolve(&parse(&["--environment", "ros2", "--ros-namespace", "robot1"])).unwrap_err();
        assert!(one_line(&e).contains("environment.ros2.namespace"), "{}", one_line(&e));
    }

    #[test]
    fn zenoh_flags_select_the_environment_server() {
        let cfg = resolve(&parse(&["--environment", "zenoh", "--env-id", "habitat-2"])).unwrap();
        assert_eq!(cfg.environment.kind, EnvironmentKind::Zenoh);
        assert_eq!(cfg.environment.zenoh.env, "habitat-2");
        let e = resolve(&parse(&["--environment", "zenoh", "--env-id", "a b"])).unwrap_err();
        assert!(one_line(&e).contains("environment.zenoh.env"), "{}", one_line(&e));
    }

    #[test]
    fn bad_configs_are_clear_errors() {
        let e = resolve(&parse(&["--robot", "no/slash"])).unwrap_err();
        assert!(one_line(&e).contains("agent.robot"), "{}", one_line(&e));
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("agent.toml");
        std::fs::write(&file, "[control]\nrate = 4\n").unwrap();
        let e = one_line(&resolve(&parse(&["--config", file.to_str().unwrap()])).unwrap_err());
        assert!(e.contains("unknown field") && e.contains("rate"), "{e}");
    }
}
