//! The navifleet wire contract: every key expression, every message and its codec, and the one
//! place a Zenoh session is configured. Every navifleet binary talks through this crate; it
//! depends on no other navifleet crate and never on Burn.
//!
//! # Layout
//!
//! | module | what |
//! |---|---|
//! | [`ids`] | validated path segments: [`Deployment`], [`WorkerId`], [`RobotId`], [`CheckpointId`], ... |
//! | [`keys`] | the key space `nf/<deployment>/...`: one constructor + parser (+ wildcard) per family |
//! | [`envelope`] | `b"NF"` · version · kind · length · bincode body; [`encode`], [`decode`], [`peek_kind`] |
//! | [`kind`] | the kind table: [`Kind`] codes and size limits, the [`Message`] trait, [`AnyMessage`] |
//! | [`messages`] | message types per plane: data, sample batches, eval, checkpoint, fleet |
//! | [`network`] | [`NetworkConfig`] → `zenoh::Config` ([`zenoh_config`]), [`open_session`], defaults |
//! | [`args`] | [`NetworkArgs`]: the clap flags every binary flattens |
//! | [`traffic`] | [`TrafficClass`] → Zenoh priority / congestion control |
//! | [`envclient`] | the environment protocol's client: [`EnvClient`] (reset / act an outside simulator, bounded, retried) |
//! | [`desired`] | per-robot desired state with history: [`DesiredPublisher`] (controller), [`watch_desired`] (agent) |
//! | [`transfer`] | checkpoint transfer: [`TrainerKey`]/[`TrustedKeys`] signing, [`CheckpointStore`], [`CheckpointServer`], [`CheckpointFetcher`] |
//! | [`error`] | [`Error`], [`Result`] |
//! | `testkit` | (feature `testkit`) loopback sessions, `ztimeout!` |
//!
//! # Use
//!
//! ```no_run
//! # async fn demo() -> navifleet_protocol::Result<()> {
//! use navifleet_protocol::{encode, decode, Keys, Deployment, WorkerId, ShardAnnouncement, TrafficClass};
//! let keys = Keys::new(Deployment::new("lab")?);
//! let me = WorkerId::new("w1")?;
//! let session = navifleet_protocol::open_session(&Default::default()).await?;
//! let msg = ShardAnnouncement { worker: me.clone(), incarnation: 7, seq: 0, sample_config: [0; 32], shards: vec![] };
//! let publisher = TrafficClass::Control.apply(session.declare_publisher(keys.shards(&me))).await
//!     .map_err(|e| navifleet_protocol::Error::Zenoh { op: "declare publisher".into(), source: e })?;
//! publisher.put(encode(&msg)?).await.ok();
//! // ... and on the receiving side:
//! # let bytes = encode(&msg)?;
//! let back: ShardAnnouncement = decode(&bytes)?;
//! # Ok(()) }
//! ```
//!
//! Fuzzing: `protocol/fuzz` (cargo-fuzz, nightly) and `tests/fuzz_decode.rs` (stable, bounded by
//! `NAVIFLEET_FUZZ_SECS`, run in CI); see `protocol/README.md`.

#![deny(missing_docs)]

pub mod args;
pub mod desired;
pub mod envclient;
pub mod envelope;
pub mod error;
pub mod ids;
pub mod keys;
pub mod kind;
pub mod messages;
pub mod network;
#[cfg(feature = "testkit")]
pub mod testkit;
pub mod traffic;
pub mod transfer;

pub use args::NetworkArgs;
pub use desired::{DesiredPublisher, DesiredWatcher, watch_desired};
pub use envclient::{EnvClient, EnvClientConfig, EnvError};
pub use envelope::{HEADER_LEN, Header, MAGIC, PROTOCOL_VERSION, decode, encode, peek_header, peek_kind};
pub use error::{Error, Result};
pub use ids::{CheckpointId, Deployment, EnvId, EpisodeId, RobotId, RolloutId, ShardId, WorkerId};
pub use keys::Keys;
pub use kind::{AnyMessage, Kind, Message, RETIRED_CODES, SizeClass, Validate, decode_any};
pub use messages::*;
pub use network::{Mode, NetworkConfig, Role, open_session, zenoh_config};
pub use traffic::{TrafficClass, TrafficSettings};
pub use transfer::{
    CheckpointFetcher, CheckpointServer, CheckpointStore, FetchConfig, FetchOutcome, FetchProgress, LatestWatcher,
    ManifestDraft, PublicKey, ServerStats, TrainerKey, TransferError, TrustedKeys, watch_latest,
};
