//! The inference API workers and fleet agents call: encode once, then generate `num_samples`
//! action chunks with a chosen prior and k steps (the UNet batched over samples), and predict
//! temporal distances to candidate goal images for topological localisation.

use std::sync::{Arc, Mutex};

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use rand::Rng;

use crate::bridge::{HostNoise, VeBridge, sampler};
use crate::config::{Method, PolicyConfig, PriorKind, SamplerKind};
use crate::ddpm::DdpmScheduler;
use crate::error::{PolicyError, Result};
use crate::model::{NaviBridge, cvae_condition};
use crate::prior::cvae::Cvae;
use crate::prior::normal;
use crate::prior::rule::RulePrior;
use crate::unet::TimeFilmCache;

/// Cached noise-level halves of the UNet's FiLM vectors; bounded because a caller could sweep
/// arbitrarily many step counts.
const MAX_CACHED_NOISE_LEVELS: usize = 512;

/// A loaded policy on an inference device. The weights are immutable once wrapped (the noise-level
/// cache is only valid for the weights it was computed with); build a new `Policy` to swap them.
#[derive(Debug, Clone)]
pub struct Policy {
    config: PolicyConfig,
    model: NaviBridge,
    cvae: Option<Cvae>,
    device: Device,
    /// σ-only FiLM halves, shared by clones of this policy (same weights).
    time_films: Arc<Mutex<TimeFilmCache>>,
}

/// The encoder's output for a batch of observations, reused by every generation call.
#[derive(Debug, Clone)]
pub struct EncodedContext {
    /// Context vectors, `[B, E]`.
    pub c: Tensor<2>,
    /// The normalised observation stack, `[B, 3·F, H, W]` (the pixel-conditioned CVAE needs it).
    pub obs: Tensor<4>,
}

/// How to generate actions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GenerateOptions {
    /// The prior that draws x_T (bridge only; DDPM always starts from Gaussian noise).
    pub prior: PriorKind,
    /// Sampling steps k. With 0 the prior sample itself is returned ("source" evaluation).
    pub steps: usize,
    /// Action chunks per context.
    pub num_samples: usize,
    /// The bridge sampler to walk the grid with; `None` is the checkpoint's own
    /// (`bridge.sampler`). Lets one checkpoint be compared across samplers.
    pub sampler: Option<SamplerKind>,
}

impl GenerateOptions {
    /// `num_samples` chunks with `steps` steps of the checkpoint's own sampler.
    pub fn new(prior: PriorKind, steps: usize, num_samples: usize) -> Self {
        Self { prior, steps, num_samples, sampler: None }
    }
}

/// Generated action chunks.
#[derive(Debug, Clone)]
pub struct Generated {
    /// Normalised deltas, `[B·N, T, 2]`, sample-major within each context (rows b·N .. b·N+N−1).
    pub ndeltas: Tensor<3>,
    /// Cumulative waypoints in normalised (waypoint-spacing) units, `[B·N, T, 2]`.
    pub waypoints: Tensor<3>,
    /// Network evaluations spent.
    pub nfe: usize,
}

impl Policy {
    /// Wraps a network (and CVAE) for inference. The model should live on a plain device
    /// (`model.valid()` strips autodiff).
    pub fn new(config: PolicyConfig, model: NaviBridge, cvae: Option<Cvae>) -> Result<Self> {
        config.validate()?;
        let device = model
            .devices()
            .into_iter()
            .next()
            .ok_or_else(|| PolicyError::Unsupported("the model has no tensors".to_string()))?;
        Ok(Self { config, model, cvae, device, time_films: Arc::new(Mutex::new(TimeFilmCache::new())) })
    }

    /// The model configuration (shapes, bridge constants, action statistics).
    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    /// The network.
    pub fn model(&self) -> &NaviBridge {
        &self.model
    }

    /// The CVAE prior, when the checkpoint has one.
    pub fn cvae(&self) -> Option<&Cvae> {
        self.cvae.as_ref()
    }

    /// The device the weights live on.
    pub fn device(&self) -> Device {
        self.device.clone()
    }

    /// Encodes observations with goal images.
    ///
    /// # Shapes
    /// - `obs`: `[B, 3·F, H, W]`, `goal`: `[B, 3, H, W]` (both ImageNet-normalised), `goal_mask`:
    ///   `[B]` with 1 = goal ignored (exploration) and 0 = goal used.
    pub fn encode(&self, obs: Tensor<4>, goal: Tensor<4>, goal_mask: Tensor<1>) -> Result<EncodedContext> {
        let c = self.model.vision_encoder.try_forward(obs.clone(), goal, goal_mask)?;
        Ok(EncodedContext { c, obs })
    }

    /// Encodes observations without a goal (exploration: every goal masked). Skips the goal
    /// backbone, whose token no query could attend to (spec §10 #9).
    ///
    /// # Shapes
    /// - `obs`: `[B, 3·F, H, W]`
    pub fn encode_masked(&self, obs: Tensor<4>) -> Result<EncodedContext> {
        let c = self.model.vision_encoder.try_forward_masked(obs.clone())?;
        Ok(EncodedContext { c, obs })
    }

    /// Predicted temporal distances from one observation to each of K candidate goal images
    /// (`dist_pred_net` on the goal-conditioned context, spec §6).
    ///
    /// # Shapes
    /// - `obs`: `[1, 3·F, H, W]`, `candidates`: `[K, 3, H, W]` → K distances
    pub fn predict_distances(&self, obs: Tensor<4>, candidates: Tensor<4>) -> Result<Vec<f32>> {
        let [b, ch, h, w] = obs.dims();
        if b != 1 {
            return Err(PolicyError::Shape {
                op: "predict_distances",
                expected: "obs [1, 3·F, H, W]".to_string(),
                got: obs.dims().to_vec(),
            });
        }
        let k = candidates.dims()[0];
        let obs_k = obs.expand([k, ch, h, w]);
        let mask = Tensor::<1>::zeros([k], &self.device());
        let c = self.model.vision_encoder.try_forward(obs_k, candidates, mask)?;
        read_vec(self.model.distance(c))
    }

    /// Draws x_T from `prior` for each of the `B·N` rows (`N = num_samples`).
    pub fn prior_sample(
        &self,
        ctx: &EncodedContext,
        prior: PriorKind,
        num_samples: usize,
        rng: &mut impl Rng,
    ) -> Result<Tensor<3>> {
        let device = self.device();
        let t = self.config.len_traj_pred;
        let rows = ctx.c.dims()[0] * num_samples;
        match prior {
            PriorKind::Gaussian => Ok(normal([rows, t, 2], rng, &device)),
            PriorKind::Rule => {
                let out = self.model.states_pred_net.forward(ctx.c.clone());
                let rule = RulePrior::new(self.config.prior.rule.clone(), self.config.action_stats)?;
                rule.sample_tensor(repeat_rows(out.probs, num_samples), repeat_rows3(out.coords, num_samples), rng)
            }
            PriorKind::Cvae => {
                let cvae = self
                    .cvae
                    .as_ref()
                    .ok_or_else(|| PolicyError::Unsupported("this checkpoint has no CVAE prior".to_string()))?;
                let cond = cvae_condition(self.config.prior.cvae.condition, &ctx.obs, &ctx.c);
                let z = normal([rows, cvae.latent_dim()], rng, &device);
                cvae.sample(repeat_rows(cond, num_samples), z)
            }
        }
    }

    /// Generates `num_samples` action chunks per context with `steps` sampler steps.
    pub fn generate(&self, ctx: &EncodedContext, opts: &GenerateOptions, rng: &mut impl Rng) -> Result<Generated> {
        if opts.num_samples == 0 {
            return Err(PolicyError::config("num_samples", "must be at least 1"));
        }
        let c = repeat_rows(ctx.c.clone(), opts.num_samples);
        let unet = &self.model.noise_pred_net;
        let (ndeltas, nfe) = match self.config.method {
            Method::Bridge => {
                let x_end = self.prior_sample(ctx, opts.prior, opts.num_samples, rng)?;
                if opts.steps == 0 {
                    (x_end, 0)
                } else {
                    let cond = unet.precompute_cond(c);
                    let bridge = VeBridge::new(self.config.bridge.clone());
                    let mut settings = bridge.sampler_settings(opts.steps);
                    if let Some(kind) = opts.sampler {
                        settings = settings.with_kind(kind);
                    }
                    let mut films = self.time_films.lock().map_err(|_| {
                        PolicyError::Unsupported("the noise-level cache was poisoned by a panic".to_string())
                    })?;
                    if films.len() > MAX_CACHED_NOISE_LEVELS {
                        films.clear();
                    }
                    let device = self.device();
                    let mut denoise = |x: Tensor<3>, sigma: f64| {
                        let s = bridge.scalings(sigma);
                        let time = films.get(unet, VeBridge::c_noise(sigma), &device);
                        let f = unet.forward_with_parts(x.clone() * s.c_in, &time, &cond);
                        x * s.c_skip + f * s.c_out
                    };
                    let mut noise = HostNoise(&mut *rng);
                    let out = sampler::sample(&settings, &mut denoise, x_end, &mut noise);
                    (out.x, out.nfe)
                }
            }
            Method::Ddpm => {
                let rows = c.dims()[0];
                let device = self.device();
                let x = normal([rows, self.config.len_traj_pred, 2], rng, &device);
                if opts.steps == 0 {
                    (x, 0)
                } else {
                    let cond = unet.precompute_cond(c);
                    let sched = DdpmScheduler::new(self.config.ddpm.num_train_timesteps, self.config.ddpm.clip_sample);
                    let mut noise = HostNoise(&mut *rng);
                    let eps = |x: Tensor<3>, t: usize| {
                        let ts = Tensor::<1>::full([rows], t as f32, &device);
                        unet.forward_with_cond(x, ts, &cond)
                    };
                    sched.sample(opts.steps, x, eps, &mut noise)
                }
            }
        };
        let waypoints = self.config.action_stats.unnormalize(ndeltas.clone());
        Ok(Generated { ndeltas, waypoints, nfe })
    }
}

/// `[B, D]` → `[B·n, D]`, each row repeated n times consecutively (`repeat_interleave`).
fn repeat_rows(x: Tensor<2>, n: usize) -> Tensor<2> {
    if n == 1 {
        return x;
    }
    let [b, d] = x.dims();
    x.unsqueeze_dim::<3>(1).repeat_dim(1, n).reshape([b * n, d])
}

fn repeat_rows3(x: Tensor<3>, n: usize) -> Tensor<3> {
    if n == 1 {
        return x;
    }
    let [b, t, d] = x.dims();
    x.unsqueeze_dim::<4>(1).repeat_dim(1, n).reshape([b * n, t, d])
}

fn read_vec(t: Tensor<1>) -> Result<Vec<f32>> {
    t.into_data().try_into_vec::<f32>().map_err(|e| PolicyError::Unsupported(format!("cannot read tensor: {e:?}")))
}
