//! One module type for both image backbones, so `VisionEncoder` is the same type for every preset.

use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor};

use super::efficientnet::{EFFICIENTNET_B0_FEATURES, EfficientNet};
use super::small_cnn::SmallCnn;
use crate::config::BackboneConfig;
use crate::error::{PolicyError, Result};

/// The image backbone chosen by [`BackboneConfig`].
///
/// Burn's derive names enum variants in record paths (`obs_encoder.EfficientNetB0.blocks.0…`);
/// a PyTorch importer should use burn-store's `skip_enum_variants` to get the flat names.
#[derive(Module, Debug)]
#[allow(clippy::large_enum_variant)]
pub enum Backbone {
    /// EfficientNet-B0 with GroupNorm and 224-px static padding (the reference).
    EfficientNetB0(EfficientNet),
    /// The small strided CNN (the `small` preset).
    SmallCnn(SmallCnn),
}

/// Output side of one conv, or `None` when the (padded) input is smaller than the kernel.
fn conv_side(conv: &Conv2d, side: usize, axis: usize) -> Option<usize> {
    let (lo, hi) = match (&conv.padding, axis) {
        (PaddingConfig2d::Explicit(top, _, bottom, _), 0) => (*top, *bottom),
        (PaddingConfig2d::Explicit(_, left, _, right), _) => (*left, *right),
        (PaddingConfig2d::Valid, _) => (0, 0),
        (PaddingConfig2d::Same, _) => return Some(side.div_ceil(conv.stride[axis])),
    };
    let reach = conv.dilation[axis] * (conv.kernel_size[axis] - 1) + 1;
    let padded = side + lo + hi;
    (side > 0 && padded >= reach).then(|| (padded - reach) / conv.stride[axis] + 1)
}

impl Backbone {
    /// Builds the backbone for `in_channels`-channel images (3 for a frame, 6 for
    /// [current ‖ goal]).
    pub fn new(config: &BackboneConfig, in_channels: usize, device: &Device) -> Self {
        match config {
            BackboneConfig::EfficientNetB0 { dropout, drop_connect } => {
                Self::EfficientNetB0(EfficientNet::b0(in_channels, *dropout, *drop_connect, device))
            }
            BackboneConfig::SmallCnn { channels, features_per_group, dropout } => {
                Self::SmallCnn(SmallCnn::new(in_channels, channels, *features_per_group, *dropout, device))
            }
        }
    }

    /// Width of the pooled feature vector (1280 for B0, the last stage width for the small CNN).
    pub fn feature_dim(&self) -> usize {
        match self {
            Self::EfficientNetB0(_) => EFFICIENTNET_B0_FEATURES,
            Self::SmallCnn(cnn) => cnn.feature_dim(),
        }
    }

    /// Number of image channels the backbone expects.
    pub fn in_channels(&self) -> usize {
        match self {
            Self::EfficientNetB0(net) => net.conv_stem.weight.dims()[1],
            Self::SmallCnn(cnn) => cnn.stages.first().map_or(0, |s| s.conv.weight.dims()[1]),
        }
    }

    /// The convs that change the resolution, in order (1×1 stride-1 convs keep it).
    fn resolution_convs(&self) -> Vec<&Conv2d> {
        match self {
            Self::EfficientNetB0(net) => {
                std::iter::once(&net.conv_stem).chain(net.blocks.iter().map(|b| &b.depthwise_conv)).collect()
            }
            Self::SmallCnn(cnn) => cnn.stages.iter().map(|s| &s.conv).collect(),
        }
    }

    /// Refuses an image batch the backbone cannot run: wrong channel count, or too small for
    /// the strided convs (B0 needs at least 32 pixels per side).
    pub fn check_input(&self, op: &'static str, dims: [usize; 4]) -> Result<()> {
        let [n, c, h, w] = dims;
        let fits = |side: usize, axis: usize| {
            self.resolution_convs().into_iter().try_fold(side, |s, conv| conv_side(conv, s, axis)).is_some()
        };
        if n == 0 || c != self.in_channels() || !fits(h, 0) || !fits(w, 1) {
            return Err(PolicyError::Shape {
                op,
                expected: format!("[N >= 1, {}, H, W] with H, W large enough", self.in_channels()),
                got: dims.to_vec(),
            });
        }
        Ok(())
    }

    /// Pooled features (dropout applied in training).
    ///
    /// # Shapes
    ///
    /// - input: `[N, in_channels, H, W]`
    /// - output: `[N, feature_dim]`
    pub fn forward(&self, input: Tensor<4>) -> Tensor<2> {
        match self {
            Self::EfficientNetB0(net) => net.forward(input),
            Self::SmallCnn(cnn) => cnn.forward(input),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // a panic in a test is its failure report
mod tests {
    use super::*;
    use crate::config::PolicyConfig;

    #[test]
    fn refuses_bad_inputs() {
        let dev = Device::flex();
        let b0 = Backbone::new(&PolicyConfig::reference().encoder.backbone, 6, &dev);
        assert_eq!((b0.in_channels(), b0.feature_dim()), (6, 1280));
        assert!(b0.check_input("t", [2, 6, 96, 96]).is_ok());
        assert!(b0.check_input("t", [2, 6, 32, 32]).is_ok());
        assert!(b0.check_input("t", [2, 6, 31, 96]).is_err());
        assert!(b0.check_input("t", [2, 3, 96, 96]).is_err());
        assert!(b0.check_input("t", [0, 6, 96, 96]).is_err());
        let small = Backbone::new(&PolicyConfig::small().encoder.backbone, 3, &dev);
        assert_eq!((small.in_channels(), small.feature_dim()), (3, 128));
        assert!(small.check_input("t", [1, 3, 1, 1]).is_ok());
        assert!(small.check_input("t", [1, 3, 0, 8]).is_err());
        // The smallest accepted B0 input really runs.
        let out = b0.forward(Tensor::zeros([1, 6, 32, 32], &dev));
        assert_eq!(out.dims(), [1, 1280]);
    }
}
