//! `inspect`: what is in one episode file — provenance, size, timing, where the robot went,
//! outcome, topics — as text for people or JSON for scripts, and optionally a PNG contact sheet
//! (evenly spaced frames plus a top-down plot of the odometry).

mod sheet;
mod summary;

use std::fmt;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use navifleet_dataset::{EpisodeReader, Error as DatasetError};

pub use summary::Summary;

/// Flags of `inspect`.
#[derive(Debug, Clone, clap::Args)]
pub struct InspectArgs {
    /// The episode file (`.mcap`).
    #[arg(value_name = "EPISODE.mcap")]
    pub episode: PathBuf,
    /// Print the summary as one JSON object instead of text.
    #[arg(long, env = "NAVIFLEET_INSPECT_JSON")]
    pub json: bool,
    /// Also write a contact sheet (frames + trajectory plot) to this PNG file.
    #[arg(long, value_name = "OUT.png", env = "NAVIFLEET_INSPECT_PNG")]
    pub png: Option<PathBuf>,
    /// Frames on the contact sheet, evenly spaced from first to last.
    #[arg(long, default_value_t = 12, value_parser = clap::value_parser!(u32).range(1..=64), env = "NAVIFLEET_INSPECT_FRAMES")]
    pub frames: u32,
}

/// The summary in the requested output form.
#[derive(Debug)]
pub struct Inspection {
    /// What was found.
    pub summary: Summary,
    /// Print as JSON.
    pub json: bool,
    /// The contact sheet written, if any.
    pub png: Option<PathBuf>,
}

impl fmt::Display for Inspection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.json {
            let text = serde_json::to_string_pretty(&self.summary).map_err(|_| fmt::Error)?;
            return write!(f, "{text}");
        }
        write!(f, "{}", self.summary)?;
        if let Some(p) = &self.png {
            write!(f, "\ncontact sheet  {}", p.display())?;
        }
        Ok(())
    }
}

/// Opens the episode; a cut-off recording gets an error that says how to salvage it.
fn open(path: &std::path::Path) -> Result<EpisodeReader> {
    if !path.exists() {
        bail!("{} does not exist", path.display());
    }
    match EpisodeReader::open(path) {
        Ok(r) => Ok(r),
        Err(DatasetError::Incomplete { valid_up_to, reason, .. }) => bail!(
            "{p} is an unfinished recording (readable up to byte {valid_up_to}, then: {reason}); \
             run `navifleet-worker recover {p}` to turn its complete chunks into a valid episode",
            p = path.display()
        ),
        Err(e) => Err(e).with_context(|| format!("opening episode {}", path.display())),
    }
}

/// Runs `inspect`.
pub fn run(args: &InspectArgs) -> Result<Inspection> {
    let mut reader = open(&args.episode)?;
    let summary = Summary::of(&mut reader)?;
    if let Some(png) = &args.png {
        sheet::write(png, &mut reader, &summary, args.frames as usize)
            .with_context(|| format!("writing contact sheet {}", png.display()))?;
        tracing::info!("wrote contact sheet {}", png.display());
    }
    Ok(Inspection { summary, json: args.json, png: args.png.clone() })
}
