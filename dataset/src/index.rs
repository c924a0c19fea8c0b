//! The sample index over a set of episodes (spec §1.3): one entry per `curr` frame, plus the
//! goal index (every frame of every episode) that negatives are drawn from.
//!
//! It holds only odometry and ids, so it is cheap to build, share (`Arc`) and send: a data
//! plane can shard by episode file and compute sample ids and counts with it alone.

use std::collections::HashSet;
use std::ops::Range;
use std::path::PathBuf;

use crate::episode::EpisodeReader;
use crate::error::{Error, Result};
use crate::sample::{SampleConfig, SampleId};

/// What sample construction needs to know about one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeInfo {
    /// Episode id (unique within a dataset).
    pub episode_id: String,
    /// The episode file.
    pub path: PathBuf,
    /// Positions (x, y) in metres, one per frame.
    pub positions: Vec<[f64; 2]>,
    /// Headings in radians, one per frame.
    pub yaws: Vec<f64>,
    /// Metres per step of the source (from the episode metadata).
    pub metric_waypoint_spacing: f64,
}

impl EpisodeInfo {
    /// The info of an opened episode.
    pub fn from_reader(r: &EpisodeReader) -> Self {
        EpisodeInfo {
            episode_id: r.meta().episode_id.clone(),
            path: r.path().to_path_buf(),
            positions: r.positions(),
            yaws: r.yaws(),
            metric_waypoint_spacing: r.meta().metric_waypoint_spacing,
        }
    }

    /// Number of frames.
    pub fn frames(&self) -> usize {
        self.positions.len()
    }
}

/// Samples and goal frames of a set of episodes, in the order given.
#[derive(Debug, Clone)]
pub struct DatasetIndex {
    config: SampleConfig,
    episodes: Vec<EpisodeInfo>,
    /// Per episode: its `curr` range and the global index of its first sample.
    samples: Vec<(Range<usize>, usize)>,
    /// Per episode: global index of its first frame in the goal index.
    first_frame: Vec<usize>,
    total_samples: usize,
    total_frames: usize,
}

impl DatasetIndex {
    /// Indexes `episodes`; ids must be unique since they name samples.
    pub fn new(episodes: Vec<EpisodeInfo>, config: SampleConfig) -> Result<Self> {
        config.validate()?;
        let mut seen = HashSet::new();
        let (mut samples, mut first_frame) = (Vec::with_capacity(episodes.len()), Vec::with_capacity(episodes.len()));
        let (mut total_samples, mut total_frames) = (0usize, 0usize);
        for e in &episodes {
            if !seen.insert(e.episode_id.as_str()) {
                return Err(Error::Episode {
                    episode: e.episode_id.clone(),
                    reason: "duplicate episode id in dataset".into(),
                });
            }
            if e.positions.len() != e.yaws.len() {
                return Err(Error::Episode {
                    episode: e.episode_id.clone(),
                    reason: "positions and yaws differ in length".into(),
                });
            }
            if !(e.metric_waypoint_spacing.is_finite() && e.metric_waypoint_spacing > 0.0) {
                return Err(Error::Episode {
                    episode: e.episode_id.clone(),
                    reason: "metric_waypoint_spacing must be > 0".into(),
                });
            }
            let range = config.curr_range(e.frames());
            samples.push((range.clone(), total_samples));
            first_frame.push(total_frames);
            total_samples += range.len();
            total_frames += e.frames();
        }
        Ok(DatasetIndex { config, episodes, samples, first_frame, total_samples, total_frames })
    }

    /// Opens each file (no image is decoded) and indexes the episodes in the given order.
    pub fn from_readers(readers: &[EpisodeReader], config: SampleConfig) -> Result<Self> {
        Self::new(readers.iter().map(EpisodeInfo::from_reader).collect(), config)
    }

    /// The sample configuration the index was built with.
    pub fn config(&self) -> &SampleConfig {
        &self.config
    }

    /// The episodes, in index order.
    pub fn episodes(&self) -> &[EpisodeInfo] {
        &self.episodes
    }

    /// Number of samples (one per `curr` frame of every episode).
    pub fn len(&self) -> usize {
        self.total_samples
    }

    /// True when no episode is long enough for a sample.
    pub fn is_empty(&self) -> bool {
        self.total_samples == 0
    }

    /// Number of frames in the goal index (every frame of every episode).
    pub fn total_frames(&self) -> usize {
        self.total_frames
    }

    /// Global sample indices of episode `e` (for sharding by episode file).
    pub fn samples_of(&self, e: usize) -> Range<usize> {
        self.samples.get(e).map_or(0..0, |(r, first)| *first..*first + r.len())
    }

    /// (episode, curr) of global sample `index`.
    pub fn locate(&self, index: usize) -> Result<(usize, usize)> {
        if index >= self.total_samples {
            return Err(Error::OutOfRange { what: "sample", index, len: self.total_samples });
        }
        // The last episode whose first sample is <= index and that has samples.
        let e = self.samples.partition_point(|(r, first)| *first + r.len() <= index);
        let (range, first) = &self.samples[e];
        Ok((e, range.start + (index - first)))
    }

    /// The id of global sample `index`.
    pub fn sample_id(&self, index: usize) -> Result<SampleId> {
        let (e, curr) = self.locate(index)?;
        Ok(SampleId { episode_id: self.episodes[e].episode_id.clone(), curr: u32::try_from(curr).unwrap_or(u32::MAX) })
    }

    /// (episode, frame) of entry `u` of the goal index.
    pub fn goal(&self, u: usize) -> Result<(usize, usize)> {
        if u >= self.total_frames {
            return Err(Error::OutOfRange { what: "goal frame", index: u, len: self.total_frames });
        }
        // The last episode starting at or before u; it cannot be empty, since an empty one
        // shares its start with the next episode.
        let e = self.first_frame.partition_point(|&f| f <= u).saturating_sub(1);
        Ok((e, u - self.first_frame[e]))
    }
}
