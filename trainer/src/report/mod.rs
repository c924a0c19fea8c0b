//! What people look at: the training metrics log (JSONL + CSV, crash-safe on resume), loss and
//! learning-rate charts (PNG), evaluation tables in the paper's shapes (Markdown + CSV, success
//! rates with 95 % Wilson intervals) and pictures of evaluated trajectories over their worlds.
//!
//! | file | what |
//! |---|---|
//! | [`metrics_log`] | [`MetricsLog`]: one [`MetricsRecord`] per logged step as `metrics.jsonl` + `metrics.csv`; a resumed run's log equals an uninterrupted run's |
//! | [`chart`] | [`LineChart`]: line charts as PNG (nice ticks, log y, legend); [`write_loss_charts`] |
//! | [`eval_table`] | [`EvalTable`]: per (checkpoint, scene, task, prior, k) aggregates of [`EvalResult`](navifleet_protocol::EvalResult)s; [`write_eval_report`], [`eval_summary`] |
//! | [`trajectories`] | [`trajectory_picture`]: evaluated traces drawn over their regenerated tasks |
//!
//! Every file is written atomically (temporary sibling, fsync, rename, fsync of the folder), so
//! a crash never leaves a half-written report where a reader expects a complete one.

pub mod chart;
pub mod diagnostics;
pub mod eval_table;
pub mod metrics_log;
pub mod trajectories;

use std::path::{Path, PathBuf};

pub use chart::{LineChart, Series, write_loss_charts};
pub use eval_table::{EvalGroup, EvalRow, EvalTable, eval_summary, wilson_interval, write_eval_report};
pub use metrics_log::{MetricsLog, MetricsRecord, Stage};
pub use trajectories::{TrajectoryPictureConfig, pick_examples, trajectory_picture, write_trajectory_picture};

/// Why a report could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// A file-system operation failed.
    #[error("{op} {}: {source}", path.display())]
    Io {
        /// What was being done.
        op: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A complete line of a log could not be parsed (a torn last line is dropped, not an error).
    #[error("{} line {line}: {reason}", path.display())]
    BadLine {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: u64,
        /// What is wrong with it.
        reason: String,
    },
    /// A line is longer than any record could be: the file is not a metrics log.
    #[error("{} line {line} is longer than {limit} bytes", path.display())]
    LineTooLong {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: u64,
        /// The limit.
        limit: usize,
    },
    /// A file is larger than reports ever read.
    #[error("{} is larger than {limit} bytes", path.display())]
    FileTooLarge {
        /// The file.
        path: PathBuf,
        /// The limit.
        limit: u64,
    },
    /// A metrics record's step is below the last one logged (steps are global and monotonic, or
    /// resuming could not tell which records a checkpoint covers).
    #[error("metrics step {step} is below the last logged step {last}")]
    StepOrder {
        /// The step being appended.
        step: u64,
        /// The last step in the log.
        last: u64,
    },
    /// An argument is unusable (a report name that is not a plain file name, ...).
    #[error("{0}")]
    Invalid(String),
    /// The simulator failed (regenerating a task, encoding a PNG).
    #[error(transparent)]
    Sim(#[from] navifleet_sim::SimError),
    /// Writing a file atomically failed.
    #[error(transparent)]
    Write(#[from] navifleet_dataset::Error),
}

/// Result of report operations.
pub type Result<T> = std::result::Result<T, ReportError>;

/// Writes `bytes` to `path` durably and atomically (temp + fsync + rename + fsync of the folder),
/// creating the folder first.
pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| ReportError::Io { op: "create", path: dir.into(), source })?;
    }
    navifleet_dataset::write_atomic(path, bytes)?;
    Ok(())
}

/// One CSV field (RFC 4180): quoted when it holds a comma, quote, CR or LF; quotes doubled.
pub(crate) fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_owned() }
}

/// Text safe inside a Markdown table cell: `|` escaped, line breaks and tabs as spaces.
pub(crate) fn md_cell(s: &str) -> String {
    s.replace('\\', "\\\\").replace('|', "\\|").replace(['\n', '\r', '\t'], " ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_and_markdown_escaping() {
        assert_eq!(csv_field("plain"), "plain");
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(csv_field("two\nlines"), "\"two\nlines\"");
        assert_eq!(md_cell("a|b\nc"), "a\\|b c");
    }
}
