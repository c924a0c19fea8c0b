//! Message types, one file per plane (and one for rollout administration, one for the
//! environment protocol). Plain serde structs:
//! every field carries a doc comment saying why it exists; invariants beyond the serde shape are
//! in each type's [`Validate`](crate::Validate) impl, which runs on both encode and decode.
//!
//! Conventions: times are milliseconds (`_ms`, unix epoch where absolute, durations otherwise);
//! sizes are bytes; hashes are raw sha256 (`[u8; 32]`) on the wire and hex only in ids and keys.

pub mod checkpoint;
pub mod data;
pub mod environment;
pub mod eval;
pub mod fleet;
pub mod rollout;
pub mod rollout_reply;
pub mod sample;

pub use checkpoint::*;
pub use data::*;
pub use environment::*;
pub use eval::*;
pub use fleet::*;
pub use rollout::*;
pub use rollout_reply::*;
pub use sample::*;

use serde::{Deserialize, Serialize};

use crate::error::Error;

/// Which prior generates the bridge's starting action x_T (mirrors the policy crate's `PriorKind`;
/// `protocol` does not depend on the model crate).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum WirePrior {
    /// x_T ~ N(0, I).
    Gaussian,
    /// The rule-based ("handcraft") parabola.
    Rule,
    /// A sample from the pre-trained CVAE.
    Cvae,
}

/// A [`Error::Invalid`] for `kind`'s `field`.
pub(crate) fn invalid(kind: crate::Kind, field: impl Into<String>, reason: impl Into<String>) -> Error {
    Error::Invalid { kind: kind.name(), field: field.into(), reason: reason.into() }
}

/// Fails unless `value.len() <= max` (strings that end up in logs and file names).
pub(crate) fn check_len(kind: crate::Kind, field: &str, value: &str, max: usize) -> crate::Result<()> {
    if value.len() > max {
        Err(invalid(kind, field, format!("is {} bytes, at most {max} allowed", value.len())))
    } else {
        Ok(())
    }
}
