//! One training sample, built exactly as the reference `ViNT_Dataset.__getitem__` does
//! (spec §1.3–1.4), and the configuration it depends on.
//!
//! Building is split in two: [`plan`] decides everything that needs no pixels (goal, context
//! frames, actions, masks, class) from odometry and a seeded RNG; the dataset then fetches
//! and transforms the frames the plan names. A data plane can plan, shard and account for
//! samples without decoding a single image.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};

use crate::actions::{self, DIRECTION_BINS};
use crate::error::{Error, Result};
use crate::index::DatasetIndex;
use crate::transform::ImageSize;

/// Sample construction parameters; defaults are the reference's navibridge.yaml values.
///
/// Deserialises from a TOML/JSON table where every field is optional (`[sample]` in the worker
/// and trainer configs); unknown fields are refused.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SampleConfig {
    /// Past frames besides the current one (frames curr−3s … curr). Default 3.
    pub context_size: usize,
    /// Waypoints predicted. Default 8.
    pub len_traj_pred: usize,
    /// Frame stride s between context frames and waypoints. Default 1 (no dataset sets it).
    pub waypoint_spacing: usize,
    /// Frames at the end of each episode never used as `curr`. Default 0 (recon/sacson use 3).
    pub end_slack: usize,
    /// Largest goal distance in steps (`distance.max_dist_cat`); negatives get this distance.
    /// Default 20.
    pub max_dist_cat: usize,
    /// The action loss is masked unless `min_action_distance < distance`. Default 3.
    pub min_action_distance: usize,
    /// ... and `distance < max_action_distance`. Default 20.
    pub max_action_distance: usize,
    /// Divide actions by `metric_waypoint_spacing · s`. Default true.
    pub normalize: bool,
    /// Model input size. Default 96×96.
    pub image_size: ImageSize,
    /// Direction-class bins in degrees. Default [`DIRECTION_BINS`].
    pub direction_bins: Vec<[f64; 2]>,
}

impl Default for SampleConfig {
    fn default() -> Self {
        SampleConfig {
            context_size: 3,
            len_traj_pred: 8,
            waypoint_spacing: 1,
            end_slack: 0,
            max_dist_cat: 20,
            min_action_distance: 3,
            max_action_distance: 20,
            normalize: true,
            image_size: ImageSize::default(),
            direction_bins: DIRECTION_BINS.to_vec(),
        }
    }
}

impl SampleConfig {
    /// Names the first bad field.
    pub fn validate(&self) -> Result<()> {
        let bad = |f, r: &str| Err(Error::config("SampleConfig", f, r));
        if self.len_traj_pred == 0 || self.len_traj_pred > 256 {
            return bad("len_traj_pred", "must be 1..=256");
        }
        if self.waypoint_spacing == 0 {
            return bad("waypoint_spacing", "must be >= 1");
        }
        if self.context_size > 64 {
            return bad("context_size", "must be <= 64");
        }
        if self.max_dist_cat == 0 {
            return bad("max_dist_cat", "must be >= 1");
        }
        if self.min_action_distance >= self.max_action_distance {
            return bad("min_action_distance", "must be < max_action_distance");
        }
        if self.direction_bins.is_empty()
            || self.direction_bins.len() > 255
            || self.direction_bins.iter().any(|b| b[0] >= b[1] || b[0].is_nan() || b[1].is_nan())
        {
            return bad("direction_bins", "1..=255 bins with lo < hi");
        }
        self.image_size.validate()
    }

    /// A sha256 over every field, in a fixed encoding: workers put it in their shard
    /// announcements and the trainer refuses shards counted under another configuration
    /// (the sample counts and shapes would not match what it plans and trains on).
    pub fn digest(&self) -> [u8; 32] {
        let mut h = Sha256::new();
        h.update(b"navifleet-sample-config-v1");
        for v in [
            self.context_size,
            self.len_traj_pred,
            self.waypoint_spacing,
            self.end_slack,
            self.max_dist_cat,
            self.min_action_distance,
            self.max_action_distance,
        ] {
            h.update((v as u64).to_le_bytes());
        }
        h.update([u8::from(self.normalize)]);
        h.update(self.image_size.width.to_le_bytes());
        h.update(self.image_size.height.to_le_bytes());
        h.update((self.direction_bins.len() as u64).to_le_bytes());
        for [lo, hi] in &self.direction_bins {
            h.update(lo.to_bits().to_le_bytes());
            h.update(hi.to_bits().to_le_bytes());
        }
        h.finalize().into()
    }

    /// The `curr` values an episode of `frames` frames yields:
    /// `[context_size·s, frames − end_slack − len_traj_pred·s)`.
    pub fn curr_range(&self, frames: usize) -> std::ops::Range<usize> {
        let s = self.waypoint_spacing;
        let start = self.context_size * s;
        let end = frames.saturating_sub(self.end_slack + self.len_traj_pred * s);
        start..end.max(start)
    }
}

/// Stable identity of a sample: the episode and the current frame.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SampleId {
    /// Episode id (from the episode's metadata).
    pub episode_id: String,
    /// The current frame index.
    pub curr: u32,
}

impl std::fmt::Display for SampleId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}@{}", self.episode_id, self.curr)
    }
}

/// Everything about a sample except its pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct SamplePlan {
    /// Stable id.
    pub id: SampleId,
    /// Episode index in the dataset.
    pub episode: usize,
    /// Context frame indices in `episode`, oldest first (curr−context·s … curr).
    pub context: Vec<usize>,
    /// Episode of the goal frame (another one for most negatives).
    pub goal_episode: usize,
    /// Goal frame index in `goal_episode`.
    pub goal_frame: usize,
    /// Goal distance in steps; `max_dist_cat` for negatives.
    pub distance: u32,
    /// The goal was drawn from the whole dataset (offset 0).
    pub goal_is_negative: bool,
    /// Cumulative waypoints, row-major `len_traj_pred × 2`, normalised units when normalising.
    pub actions: Vec<f32>,
    /// Goal position in the robot frame, same units (visualisation only).
    pub goal_pos: [f32; 2],
    /// 1 when the action loss applies (distance in (min, max) and not negative), else 0.
    pub action_mask: f32,
    /// Direction class of the last waypoint.
    pub action_category: u8,
}

/// A training sample, images kept uint8 (the policy converts and ImageNet-normalises).
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Stable id.
    pub id: SampleId,
    /// `(context_size + 1, 3, H, W)` CHW uint8, oldest frame first.
    pub obs_images: Vec<u8>,
    /// `(3, H, W)` CHW uint8; empty for a negative from [`crate::Dataset::shard_sample`].
    pub goal_image: Vec<u8>,
    /// Image size the buffers use.
    pub image_size: ImageSize,
    /// Cumulative waypoints, row-major `len_traj_pred × 2`.
    pub actions: Vec<f32>,
    /// Goal distance in steps.
    pub distance: u32,
    /// The goal is a negative.
    pub goal_is_negative: bool,
    /// Action-loss mask (0 or 1).
    pub action_mask: f32,
    /// Direction class of the last waypoint.
    pub action_category: u8,
    /// Goal position in the robot frame (visualisation only).
    pub goal_pos: [f32; 2],
}

/// The RNG of one sample: a function of (seed, epoch, episode id, curr) only, so a sample is
/// the same whichever worker builds it and in whatever order.
pub fn sample_rng(seed: u64, epoch: u64, episode_id: &str, curr: usize) -> ChaCha8Rng {
    let mut h = Sha256::new();
    h.update(b"navifleet-sample-v1");
    h.update(seed.to_le_bytes());
    h.update(epoch.to_le_bytes());
    h.update((episode_id.len() as u64).to_le_bytes());
    h.update(episode_id.as_bytes());
    h.update((curr as u64).to_le_bytes());
    ChaCha8Rng::from_seed(h.finalize().into())
}

/// Plans sample `index` of `ds` for `epoch` (spec §1.4 steps 1, 2, 4, 5, 6).
///
/// Negatives are drawn from every frame of `ds`, as the reference draws from its whole split:
/// index the whole split (no images needed) even when a worker serves only some of it, or
/// the negative distribution shifts with the shard.
pub fn plan(ds: &DatasetIndex, index: usize, seed: u64, epoch: u64) -> Result<SamplePlan> {
    let cfg = ds.config();
    let (episode, curr) = ds.locate(index)?;
    let ep = &ds.episodes()[episode];
    let s = cfg.waypoint_spacing;
    let frames = ep.positions.len();
    let max_goal_dist = (cfg.max_dist_cat * s).min(frames - curr - 1);
    let mut rng = sample_rng(seed, epoch, &ep.episode_id, curr);
    let offset = rng.random_range(0..=max_goal_dist);
    let (goal_episode, goal_frame, goal_time, distance, negative) = if offset == 0 {
        let (ge, gf) = ds.goal(rng.random_range(0..ds.total_frames()))?;
        (ge, gf, gf, cfg.max_dist_cat, true)
    } else {
        // With s > 1 the reference can step past the end; clamp instead of failing.
        let g = (curr + offset * s).min(frames - 1);
        (episode, g, g, offset, false)
    };
    let scale = cfg.normalize.then_some(ep.metric_waypoint_spacing * s as f64);
    let (actions, goal_pos) =
        actions::compute_actions(&ep.positions, &ep.yaws, curr, goal_time, cfg.len_traj_pred, s, scale);
    let n = actions.len();
    let action_category = actions::direction_class([actions[n - 2], actions[n - 1]], &cfg.direction_bins);
    let masked_in = distance < cfg.max_action_distance && distance > cfg.min_action_distance && !negative;
    Ok(SamplePlan {
        id: SampleId { episode_id: ep.episode_id.clone(), curr: u32::try_from(curr).unwrap_or(u32::MAX) },
        episode,
        context: (0..=cfg.context_size).map(|k| curr - (cfg.context_size - k) * s).collect(),
        goal_episode,
        goal_frame,
        distance: u32::try_from(distance).unwrap_or(u32::MAX),
        goal_is_negative: negative,
        actions,
        goal_pos,
        action_mask: if masked_in { 1.0 } else { 0.0 },
        action_category,
    })
}
