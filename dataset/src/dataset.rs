//! A map-style dataset of training samples over a set of episode files.
//!
//! `get(index, epoch)` plans the sample ([`crate::sample::plan`]), then fetches its 5 frames
//! (4 context + goal), decoding and resizing each one once and keeping it in a byte-budgeted
//! cache. Only a bounded number of episode files are kept open at once.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;

use crate::cache::FrameCache;
use crate::episode::EpisodeReader;
use crate::error::{Error, Result};
use crate::index::DatasetIndex;
use crate::limits::ReadLimits;
use crate::sample::{self, Sample, SampleConfig, SamplePlan};
use crate::transform;

/// Dataset settings.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetConfig {
    /// How samples are built.
    pub sample: SampleConfig,
    /// Seed of the per-sample RNG (goal offsets and negatives). Default 0, the reference seed.
    pub seed: u64,
    /// Bytes of decoded, resized frames kept (27 KiB each at 96×96). Default 256 MiB; 0
    /// disables the cache.
    pub frame_cache_bytes: usize,
    /// Episode files kept open at once. Default 16.
    pub open_files: usize,
    /// Caps on what is read.
    pub limits: ReadLimits,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        DatasetConfig {
            sample: SampleConfig::default(),
            seed: 0,
            frame_cache_bytes: 256 << 20,
            open_files: 16,
            limits: ReadLimits::default(),
        }
    }
}

impl DatasetConfig {
    /// Names the first bad field.
    pub fn validate(&self) -> Result<()> {
        if self.open_files == 0 {
            return Err(Error::config("DatasetConfig", "open_files", "must be >= 1"));
        }
        self.sample.validate()?;
        self.limits.validate()
    }
}

/// Training samples over a fixed list of episodes.
pub struct Dataset {
    index: Arc<DatasetIndex>,
    readers: Vec<EpisodeReader>,
    config: DatasetConfig,
    frames: FrameCache,
    open: VecDeque<usize>,
}

impl std::fmt::Debug for Dataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dataset").field("episodes", &self.readers.len()).field("samples", &self.index.len()).finish()
    }
}

impl Dataset {
    /// Opens and indexes `paths` (no image is decoded); sample order follows `paths`.
    pub fn open(paths: &[PathBuf], config: DatasetConfig) -> Result<Self> {
        config.validate()?;
        let mut readers = Vec::with_capacity(paths.len());
        for p in paths {
            readers.push(EpisodeReader::open_with(p, &config.limits)?);
        }
        let index = Arc::new(DatasetIndex::from_readers(&readers, config.sample.clone())?);
        for r in &mut readers {
            r.release();
        }
        Ok(Dataset { index, readers, frames: FrameCache::new(config.frame_cache_bytes), config, open: VecDeque::new() })
    }

    /// A dataset sharing this one's index and readers' indexes, with its own files and
    /// cache: one per worker thread.
    pub fn fork(&self) -> Self {
        Dataset {
            index: self.index.clone(),
            readers: self.readers.clone(),
            frames: FrameCache::new(self.config.frame_cache_bytes),
            config: self.config.clone(),
            open: VecDeque::new(),
        }
    }

    /// The sample index (ids, per-episode ranges) for sharding and accounting.
    pub fn index(&self) -> &Arc<DatasetIndex> {
        &self.index
    }

    /// The opened episodes, in index order.
    pub fn episodes(&self) -> &[EpisodeReader] {
        &self.readers
    }

    /// Number of samples per epoch.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// True when no episode is long enough for a sample.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// Everything about sample `index` of `epoch` except its pixels.
    pub fn plan(&self, index: usize, epoch: u64) -> Result<SamplePlan> {
        sample::plan(&self.index, index, self.config.seed, epoch)
    }

    /// Sample `index` of `epoch`; the same (seed, epoch, episode, curr) always gives the same
    /// sample.
    pub fn get(&mut self, index: usize, epoch: u64) -> Result<Sample> {
        let plan = self.plan(index, epoch)?;
        self.materialise(plan)
    }

    /// Sample `local` of episode `e` (its shard), with an explicit `seed`, for a data plane that
    /// serves episodes as shards. Everything equals [`Dataset::get`] except that a negative's
    /// goal image is left empty: which frame a negative shows is drawn from the whole dataset,
    /// and a worker holding only some episodes would draw a different one than a worker
    /// holding others. The loader fills it from the batch instead (in-batch negatives), so the
    /// sample is a function of (seed, epoch, episode, index) only, whoever builds it. For the
    /// same reason a negative's `goal_pos` (which the plan reads at the drawn goal's frame
    /// number) is zero.
    pub fn shard_sample(&mut self, e: usize, local: usize, seed: u64, epoch: u64) -> Result<Sample> {
        let range = self.index.samples_of(e);
        if local >= range.len() {
            return Err(Error::OutOfRange { what: "shard sample", index: local, len: range.len() });
        }
        let mut plan = sample::plan(&self.index, range.start + local, seed, epoch)?;
        if plan.goal_is_negative {
            plan.goal_pos = [0.0; 2];
        }
        self.fetch(plan, false)
    }

    /// Fetches the frames a plan names.
    pub fn materialise(&mut self, plan: SamplePlan) -> Result<Sample> {
        self.fetch(plan, true)
    }

    /// Fetches the context frames and, unless it is a negative and `negative_goal` is false,
    /// the goal frame.
    fn fetch(&mut self, plan: SamplePlan, negative_goal: bool) -> Result<Sample> {
        let size = self.config.sample.image_size;
        let mut obs = Vec::with_capacity(plan.context.len() * size.chw_len());
        for &t in &plan.context {
            obs.extend_from_slice(&self.frame(plan.episode, t)?);
        }
        let goal = if plan.goal_is_negative && !negative_goal {
            Vec::new()
        } else {
            self.frame(plan.goal_episode, plan.goal_frame)?.to_vec()
        };
        Ok(Sample {
            id: plan.id,
            obs_images: obs,
            goal_image: goal,
            image_size: size,
            actions: plan.actions,
            distance: plan.distance,
            goal_is_negative: plan.goal_is_negative,
            action_mask: plan.action_mask,
            action_category: plan.action_category,
            goal_pos: plan.goal_pos,
        })
    }

    /// Frame `t` of episode `e`, cropped, resized and laid out CHW.
    pub fn frame(&mut self, e: usize, t: usize) -> Result<Arc<[u8]>> {
        let key = (u32::try_from(e).unwrap_or(u32::MAX), u32::try_from(t).unwrap_or(u32::MAX));
        if let Some(v) = self.frames.get(key) {
            return Ok(v);
        }
        let len = self.readers.len();
        let reader = self.readers.get_mut(e).ok_or(Error::OutOfRange { what: "episode", index: e, len })?;
        let rgb = reader.rgb(t)?;
        let resized = transform::resize_and_aspect_crop(&rgb, self.config.sample.image_size);
        let mut chw = Vec::with_capacity(self.config.sample.image_size.chw_len());
        transform::append_chw(&resized, &mut chw);
        let v: Arc<[u8]> = Arc::from(chw);
        self.frames.insert(key, v.clone());
        self.touch(e);
        Ok(v)
    }

    /// Keeps at most `open_files` episode files open, closing the least recently used.
    fn touch(&mut self, e: usize) {
        if let Some(pos) = self.open.iter().position(|&x| x == e) {
            self.open.remove(pos);
        }
        self.open.push_back(e);
        while self.open.len() > self.config.open_files {
            if let Some(old) = self.open.pop_front()
                && let Some(r) = self.readers.get_mut(old)
            {
                r.release();
            }
        }
    }
}
