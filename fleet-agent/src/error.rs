//! [`AgentError`]: every failure of the agent runtime, one enum with the operation that failed,
//! so the binary prints one line that says what to fix and the supervisor can tell a bad
//! checkpoint (reject it) from a bad configuration (refuse to start) from a broken environment
//! (stop, status `Failed`).

use std::path::PathBuf;

/// A failure of the agent runtime.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// A setting is out of range or inconsistent; `field` is its dotted TOML path.
    #[error("config: {field}: {reason}")]
    Config {
        /// The setting, e.g. `control.rate_hz`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A file operation failed.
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
    /// The environment adapter (robot or simulator) failed.
    #[error("environment: {reason}")]
    Environment {
        /// What went wrong, from the adapter.
        reason: String,
    },
    /// The model failed (loading, a probe, an inference).
    #[error(transparent)]
    Policy(#[from] navifleet_policy::PolicyError),
    /// The wire contract: decoding, validation, a Zenoh declaration.
    #[error(transparent)]
    Protocol(#[from] navifleet_protocol::Error),
    /// Checkpoint store, signatures, fetching.
    #[error(transparent)]
    Transfer(#[from] navifleet_protocol::TransferError),
    /// The episode spool.
    #[error(transparent)]
    Spool(#[from] crate::spool::SpoolError),
    /// Episode files and frame encoding.
    #[error(transparent)]
    Dataset(#[from] navifleet_dataset::Error),
    /// The built-in simulator.
    #[error(transparent)]
    Sim(#[from] navifleet_sim::SimError),
    /// A thread or background task died.
    #[error("task failed: {reason}")]
    Task {
        /// The join error or panic message.
        reason: String,
    },
}

/// `Result` with [`AgentError`].
pub type Result<T, E = AgentError> = std::result::Result<T, E>;

impl AgentError {
    /// A [`AgentError::Config`].
    pub fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        AgentError::Config { field: field.into(), reason: reason.into() }
    }

    /// A [`AgentError::Io`].
    pub fn io(op: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        AgentError::Io { op, path: path.into(), source }
    }

    /// A [`AgentError::Environment`].
    pub fn environment(reason: impl Into<String>) -> Self {
        AgentError::Environment { reason: reason.into() }
    }
}

/// The error with its causes on one line, cut to `max` bytes on a character boundary (status
/// messages have a wire limit).
pub fn one_line(error: &dyn std::error::Error, max: usize) -> String {
    let mut line = error.to_string();
    let mut source = error.source();
    while let Some(cause) = source {
        let text = cause.to_string();
        if !line.ends_with(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
        source = cause.source();
    }
    truncate(line.replace('\n', " "), max)
}

/// `text` cut to at most `max` bytes on a character boundary, with `...` when cut.
pub fn truncate(mut text: String, max: usize) -> String {
    if text.len() <= max {
        return text;
    }
    let mut cut = max.saturating_sub(3);
    while cut > 0 && !text.is_char_boundary(cut) {
        cut -= 1;
    }
    text.truncate(cut);
    text.push_str("...");
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_line_joins_causes_and_cuts_on_char_boundaries() {
        let e = AgentError::io("open", "/x/y", std::io::Error::other("denied"));
        assert_eq!(one_line(&e, 200), "open /x/y: denied");
        let long = truncate(format!("é{}", "x".repeat(100)), 20);
        assert!(long.len() <= 20 && long.ends_with("..."), "{long}");
        assert_eq!(truncate("short".into(), 20), "short");
        let e = AgentError::config("control.rate_hz", "must be positive");
        assert_eq!(e.to_string(), "config: control.rate_hz: must be positive");
    }
}
