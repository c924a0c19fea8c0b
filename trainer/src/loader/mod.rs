//! The trainer's data loaders: [`DistributedLoader`] (workers over Zenoh) and [`LocalLoader`]
//! (the same order and batches from files on this machine).
//!
//! Both deliver the epoch's samples in the order of [`order::epoch_order`] — a function of
//! (seed, epoch, catalogue) only — as [`Batch`]es with in-batch negatives filled, and both
//! save and resume through a [`LoaderState`]. Which one feeds a run changes nothing about what
//! it trains on. The wire behaviour is described in `docs/data-plane.md`.
//!
//! | module | what |
//! |---|---|
//! | [`config`] | [`LoaderConfig`] |
//! | [`order`] | [`Catalogue`], the deterministic elastic shuffle |
//! | [`mix`] | [`DataMix`]: weighted dataset mixtures (fine-tuning) |
//! | [`ledger`] | the exactly-once window over an epoch |
//! | [`workers`] | membership, announcements, heartbeats |
//! | [`engine`] | the task that runs the protocol for [`DistributedLoader`] |
//! | [`local`] | [`LocalLoader`] |
//! | [`batch`] | [`Batch`], in-batch negatives, conversion to the policy's host batch |
//! | [`state`], [`stats`] | [`LoaderState`], [`LoaderStats`] |

pub mod batch;
pub mod config;
pub mod engine;
pub mod error;
pub mod ledger;
pub mod local;
pub mod mix;
pub mod order;
pub mod state;
pub mod stats;
pub mod workers;

use std::sync::{Arc, Mutex};
use std::time::Instant;

use tokio::sync::{mpsc, oneshot};

use navifleet_dataset::SampleConfig;
use navifleet_protocol::Keys;

pub use batch::Batch;
pub use config::LoaderConfig;
pub use engine::{EpochInfo, Shape};
pub use error::{LoaderError, Result};
pub use local::LocalLoader;
pub use mix::DataMix;
pub use order::{Catalogue, CatalogueEntry, epoch_order};
pub use state::LoaderState;
pub use stats::LoaderStats;

use engine::{Command, Delivery, Engine};
use stats::WaitClock;

impl Shape {
    /// The shape samples built under `sample` have.
    pub fn of(sample: &SampleConfig) -> Result<Self> {
        let bad = |field: &'static str| LoaderError::Config { field, reason: "too large for the wire format".into() };
        Ok(Self {
            frames: u8::try_from(sample.context_size + 1).map_err(|_| bad("sample.context_size"))?,
            height: u16::try_from(sample.image_size.height).map_err(|_| bad("sample.image_size"))?,
            width: u16::try_from(sample.image_size.width).map_err(|_| bad("sample.image_size"))?,
            waypoints: u8::try_from(sample.len_traj_pred).map_err(|_| bad("sample.len_traj_pred"))?,
        })
    }
}

/// The training loop's side of the distributed loader: starts epochs, takes batches, saves
/// state. The protocol runs in a background task (see [`engine`]), so workers are served and
/// batches prefetched while the loop trains.
pub struct DistributedLoader {
    commands: mpsc::Sender<Command>,
    deliveries: mpsc::Receiver<Delivery>,
    stats: Arc<Mutex<LoaderStats>>,
    clock: WaitClock,
    state: LoaderState,
    seed: u64,
    running: bool,
    task: tokio::task::JoinHandle<Result<()>>,
}

impl DistributedLoader {
    /// Starts the loader on `session` (must be called inside a Tokio runtime). `sample` is the
    /// trainer's sample configuration: shards announced under another are ignored and samples
    /// of another shape dropped.
    pub fn start(session: zenoh::Session, keys: Keys, cfg: LoaderConfig, sample: &SampleConfig) -> Result<Self> {
        Self::start_mixed(session, keys, cfg, sample, None)
    }

    /// [`DistributedLoader::start`] with epochs sampled from `mix`'s weighted groups (see
    /// [`mix`]): fine-tuning on fleet and base episodes.
    pub fn start_mixed(
        session: zenoh::Session,
        keys: Keys,
        cfg: LoaderConfig,
        sample: &SampleConfig,
        mix: Option<DataMix>,
    ) -> Result<Self> {
        cfg.validate()?;
        let shape = Shape::of(sample)?;
        let stats = Arc::new(Mutex::new(LoaderStats::default()));
        let (commands, rx) = mpsc::channel(4);
        let (tx, deliveries) = mpsc::channel(cfg.prefetch_batches + 1);
        // Lease ids must not repeat across trainer restarts (old workers may still be sending
        // batches of an old lease): start from a random point of the 63-bit space.
        let lease_base = rand::random::<u64>() >> 2;
        let (state, seed) = (LoaderState::fresh(cfg.seed, 0), cfg.seed);
        let engine = Engine::new(session, keys, cfg, shape, sample.digest(), stats.clone(), tx, lease_base, mix);
        let task = tokio::spawn(engine.run(rx));
        Ok(Self { commands, deliveries, stats, clock: WaitClock::default(), state, seed, running: false, task })
    }

    /// Starts (or resumes) the epoch `state` names: waits for the catalogue to settle, then
    /// delivers from `state.cursor`. A resume fails if the catalogue differs from the saved one.
    pub async fn begin(&mut self, state: &LoaderState) -> Result<EpochInfo> {
        let (cmd, answer) = self.start_command(state)?;
        self.commands.send(cmd).await.map_err(|_| self.stopped())?;
        let info = answer.await.map_err(|_| self.stopped())??;
        Ok(self.started(state, info))
    }

    /// [`DistributedLoader::begin`] for a synchronous training loop (outside the runtime).
    pub fn blocking_begin(&mut self, state: &LoaderState) -> Result<EpochInfo> {
        let (cmd, answer) = self.start_command(state)?;
        self.commands.blocking_send(cmd).map_err(|_| self.stopped())?;
        let info = answer.blocking_recv().map_err(|_| self.stopped())??;
        Ok(self.started(state, info))
    }

    fn start_command(&self, state: &LoaderState) -> Result<(Command, oneshot::Receiver<Result<EpochInfo>>)> {
        state.validate()?;
        if state.seed != self.seed {
            return Err(LoaderError::BadState(format!("state has seed {}, the loader {}", state.seed, self.seed)));
        }
        let (reply, answer) = oneshot::channel();
        let expect = (!state.catalogue.is_empty()).then(|| state.catalogue.clone());
        Ok((Command::Start { epoch: state.epoch, start: state.cursor, expect, reply }, answer))
    }

    fn started(&mut self, state: &LoaderState, info: EpochInfo) -> EpochInfo {
        self.state = LoaderState {
            catalogue: info.catalogue.clone(),
            samples: info.samples,
            cursor: info.start,
            ..LoaderState::fresh(state.seed, info.epoch)
        };
        self.running = true;
        info
    }

    /// The next batch of the epoch; `None` once the epoch is delivered.
    pub async fn next_batch(&mut self) -> Result<Option<Batch>> {
        if !self.running {
            return Ok(None);
        }
        let start = Instant::now();
        let delivery = self.deliveries.recv().await;
        self.clock.waited_since(start);
        self.take(delivery)
    }

    /// [`DistributedLoader::next_batch`] for a synchronous training loop (outside the runtime).
    pub fn blocking_next_batch(&mut self) -> Result<Option<Batch>> {
        if !self.running {
            return Ok(None);
        }
        let delivery = self.clock.wait(|| self.deliveries.blocking_recv());
        self.take(delivery)
    }

    fn take(&mut self, delivery: Option<Delivery>) -> Result<Option<Batch>> {
        match delivery {
            Some(Delivery::Batch(b)) => {
                self.state.cursor = b.first + b.len() as u64;
                let (waited, elapsed) = self.clock.read();
                let mut stats = self.stats.lock().unwrap_or_else(|p| p.into_inner());
                stats.batches += 1;
                stats.samples += b.len() as u64;
                stats.image_bytes += b.image_bytes() as u64;
                stats.data_wait = waited;
                stats.elapsed = elapsed;
                Ok(Some(b))
            }
            Some(Delivery::EpochEnd) => {
                self.running = false;
                self.state.cursor = self.state.samples;
                Ok(None)
            }
            Some(Delivery::Failed(e)) => {
                self.running = false;
                Err(e)
            }
            None => {
                self.running = false;
                Err(self.stopped())
            }
        }
    }

    fn stopped(&self) -> LoaderError {
        if self.task.is_finished() {
            LoaderError::Stopped("the engine task ended (see the log for its error)".into())
        } else {
            LoaderError::Stopped("the engine task does not answer".into())
        }
    }

    /// Where the loader stands: save it with the checkpoint, give it to [`DistributedLoader::begin`]
    /// (after [`LoaderState::continuation`]) to resume.
    pub fn state(&self) -> LoaderState {
        self.state.clone()
    }

    /// Counters so far.
    pub fn stats(&self) -> LoaderStats {
        let mut stats = self.stats.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let (waited, elapsed) = self.clock.read();
        stats.data_wait = waited;
        stats.elapsed = elapsed;
        stats
    }
}

impl Drop for DistributedLoader {
    fn drop(&mut self) {
        self.task.abort();
    }
}
