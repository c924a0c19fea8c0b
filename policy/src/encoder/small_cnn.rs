//! The small strided CNN of the `small` preset: cheap enough to train on a CPU, with the same
//! interface as EfficientNet-B0 (one pooled feature vector per image).

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Dropout, DropoutConfig, GroupNorm, GroupNormConfig, PaddingConfig2d};
use burn::tensor::module::adaptive_avg_pool2d;
use burn::tensor::{Device, Tensor};

use super::ops::{dense_conv, group_norm_then};
use crate::dropout::dropout;
use crate::kernels::Activation;

/// One stage: Conv 3×3 stride 2 (padding 1) → GroupNorm → SiLU.
#[derive(Module, Debug)]
pub struct SmallCnnStage {
    /// The strided conv. No bias: the GroupNorm right after it would cancel one.
    pub conv: Conv2d,
    /// GroupNorm with `features_per_group` channels per group.
    pub norm: GroupNorm,
}

/// A stack of [`SmallCnnStage`]s, global average pool and dropout.
#[derive(Module, Debug)]
pub struct SmallCnn {
    /// The stages, in order; each halves the resolution (rounded up).
    pub stages: Vec<SmallCnnStage>,
    /// Dropout on the pooled features (training only).
    pub dropout: Dropout,
}

impl SmallCnn {
    /// Builds the CNN for `in_channels`-channel images. `channels` must be non-empty and every
    /// width a positive multiple of `features_per_group` (`EncoderConfig::validate` checks this).
    pub fn new(
        in_channels: usize,
        channels: &[usize],
        features_per_group: usize,
        dropout: f64,
        device: &Device,
    ) -> Self {
        let mut c_in = in_channels;
        let stages = channels
            .iter()
            .map(|&c_out| {
                let conv = Conv2dConfig::new([c_in, c_out], [3, 3])
                    .with_stride([2, 2])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .with_bias(false)
                    .init(device);
                c_in = c_out;
                let norm =
                    GroupNormConfig::new(c_out / features_per_group.max(1), c_out).with_epsilon(1e-5).init(device);
                SmallCnnStage { conv, norm }
            })
            .collect();
        Self { stages, dropout: DropoutConfig::new(dropout).init() }
    }

    /// Width of the pooled feature vector: the last stage's channel count.
    pub fn feature_dim(&self) -> usize {
        self.stages.last().map_or(0, |stage| stage.conv.weight.dims()[0])
    }

    /// Pooled features.
    ///
    /// # Shapes
    ///
    /// - input: `[N, in_channels, H, W]`
    /// - output: `[N, feature_dim]`
    pub fn forward(&self, input: Tensor<4>) -> Tensor<2> {
        let mut x = input;
        for stage in &self.stages {
            let y = dense_conv(&stage.conv, x);
            x = group_norm_then(&stage.norm, y, Activation::Swish);
        }
        let pooled = adaptive_avg_pool2d(x, [1, 1]);
        let [n, c, _, _] = pooled.dims();
        dropout(&self.dropout, pooled.reshape([n, c]))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // a panic in a test is its failure report
mod tests {
    use super::*;

    #[test]
    fn shapes_and_parameter_count() {
        let dev = Device::flex();
        let cnn = SmallCnn::new(3, &[16, 32, 64, 128], 8, 0.1, &dev);
        assert_eq!(cnn.feature_dim(), 128);
        // Convs 3·16·9 + 16·32·9 + 32·64·9 + 64·128·9 plus GroupNorm affines 2·(16+32+64+128).
        assert_eq!(cnn.num_params(), 97_200 + 480);
        assert_eq!(cnn.stages[2].norm.num_groups, 8);
        let out = cnn.forward(Tensor::ones([2, 3, 96, 96], &dev));
        assert_eq!(out.dims(), [2, 128]);
        // 96 → 48 → 24 → 12 → 6: check one intermediate map as well.
        let first = cnn.stages[0].conv.forward(Tensor::ones([1, 3, 96, 96], &dev));
        assert_eq!(first.dims(), [1, 16, 48, 48]);
    }

    #[test]
    fn dropout_only_on_autodiff() {
        let cnn = SmallCnn::new(3, &[8], 8, 0.5, &Device::flex());
        let x = Tensor::<4>::ones([4, 3, 8, 8], &Device::flex());
        let a = cnn.forward(x.clone()).to_data();
        assert_eq!(a, cnn.forward(x).to_data());
        let train = Device::flex().autodiff();
        let cnn = cnn.train();
        train.seed(3);
        let x = Tensor::<4>::random([4, 3, 8, 8], burn::tensor::Distribution::Default, &train);
        let y = cnn.forward(x.clone()).try_to_vec_as::<f32>().unwrap();
        let z = cnn.forward(x).try_to_vec_as::<f32>().unwrap();
        assert_ne!(y, z);
    }
}
