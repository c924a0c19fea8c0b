//! The learning-based prior: the reference's `VAEConditionalMLP` (spec §4.3).
//!
//! q(z | o, a) is a diagonal Gaussian from an MLP on [o ‖ a]; p(a | o, z) a deterministic MLP on
//! [o ‖ z]. Pre-training minimises `rec_weight·MSE + β·KL(q ‖ N(0, I))` with β annealed by
//! [`KlSchedule`]; as a prior only the decoder runs, on z ~ N(0, I) (see [`super::normal`]).
//!
//! # Parameter names
//!
//! The reference's `nn.Sequential` interleaves Linear and ELU, so its Linear layers sit at the
//! even indices `model.{0,2,4,6}`. [`Mlp::model`] keeps only the Linear layers: our `model.i` is
//! the reference's `model.{2i}` (0↔0, 1↔2, 2↔4, 3↔6 for `layers = 3`). A PyTorch importer must
//! remap the index and transpose the weights (Burn stores `[d_in, d_out]`).

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::softplus;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::check_shape;
use crate::config::{CvaeCondition, CvaePriorConfig, PolicyConfig};
use crate::error::Result;

/// Lower and upper clamp of the posterior std, as the reference's `NormalMLP`.
const STD_RANGE: (f64, f64) = (0.01, 10.0);

/// The reference's `SimpleMLP` / `NormalMLP` body: Linear, ELU, [Linear, ELU]×(layers−1), Linear.
#[derive(Module, Debug)]
pub struct Mlp {
    /// The Linear layers in order; `model.i` here is `model.{2i}` in the reference (module docs).
    pub model: Vec<Linear>,
}

impl Mlp {
    /// `[d_in, d_out]` of each Linear layer. Construction and [`param_count`](Self::param_count)
    /// both use it, so the count cannot drift from the module.
    pub fn layer_shapes(d_in: usize, hidden: usize, d_out: usize, layers: usize) -> Vec<[usize; 2]> {
        let mut shapes = vec![[d_in, hidden]];
        shapes.extend((1..layers.max(1)).map(|_| [hidden, hidden]));
        shapes.push([hidden, d_out]);
        shapes
    }

    /// Weights plus biases of an MLP of these dimensions, without building it.
    pub fn param_count(d_in: usize, hidden: usize, d_out: usize, layers: usize) -> usize {
        Self::layer_shapes(d_in, hidden, d_out, layers).iter().map(|[i, o]| i * o + o).sum()
    }

    /// Builds the MLP with PyTorch's default Linear initialisation (Kaiming-uniform, a = √5).
    pub fn new(d_in: usize, hidden: usize, d_out: usize, layers: usize, device: &Device) -> Self {
        let model = Self::layer_shapes(d_in, hidden, d_out, layers)
            .into_iter()
            .map(|[i, o]| LinearConfig::new(i, o).init(device))
            .collect();
        Self { model }
    }

    /// # Shapes
    /// - input: `[B, d_in]`
    /// - output: `[B, d_out]`
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let last = self.model.len().saturating_sub(1);
        self.model.iter().enumerate().fold(x, |h, (i, layer)| {
            let h = layer.forward(h);
            if i < last { elu(h) } else { h }
        })
    }
}

/// ELU(α = 1) as `max(x, 0) + exp(min(x, 0)) − 1`. `burn::tensor::activation::elu` evaluates
/// `exp(x)` on the positive side too and masks it away; for x > 88 that is inf, and inf·0 in
/// the backward pass is NaN. This form never overflows.
fn elu(x: Tensor<2>) -> Tensor<2> {
    x.clone().clamp_min(0.0) + x.clamp_max(0.0).exp().sub_scalar(1.0)
}

/// The CVAE prior network (spec §4.3). Build it with [`CvaePriorConfig::init`].
#[derive(Module, Debug)]
pub struct Cvae {
    /// q(z | o, a): [o ‖ a] → (μ, pre-softplus std), `2·latent_dim` outputs.
    pub encoder: Mlp,
    /// p(a | o, z): [o ‖ z] → `action_len·2` normalised deltas.
    pub decoder: Mlp,
    cond_dim: usize,
    latent_dim: usize,
    action_len: usize,
    rec_weight: f64,
}

/// The CVAE training loss and its parts, each `[1]`, for logging as the reference does.
#[derive(Debug, Clone)]
pub struct CvaeLoss {
    /// `rec + kl`, the value to back-propagate.
    pub total: Tensor<1>,
    /// `rec_weight · MSE(dec(o, z), a)`.
    pub rec: Tensor<1>,
    /// β · KL(q(z | o, a) ‖ N(0, I)), β already applied (the reference logs it so).
    pub kl: Tensor<1>,
}

impl CvaePriorConfig {
    /// Builds the CVAE; validate the config first. `cond_dim` is what
    /// [`condition_dim`](Self::condition_dim) returns for the policy (110,592 for the reference's
    /// pixels, `encoding_size` for the context vector); `action_len` is the horizon T.
    pub fn init(&self, cond_dim: usize, action_len: usize, device: &Device) -> Cvae {
        let (enc_in, enc_out, dec_in, dec_out) = self.io_dims(cond_dim, action_len);
        Cvae {
            encoder: Mlp::new(enc_in, self.hidden, enc_out, self.layers, device),
            decoder: Mlp::new(dec_in, self.hidden, dec_out, self.layers, device),
            cond_dim,
            latent_dim: self.latent_dim,
            action_len,
            rec_weight: self.rec_weight,
        }
    }

    /// Width of the condition o: `3·(context_size + 1)·W·H` flattened images for
    /// [`CvaeCondition::Pixels`], `encoding_size` for [`CvaeCondition::Context`].
    pub fn condition_dim(&self, policy: &PolicyConfig) -> usize {
        match self.condition {
            CvaeCondition::Pixels => 3 * (policy.context_size + 1) * policy.image_size[0] * policy.image_size[1],
            CvaeCondition::Context => policy.encoder.encoding_size,
        }
    }

    /// Parameters of `(encoder, decoder)` for this config, without building the network.
    pub fn param_count(&self, cond_dim: usize, action_len: usize) -> (usize, usize) {
        let (enc_in, enc_out, dec_in, dec_out) = self.io_dims(cond_dim, action_len);
        (
            Mlp::param_count(enc_in, self.hidden, enc_out, self.layers),
            Mlp::param_count(dec_in, self.hidden, dec_out, self.layers),
        )
    }

    fn io_dims(&self, cond_dim: usize, action_len: usize) -> (usize, usize, usize, usize) {
        let a = 2 * action_len;
        (cond_dim + a, 2 * self.latent_dim, cond_dim + self.latent_dim, a)
    }
}

impl Cvae {
    /// Width of the condition input o.
    pub fn cond_dim(&self) -> usize {
        self.cond_dim
    }

    /// Width of z.
    pub fn latent_dim(&self) -> usize {
        self.latent_dim
    }

    /// Trajectory length T the decoder emits.
    pub fn action_len(&self) -> usize {
        self.action_len
    }

    /// The posterior q(z | o, a): mean and std, std = clamp(softplus(·), 0.01, 10).
    ///
    /// # Shapes
    /// - `cond`: `[B, cond_dim]`; `naction`: `[B, T, 2]`
    /// - output: `(μ, std)`, each `[B, latent_dim]`
    pub fn encode(&self, cond: Tensor<2>, naction: Tensor<3>) -> Result<(Tensor<2>, Tensor<2>)> {
        let b = self.check_cond("Cvae::encode(cond)", &cond)?;
        check_shape("Cvae::encode(naction)", "[B, T, 2]", &naction.dims(), &[b, self.action_len, 2])?;
        let out = self.encoder.forward(Tensor::cat(vec![cond, naction.reshape([b, 2 * self.action_len])], 1));
        let mu = out.clone().narrow(1, 0, self.latent_dim);
        let std = softplus(out.narrow(1, self.latent_dim, self.latent_dim), 1.0).clamp(STD_RANGE.0, STD_RANGE.1);
        Ok((mu, std))
    }

    /// The decoder, which is the prior at sampling time: x_T = dec([o ‖ z]) with z ~ N(0, I).
    /// Not clamped, as the reference (the sampler clamps D̂ and the final x).
    ///
    /// # Shapes
    /// - `cond`: `[B, cond_dim]`; `z`: `[B, latent_dim]`
    /// - output: `[B, T, 2]` normalised deltas
    pub fn sample(&self, cond: Tensor<2>, z: Tensor<2>) -> Result<Tensor<3>> {
        let b = self.check_cond("Cvae::sample(cond)", &cond)?;
        check_shape("Cvae::sample(z)", "[B, latent_dim]", &z.dims(), &[b, self.latent_dim])?;
        Ok(self.decoder.forward(Tensor::cat(vec![cond, z], 1)).reshape([b, self.action_len, 2]))
    }

    /// The reference's `get_loss` with the reparameterisation noise passed in (so the caller's
    /// rng decides it): z = μ + std·eps, `rec = rec_weight·MSE(dec(o, z), a)`,
    /// `kl = β·mean_b Σ_latent [ln(1+1e-9) − ln(std+1e-9) + (std²+μ²)/(2+1e-9) − ½]`.
    ///
    /// The 1e-9s are the reference's; evaluated in f32 as there, 1 + 1e-9 and 2 + 1e-9 round to
    /// 1 and 2.
    ///
    /// # Shapes
    /// - `cond`: `[B, cond_dim]`; `naction`: `[B, T, 2]`; `eps`: `[B, latent_dim]`
    /// - outputs: `[1]` each
    pub fn loss(&self, cond: Tensor<2>, naction: Tensor<3>, beta: f64, eps: Tensor<2>) -> Result<CvaeLoss> {
        let b = self.check_cond("Cvae::loss(cond)", &cond)?;
        check_shape("Cvae::loss(eps)", "[B, latent_dim]", &eps.dims(), &[b, self.latent_dim])?;
        let (mu, std) = self.encode(cond.clone(), naction.clone())?;
        let z = mu.clone() + std.clone() * eps;
        let rec = (self.sample(cond, z)? - naction).square().mean().mul_scalar(self.rec_weight);
        let log_prior_std = f64::from((1.0f32 + 1e-9).ln());
        let two = f64::from(2.0f32 + 1e-9);
        let kl_per_dim =
            (std.clone().square() + mu.square()).div_scalar(two) - std.add_scalar(1e-9).log() + (log_prior_std - 0.5);
        let kl = kl_per_dim.sum_dim(1).mean().mul_scalar(beta);
        Ok(CvaeLoss { total: rec.clone() + kl.clone(), rec, kl })
    }

    fn check_cond(&self, op: &'static str, cond: &Tensor<2>) -> Result<usize> {
        let [b, d] = cond.dims();
        check_shape(op, "[B, cond_dim]", &[b, d], &[b, self.cond_dim])?;
        Ok(b)
    }
}

/// KL annealing of the reference's `VAEModel`: β starts at 0, each training call uses the current
/// β and then raises it by `step`, capped at `max` (0.1 after 1000 calls with the reference).
/// Serialisable so a resumed pre-training continues the ramp where it stopped.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KlSchedule {
    /// β for the next training call.
    pub beta: f64,
    /// Increment after each call.
    pub step: f64,
    /// Cap.
    pub max: f64,
}

impl KlSchedule {
    /// A fresh schedule (β = 0) with the config's step and cap.
    pub fn new(config: &CvaePriorConfig) -> Self {
        Self { beta: 0.0, step: config.kl_beta_step, max: config.kl_beta_max }
    }

    /// Returns the β for this training call and advances the schedule, as `get_loss` does.
    pub fn advance(&mut self) -> f64 {
        let used = self.beta;
        // Accumulated, not `calls·step`, so the float sequence is the reference's.
        self.beta = (self.beta + self.step).min(self.max);
        used
    }
}

#[cfg(test)]
#[path = "cvae_tests.rs"]
mod tests;
