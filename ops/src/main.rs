//! `navifleet-ops`: the deployment's PKI and Zenoh configs from one inventory.
//!
//! * `navifleet-ops pki --inventory inventory.toml --out pki/` creates the CA once, then a key and
//!   certificate per node (kept when still right; `--renew <id>` reissues one).
//! * `navifleet-ops zenoh-config --inventory inventory.toml --pki pki/ --out zenoh/` writes the
//!   site routers', robots' and client nodes' Zenoh configs with TLS and access control.
//!
//! The library (`navifleet_ops`) does the work; this file parses flags, sets up logging and prints.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use navifleet_ops::configs::{self, ConfigOptions};
use navifleet_ops::pki::{self, PkiOptions};
use navifleet_ops::{Inventory, acl};

/// The command line.
#[derive(Debug, Parser)]
#[command(
    name = "navifleet-ops",
    version,
    about = "navifleet deployment: PKI and Zenoh configs (TLS + access control)"
)]
struct Cli {
    /// Log filter (e.g. `debug`); overrides RUST_LOG. Default `info`.
    #[arg(long, global = true, env = "NAVIFLEET_LOG_LEVEL")]
    log_level: Option<String>,
    /// What to do.
    #[command(subcommand)]
    command: Command,
}

/// The commands.
#[derive(Debug, Subcommand)]
enum Command {
    /// Create the CA (once) and a key + certificate per node of the inventory.
    Pki(PkiArgs),
    /// Write router-<id>.json5, robot-<id>.json5 and node-<id>.json5 for the inventory.
    ZenohConfig(ConfigArgs),
    /// Print the access rules a site router would enforce, per node (what `zenoh-config` writes).
    Acl(AclArgs),
}

/// Flags of `pki`.
#[derive(Debug, clap::Args)]
struct PkiArgs {
    /// The inventory (TOML).
    #[arg(long)]
    inventory: PathBuf,
    /// The PKI folder (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Reissue this node's key and certificate even if they are still valid (repeatable).
    #[arg(long, value_name = "ID")]
    renew: Vec<String>,
    /// Validity of a new CA, days.
    #[arg(long, default_value_t = pki::DEFAULT_CA_DAYS)]
    ca_days: u32,
    /// Validity of a new node certificate, days.
    #[arg(long, default_value_t = pki::DEFAULT_NODE_DAYS)]
    node_days: u32,
    /// Reissue node certificates that expire within this many days.
    #[arg(long, default_value_t = pki::DEFAULT_RENEW_WITHIN_DAYS)]
    renew_within_days: u32,
}

/// Flags of `zenoh-config`.
#[derive(Debug, clap::Args)]
struct ConfigArgs {
    /// The inventory (TOML).
    #[arg(long)]
    inventory: PathBuf,
    /// The PKI folder made by `pki`.
    #[arg(long)]
    pki: PathBuf,
    /// Where to write the configs (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Where the PKI folder will be on the nodes (default: --pki, made absolute).
    #[arg(long, value_name = "DIR")]
    pki_dir_on_nodes: Option<PathBuf>,
}

/// Flags of `acl`.
#[derive(Debug, clap::Args)]
struct AclArgs {
    /// The inventory (TOML).
    #[arg(long)]
    inventory: PathBuf,
    /// The site router whose rules to print (default: the first).
    #[arg(long)]
    router: Option<String>,
}

fn init_logging(level: Option<&str>) -> anyhow::Result<()> {
    use tracing_subscriber::EnvFilter;
    let filter = match level {
        Some(l) => EnvFilter::try_new(l).with_context(|| format!("invalid --log-level {l:?}"))?,
        None => EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
    };
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init()
        .map_err(|e| anyhow::anyhow!("setting up logging: {e}"))
}

fn run(command: &Command) -> anyhow::Result<String> {
    match command {
        Command::Pki(a) => {
            let inventory = Inventory::load(&a.inventory)?;
            let options = PkiOptions {
                renew: a.renew.clone(),
                ca_days: a.ca_days,
                node_days: a.node_days,
                renew_within_days: a.renew_within_days,
            };
            let report = pki::ensure(&inventory, &a.out, &options, time::OffsetDateTime::now_utc())?;
            Ok(report.to_string())
        }
        Command::ZenohConfig(a) => {
            let inventory = Inventory::load(&a.inventory)?;
            let options = ConfigOptions { pki_dir_on_nodes: a.pki_dir_on_nodes.clone() };
            let name = a.inventory.display().to_string();
            let files = configs::generate(&inventory, &a.pki, &options, &name)?;
            configs::write(&a.out, &files)?;
            Ok(files.iter().map(|f| format!("wrote {}\n", a.out.join(&f.name).display())).collect())
        }
        Command::Acl(a) => {
            let inventory = Inventory::load(&a.inventory)?;
            let router = match &a.router {
                Some(r) => r.clone(),
                None => inventory.routers.first().map(|r| r.id.clone()).context("the inventory has no router")?,
            };
            anyhow::ensure!(inventory.routers.iter().any(|r| r.id == router), "no router {router:?} in the inventory");
            Ok(acl::policy(&inventory, &router)?.to_string())
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Err(e) = init_logging(cli.log_level.as_deref()) {
        eprintln!("error: {e:#}");
        return ExitCode::from(2);
    }
    match run(&cli.command) {
        Ok(out) => {
            print!("{out}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
