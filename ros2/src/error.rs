//! The crate's one error type: every input it parses (a payload, a name, a key expression, a
//! token, an attachment, a message definition) fails with a variant that says which and why.

/// What went wrong.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A CDR payload did not encode or decode as `type_name`.
    #[error("CDR {type_name}: {reason}")]
    Cdr {
        /// The ROS type.
        type_name: &'static str,
        /// Why.
        reason: String,
    },
    /// A `.msg` definition is malformed or refers to an unknown type.
    #[error("message definition {type_name}: {reason}")]
    Definition {
        /// The type being defined.
        type_name: String,
        /// Why.
        reason: String,
    },
    /// Not a valid ROS name (node, namespace or topic).
    #[error("ROS name {name:?}: {reason}")]
    Name {
        /// The name as given.
        name: String,
        /// The rule it breaks.
        reason: String,
    },
    /// An rmw_zenoh key expression, liveliness token or attachment that does not parse.
    #[error("rmw_zenoh {what}: {reason}")]
    Wire {
        /// Which part of the format.
        what: &'static str,
        /// Why.
        reason: String,
    },
    /// The Zenoh session refused an operation.
    #[error("zenoh {what}: {reason}")]
    Zenoh {
        /// The operation.
        what: &'static str,
        /// Zenoh's message.
        reason: String,
    },
}

/// The crate's result.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// A [`Error::Wire`] error.
    pub(crate) fn wire(what: &'static str, reason: impl Into<String>) -> Self {
        Error::Wire { what, reason: reason.into() }
    }
}
