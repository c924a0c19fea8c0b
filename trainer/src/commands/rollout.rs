//! `rollout`: the operator's side of staged rollouts. Each subcommand is one typed request to the
//! `rollout/admin` queryable of the deployment's daemon (`navifleet-trainer serve`); the reply is
//! printed as tables, a refusal exits with its reason, and no daemon answering within
//! `--timeout-ms` is an error that says so.

use std::time::Duration;

use anyhow::{Context, Result, bail};
use navifleet_protocol::{
    CheckpointRef, NetworkArgs, PinTarget, Role, RolloutCommand, RolloutId, RolloutOutcome, RolloutReply,
    RolloutRequest, RolloutSpec,
};
use navifleet_trainer::rollout::{admin, parse_gate, render};

/// Flags every admin command takes: how to reach the daemon.
#[derive(Debug, Clone, clap::Args)]
pub struct ClientArgs {
    /// How long to wait for the daemon's answer, milliseconds.
    #[arg(long, value_name = "MS", default_value_t = 5000, env = "NAVIFLEET_ADMIN_TIMEOUT_MS")]
    pub timeout_ms: u64,
    /// Network flags (a member: connects to the hub, where the daemon runs, by default).
    #[command(flatten)]
    pub net: NetworkArgs,
}

/// Flags of `rollout`.
#[derive(Debug, clap::Args)]
pub struct RolloutArgs {
    /// What to do.
    #[command(subcommand)]
    pub action: RolloutAction,
}

/// The rollout subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum RolloutAction {
    /// Start a staged rollout of a checkpoint (id, unique prefix or `latest`) to a robot group.
    Start(StartArgs),
    /// Stages, robots, gate values against thresholds and the timeline (default: every rollout
    /// the daemon keeps).
    Status(TargetArgs),
    /// Stop promoting stages (robots keep what they have; rollback on failure still applies).
    Pause(TargetArgs),
    /// Continue promoting.
    Resume(TargetArgs),
    /// Roll an active rollout back now.
    Abort(TargetArgs),
    /// Roll back an active rollout, or return a group to the stable checkpoint it had before a
    /// completed one.
    Rollback(TargetArgs),
    /// Pin a robot or group (`robot:<id>`, `group:<name>`, or a name) to a checkpoint: it is
    /// left out of rollouts and runs the pinned checkpoint.
    Pin(PinArgs),
    /// Remove a pin.
    Unpin(UnpinArgs),
}

/// Flags of `rollout start`.
#[derive(Debug, clap::Args)]
pub struct StartArgs {
    /// The checkpoint: its id, a unique prefix, or `latest`.
    pub checkpoint: String,
    /// The robot group (robots list their groups in their status).
    #[arg(long)]
    pub group: String,
    /// Robots in the canary stage (default: the daemon's `rollout.canary`).
    #[arg(long)]
    pub canary: Option<u32>,
    /// Waves as cumulative percentages of the group, e.g. `25,50,100` (default: `rollout.waves`).
    #[arg(long, value_delimiter = ',')]
    pub waves: Vec<u8>,
    /// Health gate, e.g. `success>=0.8,collisions<=0.5` (default: `rollout.gate`).
    #[arg(long)]
    pub gate: Option<String>,
    /// Episodes a stage's robots must run before its gate is judged (default: `rollout.min_episodes`).
    #[arg(long)]
    pub min_episodes: Option<u64>,
    /// How to reach the daemon.
    #[command(flatten)]
    pub client: ClientArgs,
}

/// Flags of the subcommands that act on one rollout.
#[derive(Debug, clap::Args)]
pub struct TargetArgs {
    /// The rollout (`r<n>`); default: the only active one.
    pub rollout: Option<String>,
    /// How to reach the daemon.
    #[command(flatten)]
    pub client: ClientArgs,
}

/// Flags of `rollout pin`.
#[derive(Debug, clap::Args)]
pub struct PinArgs {
    /// `robot:<id>`, `group:<name>`, or a name (a known robot, else a group).
    pub target: String,
    /// The checkpoint: its id, a unique prefix, or `latest`.
    pub checkpoint: String,
    /// How to reach the daemon.
    #[command(flatten)]
    pub client: ClientArgs,
}

/// Flags of `rollout unpin`.
#[derive(Debug, clap::Args)]
pub struct UnpinArgs {
    /// `robot:<id>`, `group:<name>`, or a name.
    pub target: String,
    /// How to reach the daemon.
    #[command(flatten)]
    pub client: ClientArgs,
}

fn rollout_id(s: &Option<String>) -> Result<Option<RolloutId>> {
    s.as_deref().map(|s| RolloutId::new(s).context("invalid rollout id")).transpose()
}

/// The request a subcommand sends, and how to reach the daemon.
fn request(action: &RolloutAction) -> Result<(RolloutCommand, &ClientArgs)> {
    Ok(match action {
        RolloutAction::Start(a) => {
            let gate = a.gate.as_deref().map(parse_gate).transpose().context("--gate")?;
            let spec = RolloutSpec {
                checkpoint: a.checkpoint.parse::<CheckpointRef>()?,
                group: a.group.clone(),
                canary: a.canary,
                waves: (!a.waves.is_empty()).then(|| a.waves.clone()),
                gate,
                min_episodes: a.min_episodes,
            };
            (RolloutCommand::Start(spec), &a.client)
        }
        RolloutAction::Status(a) => (RolloutCommand::Status { rollout: rollout_id(&a.rollout)? }, &a.client),
        RolloutAction::Pause(a) => (RolloutCommand::Pause { rollout: rollout_id(&a.rollout)? }, &a.client),
        RolloutAction::Resume(a) => (RolloutCommand::Resume { rollout: rollout_id(&a.rollout)? }, &a.client),
        RolloutAction::Abort(a) => (RolloutCommand::Abort { rollout: rollout_id(&a.rollout)? }, &a.client),
        RolloutAction::Rollback(a) => (RolloutCommand::Rollback { rollout: rollout_id(&a.rollout)? }, &a.client),
        RolloutAction::Pin(a) => {
            let command = RolloutCommand::Pin {
                target: a.target.parse::<PinTarget>()?,
                checkpoint: a.checkpoint.parse::<CheckpointRef>()?,
            };
            (command, &a.client)
        }
        RolloutAction::Unpin(a) => (RolloutCommand::Unpin { target: a.target.parse::<PinTarget>()? }, &a.client),
    })
}

/// Sends one request to the daemon and returns its outcome; a refusal is an error naming why.
pub fn ask(client: &ClientArgs, command: RolloutCommand) -> Result<RolloutOutcome> {
    let net = client.net.config(Role::Member)?;
    let keys = client.net.keys()?;
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let timeout = Duration::from_millis(client.timeout_ms);
    let reply = runtime.block_on(async {
        let session = navifleet_protocol::open_session(&net).await.context("opening the Zenoh session")?;
        let reply = admin::request(&session, &keys, &RolloutRequest { command }, timeout).await;
        session.close().await.ok();
        anyhow::Ok(reply?)
    })?;
    match reply {
        RolloutReply::Ok(outcome) => Ok(outcome),
        RolloutReply::Failed { kind, message } => bail!("the rollout daemon refused ({}): {message}", kind.name()),
    }
}

/// Runs one `rollout` subcommand and returns what to print.
pub fn run(args: &RolloutArgs) -> Result<String> {
    let (command, client) = request(&args.action)?;
    Ok(match ask(client, command)? {
        RolloutOutcome::Rollouts(views) => render::rollouts(&views),
        RolloutOutcome::Pinned { pin, robots } => {
            format!("pinned {} to {}; desired state changed for {} robot(s)", pin.target, pin.checkpoint, robots.len())
        }
        RolloutOutcome::Unpinned { pin, robots } => {
            format!("unpinned {}; desired state changed for {} robot(s)", pin.target, robots.len())
        }
        RolloutOutcome::Fleet { robots, pins } => render::fleet(&robots, &pins, navifleet_trainer::publish::now_ms()),
    })
}
