//! The crate's one error type. Decoding failures are split finely on purpose: a receiver that
//! reassembles data from chunks needs "need more bytes" ([`Error::Truncated`]) apart from
//! "this will never parse" ([`Error::Malformed`]), and an operator needs a version mismatch to say
//! which side to upgrade.

use crate::envelope::PROTOCOL_VERSION;

/// Every failure of the protocol crate: decoding, key parsing, configuration, Zenoh setup.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Fewer bytes than the envelope header or its declared body length.
    #[error("truncated message: need {need} bytes, have {have}")]
    Truncated {
        /// Bytes needed to finish the envelope (header + declared body).
        need: usize,
        /// Bytes available.
        have: usize,
    },
    /// The payload does not start with the navifleet magic: not a navifleet message at all.
    #[error("not a navifleet message: magic {got:02x?}, expected \"NF\"")]
    BadMagic {
        /// The first two bytes received.
        got: [u8; 2],
    },
    /// The peer speaks a protocol version this build cannot read.
    #[error(
        "peer speaks navifleet protocol v{got}, this build supports v{supported}: upgrade {}",
        if *got > *supported { "this node" } else { "the peer" }
    )]
    UnsupportedVersion {
        /// Version in the received header.
        got: u16,
        /// The one version this build speaks ([`PROTOCOL_VERSION`]).
        supported: u16,
    },
    /// The kind code is not one this build knows.
    #[error("unknown message kind 0x{code:04x} (protocol v{PROTOCOL_VERSION})")]
    UnknownKind {
        /// The kind code received.
        code: u16,
    },
    /// A valid message of another kind than the one asked for.
    #[error("expected a {expected} message, got {got}")]
    KindMismatch {
        /// The kind the caller decodes.
        expected: &'static str,
        /// The kind in the header.
        got: &'static str,
    },
    /// The declared (or, when encoding, actual) body length is over the kind's limit.
    #[error("{kind} body of {len} bytes exceeds its limit of {limit} bytes")]
    TooLarge {
        /// Message kind name.
        kind: &'static str,
        /// Body length in bytes.
        len: usize,
        /// The kind's limit in bytes.
        limit: usize,
    },
    /// The body is complete but does not decode as the declared kind (or has trailing bytes).
    #[error("malformed {kind} message: {reason}")]
    Malformed {
        /// Message kind name.
        kind: &'static str,
        /// What was wrong.
        reason: String,
    },
    /// The body decodes but breaks an invariant of its kind (e.g. an image buffer that does not
    /// match its declared shape).
    #[error("invalid {kind} message: field `{field}` {reason}")]
    Invalid {
        /// Message kind name.
        kind: &'static str,
        /// The offending field, as a path (`samples[3].obs`).
        field: String,
        /// What was wrong.
        reason: String,
    },
    /// Serialising a message failed (does not happen for the types of this crate).
    #[error("cannot encode {kind} message: {reason}")]
    Encode {
        /// Message kind name.
        kind: &'static str,
        /// bincode's message.
        reason: String,
    },
    /// A path segment (deployment, worker, robot, checkpoint, ... id) is not `[A-Za-z0-9_-]{1,64}`.
    #[error("invalid {what} {value:?}: {reason}")]
    InvalidId {
        /// Which id (`worker id`, `deployment`, ...).
        what: &'static str,
        /// The rejected value.
        value: String,
        /// Why it was rejected.
        reason: &'static str,
    },
    /// A key expression does not belong to the family it was parsed as.
    #[error("key {key:?} is not a {family} key: {reason}")]
    InvalidKey {
        /// The key as received.
        key: String,
        /// The family it was parsed as (its template).
        family: &'static str,
        /// Why it does not match.
        reason: String,
    },
    /// A configuration value is out of range; `field` names it.
    #[error("invalid network config: `{field}` {reason}")]
    Config {
        /// The bad field (`connect`, `lease_ms`, `cfg[2]`, ...).
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// Zenoh refused an operation (config key, session open, declaration).
    #[error("zenoh: {op}: {source}")]
    Zenoh {
        /// The failed operation (`open session`, `insert cfg listen/endpoints`, ...).
        op: String,
        /// Zenoh's error.
        #[source]
        source: zenoh::Error,
    },
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// A [`Error::Config`] for `field`.
    pub(crate) fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Config { field: field.into(), reason: reason.into() }
    }

    /// A [`Error::Zenoh`] for operation `op`.
    pub fn zenoh(op: impl Into<String>, source: zenoh::Error) -> Self {
        Error::Zenoh { op: op.into(), source }
    }

    /// True for [`Error::Truncated`]: more bytes may still turn this into a message.
    pub fn is_truncated(&self) -> bool {
        matches!(self, Error::Truncated { .. })
    }
}
