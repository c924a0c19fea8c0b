//! Fused CPU kernels for the flex backend: the policy's activations (SiLU in the encoder, Mish in
//! the UNet), GroupNorm followed by its activation (channels-first in the encoders,
//! channels-last in the UNet) and the depthwise convs, each as one vectorised kernel forward and
//! one backward, where Burn's composed forms take four to twenty passes (burn-flex calls libm's
//! `expf` per element, and every op is its own pass over memory, recorded for backward); and
//! the small CNN's dense convs, whose weight gradient Burn computes as a slow direct conv, as
//! patch rows and gemm ([`dense_conv`]).
//!
//! Each function here is the one way the model computes its op on flex f32: the fused kernel
//! ([`extension`], a Burn backend extension with its own backward); elsewhere (libtorch, CUDA)
//! or when switched off with [`set_fused_kernels`], the composed Burn form (the activations'
//! here, the others' in the callers). Both compute the same function, the kernel within a few
//! ulp (`elementwise`'s, `group_norm`'s, `depthwise`'s and `dense_conv`'s tests pin them against f64 and
//! `tests` against the composed forms, values and gradients).
//!
//! Measured (docs/trainer.md, docs/agent.md): the `small` training step 403 → 336 ms with the
//! element-wise, GroupNorm and depthwise kernels, then 373 → 287 ms (median of 7 interleaved
//! blocks) with the dense conv; the `reference` control tick's median 179 → 158 ms.

mod conv_geometry;
mod dense_conv;
mod depthwise;
mod elementwise;
mod extension;
mod group_norm;
mod simd;

use std::sync::atomic::{AtomicBool, Ordering};

use burn::backend::{Dispatch, DispatchDevice};
use burn::nn::GroupNorm;
use burn::nn::conv::Conv2d;
use burn::tensor::{DType, Tensor};

use extension::FusedKernels;

/// The activation a fused kernel applies (passed through the backend extension as is).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Activation {
    /// No activation (a plain GroupNorm).
    Identity,
    /// SiLU, [`swish`].
    Swish,
    /// [`mish`].
    Mish,
}

impl Activation {
    /// The activation on a tensor (fused where it can be).
    pub(crate) fn apply<const D: usize>(self, x: Tensor<D>) -> Tensor<D> {
        match self {
            Self::Identity => x,
            Self::Swish => swish(x),
            Self::Mish => mish(x),
        }
    }
}

static FUSED: AtomicBool = AtomicBool::new(true);

/// Turns the fused kernels on (the default) or off for the whole process; off, every activation,
/// GroupNorm and depthwise conv takes the composed Burn form. For side-by-side benchmarks; tests compare the two
/// forms directly instead, since flipping a process-wide switch would race with other tests.
pub fn set_fused_kernels(on: bool) {
    FUSED.store(on, Ordering::Relaxed);
}

/// Whether the fused kernels are on (see [`set_fused_kernels`]).
fn fused_kernels() -> bool {
    FUSED.load(Ordering::Relaxed)
}

/// Whether `x` can take a fused kernel: kernels on, an f32 tensor on flex (plain or autodiff).
fn on_flex_f32<const D: usize>(x: &Tensor<D>) -> bool {
    fused_kernels() && x.dtype() == DType::F32 && matches!(x.device().inner().as_dispatch(), DispatchDevice::Flex(_))
}

fn fused<const D: usize>(x: Tensor<D>, kind: Activation) -> Tensor<D> {
    Tensor::from_dispatch(Dispatch::fused_activation(x.into_dispatch(), kind))
}

/// `act(gn(x))` on an NCHW map as one fused kernel each way, or `None` where the kernel does
/// not apply (kernels off, not flex f32, no affine parameters, or a channel count the groups do
/// not divide), for the caller's composed form.
pub(crate) fn fused_group_norm(gn: &GroupNorm, x: &Tensor<4>, act: Activation) -> Option<Tensor<4>> {
    fused_group_norm_any(gn, x, x.dims()[1], false, act)
}

/// [`fused_group_norm`] on a channels-last `[N, T, C]` map (the UNet's layout).
pub(crate) fn fused_group_norm_channels_last(gn: &GroupNorm, x: &Tensor<3>, act: Activation) -> Option<Tensor<3>> {
    fused_group_norm_any(gn, x, x.dims()[2], true, act)
}

fn fused_group_norm_any<const D: usize>(
    gn: &GroupNorm,
    x: &Tensor<D>,
    c: usize,
    channels_last: bool,
    act: Activation,
) -> Option<Tensor<D>> {
    let (Some(gamma), Some(beta)) = (&gn.gamma, &gn.beta) else { return None };
    if !on_flex_f32(x) || gn.num_groups == 0 || !c.is_multiple_of(gn.num_groups) || gamma.dims() != [c] {
        return None;
    }
    let (y, _, _) = Dispatch::fused_group_norm(
        x.clone().into_dispatch(),
        gamma.val().into_dispatch(),
        beta.val().into_dispatch(),
        gn.num_groups,
        channels_last,
        gn.epsilon,
        act,
    );
    Some(Tensor::from_dispatch(y))
}

/// A depthwise conv (`groups == C_in == C_out`) with explicit `padding` `[top, left, bottom,
/// right]` as one direct kernel each way, or `None` where it does not apply (kernels off, not
/// flex f32, not depthwise, or a kernel larger than the padded map).
pub(crate) fn fused_depthwise(conv: &Conv2d, x: &Tensor<4>, padding: [usize; 4]) -> Option<Tensor<4>> {
    let [n, c, h, w] = x.dims();
    let [kh, kw] = conv.kernel_size;
    let d = conv_geometry::ConvGeometry {
        n,
        c,
        h,
        w,
        kernel: [kh, kw],
        stride: conv.stride,
        dilation: conv.dilation,
        padding,
    };
    if !on_flex_f32(x) || conv.groups != c || conv.weight.dims() != [c, 1, kh, kw] || d.output().is_none() {
        return None;
    }
    let bias = match &conv.bias {
        Some(b) if b.dims() == [c] => b.val(),
        Some(_) => return None,
        None => Tensor::zeros([c], &x.device()),
    };
    let y = Dispatch::fused_depthwise(
        x.clone().into_dispatch(),
        conv.weight.val().into_dispatch(),
        bias.into_dispatch(),
        d,
    );
    Some(Tensor::from_dispatch(y))
}

/// A dense conv (`groups == 1`, no bias) with explicit `padding` `[top, left, bottom, right]`:
/// forward and weight gradient as patch rows and matrix products ([`dense_conv`]), flex's input
/// gradient; `None` where it does not apply (kernels off, not flex f32, grouped, with a
/// bias, or a kernel larger than the padded map).
pub(crate) fn fused_conv2d(conv: &Conv2d, x: &Tensor<4>, padding: [usize; 4]) -> Option<Tensor<4>> {
    let [n, c, h, w] = x.dims();
    let [kh, kw] = conv.kernel_size;
    let g = conv_geometry::ConvGeometry {
        n,
        c,
        h,
        w,
        kernel: [kh, kw],
        stride: conv.stride,
        dilation: conv.dilation,
        padding,
    };
    let [c_out, ..] = conv.weight.dims();
    if !on_flex_f32(x) || conv.groups != 1 || conv.bias.is_some() || conv.weight.dims() != [c_out, c, kh, kw] {
        return None;
    }
    g.output()?;
    let (y, _rows) = Dispatch::fused_conv2d(x.clone().into_dispatch(), conv.weight.val().into_dispatch(), g);
    Some(Tensor::from_dispatch(y))
}

/// SiLU / swish, `x · σ(x)`.
///
/// The composed form is `x / (1 + exp(−x))` (four passes instead of `silu`'s branchy sigmoid);
/// on an autodiff device its exponent is clamped at 80, since a pre-activation below −88 would
/// give `exp(−x) = ∞` and a NaN gradient while changing the value by less than 1e-33.
pub(crate) fn swish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if on_flex_f32(&x) { fused(x, Activation::Swish) } else { composed_swish(x) }
}

/// [`swish`] from Burn ops.
fn composed_swish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let exponent = if x.device().is_autodiff() { x.clone().clamp_min(-80.0).neg() } else { x.clone().neg() };
    x / exponent.exp().add_scalar(1.0)
}

/// Mish, `x · tanh(softplus(x))`.
///
/// The composed form is `x·n/(n + 2)` with `n = eˣ(eˣ + 2)`: the identity
/// `tanh(ln(1 + e)) = ((1+e)² − 1)/((1+e)² + 1)` avoids flex's scalar `tanh` and `log1p`.
/// Clamping its exponent at 20 is exact in f32 (n/(n+2) rounds to 1 there, as torch's softplus
/// threshold gives) and keeps `n` finite, so the backward pass never sees `inf/inf`.
pub(crate) fn mish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if on_flex_f32(&x) { fused(x, Activation::Mish) } else { composed_mish(x) }
}

/// [`mish`] from Burn ops.
fn composed_mish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let e = x.clone().clamp_max(20.0).exp();
    let n = e.clone().add_scalar(2.0).mul(e);
    x.mul(n.clone().div(n.add_scalar(2.0)))
}

#[cfg(test)]
mod tests;
