//! Cheaper forms of the backbone's steps on CPU backends, built from plain Burn tensor ops (so
//! they run on any device and stay differentiable; training uses them too).
//!
//! On burn-flex, element-wise ops are single-threaded scalar loops (`exp` is a libm call per
//! element, `sigmoid` is branchy), `mean_dim` and `adaptive_avg_pool2d` are slow scalar
//! reductions while gemm is vectorised and threaded, and the depthwise-conv kernel pays a
//! fixed cost of a few hundred ns per (sample, channel) plane, which dominates on the 6×6 and
//! 3×3 maps of the last stages. Hence:
//!
//! - [`group_norm`]: group sums as gemm products (about 3× Burn's `GroupNorm`), and
//!   [`group_norm_then`], GroupNorm and activation as one fused kernel on flex (`kernels`);
//! - [`global_mean`]: the squeeze-excite and head pooling as a gemv (≈ 10× `adaptive_avg_pool2d`
//!   on a 48×48 map);
//! - [`depthwise`]: on small maps, the depthwise conv as one dense per-channel matrix product
//!   ([`depthwise_dense`]) or with the samples' planes laid side by side
//!   ([`depthwise_side_by_side`]); in training the dense form also replaces Burn's slow
//!   grouped-conv backward on the 3×3–12×12 maps;
//! - [`conv1x1`]: 1×1 convs through the conv op (flex has a direct gemm path for them), as one
//!   2-D product over every sample's pixels on the small maps, or (training) as a batched
//!   matmul whose backward is cheaper than the conv's.
//!
//! Every form computes the same sums as the op it replaces, up to the order of the terms; each
//! choice was measured against the alternatives side by side (`perf.rs`, ignored tests).

use burn::nn::conv::Conv2d;
use burn::nn::{GroupNorm, PaddingConfig2d};
use burn::tensor::ops::{ConvOptions, PadMode};
use burn::tensor::{Int, Tensor, TensorData};

use crate::kernels::{self, Activation};

/// `GroupNorm` (biased variance, `gn.epsilon`, per-channel affine) on an NCHW map.
///
/// The group sums are matrix products (gemm is vectorised, `mean_dim` is not): the mean a
/// product with a ones vector, the sum of squares of the centred values (the two-pass
/// algorithm, so large means do not cancel precision away) a row-wise dot product of the
/// centred rows with themselves, which spares squaring a copy.
pub(crate) fn group_norm(gn: &GroupNorm, x: Tensor<4>) -> Tensor<4> {
    let [n, c, h, w] = x.dims();
    let g = gn.num_groups;
    let rest = c / g * h * w;
    let ones = Tensor::<2>::ones([rest, 1], &x.device());
    let rows = x.reshape([n * g, rest]);
    let mean = rows.clone().matmul(ones).div_scalar(rest as f64);
    let centred = rows - mean;
    let sum_sq = centred.clone().reshape([n * g, 1, rest]).matmul(centred.clone().reshape([n * g, rest, 1]));
    let var = sum_sq.reshape([n * g, 1]).div_scalar(rest as f64);
    let inv_std = var.add_scalar(gn.epsilon).sqrt().recip();
    // One factor per (sample, channel): the group's 1/σ, times γ when affine.
    let scale = inv_std.reshape([n, g, 1, 1]).expand([n, g, c / g, 1]).reshape([n, c, 1, 1]);
    let centred = centred.reshape([n, c, h, w]);
    match (&gn.gamma, &gn.beta) {
        (Some(gamma), Some(beta)) => {
            let scale = scale * gamma.val().reshape([1, c, 1, 1]);
            centred * scale + beta.val().reshape([1, c, 1, 1])
        }
        _ => centred * scale,
    }
}

/// `act(group_norm(gn, x))`: one fused kernel each way on flex, else the composed forms.
pub(crate) fn group_norm_then(gn: &GroupNorm, x: Tensor<4>, act: Activation) -> Tensor<4> {
    match kernels::fused_group_norm(gn, &x, act) {
        Some(y) => y,
        None => act.apply(group_norm(gn, x)),
    }
}

/// Global average pool `[N, C, H, W] → [N, C]` as a product with a ones vector.
pub(crate) fn global_mean(x: Tensor<4>) -> Tensor<2> {
    let [n, c, h, w] = x.dims();
    let ones = Tensor::<2>::ones([h * w, 1], &x.device());
    x.reshape([n * c, h * w]).matmul(ones).div_scalar((h * w) as f64).reshape([n, c])
}

/// A 1×1, stride-1, unpadded, ungrouped conv, in whichever of three equal forms is cheapest
/// (measured on flex, 2 threads):
///
/// - inference on maps larger than 3×3, or one sample: Burn's conv op (flex runs it as one
///   gemm per sample straight on the NCHW data);
/// - maps of at most 6×6 (inference: 3×3, several samples): one `[C_out, C_in]·[C_in, N·H·W]`
///   product over all samples, which keeps gemm's tiles full and, in training, gives the weight
///   gradient as one product instead of a per-sample batch summed afterwards (5× faster there);
/// - training on larger maps: the batched product `W·x[n]` (conv's backward, a transposed conv,
///   is 2–3× slower).
pub(crate) fn conv1x1(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let [n, c_in, h, w] = x.dims();
    let c_out = conv.weight.dims()[0];
    let hw = h * w;
    let training = x.device().is_autodiff();
    let bias = |shape: [usize; 3]| conv.bias.as_ref().map(|b| b.val().reshape(shape));
    if (training && hw <= 36) || (!training && n > 1 && hw <= 9) {
        let columns = x.reshape([n, c_in, hw]).swap_dims(0, 1).reshape([c_in, n * hw]);
        let y = conv.weight.val().reshape([c_out, c_in]).matmul(columns).reshape([c_out, n, hw]);
        let y = match bias([c_out, 1, 1]) {
            Some(b) => y + b,
            None => y,
        };
        return y.swap_dims(0, 1).reshape([n, c_out, h, w]);
    }
    if !training {
        return conv.forward(x);
    }
    let y = conv.weight.val().reshape([1, c_out, c_in]).matmul(x.reshape([n, c_in, hw]));
    let y = match bias([1, c_out, 1]) {
        Some(b) => y + b,
        None => y,
    };
    y.reshape([n, c_out, h, w])
}

/// A dense conv: on flex with the fused weight gradient ([`kernels::fused_conv2d`]), elsewhere
/// (and for `Same` padding) Burn's.
pub(crate) fn dense_conv(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    match explicit_padding(conv).and_then(|padding| kernels::fused_conv2d(conv, &x, padding)) {
        Some(y) => y,
        None => conv.forward(x),
    }
}

/// A 1×1 conv applied to pooled features `[N, C]` as `x · Wᵀ + b` (5× faster than running the
/// conv on a 1×1 map, which the squeeze-excite step would otherwise do twice per block).
pub(crate) fn pointwise_pooled(conv: &Conv2d, x: Tensor<2>) -> Tensor<2> {
    let [c_out, c_in, _, _] = conv.weight.dims();
    let y = x.matmul(conv.weight.val().reshape([c_out, c_in]).transpose());
    match &conv.bias {
        Some(bias) => y + bias.val().reshape([1, c_out]),
        None => y,
    }
}

/// The explicit (top, left, bottom, right) padding of a conv, `None` for `Same`.
fn explicit_padding(conv: &Conv2d) -> Option<[usize; 4]> {
    match conv.padding {
        PaddingConfig2d::Explicit(top, left, bottom, right) => Some([top, left, bottom, right]),
        PaddingConfig2d::Valid => Some([0; 4]),
        PaddingConfig2d::Same => None,
    }
}

/// A depthwise conv (`groups == C_in == C_out`): on flex one fused direct kernel each way
/// (`kernels::fused_depthwise`); elsewhere, on small maps, as [`depthwise_dense`] or
/// [`depthwise_side_by_side`], by the rule below.
///
/// The direct kernel costs a few hundred ns per (sample, channel) plane plus the taps, which
/// dominates on the 6×6 and 3×3 maps, and its backward (a transposed conv, and a loop over the
/// C groups for the weight gradient) is 5–8× its forward. The dense form costs a gather of
/// `C·HW_in·HW_out` weights plus a matmul, and its backward is two matmuls and a scatter; the
/// side-by-side form costs three layout copies. The rule follows measurements on flex
/// (2 threads):
///
/// - inference: dense on 3×3 maps for one sample with a 5×5 kernel or from 8 samples, on
///   6×6 → 3×3 (stride 2) from 3 samples and on 6×6 maps from 16; otherwise side by side for
///   stride 1 on maps up to 12×12 from 3 samples, or 2 with a 5×5 kernel (≈ 1.45× on 6×6 with
///   3 samples, 1.2× with 2); else direct;
/// - training: dense up to 6×6 maps (4–10× faster), 12×12 from 16 samples (≈ 20 %); else
///   direct.
pub(crate) fn depthwise(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let Some(padding) = explicit_padding(conv) else { return conv.forward(x) };
    if let Some(y) = kernels::fused_depthwise(conv, &x, padding) {
        return y;
    }
    let [n, _, h, w] = x.dims();
    let [ho, wo] = conv_out_size(conv, [h, w], padding);
    let pairs = h * w * ho * wo;
    let [kh, kw] = conv.kernel_size;
    if x.device().is_autodiff() {
        if pairs <= 1296 || (pairs <= 144 * 144 && n >= 16) {
            return depthwise_dense(conv, x, padding);
        }
        return conv.forward(x);
    }
    let dense = if pairs <= 81 {
        n >= 8 || (n == 1 && kh * kw >= 25)
    } else {
        (pairs <= 324 && n >= 3) || (pairs <= 1296 && n >= 16)
    };
    if dense {
        return depthwise_dense(conv, x, padding);
    }
    if (n >= 3 || (n == 2 && kh * kw >= 25)) && h * w <= 144 && side_by_side_applies(conv, padding) {
        return depthwise_side_by_side(conv, x);
    }
    conv.forward(x)
}

fn conv_out_size(conv: &Conv2d, [h, w]: [usize; 2], [top, left, bottom, right]: [usize; 4]) -> [usize; 2] {
    let [kh, kw] = conv.kernel_size;
    let [sh, sw] = conv.stride;
    let [dh, dw] = conv.dilation;
    [(h + top + bottom - dh * (kh - 1) - 1) / sh + 1, (w + left + right - dw * (kw - 1) - 1) / sw + 1]
}

/// A stride-1, undilated depthwise conv with an odd kernel and "same" padding `p = k / 2` on
/// each side, run on all samples at once: each channel's N planes are laid side by side, `p`
/// zero columns before each, in one `H × N·(W + p)` plane, so the direct kernel runs N times
/// fewer, N times wider planes (its fixed per-plane cost dominates on small maps). The zero
/// columns are exactly the padding each image needs on both sides, so every output pixel sums
/// the same terms as the plain conv.
///
/// (The same layout for the stride-2 convs, with blocks of even width, was measured slower
/// than the direct kernel at every B0 shape.)
pub(crate) fn depthwise_side_by_side(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let [n, c, h, w] = x.dims();
    let [kh, kw] = conv.kernel_size;
    let p = kw / 2;
    let wide = x.pad([(p, 0)], PadMode::Constant(0.0)).permute([1, 2, 0, 3]).reshape([1, c, h, n * (w + p)]);
    let options = ConvOptions::new([1, 1], [kh / 2, p], [1, 1], c);
    let y = burn::tensor::module::conv2d(wide, conv.weight.val(), conv.bias.as_ref().map(|b| b.val()), options);
    y.reshape([c, h, n, w + p]).narrow(3, p, w).permute([2, 0, 1, 3])
}

/// Whether [`depthwise_side_by_side`] computes this conv: stride 1, no dilation, odd kernel,
/// padding `k / 2` on every side.
fn side_by_side_applies(conv: &Conv2d, [top, left, bottom, right]: [usize; 4]) -> bool {
    let [kh, kw] = conv.kernel_size;
    conv.stride == [1, 1]
        && conv.dilation == [1, 1]
        && kh % 2 == 1
        && kw % 2 == 1
        && top == kh / 2
        && bottom == top
        && left == kw / 2
        && right == left
}

/// A depthwise conv as one dense per-channel matrix product: every output pixel of channel c
/// is a linear function of the input plane of channel c, `y_c = x_c · M_c`, with `M_c[i, o]`
/// the weight that links input pixel i to output pixel o (zero where none does). `M` is
/// gathered from the weights (plus a zero column) through a constant index table.
///
/// The sums have the same nonzero terms as the direct conv, in another order; the extra terms
/// are exact zeros (`0 · x`), which only differ for non-finite inputs.
pub(crate) fn depthwise_dense(conv: &Conv2d, x: Tensor<4>, padding: [usize; 4]) -> Tensor<4> {
    let [n, c, h, w] = x.dims();
    let [kh, kw] = conv.kernel_size;
    let [sh, sw] = conv.stride;
    let [dh, dw] = conv.dilation;
    let [top, left, _, _] = padding;
    let [ho, wo] = conv_out_size(conv, [h, w], padding);
    let taps = kh * kw;
    let (hw_in, hw_out) = (h * w, ho * wo);
    let mut index = vec![taps as i64; hw_in * hw_out];
    for oy in 0..ho {
        for ox in 0..wo {
            for ky in 0..kh {
                for kx in 0..kw {
                    let iy = (oy * sh + ky * dh) as isize - top as isize;
                    let ix = (ox * sw + kx * dw) as isize - left as isize;
                    if (0..h as isize).contains(&iy) && (0..w as isize).contains(&ix) {
                        let i = iy as usize * w + ix as usize;
                        index[i * hw_out + oy * wo + ox] = (ky * kw + kx) as i64;
                    }
                }
            }
        }
    }
    let device = x.device();
    let index = Tensor::<1, Int>::from_data(TensorData::new(index, [hw_in * hw_out]), &device);
    let weights = conv.weight.val().reshape([c, taps]);
    let weights = Tensor::cat(vec![weights, Tensor::zeros([c, 1], &device)], 1);
    let m = weights.select(1, index).reshape([c, hw_in, hw_out]);
    let y = x.reshape([n, c, hw_in]).swap_dims(0, 1).matmul(m).swap_dims(0, 1);
    let y = match &conv.bias {
        Some(bias) => y + bias.val().reshape([1, c, 1]),
        None => y,
    };
    y.reshape([n, c, ho, wo])
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // a panic in a test is its failure report
mod tests {
    use super::*;
    use burn::nn::GroupNormConfig;
    use burn::tensor::{Device, Distribution};

    fn max_rel(a: Tensor<4>, b: Tensor<4>) -> f32 {
        let (a, b) = (a.try_to_vec_as::<f32>().unwrap(), b.try_to_vec_as::<f32>().unwrap());
        a.iter().zip(&b).map(|(x, y)| (x - y).abs() / (1.0 + y.abs())).fold(0.0, f32::max)
    }

    /// GroupNorm in f64 on the host, the reference both implementations are held to.
    fn host_group_norm(x: &[f32], [_, c, h, w]: [usize; 4], g: usize, gamma: &[f32], beta: &[f32]) -> Vec<f32> {
        let per = c / g * h * w;
        let mut out = vec![0.0; x.len()];
        for (row, chunk) in x.chunks(per).enumerate() {
            let mean = chunk.iter().map(|v| *v as f64).sum::<f64>() / per as f64;
            let var = chunk.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / per as f64;
            for (i, v) in chunk.iter().enumerate() {
                let ch = (row % g) * (c / g) + i / (h * w);
                let y = (*v as f64 - mean) / (var + 1e-5).sqrt();
                out[row * per + i] = (y * gamma[ch] as f64 + beta[ch] as f64) as f32;
            }
        }
        out
    }

    #[test]
    fn group_norm_matches_an_f64_reference_and_burn() {
        let dev = Device::flex();
        for (shape, groups) in [([2, 48, 7, 5], 3), ([1, 24, 4, 4], 1), ([3, 32, 1, 1], 2)] {
            let c = shape[1];
            let mut gn = GroupNormConfig::new(groups, c).init(&dev);
            let gamma = Tensor::<1>::random([c], Distribution::Normal(1.0, 0.5), &dev);
            let beta = Tensor::<1>::random([c], Distribution::Normal(0.0, 0.5), &dev);
            gn.gamma = Some(burn::module::Param::from_tensor(gamma.clone()));
            gn.beta = Some(burn::module::Param::from_tensor(beta.clone()));
            // An offset of 50 checks that the variance does not cancel.
            let x = Tensor::<4>::random(shape, Distribution::Normal(50.0, 2.0), &dev);
            let want = host_group_norm(
                &x.try_to_vec_as::<f32>().unwrap(),
                shape,
                groups,
                &gamma.try_to_vec_as::<f32>().unwrap(),
                &beta.try_to_vec_as::<f32>().unwrap(),
            );
            let want = Tensor::<4>::from_data(burn::tensor::TensorData::new(want, shape), &dev);
            let err = max_rel(group_norm(&gn, x.clone()), want.clone());
            assert!(err < 1e-5, "{shape:?}: {err}");
            // Burn's own GroupNorm is held to the same reference, less tightly (f32 two-pass).
            assert!(max_rel(gn.forward(x), want) < 1e-4);
        }
    }

    /// The formulations these ops replaced, kept as references for the equivalence tests.
    mod previous {
        use super::*;

        pub fn group_norm(gn: &GroupNorm, x: Tensor<4>) -> Tensor<4> {
            let [n, c, h, w] = x.dims();
            let g = gn.num_groups;
            let rest = c / g * h * w;
            let ones = Tensor::<2>::ones([rest, 1], &x.device());
            let rows = x.reshape([n * g, rest]);
            let mean = rows.clone().matmul(ones.clone()).div_scalar(rest as f64);
            let centred = rows - mean;
            let var = centred.clone().square().matmul(ones).div_scalar(rest as f64);
            let inv_std = var.add_scalar(gn.epsilon).sqrt().recip();
            let scale = inv_std.reshape([n, g, 1, 1]).expand([n, g, c / g, 1]).reshape([n, c, 1, 1]);
            let scale = scale * gn.gamma.as_ref().unwrap().val().reshape([1, c, 1, 1]);
            centred.reshape([n, c, h, w]) * scale + gn.beta.as_ref().unwrap().val().reshape([1, c, 1, 1])
        }

        pub fn pointwise(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
            let [n, c_in, h, w] = x.dims();
            let c_out = conv.weight.dims()[0];
            let weight = conv.weight.val().reshape([1, c_out, c_in]);
            let y = weight.matmul(x.reshape([n, c_in, h * w]));
            let y = match &conv.bias {
                Some(bias) => y + bias.val().reshape([1, c_out, 1]),
                None => y,
            };
            y.reshape([n, c_out, h, w])
        }
    }

    #[test]
    fn group_norm_equals_the_previous_formulation() {
        let dev = Device::flex();
        for shape in [[2, 96, 12, 12], [4, 1152, 3, 3], [1, 32, 48, 48]] {
            let c = shape[1];
            let mut gn = GroupNormConfig::new(c / 16, c).init(&dev);
            let gamma = Tensor::<1>::random([c], Distribution::Normal(1.0, 0.5), &dev);
            gn.gamma = Some(burn::module::Param::from_tensor(gamma));
            let x = Tensor::<4>::random(shape, Distribution::Normal(3.0, 2.0), &dev);
            assert!(max_rel(group_norm(&gn, x.clone()), previous::group_norm(&gn, x)) < 1e-5, "{shape:?}");
        }
    }

    #[test]
    fn conv1x1_matches_the_conv_and_the_previous_matmul() {
        use burn::nn::conv::Conv2dConfig;
        let dev = Device::flex();
        for bias in [true, false] {
            let conv = Conv2dConfig::new([6, 10], [1, 1]).with_bias(bias).init(&dev);
            // Both branches: the conv op (large map or one sample) and the 2-D product.
            for shape in [[3, 6, 4, 5], [1, 6, 3, 3], [3, 6, 3, 3], [2, 6, 1, 1]] {
                let x = Tensor::<4>::random(shape, Distribution::Default, &dev);
                let got = conv1x1(&conv, x.clone());
                assert_eq!(got.dims(), [shape[0], 10, shape[2], shape[3]]);
                assert!(max_rel(got.clone(), conv.forward(x.clone())) < 1e-5, "{shape:?}");
                assert!(max_rel(got, previous::pointwise(&conv, x)) < 1e-5, "{shape:?}");
            }
            let p = Tensor::<4>::random([3, 6, 1, 1], Distribution::Default, &dev);
            let got = pointwise_pooled(&conv, p.clone().reshape([3, 6])).reshape([3, 10, 1, 1]);
            assert!(max_rel(got, conv.forward(p)) < 1e-6);
        }
    }

    /// On an autodiff device `conv1x1` and `depthwise` take their training branches; values and
    /// both gradients must equal those of Burn's conv.
    #[test]
    fn training_branches_have_the_conv_values_and_gradients() {
        use burn::nn::conv::{Conv2d, Conv2dConfig};
        let dev = Device::flex().autodiff();
        // Gradients are sums over the batch and the map, so they are compared norm-wise.
        let close = |a: Tensor<4>, b: Tensor<4>| {
            let (a, b) = (a.try_to_vec_as::<f32>().unwrap(), b.try_to_vec_as::<f32>().unwrap());
            let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            a.iter().zip(&b).all(|(p, q)| (p - q).abs() <= 1e-5 * scale.max(1.0))
        };
        let check = |conv: &Conv2d, op: &dyn Fn(&Conv2d, Tensor<4>) -> Tensor<4>, shape: [usize; 4]| {
            let x = Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), &dev).require_grad();
            let (want, got) = (conv.forward(x.clone()), op(conv, x.clone()));
            let r = Tensor::<4>::random(want.dims(), Distribution::Normal(0.0, 1.0), &dev);
            assert!(max_rel(got.clone(), want.clone()) < 1e-5, "{shape:?}");
            let gw = (want * r.clone()).sum().backward();
            let gg = (got * r).sum().backward();
            assert!(close(x.grad(&gg).unwrap(), x.grad(&gw).unwrap()), "x grad {shape:?}");
            assert!(close(conv.weight.grad(&gg).unwrap(), conv.weight.grad(&gw).unwrap()), "w grad {shape:?}");
            if let Some(bias) = &conv.bias {
                let (a, b) = (bias.grad(&gg).unwrap(), bias.grad(&gw).unwrap());
                assert!(close(a.reshape([1, -1, 1, 1]), b.reshape([1, -1, 1, 1])), "b grad {shape:?}");
            }
        };
        let pw = Conv2dConfig::new([6, 10], [1, 1]).init(&dev);
        for shape in [[3, 6, 13, 13], [3, 6, 6, 6], [1, 6, 3, 3]] {
            check(&pw, &conv1x1, shape);
        }
        let dw = Conv2dConfig::new([4, 4], [5, 5])
            .with_groups(4)
            .with_padding(PaddingConfig2d::Explicit(2, 2, 2, 2))
            .init(&dev);
        for shape in [[2, 4, 6, 6], [16, 4, 12, 12], [2, 4, 12, 12]] {
            check(&dw, &depthwise, shape);
        }
    }

    #[test]
    fn global_mean_matches_adaptive_avg_pool() {
        use burn::tensor::module::adaptive_avg_pool2d;
        let dev = Device::flex();
        for shape in [[2, 5, 7, 3], [4, 16, 3, 3], [1, 8, 1, 1]] {
            let x = Tensor::<4>::random(shape, Distribution::Normal(1.0, 1.0), &dev);
            let want = adaptive_avg_pool2d(x.clone(), [1, 1]);
            let got = global_mean(x).reshape([shape[0], shape[1], 1, 1]);
            assert!(max_rel(got, want) < 1e-6, "{shape:?}");
        }
    }

    /// Every depthwise shape of B0 at 96 px (and a few others), both forms against Burn's conv,
    /// including stride 2 with the asymmetric static padding, a bias and dilation.
    #[test]
    fn depthwise_forms_match_the_conv() {
        use burn::nn::conv::Conv2dConfig;
        let dev = Device::flex();
        // (N, C, side, k, stride, pad lo, pad hi, dilation, bias)
        let cases = [
            (2, 8, 3, 5, 1, 2, 2, 1, false),
            (1, 8, 3, 3, 1, 1, 1, 1, false),
            (3, 4, 6, 5, 1, 2, 2, 1, false),
            (4, 4, 6, 5, 2, 1, 2, 1, false),
            (4, 4, 6, 3, 2, 0, 1, 1, true),
            (2, 4, 12, 5, 1, 2, 2, 1, false),
            (3, 4, 6, 3, 1, 1, 1, 1, true),
            (5, 2, 4, 5, 1, 2, 2, 1, false),
            (2, 3, 7, 3, 1, 2, 2, 2, true),
            (1, 2, 5, 3, 2, 1, 0, 1, false),
        ];
        for (n, c, side, k, s, lo, hi, d, bias) in cases {
            let conv = Conv2dConfig::new([c, c], [k, k])
                .with_stride([s, s])
                .with_dilation([d, d])
                .with_groups(c)
                .with_padding(PaddingConfig2d::Explicit(lo, lo, hi, hi))
                .with_bias(bias)
                .init(&dev);
            let x = Tensor::<4>::random([n, c, side, side], Distribution::Normal(0.0, 1.0), &dev);
            let want = conv.forward(x.clone());
            let dense = depthwise_dense(&conv, x.clone(), [lo, lo, hi, hi]);
            assert_eq!(dense.dims(), want.dims());
            assert!(max_rel(dense, want.clone()) < 1e-5, "dense {n} {c} {side} k{k} s{s}");
            if side_by_side_applies(&conv, [lo, lo, hi, hi]) {
                let wide = depthwise_side_by_side(&conv, x.clone());
                assert_eq!(wide.dims(), want.dims());
                assert!(max_rel(wide, want.clone()) < 1e-5, "side by side {n} {c} {side} k{k} s{s}");
            }
            assert!(max_rel(depthwise(&conv, x), want) < 1e-5, "dispatch {n} {c} {side} k{k} s{s}");
        }
    }

    #[test]
    fn depthwise_dense_has_the_conv_gradients() {
        use burn::nn::conv::Conv2dConfig;
        let dev = Device::flex().autodiff();
        let conv = Conv2dConfig::new([4, 4], [5, 5])
            .with_groups(4)
            .with_padding(PaddingConfig2d::Explicit(2, 2, 2, 2))
            .with_bias(false)
            .init(&dev);
        let x = Tensor::<4>::random([2, 4, 3, 3], Distribution::Normal(0.0, 1.0), &dev).require_grad();
        let r = Tensor::<4>::random([2, 4, 3, 3], Distribution::Normal(0.0, 1.0), &dev);
        let grads_of = |y: Tensor<4>| {
            let g = (y * r.clone()).sum().backward();
            (x.grad(&g).unwrap(), conv.weight.grad(&g).unwrap())
        };
        let (gx_want, gw_want) = grads_of(conv.forward(x.clone()));
        let (gx, gw) = grads_of(depthwise_dense(&conv, x.clone(), [2, 2, 2, 2]));
        let close = |a: Tensor<4>, b: Tensor<4>| {
            let (a, b) = (a.try_to_vec_as::<f32>().unwrap(), b.try_to_vec_as::<f32>().unwrap());
            a.iter().zip(&b).all(|(p, q)| (p - q).abs() <= 1e-5 * (1.0 + q.abs()))
        };
        assert!(close(gx, gx_want));
        assert!(close(gw, gw_want));
    }
}
