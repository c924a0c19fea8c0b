//! EfficientNet-B0 as `efficientnet_pytorch` 0.7.1 builds it, with every BatchNorm replaced by
//! `GroupNorm(C/16, C)` (spec §2.1).
//!
//! Field names follow the PyTorch state dict without the leading underscores
//! (`_blocks.3._depthwise_conv.weight` ↔ `blocks.3.depthwise_conv.weight`; the GroupNorms keep
//! the BatchNorm names `bn0/bn1/bn2`). The unused classifier `_fc` is left out.

use burn::module::{Flag, Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Dropout, DropoutConfig, GroupNorm, GroupNormConfig, PaddingConfig2d};
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Distribution, Tensor};

use super::ops::{conv1x1, dense_conv, depthwise, global_mean, group_norm_then, pointwise_pooled};
use crate::dropout::dropout;
use crate::kernels::{Activation, swish};

/// The resolution `efficientnet_pytorch` precomputes its "static same" padding for, whatever the
/// real input size is. Reproducing this (not true same padding) is what makes imported weights
/// see the same pixels.
const PADDING_IMAGE_SIZE: usize = 224;

/// Width of the final feature map and of the pooled feature vector.
pub const EFFICIENTNET_B0_FEATURES: usize = 1280;

/// B0's 16 MBConv blocks: (kernel, stride, expand ratio, in channels, out channels).
const B0_BLOCKS: [(usize, usize, usize, usize, usize); 16] = [
    (3, 1, 1, 32, 16),
    (3, 2, 6, 16, 24),
    (3, 1, 6, 24, 24),
    (5, 2, 6, 24, 40),
    (5, 1, 6, 40, 40),
    (3, 2, 6, 40, 80),
    (3, 1, 6, 80, 80),
    (3, 1, 6, 80, 80),
    (5, 1, 6, 80, 112),
    (5, 1, 6, 112, 112),
    (5, 1, 6, 112, 112),
    (5, 2, 6, 112, 192),
    (5, 1, 6, 192, 192),
    (5, 1, 6, 192, 192),
    (5, 1, 6, 192, 192),
    (3, 1, 6, 192, 320),
];

/// TF "same" padding for a `k`×`k`, stride-`s` conv on an `image`-pixel input, as
/// `Conv2dStaticSamePadding` computes it once at construction (extra pixel at the bottom/right).
fn static_same_padding(k: usize, s: usize, image: usize) -> PaddingConfig2d {
    let out = image.div_ceil(s);
    let total = ((out - 1) * s + k).saturating_sub(image);
    let (lo, hi) = (total / 2, total - total / 2);
    if total == 0 { PaddingConfig2d::Valid } else { PaddingConfig2d::Explicit(lo, lo, hi, hi) }
}

fn conv(c_in: usize, c_out: usize, k: usize, s: usize, image: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [k, k])
        .with_stride([s, s])
        .with_padding(static_same_padding(k, s, image))
        .with_bias(false)
        .init(device)
}

/// The reference's norm: GroupNorm with 16 channels per group, eps 1e-5, affine.
fn new_group_norm(channels: usize, device: &Device) -> GroupNorm {
    GroupNormConfig::new(channels / 16, channels).with_epsilon(1e-5).init(device)
}

/// Stochastic depth on a residual branch: each sample's branch is zeroed with probability `prob`
/// and the survivors are scaled by `1/keep`, i.e. `x/keep * floor(keep + U[0,1))`.
///
/// Active under the same rule as Burn's `Dropout`: the `training` flag is set *and* the input
/// lives on an autodiff device. Inference on a plain device is deterministic.
#[derive(Module, Debug)]
pub struct DropConnect {
    /// Probability of dropping a sample's branch.
    pub prob: f64,
    /// Cleared by `freeze`, like `Dropout::training`.
    pub training: Param<Flag>,
}

impl DropConnect {
    /// A drop-connect layer with drop probability `prob`.
    pub fn new(prob: f64) -> Self {
        Self { prob, training: Param::from_bool(true) }
    }

    /// Applies drop-connect (training only).
    ///
    /// # Shapes
    ///
    /// - input: `[B, C, H, W]`
    /// - output: `[B, C, H, W]`
    pub fn forward(&self, input: Tensor<4>) -> Tensor<4> {
        let device = input.device();
        if !self.training.is_enabled() || !device.is_autodiff() || self.prob == 0.0 {
            return input;
        }
        let keep = 1.0 - self.prob;
        let [batch, ..] = input.dims();
        let mask =
            Tensor::<4>::random([batch, 1, 1, 1], Distribution::Uniform(0.0, 1.0), &device).add_scalar(keep).floor();
        input * mask.div_scalar(keep)
    }
}

/// One mobile inverted bottleneck: 1×1 expand → depthwise k×k → squeeze-excite → 1×1 project,
/// with an identity shortcut when the shape is preserved.
#[derive(Module, Debug)]
pub struct MbConv {
    /// 1×1 expansion conv (absent when the expand ratio is 1).
    pub expand_conv: Option<Conv2d>,
    /// Norm after the expansion (absent with it).
    pub bn0: Option<GroupNorm>,
    /// Depthwise k×k conv carrying the block's stride and its static padding.
    pub depthwise_conv: Conv2d,
    /// Norm after the depthwise conv.
    pub bn1: GroupNorm,
    /// Squeeze-excite reduction (1×1 conv with bias, to `max(1, in/4)` channels).
    pub se_reduce: Conv2d,
    /// Squeeze-excite expansion back to the block's mid width.
    pub se_expand: Conv2d,
    /// 1×1 projection to the output width (no activation).
    pub project_conv: Conv2d,
    /// Norm after the projection.
    pub bn2: GroupNorm,
    /// Stochastic depth on the residual branch.
    pub drop_connect: DropConnect,
    /// Whether the identity shortcut applies (stride 1 and in == out).
    pub residual: bool,
}

impl MbConv {
    fn new(
        (k, s, e, c_in, c_out): (usize, usize, usize, usize, usize),
        image: usize,
        drop_connect: f64,
        device: &Device,
    ) -> Self {
        let mid = c_in * e;
        let squeezed = (c_in / 4).max(1);
        let (expand_conv, bn0) = if e == 1 {
            (None, None)
        } else {
            let conv = conv(c_in, mid, 1, 1, image, device);
            (Some(conv), Some(new_group_norm(mid, device)))
        };
        let depthwise_conv = Conv2dConfig::new([mid, mid], [k, k])
            .with_stride([s, s])
            .with_groups(mid)
            .with_padding(static_same_padding(k, s, image))
            .with_bias(false)
            .init(device);
        // The squeeze-excite convs run on a 1×1 map, where padding cannot matter.
        let se = |a: usize, b: usize| Conv2dConfig::new([a, b], [1, 1]).init(device);
        Self {
            expand_conv,
            bn0,
            depthwise_conv,
            bn1: new_group_norm(mid, device),
            se_reduce: se(mid, squeezed),
            se_expand: se(squeezed, mid),
            project_conv: conv(mid, c_out, 1, 1, image.div_ceil(s), device),
            bn2: new_group_norm(c_out, device),
            drop_connect: DropConnect::new(drop_connect),
            residual: s == 1 && c_in == c_out,
        }
    }

    /// Applies the block.
    ///
    /// # Shapes
    ///
    /// - input: `[N, C_in, H, W]`
    /// - output: `[N, C_out, H', W']`, `H' = ⌊H/2⌋` for stride 2 (the 224-px padding), else `H`
    pub fn forward(&self, input: Tensor<4>) -> Tensor<4> {
        let shortcut = self.residual.then(|| input.clone());
        let mut x = input;
        if let (Some(conv), Some(bn)) = (&self.expand_conv, &self.bn0) {
            x = group_norm_then(bn, conv1x1(conv, x), Activation::Swish);
        }
        x = group_norm_then(&self.bn1, depthwise(&self.depthwise_conv, x), Activation::Swish);
        let [n, mid, _, _] = x.dims();
        let excite =
            pointwise_pooled(&self.se_expand, swish(pointwise_pooled(&self.se_reduce, global_mean(x.clone()))));
        x = x * sigmoid(excite).reshape([n, mid, 1, 1]);
        x = group_norm_then(&self.bn2, conv1x1(&self.project_conv, x), Activation::Identity);
        match shortcut {
            Some(input) => self.drop_connect.forward(x) + input,
            None => x,
        }
    }
}

/// EfficientNet-B0 feature extractor: stem, 16 MBConv blocks, 1×1 head conv, global average
/// pool and dropout, giving one 1280-wide vector per image.
#[derive(Module, Debug)]
pub struct EfficientNet {
    /// 3×3 stride-2 stem conv (`in_channels` → 32).
    pub conv_stem: Conv2d,
    /// Norm after the stem.
    pub bn0: GroupNorm,
    /// The 16 MBConv blocks, in order.
    pub blocks: Vec<MbConv>,
    /// 1×1 head conv 320 → 1280.
    pub conv_head: Conv2d,
    /// Norm after the head conv.
    pub bn1: GroupNorm,
    /// Dropout after pooling (training only).
    pub dropout: Dropout,
}

impl EfficientNet {
    /// B0 for `in_channels`-channel images, with pooled-feature `dropout` and maximum
    /// `drop_connect` rate (block `i` uses `drop_connect · i / 16`).
    pub fn b0(in_channels: usize, dropout: f64, drop_connect: f64, device: &Device) -> Self {
        let mut image = PADDING_IMAGE_SIZE;
        let conv_stem = conv(in_channels, 32, 3, 2, image, device);
        image = image.div_ceil(2);
        let n = B0_BLOCKS.len();
        let mut blocks = Vec::with_capacity(n);
        for (idx, args) in B0_BLOCKS.into_iter().enumerate() {
            let rate = drop_connect * idx as f64 / n as f64;
            blocks.push(MbConv::new(args, image, rate, device));
            image = image.div_ceil(args.1);
        }
        Self {
            conv_stem,
            bn0: new_group_norm(32, device),
            blocks,
            conv_head: conv(320, EFFICIENTNET_B0_FEATURES, 1, 1, image, device),
            bn1: new_group_norm(EFFICIENTNET_B0_FEATURES, device),
            dropout: DropoutConfig::new(dropout).init(),
        }
    }

    /// The final feature map (`extract_features` in the reference).
    ///
    /// # Shapes
    ///
    /// - input: `[N, in_channels, H, W]`
    /// - output: `[N, 1280, H', W']`, five halvings `n → ⌊n/2⌋` (3×3 for 96×96)
    pub fn forward_features(&self, input: Tensor<4>) -> Tensor<4> {
        let mut x = group_norm_then(&self.bn0, dense_conv(&self.conv_stem, input), Activation::Swish);
        for block in &self.blocks {
            x = block.forward(x);
        }
        group_norm_then(&self.bn1, conv1x1(&self.conv_head, x), Activation::Swish)
    }

    /// Pooled features: `forward_features`, global average pool, flatten, dropout.
    ///
    /// # Shapes
    ///
    /// - input: `[N, in_channels, H, W]`
    /// - output: `[N, 1280]`
    pub fn forward(&self, input: Tensor<4>) -> Tensor<2> {
        dropout(&self.dropout, global_mean(self.forward_features(input)))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // a panic in a test is its failure report
mod tests {
    use super::*;
    use burn::tensor::TensorData;
    use burn::tensor::activation::silu;

    #[test]
    fn parameter_counts_match_the_reference() {
        let dev = Device::flex();
        // Spec §2.5: registered minus the unused `_fc` (1,281,000).
        assert_eq!(EfficientNet::b0(3, 0.2, 0.2, &dev).num_params(), 4_007_548);
        assert_eq!(EfficientNet::b0(6, 0.2, 0.2, &dev).num_params(), 4_008_412);
    }

    #[test]
    fn static_padding_is_the_one_precomputed_for_224() {
        use PaddingConfig2d::{Explicit, Valid};
        assert_eq!(static_same_padding(3, 2, 224), Explicit(0, 0, 1, 1));
        assert_eq!(static_same_padding(5, 2, 56), Explicit(1, 1, 2, 2));
        assert_eq!(static_same_padding(3, 1, 112), Explicit(1, 1, 1, 1));
        assert_eq!(static_same_padding(5, 1, 14), Explicit(2, 2, 2, 2));
        assert_eq!(static_same_padding(1, 1, 7), Valid);
        let net = EfficientNet::b0(3, 0.0, 0.0, &Device::flex());
        assert_eq!(net.conv_stem.padding, Explicit(0, 0, 1, 1));
        for (block, (k, s, ..)) in net.blocks.iter().zip(B0_BLOCKS) {
            let want = match (k, s) {
                (3, 2) => Explicit(0, 0, 1, 1),
                (5, 2) => Explicit(1, 1, 2, 2),
                _ => Explicit(k / 2, k / 2, k / 2, k / 2),
            };
            assert_eq!(block.depthwise_conv.padding, want);
            assert_eq!(block.project_conv.padding, Valid);
        }
    }

    /// A stride-2 conv with the static padding equals a valid conv over the input zero-padded by
    /// hand (`pad_lo` top/left, `pad_hi` bottom/right), computed here on the host.
    fn check_strided_conv(k: usize, image: usize, pad_lo: usize, pad_hi: usize) {
        let dev = Device::flex();
        let n = 7;
        let layer = conv(1, 1, k, 2, image, &dev);
        let x: Vec<f32> = (0..n * n).map(|i| ((i * 37 % 11) as f32) - 5.0).collect();
        let input = Tensor::<4>::from_data(TensorData::new(x.clone(), [1, 1, n, n]), &dev);
        let got = layer.forward(input);
        let w = layer.weight.val().try_to_vec_as::<f32>().unwrap();
        let padded = n + pad_lo + pad_hi;
        let out = (padded - k) / 2 + 1;
        assert_eq!(got.dims(), [1, 1, out, out]);
        let got = got.try_to_vec_as::<f32>().unwrap();
        let at = |r: usize, c: usize| -> f32 {
            let (r, c) = (r as isize - pad_lo as isize, c as isize - pad_lo as isize);
            let inside = (0..n as isize).contains(&r) && (0..n as isize).contains(&c);
            if inside { x[r as usize * n + c as usize] } else { 0.0 }
        };
        for i in 0..out {
            for j in 0..out {
                let mut want = 0.0;
                for a in 0..k {
                    for b in 0..k {
                        want += w[a * k + b] * at(2 * i + a, 2 * j + b);
                    }
                }
                assert!((got[i * out + j] - want).abs() < 1e-4, "k{k} ({i},{j})");
            }
        }
    }

    #[test]
    fn strided_convs_pad_bottom_right() {
        check_strided_conv(3, 224, 0, 1);
        check_strided_conv(5, 56, 1, 2);
    }

    #[test]
    fn spatial_sizes_for_96px() {
        let dev = Device::flex();
        let net = EfficientNet::b0(3, 0.0, 0.0, &dev);
        let mut x = silu(net.bn0.forward(net.conv_stem.forward(Tensor::zeros([1, 3, 96, 96], &dev))));
        assert_eq!(x.dims(), [1, 32, 48, 48]);
        // Last block of each group and the side length after it.
        let ends = [(0, 48), (2, 24), (4, 12), (7, 6), (10, 6), (14, 3), (15, 3)];
        let mut sizes = Vec::new();
        for (i, block) in net.blocks.iter().enumerate() {
            x = block.forward(x);
            if let Some((_, side)) = ends.iter().find(|(end, _)| *end == i) {
                assert_eq!(x.dims()[2..], [*side, *side], "after block {i}");
                sizes.push(x.dims()[2]);
            }
        }
        assert_eq!(sizes, [48, 24, 12, 6, 6, 3, 3]);
        let features = silu(net.bn1.forward(net.conv_head.forward(x)));
        assert_eq!(features.dims(), [1, 1280, 3, 3]);
    }

    #[test]
    fn drop_connect_only_on_autodiff_in_training() {
        let plain = Device::flex();
        let x = Tensor::<4>::ones([64, 2, 1, 1], &plain);
        let dc = DropConnect::new(0.5);
        assert_eq!(dc.forward(x.clone()).to_data(), x.to_data());

        let train = Device::flex().autodiff();
        train.seed(7);
        let y = dc.forward(Tensor::<4>::ones([64, 2, 1, 1], &train));
        let v = y.try_to_vec_as::<f32>().unwrap();
        // Whole samples are dropped or scaled by 1/keep = 2.
        assert!(v.iter().all(|a| *a == 0.0 || *a == 2.0));
        assert!(v.chunks(2).all(|s| s[0] == s[1]));
        let kept = v.iter().filter(|a| **a == 2.0).count();
        assert!(kept > 20 && kept < 108, "kept {kept} of 128");

        let frozen = DropConnect::new(0.5).valid();
        let z = frozen.forward(Tensor::<4>::ones([8, 2, 1, 1], &train));
        assert!(z.try_to_vec_as::<f32>().unwrap().iter().all(|a| *a == 1.0));
    }
}
