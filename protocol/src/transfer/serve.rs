//! [`CheckpointServer`]: answers manifest and chunk queries from a [`CheckpointStore`], and
//! announces new checkpoints on `ckpt/latest`; [`watch_latest`] is the subscriber side.
//!
//! **Replies.** A query on `ckpt/<id>/manifest` gets the envelope-encoded
//! [`CheckpointManifest`]; `ckpt/<id>/chunk/<n>` gets the envelope-encoded [`Chunk`]. A
//! checkpoint this holder does not have gets **no reply** (not an error reply): several holders
//! share the key space, and a fetcher asks all of them, so "not here" must not drown the holder
//! that has it; the fetcher sees the query end with no data. Malformed keys (a wildcard, a
//! non-numeric chunk index), a [`ChunkRequest`] payload that disagrees with the key, or an index
//! past the last chunk are logged, counted in [`ServerStats`] and not answered.
//!
//! **Priorities.** Chunk replies are [`TrafficClass::Bulk`]: Zenoh serves priorities strictly
//! per link, so leases, credits and desired state overtake a multi-MiB chunk instead of queueing
//! behind a checkpoint transfer. Manifests (kilobytes: 32 bytes per chunk) and announcements
//! gate the start of a transfer and are [`TrafficClass::Control`]. Note: Zenoh 1.10's router
//! forwards a reply with the QoS *of its query* (it overwrites the reply's), so what actually
//! decides is the fetcher's query QoS; [`CheckpointFetcher`](super::CheckpointFetcher) sends chunk
//! queries as Bulk. The classes set here state the intent and hold if Zenoh changes that.
//!
//! **Blocking.** Disk reads (and the chunk's sha256 check, see [`CheckpointStore::read_chunk`])
//! run on tokio's blocking pool, at most [`MAX_CONCURRENT_READS`] at a time, so many fetchers
//! cannot pin the runtime nor hold unbounded chunk buffers.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use tokio::sync::{OnceCell, Semaphore, mpsc};
use zenoh::query::{Query, Queryable};
use zenoh_ext::{
    AdvancedPublisher, AdvancedPublisherBuilderExt, AdvancedSubscriber, AdvancedSubscriberBuilderExt, CacheConfig,
    HistoryConfig, MissDetectionConfig, RecoveryConfig,
};

use super::error::{Result, TransferError};
use super::store::CheckpointStore;
use crate::error::Error;
use crate::ids::CheckpointId;
use crate::keys::Keys;
use crate::messages::{CheckpointAnnouncement, CheckpointManifest, Chunk, ChunkRequest};
use crate::traffic::TrafficClass;

/// Chunk reads in progress at once per server; further queries wait for a slot.
pub const MAX_CONCURRENT_READS: usize = 8;
/// Announcements kept for late subscribers: only the newest matters.
pub const ANNOUNCE_HISTORY: usize = 1;
/// Sporadic heartbeat of the announcer, so subscribers detect a missed announcement.
pub const ANNOUNCE_HEARTBEAT: Duration = Duration::from_secs(1);
/// Decoded announcements a [`LatestWatcher`] buffers before dropping new ones.
pub const WATCH_BUFFER: usize = 64;

/// What a [`CheckpointServer`] has done since it started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ServerStats {
    /// Manifest replies sent.
    pub manifests_served: u64,
    /// Chunk replies sent.
    pub chunks_served: u64,
    /// Queries for checkpoints not in the store (not answered).
    pub not_found: u64,
    /// Queries whose key does not parse (not answered).
    pub malformed_keys: u64,
    /// Queries with a well-formed key but a bad request: payload disagreeing with the key,
    /// chunk index out of range (not answered).
    pub bad_requests: u64,
    /// Local failures: disk, encoding, sending the reply.
    pub errors: u64,
}

#[derive(Default)]
struct Counters {
    manifests_served: AtomicU64,
    chunks_served: AtomicU64,
    not_found: AtomicU64,
    malformed_keys: AtomicU64,
    bad_requests: AtomicU64,
    errors: AtomicU64,
}

fn bump(c: &AtomicU64) {
    c.fetch_add(1, Ordering::Relaxed);
}

struct Ctx {
    keys: Keys,
    store: Arc<CheckpointStore>,
    stats: Counters,
    reads: Semaphore,
}

/// Serves the checkpoints of a store over Zenoh until dropped (dropping undeclares the
/// queryables and the announcer).
pub struct CheckpointServer {
    ctx: Arc<Ctx>,
    session: zenoh::Session,
    _manifests: Queryable<()>,
    _chunks: Queryable<()>,
    announcer: OnceCell<AdvancedPublisher<'static>>,
}

impl std::fmt::Debug for CheckpointServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CheckpointServer")
            .field("keys", &self.ctx.keys)
            .field("store", &self.ctx.store.root())
            .field("stats", &self.stats())
            .finish_non_exhaustive()
    }
}

impl CheckpointServer {
    /// Declares the queryables `keys.all_ckpt_manifests()` and `keys.all_ckpt_chunks()` on
    /// `session`, answering from `store`. Must be called inside a tokio runtime (replies are
    /// produced on it).
    pub async fn start(session: &zenoh::Session, keys: Keys, store: Arc<CheckpointStore>) -> Result<Self> {
        let runtime = tokio::runtime::Handle::try_current()
            .map_err(|e| TransferError::Task { reason: format!("CheckpointServer needs a tokio runtime: {e}") })?;
        let ctx =
            Arc::new(Ctx { keys, store, stats: Counters::default(), reads: Semaphore::new(MAX_CONCURRENT_READS) });

        let (c, rt) = (ctx.clone(), runtime.clone());
        let manifests = session
            .declare_queryable(ctx.keys.all_ckpt_manifests())
            .callback(move |query| {
                let c = c.clone();
                rt.spawn(async move { c.serve_manifest(query).await });
            })
            .await
            .map_err(|e| Error::zenoh("declare manifest queryable", e))?;
        let (c, rt) = (ctx.clone(), runtime);
        let chunks = session
            .declare_queryable(ctx.keys.all_ckpt_chunks())
            .callback(move |query| {
                let c = c.clone();
                rt.spawn(async move { c.serve_chunk(query).await });
            })
            .await
            .map_err(|e| Error::zenoh("declare chunk queryable", e))?;
        Ok(Self { ctx, session: session.clone(), _manifests: manifests, _chunks: chunks, announcer: OnceCell::new() })
    }

    /// Publishes `announcement` on `keys.ckpt_latest()` through an advanced publisher with a
    /// one-sample cache and publisher detection, so a subscriber that joins later (see
    /// [`watch_latest`]) still gets the newest one. The publisher is declared on first use, so a
    /// server that never announces (a robot serving peers) does not advertise one.
    pub async fn announce(&self, announcement: &CheckpointAnnouncement) -> Result<()> {
        let payload = crate::encode(announcement)?;
        let publisher = self
            .announcer
            .get_or_try_init(|| async {
                TrafficClass::Control
                    .apply(self.session.declare_publisher(self.ctx.keys.ckpt_latest()))
                    .cache(CacheConfig::default().max_samples(ANNOUNCE_HISTORY))
                    .sample_miss_detection(MissDetectionConfig::default().sporadic_heartbeat(ANNOUNCE_HEARTBEAT))
                    .publisher_detection()
                    .await
                    .map_err(|e| Error::zenoh("declare ckpt/latest publisher", e))
            })
            .await?;
        publisher.put(payload).await.map_err(|e| Error::zenoh("announce checkpoint", e))?;
        Ok(())
    }

    /// Counters since start.
    pub fn stats(&self) -> ServerStats {
        let s = &self.ctx.stats;
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        ServerStats {
            manifests_served: get(&s.manifests_served),
            chunks_served: get(&s.chunks_served),
            not_found: get(&s.not_found),
            malformed_keys: get(&s.malformed_keys),
            bad_requests: get(&s.bad_requests),
            errors: get(&s.errors),
        }
    }

    /// The store being served.
    pub fn store(&self) -> &Arc<CheckpointStore> {
        &self.ctx.store
    }
}

impl Ctx {
    async fn serve_manifest(&self, query: Query) {
        let key = query.key_expr().as_str();
        let id = match self.keys.parse_ckpt_manifest(key) {
            Ok(id) => id,
            Err(error) => {
                bump(&self.stats.malformed_keys);
                tracing::warn!(key, %error, "ignoring a manifest query with a malformed key");
                return;
            }
        };
        let store = self.store.clone();
        let loaded = tokio::task::spawn_blocking({
            let id = id.clone();
            move || store.manifest(&id)
        })
        .await;
        let Some(manifest) = self.outcome(&id, None, loaded) else { return };
        let payload = match crate::encode::<CheckpointManifest>(&manifest) {
            Ok(p) => p,
            Err(error) => return self.failed(&id, None, &error),
        };
        match TrafficClass::Control.apply(query.reply(query.key_expr().clone(), payload)).await {
            Ok(()) => bump(&self.stats.manifests_served),
            Err(error) => self.failed(&id, None, &error),
        }
    }

    async fn serve_chunk(&self, query: Query) {
        let key = query.key_expr().as_str();
        let (id, index) = match self.keys.parse_ckpt_chunk(key) {
            Ok(parsed) => parsed,
            Err(error) => {
                bump(&self.stats.malformed_keys);
                tracing::warn!(key, %error, "ignoring a chunk query with a malformed key");
                return;
            }
        };
        if let Some(payload) = query.payload() {
            match crate::decode::<ChunkRequest>(&payload.to_bytes()) {
                Ok(r) if r.checkpoint == id && r.index == index => {}
                Ok(r) => {
                    bump(&self.stats.bad_requests);
                    tracing::warn!(key, asked = %r.checkpoint, r.index, "chunk request disagrees with its key");
                    return;
                }
                Err(error) => {
                    bump(&self.stats.bad_requests);
                    tracing::warn!(key, %error, "chunk query with an undecodable payload");
                    return;
                }
            }
        }
        let Ok(_permit) = self.reads.acquire().await else { return };
        let store = self.store.clone();
        let read = tokio::task::spawn_blocking({
            let id = id.clone();
            move || store.read_chunk(&id, index)
        })
        .await;
        let Some(bytes) = self.outcome(&id, Some(index), read) else { return };
        let payload = match crate::encode(&Chunk { checkpoint: id.clone(), index, bytes }) {
            Ok(p) => p,
            Err(error) => return self.failed(&id, Some(index), &error),
        };
        match TrafficClass::Bulk.apply(query.reply(query.key_expr().clone(), payload)).await {
            Ok(()) => bump(&self.stats.chunks_served),
            Err(error) => self.failed(&id, Some(index), &error),
        }
    }

    /// Sorts a store read into served / not here / bad request / failure.
    fn outcome<T>(
        &self,
        id: &CheckpointId,
        index: Option<u32>,
        read: std::result::Result<Result<T>, tokio::task::JoinError>,
    ) -> Option<T> {
        match read {
            Ok(Ok(value)) => Some(value),
            Ok(Err(TransferError::NotFound { .. })) => {
                bump(&self.stats.not_found);
                tracing::debug!(%id, ?index, "query for a checkpoint this holder does not have");
                None
            }
            Ok(Err(error @ TransferError::ChunkOutOfRange { .. })) => {
                bump(&self.stats.bad_requests);
                tracing::warn!(%error, "ignoring a chunk query");
                None
            }
            Ok(Err(error)) => {
                self.failed(id, index, &error);
                None
            }
            Err(error) => {
                self.failed(id, index, &error);
                None
            }
        }
    }

    fn failed(&self, id: &CheckpointId, index: Option<u32>, error: &dyn std::fmt::Display) {
        bump(&self.stats.errors);
        tracing::warn!(%id, ?index, %error, "cannot serve checkpoint data");
    }
}

/// Receives the decoded announcements of `ckpt/latest` (see [`watch_latest`]); dropping it
/// undeclares the subscriber.
pub struct LatestWatcher {
    rx: mpsc::Receiver<CheckpointAnnouncement>,
    malformed: Arc<AtomicU64>,
    _subscriber: AdvancedSubscriber<()>,
}

impl std::fmt::Debug for LatestWatcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LatestWatcher").field("malformed", &self.malformed()).finish_non_exhaustive()
    }
}

impl LatestWatcher {
    /// The next announcement (history first, then live ones); `None` once the session closes.
    pub async fn next(&mut self) -> Option<CheckpointAnnouncement> {
        self.rx.recv().await
    }

    /// An announcement if one is buffered, without waiting.
    pub fn try_next(&mut self) -> Option<CheckpointAnnouncement> {
        self.rx.try_recv().ok()
    }

    /// Samples dropped because they were not a valid announcement.
    pub fn malformed(&self) -> u64 {
        self.malformed.load(Ordering::Relaxed)
    }
}

/// Subscribes to `keys.ckpt_latest()` with history (the newest cached announcement of every
/// announcer, including announcers that appear later: late-publisher detection) and recovery of
/// missed samples. Samples that do not decode as a [`CheckpointAnnouncement`] are dropped with a
/// log line and counted.
pub async fn watch_latest(session: &zenoh::Session, keys: &Keys) -> Result<LatestWatcher> {
    let (tx, rx) = mpsc::channel(WATCH_BUFFER);
    let malformed = Arc::new(AtomicU64::new(0));
    let bad = malformed.clone();
    let subscriber = session
        .declare_subscriber(keys.ckpt_latest())
        .history(HistoryConfig::default().detect_late_publishers().max_samples(ANNOUNCE_HISTORY))
        .recovery(RecoveryConfig::default().heartbeat())
        .subscriber_detection()
        .callback(move |sample| match crate::decode::<CheckpointAnnouncement>(&sample.payload().to_bytes()) {
            Ok(announcement) => {
                if tx.try_send(announcement).is_err() {
                    tracing::warn!("checkpoint announcement dropped: the watcher is not reading");
                }
            }
            Err(error) => {
                bad.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(key = %sample.key_expr(), %error, "dropping a malformed checkpoint announcement");
            }
        })
        .await
        .map_err(|e| Error::zenoh("declare ckpt/latest subscriber", e))?;
    Ok(LatestWatcher { rx, malformed, _subscriber: subscriber })
}
