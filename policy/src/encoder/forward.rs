//! The checked (`try_*`) forward API of [`VisionEncoder`]: the whole encoder and the pieces
//! deployment caches. Every shape is validated up front, so a bad one is a
//! [`PolicyError::Shape`] rather than a panic inside a backend op. The plain methods in
//! `mod.rs` call these and panic with the same message.

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};

use burn::tensor::{Bool, Device, Tensor, TensorData};

use super::VisionEncoder;
use crate::error::{PolicyError, Result};

fn shape_error(op: &'static str, expected: String, got: &[usize]) -> PolicyError {
    PolicyError::Shape { op, expected, got: got.to_vec() }
}

impl VisionEncoder {
    /// Frames → tokens: observation backbone and projection, all frames in one batched call.
    ///
    /// # Shapes
    ///
    /// - frames: `[N, 3, H, W]`, ImageNet-normalised
    /// - output: `[N, E]`
    pub fn try_encode_frames(&self, frames: Tensor<4>) -> Result<Tensor<2>> {
        self.obs_encoder.check_input("VisionEncoder::encode_frames", frames.dims())?;
        Ok(self.compress_obs_enc.forward(self.obs_encoder.forward(frames)))
    }

    /// The goal token from the current frame and the goal image (channels in that order).
    ///
    /// # Shapes
    ///
    /// - current, goal: `[B, 3, H, W]`, ImageNet-normalised
    /// - output: `[B, E]`
    pub fn try_encode_goal(&self, current: Tensor<4>, goal: Tensor<4>) -> Result<Tensor<2>> {
        let op = "VisionEncoder::encode_goal";
        if goal.dims() != current.dims() {
            return Err(shape_error(op, format!("{:?} (as current)", current.dims()), &goal.dims()));
        }
        let obsgoal = Tensor::cat(vec![current, goal], 1);
        self.goal_encoder.check_input(op, obsgoal.dims())?;
        Ok(self.compress_goal_enc.forward(self.goal_encoder.forward(obsgoal)))
    }

    /// Observation stack → one token per frame, oldest first.
    ///
    /// # Shapes
    ///
    /// - obs: `[B, 3·F, H, W]`, frames oldest first
    /// - output: `[B, F, E]`
    pub fn try_encode_obs(&self, obs: Tensor<4>) -> Result<Tensor<3>> {
        let [b, c, _, _] = obs.dims();
        let f = self.num_frames;
        if c != 3 * f {
            let expected = format!("[B, {}, H, W]", 3 * f);
            return Err(shape_error("VisionEncoder::encode_obs", expected, &obs.dims()));
        }
        let (tokens, _) = self.encode_frames_and_goal(frames_of(obs, f), None)?;
        let e = tokens.dims()[1];
        Ok(tokens.reshape([f, b, e]).swap_dims(0, 1))
    }

    /// Frame tokens `[N, E]` and, when `goal` = (current, goal) is given, the goal token
    /// `[B, E]`.
    ///
    /// Where [`overlap`] allows, the images are split into two halves that run on two threads:
    /// on a CPU backend a large share of the backbone (every element-wise op) runs on one core
    /// at a time, so a second independent op sequence fills the other core. Each image's
    /// computation is the same either way; only how images are grouped into batches changes.
    pub(crate) fn encode_frames_and_goal(
        &self,
        frames: Tensor<4>,
        goal: Option<(Tensor<4>, Tensor<4>)>,
    ) -> Result<(Tensor<2>, Option<Tensor<2>>)> {
        let encode_goal = |(current, goal)| self.try_encode_goal(current, goal);
        let n = frames.dims()[0];
        let goals = goal.as_ref().map_or(0, |(current, _)| current.dims()[0]);
        // Frames kept on this thread: half of all images, rounded up.
        let here = (n + goals).div_ceil(2).min(n);
        if !overlap(&frames.device()) || n + goals < 2 {
            return Ok((self.try_encode_frames(frames)?, goal.map(encode_goal).transpose()?));
        }
        if here == n {
            let (tokens, goal_token) = join(|| self.try_encode_frames(frames), || goal.map(encode_goal).transpose());
            return Ok((tokens?, goal_token?));
        }
        let there = frames.clone().narrow(0, here, n - here);
        let (first, (second, goal_token)) = join(
            || self.try_encode_frames(frames.narrow(0, 0, here)),
            || (self.try_encode_frames(there), goal.map(encode_goal).transpose()),
        );
        Ok((Tensor::cat(vec![first?, second?], 0), goal_token?))
    }

    /// Tokens → context: positional encoding, transformer with the goal token as padding where
    /// masked, mean over the unmasked tokens. When every sample is masked the goal token is not
    /// used at all (the result is the same: a masked key gets an exact zero weight).
    ///
    /// # Shapes
    ///
    /// - obs_tokens: `[B, F, E]`
    /// - goal_token: `[B, E]`
    /// - goal_mask: `[B]`, 1.0 = goal masked (exploration), 0.0 = goal used (> 0.5 counts as 1)
    /// - output: `[B, E]`
    pub fn try_fuse(&self, obs_tokens: Tensor<3>, goal_token: Tensor<2>, goal_mask: Tensor<1>) -> Result<Tensor<2>> {
        let [b, _, e] = self.check_tokens("VisionEncoder::fuse", &obs_tokens)?;
        if goal_token.dims() != [b, e] {
            let expected = format!("[{b}, {e}]");
            return Err(shape_error("VisionEncoder::fuse (goal_token)", expected, &goal_token.dims()));
        }
        let masked = read_mask(&goal_mask, b)?;
        self.fuse_checked(obs_tokens, goal_token, &masked)
    }

    fn check_tokens(&self, op: &'static str, obs_tokens: &Tensor<3>) -> Result<[usize; 3]> {
        let [b, f, e] = obs_tokens.dims();
        let want = [b, self.num_frames, self.encoding_size()];
        if [b, f, e] != want || b == 0 {
            return Err(shape_error(op, format!("{want:?}"), &[b, f, e]));
        }
        Ok(want)
    }

    /// `fuse` on checked shapes, with the mask already on the host.
    fn fuse_checked(&self, obs_tokens: Tensor<3>, goal_token: Tensor<2>, masked: &[bool]) -> Result<Tensor<2>> {
        let [b, f, e] = obs_tokens.dims();
        if masked.iter().all(|m| *m) {
            return self.try_fuse_masked(obs_tokens);
        }
        let device = obs_tokens.device();
        let tokens = Tensor::cat(vec![obs_tokens, goal_token.unsqueeze_dim(1)], 1);
        let tokens = self.positional_encoding.forward(tokens)?;
        if !masked.iter().any(|m| *m) {
            return Ok(self.sa_encoder.forward(tokens, None).mean_dim(1).reshape([b, e]));
        }
        let s = f + 1;
        let padding: Vec<bool> = masked.iter().flat_map(|m| (0..s).map(move |i| *m && i == f)).collect();
        let padding = Tensor::<2, Bool>::from_data(TensorData::new(padding, [b, s]), &device);
        let out = self.sa_encoder.forward(tokens, Some(padding));
        // Mean over the unmasked tokens as one weighted sum: 1/(F+1−m) per kept token, 0 for a
        // masked goal (the reference's [1.25, …, 0] weights followed by a mean over F+1).
        let weights: Vec<f32> = masked
            .iter()
            .flat_map(|m| {
                let kept = (s - usize::from(*m)) as f32;
                (0..s).map(move |i| if *m && i == f { 0.0 } else { 1.0 / kept })
            })
            .collect();
        let weights = Tensor::<3>::from_data(TensorData::new(weights, [b, s, 1]), &device);
        Ok((out * weights).sum_dim(1).reshape([b, e]))
    }

    /// [`VisionEncoder::fuse`] for a batch whose goals are all masked: only the frame tokens.
    ///
    /// # Shapes
    ///
    /// - obs_tokens: `[B, F, E]`
    /// - output: `[B, E]`
    pub fn try_fuse_masked(&self, obs_tokens: Tensor<3>) -> Result<Tensor<2>> {
        let [b, _, e] = self.check_tokens("VisionEncoder::fuse_masked", &obs_tokens)?;
        let tokens = self.positional_encoding.forward(obs_tokens)?;
        Ok(self.sa_encoder.forward(tokens, None).mean_dim(1).reshape([b, e]))
    }

    /// The context vector c. Skips the goal backbone when every sample's goal is masked.
    ///
    /// # Shapes
    ///
    /// - obs: `[B, 3·F, H, W]`, frames oldest first, ImageNet-normalised
    /// - goal: `[B, 3, H, W]`
    /// - goal_mask: `[B]`, 1.0 = goal masked, 0.0 = goal used
    /// - output: `[B, E]`
    pub fn try_forward(&self, obs: Tensor<4>, goal: Tensor<4>, goal_mask: Tensor<1>) -> Result<Tensor<2>> {
        let [b, c, h, w] = obs.dims();
        if c != 3 * self.num_frames {
            let expected = format!("[B, {}, H, W]", 3 * self.num_frames);
            return Err(shape_error("VisionEncoder::forward", expected, &obs.dims()));
        }
        if goal.dims() != [b, 3, h, w] {
            let expected = format!("[{b}, 3, {h}, {w}]");
            return Err(shape_error("VisionEncoder::forward (goal)", expected, &goal.dims()));
        }
        let masked = read_mask(&goal_mask, b)?;
        if masked.iter().all(|m| *m) {
            return self.try_forward_masked(obs);
        }
        let current = obs.clone().narrow(1, c - 3, 3);
        let f = self.num_frames;
        let (tokens, goal_token) = self.encode_frames_and_goal(frames_of(obs, f), Some((current, goal)))?;
        let e = tokens.dims()[1];
        let obs_tokens = tokens.reshape([f, b, e]).swap_dims(0, 1);
        let goal_token = goal_token.ok_or_else(|| PolicyError::Unsupported("goal token missing".to_string()))?;
        self.fuse_checked(obs_tokens, goal_token, &masked)
    }

    /// The context vector with the goal masked for every sample (exploration); no goal image is
    /// needed and the goal backbone does not run.
    ///
    /// # Shapes
    ///
    /// - obs: `[B, 3·F, H, W]`
    /// - output: `[B, E]`
    pub fn try_forward_masked(&self, obs: Tensor<4>) -> Result<Tensor<2>> {
        self.try_fuse_masked(self.try_encode_obs(obs)?)
    }
}

/// `[B, 3·F, H, W]` → `[F·B, 3, H, W]`, frame-major along the batch (all B of frame 0, then
/// frame 1, …) as the reference does.
fn frames_of(obs: Tensor<4>, f: usize) -> Tensor<4> {
    let [b, _, h, w] = obs.dims();
    obs.reshape([b, f, 3, h, w]).swap_dims(0, 1).reshape([f * b, 3, h, w])
}

static PARALLEL_BACKBONES: AtomicBool = AtomicBool::new(true);

/// Whether inference splits the backbone work of one encoder call over two threads (on by
/// default; process-wide).
///
/// On a CPU backend about half of the backbone time is element-wise ops that run on one core,
/// so two independent halves of the images nearly double throughput on an idle 2-core machine
/// (B = 1 backbones 61 → 36 ms on flex). On a machine whose cores are already busy it gains
/// nothing and costs a few percent.
///
/// The halves run through `rayon::join` on the same pool the CPU backend uses, so a call from
/// inside rayon tasks cannot starve the pool: a busy worker simply runs both halves itself.
pub fn set_parallel_backbones(enabled: bool) {
    PARALLEL_BACKBONES.store(enabled, Ordering::Relaxed);
}

/// Whether [`VisionEncoder::encode_frames_and_goal`] splits its work over two threads: when
/// enabled ([`set_parallel_backbones`]), for inference only (an autodiff graph is recorded on
/// the calling thread), with at least two cores to use.
fn overlap(device: &Device) -> bool {
    static CORES: OnceLock<usize> = OnceLock::new();
    let cores = *CORES.get_or_init(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    PARALLEL_BACKBONES.load(Ordering::Relaxed) && !device.is_autodiff() && cores > 1
}

/// Runs `a` and `b` in parallel on the rayon pool (work-stealing: never blocks a worker).
fn join<A: Send, B: Send>(a: impl FnOnce() -> A + Send, b: impl FnOnce() -> B + Send) -> (A, B) {
    rayon::join(a, b)
}

/// The mask as host booleans: it only steers control flow and builds tiny constant tensors.
fn read_mask(goal_mask: &Tensor<1>, batch: usize) -> Result<Vec<bool>> {
    if goal_mask.dims() != [batch] {
        return Err(shape_error("VisionEncoder (goal_mask)", format!("[{batch}]"), &goal_mask.dims()));
    }
    let values = goal_mask
        .try_to_vec_as::<f32>()
        .map_err(|e| PolicyError::Unsupported(format!("reading goal_mask back from the device: {e}")))?;
    Ok(values.into_iter().map(|v| v > 0.5).collect())
}
