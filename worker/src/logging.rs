//! Tracing setup: human-readable lines on stderr (stdout carries command output such as
//! `inspect --json`), filtered by `--log-level` or else `RUST_LOG`, default `info`. Lines are
//! written through [`progress::LogWriter`] so they do not tear a progress bar that is drawing.

use std::io::IsTerminal;

use anyhow::Context;
use tracing_subscriber::EnvFilter;

use crate::progress;

/// Installs the global subscriber. `level` (from `--log-level` / `NAVIFLEET_LOG_LEVEL`) wins over
/// `RUST_LOG`, so a flag on the command line always does what it says.
pub fn init(level: Option<&str>) -> anyhow::Result<()> {
    let filter = match level {
        Some(l) => EnvFilter::try_new(l).with_context(|| format!("invalid --log-level {l:?}"))?,
        None => match std::env::var(EnvFilter::DEFAULT_ENV) {
            Ok(v) if !v.trim().is_empty() => {
                EnvFilter::try_new(&v).with_context(|| format!("invalid RUST_LOG {v:?}"))?
            }
            _ => EnvFilter::new("info"),
        },
    };
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(|| progress::LogWriter)
        .with_target(false)
        // Colour codes only where a terminal shows them, not in log files or CI output.
        .with_ansi(std::io::stderr().is_terminal())
        .try_init()
        .map_err(|e| anyhow::anyhow!("setting up logging: {e}"))
}
