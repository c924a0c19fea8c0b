//! Checkpoint distribution: signed manifests, announcements and chunked transfer (filled in by
//! the checkpoint issue; signing and verification with ed25519 live there, the canonical bytes
//! to sign live here).

use serde::{Deserialize, Serialize};

use super::eval::EvalSummary;
use super::{WirePrior, invalid};
use crate::error::Result;
use crate::ids::CheckpointId;
use crate::kind::{Kind, Validate};

/// Largest checkpoint chunk. Chunks are small enough to retry cheaply and to stay far below the
/// bulk envelope limit.
pub const MAX_CHUNK_SIZE: u32 = 16 << 20;
/// Prefix of [`CheckpointManifest::signing_bytes`]: a signature over a manifest can never be
/// replayed as a signature over another kind of navifleet data.
pub const MANIFEST_SIGNING_DOMAIN: &[u8] = b"navifleet/checkpoint-manifest/v1\0";
/// Checkpoint layout version this build writes and reads.
pub const CHECKPOINT_FORMAT_VERSION: u32 = 1;

/// Per-dimension min/max of the normalised waypoint deltas the model was trained with; an agent
/// must un-normalise with exactly these.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WireActionStats {
    /// Minimum of (dx, dy).
    pub min: [f64; 2],
    /// Maximum of (dx, dy).
    pub max: [f64; 2],
}

/// Everything a manifest says, i.e. everything the signature covers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManifestContent {
    /// Checkpoint layout version ([`CHECKPOINT_FORMAT_VERSION`]); a reader refuses newer ones.
    pub format_version: u32,
    /// sha256 (hex) of the weight blob (the concatenation of all chunks): content addressing.
    pub id: CheckpointId,
    /// The checkpoint this one was trained or fine-tuned from, for lineage and rollback.
    pub parent: Option<CheckpointId>,
    /// The policy's model config as JSON, exactly as the policy crate writes it: the agent
    /// rebuilds the model from it, the protocol does not interpret it.
    pub model_config_json: String,
    /// Action normalisation the model was trained with.
    pub action_stats: WireActionStats,
    /// The prior the checkpoint is meant to run with.
    pub prior: WirePrior,
    /// Optimiser steps taken.
    pub step: u64,
    /// Epoch at the time of the checkpoint.
    pub epoch: u64,
    /// Opaque data-loader cursor (ledger position, shuffle seed) so training resumes mid-epoch.
    #[serde(with = "serde_bytes")]
    pub loader_cursor: Vec<u8>,
    /// Evaluation summary if the checkpoint has been evaluated.
    pub eval: Option<EvalSummary>,
    /// Bytes per chunk (the last may be shorter).
    pub chunk_size: u32,
    /// Size of the weight blob.
    pub total_size: u64,
    /// sha256 of each chunk, so a fetcher verifies each chunk as it arrives and refetches only
    /// bad ones.
    #[serde(with = "chunk_hashes")]
    pub chunk_sha256: Vec<[u8; 32]>,
    /// Unix time of creation, milliseconds.
    pub created_at_ms: u64,
    /// The trainer's ed25519 public key; agents accept only keys they are configured to trust.
    #[serde(with = "serde_bytes")]
    pub signer: [u8; 32],
}

impl ManifestContent {
    /// Chunks the blob is split into: `ceil(total_size / chunk_size)`.
    pub fn chunk_count(&self) -> u64 {
        if self.chunk_size == 0 { 0 } else { self.total_size.div_ceil(u64::from(self.chunk_size)) }
    }
}

/// A signed manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointManifest {
    /// What is signed.
    pub content: ManifestContent,
    /// ed25519 signature by `content.signer` over [`CheckpointManifest::signing_bytes`].
    #[serde(with = "serde_bytes")]
    pub signature: [u8; 64],
}

impl CheckpointManifest {
    /// The canonical bytes the signature covers: [`MANIFEST_SIGNING_DOMAIN`] followed by the
    /// bincode encoding of `content` (deterministic: fixed field order, no maps).
    pub fn signing_bytes(&self) -> Result<Vec<u8>> {
        let mut out = MANIFEST_SIGNING_DOMAIN.to_vec();
        bincode::serde::encode_into_std_write(&self.content, &mut out, bincode::config::standard())
            .map_err(|e| crate::Error::Encode { kind: Kind::CheckpointManifest.name(), reason: e.to_string() })?;
        Ok(out)
    }
}

impl Validate for CheckpointManifest {
    fn validate(&self) -> Result<()> {
        let c = &self.content;
        let bad = |field: &str, reason: String| Err(invalid(Kind::CheckpointManifest, field, reason));
        if c.chunk_size == 0 || c.chunk_size > MAX_CHUNK_SIZE {
            return bad("content.chunk_size", format!("is {}, must be 1..={MAX_CHUNK_SIZE}", c.chunk_size));
        }
        if c.chunk_sha256.len() as u64 != c.chunk_count() {
            let (n, want) = (c.chunk_sha256.len(), c.chunk_count());
            return bad("content.chunk_sha256", format!("has {n} hashes, total_size/chunk_size needs {want}"));
        }
        if c.id.as_str().len() != 64 || !c.id.as_str().bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f')) {
            return bad("content.id", "must be 64 lowercase hex digits (a sha256)".into());
        }
        Ok(())
    }
}

/// `Vec<[u8; 32]>` as one length-prefixed byte string (32 bytes per hash) rather than a sequence
/// of 32-tuples: compact, and decoded with one bounded allocation.
mod chunk_hashes {
    use serde::{Deserialize, Deserializer, Serializer, de::Error};

    pub fn serialize<S: Serializer>(hashes: &[[u8; 32]], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(&hashes.concat())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<[u8; 32]>, D::Error> {
        let flat: serde_bytes::ByteBuf = Deserialize::deserialize(d)?;
        if !flat.len().is_multiple_of(32) {
            return Err(D::Error::custom("chunk hash list is not a multiple of 32 bytes"));
        }
        let hash = |chunk: &[u8]| {
            let mut h = [0; 32];
            h.copy_from_slice(chunk);
            h
        };
        Ok(flat.chunks_exact(32).map(hash).collect())
    }
}

/// A new checkpoint is available (published on `ckpt/latest` with history).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointAnnouncement {
    /// The checkpoint; fetch its manifest from `ckpt/<id>/manifest`.
    pub id: CheckpointId,
    /// Its parent.
    pub parent: Option<CheckpointId>,
    /// Optimiser steps, so a subscriber can ignore announcements older than what it has.
    pub step: u64,
    /// Epoch.
    pub epoch: u64,
    /// Weight blob size, so a fetcher can check disk space before starting.
    pub total_size: u64,
    /// Unix time of creation, milliseconds.
    pub created_at_ms: u64,
    /// Evaluation summary, if evaluated.
    pub eval: Option<EvalSummary>,
}

impl Validate for CheckpointAnnouncement {}

/// Payload of a `get` on `ckpt/<id>/chunk/<n>`. The key alone addresses the chunk; the request
/// repeats it so a queryable can refuse a confused request instead of serving the wrong bytes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChunkRequest {
    /// The checkpoint.
    pub checkpoint: CheckpointId,
    /// The chunk index.
    pub index: u32,
}

impl Validate for ChunkRequest {}

/// One chunk of a checkpoint's weight blob (the reply to a chunk `get`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Chunk {
    /// The checkpoint.
    pub checkpoint: CheckpointId,
    /// The chunk index.
    pub index: u32,
    /// The bytes; verified against the manifest's `chunk_sha256[index]`.
    #[serde(with = "serde_bytes")]
    pub bytes: Vec<u8>,
}

impl Validate for Chunk {
    fn validate(&self) -> Result<()> {
        if self.bytes.len() > MAX_CHUNK_SIZE as usize {
            return Err(invalid(Kind::Chunk, "bytes", format!("{} bytes exceed {MAX_CHUNK_SIZE}", self.bytes.len())));
        }
        Ok(())
    }
}
