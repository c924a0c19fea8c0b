//! Pre-processing between the data plane and the model: uint8 CHW images → ImageNet-normalised
//! float tensors, and host-side training batches → device tensors.
//!
//! Samples travel as uint8 (the dataset crate builds them, workers send them); the float
//! conversion happens once, here, on the device that runs the model.

use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::error::{PolicyError, Result};

/// ImageNet channel means (RGB), as the reference's training loop uses.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// uint8 RGB images, CHW per image, concatenated, → `[n, 3·frames, H, W]` normalised with the
/// ImageNet statistics (`(x/255 − mean)/std` per channel).
///
/// `pixels` holds `n·frames·3·H·W` bytes: image after image, each CHW.
pub fn images_to_tensor(pixels: &[u8], n: usize, frames: usize, hw: [usize; 2], device: &Device) -> Result<Tensor<4>> {
    let [h, w] = hw;
    let plane = h * w;
    let want = n * frames * 3 * plane;
    if pixels.len() != want {
        return Err(PolicyError::Shape {
            op: "images_to_tensor",
            expected: format!("{n}×{frames}×3×{h}×{w} = {want} bytes"),
            got: vec![pixels.len()],
        });
    }
    let mut out = Vec::with_capacity(want);
    for (i, chunk) in pixels.chunks_exact(plane).enumerate() {
        let c = i % 3;
        let (scale, offset) = (1.0 / (255.0 * IMAGENET_STD[c]), -IMAGENET_MEAN[c] / IMAGENET_STD[c]);
        out.extend(chunk.iter().map(|p| f32::from(*p) * scale + offset));
    }
    Ok(Tensor::from_data(TensorData::new(out, [n, frames * 3, h, w]), device))
}

/// One training batch on the host, in the layout the dataset crate produces (all row-major).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HostBatch {
    /// Batch size B.
    pub batch_size: usize,
    /// Frames per sample (context + current).
    pub frames: usize,
    /// Image `[H, W]`.
    pub hw: [usize; 2],
    /// Waypoints per sample.
    pub len_traj_pred: usize,
    /// `B·frames·3·H·W` bytes, sample-major, frames oldest first, each CHW.
    pub obs: Vec<u8>,
    /// `B·3·H·W` bytes.
    pub goal: Vec<u8>,
    /// `B·len·2` cumulative waypoints in normalised (waypoint-spacing) units.
    pub actions: Vec<f32>,
    /// `B` temporal distances to the goal (in steps; negatives carry max_dist_cat).
    pub distance: Vec<f32>,
    /// `B` 0/1 flags: does the action loss apply to this sample.
    pub action_mask: Vec<f32>,
    /// `B` direction classes (rule prior labels).
    pub action_category: Vec<i64>,
}

/// A training batch on the device.
#[derive(Debug, Clone)]
pub struct TrainBatch {
    /// `[B, 3·F, H, W]`, ImageNet-normalised.
    pub obs: Tensor<4>,
    /// `[B, 3, H, W]`, ImageNet-normalised.
    pub goal: Tensor<4>,
    /// `[B, T, 2]` cumulative waypoints (normalised units).
    pub actions: Tensor<3>,
    /// `[B]` distances.
    pub distance: Tensor<1>,
    /// `[B]` action-loss mask.
    pub action_mask: Tensor<1>,
    /// `[B]` direction classes.
    pub action_category: Tensor<1, Int>,
}

impl TrainBatch {
    /// Samples `start .. start + len` of the batch (views, no copy); `len` ≥ 1 and the range
    /// within the batch (Burn panics on an empty or out-of-range narrow).
    pub fn shard(&self, start: usize, len: usize) -> Self {
        Self {
            obs: self.obs.clone().narrow(0, start, len),
            goal: self.goal.clone().narrow(0, start, len),
            actions: self.actions.clone().narrow(0, start, len),
            distance: self.distance.clone().narrow(0, start, len),
            action_mask: self.action_mask.clone().narrow(0, start, len),
            action_category: self.action_category.clone().narrow(0, start, len),
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.actions.dims()[0]
    }

    /// Whether the batch holds no sample.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl HostBatch {
    /// Checks the buffer sizes and uploads to `device`.
    pub fn to_device(&self, device: &Device) -> Result<TrainBatch> {
        let b = self.batch_size;
        let check = |name: &'static str, got: usize, want: usize| {
            if got == want {
                Ok(())
            } else {
                Err(PolicyError::Shape { op: name, expected: format!("{want} values"), got: vec![got] })
            }
        };
        check("HostBatch.actions", self.actions.len(), b * self.len_traj_pred * 2)?;
        check("HostBatch.distance", self.distance.len(), b)?;
        check("HostBatch.action_mask", self.action_mask.len(), b)?;
        check("HostBatch.action_category", self.action_category.len(), b)?;
        Ok(TrainBatch {
            obs: images_to_tensor(&self.obs, b, self.frames, self.hw, device)?,
            goal: images_to_tensor(&self.goal, b, 1, self.hw, device)?,
            actions: Tensor::from_data(TensorData::new(self.actions.clone(), [b, self.len_traj_pred, 2]), device),
            distance: Tensor::from_data(TensorData::new(self.distance.clone(), [b]), device),
            action_mask: Tensor::from_data(TensorData::new(self.action_mask.clone(), [b]), device),
            action_category: Tensor::from_data(TensorData::new(self.action_category.clone(), [b]), device),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn imagenet_normalisation() {
        let dev = Device::flex();
        // One 1×1 image per channel value: R = 255, G = 0, B = 128.
        let t = images_to_tensor(&[255, 0, 128], 1, 1, [1, 1], &dev).unwrap();
        let v = t.into_data().try_into_vec::<f32>().unwrap();
        let want = [(1.0 - 0.485) / 0.229, (0.0 - 0.456) / 0.224, (128.0 / 255.0 - 0.406) / 0.225];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{v:?}");
        }
    }

    #[test]
    fn wrong_sizes_are_refused() {
        let dev = Device::flex();
        assert!(images_to_tensor(&[0; 10], 1, 1, [2, 2], &dev).is_err());
        let hb = HostBatch {
            batch_size: 1,
            frames: 1,
            hw: [1, 1],
            len_traj_pred: 8,
            obs: vec![0; 3],
            goal: vec![0; 3],
            actions: vec![0.0; 15],
            distance: vec![1.0],
            action_mask: vec![1.0],
            action_category: vec![0],
        };
        assert!(hb.to_device(&dev).unwrap_err().to_string().contains("actions"));
    }
}
