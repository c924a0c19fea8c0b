//! Cheaper forms of the two element-wise steps that dominate the backbones' CPU time.
//!
//! On burn-flex, `silu` is `x · sigmoid(x)` with a branchy scalar sigmoid, and `GroupNorm` is
//! eight tensor passes including two slow `mean_dim` reductions. These versions compute the
//! same functions with fewer and cheaper passes (about 1.8× and 3× faster on a
//! `[4, 96, 48, 48]` map) and stay differentiable, so training uses them too.

use burn::nn::{GroupNorm, PaddingConfig2d};
use burn::nn::conv::Conv2d;
use burn::tensor::{Int, Tensor, TensorData};
use burn::tensor::module::layer_norm;

/// `x · sigmoid(x)` as `x / (1 + exp(−x))`.
///
/// The clamp keeps `exp` finite: without it a pre-activation below −88 gives
/// `exp(−x) = ∞` and a NaN gradient, while its effect on the value is below 1e-33.
pub(crate) fn swish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let denominator = x.clone().clamp_min(-80.0).neg().exp().add_scalar(1.0);
    x / denominator
}

/// `GroupNorm` (biased variance, `gn.epsilon`, per-channel affine) on an NCHW map.
///
/// The group sums are matrix products with a ones vector (gemm is vectorised and threaded,
/// `mean_dim` is neither), and the variance is taken of the centred values, as the two-pass
/// algorithm does, so large means do not cancel precision away.
pub(crate) fn group_norm(gn: &GroupNorm, x: Tensor<4>) -> Tensor<4> {
    let [n, c, h, w] = x.dims();
    let g = gn.num_groups;
    let rest = c / g * h * w;
    let ones = Tensor::<2>::ones([rest, 1], &x.device());
    let rows = x.reshape([n * g, rest]);
    let mean = rows.clone().matmul(ones.clone()).div_scalar(rest as f64);
    let centred = rows - mean;
    let var = centred.clone().square().matmul(ones).div_scalar(rest as f64);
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

/// `GroupNorm` as Burn's fused `layer_norm` over each (sample, group) row, then the
/// per-channel affine.
pub(crate) fn group_norm_ln(gn: &GroupNorm, x: Tensor<4>) -> Tensor<4> {
    let [n, c, h, w] = x.dims();
    let g = gn.num_groups;
    let rest = c / g * h * w;
    let ones = Tensor::<1>::ones([rest], &x.device());
    let normed = layer_norm(x.reshape([n * g, rest]), ones, None, gn.epsilon).reshape([n, c, h, w]);
    match (&gn.gamma, &gn.beta) {
        (Some(gamma), Some(beta)) => normed * gamma.val().reshape([1, c, 1, 1]) + beta.val().reshape([1, c, 1, 1]),
        _ => normed,
    }
}

/// A depthwise conv on a small map as one dense per-channel matrix product: every output pixel
/// of channel c is a linear function of the input plane of channel c, `y_c = x_c · M_c`, with
/// `M_c[i, o]` the weight that links input pixel i to output pixel o (zero where none does).
/// `M` is gathered from the weights (plus a zero column) through a constant index table.
pub(crate) fn depthwise_dense(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let [n, c, h, w] = x.dims();
    let [kh, kw] = conv.kernel_size;
    let [sh, sw] = conv.stride;
    let [dh, dw] = conv.dilation;
    let (top, left, bottom, right) = match conv.padding {
        PaddingConfig2d::Explicit(top, left, bottom, right) => (top, left, bottom, right),
        PaddingConfig2d::Valid => (0, 0, 0, 0),
        PaddingConfig2d::Same => return conv.forward(x),
    };
    let ho = (h + top + bottom - dh * (kh - 1) - 1) / sh + 1;
    let wo = (w + left + right - dw * (kw - 1) - 1) / sw + 1;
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

/// A 1×1, stride-1, unpadded, ungrouped conv as one batched matmul `W · x[n]` on the NCHW
/// data as it lies (no im2col, no layout change); 10–20 % faster than the conv path on flex.
pub(crate) fn pointwise(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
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

#[cfg(test)]
#[allow(clippy::unwrap_used)] // a panic in a test is its failure report
mod tests {
    use super::*;
    use burn::nn::GroupNormConfig;
    use burn::tensor::activation::silu;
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

    #[test]
    fn pointwise_matches_the_conv() {
        use burn::nn::conv::Conv2dConfig;
        let dev = Device::flex();
        for bias in [true, false] {
            let conv = Conv2dConfig::new([6, 10], [1, 1]).with_bias(bias).init(&dev);
            let x = Tensor::<4>::random([3, 6, 4, 5], Distribution::Default, &dev);
            assert!(max_rel(pointwise(&conv, x.clone()), conv.forward(x)) < 1e-6);
            let p = Tensor::<4>::random([3, 6, 1, 1], Distribution::Default, &dev);
            let got = pointwise_pooled(&conv, p.clone().reshape([3, 6])).reshape([3, 10, 1, 1]);
            assert!(max_rel(got, conv.forward(p)) < 1e-6);
        }
    }

    #[test]
    fn swish_matches_silu_and_has_finite_gradients() {
        let dev = Device::flex();
        let x = Tensor::<4>::random([2, 3, 8, 8], Distribution::Normal(0.0, 6.0), &dev);
        assert!(max_rel(swish(x.clone()), silu(x)) < 1e-6);

        let train = Device::flex().autodiff();
        let x = Tensor::<1>::from_floats([-200.0, -90.0, -5.0, 0.0, 5.0, 200.0], &train).require_grad();
        let y = swish(x.clone());
        let grad = x.grad(&y.clone().sum().backward()).unwrap();
        let values = y.try_to_vec_as::<f32>().unwrap();
        let grads = grad.try_to_vec_as::<f32>().unwrap();
        assert!(values.iter().chain(&grads).all(|v| v.is_finite()));
        assert!(values[0].abs() < 1e-30 && (values[5] - 200.0).abs() < 1e-3);
        // d/dx x·σ(x) at 0 is 1/2.
        assert!((grads[3] - 0.5).abs() < 1e-6);
    }
}
