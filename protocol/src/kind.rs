//! Message kinds: the one table tying each Rust message type to its wire code and size limit.
//!
//! The table is a macro invocation so that [`Kind`], the [`Message`] impls and [`AnyMessage`]
//! are generated from the same lines and cannot disagree. Codes are grouped by plane
//! (0x01xx data, 0x02xx eval, 0x03xx checkpoints, 0x04xx fleet, 0x05xx rollout administration,
//! 0x06xx environment servers);
//! a code is never reused once released: retire it and take a new one.

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::error::Result;
use crate::messages::*;

/// How large a kind's body may be. Checked against the declared length before anything is
/// allocated, and used as bincode's allocation limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SizeClass {
    /// Control messages (leases revokes, credits, heartbeats, statuses): 64 KiB.
    Control,
    /// Larger metadata (shard lists, lease index lists, manifests): 4 MiB.
    Document,
    /// Bulk data (sample batches, checkpoint and episode chunks): 64 MiB.
    Bulk,
}

impl SizeClass {
    /// The largest body of this class, in bytes.
    pub const fn limit(self) -> usize {
        match self {
            SizeClass::Control => 64 << 10,
            SizeClass::Document => 4 << 20,
            SizeClass::Bulk => 64 << 20,
        }
    }
}

/// Semantic checks a decoded (or about-to-be-encoded) message must pass beyond its serde shape.
pub trait Validate {
    /// `Ok` if the message's invariants hold; otherwise [`crate::Error::Invalid`] naming the field.
    fn validate(&self) -> Result<()> {
        Ok(())
    }
}

/// A type that travels in an envelope. Implemented only by the kind table below.
pub trait Message: Serialize + DeserializeOwned + Validate {
    /// The wire kind of this type.
    const KIND: Kind;
}

macro_rules! kinds {
    ($( $(#[$doc:meta])* $ty:ident = $code:literal, $class:ident; )*) => {
        /// Every message kind this build speaks.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
        #[repr(u16)]
        pub enum Kind {
            $( $(#[$doc])* $ty = $code, )*
        }

        impl Kind {
            /// All kinds, in code order.
            pub const ALL: &'static [Kind] = &[$(Kind::$ty),*];

            /// The kind with wire code `code`, if this build knows it.
            pub fn from_code(code: u16) -> Option<Kind> {
                match code {
                    $( $code => Some(Kind::$ty), )*
                    _ => None,
                }
            }

            /// The type name, for errors and logs.
            pub fn name(self) -> &'static str {
                match self {
                    $( Kind::$ty => stringify!($ty), )*
                }
            }

            /// The kind's size class.
            pub fn size_class(self) -> SizeClass {
                match self {
                    $( Kind::$ty => SizeClass::$class, )*
                }
            }
        }

        $( impl Message for $ty { const KIND: Kind = Kind::$ty; } )*

        /// A decoded message of any kind, for keys that carry several kinds
        /// (`train/lease/<w>`: grants and revokes) and for the fuzzer.
        #[derive(Debug, Clone, PartialEq)]
        #[allow(clippy::large_enum_variant)]
        pub enum AnyMessage {
            $( $(#[$doc])* $ty($ty), )*
        }

        impl AnyMessage {
            /// The kind of the message held.
            pub fn kind(&self) -> Kind {
                match self {
                    $( AnyMessage::$ty(_) => Kind::$ty, )*
                }
            }

            /// Encodes the held message in an envelope.
            pub fn encode(&self) -> Result<Vec<u8>> {
                match self {
                    $( AnyMessage::$ty(m) => crate::envelope::encode(m), )*
                }
            }
        }

        /// Decodes an envelope of whatever kind its header names.
        pub fn decode_any(bytes: &[u8]) -> Result<AnyMessage> {
            match crate::envelope::peek_header(bytes)?.kind {
                $( Kind::$ty => crate::envelope::decode::<$ty>(bytes).map(AnyMessage::$ty), )*
            }
        }
    };
}

kinds! {
    /// A worker's shards.
    ShardAnnouncement = 0x0101, Document;
    /// A lease on (part of) a shard, trainer → worker.
    LeaseGrant = 0x0102, Document;
    /// Withdraws a lease.
    LeaseRevoke = 0x0103, Control;
    /// Built samples of a lease, worker → trainer.
    SampleBatch = 0x0104, Bulk;
    /// Flow-control credit, trainer → worker.
    Credit = 0x0105, Control;
    /// Worker heartbeat and progress.
    WorkerProgress = 0x0106, Control;
    /// A lease was completed.
    LeaseDone = 0x0107, Control;
    /// A lease could not be completed.
    LeaseFailed = 0x0108, Control;
    /// An evaluation job, trainer → worker (since it carries an oracle; was 0x0201).
    EvalJob = 0x0203, Document;
    /// Per-episode evaluation metrics, worker → trainer (since they carry the failure class and
    /// the localisation error; was 0x0202).
    EvalResult = 0x0204, Control;
    /// A signed checkpoint manifest.
    CheckpointManifest = 0x0301, Document;
    /// A new checkpoint is available.
    CheckpointAnnouncement = 0x0302, Control;
    /// Request for one checkpoint chunk.
    ChunkRequest = 0x0303, Control;
    /// One checkpoint chunk.
    Chunk = 0x0304, Bulk;
    /// The checkpoint a robot should run.
    FleetDesired = 0x0401, Control;
    /// A robot's version and health.
    FleetStatus = 0x0402, Control;
    /// A robot has an episode to upload.
    EpisodeOffer = 0x0403, Control;
    /// One chunk of an uploaded episode.
    EpisodeChunk = 0x0404, Bulk;
    /// An episode was durably ingested.
    EpisodeAck = 0x0405, Control;
    /// An operator's request to the rollout daemon (query payload on `rollout/admin`).
    RolloutRequest = 0x0501, Control;
    /// The rollout daemon's answer (views of rollouts and the fleet).
    RolloutReply = 0x0502, Document;
    /// Start an episode in an environment server (query payload on `env/<env>/reset`).
    EnvReset = 0x0601, Control;
    /// The episode started: map, goal, first observation (reply on `env/<env>/reset`; bulk: the
    /// map's images).
    EnvStarted = 0x0602, Bulk;
    /// One control period's action (query payload on `env/<env>/act`).
    EnvAct = 0x0603, Control;
    /// The observation after an action, with done and info (reply on `env/<env>/act`).
    EnvStep = 0x0604, Document;
    /// An environment server's refusal of a reset or an act.
    EnvRefusal = 0x0605, Control;
}

/// Codes of kinds whose layout changed: a reader reports them as unknown, and no kind may take
/// them again, so a peer on the old layout is refused with `UnknownKind` instead of misread.
/// `0x0201` / `0x0202`: `EvalJob` / `EvalResult` before the oracle and failure-class fields.
pub const RETIRED_CODES: &[u16] = &[0x0201, 0x0202];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retired_codes_stay_unknown() {
        for code in RETIRED_CODES {
            assert_eq!(Kind::from_code(*code), None, "0x{code:04x} is retired");
        }
        assert_eq!(Kind::from_code(0x0203), Some(Kind::EvalJob));
        assert_eq!(Kind::from_code(0x0204), Some(Kind::EvalResult));
    }

    #[test]
    fn codes_round_trip_and_are_unique() {
        let mut codes: Vec<u16> = Kind::ALL.iter().map(|k| *k as u16).collect();
        for k in Kind::ALL {
            assert_eq!(Kind::from_code(*k as u16), Some(*k));
        }
        codes.sort_unstable();
        codes.dedup();
        assert_eq!(codes.len(), Kind::ALL.len());
        assert_eq!(Kind::from_code(0), None);
        assert_eq!(Kind::from_code(0xffff), None);
    }

    #[test]
    fn limits_are_as_documented() {
        assert_eq!(Kind::SampleBatch.size_class().limit(), 64 * 1024 * 1024);
        assert_eq!(Kind::Credit.size_class().limit(), 64 * 1024);
        assert!(Kind::ALL.iter().all(|k| k.size_class().limit() <= crate::envelope::MAX_BODY_LEN));
    }
}
