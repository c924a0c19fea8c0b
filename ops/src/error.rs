//! [`OpsError`], the one error type of the library, and its [`Result`] alias. Each variant names
//! the operation that failed and what it failed on (a file, an inventory field, a node id), so a
//! message is actionable without a backtrace.

use std::path::PathBuf;

/// What went wrong while reading an inventory, managing the PKI or writing Zenoh configs.
#[derive(Debug, thiserror::Error)]
pub enum OpsError {
    /// A file could not be read, written, renamed or synced.
    #[error("{op} {}: {source}", path.display())]
    Io {
        /// The operation (`read`, `write`, `rename`, ...).
        op: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A file is larger than this tool accepts (inventories, certificates, keys are small).
    #[error("{} is {size} bytes, more than the {limit} bytes allowed for {what}", path.display())]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// What the file is.
        what: &'static str,
        /// Its size.
        size: u64,
        /// The limit.
        limit: u64,
    },
    /// The inventory is not valid TOML or has unknown or mistyped fields.
    #[error("inventory {}: {reason}", path.display())]
    InventoryParse {
        /// The inventory file.
        path: PathBuf,
        /// The parser's message (with line and column).
        reason: String,
    },
    /// A field of the inventory has a bad value; `field` is its path (`robots[2].groups`).
    #[error("inventory field `{field}`: {reason}")]
    Inventory {
        /// The field, e.g. `routers[0].listen[1]`.
        field: String,
        /// Why it is refused.
        reason: String,
    },
    /// The PKI folder is in a state this tool will not repair on its own (a CA key without its
    /// certificate, a key that does not match its certificate, ...).
    #[error("pki {}: {reason}", path.display())]
    Pki {
        /// The file concerned.
        path: PathBuf,
        /// What is wrong and what to do.
        reason: String,
    },
    /// `--renew` named a node the inventory does not have.
    #[error("--renew {id}: no node with this id in the inventory")]
    UnknownNode {
        /// The id given.
        id: String,
    },
    /// Generating a key or certificate failed.
    #[error("{op}: {reason}")]
    Crypto {
        /// What was being made (`generate the key of w1`, ...).
        op: String,
        /// The library's message.
        reason: String,
    },
    /// A node's certificate or key is missing from the PKI folder when writing configs.
    #[error("node {id}: {} is missing (run `navifleet-ops pki` first)", path.display())]
    MissingCredential {
        /// The node.
        id: String,
        /// The missing file.
        path: PathBuf,
    },
    /// A generated config was refused by Zenoh's own parser (a bug in this tool, never expected).
    #[error("generated {file} is not a valid Zenoh config: {reason}")]
    GeneratedConfig {
        /// The file that would have been written.
        file: String,
        /// Zenoh's message.
        reason: String,
    },
}

/// `Result` with [`OpsError`].
pub type Result<T, E = OpsError> = std::result::Result<T, E>;

impl OpsError {
    /// An [`OpsError::Io`] for `path`.
    pub fn io(op: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        OpsError::Io { op, path: path.into(), source }
    }

    /// An [`OpsError::Inventory`] naming `field`.
    pub fn field(field: impl Into<String>, reason: impl Into<String>) -> Self {
        OpsError::Inventory { field: field.into(), reason: reason.into() }
    }

    /// An [`OpsError::Pki`] about `path`.
    pub fn pki(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        OpsError::Pki { path: path.into(), reason: reason.into() }
    }

    /// An [`OpsError::Crypto`] while doing `op`.
    pub fn crypto(op: impl Into<String>, reason: impl std::fmt::Display) -> Self {
        OpsError::Crypto { op: op.into(), reason: reason.to_string() }
    }
}
