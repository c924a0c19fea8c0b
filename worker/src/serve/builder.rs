//! The build pool: plain threads, one [`Dataset::fork`] each (own open files, own frame cache),
//! that take the next sample from the lease table, build it (JPEG decode, crop, resize) and put
//! it back. Decoding never runs on the async runtime, so a busy pool cannot delay credits,
//! revokes or heartbeats. The table's queue bound is what stops the builders when the trainer
//! is slow: a builder with nothing it may take waits on [`Shared::work_ready`].

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

use anyhow::{Context, Result};
use navifleet_dataset::Dataset;
use navifleet_protocol::{SampleRef, WireSample};

use super::leases::{BuildFailure, LeaseTable, Outgoing, Work};

/// The lease table and the signals around it, shared by the builders and the async driver.
#[derive(Debug)]
pub struct Shared {
    table: Mutex<LeaseTable>,
    /// Builders wait here for work or queue space.
    work_ready: Condvar,
    /// The sender task waits here for something to publish.
    pub outgoing: tokio::sync::Notify,
    stop: AtomicBool,
}

impl Shared {
    /// Wraps `table`.
    pub fn new(table: LeaseTable) -> Arc<Self> {
        Arc::new(Shared {
            table: Mutex::new(table),
            work_ready: Condvar::new(),
            outgoing: tokio::sync::Notify::new(),
            stop: AtomicBool::new(false),
        })
    }

    /// The table. A poisoned lock only means a thread panicked while holding it; the table's
    /// methods never leave it half-updated, so it is used as is.
    fn lock(&self) -> MutexGuard<'_, LeaseTable> {
        self.table.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Reads the table without waking anyone.
    pub fn read<R>(&self, f: impl FnOnce(&LeaseTable) -> R) -> R {
        f(&self.lock())
    }

    /// Changes the table, then wakes the builders and the sender: any change (a grant, a credit,
    /// a revoke, a built sample) may have made work or a batch ready.
    pub fn update<R>(&self, f: impl FnOnce(&mut LeaseTable) -> R) -> R {
        let r = f(&mut self.lock());
        self.work_ready.notify_all();
        self.outgoing.notify_one();
        r
    }

    /// The next message to publish; a batch taken frees queue space, so builders are woken.
    pub fn poll(&self) -> Option<Outgoing> {
        let out = self.lock().poll();
        if out.is_some() {
            self.work_ready.notify_all();
        }
        out
    }

    /// Tells the builders to stop after the sample they are building.
    fn stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
        // Taken so that no builder is between its check of `stop` and its wait.
        drop(self.lock());
        self.work_ready.notify_all();
    }

    fn stopped(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }
}

/// The builder threads.
#[derive(Debug)]
pub struct BuildPool {
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
}

impl BuildPool {
    /// Starts `threads` builders, each with its own fork of `dataset`.
    pub fn start(shared: Arc<Shared>, dataset: &Dataset, threads: usize) -> Result<Self> {
        let base = Arc::new(Mutex::new(dataset.fork()));
        let mut handles = Vec::with_capacity(threads);
        for i in 0..threads.max(1) {
            let (shared, base, ds) = (shared.clone(), base.clone(), dataset.fork());
            let handle = std::thread::Builder::new()
                .name(format!("nf-build-{i}"))
                .spawn(move || builder_loop(&shared, ds, &base))
                .context("starting a sample-building thread")?;
            handles.push(handle);
        }
        Ok(BuildPool { shared, threads: handles })
    }

    /// Stops the builders and waits for them (each finishes the sample it is building).
    pub fn join(self) {
        self.shared.stop();
        for t in self.threads {
            let _ = t.join();
        }
    }
}

/// One builder: take work, build, report, until stopped.
fn builder_loop(shared: &Shared, mut ds: Dataset, base: &Mutex<Dataset>) {
    loop {
        let work = {
            let mut table = shared.lock();
            loop {
                if shared.stopped() {
                    return;
                }
                if let Some(w) = table.take_work() {
                    break w;
                }
                table = shared.work_ready.wait(table).unwrap_or_else(|p| p.into_inner());
            }
        };
        let result = match catch_unwind(AssertUnwindSafe(|| build(&mut ds, &work))) {
            Ok(r) => r,
            Err(_) => {
                // The dataset handle may be inconsistent after a panic: start over from a fresh fork.
                ds = base.lock().unwrap_or_else(|p| p.into_inner()).fork();
                Err(BuildFailure {
                    reason: "building the sample panicked (a bug; see the worker's log)".into(),
                    retryable: false,
                })
            }
        };
        shared.update(|t| t.built(&work, result));
    }
}

/// Builds one sample of a lease.
pub fn build(ds: &mut Dataset, w: &Work) -> Result<WireSample, BuildFailure> {
    let sample = ds.shard_sample(w.episode, w.index as usize, w.seed, w.epoch).map_err(|e| BuildFailure {
        // An I/O error may pass (a remount, a busy disk); anything else is in the file itself.
        retryable: matches!(e, navifleet_dataset::Error::Io { .. }),
        reason: e.to_string(),
    })?;
    sample
        .into_wire(SampleRef { shard: w.shard.clone(), index: w.index })
        .map_err(|e| BuildFailure { reason: e.to_string(), retryable: false })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use navifleet_dataset::{ImageSize, Sample, SampleId};
    use navifleet_protocol::{SampleBatch, ShardId, WorkerId, encode};

    use super::*;

    #[test]
    fn the_size_estimate_bounds_the_encoded_batch() {
        let size = ImageSize { width: 4, height: 3 };
        for negative in [false, true] {
            let s = Sample {
                id: SampleId { episode_id: "e".into(), curr: 3 },
                obs_images: vec![1; 4 * size.chw_len()],
                goal_image: if negative { vec![] } else { vec![2; size.chw_len()] },
                image_size: size,
                actions: vec![0.5; 16],
                distance: 20,
                goal_is_negative: negative,
                action_mask: 0.0,
                action_category: 2,
                goal_pos: [1.0, -1.0],
            };
            let w = s.into_wire(SampleRef { shard: ShardId::from_content_hash(&[3; 32]), index: 7 }).unwrap();
            let batch = SampleBatch { lease: 1, worker: WorkerId::new("w").unwrap(), seq: 0, samples: vec![w] };
            assert!(super::super::leases::wire_size(&batch.samples[0]) >= encode(&batch).unwrap().len() - 16);
        }
    }
}
