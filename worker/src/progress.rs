//! Progress bars for long work, all under one [`MultiProgress`] so that several bars (and the
//! log lines written meanwhile) share stderr cleanly. indicatif hides the bars when stderr is not
//! a terminal, so scripts, CI and the tests see only log lines and the final summary.

use std::io::Write;
use std::sync::OnceLock;
use std::time::Duration;

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

/// The one set of bars of this process; log lines suspend it while they print.
fn bars() -> &'static MultiProgress {
    /// Created on first use, so commands without bars never touch the terminal.
    static BARS: OnceLock<MultiProgress> = OnceLock::new();
    BARS.get_or_init(MultiProgress::new)
}

/// A bar counting `len` items of `what` (e.g. "episodes"), with rate and ETA.
pub fn counter(len: u64, what: &str) -> ProgressBar {
    let style = ProgressStyle::with_template("{msg:>10} [{bar:32}] {pos}/{len} ({per_sec}, eta {eta})")
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    bars().add(ProgressBar::new(len).with_style(style).with_message(what.to_string()))
}

/// A spinner for work of unknown length (one importer call), ticking on its own.
pub fn spinner(what: &str) -> ProgressBar {
    let style = ProgressStyle::with_template("{spinner} {msg} ({elapsed})")
        .unwrap_or_else(|_| ProgressStyle::default_spinner());
    let pb = bars().add(ProgressBar::new_spinner().with_style(style).with_message(what.to_string()));
    pb.enable_steady_tick(Duration::from_millis(120));
    pb
}

/// stderr for tracing: each write happens with the bars lifted, then they are redrawn.
#[derive(Debug, Clone, Copy)]
pub struct LogWriter;

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        // Write the whole formatted event at once so a bar redraw cannot split a line.
        bars().suspend(|| std::io::stderr().lock().write_all(buf))?;
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}
