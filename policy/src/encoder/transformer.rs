//! The token-fusion transformer: `nn.TransformerEncoder` of pre-LN `TransformerEncoderLayer`s
//! (GELU, batch-first, no final LayerNorm), written out so that every tensor maps one-to-one onto
//! the PyTorch state dict (`layers.N.self_attn.in_proj_weight` ↔ `layers.N.self_attn.in_proj.weight`,
//! transposed, since Burn's `Linear` stores `[in, out]`).
//!
//! Burn's own `TransformerEncoder` keeps separate q/k/v projections and masks with −1e4 instead
//! of −∞, so it is not used here.

use burn::module::Module;
use burn::nn::{Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{gelu, softmax};
use burn::tensor::{Bool, Device, Tensor};

use crate::dropout::dropout;

/// Multi-head self-attention with the packed input projection of `nn.MultiheadAttention`.
#[derive(Module, Debug)]
pub struct SelfAttention {
    /// Packed projection `d → 3d`; output columns are `[q | k | v]` like the rows of
    /// `in_proj_weight`.
    pub in_proj: Linear,
    /// Output projection `d → d`.
    pub out_proj: Linear,
    /// Dropout on the attention probabilities (training only).
    pub dropout: Dropout,
    /// Number of heads; the head width is `d / num_heads`.
    pub num_heads: usize,
}

impl SelfAttention {
    /// Attention of every token over the keys not masked out.
    ///
    /// # Shapes
    ///
    /// - input: `[B, S, d]`
    /// - key_mask: `[B, 1, 1, S]`, `true` = that key cannot be attended to (never all of a row)
    /// - output: `[B, S, d]`
    pub fn forward(&self, input: Tensor<3>, key_mask: Option<&Tensor<4, Bool>>) -> Tensor<3> {
        let [b, s, d] = input.dims();
        let h = self.num_heads;
        let head = d / h;
        let qkv = self.in_proj.forward(input);
        let split = |i: usize| qkv.clone().narrow(2, i * d, d).reshape([b, s, h, head]).swap_dims(1, 2);
        let (q, k, v) = (split(0), split(1), split(2));
        let mut scores = q.mul_scalar(1.0 / (head as f64).sqrt()).matmul(k.swap_dims(2, 3));
        if let Some(mask) = key_mask {
            // −∞ (as PyTorch does) gives masked keys an exact zero weight, so a masked token's
            // content cannot leak into the others, not even by rounding.
            scores = scores.mask_fill(mask.clone(), f32::NEG_INFINITY);
        }
        let weights = dropout(&self.dropout, softmax(scores, 3));
        let context = weights.matmul(v).swap_dims(1, 2).reshape([b, s, d]);
        self.out_proj.forward(context)
    }
}

/// One pre-LN layer:
/// `x += Drop(MHA(LN1 x))`, then `x += Drop(W2 · Drop(gelu(W1 · LN2 x)))`.
#[derive(Module, Debug)]
pub struct TransformerLayer {
    /// Self-attention block.
    pub self_attn: SelfAttention,
    /// Feed-forward expansion `d → ff`.
    pub linear1: Linear,
    /// Feed-forward contraction `ff → d`.
    pub linear2: Linear,
    /// LayerNorm before the attention.
    pub norm1: LayerNorm,
    /// LayerNorm before the feed-forward block.
    pub norm2: LayerNorm,
    /// Dropout inside the feed-forward block (after the GELU).
    pub dropout: Dropout,
    /// Dropout on the attention branch.
    pub dropout1: Dropout,
    /// Dropout on the feed-forward branch.
    pub dropout2: Dropout,
}

impl TransformerLayer {
    /// A layer of width `d_model` with `num_heads` heads, feed-forward width `d_ff` and
    /// `dropout` everywhere PyTorch puts it.
    pub fn new(d_model: usize, num_heads: usize, d_ff: usize, dropout: f64, device: &Device) -> Self {
        let linear = |i: usize, o: usize| LinearConfig::new(i, o).init(device);
        let norm = || LayerNormConfig::new(d_model).with_epsilon(1e-5).init(device);
        let drop = || DropoutConfig::new(dropout).init();
        Self {
            self_attn: SelfAttention {
                in_proj: linear(d_model, 3 * d_model),
                out_proj: linear(d_model, d_model),
                dropout: drop(),
                num_heads,
            },
            linear1: linear(d_model, d_ff),
            linear2: linear(d_ff, d_model),
            norm1: norm(),
            norm2: norm(),
            dropout: drop(),
            dropout1: drop(),
            dropout2: drop(),
        }
    }

    /// Applies the layer.
    ///
    /// # Shapes
    ///
    /// - input: `[B, S, d]`
    /// - key_mask: `[B, 1, 1, S]`, `true` = masked key
    /// - output: `[B, S, d]`
    pub fn forward(&self, input: Tensor<3>, key_mask: Option<&Tensor<4, Bool>>) -> Tensor<3> {
        let attn = self.self_attn.forward(self.norm1.forward(input.clone()), key_mask);
        let x = input + dropout(&self.dropout1, attn);
        let ff = gelu(self.linear1.forward(self.norm2.forward(x.clone())));
        let ff = self.linear2.forward(dropout(&self.dropout, ff));
        x + dropout(&self.dropout2, ff)
    }
}

/// The stack of layers (`sa_encoder` in the reference), without a final LayerNorm.
#[derive(Module, Debug)]
pub struct TransformerEncoder {
    /// The layers, applied in order.
    pub layers: Vec<TransformerLayer>,
}

impl TransformerEncoder {
    /// `num_layers` identical-shape layers (independently initialised).
    pub fn new(
        num_layers: usize,
        d_model: usize,
        num_heads: usize,
        d_ff: usize,
        dropout: f64,
        device: &Device,
    ) -> Self {
        let layers =
            (0..num_layers).map(|_| TransformerLayer::new(d_model, num_heads, d_ff, dropout, device)).collect();
        Self { layers }
    }

    /// Applies every layer.
    ///
    /// # Shapes
    ///
    /// - input: `[B, S, d]`
    /// - key_padding: `[B, S]`, `true` = that token cannot be attended to
    /// - output: `[B, S, d]`
    pub fn forward(&self, input: Tensor<3>, key_padding: Option<Tensor<2, Bool>>) -> Tensor<3> {
        let key_mask = key_padding.map(|m| {
            let [b, s] = m.dims();
            m.reshape([b, 1, 1, s])
        });
        self.layers.iter().fold(input, |x, layer| layer.forward(x, key_mask.as_ref()))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // a panic in a test is its failure report
mod tests {
    use super::*;
    use burn::tensor::{Distribution, TensorData};

    #[test]
    fn parameter_count_matches_the_reference() {
        let enc = TransformerEncoder::new(4, 256, 4, 1024, 0.1, &Device::flex());
        assert_eq!(enc.num_params(), 3_159_040);
        assert_eq!(enc.layers[0].self_attn.in_proj.weight.dims(), [256, 768]);
    }

    /// Against a direct host computation of one head over three tokens, with the last key masked.
    #[test]
    fn attention_matches_a_hand_computation() {
        let dev = Device::flex();
        let attn = TransformerLayer::new(2, 1, 4, 0.0, &dev).self_attn;
        let x: Vec<f32> = vec![0.3, -1.2, 0.8, 0.5, -0.4, 2.0];
        let input = Tensor::<3>::from_data(TensorData::new(x.clone(), [1, 3, 2]), &dev);
        let mask = Tensor::<4, Bool>::from_data(TensorData::new(vec![false, false, true], [1, 1, 1, 3]), &dev);
        let got = attn.forward(input, Some(&mask)).try_to_vec_as::<f32>().unwrap();

        let w = attn.in_proj.weight.val().try_to_vec_as::<f32>().unwrap(); // [2, 6]
        let bias = attn.in_proj.bias.as_ref().unwrap().val().try_to_vec_as::<f32>().unwrap();
        let proj = |t: usize, col: usize| bias[col] + x[2 * t] * w[col] + x[2 * t + 1] * w[6 + col];
        let wo = attn.out_proj.weight.val().try_to_vec_as::<f32>().unwrap();
        let bo = attn.out_proj.bias.as_ref().unwrap().val().try_to_vec_as::<f32>().unwrap();
        for t in 0..3 {
            let score = |j: usize| (proj(t, 0) * proj(j, 2) + proj(t, 1) * proj(j, 3)) / 2f32.sqrt();
            let e: Vec<f32> = (0..2).map(|j| score(j).exp()).collect();
            let z = e[0] + e[1];
            let ctx: Vec<f32> = (0..2).map(|c| (e[0] * proj(0, 4 + c) + e[1] * proj(1, 4 + c)) / z).collect();
            for o in 0..2 {
                let want = bo[o] + ctx[0] * wo[o] + ctx[1] * wo[2 + o];
                assert!((got[2 * t + o] - want).abs() < 1e-5, "token {t} out {o}");
            }
        }
    }

    #[test]
    fn dropout_only_on_autodiff() {
        let enc = TransformerEncoder::new(1, 8, 2, 16, 0.5, &Device::flex());
        let x = Tensor::<3>::random([2, 3, 8], Distribution::Default, &Device::flex());
        assert_eq!(enc.forward(x.clone(), None).to_data(), enc.forward(x.clone(), None).to_data());
        // `to_device(&flex().autodiff())` keeps a plain tensor plain (the devices even compare
        // equal); `train()` / `autodiff()` are what enable autodiff.
        assert!(!x.clone().to_device(&Device::flex().autodiff()).device().is_autodiff());
        let (enc, x) = (enc.train(), x.autodiff());
        assert!(x.device().is_autodiff());
        let a = enc.forward(x.clone(), None).try_to_vec_as::<f32>().unwrap();
        let b = enc.forward(x, None).try_to_vec_as::<f32>().unwrap();
        assert_ne!(a, b);
    }
}
