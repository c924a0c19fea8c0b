//! The training objective (spec §5): `α·L_dist + (1 − α)·L_action` plus, for the rule prior, the
//! states-head loss; `L_action` is the bridge loss (§3.2) or NoMaD's ε-MSE (§3.6).
//!
//! Every random draw (goal mask, σ, noise, prior samples) comes from the caller's host RNG, so a
//! training step is a function of (weights, batch, RNG state) on any backend.

use burn::tensor::Tensor;
use rand::Rng;

use crate::bridge::VeBridge;
use crate::config::{CvaeCondition, DistanceMask, Method, PolicyConfig, PriorKind};
use crate::ddpm::DdpmScheduler;
use crate::error::{PolicyError, Result};
use crate::model::{NaviBridge, cvae_condition};
use crate::prior::cvae::Cvae;
use crate::prior::normal;
use crate::prior::rule::RulePrior;
use crate::processor::TrainBatch;

/// The loss terms of one step. `total` is what is back-propagated; the others are detached scalars
/// for logging.
#[derive(Debug, Clone)]
pub struct LossTerms {
    /// The optimised loss, `[1]`.
    pub total: Tensor<1>,
    /// Distance MSE (after the reference's goal-mask rescaling).
    pub distance: f32,
    /// Bridge or DDPM action loss.
    pub action: f32,
    /// States-head loss (rule prior only, else 0).
    pub states: f32,
}

/// Computes the training loss of `model` on `batch`.
///
/// `cvae` must be given (frozen, pre-trained) when the prior is CVAE; `goal_mask_prob` is the
/// reference's 0.5.
pub fn training_loss(
    model: &NaviBridge,
    cvae: Option<&Cvae>,
    config: &PolicyConfig,
    batch: &TrainBatch,
    goal_mask_prob: f64,
    rng: &mut impl Rng,
) -> Result<LossTerms> {
    let device = batch.obs.device();
    let [b, t, _] = batch.actions.dims();
    let mask: Vec<f32> = (0..b).map(|_| f32::from(u8::from(rng.random_bool(goal_mask_prob)))).collect();
    let goal_mask = Tensor::<1>::from_floats(mask.as_slice(), &device);
    let c = model.vision_encoder.try_forward(batch.obs.clone(), batch.goal.clone(), goal_mask.clone())?;

    let l_dist = distance_loss(config.loss.distance_mask, model.distance(c.clone()), batch.distance.clone(), goal_mask);

    let naction = config.action_stats.normalize(batch.actions.clone());
    let mut states_loss = None;
    let l_action = match config.method {
        Method::Bridge => {
            let bridge = VeBridge::new(config.bridge.clone());
            let x_end = match config.prior.kind {
                PriorKind::Gaussian => crate::prior::gaussian(b, t, rng, &device),
                PriorKind::Rule => {
                    let out = model.states_pred_net.forward(c.clone());
                    let prior = RulePrior::new(config.prior.rule.clone(), config.action_stats)?;
                    let xt = prior.sample_tensor(out.probs.clone().detach(), out.coords.clone().detach(), rng)?;
                    states_loss =
                        Some(prior.loss(out.logits, out.coords, batch.action_category.clone(), naction.clone())?);
                    xt
                }
                PriorKind::Cvae => {
                    let cvae = cvae.ok_or_else(|| {
                        PolicyError::Unsupported("the CVAE prior needs a pre-trained CVAE".to_string())
                    })?;
                    let cond = cvae_condition(config.prior.cvae.condition, &batch.obs, &c);
                    let z = normal([b, cvae.latent_dim()], rng, &device);
                    cvae.sample(cond.detach(), z)?.detach()
                }
            };
            let sigmas = bridge.sample_sigmas(b, rng);
            let noise = normal([b, t, 2], rng, &device);
            let unet = &model.noise_pred_net;
            bridge
                .loss(naction, x_end, noise, &sigmas, batch.action_mask.clone(), |x, cn| unet.forward(x, cn, c.clone()))
                .loss
        }
        Method::Ddpm => {
            let sched = DdpmScheduler::new(config.ddpm.num_train_timesteps, config.ddpm.clip_sample);
            let steps: Vec<usize> = (0..b).map(|_| rng.random_range(0..sched.num_train_timesteps())).collect();
            let noise = normal([b, t, 2], rng, &device);
            let x_t = sched.add_noise(naction, noise.clone(), &steps);
            let ts: Vec<f32> = steps.iter().map(|s| *s as f32).collect();
            let eps = model.noise_pred_net.forward(x_t, Tensor::<1>::from_floats(ts.as_slice(), &device), c);
            let per_sample = (eps - noise).powi_scalar(2).mean_dim(2).mean_dim(1).reshape([b]);
            let m = batch.action_mask.clone();
            (per_sample * m.clone()).mean() / (m.mean() + 0.01)
        }
    };

    let alpha = config.loss.alpha;
    let mut total = l_dist.clone() * alpha + l_action.clone() * (1.0 - alpha);
    let mut states = 0.0;
    if let Some(s) = states_loss {
        states = scalar(&s);
        total = total + s;
    }
    Ok(LossTerms { distance: scalar(&l_dist), action: scalar(&l_action), states, total })
}

/// The distance loss of one batch.
///
/// - `Reference`: the MSE is reduced first, so the goal mask only rescales it by m/(m + 0.01)
///   (spec §5) and goal-masked samples, whose distance the encoder cannot see, are regressed too.
/// - `GoalVisible`: `Σ_b (1 − mask_b)(d̂_b − d_b)² / (Σ_b (1 − mask_b) + 0.01)`, only the samples
///   whose goal was used.
///
/// # Shapes
/// - `predicted`, `labels`, `goal_mask`: `[B]` (goal_mask 1 = goal masked)
pub fn distance_loss(mode: DistanceMask, predicted: Tensor<1>, labels: Tensor<1>, goal_mask: Tensor<1>) -> Tensor<1> {
    let visible = goal_mask.ones_like() - goal_mask;
    let se = (predicted - labels).powi_scalar(2);
    match mode {
        DistanceMask::Reference => {
            let unmasked = visible.mean();
            se.mean() * unmasked.clone() / (unmasked + 0.01)
        }
        DistanceMask::GoalVisible => (se * visible.clone()).sum() / (visible.sum() + 0.01),
    }
}

/// The CVAE pre-training loss on a batch (spec §4.3): `rec + β·KL`. With `Context` conditioning
/// the condition is the goal-masked context vector of `encoder_model`, without gradient into it.
pub fn cvae_loss(
    cvae: &Cvae,
    encoder_model: Option<&NaviBridge>,
    config: &PolicyConfig,
    batch: &TrainBatch,
    beta: f64,
    rng: &mut impl Rng,
) -> Result<crate::prior::cvae::CvaeLoss> {
    let device = batch.obs.device();
    let b = batch.actions.dims()[0];
    let condition = config.prior.cvae.condition;
    let cond = match (condition, encoder_model) {
        (CvaeCondition::Pixels, _) => batch.obs.clone().flatten(1, 3),
        (CvaeCondition::Context, Some(m)) => {
            let masked = Tensor::<1>::ones([b], &device);
            let c = m.vision_encoder.try_forward(batch.obs.clone(), batch.goal.clone(), masked)?;
            cvae_condition(condition, &batch.obs, &c)
        }
        (CvaeCondition::Context, None) => {
            return Err(PolicyError::Unsupported(
                "a context-conditioned CVAE needs the encoder it is conditioned on".to_string(),
            ));
        }
    };
    let naction = config.action_stats.normalize(batch.actions.clone());
    let eps = normal([b, cvae.latent_dim()], rng, &device);
    cvae.loss(cond, naction, beta, eps)
}

fn scalar(t: &Tensor<1>) -> f32 {
    t.clone().detach().into_scalar::<f32>()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    fn t(v: &[f32]) -> Tensor<1> {
        Tensor::<1>::from_floats(v, &Device::flex())
    }

    #[test]
    fn the_reference_distance_loss_regresses_masked_samples_too() {
        // Sample 1's goal is masked; its error still counts (the mean over both, rescaled).
        let l = distance_loss(DistanceMask::Reference, t(&[1.0, 10.0]), t(&[1.0, 0.0]), t(&[0.0, 1.0]));
        let want = 50.0 * 0.5 / 0.51;
        assert!((l.into_scalar::<f32>() - want).abs() < 1e-4);
    }

    #[test]
    fn the_goal_visible_distance_loss_ignores_masked_samples() {
        let l = distance_loss(DistanceMask::GoalVisible, t(&[3.0, 10.0]), t(&[1.0, 0.0]), t(&[0.0, 1.0]));
        assert!((l.into_scalar::<f32>() - 4.0 / 1.01).abs() < 1e-4);
        // Every goal masked: no distance loss at all.
        let l = distance_loss(DistanceMask::GoalVisible, t(&[3.0, 10.0]), t(&[1.0, 0.0]), t(&[1.0, 1.0]));
        assert_eq!(l.into_scalar::<f32>(), 0.0);
    }
}
