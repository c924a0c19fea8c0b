//! The vision encoder (`NaviBridge_Encoder`, spec §2.1): context frames and a goal image become
//! one context vector c.
//!
//! Each context frame goes through the observation backbone and a Linear projection (one token
//! per frame); [current frame ‖ goal] goes through the goal backbone and its own projection (the
//! goal token). The `F + 1` tokens get a sinusoidal positional encoding, pass a pre-LN
//! transformer in which a masked goal token cannot be attended to, and are averaged over the
//! tokens that are not masked.
//!
//! The pieces are public ([`VisionEncoder::encode_frames`], [`VisionEncoder::encode_goal`],
//! [`VisionEncoder::fuse`]) so that deployment can cache per-frame tokens and only encode the
//! newest frame.
//!
//! The module tree mirrors the PyTorch state dict (`torch_state::keys` maps every official key
//! onto it, and its test checks the whole model), so importing the official weights is a renaming: drop the leading
//! underscores, skip the enum variant segment, `gamma/beta` ↔ `weight/bias` for the norms,
//! `in_proj.{weight,bias}` ↔ `in_proj_{weight,bias}`, and transpose every Linear weight.

mod backbone;
mod efficientnet;
mod forward;
pub(crate) mod ops;
#[cfg(test)]
mod perf;
mod pos_encoding;
mod small_cnn;
#[cfg(test)]
mod tests;
mod transformer;

pub use backbone::Backbone;
pub use efficientnet::{DropConnect, EFFICIENTNET_B0_FEATURES, EfficientNet, MbConv};
pub use forward::set_parallel_backbones;
pub use pos_encoding::{PositionalEncoding, sinusoid_table};
pub use small_cnn::{SmallCnn, SmallCnnStage};
pub use transformer::{SelfAttention, TransformerEncoder, TransformerLayer};

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use crate::config::EncoderConfig;
use crate::error::{PolicyError, Result};

/// The whole vision encoder; field names follow `vision_encoder.*` of the official checkpoint.
#[derive(Module, Debug)]
pub struct VisionEncoder {
    /// Backbone for single frames (3 channels).
    pub obs_encoder: Backbone,
    /// Backbone for [current frame ‖ goal] (6 channels).
    pub goal_encoder: Backbone,
    /// Projection of frame features to tokens.
    pub compress_obs_enc: Linear,
    /// Projection of goal features to the goal token.
    pub compress_goal_enc: Linear,
    /// Fixed sinusoidal encoding for the `num_frames + 1` token positions.
    pub positional_encoding: PositionalEncoding,
    /// The token-fusion transformer.
    pub sa_encoder: TransformerEncoder,
    /// Number of frames per observation (context + current), `F`.
    pub num_frames: usize,
}

impl EncoderConfig {
    /// Builds the encoder for observations of `num_frames` frames (`context_size + 1`).
    ///
    /// The config is assumed valid; Burn's layer constructors panic on impossible widths. Use
    /// [`EncoderConfig::try_init`] for configs that come from users.
    pub fn init(&self, num_frames: usize, device: &Device) -> VisionEncoder {
        let e = self.encoding_size;
        let obs_encoder = Backbone::new(&self.backbone, 3, device);
        let goal_encoder = Backbone::new(&self.backbone, 6, device);
        let compress = |d: usize| LinearConfig::new(d, e).init(device);
        VisionEncoder {
            compress_obs_enc: compress(obs_encoder.feature_dim()),
            compress_goal_enc: compress(goal_encoder.feature_dim()),
            obs_encoder,
            goal_encoder,
            positional_encoding: PositionalEncoding::new(num_frames + 1, e, device),
            sa_encoder: TransformerEncoder::new(
                self.num_layers,
                e,
                self.num_heads,
                e * self.ff_dim_factor,
                self.dropout,
                device,
            ),
            num_frames,
        }
    }

    /// [`EncoderConfig::init`] after validating the config and `num_frames`.
    pub fn try_init(&self, num_frames: usize, device: &Device) -> Result<VisionEncoder> {
        self.validate()?;
        if num_frames == 0 || num_frames > 64 {
            return Err(PolicyError::config("num_frames", "must be within 1..=64"));
        }
        Ok(self.init(num_frames, device))
    }
}

/// The plain entry points panic on a shape error, like Burn's own layers; the message is the
/// [`PolicyError`] the matching `try_*` method returns.
fn or_panic<T>(result: Result<T>) -> T {
    match result {
        Ok(value) => value,
        Err(e) => panic!("{e}"),
    }
}

/// The plain API: each method has a checked twin `try_*` (same arguments, returns `Result`,
/// in `forward.rs`) for inputs that come from outside the program.
impl VisionEncoder {
    /// Token width `E`.
    pub fn encoding_size(&self) -> usize {
        self.positional_encoding.pos_enc.dims()[2]
    }

    /// The context vector c: frame tokens, goal token, transformer, masked mean. Skips the goal
    /// backbone when every sample's goal is masked (same output, spec §10 #9).
    ///
    /// # Shapes
    ///
    /// - obs: `[B, 3·F, H, W]`, frames oldest first, ImageNet-normalised
    /// - goal: `[B, 3, H, W]`, ImageNet-normalised
    /// - goal_mask: `[B]`, 1.0 = goal masked (exploration), 0.0 = goal used (> 0.5 counts as 1)
    /// - output: `[B, E]`
    ///
    /// # Panics
    ///
    /// On a shape mismatch; see [`VisionEncoder::try_forward`].
    pub fn forward(&self, obs: Tensor<4>, goal: Tensor<4>, goal_mask: Tensor<1>) -> Tensor<2> {
        or_panic(self.try_forward(obs, goal, goal_mask))
    }

    /// The context vector with every goal masked; needs no goal image.
    ///
    /// # Shapes
    ///
    /// - obs: `[B, 3·F, H, W]`
    /// - output: `[B, E]`
    ///
    /// # Panics
    ///
    /// On a shape mismatch; see [`VisionEncoder::try_forward_masked`].
    pub fn forward_masked(&self, obs: Tensor<4>) -> Tensor<2> {
        or_panic(self.try_forward_masked(obs))
    }

    /// Frames → tokens (observation backbone + projection), one batched call for all frames.
    /// Deployment encodes only the newest frame with it and reuses the older tokens.
    ///
    /// # Shapes
    ///
    /// - frames: `[N, 3, H, W]`
    /// - output: `[N, E]`
    ///
    /// # Panics
    ///
    /// On a shape mismatch; see [`VisionEncoder::try_encode_frames`].
    pub fn encode_frames(&self, frames: Tensor<4>) -> Tensor<2> {
        or_panic(self.try_encode_frames(frames))
    }

    /// Observation stack → one token per frame, oldest first.
    ///
    /// # Shapes
    ///
    /// - obs: `[B, 3·F, H, W]`
    /// - output: `[B, F, E]`
    ///
    /// # Panics
    ///
    /// On a shape mismatch; see [`VisionEncoder::try_encode_obs`].
    pub fn encode_obs(&self, obs: Tensor<4>) -> Tensor<3> {
        or_panic(self.try_encode_obs(obs))
    }

    /// The goal token from [current frame ‖ goal] (goal backbone + projection).
    ///
    /// # Shapes
    ///
    /// - current, goal: `[B, 3, H, W]`
    /// - output: `[B, E]`
    ///
    /// # Panics
    ///
    /// On a shape mismatch; see [`VisionEncoder::try_encode_goal`].
    pub fn encode_goal(&self, current: Tensor<4>, goal: Tensor<4>) -> Tensor<2> {
        or_panic(self.try_encode_goal(current, goal))
    }

    /// Tokens → context: positional encoding, transformer with a masked goal token as key
    /// padding, mean over the unmasked tokens.
    ///
    /// # Shapes
    ///
    /// - obs_tokens: `[B, F, E]`, oldest first
    /// - goal_token: `[B, E]`
    /// - goal_mask: `[B]`, 1.0 = goal masked, 0.0 = goal used
    /// - output: `[B, E]`
    ///
    /// # Panics
    ///
    /// On a shape mismatch; see [`VisionEncoder::try_fuse`].
    pub fn fuse(&self, obs_tokens: Tensor<3>, goal_token: Tensor<2>, goal_mask: Tensor<1>) -> Tensor<2> {
        or_panic(self.try_fuse(obs_tokens, goal_token, goal_mask))
    }

    /// [`VisionEncoder::fuse`] with every goal masked: only the frame tokens take part.
    ///
    /// # Shapes
    ///
    /// - obs_tokens: `[B, F, E]`
    /// - output: `[B, E]`
    ///
    /// # Panics
    ///
    /// On a shape mismatch; see [`VisionEncoder::try_fuse_masked`].
    pub fn fuse_masked(&self, obs_tokens: Tensor<3>) -> Tensor<2> {
        or_panic(self.try_fuse_masked(obs_tokens))
    }
}
