//! Sample batches: built samples, worker → trainer, in the layout the model consumes.
//!
//! Images travel as raw `u8` CHW (3 channels) per frame, not JPEG: the worker does the decoding
//! and resizing so the trainer's cores only train. Shapes are declared per sample and checked
//! against the buffers on decode, with bounds, so a hostile batch cannot make the trainer
//! reshape garbage or allocate beyond the envelope's limit.

use serde::{Deserialize, Serialize};

use super::invalid;
use crate::error::Result;
use crate::ids::{ShardId, WorkerId};
use crate::kind::{Kind, Validate};

/// Colour channels per image (RGB).
pub const CHANNELS: usize = 3;
/// Largest image height or width.
pub const MAX_IMAGE_SIDE: u16 = 1024;
/// Most observation frames (context + current) per sample.
pub const MAX_FRAMES: u8 = 16;
/// Most predicted waypoints per sample.
pub const MAX_WAYPOINTS: u8 = 64;

/// Which sample this is: the lease's shard and the index the lease named.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct SampleRef {
    /// The shard.
    pub shard: ShardId,
    /// Index within the shard (one of the lease's `indices`); the ledger marks it used.
    pub index: u32,
}

/// One training sample, ready for the model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WireSample {
    /// Identity, for exactly-once accounting.
    pub id: SampleRef,
    /// Observation frames F (context frames + current), oldest first.
    pub frames: u8,
    /// Image height H in pixels (observations and goal share it).
    pub height: u16,
    /// Image width W in pixels.
    pub width: u16,
    /// F frames of CHW `u8`: `frames · 3 · height · width` bytes.
    #[serde(with = "serde_bytes")]
    pub obs: Vec<u8>,
    /// Goal image, CHW `u8`: `3 · height · width` bytes; empty for a negative
    /// (`goal_is_negative`), whose goal the trainer's loader takes from another sample of the
    /// batch (in-batch negatives), so that a sample depends only on its own shard.
    #[serde(with = "serde_bytes")]
    pub goal: Vec<u8>,
    /// Predicted waypoints L; `actions` holds L (x, y) pairs.
    pub waypoints: u8,
    /// Cumulative waypoints in the robot frame, normalised units, `2 · waypoints` values,
    /// (x, y) interleaved.
    pub actions: Vec<f32>,
    /// Temporal distance to the goal in steps (the distance head's target).
    pub distance: u32,
    /// The goal is from another trajectory (a negative): the distance loss still applies.
    pub goal_is_negative: bool,
    /// 1.0 where the action loss applies, 0.0 where it is masked (goal too near or too far).
    pub action_mask: f32,
    /// Direction class for the rule-based prior.
    pub action_category: u8,
    /// Goal position relative to the current pose, normalised.
    pub goal_pos: [f32; 2],
}

impl WireSample {
    /// Bytes of one CHW image of this sample's size.
    pub fn image_len(&self) -> usize {
        CHANNELS * self.height as usize * self.width as usize
    }

    /// Checks shapes, bounds and buffer lengths; `at` is the index within the batch, for errors.
    fn check(&self, at: usize) -> Result<()> {
        let bad =
            |field: &str, reason: String| Err(invalid(Kind::SampleBatch, format!("samples[{at}].{field}"), reason));
        if self.frames == 0 || self.frames > MAX_FRAMES {
            return bad("frames", format!("is {}, must be 1..={MAX_FRAMES}", self.frames));
        }
        for (field, side) in [("height", self.height), ("width", self.width)] {
            if side == 0 || side > MAX_IMAGE_SIDE {
                return bad(field, format!("is {side}, must be 1..={MAX_IMAGE_SIDE}"));
            }
        }
        if self.waypoints == 0 || self.waypoints > MAX_WAYPOINTS {
            return bad("waypoints", format!("is {}, must be 1..={MAX_WAYPOINTS}", self.waypoints));
        }
        let image = self.image_len();
        let obs = self.frames as usize * image;
        if self.obs.len() != obs {
            return bad("obs", format!("has {} bytes, shape F·3·H·W needs {obs}", self.obs.len()));
        }
        if self.goal.len() != image && !(self.goal_is_negative && self.goal.is_empty()) {
            return bad(
                "goal",
                format!("has {} bytes, shape 3·H·W needs {image} (or 0 for a negative)", self.goal.len()),
            );
        }
        let actions = 2 * self.waypoints as usize;
        if self.actions.len() != actions {
            return bad("actions", format!("has {} values, 2·waypoints needs {actions}", self.actions.len()));
        }
        if let Some(i) = self.actions.iter().position(|a| !a.is_finite()) {
            return bad("actions", format!("value {i} is not finite"));
        }
        if !self.goal_pos.iter().all(|v| v.is_finite()) {
            return bad("goal_pos", "is not finite".into());
        }
        if !(0.0..=1.0).contains(&self.action_mask) {
            return bad("action_mask", format!("is {}, must be in [0, 1]", self.action_mask));
        }
        Ok(())
    }
}

/// Built samples of one lease. Sent only within credit; `seq` lets the trainer spot gaps and
/// duplicates per lease.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleBatch {
    /// The lease the samples belong to (also in the key).
    pub lease: u64,
    /// The sending worker (also in the key).
    pub worker: WorkerId,
    /// 0, 1, 2, ... within the lease.
    pub seq: u32,
    /// The samples, in the lease's order.
    pub samples: Vec<WireSample>,
}

impl Validate for SampleBatch {
    fn validate(&self) -> Result<()> {
        if self.samples.is_empty() {
            return Err(invalid(Kind::SampleBatch, "samples", "must not be empty"));
        }
        self.samples.iter().enumerate().try_for_each(|(i, s)| s.check(i))
    }
}
