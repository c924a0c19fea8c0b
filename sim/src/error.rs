//! The crate's one error type: every fallible operation returns [`SimError`] so callers (worker,
//! trainer eval, fleet agent) can match on what went wrong without parsing strings.

use std::path::PathBuf;

/// Everything that can fail in the simulator. Variants name the failed operation and carry the
/// offending field, path or point so that a log line alone is enough to act on.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A configuration value is out of range; `field` is the dotted path (e.g. `robot.max_v`).
    #[error("invalid config field `{field}`: {reason}")]
    InvalidConfig {
        /// Dotted path of the bad field.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A world (generated or loaded) breaks an invariant; `field` locates it (e.g. `walls[3].a`).
    #[error("invalid world field `{field}`: {reason}")]
    InvalidWorld {
        /// Dotted / indexed path of the bad field.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A world or task file is in a format version this build cannot read.
    #[error("unsupported format version {found} in {what} (this build reads version {supported})")]
    UnsupportedVersion {
        /// Which kind of file (`world`, `task`).
        what: &'static str,
        /// Version found in the file.
        found: u32,
        /// Version this build writes and reads.
        supported: u32,
    },
    /// A file is larger than the limit we are willing to read into memory.
    #[error("{path} is {size} bytes, over the {limit}-byte limit")]
    FileTooLarge {
        /// The file.
        path: PathBuf,
        /// Its size (or a lower bound once the limit was crossed).
        size: u64,
        /// The limit in bytes.
        limit: u64,
    },
    /// Reading or writing a file failed at the OS level.
    #[error("{op} {path}: {source}")]
    Io {
        /// `reading`, `writing`, `creating directory`.
        op: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Text could not be parsed (or written) as JSON / TOML.
    #[error("{format} {what}: {message}")]
    Format {
        /// `json` or `toml`.
        format: &'static str,
        /// What was being (de)serialised, e.g. `world`, `task spec`, `config`.
        what: &'static str,
        /// The parser's message (includes line/column where available).
        message: String,
    },
    /// A grid (occupancy, spatial index, region map) would exceed its cell budget.
    #[error("{what} would need {cells} cells, over the limit of {limit}")]
    GridTooLarge {
        /// Which grid.
        what: &'static str,
        /// Cells it would need.
        cells: u64,
        /// The limit.
        limit: u64,
    },
    /// A start, goal or obstacle position is not in free, reachable space.
    #[error("point ({x:.2}, {y:.2}) is not usable as {role}: {reason}")]
    PointNotFree {
        /// `start`, `goal`, ...
        role: &'static str,
        /// World x in metres.
        x: f64,
        /// World y in metres.
        y: f64,
        /// Why.
        reason: &'static str,
    },
    /// The planner found no collision-free path.
    #[error("no collision-free path from ({sx:.2}, {sy:.2}) to ({gx:.2}, {gy:.2})")]
    NoPath {
        /// Start x.
        sx: f64,
        /// Start y.
        sy: f64,
        /// Goal x.
        gx: f64,
        /// Goal y.
        gy: f64,
    },
    /// Sampling a task (start/goal pair, adaptation obstacles) gave up after bounded attempts.
    #[error("sampling {what} failed after {attempts} attempts: {reason}")]
    SamplingFailed {
        /// What was being sampled.
        what: &'static str,
        /// Attempts made.
        attempts: u32,
        /// Why the last attempt failed.
        reason: String,
    },
    /// A caller-provided image buffer has the wrong length.
    #[error("image buffer has {got} bytes, the camera needs {need}")]
    BufferSize {
        /// Length given.
        got: usize,
        /// Length needed (width * height * 3).
        need: usize,
    },
    /// Encoding a PNG failed.
    #[error("encoding PNG {path}: {message}")]
    Png {
        /// Destination.
        path: PathBuf,
        /// Encoder message.
        message: String,
    },
}

/// Crate-wide result alias.
pub type Result<T, E = SimError> = std::result::Result<T, E>;

impl SimError {
    /// Shorthand used by every `validate()`.
    pub(crate) fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        SimError::InvalidConfig { field: field.into(), reason: reason.into() }
    }

    /// Shorthand used by world validation.
    pub(crate) fn world(field: impl Into<String>, reason: impl Into<String>) -> Self {
        SimError::InvalidWorld { field: field.into(), reason: reason.into() }
    }
}

/// Checks that `value` is finite and inside `[lo, hi]`, naming `field` otherwise.
pub(crate) fn check_range(field: &str, value: f64, lo: f64, hi: f64) -> Result<()> {
    if value.is_finite() && value >= lo && value <= hi {
        Ok(())
    } else {
        Err(SimError::config(field, format!("{value} is outside [{lo}, {hi}]")))
    }
}
