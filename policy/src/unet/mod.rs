//! `ConditionalUnet1D` (diffusion_policy), the denoiser F_θ of the bridge and of the DDPM
//! baseline (spec §2.4).
//!
//! The network sees a noisy action sequence `[B, T, input_dim]`, a scalar noise level per row
//! (the bridge passes `c_noise = 250·ln σ`, spec §3.1) and the context vector `c`. The noise
//! level goes through [`SinusoidalPosEmb`] and a small MLP; `[time_emb ‖ c]` conditions every
//! residual block by FiLM (bias only, or scale and bias with `cond_predict_scale`).
//!
//! # Fast path
//!
//! The sampler calls the UNet 29 times per action with the same `c`. Because Mish is
//! elementwise, `Linear(Mish([t ‖ c])) = W_t·Mish(t) + W_c·Mish(c) + b`, so each block's FiLM
//! vector splits into a condition half and a noise-level half:
//!
//! - [`ConditionalUnet1D::precompute_cond`] → [`UnetCond`]: `W_c·Mish(c) + b` of all 12 blocks,
//!   once per context;
//! - [`ConditionalUnet1D::time_film`] → [`TimeFilm`]: `W_t·Mish(time_mlp(k))`, which depends only
//!   on the weights and the noise level, so a [`TimeFilmCache`] can keep it across contexts (the
//!   sampler's σ grid repeats every call; the time path is ≈ 20 % of a B = 1 call);
//! - [`ConditionalUnet1D::forward_with_parts`] runs the network from both halves;
//!   [`ConditionalUnet1D::forward_with_cond`] computes the time half on the fly, and
//!   [`ConditionalUnet1D::forward`] (training) composes everything; gradients flow through both.
//!
//! # Official state-dict keys ↔ this module tree
//!
//! Official keys start with `noise_pred_net.`; `{i}` is a stage, `{j}` ∈ {0, 1} a residual block,
//! `{n}` ∈ {0, 1} a conv block. Every weight here has its *output* axis last:
//!
//! - `Linear.weight` (Wᵀ): `[in, out]` = torch `weight.t()` (Burn's convention);
//! - `Conv1d` weights (`conv`, `residual_conv`, `downsample.conv`, `proj`): `[k, in, out]` =
//!   torch `weight.permute(2, 1, 0)`;
//! - the `ConvTranspose1d` weight (`upsample.conv`): `[k, in, out]` = torch `weight.permute(2, 0, 1)`;
//! - biases and GroupNorm parameters as in torch (GroupNorm `weight`/`bias` are `gamma`/`beta`).
//!
//! The convolutions are taps-first so that each is one row-major GEMM on channels-last
//! activations (see [`TapConv1d`]); the network never transposes an activation.
//!
//! | official (PyTorch)                                   | ours (Burn)                                        |
//! |------------------------------------------------------|----------------------------------------------------|
//! | `diffusion_step_encoder.1.{weight,bias}`             | `diffusion_step_encoder.linear1.{weight,bias}` (Wᵀ) |
//! | `diffusion_step_encoder.3.{weight,bias}`             | `diffusion_step_encoder.linear2.{weight,bias}` (Wᵀ) |
//! | `down_modules.{i}.{j}.blocks.{n}.block.0.{weight,bias}` | `down_modules.{i}.res.{j}.blocks.{n}.conv.{weight,bias}` (permuted) |
//! | `down_modules.{i}.{j}.blocks.{n}.block.1.weight`     | `down_modules.{i}.res.{j}.blocks.{n}.norm.gamma`   |
//! | `down_modules.{i}.{j}.blocks.{n}.block.1.bias`       | `down_modules.{i}.res.{j}.blocks.{n}.norm.beta`    |
//! | `down_modules.{i}.{j}.cond_encoder.1.{weight,bias}`  | `down_modules.{i}.res.{j}.cond_encoder.{weight,bias}` (Wᵀ) |
//! | `down_modules.{i}.{j}.residual_conv.{weight,bias}`   | `down_modules.{i}.res.{j}.residual_conv.{weight,bias}` (permuted) |
//! | `down_modules.{i}.2.conv.{weight,bias}`              | `down_modules.{i}.downsample.conv.{weight,bias}` (permuted) |
//! | `mid_modules.{j}.…` (same ResBlock keys)             | `mid_modules.{j}.…`                                |
//! | `up_modules.{i}.{j}.…` (same ResBlock keys)          | `up_modules.{i}.res.{j}.…`                         |
//! | `up_modules.{i}.2.conv.{weight,bias}` (ConvTranspose1d) | `up_modules.{i}.upsample.conv.{weight,bias}` (permuted) |
//! | `final_conv.0.block.0.{weight,bias}`                 | `final_conv.block.conv.{weight,bias}` (permuted)   |
//! | `final_conv.0.block.1.{weight,bias}`                 | `final_conv.block.norm.{gamma,beta}`               |
//! | `final_conv.1.{weight,bias}`                         | `final_conv.proj.{weight,bias}` (permuted)         |
//!
//! The heads' mapping is in [`crate::heads`].

mod blocks;
pub(crate) mod conv;
mod film;
#[cfg(test)]
mod parity_tests;
#[cfg(test)]
mod tests;

pub use blocks::{Conv1dBlock, DiffusionStepEncoder, Downsample1d, FinalConv, ResBlock, SinusoidalPosEmb, Upsample1d};
pub use conv::{TapConv1d, TapConvTranspose1d};
pub use film::{TimeFilm, TimeFilmCache, UnetCond};

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::config::UnetConfig;
use crate::error::{PolicyError, Result};

/// One level of the down path: two residual blocks, then a stride-2 conv on all but the last level.
#[derive(Module, Debug)]
pub struct DownStage {
    /// Official indices 0 and 1.
    pub res: Vec<ResBlock>,
    /// Official index 2 (`Identity` on the last level).
    pub downsample: Option<Downsample1d>,
}

/// One level of the up path: two residual blocks on `[x ‖ skip]`, then a transposed conv.
#[derive(Module, Debug)]
pub struct UpStage {
    /// Official indices 0 and 1.
    pub res: Vec<ResBlock>,
    /// Official index 2.
    pub upsample: Option<Upsample1d>,
}

/// The denoiser network. Build it with [`UnetConfig::init`].
#[derive(Module, Debug)]
pub struct ConditionalUnet1D {
    /// Noise-level embedding and time MLP.
    pub diffusion_step_encoder: DiffusionStepEncoder,
    /// `len(down_dims)` levels.
    pub down_modules: Vec<DownStage>,
    /// Two residual blocks at the coarsest level.
    pub mid_modules: Vec<ResBlock>,
    /// `len(down_dims) − 1` levels.
    pub up_modules: Vec<UpStage>,
    /// Output head.
    pub final_conv: FinalConv,
    /// Action channels (2 for planar waypoints).
    pub input_dim: usize,
    /// Width of the global condition `c`.
    pub global_cond_dim: usize,
}

impl UnetConfig {
    /// Builds the network for actions with `input_dim` channels and a condition of width
    /// `global_cond_dim`, with PyTorch's default initialisation bounds (`U(±1/√fan_in)`).
    ///
    /// # Panics
    ///
    /// On a configuration that [`UnetConfig::validate`] refuses (e.g. a width not divisible by
    /// `n_groups`); validate first.
    pub fn init(&self, input_dim: usize, global_cond_dim: usize, device: &Device) -> ConditionalUnet1D {
        let dsed = self.diffusion_step_embed_dim;
        let cond_dim = dsed + global_cond_dim;
        let dims: Vec<usize> = std::iter::once(input_dim).chain(self.down_dims.iter().copied()).collect();
        let in_out: Vec<(usize, usize)> = dims.windows(2).map(|w| (w[0], w[1])).collect();
        let levels = in_out.len();
        let res = |i, o| ResBlock::new(i, o, cond_dim, self, device);

        let down_modules = in_out
            .iter()
            .enumerate()
            .map(|(ind, &(i, o))| DownStage {
                res: vec![res(i, o), res(o, o)],
                downsample: (ind < levels - 1).then(|| Downsample1d::new(o, device)),
            })
            .collect();
        let mid = dims[levels];
        let mid_modules = vec![res(mid, mid), res(mid, mid)];
        // diffusion_policy's `is_last = ind >= num_resolutions - 1` over `reversed(in_out[1:])`
        // never fires (ind ≤ levels − 2), so every up stage upsamples and h0 is never consumed.
        let up_modules = in_out[1..]
            .iter()
            .rev()
            .enumerate()
            .map(|(ind, &(i, o))| UpStage {
                res: vec![res(2 * o, i), res(i, i)],
                upsample: (ind < levels - 1).then(|| Upsample1d::new(i, device)),
            })
            .collect();
        ConditionalUnet1D {
            diffusion_step_encoder: DiffusionStepEncoder::new(dsed, device),
            down_modules,
            mid_modules,
            up_modules,
            final_conv: FinalConv::new(dims[1], input_dim, self.kernel_size, self.n_groups, device),
            input_dim,
            global_cond_dim,
        }
    }
}

impl ConditionalUnet1D {
    /// Every residual block in the order the forward pass consumes FiLM vectors.
    pub(crate) fn res_blocks(&self) -> impl Iterator<Item = &ResBlock> {
        let down = self.down_modules.iter().flat_map(|s| s.res.iter());
        let up = self.up_modules.iter().flat_map(|s| s.res.iter());
        down.chain(self.mid_modules.iter()).chain(up)
    }

    /// Width of the noise-level embedding (`diffusion_step_embed_dim`).
    pub fn time_embed_dim(&self) -> usize {
        self.diffusion_step_encoder.pos_emb.dim
    }

    /// How many times the down path halves the horizon; `T` must be divisible by `2^this`.
    pub fn num_downsamples(&self) -> usize {
        self.down_modules.iter().filter(|s| s.downsample.is_some()).count()
    }

    /// Checks the shapes [`forward`](Self::forward) needs, naming the bad input. The forward
    /// passes themselves panic (inside Burn) on a mismatch.
    pub fn check_input(&self, sample: &Tensor<3>, timestep: &Tensor<1>, global_cond: &Tensor<2>) -> Result<()> {
        let [b, t, c] = sample.dims();
        let factor = 1usize << self.num_downsamples();
        if c != self.input_dim || t == 0 || t % factor != 0 {
            return Err(PolicyError::Shape {
                op: "ConditionalUnet1D sample",
                expected: format!("[B, T, {}] with T a positive multiple of {factor}", self.input_dim),
                got: vec![b, t, c],
            });
        }
        let [n] = timestep.dims();
        if n != b && n != 1 {
            return Err(PolicyError::Shape {
                op: "ConditionalUnet1D timestep",
                expected: format!("[{b}] or [1]"),
                got: vec![n],
            });
        }
        let [bc, g] = global_cond.dims();
        if (bc != b && bc != 1) || g != self.global_cond_dim {
            return Err(PolicyError::Shape {
                op: "ConditionalUnet1D global_cond",
                expected: format!("[{b} or 1, {}]", self.global_cond_dim),
                got: vec![bc, g],
            });
        }
        Ok(())
    }

    /// The denoiser output for one batch (training and one-off calls).
    ///
    /// # Shapes
    ///
    /// - `sample`: `[B, T, input_dim]`, `T` divisible by `2^num_downsamples()` (8 for the reference)
    /// - `timestep`: `[B]` or `[1]`, float (the bridge's `c_noise`)
    /// - `global_cond`: `[B, global_cond_dim]` or `[1, global_cond_dim]`
    /// - output: `[B, T, input_dim]`
    pub fn forward(&self, sample: Tensor<3>, timestep: Tensor<1>, global_cond: Tensor<2>) -> Tensor<3> {
        let cond = self.precompute_cond(global_cond);
        self.forward_with_cond(sample, timestep, &cond)
    }

    /// The denoiser output given a precomputed condition (the sampler's hot path).
    ///
    /// # Shapes
    ///
    /// - `sample`: `[B, T, input_dim]`; `timestep`: `[B]` or `[1]`; `cond.batch_size()` ∈ {B, 1}
    /// - output: `[B, T, input_dim]`
    pub fn forward_with_cond(&self, sample: Tensor<3>, timestep: Tensor<1>, cond: &UnetCond) -> Tensor<3> {
        self.forward_with_parts(sample, &self.time_film(timestep), cond)
    }

    /// The denoiser output from both precomputed FiLM halves: the noise-level half (e.g. from a
    /// [`TimeFilmCache`]) and the condition half.
    ///
    /// # Shapes
    ///
    /// - `sample`: `[B, T, input_dim]`; `time.batch_size()`, `cond.batch_size()` ∈ {B, 1}
    /// - output: `[B, T, input_dim]`
    pub fn forward_with_parts(&self, sample: Tensor<3>, time: &TimeFilm, cond: &UnetCond) -> Tensor<3> {
        // Each block takes a narrow view [B, 1, width] of the summed FiLM vectors.
        let film = time.film.clone().add(cond.film.clone()).unsqueeze_dim::<3>(1);
        let mut offset = 0;
        let mut next_film = |block: &ResBlock| {
            let width = block.film_width();
            let f = film.clone().narrow(2, offset, width);
            offset += width;
            f
        };

        // Channels-last throughout: the sample already is [B, T, C].
        let mut x = sample;
        // Only the last `up_modules.len()` skips are ever popped; do not keep h0 alive.
        let first_kept = self.down_modules.len() - self.up_modules.len();
        let mut skips = Vec::with_capacity(self.up_modules.len());
        for (ind, stage) in self.down_modules.iter().enumerate() {
            for block in &stage.res {
                x = block.forward(x, next_film(block));
            }
            if ind >= first_kept {
                skips.push(x.clone());
            }
            if let Some(down) = &stage.downsample {
                x = down.forward(x);
            }
        }
        for block in &self.mid_modules {
            x = block.forward(x, next_film(block));
        }
        for stage in &self.up_modules {
            if let Some(skip) = skips.pop() {
                x = Tensor::cat(vec![x, skip], 2);
            }
            for block in &stage.res {
                x = block.forward(x, next_film(block));
            }
            if let Some(up) = &stage.upsample {
                x = up.forward(x);
            }
        }
        self.final_conv.forward(x)
    }
}
