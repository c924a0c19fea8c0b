//! [`LocalLoader`]: the distributed loader's order and batches from episode files on this
//! machine, built on a thread pool. For single-machine training and as the baseline the Zenoh
//! path is measured against: it yields exactly the batches [`super::DistributedLoader`] yields
//! for the same files, seed and epoch.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use navifleet_dataset::{Dataset, DatasetConfig, file_sha256, find_episodes};
use navifleet_protocol::{SampleRef, ShardId, WireSample};

use super::batch::Batch;
use super::config::LoaderConfig;
use super::engine::EpochInfo;
use super::error::{LoaderError, Result};
use super::mix::DataMix;
use super::order::{Catalogue, CatalogueEntry, Slot, epoch_order};
use super::state::LoaderState;
use super::stats::{LoaderStats, WaitClock};

struct Job {
    generation: u64,
    position: u64,
    episode: usize,
    local: usize,
    shard: ShardId,
    index: u32,
    seed: u64,
    epoch: u64,
}

struct Built {
    generation: u64,
    position: u64,
    sample: Result<WireSample>,
}

/// Batches from local files, in the distributed loader's order.
pub struct LocalLoader {
    catalogue: Catalogue,
    episode_of: Vec<usize>,
    cfg: LoaderConfig,
    jobs: Option<SyncSender<Job>>,
    results: Receiver<Built>,
    threads: Vec<JoinHandle<()>>,
    generation: u64,
    order: Vec<Slot>,
    submitted: u64,
    buffer: BTreeMap<u64, WireSample>,
    state: LoaderState,
    running: bool,
    stats: LoaderStats,
    clock: WaitClock,
}

impl LocalLoader {
    /// Indexes the episodes under `dirs` (hashing each file for its shard id) and starts
    /// `threads` sample builders.
    pub fn open(dirs: &[PathBuf], dataset: DatasetConfig, cfg: LoaderConfig, threads: usize) -> Result<Self> {
        cfg.validate()?;
        let found = find_episodes(dirs)?;
        // Identical files are one shard (as on the wire): keep the first of each.
        let mut files = Vec::new();
        let mut shard_ids = Vec::new();
        let mut seen = std::collections::HashSet::new();
        for path in found.episodes {
            let shard = ShardId::from_content_hash(&file_sha256(&path)?);
            if seen.insert(shard.clone()) {
                files.push(path);
                shard_ids.push(shard);
            }
        }
        let ds = Dataset::open(&files, dataset)?;
        let entries: Vec<CatalogueEntry> = shard_ids
            .iter()
            .enumerate()
            .map(|(e, shard)| CatalogueEntry {
                shard: shard.clone(),
                samples: u32::try_from(ds.index().samples_of(e).len()).unwrap_or(u32::MAX),
            })
            .collect();
        let catalogue = Catalogue::new(entries);
        let by_shard: HashMap<&ShardId, usize> = shard_ids.iter().enumerate().map(|(e, s)| (s, e)).collect();
        let episode_of = catalogue.entries().iter().map(|c| by_shard.get(&c.shard).copied().unwrap_or(0)).collect();

        let (jobs, job_rx) = sync_channel::<Job>(cfg.window);
        let (done, results) = sync_channel::<Built>(cfg.window);
        let job_rx = Arc::new(Mutex::new(job_rx));
        let threads = (0..threads.max(1))
            .map(|_| {
                let (job_rx, done, mut ds) = (job_rx.clone(), done.clone(), ds.fork());
                std::thread::spawn(move || build_loop(&job_rx, &done, &mut ds))
            })
            .collect();
        let state = LoaderState::fresh(cfg.seed, 0);
        Ok(Self {
            catalogue,
            episode_of,
            cfg,
            jobs: Some(jobs),
            results,
            threads,
            generation: 0,
            order: Vec::new(),
            submitted: 0,
            buffer: BTreeMap::new(),
            state,
            running: false,
            stats: LoaderStats::default(),
            clock: WaitClock::default(),
        })
    }

    /// Samples epochs from `mix`'s weighted groups (fine-tuning); call before the first
    /// [`LocalLoader::begin`].
    pub fn set_mix(&mut self, mix: &DataMix) {
        self.catalogue = self.catalogue.clone().mixed(mix);
    }

    /// The shards found.
    pub fn catalogue(&self) -> &Catalogue {
        &self.catalogue
    }

    /// Starts (or resumes) the epoch `state` names; a resume fails if the files changed.
    pub fn begin(&mut self, state: &LoaderState) -> Result<EpochInfo> {
        state.validate()?;
        if state.seed != self.cfg.seed {
            return Err(LoaderError::BadState(format!("state has seed {}, the loader {}", state.seed, self.cfg.seed)));
        }
        let digest = hex::encode(self.catalogue.digest());
        if !state.catalogue.is_empty() && state.catalogue != digest {
            let reason = format!("saved {}, now {digest}", state.catalogue);
            return Err(LoaderError::CatalogueChanged { epoch: state.epoch, reason });
        }
        let mut order = epoch_order(&self.catalogue, self.cfg.seed, state.epoch, self.cfg.shuffle_block);
        if !self.cfg.keep_last {
            order.truncate(order.len() - order.len() % self.cfg.batch_size);
        }
        let samples = order.len() as u64;
        if state.cursor > samples {
            return Err(LoaderError::BadState(format!("cursor {} beyond {samples} samples", state.cursor)));
        }
        self.generation += 1;
        self.order = order;
        self.buffer.clear();
        self.submitted = state.cursor;
        self.state = LoaderState {
            catalogue: digest.clone(),
            samples,
            cursor: state.cursor,
            ..LoaderState::fresh(self.cfg.seed, state.epoch)
        };
        self.running = true;
        Ok(EpochInfo {
            epoch: state.epoch,
            samples,
            shards: self.catalogue.entries().len(),
            catalogue: digest,
            start: state.cursor,
        })
    }

    /// The next batch; `None` once the epoch is delivered.
    pub fn next_batch(&mut self) -> Result<Option<Batch>> {
        if !self.running {
            return Ok(None);
        }
        let cursor = self.state.cursor;
        let remaining = self.state.samples - cursor;
        if remaining == 0 {
            self.running = false;
            return Ok(None);
        }
        let want = remaining.min(self.cfg.batch_size as u64);
        self.submit()?;
        let ready = |buffer: &BTreeMap<u64, WireSample>| (cursor..cursor + want).all(|p| buffer.contains_key(&p));
        while !ready(&self.buffer) {
            self.submit()?;
            let built = self.clock.wait(|| self.results.recv());
            let built = built.map_err(|_| LoaderError::Stopped("sample builders exited".into()))?;
            if built.generation != self.generation {
                continue;
            }
            self.buffer.insert(built.position, built.sample?);
        }
        let samples: Vec<WireSample> = (cursor..cursor + want).filter_map(|p| self.buffer.remove(&p)).collect();
        self.state.cursor += want;
        self.submit()?;
        let batch = Batch::assemble(self.state.epoch, cursor, samples)?;
        self.stats.batches += 1;
        self.stats.samples += want;
        self.stats.received += want;
        self.stats.image_bytes += batch.image_bytes() as u64;
        Ok(Some(batch))
    }

    /// Queues builds up to a window ahead of the cursor, as far as the job queue has room
    /// (never blocking: a full queue means the builders are busy, and their results must be
    /// drained for them to go on).
    fn submit(&mut self) -> Result<()> {
        let end = (self.state.cursor + self.cfg.window as u64).min(self.state.samples);
        let jobs = self.jobs.as_ref().ok_or_else(|| LoaderError::Stopped("loader closed".into()))?;
        while self.submitted < end {
            let p = self.submitted;
            let slot = self.order[p as usize];
            let entry = &self.catalogue.entries()[slot.shard as usize];
            let job = Job {
                generation: self.generation,
                position: p,
                episode: self.episode_of[slot.shard as usize],
                local: slot.index as usize,
                shard: entry.shard.clone(),
                index: slot.index,
                seed: self.cfg.seed,
                epoch: self.state.epoch,
            };
            match jobs.try_send(job) {
                Ok(()) => self.submitted += 1,
                Err(std::sync::mpsc::TrySendError::Full(_)) => return Ok(()),
                Err(std::sync::mpsc::TrySendError::Disconnected(_)) => {
                    return Err(LoaderError::Stopped("sample builders exited".into()));
                }
            }
        }
        Ok(())
    }

    /// Where the loader stands (see [`LoaderState`]).
    pub fn state(&self) -> LoaderState {
        self.state.clone()
    }

    /// Counters so far.
    pub fn stats(&self) -> LoaderStats {
        let mut stats = self.stats.clone();
        (stats.data_wait, stats.elapsed) = self.clock.read();
        stats
    }
}

impl Drop for LocalLoader {
    fn drop(&mut self) {
        self.jobs = None; // builders see the channel close and exit
        while self.results.try_recv().is_ok() {}
        for t in self.threads.drain(..) {
            // Unblock a builder waiting to send its last result.
            while !t.is_finished() {
                while self.results.try_recv().is_ok() {}
                std::thread::yield_now();
            }
            let _ = t.join();
        }
    }
}

fn build_loop(jobs: &Mutex<Receiver<Job>>, done: &SyncSender<Built>, ds: &mut Dataset) {
    loop {
        let job = match jobs.lock() {
            Ok(rx) => rx.recv(),
            Err(_) => return,
        };
        let Ok(job) = job else { return };
        let sample = ds
            .shard_sample(job.episode, job.local, job.seed, job.epoch)
            .map_err(LoaderError::from)
            .and_then(|s| Ok(s.into_wire(SampleRef { shard: job.shard, index: job.index })?));
        if done.send(Built { generation: job.generation, position: job.position, sample }).is_err() {
            return;
        }
    }
}
