//! The fused kernels as a Burn backend extension: one trait with a flex implementation (the
//! slice kernels of [`elementwise`], [`group_norm`], [`depthwise`] and [`dense_conv`] on the
//! tensors' data) and an autodiff implementation whose backward pass is one fused kernel too,
//! instead of the many recorded ops a composed SiLU, Mish, GroupNorm or depthwise conv leaves
//! for backward. The dense conv keeps flex's input gradient (a transposed conv on gemm).
//!
//! Only flex is routed here (see [`super::on_flex_f32`]); other backends keep the composed
//! forms, which their own kernels run well.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::flex::{FlexTensor, Layout};
use burn::backend::ops::{ConvOptions, FloatTensorOps};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, AutodiffBackend, Backend, Flex, backend_extension};
use burn::tensor::{Bytes, DType, Shape};

use super::Activation;
use super::conv_geometry::ConvGeometry;
use super::dense_conv;
use super::depthwise;
use super::elementwise;
use super::group_norm::{self, Groups};

/// Three tensors: an op's output with the statistics it saves, or three gradients.
type Three<B> = (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>);

#[backend_extension(Flex, Autodiff)]
pub(crate) trait FusedKernels: Backend {
    /// `act(x)`, element-wise.
    fn fused_activation(x: FloatTensor<Self>, kind: Activation) -> FloatTensor<Self>;
    /// `act'(x) · grad`, element-wise.
    fn fused_activation_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>, kind: Activation) -> FloatTensor<Self>;
    /// `act(GroupNorm(x))` with per-channel `gamma`, `beta` on an `[N, C, …]` map, or on an
    /// `[N, …, C]` one when `channels_last`: the output, and the per-(sample, group) mean and
    /// 1/σ (`[N·G]` each) its backward reuses.
    fn fused_group_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        groups: usize,
        channels_last: bool,
        epsilon: f64,
        kind: Activation,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
    /// The gradients `(dx, dγ, dβ)` of [`fused_group_norm`](FusedKernels::fused_group_norm) for
    /// the output gradient `grad`.
    #[allow(clippy::too_many_arguments)]
    fn fused_group_norm_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        inv_std: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        groups: usize,
        channels_last: bool,
        kind: Activation,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
    /// A depthwise conv of the NCHW map `x` (the geometry `d` matches its shape), `weight`
    /// `[C, 1, kh, kw]`, `bias` `[C]`.
    fn fused_depthwise(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        d: ConvGeometry,
    ) -> FloatTensor<Self>;
    /// The gradients `(dx, dweight, dbias)` of [`fused_depthwise`](FusedKernels::fused_depthwise)
    /// for the output gradient `grad`.
    fn fused_depthwise_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        d: ConvGeometry,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
    /// A dense (groups = 1) conv without bias of the NCHW map `x` (the geometry `g` matches its
    /// shape) with `weight` `[C_out, C, kh, kw]`, as the patch rows of [`dense_conv`] and one
    /// batched gemm: the output, and the patch rows `[N·H_out·W_out, C·kh·kw]` the weight
    /// gradient reuses.
    fn fused_conv2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        g: ConvGeometry,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
    /// The weight gradient `[C_out, C, kh, kw]` of [`fused_conv2d`](FusedKernels::fused_conv2d)
    /// from its patch `rows` and the output gradient `grad` `[N, C_out, H_out, W_out]`, as
    /// matrix products ([`dense_conv`]).
    fn fused_conv2d_weight_grad(rows: FloatTensor<Self>, grad: FloatTensor<Self>, g: ConvGeometry)
    -> FloatTensor<Self>;
}

/// Burn's options for the dense conv of geometry `g`.
fn dense_options(g: ConvGeometry) -> ConvOptions<2> {
    let [top, left, bottom, right] = g.padding;
    ConvOptions { stride: g.stride, padding: [(top, bottom), (left, right)], dilation: g.dilation, groups: 1 }
}

/// A contiguous copy of `t` unless it already is contiguous from offset 0.
fn contiguous(t: FlexTensor) -> FlexTensor {
    if t.layout().is_contiguous() && t.layout().start_offset() == 0 { t } else { t.to_contiguous() }
}

/// A new contiguous f32 tensor of `shape` holding `values`.
fn tensor(values: Vec<f32>, shape: Shape) -> FlexTensor {
    FlexTensor::new(Bytes::from_elems(values), Layout::contiguous(shape), DType::F32)
}

/// The grouping of an `[N, C, …]` map, or of an `[N, …, C]` one (the callers in `super` have
/// checked the rank and that `groups` divides `C`).
fn groups_of(x: &FlexTensor, groups: usize, channels_last: bool) -> Groups {
    let dims = x.layout().shape().as_slice();
    let n = dims.first().copied().unwrap_or(0);
    let (c, rest) = match (channels_last, dims.len()) {
        (_, 0 | 1) => (0, &[][..]),
        (false, _) => (dims[1], &dims[2..]),
        (true, d) => (dims[d - 1], &dims[1..d - 1]),
    };
    Groups { n, c, hw: rest.iter().product(), groups: groups.max(1) }
}

/// Evaluates `$body` with the type `$a` bound to the [`Pointwise`](elementwise::Pointwise)
/// activation `kind`, so that each activation gets its own monomorphised kernel.
macro_rules! with_activation {
    ($kind:expr, $a:ident => $body:expr) => {
        match $kind {
            Activation::Identity => {
                type $a = elementwise::Identity;
                $body
            }
            Activation::Swish => {
                type $a = elementwise::Swish;
                $body
            }
            Activation::Mish => {
                type $a = elementwise::Mish;
                $body
            }
        }
    };
}

impl FusedKernels for Flex {
    fn fused_activation(x: FlexTensor, kind: Activation) -> FlexTensor {
        let x = contiguous(x);
        let n = x.layout().num_elements();
        let mut out = vec![0.0f32; n];
        with_activation!(kind, A => elementwise::map::<A>(&x.storage::<f32>()[..n], &mut out));
        tensor(out, x.layout().shape().clone())
    }

    fn fused_activation_backward(x: FlexTensor, grad: FlexTensor, kind: Activation) -> FlexTensor {
        let x = contiguous(x);
        let mut grad = contiguous(grad);
        let n = x.layout().num_elements();
        let xs = &x.storage::<f32>()[..n];
        if let Some(buf) = grad.try_storage_mut::<f32>() {
            with_activation!(kind, A => elementwise::map2_inplace::<A>(xs, &mut buf[..n]));
            return grad;
        }
        let mut out = grad.storage::<f32>()[..n].to_vec();
        with_activation!(kind, A => elementwise::map2_inplace::<A>(xs, &mut out));
        tensor(out, x.layout().shape().clone())
    }

    fn fused_group_norm(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        groups: usize,
        channels_last: bool,
        epsilon: f64,
        kind: Activation,
    ) -> Three<Self> {
        let (x, gamma, beta) = (contiguous(x), contiguous(gamma), contiguous(beta));
        let shape = groups_of(&x, groups, channels_last);
        let mut y = vec![0.0f32; shape.len()];
        let (xs, gs, bs) =
            (&x.storage::<f32>()[..shape.len()], &gamma.storage::<f32>()[..shape.c], &beta.storage::<f32>()[..shape.c]);
        let (mean, inv) = with_activation!(kind, A => group_norm::forward::<A>(shape, channels_last, xs, gs, bs, epsilon as f32, &mut y));
        let stats = Shape::new([shape.slabs()]);
        (tensor(y, x.layout().shape().clone()), tensor(mean, stats.clone()), tensor(inv, stats))
    }

    fn fused_group_norm_backward(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        mean: FlexTensor,
        inv_std: FlexTensor,
        grad: FlexTensor,
        groups: usize,
        channels_last: bool,
        kind: Activation,
    ) -> Three<Self> {
        let (x, gamma, beta) = (contiguous(x), contiguous(gamma), contiguous(beta));
        let (mean, inv_std) = (contiguous(mean), contiguous(inv_std));
        let shape = groups_of(&x, groups, channels_last);
        let len = shape.len();
        let mut grad = contiguous(grad);
        let run = |g: &mut [f32]| {
            let xs = &x.storage::<f32>()[..len];
            let (gs, bs) = (&gamma.storage::<f32>()[..shape.c], &beta.storage::<f32>()[..shape.c]);
            let (ms, is) = (&mean.storage::<f32>()[..shape.slabs()], &inv_std.storage::<f32>()[..shape.slabs()]);
            with_activation!(kind, A => group_norm::backward::<A>(shape, channels_last, xs, gs, bs, ms, is, g))
        };
        let (dx, (dgamma, dbeta)) = match grad.try_storage_mut::<f32>() {
            Some(buf) => {
                let sums = run(&mut buf[..len]);
                (grad, sums)
            }
            None => {
                let mut g = grad.storage::<f32>()[..len].to_vec();
                let sums = run(&mut g);
                (tensor(g, x.layout().shape().clone()), sums)
            }
        };
        let channels = Shape::new([shape.c]);
        (dx, tensor(dgamma, channels.clone()), tensor(dbeta, channels))
    }

    fn fused_depthwise(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, d: ConvGeometry) -> FlexTensor {
        let (x, weight, bias) = (contiguous(x), contiguous(weight), contiguous(bias));
        let [ho, wo] = d.output().unwrap_or([0, 0]);
        let mut y = vec![0.0f32; d.n * d.c * ho * wo];
        let taps = d.kernel[0] * d.kernel[1];
        depthwise::forward(
            d,
            &x.storage::<f32>()[..d.n * d.c * d.h * d.w],
            &weight.storage::<f32>()[..d.c * taps],
            &bias.storage::<f32>()[..d.c],
            &mut y,
        );
        tensor(y, Shape::new([d.n, d.c, ho, wo]))
    }

    fn fused_depthwise_backward(x: FlexTensor, weight: FlexTensor, grad: FlexTensor, d: ConvGeometry) -> Three<Self> {
        let (x, weight, grad) = (contiguous(x), contiguous(weight), contiguous(grad));
        let [ho, wo] = d.output().unwrap_or([0, 0]);
        let taps = d.kernel[0] * d.kernel[1];
        let (dx, dweight, dbias) = depthwise::backward(
            d,
            &x.storage::<f32>()[..d.n * d.c * d.h * d.w],
            &weight.storage::<f32>()[..d.c * taps],
            &grad.storage::<f32>()[..d.n * d.c * ho * wo],
        );
        (
            tensor(dx, Shape::new([d.n, d.c, d.h, d.w])),
            tensor(dweight, Shape::new([d.c, 1, d.kernel[0], d.kernel[1]])),
            tensor(dbias, Shape::new([d.c])),
        )
    }

    fn fused_conv2d(x: FlexTensor, weight: FlexTensor, g: ConvGeometry) -> (FlexTensor, FlexTensor) {
        let x = contiguous(x);
        let [ho, wo] = g.output().unwrap_or([0, 0]);
        let o = weight.layout().shape().as_slice().first().copied().unwrap_or(0);
        let (n, p, k) = (g.n, ho * wo, g.c * g.taps());
        let rows = dense_conv::im2row(g, &x.storage::<f32>()[..n * g.c * g.h * g.w]);
        // yₙ = W [O, K] · rowsₙᵀ [K, P]: one batched gemm whose [N, O, P] result is the NCHW map.
        let weight = Self::float_reshape(weight, Shape::new([1, o, k]));
        let rows = tensor(rows, Shape::new([n, p, k]));
        let y = Self::float_matmul(weight, Self::float_swap_dims(rows.clone(), 1, 2));
        (Self::float_reshape(y, Shape::new([n, o, ho, wo])), rows)
    }

    fn fused_conv2d_weight_grad(rows: FlexTensor, grad: FlexTensor, g: ConvGeometry) -> FlexTensor {
        let grad = contiguous(grad);
        let [ho, wo] = g.output().unwrap_or([0, 0]);
        let o = grad.layout().shape().as_slice().get(1).copied().unwrap_or(0);
        let (n, p, k) = (g.n, ho * wo, g.c * g.taps());
        let weight_shape = Shape::new([o, g.c, g.kernel[0], g.kernel[1]]);
        if k <= p {
            // Per sample [O, P]·[P, K] (one batched gemm), then the N products summed.
            let grad = Self::float_reshape(grad, Shape::new([n, o, p]));
            let products = contiguous(Self::float_matmul(grad, Self::float_reshape(rows, Shape::new([n, p, k]))));
            tensor(dense_conv::sum_over_batch(&products.storage::<f32>()[..n * o * k], o * k), weight_shape)
        } else {
            let major = dense_conv::channels_major(&grad.storage::<f32>()[..n * o * p], n, o, p);
            let product = Self::float_matmul(
                tensor(major, Shape::new([o, n * p])),
                Self::float_reshape(rows, Shape::new([n * p, k])),
            );
            Self::float_reshape(product, weight_shape)
        }
    }
}

/// The activation's backward step: the saved input and the activation code.
#[derive(Debug)]
struct FusedActivationBackward;

impl<B: Backend + FusedKernels> Backward<B, 1> for FusedActivationBackward {
    type State = (FloatTensor<B>, Activation);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (x, kind) = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |grad| B::fused_activation_backward(x, grad, kind));
    }
}

/// GroupNorm's backward step: the inputs, the statistics, the grouping and the activation.
#[derive(Debug)]
struct FusedGroupNormBackward;

/// What [`FusedGroupNormBackward`] keeps: `x, γ, β, mean, 1/σ, (groups, channels last,
/// activation code)`.
type GroupNormState<B> =
    (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>, FloatTensor<B>, FloatTensor<B>, (usize, bool, Activation));

impl<B: Backend + FusedKernels> Backward<B, 3> for FusedGroupNormBackward {
    type State = GroupNormState<B>;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (x, gamma, beta, mean, inv_std, (groups, channels_last, kind)) = ops.state;
        let grad = grads.consume::<B>(&ops.node);
        let (dx, dgamma, dbeta) =
            B::fused_group_norm_backward(x, gamma, beta, mean, inv_std, grad, groups, channels_last, kind);
        let [px, pgamma, pbeta] = ops.parents;
        for (parent, g) in [(px, dx), (pgamma, dgamma), (pbeta, dbeta)] {
            if let Some(node) = parent {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

/// The depthwise conv's backward step: the input, the weights and the geometry.
#[derive(Debug)]
struct FusedDepthwiseBackward;

impl<B: Backend + FusedKernels> Backward<B, 3> for FusedDepthwiseBackward {
    type State = (FloatTensor<B>, FloatTensor<B>, ConvGeometry);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (x, weight, d) = ops.state;
        let grad = grads.consume::<B>(&ops.node);
        let (dx, dweight, dbias) = B::fused_depthwise_backward(x, weight, grad, d);
        let [px, pweight, pbias] = ops.parents;
        for (parent, g) in [(px, dx), (pweight, dweight), (pbias, dbias)] {
            if let Some(node) = parent {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

/// The dense conv's backward step: the input, the weights, the forward's patch rows and the
/// geometry. The input gradient is Burn's (flex runs it as a transposed conv on gemm), the
/// weight gradient [`dense_conv`]'s.
#[derive(Debug)]
struct FusedConv2dBackward;

impl<B: Backend + FusedKernels> Backward<B, 2> for FusedConv2dBackward {
    type State = (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>, ConvGeometry);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (x, weight, rows, g) = ops.state;
        let grad = grads.consume::<B>(&ops.node);
        let [px, pweight] = ops.parents;
        if let Some(node) = px {
            grads.register::<B>(node.id, B::conv2d_x_backward(x, weight, grad.clone(), dense_options(g)));
        }
        if let Some(node) = pweight {
            grads.register::<B>(node.id, B::fused_conv2d_weight_grad(rows, grad, g));
        }
    }
}

impl<B: Backend + FusedKernels, C: CheckpointStrategy> FusedKernels for Autodiff<B, C> {
    fn fused_activation(x: FloatTensor<Self>, kind: Activation) -> FloatTensor<Self> {
        // Compute-bound: the backward keeps the input rather than recomputing anything.
        match FusedActivationBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let input = x.into_primitive();
                let state = (input.clone(), kind);
                prep.finish(state, B::fused_activation(input, kind))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::fused_activation(x.into_primitive(), kind)),
        }
    }

    fn fused_activation_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>, kind: Activation) -> FloatTensor<Self> {
        // Not differentiated again (no second-order use in the policy): a constant result.
        Self::from_inner(B::fused_activation_backward(x.into_primitive(), grad.into_primitive(), kind))
    }

    fn fused_group_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        groups: usize,
        channels_last: bool,
        epsilon: f64,
        kind: Activation,
    ) -> Three<Self> {
        let prep = FusedGroupNormBackward.prepare::<C>([x.node(), gamma.node(), beta.node()]).compute_bound();
        let (x, gamma, beta) = (x.into_primitive(), gamma.into_primitive(), beta.into_primitive());
        match prep.stateful() {
            OpsKind::Tracked(prep) => {
                let (y, mean, inv) =
                    B::fused_group_norm(x.clone(), gamma.clone(), beta.clone(), groups, channels_last, epsilon, kind);
                let state = (x, gamma, beta, mean.clone(), inv.clone(), (groups, channels_last, kind));
                (prep.finish(state, y), Self::from_inner(mean), Self::from_inner(inv))
            }
            OpsKind::UnTracked(prep) => {
                let (y, mean, inv) = B::fused_group_norm(x, gamma, beta, groups, channels_last, epsilon, kind);
                (prep.finish(y), Self::from_inner(mean), Self::from_inner(inv))
            }
        }
    }

    fn fused_group_norm_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        inv_std: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        groups: usize,
        channels_last: bool,
        kind: Activation,
    ) -> Three<Self> {
        // A constant result, as the activation's backward above.
        let (dx, dgamma, dbeta) = B::fused_group_norm_backward(
            x.into_primitive(),
            gamma.into_primitive(),
            beta.into_primitive(),
            mean.into_primitive(),
            inv_std.into_primitive(),
            grad.into_primitive(),
            groups,
            channels_last,
            kind,
        );
        (Self::from_inner(dx), Self::from_inner(dgamma), Self::from_inner(dbeta))
    }

    fn fused_depthwise(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        d: ConvGeometry,
    ) -> FloatTensor<Self> {
        let prep = FusedDepthwiseBackward.prepare::<C>([x.node(), weight.node(), bias.node()]).compute_bound();
        let (x, weight, bias) = (x.into_primitive(), weight.into_primitive(), bias.into_primitive());
        match prep.stateful() {
            OpsKind::Tracked(prep) => {
                let y = B::fused_depthwise(x.clone(), weight.clone(), bias, d);
                prep.finish((x, weight, d), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::fused_depthwise(x, weight, bias, d)),
        }
    }

    fn fused_depthwise_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        d: ConvGeometry,
    ) -> Three<Self> {
        let (dx, dweight, dbias) =
            B::fused_depthwise_backward(x.into_primitive(), weight.into_primitive(), grad.into_primitive(), d);
        (Self::from_inner(dx), Self::from_inner(dweight), Self::from_inner(dbias))
    }

    fn fused_conv2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        g: ConvGeometry,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        // The patch rows are kept for the weight gradient rather than unrolled again: one pass
        // over the largest buffer of the op saved, for its memory until the backward pass.
        let prep = FusedConv2dBackward.prepare::<C>([x.node(), weight.node()]).compute_bound();
        let (x, weight) = (x.into_primitive(), weight.into_primitive());
        match prep.stateful() {
            OpsKind::Tracked(prep) => {
                let (y, rows) = B::fused_conv2d(x.clone(), weight.clone(), g);
                (prep.finish((x, weight, rows.clone(), g), y), Self::from_inner(rows))
            }
            OpsKind::UnTracked(prep) => {
                let (y, rows) = B::fused_conv2d(x, weight, g);
                (prep.finish(y), Self::from_inner(rows))
            }
        }
    }

    fn fused_conv2d_weight_grad(
        rows: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        g: ConvGeometry,
    ) -> FloatTensor<Self> {
        Self::from_inner(B::fused_conv2d_weight_grad(rows.into_primitive(), grad.into_primitive(), g))
    }
}
