//! [`CheckpointFetcher`]: pulls a checkpoint from whichever holders answer, verifies it and
//! moves it into a [`CheckpointStore`].
//!
//! 1. Already in the destination store (and its manifest is trusted): done.
//! 2. Query `ckpt/<id>/manifest`; accept the first reply that decodes, is signed by a
//!    [`TrustedKeys`] signer, names `id` and has a supported format version. Nothing is written
//!    before this point, so an untrusted manifest leaves no trace.
//! 3. Keep the transfer under `<dest>/.partial/<id>/` (`manifest.bin`, `blob.part` pre-sized to
//!    `total_size`). **Resume** by re-hashing: every chunk of an existing `blob.part` that
//!    matches its `chunk_sha256` is kept. No bitmap or journal can disagree with the data, and a
//!    torn write (crash mid-chunk, reordered writeback) simply fails its hash.
//! 4. Query the missing chunks, at most [`FetchConfig::in_flight`] at a time. Each reply is
//!    checked (envelope and size limits, checkpoint and index, exact length, then sha256) before
//!    it is written at its offset; a bad reply is logged, counted and the chunk re-queried, up to
//!    [`FetchConfig::attempts`] queries per chunk. When a chunk fails, no new chunks start but
//!    those in flight finish, so their bytes are kept for the next attempt.
//! 5. fsync, hash the whole blob (must equal `id`), [`CheckpointStore::insert_verified`], remove
//!    the partial directory.
//!
//! Chunk queries are sent with [`TrafficClass::Bulk`] and manifest queries with
//! [`TrafficClass::Control`]: Zenoh 1.10 routes a reply with its query's QoS, so this is what
//! keeps chunk replies from delaying control traffic, whatever the holder sets. Queries use no consolidation, so the first valid reply of
//! any holder is used at once and a corrupt reply from one holder does not hide a good one from
//! another. One fetch of a given id per destination store at a time (they would share
//! `blob.part`).

use std::fs::{File, OpenOptions};
use std::os::unix::fs::FileExt;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use sha2::{Digest, Sha256};
use tokio::task::JoinSet;
use zenoh::query::ConsolidationMode;

use super::error::{Result, TransferError};
use super::fsutil;
use super::signing::TrustedKeys;
use super::store::{CheckpointStore, MANIFEST_FILE, check_chunk_count, chunk_range, remove_any, scan_blob};
use crate::ids::CheckpointId;
use crate::keys::Keys;
use crate::messages::{CHECKPOINT_FORMAT_VERSION, CheckpointManifest, Chunk, ChunkRequest, ManifestContent};
use crate::traffic::TrafficClass;

/// Name of the partial blob in `<dest>/.partial/<id>/`.
pub const PARTIAL_BLOB_FILE: &str = "blob.part";

/// How a fetch paces and bounds itself.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FetchConfig {
    /// Timeout of one manifest or chunk query. Default 10 s.
    pub query_timeout: Duration,
    /// Queries per chunk (and for the manifest) before giving up. Default 3.
    pub attempts: u32,
    /// Chunk queries in flight at once. Default 4.
    pub in_flight: usize,
    /// Bound on the whole fetch ([`TransferError::Deadline`]). Default 30 min.
    pub deadline: Duration,
    /// Pause before a retry, multiplied by the attempt number. Default 200 ms.
    pub retry_backoff: Duration,
}

impl Default for FetchConfig {
    fn default() -> Self {
        Self {
            query_timeout: Duration::from_secs(10),
            attempts: 3,
            in_flight: 4,
            deadline: Duration::from_secs(30 * 60),
            retry_backoff: Duration::from_millis(200),
        }
    }
}

/// Progress of a fetch, reported after the resume scan and after every chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FetchProgress {
    /// Verified bytes on disk (reused + fetched).
    pub bytes_done: u64,
    /// Size of the blob.
    pub bytes_total: u64,
    /// Verified chunks on disk (reused + fetched).
    pub chunks_done: u64,
    /// Chunks of the blob.
    pub chunks_total: u64,
}

/// What a successful fetch did.
#[derive(Debug, Clone, PartialEq)]
pub struct FetchOutcome {
    /// The verified manifest, as stored.
    pub manifest: CheckpointManifest,
    /// Chunks received over the network.
    pub chunks_fetched: u64,
    /// Chunks found valid in a partial transfer and kept.
    pub chunks_reused: u64,
    /// Corrupt chunk replies (wrong length or hash) that were discarded and re-queried.
    pub corrupt_chunks_refetched: u64,
    /// The checkpoint was already in the destination store; nothing was transferred.
    pub already_present: bool,
}

/// Fetches checkpoints over one session; cheap to clone.
#[derive(Debug, Clone)]
pub struct CheckpointFetcher {
    session: zenoh::Session,
    keys: Keys,
    config: FetchConfig,
}

/// What one chunk task needs.
struct ChunkCtx {
    session: zenoh::Session,
    keys: Keys,
    config: FetchConfig,
    content: ManifestContent,
    file: Arc<File>,
    part: PathBuf,
}

struct ChunkDone {
    bytes: u64,
    corrupt: u32,
}

impl CheckpointFetcher {
    /// A fetcher querying on `session` within the deployment of `keys`.
    pub fn new(session: &zenoh::Session, keys: Keys, config: FetchConfig) -> Self {
        Self { session: session.clone(), keys, config }
    }

    /// The configuration.
    pub fn config(&self) -> &FetchConfig {
        &self.config
    }

    /// Queries the manifest of `id` and returns the first acceptable one (see the module docs).
    /// If replies came but none was acceptable, the refusal of the last one is returned
    /// ([`TransferError::UnknownSigner`], [`TransferError::BadSignature`],
    /// [`TransferError::IdMismatch`], ...) without further attempts; if nobody answered,
    /// [`TransferError::ManifestUnavailable`] after [`FetchConfig::attempts`] queries.
    pub async fn fetch_manifest(&self, id: &CheckpointId, trusted: &TrustedKeys) -> Result<CheckpointManifest> {
        let key = self.keys.ckpt_manifest(id);
        let attempts = self.config.attempts.max(1);
        for attempt in 1..=attempts {
            if attempt > 1 {
                tokio::time::sleep(self.config.retry_backoff * (attempt - 1)).await;
            }
            let replies = match TrafficClass::Control
                .apply(self.session.get(key.as_str()))
                .consolidation(ConsolidationMode::None)
                .timeout(self.config.query_timeout)
                .await
            {
                Ok(r) => r,
                Err(error) => {
                    tracing::warn!(%id, attempt, %error, "manifest query failed");
                    continue;
                }
            };
            let mut refusal = None;
            while let Ok(Ok(reply)) =
                tokio::time::timeout(self.config.query_timeout + Duration::from_secs(1), replies.recv_async()).await
            {
                let Ok(sample) = reply.result() else { continue };
                match accept_manifest(id, trusted, &sample.payload().to_bytes()) {
                    Ok(manifest) => return Ok(manifest),
                    Err(error) => {
                        tracing::warn!(%id, %error, replier = ?reply.replier_id(), "refusing a manifest");
                        refusal = Some(error);
                    }
                }
            }
            if let Some(error) = refusal {
                return Err(error);
            }
            tracing::debug!(%id, attempt, "no holder answered the manifest query");
        }
        Err(TransferError::ManifestUnavailable { id: id.clone(), attempts })
    }

    /// Fetches `id` into `dest` (see the module docs), calling `progress` as chunks land.
    /// Bounded by [`FetchConfig::deadline`]; on any failure the verified chunks stay in
    /// `<dest>/.partial/<id>/` and the next call resumes from them.
    pub async fn fetch(
        &self,
        id: &CheckpointId,
        trusted: &TrustedKeys,
        dest: &CheckpointStore,
        progress: impl FnMut(FetchProgress),
    ) -> Result<FetchOutcome> {
        let deadline = self.config.deadline;
        match tokio::time::timeout(deadline, self.fetch_inner(id, trusted, dest, progress)).await {
            Ok(result) => result,
            Err(_) => Err(TransferError::Deadline { id: id.clone(), deadline }),
        }
    }

    async fn fetch_inner(
        &self,
        id: &CheckpointId,
        trusted: &TrustedKeys,
        dest: &CheckpointStore,
        mut progress: impl FnMut(FetchProgress),
    ) -> Result<FetchOutcome> {
        let local = {
            let (dest, id) = (dest.clone(), id.clone());
            tokio::task::spawn_blocking(move || dest.manifest(&id)).await?
        };
        if let Ok(manifest) = local {
            trusted.verify(&manifest)?;
            let c = &manifest.content;
            let chunks = c.chunk_count();
            progress(FetchProgress {
                bytes_done: c.total_size,
                bytes_total: c.total_size,
                chunks_done: chunks,
                chunks_total: chunks,
            });
            return Ok(FetchOutcome {
                manifest,
                chunks_fetched: 0,
                chunks_reused: 0,
                corrupt_chunks_refetched: 0,
                already_present: true,
            });
        }

        let manifest = self.fetch_manifest(id, trusted).await?;
        let content = manifest.content.clone();
        let (file, part, chunk_ok) = {
            let (dest, manifest) = (dest.clone(), manifest.clone());
            tokio::task::spawn_blocking(move || prepare_partial(&dest, &manifest)).await??
        };
        let file = Arc::new(file);
        let chunks_total = content.chunk_count();
        let reused: Vec<u64> = (0..chunks_total).filter(|&i| chunk_ok[i as usize]).collect();
        let chunks_reused = reused.len() as u64;
        let mut bytes_done: u64 = reused.iter().filter_map(|&i| chunk_range(&content, i)).map(|(_, n)| n as u64).sum();
        let mut chunks_done = chunks_reused;
        let report = |bytes_done, chunks_done| FetchProgress {
            bytes_done,
            bytes_total: content.total_size,
            chunks_done,
            chunks_total,
        };
        progress(report(bytes_done, chunks_done));
        if chunks_reused > 0 {
            tracing::info!(%id, chunks_reused, chunks_total, "resuming a partial checkpoint transfer");
        }

        let ctx = Arc::new(ChunkCtx {
            session: self.session.clone(),
            keys: self.keys.clone(),
            config: self.config.clone(),
            content: content.clone(),
            file: file.clone(),
            part: part.clone(),
        });
        // check_chunk_count (in accept_manifest) keeps every index within u32.
        let mut missing = (0..chunks_total).filter(|&i| !chunk_ok[i as usize]).map(|i| i as u32);
        let mut tasks = JoinSet::new();
        let (mut fetched, mut corrupt) = (0u64, 0u64);
        let mut failure = None;
        loop {
            while failure.is_none() && tasks.len() < self.config.in_flight.max(1) {
                let Some(index) = missing.next() else { break };
                tasks.spawn(fetch_chunk(ctx.clone(), index));
            }
            let Some(joined) = tasks.join_next().await else { break };
            match joined.map_err(TransferError::from).and_then(|r| r) {
                Ok(done) => {
                    fetched += 1;
                    corrupt += u64::from(done.corrupt);
                    bytes_done += done.bytes;
                    chunks_done += 1;
                    progress(report(bytes_done, chunks_done));
                }
                Err(error) => {
                    failure.get_or_insert(error);
                }
            }
        }
        if let Some(error) = failure {
            let f = file.clone();
            // Best effort: make the verified chunks durable for the resume.
            let _ = tokio::task::spawn_blocking(move || f.sync_data()).await;
            return Err(error);
        }

        let (dest, m) = (dest.clone(), manifest.clone());
        tokio::task::spawn_blocking(move || finish(&dest, &m, &file, &part)).await??;
        Ok(FetchOutcome {
            manifest,
            chunks_fetched: fetched,
            chunks_reused,
            corrupt_chunks_refetched: corrupt,
            already_present: false,
        })
    }
}

/// Decodes and checks one manifest reply.
fn accept_manifest(id: &CheckpointId, trusted: &TrustedKeys, bytes: &[u8]) -> Result<CheckpointManifest> {
    let manifest: CheckpointManifest = crate::decode(bytes)?;
    trusted.verify(&manifest)?;
    let c = &manifest.content;
    if &c.id != id {
        return Err(TransferError::IdMismatch { expected: id.clone(), got: c.id.clone() });
    }
    if c.format_version > CHECKPOINT_FORMAT_VERSION {
        return Err(TransferError::UnsupportedFormat {
            id: id.clone(),
            got: c.format_version,
            supported: CHECKPOINT_FORMAT_VERSION,
        });
    }
    check_chunk_count(c)?;
    Ok(manifest)
}

/// Creates or reopens `<dest>/.partial/<id>/`, sizes `blob.part`, and re-hashes it.
fn prepare_partial(dest: &CheckpointStore, manifest: &CheckpointManifest) -> Result<(File, PathBuf, Vec<bool>)> {
    let content = &manifest.content;
    let dir = dest.partial_dir(&content.id);
    std::fs::create_dir_all(&dir).map_err(|e| TransferError::io("create directory", &dir, e))?;
    fsutil::replace(&dir.join(MANIFEST_FILE), &crate::encode(manifest)?, 0o644)?;
    let part = dir.join(PARTIAL_BLOB_FILE);
    let file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&part)
        .map_err(|e| TransferError::io("open", &part, e))?;
    let len = file.metadata().map_err(|e| TransferError::io("stat", &part, e))?.len();
    if len != content.total_size {
        file.set_len(content.total_size).map_err(|e| TransferError::io("resize", &part, e))?;
    }
    let scan = scan_blob(&file, &part, content, false)?;
    Ok((file, part, scan.chunk_ok))
}

/// fsyncs, checks the whole blob against the id, moves it into the store, drops the partial dir.
fn finish(dest: &CheckpointStore, manifest: &CheckpointManifest, file: &File, part: &std::path::Path) -> Result<()> {
    let id = &manifest.content.id;
    file.sync_all().map_err(|e| TransferError::io("fsync", part, e))?;
    let scan = scan_blob(file, part, &manifest.content, true)?;
    let whole = scan.sha256.map(|h| CheckpointId::from_sha256(&h));
    let dir = dest.partial_dir(id);
    if scan.chunk_ok.iter().any(|ok| !ok) || whole.as_ref() != Some(id) {
        // Every chunk matched a trusted manifest and yet the blob is wrong: the manifest itself
        // is inconsistent. Start from nothing next time.
        remove_any(&dir);
        return Err(TransferError::BlobMismatch {
            id: id.clone(),
            reason: "assembled blob does not hash to the checkpoint id".into(),
        });
    }
    dest.insert_verified(manifest, part)?;
    remove_any(&dir);
    Ok(())
}

/// Queries one chunk until a reply verifies or the attempts run out.
async fn fetch_chunk(ctx: Arc<ChunkCtx>, index: u32) -> Result<ChunkDone> {
    let c = &ctx.content;
    let id = &c.id;
    let key = ctx.keys.ckpt_chunk(id, index);
    let request = crate::encode(&ChunkRequest { checkpoint: id.clone(), index })?;
    let attempts = ctx.config.attempts.max(1);
    let mut corrupt = 0u32;
    for attempt in 1..=attempts {
        if attempt > 1 {
            tokio::time::sleep(ctx.config.retry_backoff * (attempt - 1)).await;
        }
        let replies = match TrafficClass::Bulk
            .apply(ctx.session.get(key.as_str()))
            .payload(request.clone())
            .consolidation(ConsolidationMode::None)
            .timeout(ctx.config.query_timeout)
            .await
        {
            Ok(r) => r,
            Err(error) => {
                tracing::warn!(%id, index, attempt, %error, "chunk query failed");
                continue;
            }
        };
        while let Ok(Ok(reply)) =
            tokio::time::timeout(ctx.config.query_timeout + Duration::from_secs(1), replies.recv_async()).await
        {
            let Ok(sample) = reply.result() else { continue };
            let payload = sample.payload().to_bytes().into_owned();
            let task = ctx.clone();
            match tokio::task::spawn_blocking(move || verify_and_write(&task, index, &payload)).await? {
                Ok(bytes) => return Ok(ChunkDone { bytes, corrupt }),
                Err(ChunkVerdict::Corrupt(reason)) => {
                    corrupt += 1;
                    tracing::warn!(%id, index, attempt, reason, replier = ?reply.replier_id(), "discarding a corrupt chunk");
                }
                Err(ChunkVerdict::Failed(error)) => return Err(error),
            }
        }
    }
    if corrupt > 0 {
        Err(TransferError::ChunkCorrupt { id: id.clone(), index, attempts, corrupt })
    } else {
        Err(TransferError::ChunkUnavailable { id: id.clone(), index, attempts })
    }
}

enum ChunkVerdict {
    /// The reply is not this chunk; ask again.
    Corrupt(String),
    /// Local failure (disk): give up.
    Failed(TransferError),
}

/// Decodes a chunk reply, checks it completely, and writes it at its offset.
fn verify_and_write(ctx: &ChunkCtx, index: u32, payload: &[u8]) -> std::result::Result<u64, ChunkVerdict> {
    let c = &ctx.content;
    let corrupt = |reason: String| Err(ChunkVerdict::Corrupt(reason));
    let chunk: Chunk = match crate::decode(payload) {
        Ok(chunk) => chunk,
        Err(e) => return corrupt(format!("does not decode: {e}")),
    };
    if chunk.checkpoint != c.id || chunk.index != index {
        return corrupt(format!("is chunk {} of {}", chunk.index, chunk.checkpoint));
    }
    let Some((offset, len)) = chunk_range(c, u64::from(index)) else {
        return corrupt("index beyond the manifest".into());
    };
    if chunk.bytes.len() != len {
        return corrupt(format!("has {} bytes, expected {len}", chunk.bytes.len()));
    }
    if Sha256::digest(&chunk.bytes).as_slice() != c.chunk_sha256[index as usize] {
        return corrupt("sha256 does not match the manifest".into());
    }
    ctx.file
        .write_all_at(&chunk.bytes, offset)
        .map_err(|e| ChunkVerdict::Failed(TransferError::io("write", &ctx.part, e)))?;
    Ok(len as u64)
}
