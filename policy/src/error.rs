//! The policy crate's one error type.

use std::path::PathBuf;

/// Everything that can go wrong in the policy crate: configuration, shapes, checkpoints, devices.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// A configuration field holds a value the model cannot be built with.
    #[error("invalid policy config: `{field}` {reason}")]
    InvalidConfig {
        /// Dotted path of the offending field, e.g. `unet.down_dims`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// An input tensor does not have the shape the operation expects.
    #[error("{op}: expected shape {expected}, got {got:?}")]
    Shape {
        /// The operation that checked the shape.
        op: &'static str,
        /// The expected shape, written for humans (e.g. `[B, 12, 96, 96]`).
        expected: String,
        /// The shape that was passed.
        got: Vec<usize>,
    },
    /// The requested device is unknown or its backend was not compiled in.
    #[error("device `{spec}`: {reason}")]
    Device {
        /// The device string as given by the user.
        spec: String,
        /// Why it cannot be used.
        reason: String,
    },
    /// Reading or writing a checkpoint file failed.
    #[error("checkpoint {path}: {source}")]
    Io {
        /// The file involved.
        path: PathBuf,
        /// The underlying I/O error.
        source: std::io::Error,
    },
    /// A checkpoint's tensors do not match the model (strict loading).
    #[error("checkpoint tensors do not match the model: missing {missing:?}, unexpected {unexpected:?}{detail}")]
    TensorMismatch {
        /// Tensors the model has that the file lacks.
        missing: Vec<String>,
        /// Tensors in the file that the model does not have.
        unexpected: Vec<String>,
        /// Further detail (shape or dtype errors), already formatted; empty if none.
        detail: String,
    },
    /// A checkpoint sidecar (config / action stats) could not be parsed.
    #[error("checkpoint sidecar {path}: {reason}")]
    Sidecar {
        /// The sidecar file.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
    /// A PyTorch state-dict file is not one this crate imports (container, dtype, contents).
    #[error("{path}: {reason}")]
    TorchFile {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The safetensors store reported an error.
    #[error("safetensors: {0}")]
    Store(String),
    /// The operation needs a prior or head the configuration does not have.
    #[error("{0}")]
    Unsupported(String),
}

/// `Result` with [`PolicyError`].
pub type Result<T, E = PolicyError> = std::result::Result<T, E>;

impl PolicyError {
    /// Shorthand for [`PolicyError::InvalidConfig`].
    pub fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::InvalidConfig { field: field.into(), reason: reason.into() }
    }
}
