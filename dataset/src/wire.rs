//! A [`Sample`] in the data plane's wire layout (feature `wire`): the one conversion both the
//! worker (which sends samples) and the trainer's in-process loader (which must yield exactly
//! what the worker sends) use.

use navifleet_protocol::messages::sample::{MAX_FRAMES, MAX_WAYPOINTS};
use navifleet_protocol::{SampleRef, WireSample};

use crate::error::{Error, Result};
use crate::sample::Sample;

impl Sample {
    /// This sample as `id` on the wire, checked against the wire format's bounds so that a
    /// batch of such samples always encodes. A failure means the episode itself is unusable
    /// (absurd sizes, non-finite odometry), not a passing condition.
    pub fn into_wire(self, id: SampleRef) -> Result<WireSample> {
        let s = self;
        let bad = |reason: String| Error::Wire { sample: s.id.to_string(), reason };
        let image = s.image_size.chw_len();
        let (height, width) = (u16::try_from(s.image_size.height), u16::try_from(s.image_size.width));
        let (Ok(height), Ok(width)) = (height, width) else {
            return Err(bad(format!("image size {}x{} is too large", s.image_size.width, s.image_size.height)));
        };
        let frames = if image > 0 && s.obs_images.len().is_multiple_of(image) { s.obs_images.len() / image } else { 0 };
        let frames = u8::try_from(frames).ok().filter(|f| (1..=MAX_FRAMES).contains(f));
        let Some(frames) = frames else {
            return Err(bad(format!("{} observation bytes are not 1..={MAX_FRAMES} frames", s.obs_images.len())));
        };
        let waypoints = u8::try_from(s.actions.len() / 2).ok().filter(|w| (1..=MAX_WAYPOINTS).contains(w));
        let Some(waypoints) = waypoints.filter(|_| s.actions.len().is_multiple_of(2)) else {
            return Err(bad(format!("{} action values are not 1..={MAX_WAYPOINTS} waypoints", s.actions.len())));
        };
        if !(s.goal_image.len() == image || s.goal_is_negative && s.goal_image.is_empty()) {
            return Err(bad(format!("goal image has {} bytes, expected {image}", s.goal_image.len())));
        }
        if !s.actions.iter().chain(&s.goal_pos).all(|v| v.is_finite()) {
            return Err(bad("actions or goal position are not finite (bad odometry)".into()));
        }
        if !(0.0..=1.0).contains(&s.action_mask) {
            return Err(bad(format!("action mask {} is outside [0, 1]", s.action_mask)));
        }
        Ok(WireSample {
            id,
            frames,
            height,
            width,
            obs: s.obs_images,
            goal: s.goal_image,
            waypoints,
            actions: s.actions,
            distance: s.distance,
            goal_is_negative: s.goal_is_negative,
            action_mask: s.action_mask,
            action_category: s.action_category,
            goal_pos: s.goal_pos,
        })
    }
}

#[cfg(test)]
mod tests {
    use navifleet_protocol::{SampleBatch, ShardId, WorkerId, decode, encode};

    use super::*;
    use crate::sample::SampleId;
    use crate::transform::ImageSize;

    fn sample(negative: bool) -> Sample {
        let size = ImageSize { width: 4, height: 3 };
        Sample {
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
        }
    }

    fn id() -> SampleRef {
        SampleRef { shard: ShardId::from_content_hash(&[3; 32]), index: 7 }
    }

    #[test]
    fn samples_convert_and_encode() {
        for negative in [false, true] {
            let w = sample(negative).into_wire(id()).unwrap();
            assert_eq!((w.frames, w.height, w.width, w.waypoints), (4, 3, 4, 8));
            assert_eq!(w.goal.is_empty(), negative);
            let batch = SampleBatch { lease: 1, worker: WorkerId::new("w").unwrap(), seq: 0, samples: vec![w] };
            assert_eq!(decode::<SampleBatch>(&encode(&batch).unwrap()).unwrap(), batch);
        }
    }

    #[test]
    fn bad_samples_are_refused_not_sent() {
        let reason = |s: Sample| match s.into_wire(id()).unwrap_err() {
            Error::Wire { reason, .. } => reason,
            other => panic!("{other}"),
        };
        let mut s = sample(false);
        s.actions[3] = f32::NAN;
        assert!(reason(s).contains("finite"));
        let mut s = sample(false);
        s.goal_image.clear();
        assert!(reason(s).contains("goal"));
        let mut s = sample(false);
        s.obs_images.push(0);
        assert!(reason(s).contains("frames"));
        let mut s = sample(false);
        s.actions.clear();
        assert!(reason(s).contains("waypoints"));
    }
}
