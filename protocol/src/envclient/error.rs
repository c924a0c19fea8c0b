//! [`EnvError`]: why a request to an environment server failed, with the key it went to.

use crate::error::Error;
use crate::messages::EnvErrorKind;

/// A failed reset or act (see [`super::EnvClient`]).
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// A client setting is out of range; `field` names it.
    #[error("environment client config: {field}: {reason}")]
    Config {
        /// The setting, e.g. `act_timeout_ms`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// Nobody answered within the timeouts, after every attempt.
    #[error(
        "no environment server answered on {key} ({attempts} attempts over {waited_ms} ms): is it running, in this \
         deployment, with this environment id?"
    )]
    NoReply {
        /// The key queried.
        key: String,
        /// Queries sent.
        attempts: u32,
        /// Time spent waiting, ms.
        waited_ms: u64,
    },
    /// The server answered with an `EnvRefusal`.
    #[error("the environment server on {key} refused: {kind:?}: {message}")]
    Refused {
        /// The key queried.
        key: String,
        /// The refusal's kind.
        kind: EnvErrorKind,
        /// The server's reason.
        message: String,
    },
    /// The reply does not decode: not an envelope, another protocol version, over its size
    /// class, broken invariants. The source says which (a version mismatch names the side to
    /// upgrade).
    #[error("the environment server on {key} sent a reply this build cannot read: {source}")]
    Undecodable {
        /// The key queried.
        key: String,
        /// The decoder's error.
        #[source]
        source: Error,
    },
    /// The reply decodes but does not answer the request (another episode or step, an image
    /// or map over the client's limits, a Zenoh error reply).
    #[error("bad reply from the environment server on {key}: {reason}")]
    BadReply {
        /// The key queried.
        key: String,
        /// What is wrong with it.
        reason: String,
    },
    /// `act` without a running episode (before `reset`, or after the environment said done).
    #[error("no episode is running on environment {env}: reset first")]
    NoEpisode {
        /// The environment id.
        env: String,
    },
    /// Encoding the request, or a Zenoh operation, failed.
    #[error(transparent)]
    Protocol(#[from] Error),
}

impl EnvError {
    /// True when nobody answered (the server may simply not be up yet).
    pub fn is_no_reply(&self) -> bool {
        matches!(self, EnvError::NoReply { .. })
    }
}
