//! Pulling one offered episode into the ingest folder.
//!
//! 1. `<dir>/<robot>/<episode>.mcap.partial` is sized to the offer. A transfer paused earlier in
//!    this process (agent gone mid-way) resumes: the chunks it completed are kept and only the
//!    rest is queried. After a restart of the ingest the partial is gone ([`super::IngestIndex::open`]
//!    removes it) and the transfer restarts from nothing. Either way the whole-file sha256
//!    decides at the end, so a torn or stale byte can never be stored.
//! 2. Chunks are queried at most `chunk_concurrency` at a time, each with its own timeout and
//!    `chunk_retries` further attempts, as [`TrafficClass::Bulk`] (Zenoh 1.10 routes a reply
//!    with its query's priority, so this is what keeps episode bytes behind control traffic).
//!    A reply is used only if it decodes, names this robot, episode and index, and has exactly
//!    the chunk's length; error replies (the agent no longer has the episode) and bad replies
//!    are logged and the chunk re-queried. When a chunk fails for good, no new chunks start, the
//!    ones in flight finish, and the transfer pauses with what it has.
//! 3. fsync, whole-file sha256 and size against the offer, then [`EpisodeReader::open`] and the
//!    episode id in its metadata: a mismatch deletes the partial (never stored, never acked).
//! 4. The index record is written (atomically), the partial renamed to its final name and the
//!    folder fsynced; the caller then acknowledges.

use std::fs::{File, OpenOptions};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use navifleet_dataset::EpisodeReader;
use navifleet_protocol::{EpisodeChunk, EpisodeOffer, Keys, TrafficClass, decode};
use tokio::task::JoinSet;
use zenoh::query::ConsolidationMode;

use super::config::IngestConfig;
use super::error::{IngestError, Result};
use super::index::{IngestedEpisode, episode_path, remove, sync_dir, write_record};

/// Longest error-reply text quoted in a log line.
const MAX_QUOTED_ERROR: usize = 200;

/// Chunks of a paused transfer that are already on disk, to resume from on the next offer of the
/// same content.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Resume {
    pub sha256: [u8; 32],
    pub size: u64,
    pub chunk_size: u32,
    pub done: Vec<bool>,
}

impl Resume {
    /// Whether this pause can be resumed by `offer` (same content, same chunking).
    pub(crate) fn matches(&self, offer: &EpisodeOffer) -> bool {
        self.sha256 == offer.sha256 && self.size == offer.size && self.chunk_size == offer.chunk_size
    }
}

/// A transfer that did not end in a stored episode.
#[derive(Debug)]
pub(crate) struct Failed {
    pub error: IngestError,
    /// Present when the transfer paused (chunks unavailable) rather than failed verification.
    pub resume: Option<Resume>,
}

/// Everything one transfer uses.
pub(crate) struct Transfer {
    pub session: zenoh::Session,
    pub keys: Keys,
    pub config: IngestConfig,
    pub offer: EpisodeOffer,
    pub resume: Option<Resume>,
    /// Counts received chunk bytes (the service's `bytes_received`).
    pub bytes_received: Arc<AtomicU64>,
}

struct ChunkCtx {
    session: zenoh::Session,
    keys: Keys,
    offer: EpisodeOffer,
    timeout: Duration,
    attempts: u32,
    backoff: Duration,
    file: Arc<File>,
    partial: PathBuf,
    bytes_received: Arc<AtomicU64>,
}

/// Runs the transfer (see the module docs); `Ok` once the episode is durably stored.
pub(crate) async fn run(t: Transfer) -> std::result::Result<IngestedEpisode, Failed> {
    let offer = t.offer.clone();
    let final_path = episode_path(&t.config.dir, &offer.robot, &offer.episode);
    let partial = partial_path(&final_path);
    let chunks = offer.size.div_ceil(u64::from(offer.chunk_size));
    // decide() bounded chunks by MAX_OFFER_CHUNKS, far below u32::MAX and usize::MAX.
    let chunks = chunks as usize;
    let resume = t.resume.filter(|r| r.matches(&offer) && r.done.len() == chunks);
    let fail = |error: IngestError| Failed { error, resume: None };

    let (file, mut done) = {
        let (p, size, resume) = (partial.clone(), offer.size, resume);
        tokio::task::spawn_blocking(move || prepare(&p, size, resume, chunks))
            .await
            .map_err(|e| fail(e.into()))?
            .map_err(fail)?
    };
    let reused = done.iter().filter(|d| **d).count();
    if reused > 0 {
        tracing::info!(robot = %offer.robot, episode = %offer.episode, reused, chunks, "resuming a paused episode transfer");
    }
    let file = Arc::new(file);
    let ctx = Arc::new(ChunkCtx {
        session: t.session.clone(),
        keys: t.keys.clone(),
        offer: offer.clone(),
        timeout: t.config.chunk_timeout(),
        attempts: t.config.chunk_retries.saturating_add(1),
        backoff: t.config.retry_backoff(),
        file: file.clone(),
        partial: partial.clone(),
        bytes_received: t.bytes_received.clone(),
    });

    let mut missing = (0..chunks).filter(|&i| !done[i]).collect::<Vec<_>>().into_iter();
    let mut tasks = JoinSet::new();
    let mut failure = None;
    loop {
        while failure.is_none() && tasks.len() < t.config.chunk_concurrency {
            let Some(i) = missing.next() else { break };
            // i < chunks <= MAX_OFFER_CHUNKS fits u32.
            tasks.spawn(pull_chunk(ctx.clone(), i as u32));
        }
        let Some(joined) = tasks.join_next().await else { break };
        match joined.map_err(IngestError::from).and_then(|r| r) {
            Ok(index) => done[index as usize] = true,
            Err(error) => {
                failure.get_or_insert(error);
            }
        }
    }
    if let Some(error) = failure {
        let f = file.clone();
        // Best effort: the resume re-verifies the whole file anyway.
        let _ = tokio::task::spawn_blocking(move || f.sync_data()).await;
        let resume = Resume { sha256: offer.sha256, size: offer.size, chunk_size: offer.chunk_size, done };
        return Err(Failed { error, resume: Some(resume) });
    }
    drop(ctx);
    tokio::task::spawn_blocking(move || finish(&offer, &file, &partial, &final_path))
        .await
        .map_err(|e| fail(e.into()))?
        .map_err(fail)
}

/// `<final>.partial`.
pub(crate) fn partial_path(final_path: &Path) -> PathBuf {
    let mut s = final_path.as_os_str().to_owned();
    s.push(navifleet_dataset::PARTIAL_SUFFIX);
    PathBuf::from(s)
}

/// Opens (resume) or creates the partial at full size; returns it with the chunks to keep.
fn prepare(partial: &Path, size: u64, resume: Option<Resume>, chunks: usize) -> Result<(File, Vec<bool>)> {
    let dir = partial.parent().unwrap_or(Path::new("."));
    if !dir.exists() {
        std::fs::create_dir_all(dir).map_err(|e| IngestError::io("create dir", dir, e))?;
        if let Some(parent) = dir.parent() {
            sync_dir(parent)?;
        }
    }
    let keep = resume.filter(|_| partial.metadata().is_ok_and(|m| m.len() == size));
    let file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(keep.is_none())
        .open(partial)
        .map_err(|e| IngestError::io("open", partial, e))?;
    file.set_len(size).map_err(|e| IngestError::io("resize", partial, e))?;
    Ok((file, keep.map_or_else(|| vec![false; chunks], |r| r.done)))
}

/// Queries chunk `index` until one valid reply is written, or the attempts run out.
async fn pull_chunk(ctx: Arc<ChunkCtx>, index: u32) -> Result<u32> {
    let o = &ctx.offer;
    let key = ctx.keys.episode_chunk(&o.robot, &o.episode, index);
    let offset = u64::from(index) * u64::from(o.chunk_size);
    let want = (o.size - offset).min(u64::from(o.chunk_size));
    for attempt in 1..=ctx.attempts {
        if attempt > 1 {
            tokio::time::sleep(ctx.backoff * (attempt - 1)).await;
        }
        let replies = match TrafficClass::Bulk
            .apply(ctx.session.get(key.as_str()))
            .consolidation(ConsolidationMode::None)
            .timeout(ctx.timeout)
            .await
        {
            Ok(r) => r,
            Err(error) => {
                tracing::warn!(robot = %o.robot, episode = %o.episode, index, attempt, %error, "chunk query failed");
                continue;
            }
        };
        while let Ok(Ok(reply)) = tokio::time::timeout(ctx.timeout + Duration::from_secs(1), replies.recv_async()).await
        {
            let sample = match reply.result() {
                Ok(s) => s,
                Err(err) => {
                    let text = err.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_default();
                    let text: String = text.chars().take(MAX_QUOTED_ERROR).collect();
                    tracing::warn!(robot = %o.robot, episode = %o.episode, index, attempt, reason = %text, "agent refused a chunk");
                    continue;
                }
            };
            let chunk = match decode::<EpisodeChunk>(&sample.payload().to_bytes()) {
                Ok(c) => c,
                Err(error) => {
                    tracing::warn!(robot = %o.robot, episode = %o.episode, index, %error, "undecodable chunk reply");
                    continue;
                }
            };
            if chunk.robot != o.robot || chunk.episode != o.episode || chunk.index != index {
                tracing::warn!(robot = %o.robot, episode = %o.episode, index, got = chunk.index, "chunk reply names another chunk");
                continue;
            }
            if chunk.bytes.len() as u64 != want {
                tracing::warn!(
                    robot = %o.robot, episode = %o.episode, index, got = chunk.bytes.len(), want,
                    "chunk reply has the wrong length"
                );
                continue;
            }
            let (file, part) = (ctx.file.clone(), ctx.partial.clone());
            let bytes = chunk.bytes;
            let n = bytes.len() as u64;
            tokio::task::spawn_blocking(move || {
                file.write_all_at(&bytes, offset).map_err(|e| IngestError::io("write", &part, e))
            })
            .await??;
            ctx.bytes_received.fetch_add(n, Ordering::Relaxed);
            return Ok(index);
        }
        tracing::debug!(robot = %o.robot, episode = %o.episode, index, attempt, "no usable reply for a chunk");
    }
    Err(IngestError::ChunkUnavailable {
        robot: o.robot.clone(),
        episode: o.episode.clone(),
        index,
        attempts: ctx.attempts,
    })
}

/// Verifies the assembled partial and stores it (steps 3 and 4 of the module docs).
fn finish(offer: &EpisodeOffer, file: &File, partial: &Path, final_path: &Path) -> Result<IngestedEpisode> {
    let verify = || -> Result<IngestedEpisode> {
        file.sync_all().map_err(|e| IngestError::io("fsync", partial, e))?;
        let bad = |reason: String| IngestError::Verification {
            robot: offer.robot.clone(),
            episode: offer.episode.clone(),
            reason,
        };
        let size = file.metadata().map_err(|e| IngestError::io("stat", partial, e))?.len();
        if size != offer.size {
            return Err(bad(format!("{size} bytes assembled, {} offered", offer.size)));
        }
        let sha256 = navifleet_dataset::file_sha256(partial)?;
        if sha256 != offer.sha256 {
            return Err(bad(format!(
                "sha256 {} is not the offered {}",
                hex::encode(sha256),
                hex::encode(offer.sha256)
            )));
        }
        let reader = EpisodeReader::open(partial).map_err(|e| IngestError::NotAnEpisode {
            robot: offer.robot.clone(),
            episode: offer.episode.clone(),
            source: Box::new(e),
        })?;
        if reader.meta().episode_id != offer.episode.as_str() {
            return Err(bad(format!("the file's metadata names episode {:?}", reader.meta().episode_id)));
        }
        if final_path.exists() {
            return Err(IngestError::io("store", final_path, std::io::ErrorKind::AlreadyExists.into()));
        }
        Ok(IngestedEpisode {
            robot: offer.robot.clone(),
            episode: offer.episode.clone(),
            sha256,
            path: final_path.to_path_buf(),
            size,
            success: offer.success,
            interventions: offer.interventions,
            checkpoint: offer.checkpoint.clone(),
            ingested_at_ms: now_ms(),
        })
    };
    let entry = match verify() {
        Ok(e) => e,
        Err(error) => {
            remove(partial)?;
            return Err(error);
        }
    };
    write_record(&entry)?;
    if let Err(e) = std::fs::rename(partial, final_path) {
        let _ = remove(&super::index::record_path(final_path));
        return Err(IngestError::io("rename", final_path, e));
    }
    sync_dir(final_path.parent().unwrap_or(Path::new(".")))?;
    Ok(entry)
}

/// Milliseconds since the Unix epoch (0 before it).
fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}
