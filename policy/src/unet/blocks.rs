//! The building blocks of [`ConditionalUnet1D`](super::ConditionalUnet1D), one type per
//! diffusion_policy class, with the same child order so weight import is a renaming.

use burn::module::Module;
use burn::nn::{GroupNorm, GroupNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Tensor, TensorData};

use super::conv::{TapConv1d, TapConvTranspose1d, group_norm, matmul_rows};
use crate::config::UnetConfig;
use crate::kernels::{Activation, fused_group_norm_channels_last, mish};

/// diffusion_policy's `SinusoidalPosEmb(dim)`: the noise-level ("timestep") embedding.
///
/// `half = dim / 2`, `f_j = exp(−j·ln(10000)/(half − 1))` for `j < half`, and
/// `emb = [sin(k·f_0 … k·f_{half−1}), cos(k·f_0 … k·f_{half−1})]`.
///
/// # Precision
///
/// The reference (PyTorch, f32) rounds `k·f_j` to f32 *before* taking sin/cos. For the bridge's
/// `k = c_noise` up to ±1554 that rounding moves the angle by up to 1e-4 rad (half an ulp of
/// 1554), ten times the 1e-5 tolerance of the parity vectors (ddbm-vectors.md §7), so a "more
/// exact" f64 product misses them (by 3.5e-4 at σ = 0.002). This type follows torch's rounding
/// instead: `f_j` is formed in f32 as torch forms it, `exp(f32(j) · f32(−ln(10000)/(half−1)))`,
/// the product is one f32 multiply on the device, and sin/cos are then evaluated on that f32
/// angle. burn-flex calls libm's `sinf`/`cosf`, which reduce large arguments exactly; a backend
/// with a fast-math `sin` (GPU) may not, and would need the angle reduced first.
#[derive(Module, Debug)]
pub struct SinusoidalPosEmb {
    /// Output width (even).
    pub dim: usize,
}

impl SinusoidalPosEmb {
    /// An embedding of width `dim` (must be even and at least 4, which `UnetConfig::validate`
    /// checks; `half − 1` is a divisor).
    pub fn new(dim: usize) -> Self {
        Self { dim }
    }

    /// The `half = dim/2` frequencies `f_j`, formed in f32 the way PyTorch forms them.
    pub fn frequencies(&self) -> Vec<f32> {
        let half = self.dim / 2;
        let step = -((10000.0f64).ln() / (half.max(2) - 1) as f64) as f32;
        (0..half).map(|j| (j as f32 * step).exp()).collect()
    }

    /// Embeds one scalar per batch row.
    ///
    /// # Shapes
    ///
    /// - `k`: `[B]` (the bridge passes `c_noise = 250·ln σ`)
    /// - output: `[B, dim]`
    pub fn forward(&self, k: Tensor<1>) -> Tensor<2> {
        let half = self.dim / 2;
        let freqs = Tensor::<1>::from_data(TensorData::new(self.frequencies(), [half]), &k.device());
        let angle = k.unsqueeze_dim::<2>(1).mul(freqs.unsqueeze_dim::<2>(0));
        Tensor::cat(vec![angle.clone().sin(), angle.cos()], 1)
    }
}

/// `diffusion_step_encoder`: SinusoidalPosEmb(d) → Linear(d → 4d) → Mish → Linear(4d → d).
#[derive(Module, Debug)]
pub struct DiffusionStepEncoder {
    /// The sinusoidal embedding (no parameters; official index 0).
    pub pos_emb: SinusoidalPosEmb,
    /// Linear(d → 4d) (official index 1).
    pub linear1: Linear,
    /// Linear(4d → d) (official index 3; index 2 is the Mish).
    pub linear2: Linear,
}

impl DiffusionStepEncoder {
    pub(crate) fn new(dim: usize, device: &Device) -> Self {
        Self {
            pos_emb: SinusoidalPosEmb::new(dim),
            linear1: LinearConfig::new(dim, 4 * dim).init(device),
            linear2: LinearConfig::new(4 * dim, dim).init(device),
        }
    }

    /// Embeds the noise level and runs the time MLP.
    ///
    /// # Shapes
    ///
    /// - `k`: `[B]` → `[B, d]`
    pub fn forward(&self, k: Tensor<1>) -> Tensor<2> {
        let h = linear(&self.linear1, self.pos_emb.forward(k));
        linear(&self.linear2, mish(h))
    }
}

/// `Linear` through [`matmul_rows`] (the sampler's single-row fast path).
pub(crate) fn linear(layer: &Linear, x: Tensor<2>) -> Tensor<2> {
    let y = matmul_rows(x, layer.weight.val());
    match &layer.bias {
        Some(b) => y.add(b.val().unsqueeze_dim::<2>(0)),
        None => y,
    }
}

/// `Conv1dBlock(i → o, k)`: Conv1d(k, padding k/2) → GroupNorm(n_groups, o) → Mish.
#[derive(Module, Debug)]
pub struct Conv1dBlock {
    /// Official `block.0` (weight taps-first, see [`TapConv1d`]).
    pub conv: TapConv1d,
    /// Official `block.1` (`weight` ↔ `gamma`, `bias` ↔ `beta`); applied channels-last.
    pub norm: GroupNorm,
}

impl Conv1dBlock {
    pub(crate) fn new(i: usize, o: usize, k: usize, groups: usize, device: &Device) -> Self {
        Self { conv: TapConv1d::new(i, o, k, 1, device), norm: GroupNormConfig::new(groups, o).init(device) }
    }

    /// Conv → GroupNorm → Mish.
    ///
    /// # Shapes
    ///
    /// - `x`: `[B, T, i]` → `[B, T, o]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let x = self.conv.forward(x);
        match fused_group_norm_channels_last(&self.norm, &x, Activation::Mish) {
            Some(y) => y,
            None => mish(group_norm(&self.norm, x)),
        }
    }
}

/// `ConditionalResidualBlock1D(i → o)`: two [`Conv1dBlock`]s with FiLM from the condition between
/// them, plus a residual path (1×1 conv when `i ≠ o`).
#[derive(Module, Debug)]
pub struct ResBlock {
    /// The two conv blocks (official `blocks.0`, `blocks.1`).
    pub blocks: Vec<Conv1dBlock>,
    /// Linear(cond_dim → o, or 2o with `cond_predict_scale`), applied to `Mish(cond)` (official
    /// `cond_encoder.1`; index 0 is the Mish). Rows `0..dsed` see the time embedding, the rest
    /// the global condition — [`UnetCond`](super::UnetCond) relies on that split.
    pub cond_encoder: Linear,
    /// 1×1 conv on the skip path when the width changes (official `residual_conv`).
    pub residual_conv: Option<TapConv1d>,
    /// FiLM with scale and bias (`true`) or bias only.
    pub cond_predict_scale: bool,
}

impl ResBlock {
    pub(crate) fn new(i: usize, o: usize, cond_dim: usize, cfg: &UnetConfig, device: &Device) -> Self {
        let (k, g) = (cfg.kernel_size, cfg.n_groups);
        let film = if cfg.cond_predict_scale { 2 * o } else { o };
        Self {
            blocks: vec![Conv1dBlock::new(i, o, k, g, device), Conv1dBlock::new(o, o, k, g, device)],
            cond_encoder: LinearConfig::new(cond_dim, film).init(device),
            residual_conv: (i != o).then(|| TapConv1d::new(i, o, 1, 1, device)),
            cond_predict_scale: cfg.cond_predict_scale,
        }
    }

    /// Width of this block's FiLM vector (`o`, or `2o` with scale).
    pub fn film_width(&self) -> usize {
        self.cond_encoder.weight.dims()[1]
    }

    /// Runs the block given its already-computed FiLM vector
    /// (`cond_encoder(Mish(cond))` with a unit time axis).
    ///
    /// # Shapes
    ///
    /// - `x`: `[B, T, i]`; `film`: `[B or 1, 1, film_width]` → `[B, T, o]`
    pub fn forward(&self, x: Tensor<3>, film: Tensor<3>) -> Tensor<3> {
        let h = self.blocks[0].forward(x.clone());
        let h = if self.cond_predict_scale {
            // diffusion_policy reshapes to (B, 2, o, 1): the first o are the scale.
            let o = self.film_width() / 2;
            h.mul(film.clone().narrow(2, 0, o)).add(film.narrow(2, o, o))
        } else {
            h.add(film)
        };
        let h = self.blocks[1].forward(h);
        let skip = match &self.residual_conv {
            Some(conv) => conv.forward(x),
            None => x,
        };
        h.add(skip)
    }
}

/// `Downsample1d(dim)`: Conv1d(dim, dim, 3, stride 2, padding 1), T → ⌈T/2⌉.
#[derive(Module, Debug)]
pub struct Downsample1d {
    /// Official `conv` (weight taps-first).
    pub conv: TapConv1d,
}

impl Downsample1d {
    pub(crate) fn new(dim: usize, device: &Device) -> Self {
        Self { conv: TapConv1d::new(dim, dim, 3, 2, device) }
    }

    /// Halves the horizon.
    ///
    /// # Shapes
    ///
    /// - `x`: `[B, T, dim]` → `[B, ⌈T/2⌉, dim]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.conv.forward(x)
    }
}

/// `Upsample1d(dim)`: ConvTranspose1d(dim, dim, 4, stride 2, padding 1), T → 2T.
#[derive(Module, Debug)]
pub struct Upsample1d {
    /// Official `conv` (weight taps-first).
    pub conv: TapConvTranspose1d,
}

impl Upsample1d {
    pub(crate) fn new(dim: usize, device: &Device) -> Self {
        Self { conv: TapConvTranspose1d::new(dim, dim, device) }
    }

    /// Doubles the horizon.
    ///
    /// # Shapes
    ///
    /// - `x`: `[B, T, dim]` → `[B, 2T, dim]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.conv.forward(x)
    }
}

/// `final_conv`: Conv1dBlock(start, start, k) → Conv1d(start → input_dim, 1).
#[derive(Module, Debug)]
pub struct FinalConv {
    /// Official `final_conv.0`.
    pub block: Conv1dBlock,
    /// Official `final_conv.1` (weight taps-first).
    pub proj: TapConv1d,
}

impl FinalConv {
    pub(crate) fn new(start: usize, out: usize, k: usize, groups: usize, device: &Device) -> Self {
        Self {
            block: Conv1dBlock::new(start, start, k, groups, device),
            proj: TapConv1d::new(start, out, 1, 1, device),
        }
    }

    /// Last conv block, then the 1×1 projection to the action channels.
    ///
    /// # Shapes
    ///
    /// - `x`: `[B, T, start]` → `[B, T, out]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.proj.forward(self.block.forward(x))
    }
}
