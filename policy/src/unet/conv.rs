//! Channels-last 1-D convolutions and GroupNorm, each convolution one GEMM.
//!
//! At B = 1 the UNet's tensors are tiny (T ≤ 8) and its convolutions are weight-bound. Burn's
//! `Conv1d` on `[B, C, T]` runs the reference UNet's convolutions in ≈ 2 ms per call on flex;
//! the same products as `[B·T, k·C_in] @ [k·C_in, C_out]` with both operands row-major take
//! ≈ 0.5 ms (measured on the 2-core box, every shape of the reference UNet). So activations stay
//! `[B, T, C]` throughout and weights are stored **taps-first**, `[k, C_in, C_out]`: torch's
//! `Conv1d.weight [C_out, C_in, k]` is `permute(2, 1, 0)` and its `ConvTranspose1d.weight
//! [C_in, C_out, k]` is `permute(2, 0, 1)`. The tests check both against Burn's own
//! `conv1d`/`conv_transpose1d` (torch semantics).

use burn::module::{Module, Param};
use burn::nn::{GroupNorm, Initializer};
use burn::tensor::ops::PadMode;
use burn::tensor::{Device, Tensor};

/// `x @ w` for `[M, K] @ [K, N]`.
///
/// The gemm kernel behind burn-flex is ≈ 2.5× slower for a single row than for two (1×256×1024:
/// ≈ 235 µs vs ≈ 95 µs on the 2-core box), and the sampler's time MLP always has one row, so a
/// lone row is doubled.
pub(crate) fn matmul_rows(x: Tensor<2>, w: Tensor<2>) -> Tensor<2> {
    matmul_cat(x, vec![w])
}

/// `[x @ w₀ ‖ x @ w₁ ‖ …]` along the last axis, with the single-row doubling of [`matmul_rows`]
/// done once. Cheaper than one product with `cat(wᵢ)`: concatenating strided weight slices is a
/// copy of every weight, on every call.
pub(crate) fn matmul_cat(x: Tensor<2>, ws: Vec<Tensor<2>>) -> Tensor<2> {
    let single = x.dims()[0] == 1;
    let x = if single { Tensor::cat(vec![x.clone(), x], 0) } else { x };
    let mut parts: Vec<Tensor<2>> = ws.into_iter().map(|w| x.clone().matmul(w)).collect();
    let y = if parts.len() == 1 { parts.remove(0) } else { Tensor::cat(parts, 1) };
    if single { y.narrow(0, 0, 1) } else { y }
}

/// PyTorch's default (`kaiming_uniform(a=√5)`) bound `1/√fan_in`, for weight and bias alike.
fn torch_default<const D: usize>(shape: [usize; D], fan_in: usize, device: &Device) -> Param<Tensor<D>> {
    let init = Initializer::KaimingUniform { gain: 1.0 / 3f64.sqrt(), fan_out_only: false };
    init.init_with(shape, Some(fan_in), None, device)
}

/// A 1-D convolution on `[B, T, C]` with zero padding `(k − 1)/2` on both sides (odd `k`).
#[derive(Module, Debug)]
pub struct TapConv1d {
    /// `[k, C_in, C_out]` = torch `weight.permute(2, 1, 0)`.
    pub weight: Param<Tensor<3>>,
    /// `[C_out]`.
    pub bias: Param<Tensor<1>>,
    /// 1, or 2 for `Downsample1d`.
    pub stride: usize,
}

impl TapConv1d {
    pub(crate) fn new(c_in: usize, c_out: usize, k: usize, stride: usize, device: &Device) -> Self {
        Self {
            weight: torch_default([k, c_in, c_out], c_in * k, device),
            bias: torch_default([c_out], c_in * k, device),
            stride,
        }
    }

    /// Applies the convolution.
    ///
    /// # Shapes
    ///
    /// - `x`: `[B, T, C_in]` → `[B, (T − 1)/stride + 1, C_out]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [k, c_in, c_out] = self.weight.dims();
        let [b, t, _] = x.dims();
        let s = self.stride.max(1);
        let t_out = (t - 1) / s + 1;
        let cols = if k == 1 && s == 1 {
            x
        } else {
            let pad = (k - 1) / 2;
            // The extra `s − 1` rows on the right let every tap be one narrow + reshape; they
            // only land in the discarded part of each stride group.
            let xp = x.pad([(pad, pad + s - 1), (0, 0)], PadMode::Constant(0.0));
            let taps = (0..k)
                .map(|j| {
                    let tap = xp.clone().narrow(1, j, s * t_out);
                    if s == 1 { tap } else { tap.reshape([b, t_out, s * c_in]).narrow(2, 0, c_in) }
                })
                .collect();
            Tensor::cat(taps, 2)
        };
        let w = self.weight.val().reshape([k * c_in, c_out]);
        let y = cols.reshape([b * t_out, k * c_in]).matmul(w).add(self.bias.val().unsqueeze_dim::<2>(0));
        y.reshape([b, t_out, c_out])
    }
}

/// torch's `ConvTranspose1d(C_in, C_out, 4, stride 2, padding 1)` (`Upsample1d`) on `[B, T, C]`.
///
/// Output row `2t` is `x[t−1]·W₃ + x[t]·W₁` and row `2t+1` is `x[t]·W₂ + x[t+1]·W₀` (out of range
/// rows are zero): four GEMMs and an interleave instead of a scatter.
#[derive(Module, Debug)]
pub struct TapConvTranspose1d {
    /// `[4, C_in, C_out]` = torch `weight.permute(2, 0, 1)`.
    pub weight: Param<Tensor<3>>,
    /// `[C_out]`.
    pub bias: Param<Tensor<1>>,
}

impl TapConvTranspose1d {
    pub(crate) fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        // torch takes the transposed conv's fan-in from weight.size(1) = C_out.
        Self {
            weight: torch_default([4, c_in, c_out], c_out * 4, device),
            bias: torch_default([c_out], c_out * 4, device),
        }
    }

    /// Doubles the horizon.
    ///
    /// # Shapes
    ///
    /// - `x`: `[B, T, C_in]` → `[B, 2T, C_out]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [_, c_in, c_out] = self.weight.dims();
        let [b, t, _] = x.dims();
        let xp = x.pad([(1, 1), (0, 0)], PadMode::Constant(0.0));
        let rows = |start: usize| xp.clone().narrow(1, start, t).reshape([b * t, c_in]);
        let (prev, cur, next) = (rows(0), rows(1), rows(2));
        let w = self.weight.val();
        let tap = |m: usize| w.clone().narrow(0, m, 1).reshape([c_in, c_out]);
        let bias = self.bias.val().unsqueeze_dim::<2>(0);
        let even = prev.matmul(tap(3)).add(cur.clone().matmul(tap(1))).add(bias.clone());
        let odd = cur.matmul(tap(2)).add(next.matmul(tap(0))).add(bias);
        let pair = |y: Tensor<2>| y.reshape([b, t, 1, c_out]);
        Tensor::cat(vec![pair(even), pair(odd)], 2).reshape([b, 2 * t, c_out])
    }
}

/// GroupNorm over channels-last `[B, T, C]`, with the parameters of a Burn [`GroupNorm`]
/// (`gamma`/`beta` = torch `weight`/`bias`). Two-pass variance, as torch computes it.
pub(crate) fn group_norm(norm: &GroupNorm, x: Tensor<3>) -> Tensor<3> {
    let [b, t, c] = x.dims();
    let g = norm.num_groups;
    let inv_n = 1.0 / (t * (c / g)) as f64;
    let xg = x.reshape([b, t, g, c / g]);
    let mean = xg.clone().sum_dim(3).sum_dim(1).mul_scalar(inv_n);
    let centred = xg.sub(mean);
    let var = centred.clone().square().sum_dim(3).sum_dim(1).mul_scalar(inv_n);
    let normed = centred.mul(var.add_scalar(norm.epsilon).powf_scalar(-0.5)).reshape([b, t, c]);
    match (&norm.gamma, &norm.beta) {
        (Some(gamma), Some(beta)) => normed.mul(gamma.val().reshape([1, 1, c])).add(beta.val().reshape([1, 1, c])),
        _ => normed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::GroupNormConfig;
    use burn::tensor::module::{conv_transpose1d, conv1d};
    use burn::tensor::ops::{ConvOptions, ConvTransposeOptions};
    use burn::tensor::{Distribution, Tolerance};

    fn randn<const D: usize>(shape: [usize; D], device: &Device) -> Tensor<D> {
        Tensor::random(shape, Distribution::Normal(0.0, 1.0), device)
    }

    fn close(a: Tensor<3>, b: Tensor<3>) {
        a.into_data().assert_approx_eq::<f32>(&b.into_data(), Tolerance::absolute(2e-5));
    }

    #[test]
    fn tap_conv_equals_torch_conv1d() {
        let device = Device::flex();
        for (k, s, t) in [(3, 1, 8), (5, 1, 4), (1, 1, 8), (3, 2, 8), (3, 2, 2), (3, 2, 5), (5, 2, 7)] {
            let conv = TapConv1d::new(6, 5, k, s, &device);
            let x = randn([2, t, 6], &device);
            let torch_w = conv.weight.val().permute([2, 1, 0]);
            let options = ConvOptions::new([s], [(k - 1) / 2], [1], 1);
            let want = conv1d(x.clone().swap_dims(1, 2), torch_w, Some(conv.bias.val()), options);
            close(conv.forward(x), want.swap_dims(1, 2));
        }
    }

    #[test]
    fn tap_conv_transpose_equals_torch_conv_transpose1d() {
        let device = Device::flex();
        let up = TapConvTranspose1d::new(6, 5, &device);
        for t in [1, 2, 4] {
            let x = randn([3, t, 6], &device);
            let torch_w = up.weight.val().permute([1, 2, 0]);
            let options = ConvTransposeOptions::new([2], [1], [0], [1], 1);
            let want = conv_transpose1d(x.clone().swap_dims(1, 2), torch_w, Some(up.bias.val()), options);
            close(up.forward(x), want.swap_dims(1, 2));
        }
    }

    #[test]
    fn channels_last_group_norm_equals_burn() {
        let device = Device::flex();
        let mut norm = GroupNormConfig::new(4, 16).init(&device);
        norm.gamma = Some(Param::from_tensor(randn([16], &device)));
        norm.beta = Some(Param::from_tensor(randn([16], &device)));
        let x = randn([3, 8, 16], &device).mul_scalar(3.0).add_scalar(1.5);
        let want = norm.forward(x.clone().swap_dims(1, 2)).swap_dims(1, 2);
        close(group_norm(&norm, x), want);
    }

    #[test]
    fn row_matmuls_are_plain_products() {
        let device = Device::flex();
        for rows in [1, 3] {
            let (x, w, v) = (randn([rows, 7], &device), randn([7, 3], &device), randn([7, 2], &device));
            let tol = Tolerance::absolute(1e-6);
            let want = x.clone().matmul(w.clone());
            matmul_rows(x.clone(), w.clone()).into_data().assert_approx_eq::<f32>(&want.clone().into_data(), tol);
            let both = Tensor::cat(vec![want, x.clone().matmul(v.clone())], 1);
            matmul_cat(x, vec![w, v]).into_data().assert_approx_eq::<f32>(&both.into_data(), tol);
        }
    }
}
