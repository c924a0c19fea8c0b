//! The two halves of the residual blocks' FiLM vectors, computed apart so that a sampler pays
//! for neither the condition nor (with a cache) the noise level on every step.
//!
//! Block `b`'s `cond_encoder` is `Linear(dsed + G → w_b)` on `Mish([time_emb ‖ c])`. Its weight
//! rows `0..dsed` see the time embedding and rows `dsed..` the condition, and since Mish is
//! elementwise, `cond_encoder(Mish([t ‖ c])) = Mish(t)·W_t + (Mish(c)·W_c + bias)`. Both halves
//! are stored for all blocks side by side, in the order [`ConditionalUnet1D`] consumes them.

use std::collections::HashMap;

use burn::tensor::{Device, Tensor, TensorData};

use super::ConditionalUnet1D;
use super::conv::matmul_cat;
use crate::kernels::mish;

/// The condition half `Mish(c)·W_c + bias` of every block's FiLM vector, from
/// [`ConditionalUnet1D::precompute_cond`]. Reuse it for every sampler step of one context.
#[derive(Debug, Clone)]
pub struct UnetCond {
    /// `[B_c, Σ film_width]`.
    pub(crate) film: Tensor<2>,
}

impl UnetCond {
    /// Batch size of the condition (1 broadcasts over any sample batch).
    pub fn batch_size(&self) -> usize {
        self.film.dims()[0]
    }
}

/// The noise-level half `Mish(time_mlp(k))·W_t` of every block's FiLM vector, from
/// [`ConditionalUnet1D::time_film`]. It depends on the weights and `k` only.
#[derive(Debug, Clone)]
pub struct TimeFilm {
    /// `[B_t, Σ film_width]`.
    pub(crate) film: Tensor<2>,
}

impl TimeFilm {
    /// Batch size (1 broadcasts over any sample batch).
    pub fn batch_size(&self) -> usize {
        self.film.dims()[0]
    }
}

impl ConditionalUnet1D {
    /// The condition half of all FiLM vectors, computed once per context.
    ///
    /// # Shapes
    ///
    /// - `global_cond`: `[B_c, global_cond_dim]` (`B_c` = the sample batch, or 1 to broadcast)
    pub fn precompute_cond(&self, global_cond: Tensor<2>) -> UnetCond {
        let (dsed, g) = (self.time_embed_dim(), self.global_cond_dim);
        let device = global_cond.device();
        let mut weights = Vec::new();
        let mut biases = Vec::new();
        for block in self.res_blocks() {
            // Rows dsed.. of a row-major [in, out] weight are one contiguous block: no copy.
            weights.push(block.cond_encoder.weight.val().narrow(0, dsed, g));
            biases.push(match &block.cond_encoder.bias {
                Some(b) => b.val(),
                None => Tensor::zeros([block.film_width()], &device),
            });
        }
        let bias = Tensor::cat(biases, 0).unsqueeze_dim::<2>(0);
        UnetCond { film: matmul_cat(mish(global_cond), weights).add(bias) }
    }

    /// The noise-level half of all FiLM vectors.
    ///
    /// # Shapes
    ///
    /// - `timestep`: `[B_t]` float (the bridge's `c_noise`; `[1]` when all rows share it)
    pub fn time_film(&self, timestep: Tensor<1>) -> TimeFilm {
        let dsed = self.time_embed_dim();
        let t = mish(self.diffusion_step_encoder.forward(timestep));
        let weights = self.res_blocks().map(|b| b.cond_encoder.weight.val().narrow(0, 0, dsed)).collect();
        TimeFilm { film: matmul_cat(t, weights) }
    }
}

/// Noise-level FiLM halves by noise level, for a sampler that revisits the same σ grid on every
/// call. Fill it with one network and never use it with another (or after a weight update):
/// the entries are functions of the weights. [`clear`](Self::clear) empties it.
#[derive(Debug, Default)]
pub struct TimeFilmCache {
    entries: HashMap<u32, TimeFilm>,
}

impl TimeFilmCache {
    /// An empty cache.
    pub fn new() -> Self {
        Self::default()
    }

    /// The [`TimeFilm`] of a noise level shared by every row (batch size 1), computed on first use.
    /// The key is the exact f32 value the network would see.
    pub fn get(&mut self, unet: &ConditionalUnet1D, c_noise: f32, device: &Device) -> TimeFilm {
        self.entries
            .entry(c_noise.to_bits())
            .or_insert_with(|| unet.time_film(Tensor::from_data(TensorData::new(vec![c_noise], [1]), device)))
            .clone()
    }

    /// Number of cached noise levels.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether the cache is empty.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Drops every entry (call after the weights change).
    pub fn clear(&mut self) {
        self.entries.clear();
    }
}
