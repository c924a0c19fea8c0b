//! `recover`: turns an episode whose recording was cut off (a `.partial` left by a crash, or a
//! truncated copy) into a valid episode holding every complete chunk, via
//! [`navifleet_dataset::recover`], and reports what was kept and dropped.

use std::fmt;
use std::path::PathBuf;

use anyhow::{Context, Result};
use navifleet_dataset::RecoveryReport;

/// Flags of `recover`.
#[derive(Debug, Clone, clap::Args)]
pub struct RecoverArgs {
    /// The damaged episode, e.g. `run.mcap.partial`.
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
    /// Where to write the recovered episode (must not exist). Default: in place — `x.mcap.partial`
    /// becomes `x.mcap` (the partial is removed once the new file is durable), any other file is
    /// replaced atomically.
    #[arg(long, value_name = "FILE", env = "NAVIFLEET_RECOVER_OUT")]
    pub out: Option<PathBuf>,
}

/// The dataset crate's report, printed for people.
#[derive(Debug)]
pub struct Recovered(pub RecoveryReport);

impl fmt::Display for Recovered {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let r = &self.0;
        write!(
            f,
            "recovered {} -> {}: {} frames in {} chunks",
            r.input.display(),
            r.output.display(),
            r.frames,
            r.chunks
        )?;
        if r.was_complete {
            write!(f, " (the input was complete; rewritten losslessly)")
        } else {
            write!(
                f,
                "; dropped the last {} of {} bytes ({})",
                r.dropped_bytes,
                r.input_bytes,
                r.stop_reason.as_deref().unwrap_or("cut off")
            )
        }
    }
}

/// Runs `recover`.
pub fn run(args: &RecoverArgs) -> Result<Recovered> {
    if !args.file.is_file() {
        anyhow::bail!("{} does not exist or is not a file", args.file.display());
    }
    let report = match &args.out {
        Some(out) => navifleet_dataset::recover_to(&args.file, out),
        None => navifleet_dataset::recover(&args.file),
    }
    .with_context(|| format!("recovering {}", args.file.display()))?;
    tracing::debug!(?report, "recovery report");
    Ok(Recovered(report))
}
