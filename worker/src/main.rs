//! `navifleet-worker`: the worker binary.
//!
//! It holds the data commands — synthesise expert demonstrations in the simulator, import GNM
//! folders and ROS 2 bags, inspect and recover episode files, draw task pictures — and the
//! network side: `serve` streams the episode files to the trainer as shards. `eval-local` runs
//! closed-loop evaluation episodes of a checkpoint; the distributed evaluation reuses its
//! episode runner.
//!
//! # Layout
//!
//! | module | does |
//! |---|---|
//! | `main.rs` | parses the command line, sets up logging, calls one `run` per subcommand, prints |
//! | [`synth`] | expert demonstrations in seeded sim worlds → MCAP episodes + `synth.json` |
//! | [`import`] | GNM folders and ROS 2 bags → episodes (wrappers over the dataset importers) |
//! | [`inspect`] | a human / JSON summary of one episode, optionally a PNG contact sheet |
//! | [`recover`] | turns a cut-off `.partial` recording into a valid episode |
//! | [`picture`] | the top-view + frame-strip picture and the topological map of one task |
//! | [`serve`] | shards to the trainer over Zenoh: announcements, leases, credits, sample batches |
//! | [`eval`] | evaluation episodes: a checkpoint on the topological-map loop in the simulator |
//! | [`infer`] | the official model's forward calls on named tensors (parity with PyTorch) |
//! | [`simargs`] | flags shared by the sim commands: `--sim-config`, scene, task, image size |
//! | [`pool`], [`progress`], [`logging`] | the thread pool, progress bars, tracing setup |
//!
//! Each command module owns its flags (a clap `Args` struct, which doubles as its config) and a
//! `run(&args) -> Result<Report>`; the report's `Display` is what the command prints on stdout.
//! Logs and progress go to stderr, so stdout stays clean for `--json`.

mod eval;
mod import;
mod infer;
mod inspect;
mod logging;
mod picture;
mod pool;
mod progress;
mod recover;
mod serve;
mod simargs;
mod synth;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// The command line: global logging flags and one subcommand.
#[derive(Debug, Parser)]
#[command(name = "navifleet-worker", version, about = "navifleet worker: episode data commands and the shard server")]
struct Cli {
    /// Log filter (e.g. `debug`, `navifleet_worker=trace`); overrides RUST_LOG. Default `info`.
    #[arg(long, global = true, env = "NAVIFLEET_LOG_LEVEL")]
    log_level: Option<String>,
    /// What to do.
    #[command(subcommand)]
    command: Command,
}

/// One variant per capability; each wraps that module's flags.
#[derive(Debug, Subcommand)]
enum Command {
    /// Generate expert demonstration episodes in seeded simulator worlds.
    Synth(synth::SynthArgs),
    /// Import outside data (GNM folders, ROS 2 bags) as episodes.
    #[command(subcommand)]
    Import(import::ImportCommand),
    /// Summarise one episode file (text or JSON), optionally as a PNG contact sheet.
    Inspect(inspect::InspectArgs),
    /// Rebuild a valid episode from a cut-off `.partial` recording.
    Recover(recover::RecoverArgs),
    /// Draw a task's top view + frame strip and save its topological map.
    Picture(picture::PictureArgs),
    /// Serve the episodes under data directories as shards to the trainer, until SIGINT/SIGTERM.
    Serve(serve::ServeArgs),
    /// Evaluate a policy folder on simulator episodes (one per seed), locally.
    EvalLocal(eval::EvalLocalArgs),
    /// Run the official model's forward calls on named inputs (parity with PyTorch).
    Infer(infer::InferArgs),
}

/// Runs the chosen command and returns what it prints on stdout.
fn dispatch(command: &Command) -> anyhow::Result<String> {
    Ok(match command {
        Command::Synth(args) => synth::run(args)?.to_string(),
        Command::Import(cmd) => import::run(cmd)?.to_string(),
        Command::Inspect(args) => inspect::run(args)?.to_string(),
        Command::Recover(args) => recover::run(args)?.to_string(),
        Command::Picture(args) => picture::run(args)?.to_string(),
        Command::Serve(args) => serve::run(args)?.to_string(),
        Command::EvalLocal(args) => eval::run(args)?.to_string(),
        Command::Infer(args) => infer::run(args)?.to_string(),
    })
}

/// The error and its causes on one line, joined by ": ". A cause whose text the message above it
/// already ends with is left out: the libraries' errors print their source themselves (`open x:
/// permission denied`), and repeating it would only make the line harder to read.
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

/// Parses, sets up logging, runs the command; exit 0 on success, 1 with one `error:` line on
/// failure (2 for usage errors, which clap prints itself).
fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Err(e) = logging::init(cli.log_level.as_deref()) {
        eprintln!("error: {}", one_line(&e));
        return ExitCode::FAILURE;
    }
    match dispatch(&cli.command) {
        Ok(out) => {
            println!("{out}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            ExitCode::FAILURE
        }
    }
}
