//! Validated identifiers that appear as key-expression path segments.
//!
//! Every id that can end up inside a key (`nf/<deployment>/workers/<worker>`) is one of these
//! newtypes, so a `*`, `$`, `/`, `#` or `?` can never change the meaning of a key: the only way to
//! build one is [`new`](WorkerId::new), which checks `[A-Za-z0-9_-]{1,64}`, and deserialising
//! goes through the same check (a message naming a bad id fails to decode).

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Longest allowed path segment, in bytes.
pub const MAX_SEGMENT_LEN: usize = 64;

/// Checks that `value` is a safe key segment: 1–64 characters of `[A-Za-z0-9_-]`.
pub fn validate_segment(what: &'static str, value: &str) -> Result<()> {
    let reason = if value.is_empty() {
        Some("must not be empty")
    } else if value.len() > MAX_SEGMENT_LEN {
        Some("must be at most 64 characters")
    } else if !value.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-') {
        Some("may only contain A-Z, a-z, 0-9, '_' and '-' (no '*', '$', '/', '#', '?')")
    } else {
        None
    };
    match reason {
        Some(reason) => Err(Error::InvalidId { what, value: value.to_owned(), reason }),
        None => Ok(()),
    }
}

macro_rules! segment_id {
    ($(#[$doc:meta])* $name:ident, $what:literal) => {
        $(#[$doc])*
        #[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
        #[serde(try_from = "String", into = "String")]
        pub struct $name(String);

        impl $name {
            /// Validates `value` as a key segment (`[A-Za-z0-9_-]{1,64}`).
            pub fn new(value: impl Into<String>) -> Result<Self> {
                let value = value.into();
                validate_segment($what, &value)?;
                Ok(Self(value))
            }

            /// The id as it appears in keys.
            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl TryFrom<String> for $name {
            type Error = Error;
            fn try_from(value: String) -> Result<Self> {
                Self::new(value)
            }
        }

        impl std::str::FromStr for $name {
            type Err = Error;
            fn from_str(value: &str) -> Result<Self> {
                Self::new(value)
            }
        }

        impl From<$name> for String {
            fn from(id: $name) -> String {
                id.0
            }
        }

        impl AsRef<str> for $name {
            fn as_ref(&self) -> &str {
                &self.0
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }
    };
}

segment_id!(
    /// An installation's name: the `<deployment>` in `nf/<deployment>/...`, so that several
    /// installations (a CI run, a staging fleet) can share one Zenoh network without crosstalk.
    Deployment,
    "deployment"
);
segment_id!(
    /// A data/eval worker, as named in its liveliness token and its per-worker keys.
    WorkerId,
    "worker id"
);
segment_id!(
    /// A robot running the fleet agent.
    RobotId,
    "robot id"
);
segment_id!(
    /// A checkpoint: the lowercase sha256 hex of its content (64 characters).
    CheckpointId,
    "checkpoint id"
);
segment_id!(
    /// An episode recorded on a robot (or imported), unique per robot.
    EpisodeId,
    "episode id"
);
segment_id!(
    /// A shard: content-derived (see [`ShardId::from_content_hash`]) so that two workers holding the
    /// same episode file announce the same shard and the trainer counts its samples once.
    ShardId,
    "shard id"
);
segment_id!(
    /// A staged rollout (canary, waves) of one checkpoint to a robot group.
    RolloutId,
    "rollout id"
);

segment_id!(
    /// An environment server (an outside simulator serving `env/<env>/reset` and `env/<env>/act`).
    EnvId,
    "environment id"
);

impl ShardId {
    /// The shard id of an episode file: the first 16 bytes of its sha256, as 32 lowercase hex digits.
    pub fn from_content_hash(sha256: &[u8; 32]) -> Self {
        Self(hex::encode(&sha256[..16]))
    }
}

impl CheckpointId {
    /// The checkpoint id of content with this sha256: all 32 bytes as 64 lowercase hex digits.
    pub fn from_sha256(sha256: &[u8; 32]) -> Self {
        Self(hex::encode(sha256))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_safe_segments() {
        for ok in ["a", "worker-07", "Robot_1", &"x".repeat(64)] {
            assert!(WorkerId::new(ok).is_ok(), "{ok}");
        }
    }

    #[test]
    fn refuses_wildcards_separators_and_empty() {
        for bad in ["", "*", "**", "a*", "$x", "a/b", "#", "a?b", "a b", "é", &"x".repeat(65)] {
            let err = WorkerId::new(bad).unwrap_err();
            assert!(matches!(err, Error::InvalidId { what: "worker id", .. }), "{bad}: {err}");
        }
    }

    #[test]
    fn deserialising_validates() {
        let json = serde_json::to_string("a/b").unwrap();
        assert!(serde_json::from_str::<RobotId>(&json).is_err());
        let ok: RobotId = serde_json::from_str("\"r1\"").unwrap();
        assert_eq!(ok.as_str(), "r1");
    }

    #[test]
    fn content_ids() {
        let h = [0xab; 32];
        assert_eq!(ShardId::from_content_hash(&h).as_str(), "ab".repeat(16));
        assert_eq!(CheckpointId::from_sha256(&h).as_str().len(), 64);
    }
}
