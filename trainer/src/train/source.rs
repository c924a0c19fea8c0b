//! [`BatchSource`]: the one interface the training loop pulls batches through, implemented by
//! both loaders, so a run trains on exactly the same batches whether samples come from workers
//! or from local files.

use crate::loader::{Batch, DistributedLoader, EpochInfo, LoaderState, LoaderStats, LocalLoader, Result};

/// Where the loop's batches come from.
pub trait BatchSource {
    /// Starts (or resumes) the epoch `state` names.
    fn begin(&mut self, state: &LoaderState) -> Result<EpochInfo>;
    /// The next batch of the epoch, `None` at its end.
    fn next_batch(&mut self) -> Result<Option<Batch>>;
    /// The position after the last batch handed out.
    fn state(&self) -> LoaderState;
    /// Counters (data wait, duplicates, malformed messages).
    fn stats(&self) -> LoaderStats;
}

impl BatchSource for LocalLoader {
    fn begin(&mut self, state: &LoaderState) -> Result<EpochInfo> {
        LocalLoader::begin(self, state)
    }
    fn next_batch(&mut self) -> Result<Option<Batch>> {
        LocalLoader::next_batch(self)
    }
    fn state(&self) -> LoaderState {
        LocalLoader::state(self)
    }
    fn stats(&self) -> LoaderStats {
        LocalLoader::stats(self)
    }
}

/// The distributed loader through its blocking API: the loop runs on a plain thread while the
/// loader's protocol task runs on the Tokio runtime.
impl BatchSource for DistributedLoader {
    fn begin(&mut self, state: &LoaderState) -> Result<EpochInfo> {
        self.blocking_begin(state)
    }
    fn next_batch(&mut self) -> Result<Option<Batch>> {
        self.blocking_next_batch()
    }
    fn state(&self) -> LoaderState {
        DistributedLoader::state(self)
    }
    fn stats(&self) -> LoaderStats {
        DistributedLoader::stats(self)
    }
}
