//! `fleet status`: every robot the rollout daemon knows, as a table: online, groups, active and
//! standby checkpoints, what it is told to run, agent state, latency, episode counters, spool,
//! last seen; then the pins.

use anyhow::{Result, bail};
use navifleet_protocol::{RolloutCommand, RolloutOutcome};
use navifleet_trainer::rollout::render;

use super::rollout::{ClientArgs, ask};

/// Flags of `fleet`.
#[derive(Debug, clap::Args)]
pub struct FleetArgs {
    /// What to show.
    #[command(subcommand)]
    pub action: FleetAction,
}

/// The fleet subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum FleetAction {
    /// The robots as the rollout daemon sees them.
    Status(ClientArgs),
}

/// Runs one `fleet` subcommand and returns what to print.
pub fn run(args: &FleetArgs) -> Result<String> {
    let FleetAction::Status(client) = &args.action;
    match ask(client, RolloutCommand::Fleet)? {
        RolloutOutcome::Fleet { robots, pins } => {
            Ok(render::fleet(&robots, &pins, navifleet_trainer::publish::now_ms()))
        }
        other => bail!("the rollout daemon answered a fleet request with {other:?}"),
    }
}
