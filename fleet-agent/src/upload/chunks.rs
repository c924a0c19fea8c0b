//! Serving the chunks of pending episodes: the agent's queryable on
//! `fleet/episodes/<robot>/*/chunk/*`.
//!
//! Chunk `n` of an episode is bytes `[n × chunk_size, (n+1) × chunk_size)` of its spooled file
//! (the last one shorter), `chunk_size` being the one its offers announce. Only this robot
//! serves its keys, so a query it cannot answer (malformed key, another robot, an episode not
//! pending — acknowledged meanwhile — or an index past the end) gets an **error reply** naming
//! why: the ingest fails that chunk at once instead of waiting for its timeout.
//!
//! Reads run on tokio's blocking pool, at most `max_concurrent_reads` at a time, so a trainer
//! pulling many chunks cannot pin the runtime nor hold unbounded buffers. Replies are
//! [`TrafficClass::Bulk`]; note that Zenoh 1.10 routes a reply with its *query's* QoS, so the
//! ingest's chunk queries are Bulk too (see `protocol::transfer::fetch`).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use navifleet_protocol::{EpisodeChunk, Keys, RobotId, TrafficClass, encode};
use tokio::sync::Semaphore;
use zenoh::query::Query;

use crate::spool::{Spool, SpoolError};

/// What the uploader counts (snapshot: [`super::UploadStats`]).
#[derive(Debug, Default)]
pub(crate) struct Counters {
    pub offered: AtomicU64,
    pub acked: AtomicU64,
    pub acks_ignored: AtomicU64,
    pub malformed: AtomicU64,
    pub chunks_served: AtomicU64,
    pub bytes_served: AtomicU64,
    pub chunk_errors: AtomicU64,
}

/// Adds `n` to a counter.
pub(crate) fn add(c: &AtomicU64, n: u64) {
    c.fetch_add(n, Ordering::Relaxed);
}

/// What the chunk handler needs.
pub(crate) struct ChunkServer {
    pub keys: Keys,
    pub robot: RobotId,
    pub spool: Arc<Spool>,
    pub chunk_size: u32,
    pub reads: Semaphore,
    pub counters: Counters,
}

impl ChunkServer {
    /// Answers one chunk query (see the module docs).
    pub(crate) async fn serve(&self, query: Query) {
        let key = query.key_expr().as_str().to_owned();
        let (robot, episode, index) = match self.keys.parse_episode_chunk(&key) {
            Ok(parsed) => parsed,
            Err(error) => {
                add(&self.counters.malformed, 1);
                tracing::warn!(key, %error, "chunk query with a malformed key");
                return self.refuse(&query, format!("malformed chunk key: {error}")).await;
            }
        };
        if robot != self.robot {
            add(&self.counters.chunk_errors, 1);
            tracing::warn!(key, "chunk query for another robot");
            return self.refuse(&query, format!("this agent is robot {}, not {robot}", self.robot)).await;
        }
        let Ok(_permit) = self.reads.acquire().await else { return }; // closed: shutting down
        let offset = u64::from(index) * u64::from(self.chunk_size);
        let (spool, ep, len) = (self.spool.clone(), episode.clone(), self.chunk_size);
        let read = tokio::task::spawn_blocking(move || spool.read_chunk(&ep, offset, len)).await;
        let bytes = match read {
            Ok(Ok(bytes)) => bytes,
            Ok(Err(error @ (SpoolError::NotPending { .. } | SpoolError::OutOfRange { .. }))) => {
                add(&self.counters.chunk_errors, 1);
                tracing::warn!(%episode, index, %error, "chunk query for nothing we hold");
                return self.refuse(&query, error.to_string()).await;
            }
            Ok(Err(error)) => {
                add(&self.counters.chunk_errors, 1);
                tracing::error!(%episode, index, %error, "cannot read a chunk from the spool");
                return self.refuse(&query, format!("agent read error: {error}")).await;
            }
            Err(error) => {
                add(&self.counters.chunk_errors, 1);
                tracing::error!(%episode, index, %error, "chunk read task failed");
                return self.refuse(&query, "agent read task failed".into()).await;
            }
        };
        let n = bytes.len() as u64;
        let payload = match encode(&EpisodeChunk { robot, episode: episode.clone(), index, bytes }) {
            Ok(p) => p,
            Err(error) => {
                add(&self.counters.chunk_errors, 1);
                tracing::error!(%episode, index, %error, "cannot encode a chunk");
                return self.refuse(&query, format!("agent encode error: {error}")).await;
            }
        };
        match TrafficClass::Bulk.apply(query.reply(query.key_expr().clone(), payload)).await {
            Ok(()) => {
                add(&self.counters.chunks_served, 1);
                add(&self.counters.bytes_served, n);
            }
            Err(error) => {
                add(&self.counters.chunk_errors, 1);
                tracing::warn!(%episode, index, %error, "sending a chunk reply failed");
            }
        }
    }

    async fn refuse(&self, query: &Query, reason: String) {
        if let Err(error) = query.reply_err(reason).await {
            tracing::debug!(key = %query.key_expr(), %error, "sending an error reply failed");
        }
    }
}
