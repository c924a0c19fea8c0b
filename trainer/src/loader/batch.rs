//! Batches: samples in epoch order, with in-batch negatives filled, ready for the policy.

use navifleet_policy::processor::HostBatch;
use navifleet_protocol::WireSample;

use super::error::{LoaderError, Result};

/// Consecutive samples of an epoch's order.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// The epoch.
    pub epoch: u64,
    /// Position of the first sample in the epoch's order.
    pub first: u64,
    /// The samples, in order; every goal image is present (negatives filled).
    pub samples: Vec<WireSample>,
}

impl Batch {
    /// Assembles a batch from samples in order, giving each negative (sent with an empty goal)
    /// the current frame of the next sample in the batch from another shard, or its own
    /// current frame if the batch holds one shard only. Fails when shapes disagree.
    pub fn assemble(epoch: u64, first: u64, mut samples: Vec<WireSample>) -> Result<Self> {
        let Some(head) = samples.first() else { return Err(LoaderError::Assembly("empty batch".into())) };
        let shape = (head.frames, head.height, head.width, head.waypoints);
        if let Some(bad) = samples.iter().find(|s| (s.frames, s.height, s.width, s.waypoints) != shape) {
            return Err(LoaderError::Assembly(format!(
                "sample {}#{} has shape {:?}, the batch {shape:?}",
                bad.id.shard,
                bad.id.index,
                (bad.frames, bad.height, bad.width, bad.waypoints)
            )));
        }
        let n = samples.len();
        for i in 0..n {
            if !samples[i].goal.is_empty() {
                continue;
            }
            let donor = (1..n).map(|k| (i + k) % n).find(|&j| samples[j].id.shard != samples[i].id.shard).unwrap_or(i);
            let goal = current_frame(&samples[donor]).to_vec();
            samples[i].goal = goal;
        }
        Ok(Self { epoch, first, samples })
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// True for an empty batch (never produced by the loaders).
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Bytes of image data carried (for throughput reports).
    pub fn image_bytes(&self) -> usize {
        self.samples.iter().map(|s| s.obs.len() + s.goal.len()).sum()
    }

    /// The policy's host batch (uint8 images, f32 targets), for `processor::to_train_batch`.
    pub fn to_host_batch(&self) -> Result<HostBatch> {
        let head = self.samples.first().ok_or_else(|| LoaderError::Assembly("empty batch".into()))?;
        let mut host = HostBatch {
            batch_size: self.samples.len(),
            frames: head.frames as usize,
            hw: [head.height as usize, head.width as usize],
            len_traj_pred: head.waypoints as usize,
            obs: Vec::with_capacity(self.samples.len() * head.obs.len()),
            goal: Vec::with_capacity(self.samples.len() * head.image_len()),
            actions: Vec::with_capacity(self.samples.len() * head.actions.len()),
            distance: Vec::with_capacity(self.samples.len()),
            action_mask: Vec::with_capacity(self.samples.len()),
            action_category: Vec::with_capacity(self.samples.len()),
        };
        for s in &self.samples {
            host.obs.extend_from_slice(&s.obs);
            host.goal.extend_from_slice(&s.goal);
            host.actions.extend_from_slice(&s.actions);
            host.distance.push(s.distance as f32);
            host.action_mask.push(s.action_mask);
            host.action_category.push(i64::from(s.action_category));
        }
        Ok(host)
    }
}

/// The last (current) observation frame of a sample, CHW.
fn current_frame(s: &WireSample) -> &[u8] {
    let image = s.image_len();
    &s.obs[s.obs.len().saturating_sub(image)..]
}

#[cfg(test)]
mod tests {
    use navifleet_protocol::{SampleRef, ShardId};

    use super::*;

    pub(crate) fn sample(shard: u8, index: u32, negative: bool, fill: u8) -> WireSample {
        let (h, w) = (2u16, 3u16);
        let image = 3 * h as usize * w as usize;
        let mut obs = vec![fill; 2 * image];
        obs[image..].fill(fill.wrapping_add(100));
        WireSample {
            id: SampleRef { shard: ShardId::from_content_hash(&[shard; 32]), index },
            frames: 2,
            height: h,
            width: w,
            obs,
            goal: if negative { vec![] } else { vec![7; image] },
            waypoints: 2,
            actions: vec![0.5; 4],
            distance: if negative { 20 } else { 4 },
            goal_is_negative: negative,
            action_mask: 1.0,
            action_category: 1,
            goal_pos: [0.0, 0.0],
        }
    }

    #[test]
    fn negatives_take_the_next_other_shards_current_frame() {
        let b = Batch::assemble(0, 0, vec![sample(1, 0, true, 10), sample(1, 1, false, 20), sample(2, 0, false, 30)])
            .unwrap();
        // Sample 0 (shard 1) skips sample 1 (same shard) and takes sample 2's current frame.
        assert!(b.samples[0].goal.iter().all(|&v| v == 130));
        assert!(b.samples[1].goal.iter().all(|&v| v == 7));
        // A single-shard batch: the negative takes its own current frame.
        let b = Batch::assemble(0, 0, vec![sample(1, 0, true, 10)]).unwrap();
        assert!(b.samples[0].goal.iter().all(|&v| v == 110));
        let host = b.to_host_batch().unwrap();
        assert_eq!((host.batch_size, host.frames, host.hw, host.len_traj_pred), (1, 2, [2, 3], 2));
        assert_eq!(host.goal.len(), 18);
    }

    #[test]
    fn mixed_shapes_are_refused() {
        let mut odd = sample(2, 0, false, 0);
        odd.waypoints = 1;
        odd.actions.truncate(2);
        assert!(Batch::assemble(0, 0, vec![sample(1, 0, false, 0), odd]).is_err());
        assert!(Batch::assemble(0, 0, vec![]).is_err());
    }
}
