//! The upload service: offers every pending episode of the [`Spool`] to the trainer until it is
//! acknowledged, and serves the chunks the trainer pulls.
//!
//! | key | role |
//! |---|---|
//! | `fleet/episodes/<robot>/offer` | [`EpisodeOffer`] put per pending episode, re-offered with backoff ([`schedule`]) |
//! | `fleet/episodes/<robot>/*/chunk/*` | queryable answering [`EpisodeChunk`](navifleet_protocol::EpisodeChunk)s ([`chunks`]) |
//! | `fleet/episodes/<robot>/ack` | subscriber: [`EpisodeAck`] → [`Spool::ack`] (deletes iff the sha256 matches) |
//! | `trainer` (liveliness) | a trainer appearing resets the backoff, so a returning trainer gets every offer at once |
//!
//! Upload is at-least-once: an episode is offered until an ack with its exact sha256 arrives
//! (the trainer re-acks an episode it already has, so a lost ack costs one more offer). The
//! trainer pulls (bounded, Bulk priority), so a slow link paces itself and a disconnect costs
//! only the chunks in flight.
//!
//! One task runs the offer rounds and the acks (an ack and an offer of the same episode never
//! race); chunk queries are answered on their own tasks. [`Uploader::shutdown`] stops the loop,
//! undeclares everything and waits for chunk reads in progress.

pub mod chunks;
pub mod error;
pub mod schedule;

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use navifleet_protocol::{EpisodeAck, EpisodeOffer, Keys, MAX_EPISODE_CHUNK, RobotId, TrafficClass, decode, encode};
use serde::{Deserialize, Serialize};
use tokio::sync::{Semaphore, mpsc, watch};
use tokio::task::JoinHandle;
use zenoh::pubsub::Publisher;
use zenoh::query::Queryable;
use zenoh::sample::SampleKind;

use crate::spool::{Spool, SpooledEpisode};
use chunks::{ChunkServer, Counters, add};
pub use error::{Result, UploadError};
pub use schedule::OfferSchedule;

/// Acks waiting for the loop; more are dropped (the trainer re-acks on the next offer).
const ACK_QUEUE: usize = 256;

/// How the uploader paces offers and serves chunks.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UploadConfig {
    /// Bytes per chunk (the offers' `chunk_size`), 1..=16 MiB. Default 1 MiB.
    pub chunk_size: u32,
    /// Wait before the second offer of an episode, ms; each further wait doubles. Default 2000.
    pub offer_interval_ms: u64,
    /// Longest wait between two offers of one episode, ms. Default 30000.
    pub max_offer_interval_ms: u64,
    /// Most offers published per round. Default 16.
    pub max_offers_per_round: usize,
    /// Time between offer rounds, ms (a newly finished episode is offered at once). Default 250.
    pub round_ms: u64,
    /// Chunk reads in progress at once. Default 4.
    pub max_concurrent_reads: usize,
}

impl Default for UploadConfig {
    fn default() -> Self {
        Self {
            chunk_size: 1 << 20,
            offer_interval_ms: 2000,
            max_offer_interval_ms: 30_000,
            max_offers_per_round: 16,
            round_ms: 250,
            max_concurrent_reads: 4,
        }
    }
}

impl UploadConfig {
    /// Names the first out-of-range field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field, reason: &str| Err(UploadError::Config { field, reason: reason.into() });
        if self.chunk_size == 0 || self.chunk_size > MAX_EPISODE_CHUNK {
            return bad("chunk_size", "must be 1..=16 MiB");
        }
        if self.offer_interval_ms == 0 {
            return bad("offer_interval_ms", "must be > 0");
        }
        if self.max_offer_interval_ms < self.offer_interval_ms {
            return bad("max_offer_interval_ms", "must be >= offer_interval_ms");
        }
        if self.max_offers_per_round == 0 {
            return bad("max_offers_per_round", "must be > 0");
        }
        if self.round_ms == 0 {
            return bad("round_ms", "must be > 0");
        }
        if self.max_concurrent_reads == 0 || self.max_concurrent_reads > 1024 {
            return bad("max_concurrent_reads", "must be 1..=1024");
        }
        Ok(())
    }
}

/// What the uploader has done since it started (for the agent's status and logs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct UploadStats {
    /// Offers published.
    pub offered: u64,
    /// Episodes deleted from the spool on a matching ack.
    pub acked: u64,
    /// Acks that deleted nothing: another robot, an unknown episode, another sha256.
    pub acks_ignored: u64,
    /// Acks that did not decode, and chunk queries with malformed keys.
    pub malformed: u64,
    /// Chunk replies sent.
    pub chunks_served: u64,
    /// Episode bytes sent in chunk replies.
    pub bytes_served: u64,
    /// Chunk queries answered with an error (unknown episode or chunk, read failure).
    pub chunk_errors: u64,
}

/// The running upload service (see the module docs).
pub struct Uploader {
    server: Arc<ChunkServer>,
    stop: watch::Sender<bool>,
    task: Option<JoinHandle<()>>,
    queryable: Option<Queryable<()>>,
    acks: Option<zenoh::pubsub::Subscriber<()>>,
    trainer: Option<zenoh::pubsub::Subscriber<()>>,
    max_reads: usize,
}

impl std::fmt::Debug for Uploader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Uploader")
            .field("robot", &self.server.robot)
            .field("stats", &self.stats())
            .finish_non_exhaustive()
    }
}

impl Uploader {
    /// Declares the chunk queryable, the ack subscriber and the offer publisher for `robot` on
    /// `session` and starts offering the spool's pending episodes. Must run inside a tokio
    /// runtime.
    pub async fn start(
        session: &zenoh::Session,
        keys: Keys,
        robot: RobotId,
        spool: Arc<Spool>,
        config: UploadConfig,
    ) -> Result<Uploader> {
        config.validate()?;
        let runtime = tokio::runtime::Handle::try_current()
            .map_err(|e| UploadError::Runtime(format!("Uploader needs a tokio runtime: {e}")))?;
        let zerr = |op: &'static str| move |e: zenoh::Error| UploadError::from(navifleet_protocol::Error::zenoh(op, e));
        let server = Arc::new(ChunkServer {
            keys: keys.clone(),
            robot: robot.clone(),
            spool,
            chunk_size: config.chunk_size,
            reads: Semaphore::new(config.max_concurrent_reads),
            counters: Counters::default(),
        });

        let publisher = TrafficClass::Telemetry
            .apply(session.declare_publisher(keys.episode_offer(&robot)))
            .await
            .map_err(zerr("declare episode offer publisher"))?;

        let (s, rt) = (server.clone(), runtime.clone());
        let queryable = session
            .declare_queryable(keys.episode_chunks(&robot))
            .callback(move |query| {
                let s = s.clone();
                rt.spawn(async move { s.serve(query).await });
            })
            .await
            .map_err(zerr("declare episode chunk queryable"))?;

        let (ack_tx, ack_rx) = mpsc::channel::<EpisodeAck>(ACK_QUEUE);
        let s = server.clone();
        let acks = session
            .declare_subscriber(keys.episode_ack(&robot))
            .callback(move |sample| match decode::<EpisodeAck>(&sample.payload().to_bytes()) {
                Ok(ack) => {
                    if ack_tx.try_send(ack).is_err() {
                        tracing::warn!("ack queue full; dropping an ack (the trainer re-acks the next offer)");
                    }
                }
                Err(error) => {
                    add(&s.counters.malformed, 1);
                    tracing::warn!(key = %sample.key_expr(), %error, "dropping a malformed episode ack");
                }
            })
            .await
            .map_err(zerr("declare episode ack subscriber"))?;

        let (up_tx, up_rx) = mpsc::channel::<()>(1);
        let trainer = session
            .liveliness()
            .declare_subscriber(keys.trainer())
            .history(true)
            .callback(move |sample| {
                if sample.kind() == SampleKind::Put {
                    let _ = up_tx.try_send(());
                }
            })
            .await
            .map_err(zerr("declare trainer liveliness subscriber"))?;

        let (stop, stop_rx) = watch::channel(false);
        let offers = OfferLoop {
            server: server.clone(),
            publisher,
            schedule: OfferSchedule::new(
                Duration::from_millis(config.offer_interval_ms),
                Duration::from_millis(config.max_offer_interval_ms),
                config.max_offers_per_round,
            ),
            round: Duration::from_millis(config.round_ms),
        };
        let task = runtime.spawn(offers.run(stop_rx, ack_rx, up_rx));
        tracing::info!(%robot, pending = server.spool.usage().episodes, "episode uploader started");
        Ok(Uploader {
            server,
            stop,
            task: Some(task),
            queryable: Some(queryable),
            acks: Some(acks),
            trainer: Some(trainer),
            max_reads: config.max_concurrent_reads,
        })
    }

    /// Counters since start.
    pub fn stats(&self) -> UploadStats {
        let c = &self.server.counters;
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        UploadStats {
            offered: get(&c.offered),
            acked: get(&c.acked),
            acks_ignored: get(&c.acks_ignored),
            malformed: get(&c.malformed),
            chunks_served: get(&c.chunks_served),
            bytes_served: get(&c.bytes_served),
            chunk_errors: get(&c.chunk_errors),
        }
    }

    /// Stops offering, undeclares the queryable and subscribers, and returns once the loop and
    /// every chunk read in progress have finished. Pending episodes stay in the spool.
    pub async fn shutdown(mut self) {
        let _ = self.stop.send(true);
        if let Some(queryable) = self.queryable.take()
            && let Err(error) = queryable.undeclare().await
        {
            tracing::debug!(%error, "undeclaring the chunk queryable failed");
        }
        for sub in [self.acks.take(), self.trainer.take()].into_iter().flatten() {
            if let Err(error) = sub.undeclare().await {
                tracing::debug!(%error, "undeclaring a subscriber failed");
            }
        }
        if let Some(task) = self.task.take()
            && let Err(error) = task.await
        {
            tracing::warn!(%error, "offer loop ended abnormally");
        }
        // Every permit back = no chunk read in progress; closing turns away queries that were
        // already queued.
        let max = u32::try_from(self.max_reads).unwrap_or(u32::MAX);
        if let Ok(permits) = self.server.reads.acquire_many(max).await {
            permits.forget();
        }
        self.server.reads.close();
        tracing::info!(robot = %self.server.robot, stats = ?self.stats(), "episode uploader stopped");
    }
}

impl Drop for Uploader {
    fn drop(&mut self) {
        if let Some(task) = self.task.take() {
            task.abort();
        }
        self.server.reads.close();
    }
}

/// The offer rounds and ack handling (one task).
struct OfferLoop {
    server: Arc<ChunkServer>,
    publisher: Publisher<'static>,
    schedule: OfferSchedule,
    round: Duration,
}

impl OfferLoop {
    async fn run(
        mut self,
        mut stop: watch::Receiver<bool>,
        mut acks: mpsc::Receiver<EpisodeAck>,
        mut trainer_up: mpsc::Receiver<()>,
    ) {
        let spool = self.server.spool.clone();
        loop {
            tokio::select! {
                biased;
                _ = stop.changed() => break,
                Some(ack) = acks.recv() => {
                    self.handle_ack(ack).await;
                    continue;
                }
                Some(()) = trainer_up.recv() => {
                    tracing::debug!("a trainer appeared; re-offering every pending episode");
                    self.schedule.reset(Instant::now());
                }
                () = spool.changed() => {}
                () = tokio::time::sleep(self.round) => {}
            }
            self.offer_round().await;
        }
        if let Err(error) = self.publisher.undeclare().await {
            tracing::debug!(%error, "undeclaring the offer publisher failed");
        }
    }

    async fn offer_round(&mut self) {
        let pending = self.server.spool.pending();
        let due = self.schedule.due(Instant::now(), pending.iter().map(|p| &p.episode));
        for episode in due {
            let Some(p) = pending.iter().find(|p| p.episode == episode) else { continue };
            let offer = self.offer_of(p);
            let bytes = match encode(&offer) {
                Ok(b) => b,
                Err(error) => {
                    tracing::error!(%episode, %error, "cannot encode an episode offer");
                    continue;
                }
            };
            match self.publisher.put(bytes).await {
                Ok(()) => {
                    add(&self.server.counters.offered, 1);
                    tracing::debug!(%episode, size = p.size, offers = self.schedule.offers(&episode), "episode offered");
                }
                Err(error) => tracing::warn!(%episode, %error, "publishing an episode offer failed"),
            }
        }
    }

    fn offer_of(&self, p: &SpooledEpisode) -> EpisodeOffer {
        EpisodeOffer {
            robot: self.server.robot.clone(),
            episode: p.episode.clone(),
            sha256: p.sha256,
            size: p.size,
            chunk_size: self.server.chunk_size,
            success: p.success,
            interventions: p.interventions,
            checkpoint: p.checkpoint.clone(),
        }
    }

    async fn handle_ack(&mut self, ack: EpisodeAck) {
        let c = &self.server.counters;
        if ack.robot != self.server.robot {
            add(&c.acks_ignored, 1);
            tracing::warn!(robot = %ack.robot, episode = %ack.episode, "ignoring an ack for another robot");
            return;
        }
        let spool = self.server.spool.clone();
        let episode = ack.episode.clone();
        match tokio::task::spawn_blocking(move || spool.ack(&ack.episode, &ack.sha256)).await {
            Ok(Ok(true)) => add(&c.acked, 1),
            Ok(Ok(false)) => add(&c.acks_ignored, 1),
            Ok(Err(error)) => tracing::error!(%episode, %error, "deleting an acknowledged episode failed"),
            Err(error) => tracing::error!(%episode, %error, "ack task failed"),
        }
    }
}
