//! Episode ingest: the trainer's end of the fleet's durable episode upload.
//!
//! Agents offer every recorded episode on `fleet/episodes/<robot>/offer` until acknowledged.
//! [`EpisodeIngest`] subscribes to all offers and, per offer ([`decide`]):
//!
//! * already stored with the same sha256 → acknowledges again (the last ack was lost or the
//!   agent restarted), fetches nothing;
//! * stored with another sha256 → keeps the stored file, logs a conflict, does not ack;
//! * too large, empty, or naming another robot than its key → refused and logged;
//! * otherwise pulls the chunks from the agent ([`fetch`]), verifies the whole file against the
//!   offer and that it opens as an episode, stores it durably in the [`IngestIndex`], and only
//!   then publishes the [`EpisodeAck`].
//!
//! Together with the agent's spool this gives "a crash at any point loses no episode and
//! ingests none twice": the agent deletes only on an ack with its exact sha256, the ack is sent
//! only once the file and its record are durable, and the index makes every later offer of the
//! same content a re-ack. Transfers run concurrently (bounded), each file transfer chunked and
//! bounded; a transfer cut by an agent disconnect pauses and resumes on the next offer.
//!
//! | module | what |
//! |---|---|
//! | [`config`] | [`IngestConfig`] |
//! | [`decide`] | offer → [`Decision`] (pure) |
//! | [`fetch`] | one transfer: chunks → partial → verify → store |
//! | [`index`] | [`IngestIndex`], [`IngestedEpisode`]: the durable index and its repair |
//! | [`error`] | [`IngestError`] |

pub mod config;
pub mod decide;
pub mod error;
mod fetch;
pub mod index;

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use navifleet_protocol::{EpisodeAck, EpisodeId, EpisodeOffer, Keys, RobotId, TrafficClass, decode, encode};
use tokio::sync::{mpsc, watch};
use tokio::task::{JoinHandle, JoinSet};
use zenoh::pubsub::Subscriber;

pub use config::IngestConfig;
pub use decide::{Decision, decide};
pub use error::{IngestError, Result};
pub use index::{IngestIndex, IngestedEpisode, episode_path};

use fetch::{Failed, Resume, Transfer};

/// Offers waiting for the dispatcher; more are dropped (agents re-offer).
const OFFER_QUEUE: usize = 1024;

/// What the ingest has done since it started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct IngestStats {
    /// Offers received (decoded).
    pub offers: u64,
    /// Episodes stored and acknowledged.
    pub ingested: u64,
    /// Offers of episodes already stored with the same sha256 (re-acknowledged).
    pub duplicates: u64,
    /// Offers and transfers refused: too large, empty, wrong robot, failed verification, not an
    /// episode.
    pub refused: u64,
    /// Offers of a stored episode id with a different sha256 (kept the stored one, no ack).
    pub conflicts: u64,
    /// Transfers paused because chunks were unavailable (resumed on the next offer).
    pub transfer_failures: u64,
    /// Offers left for later because every transfer slot was busy.
    pub deferred: u64,
    /// Samples on the offer key that did not decode.
    pub malformed: u64,
    /// Episode bytes received in chunk replies.
    pub bytes_received: u64,
}

#[derive(Default)]
struct Counters {
    offers: AtomicU64,
    ingested: AtomicU64,
    duplicates: AtomicU64,
    refused: AtomicU64,
    conflicts: AtomicU64,
    transfer_failures: AtomicU64,
    deferred: AtomicU64,
    malformed: AtomicU64,
    bytes_received: Arc<AtomicU64>,
}

fn bump(c: &AtomicU64) {
    c.fetch_add(1, Ordering::Relaxed);
}

/// The running ingest service (see the module docs).
pub struct EpisodeIngest {
    counters: Arc<Counters>,
    index: Arc<Mutex<IngestIndex>>,
    stop: watch::Sender<bool>,
    task: Option<JoinHandle<()>>,
    subscriber: Option<Subscriber<()>>,
}

impl std::fmt::Debug for EpisodeIngest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeIngest").field("stats", &self.stats()).finish_non_exhaustive()
    }
}

impl EpisodeIngest {
    /// Opens (and repairs) the ingest folder `config.dir`, subscribes to every robot's offers
    /// and starts ingesting. Must run inside a tokio runtime.
    pub async fn start(session: &zenoh::Session, keys: Keys, config: IngestConfig) -> Result<EpisodeIngest> {
        config.validate()?;
        let runtime = tokio::runtime::Handle::try_current()
            .map_err(|e| IngestError::Task(format!("EpisodeIngest needs a tokio runtime: {e}")))?;
        let dir = config.dir.clone();
        let index = tokio::task::spawn_blocking(move || IngestIndex::open(&dir)).await??;
        let index = Arc::new(Mutex::new(index));
        let counters = Arc::new(Counters::default());

        let (tx, rx) = mpsc::channel::<(RobotId, EpisodeOffer)>(OFFER_QUEUE);
        let (c, k) = (counters.clone(), keys.clone());
        let subscriber = session
            .declare_subscriber(keys.all_episode_offers())
            .callback(move |sample| {
                let key = sample.key_expr().as_str();
                let parsed = k
                    .parse_episode_offer(key)
                    .and_then(|robot| decode::<EpisodeOffer>(&sample.payload().to_bytes()).map(|offer| (robot, offer)));
                match parsed {
                    Ok(item) => {
                        if tx.try_send(item).is_err() {
                            tracing::warn!(key, "offer queue full; dropping an offer (the agent re-offers)");
                        }
                    }
                    Err(error) => {
                        bump(&c.malformed);
                        tracing::warn!(key, %error, "dropping a malformed episode offer");
                    }
                }
            })
            .await
            .map_err(|e| navifleet_protocol::Error::zenoh("declare episode offer subscriber", e))?;

        let (stop, stop_rx) = watch::channel(false);
        let dispatcher = Dispatcher {
            session: session.clone(),
            keys,
            config,
            index: index.clone(),
            counters: counters.clone(),
            in_flight: HashMap::new(),
            paused: HashMap::new(),
            transfers: JoinSet::new(),
        };
        let task = runtime.spawn(dispatcher.run(rx, stop_rx));
        Ok(EpisodeIngest { counters, index, stop, task: Some(task), subscriber: Some(subscriber) })
    }

    /// Counters since start.
    pub fn stats(&self) -> IngestStats {
        let c = &self.counters;
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        IngestStats {
            offers: get(&c.offers),
            ingested: get(&c.ingested),
            duplicates: get(&c.duplicates),
            refused: get(&c.refused),
            conflicts: get(&c.conflicts),
            transfer_failures: get(&c.transfer_failures),
            deferred: get(&c.deferred),
            malformed: get(&c.malformed),
            bytes_received: get(&c.bytes_received),
        }
    }

    /// The stored episodes, oldest first (the in-memory index; [`IngestIndex::load`] reads the
    /// same from disk).
    pub fn episodes(&self) -> Vec<IngestedEpisode> {
        lock(&self.index).entries()
    }

    /// Stops taking offers, aborts transfers in progress (their partials are removed on the next
    /// start) and returns once the dispatcher has stopped.
    pub async fn shutdown(mut self) {
        if let Some(sub) = self.subscriber.take()
            && let Err(error) = sub.undeclare().await
        {
            tracing::debug!(%error, "undeclaring the offer subscriber failed");
        }
        let _ = self.stop.send(true);
        if let Some(task) = self.task.take()
            && let Err(error) = task.await
        {
            tracing::warn!(%error, "ingest dispatcher ended abnormally");
        }
        tracing::info!(stats = ?self.stats(), "episode ingest stopped");
    }
}

impl Drop for EpisodeIngest {
    fn drop(&mut self) {
        if let Some(task) = self.task.take() {
            task.abort();
        }
    }
}

fn lock(index: &Mutex<IngestIndex>) -> MutexGuard<'_, IngestIndex> {
    // Updates are single map inserts: a poisoned lock still holds a consistent index.
    index.lock().unwrap_or_else(|p| p.into_inner())
}

type Key = (RobotId, EpisodeId);
type Outcome = (Key, std::result::Result<IngestedEpisode, Failed>);

/// The one task that decides about offers and collects transfers.
struct Dispatcher {
    session: zenoh::Session,
    keys: Keys,
    config: IngestConfig,
    index: Arc<Mutex<IngestIndex>>,
    counters: Arc<Counters>,
    /// Transfers running, with the sha256 they fetch.
    in_flight: HashMap<Key, [u8; 32]>,
    /// Paused transfers, kept for a resume (bounded, see `remember`).
    paused: HashMap<Key, Resume>,
    transfers: JoinSet<Outcome>,
}

impl Dispatcher {
    async fn run(mut self, mut offers: mpsc::Receiver<(RobotId, EpisodeOffer)>, mut stop: watch::Receiver<bool>) {
        loop {
            tokio::select! {
                biased;
                _ = stop.changed() => break,
                Some(joined) = self.transfers.join_next() => match joined {
                    Ok((key, outcome)) => self.done(key, outcome).await,
                    Err(error) => tracing::error!(%error, "an episode transfer task failed"),
                },
                Some((robot, offer)) = offers.recv() => self.offer(robot, offer).await,
                else => break,
            }
        }
        self.transfers.abort_all();
        while self.transfers.join_next().await.is_some() {}
    }

    async fn offer(&mut self, key_robot: RobotId, offer: EpisodeOffer) {
        bump(&self.counters.offers);
        let key = (offer.robot.clone(), offer.episode.clone());
        let stored = lock(&self.index).get(&key.0, &key.1).cloned();
        let decision = decide(
            &key_robot,
            &offer,
            stored.as_ref(),
            self.in_flight.contains_key(&key),
            self.in_flight.len(),
            &self.config,
        );
        let (robot, episode) = (&offer.robot, &offer.episode);
        match decision {
            Decision::Reack => {
                bump(&self.counters.duplicates);
                tracing::info!(%robot, %episode, "episode already ingested; acknowledging again");
                self.ack(robot, episode, offer.sha256).await;
            }
            Decision::Conflict { stored } => {
                bump(&self.counters.conflicts);
                tracing::warn!(
                    %robot, %episode, stored = %hex::encode(stored), offered = %hex::encode(offer.sha256),
                    "episode id already ingested with other content; keeping the stored file, not acknowledging"
                );
            }
            Decision::Refuse(reason) => {
                bump(&self.counters.refused);
                tracing::warn!(key_robot = %key_robot, %robot, %episode, size = offer.size, %reason, "refusing an episode offer");
            }
            Decision::InFlight => tracing::debug!(%robot, %episode, "offer of an episode already being fetched"),
            Decision::Defer => {
                bump(&self.counters.deferred);
                tracing::debug!(%robot, %episode, "every transfer slot busy; waiting for the re-offer");
            }
            Decision::Fetch => self.fetch(key, offer),
        }
    }

    fn fetch(&mut self, key: Key, offer: EpisodeOffer) {
        let resume = self.paused.remove(&key);
        tracing::info!(robot = %offer.robot, episode = %offer.episode, size = offer.size, "ingesting an episode");
        self.in_flight.insert(key.clone(), offer.sha256);
        let transfer = Transfer {
            session: self.session.clone(),
            keys: self.keys.clone(),
            config: self.config.clone(),
            offer,
            resume,
            bytes_received: self.counters.bytes_received.clone(),
        };
        self.transfers.spawn(async move { (key, fetch::run(transfer).await) });
    }

    async fn done(&mut self, key: Key, outcome: std::result::Result<IngestedEpisode, Failed>) {
        self.in_flight.remove(&key);
        match outcome {
            Ok(entry) => {
                lock(&self.index).insert(entry.clone());
                bump(&self.counters.ingested);
                tracing::info!(
                    robot = %entry.robot, episode = %entry.episode, bytes = entry.size, success = entry.success,
                    interventions = entry.interventions, path = %entry.path.display(), "episode ingested"
                );
                self.ack(&entry.robot, &entry.episode, entry.sha256).await;
            }
            Err(Failed { error, resume: Some(resume) }) => {
                bump(&self.counters.transfer_failures);
                tracing::warn!(robot = %key.0, episode = %key.1, %error, "episode transfer paused; it resumes on the next offer");
                self.remember(key, resume);
            }
            Err(Failed { error, resume: None }) => {
                bump(&self.counters.refused);
                tracing::error!(robot = %key.0, episode = %key.1, %error, "episode refused: not stored, not acknowledged");
            }
        }
    }

    /// Keeps a paused transfer for a resume. Bounded: beyond four per transfer slot the paused
    /// transfers are forgotten and their partials removed (a later offer restarts them).
    fn remember(&mut self, key: Key, resume: Resume) {
        let cap = self.config.max_concurrent_episodes.saturating_mul(4);
        while self.paused.len() >= cap {
            let Some(old) = self.paused.keys().next().cloned() else { break };
            self.paused.remove(&old);
            let partial = fetch::partial_path(&episode_path(&self.config.dir, &old.0, &old.1));
            if let Err(error) = index::remove(&partial) {
                tracing::warn!(%error, "removing a forgotten partial transfer failed");
            }
        }
        self.paused.insert(key, resume);
    }

    async fn ack(&self, robot: &RobotId, episode: &EpisodeId, sha256: [u8; 32]) {
        let msg = EpisodeAck { robot: robot.clone(), episode: episode.clone(), sha256 };
        let bytes = match encode(&msg) {
            Ok(b) => b,
            Err(error) => {
                tracing::error!(%robot, %episode, %error, "cannot encode an episode ack");
                return;
            }
        };
        let key = self.keys.episode_ack(robot);
        if let Err(error) = TrafficClass::Control.apply(self.session.put(key, bytes)).await {
            tracing::warn!(%robot, %episode, %error, "publishing an episode ack failed; the agent will re-offer");
        }
    }
}
