//! `navifleet-trainer`: what a user starts on the cluster.
//!
//! | module | does |
//! |---|---|
//! | `main.rs` | parses the command line, sets up logging, runs one command, prints its report |
//! | `commands::keygen` | the trainer's ed25519 signing key (robots trust its public half) |
//! | `commands::train` | a training run: from workers or local files, resumable, publishing signed checkpoints |
//! | `commands::eval` | an on-demand evaluation of a stored checkpoint on the deployment's workers |
//! | `commands::checkpoints` | the checkpoint store as a table |
//! | `commands::action_mse` | action MSE vs the expert on held-out episodes for several k (Table 2) |
//! | `commands::finetune` | fine-tuning a checkpoint on fleet episodes mixed with the base data |
//! | `commands::import_torch`, `commands::export_torch` | official PyTorch state dicts in and out |
//! | `commands::serve` | the control-plane daemon: checkpoint store served, rollout controller, admin queryable |
//! | `commands::rollout` | the operator's rollout commands (start, status, pause, resume, abort, rollback, pin, unpin) |
//! | `commands::fleet` | the fleet table as the rollout daemon sees it |
//! | `demo` | the whole loop on one machine: data, workers, training, rollout to simulated robots, fine-tuning, report |
//! | `host` | the training loop's hooks: metrics, charts, state, publishing, periodic evaluation |
//! | `evaluate` | one evaluation end to end: schedule, gather, report, record in the manifest |
//!
//! Logs go to stderr, reports to stdout. Exit status 0 on success, 1 with one `error:` line.

mod commands;
mod demo;
mod evaluate;
mod host;

use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use tracing_subscriber::EnvFilter;

/// The command line.
#[derive(Debug, Parser)]
#[command(
    name = "navifleet-trainer",
    version,
    about = "navifleet trainer: training runs, signed checkpoints, evaluation"
)]
struct Cli {
    /// Log filter (e.g. `debug`); overrides RUST_LOG. Default `info`.
    #[arg(long, global = true, env = "NAVIFLEET_LOG_LEVEL")]
    log_level: Option<String>,
    /// What to do.
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Create the trainer's signing key (and its public key file for robots and workers).
    Keygen(commands::keygen::KeygenArgs),
    /// Train (or `--resume`) a run described by a trainer.toml.
    Train(Box<commands::train::TrainArgs>),
    /// Evaluate a stored checkpoint on the deployment's workers and write the report.
    Eval(Box<commands::eval::EvalArgs>),
    /// List the checkpoints of a store.
    Checkpoints(commands::checkpoints::CheckpointsArgs),
    /// Action MSE against expert actions on held-out episodes for several k (Table 2).
    ActionMse(commands::action_mse::ActionMseArgs),
    /// Import an official PyTorch checkpoint (NaviBridger or NoMaD `state_dict()`) as a signed checkpoint.
    ImportTorch(Box<commands::import_torch::ImportTorchArgs>),
    /// Export a checkpoint as a safetensors state dict the official code loads strictly.
    ExportTorch(commands::export_torch::ExportTorchArgs),
    /// Fine-tune a checkpoint on a weighted mix of fleet episodes and the base data.
    Finetune(Box<commands::finetune::FinetuneArgs>),
    /// The deployment's control-plane daemon: serves checkpoints, runs staged rollouts.
    Serve(Box<commands::serve::ServeArgs>),
    /// Staged rollouts (talks to `serve`): start, status, pause, resume, abort, rollback, pin, unpin.
    Rollout(commands::rollout::RolloutArgs),
    /// The fleet as the rollout daemon sees it.
    Fleet(commands::fleet::FleetArgs),
    /// The whole loop on this machine, no setup: expert data, workers, training, evaluation,
    /// a staged rollout to simulated robots, their episodes, fine-tuning, before/after report.
    Demo(Box<demo::DemoArgs>),
}

fn init_logging(level: Option<&str>) -> anyhow::Result<()> {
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

use std::io::Write as _;

fn main() -> ExitCode {
    let cli = Cli::parse();
    // The demo logs into its own folder, which it creates first.
    let logging = match &cli.command {
        Command::Demo(_) => Ok(()),
        _ => init_logging(cli.log_level.as_deref()),
    };
    if let Err(e) = logging {
        eprintln!("error: {}", one_line(&e));
        return ExitCode::FAILURE;
    }
    let out = match &cli.command {
        Command::Keygen(a) => commands::keygen::run(a),
        Command::Train(a) => commands::train::run(a),
        Command::Eval(a) => commands::eval::run(a),
        Command::Checkpoints(a) => commands::checkpoints::run(a),
        Command::ActionMse(a) => commands::action_mse::run(a),
        Command::ImportTorch(a) => commands::import_torch::run(a),
        Command::ExportTorch(a) => commands::export_torch::run(a),
        Command::Finetune(a) => commands::finetune::run(a),
        Command::Serve(a) => commands::serve::run(a),
        Command::Rollout(a) => commands::rollout::run(a),
        Command::Fleet(a) => commands::fleet::run(a),
        Command::Demo(a) => demo::run(a, cli.log_level.as_deref()),
    };
    match out {
        Ok(text) => {
            // A closed pipe (`| head`) is the reader's choice, not an error worth a panic.
            let _ = writeln!(std::io::stdout(), "{text}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            ExitCode::FAILURE
        }
    }
}
