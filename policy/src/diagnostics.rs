//! What a user looks at when a run is bad: where the trained denoiser loses, measured on held-out
//! data at exactly the noise levels its sampler will query.
//!
//! - [`denoising_errors`]: for the bridge, the MSE of D(x_t, σ) against x_0 at each σ, with x_t
//!   drawn from the bridge marginal between the expert action and a prior sample; for DDPM, the
//!   ε-MSE at each training timestep (its objective) and the MSE of the implied x̂_0.
//! - [`query_levels`]: the σ values a bridge sampler queries at the given step counts.

use burn::tensor::Tensor;
use rand::Rng;

use crate::bridge::VeBridge;
use crate::config::{Method, PriorKind, SamplerKind};
use crate::ddpm::DdpmScheduler;
use crate::error::Result;
use crate::inference::{EncodedContext, Policy};
use crate::prior::normal;

/// The held-out error at one noise level, summed over a batch (divide by `count`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LevelError {
    /// σ (bridge) or the timestep (DDPM).
    pub level: f64,
    /// Σ over samples of the per-sample mean squared error of x̂_0 against x_0 (normalised deltas).
    pub x0_se: f64,
    /// Σ over samples of the per-sample MSE of the network's own target (bridge: the
    /// loss-weighted x̂_0 error the training optimises; DDPM: the ε error).
    pub objective_se: f64,
    /// Samples summed.
    pub count: usize,
}

impl LevelError {
    /// Mean x̂_0 error per sample.
    pub fn x0_mse(&self) -> f64 {
        self.x0_se / self.count.max(1) as f64
    }

    /// Mean training-objective error per sample.
    pub fn objective_mse(&self) -> f64 {
        self.objective_se / self.count.max(1) as f64
    }

    /// Adds another batch's sums at the same level.
    pub fn add(&mut self, other: &LevelError) {
        self.x0_se += other.x0_se;
        self.objective_se += other.objective_se;
        self.count += other.count;
    }
}

/// The σ values the bridge sampler of `policy` queries for any of `ks` (sorted, descending,
/// deduplicated): the levels at which [`denoising_errors`] is worth knowing.
pub fn query_levels(policy: &Policy, sampler: Option<SamplerKind>, ks: &[usize]) -> Vec<f64> {
    let bridge = VeBridge::new(policy.config().bridge.clone());
    let mut levels: Vec<f64> = ks
        .iter()
        .filter(|k| **k > 0)
        .flat_map(|k| {
            let mut s = bridge.sampler_settings(*k);
            if let Some(kind) = sampler {
                s = s.with_kind(kind);
            }
            // Heun also queries σ̂ between grid points; the grid levels bracket them.
            s.sigmas()
        })
        .filter(|s| *s > 0.0)
        .collect();
    levels.sort_by(|a, b| b.total_cmp(a));
    levels.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
    levels
}

/// Held-out denoising error of `policy` on one encoded batch at each level.
///
/// Bridge: `levels` are σ values; x_T is drawn from `prior`. DDPM: `levels` are timesteps
/// (rounded, out-of-range ones skipped).
///
/// # Shapes
/// - `ctx.c`: `[B, E]`; `naction` (the expert's normalised deltas): `[B, T, 2]`
pub fn denoising_errors(
    policy: &Policy,
    ctx: &EncodedContext,
    naction: Tensor<3>,
    prior: PriorKind,
    levels: &[f64],
    rng: &mut impl Rng,
) -> Result<Vec<LevelError>> {
    let device = policy.device();
    let [b, t, _] = naction.dims();
    let unet = &policy.model().noise_pred_net;
    let cond = unet.precompute_cond(ctx.c.clone());
    let per_sample = |x: Tensor<3>| -> Result<Vec<f64>> {
        let v = x
            .powi_scalar(2)
            .mean_dim(2)
            .mean_dim(1)
            .reshape([b])
            .into_data()
            .try_into_vec::<f32>()
            .map_err(|e| crate::error::PolicyError::Unsupported(format!("cannot read tensor: {e:?}")))?;
        Ok(v.into_iter().map(f64::from).collect())
    };
    let mut out = Vec::with_capacity(levels.len());
    match policy.config().method {
        Method::Bridge => {
            let bridge = VeBridge::new(policy.config().bridge.clone());
            for &sigma in levels {
                let x_end = policy.prior_sample(ctx, prior, 1, rng)?;
                let noise = normal([b, t, 2], rng, &device);
                let x_t = bridge.bridge_sample(naction.clone(), x_end, noise, &vec![sigma; b]);
                let s = bridge.scalings(sigma);
                let c_noise = Tensor::<1>::full([b], VeBridge::c_noise(sigma), &device);
                let f = unet.forward_with_cond(x_t.clone() * s.c_in, c_noise, &cond);
                let denoised = x_t * s.c_skip + f * s.c_out;
                let se = per_sample(denoised - naction.clone())?;
                let x0_se: f64 = se.iter().sum();
                out.push(LevelError { level: sigma, x0_se, objective_se: x0_se * bridge.weight(sigma), count: b });
            }
        }
        Method::Ddpm => {
            let sched = DdpmScheduler::new(policy.config().ddpm.num_train_timesteps, policy.config().ddpm.clip_sample);
            for &level in levels {
                let ts = level.round();
                if ts < 0.0 || ts as usize >= sched.num_train_timesteps() {
                    continue;
                }
                let ts = ts as usize;
                let noise = normal([b, t, 2], rng, &device);
                let x_t = sched.add_noise(naction.clone(), noise.clone(), &vec![ts; b]);
                let eps = unet.forward_with_cond(x_t.clone(), Tensor::<1>::full([b], ts as f32, &device), &cond);
                let a = sched.alphas_cumprod[ts];
                let x0 = (x_t - eps.clone() * (1.0 - a).sqrt()) / a.sqrt();
                let objective_se: f64 = per_sample(eps - noise)?.iter().sum();
                let x0_se: f64 = per_sample(x0 - naction.clone())?.iter().sum();
                out.push(LevelError { level: ts as f64, x0_se, objective_se, count: b });
            }
        }
    }
    Ok(out)
}
