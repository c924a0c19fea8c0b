//! One training step's gradients, computed data-parallel on one device.
//!
//! On a CPU backend most of a step runs on one core: element-wise ops are single-threaded
//! loops and the small convs' kernels do not split their work, so a `small` step at B = 32
//! keeps one of two cores busy (measured: 99 % CPU). Cutting the batch into shards that run
//! forward and backward on their own threads fills the other cores, the way data-parallel
//! training fills several GPUs:
//!
//! - each shard runs against its own fork of the model, with its own autodiff leaves (Burn
//!   keeps graphs that share a leaf under one lock, which would serialise the backward passes);
//! - each shard's loss is weighted by its share of the batch before its backward, and the
//!   gradients are summed in shard order: for a per-sample mean loss that is the gradient of
//!   the whole batch's mean, up to the loss's per-batch normalisers (the goal-visible count of
//!   the distance loss, the action-mask mean), which each shard computes over its own samples;
//! - shard `r` draws its random numbers (goal masks, σ, noise, priors, dropout masks) from RNGs
//!   seeded with [`shard_seed`]`(seed, r)` only, so a step is a function of (weights, batch,
//!   seed, shard count) whatever the threads' timing. One shard is the plain single-threaded
//!   step.

use burn::module::Module;
use burn::optim::{GradientsAccumulator, GradientsParams};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rayon::prelude::*;

use crate::config::PolicyConfig;
use crate::dropout::with_mask_rng;
use crate::error::{PolicyError, Result};
use crate::losses::training_loss;
use crate::model::NaviBridge;
use crate::prior::cvae::Cvae;
use crate::processor::TrainBatch;

/// The most shards a step is cut into; more would leave shards of one or two samples.
pub const MAX_SHARDS: usize = 16;

/// The gradients of one step and its loss terms (each the shard-weighted mean over the batch),
/// for logging.
pub struct StepGradients {
    /// Gradients of the batch loss, keyed by parameter.
    pub grads: GradientsParams,
    /// The optimised loss.
    pub total: f32,
    /// Distance MSE.
    pub distance: f32,
    /// Bridge or DDPM action loss.
    pub action: f32,
    /// States-head loss (rule prior only, else 0).
    pub states: f32,
}

/// The seed of shard `shard` of a step seeded with `seed`: `seed` itself for shard 0 (so one
/// shard is the step as before), a SplitMix64 mix for the others.
pub fn shard_seed(seed: u64, shard: usize) -> u64 {
    if shard == 0 {
        return seed;
    }
    mix64(seed.wrapping_add((shard as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)))
}

/// The SplitMix64 finaliser: a cheap, well-mixed bijection of `u64`, for deriving sub-seeds
/// (the trainer's per-step seeds too).
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Salt between a shard's loss RNG seed and its dropout RNG seed, so the two streams differ.
const DROPOUT_SALT: u64 = 0x5DEE_CE66_D1CE_5EED;

/// The gradients of the training loss on `batch`, cut into `shards` contiguous shards (at most
/// one per sample and [`MAX_SHARDS`]) that run in parallel on the rayon pool.
///
/// `cvae` must be given (frozen) when the prior is CVAE, as for [`training_loss`].
pub fn data_parallel_gradients(
    model: &NaviBridge,
    cvae: Option<&Cvae>,
    config: &PolicyConfig,
    batch: &TrainBatch,
    goal_mask_prob: f64,
    seed: u64,
    shards: usize,
) -> Result<StepGradients> {
    let b = batch.len();
    if b == 0 {
        return Err(PolicyError::Shape {
            op: "data_parallel_gradients",
            expected: "a non-empty batch".into(),
            got: vec![0],
        });
    }
    let shards = shards.clamp(1, b.min(MAX_SHARDS));
    let device = batch.obs.device();
    // Shard 0 uses the caller's modules; every other shard a fork with leaves of its own.
    let replicas: Vec<(NaviBridge, Option<Cvae>)> =
        (1..shards).map(|_| (model.clone().fork(&device), cvae.map(|c| c.clone().fork(&device)))).collect();
    let run = |r: usize| -> Result<(GradientsParams, [f64; 4])> {
        let (start, end) = (r * b / shards, (r + 1) * b / shards);
        let (m, c) = match r {
            0 => (model, cvae),
            _ => {
                let (m, c) = &replicas[r - 1];
                (m, c.as_ref())
            }
        };
        let shard = if shards == 1 { batch.clone() } else { batch.shard(start, end - start) };
        let weight = (end - start) as f64 / b as f64;
        let seed = shard_seed(seed, r);
        with_mask_rng(seed ^ DROPOUT_SALT, || {
            let mut rng = StdRng::seed_from_u64(seed);
            let terms = training_loss(m, c, config, &shard, goal_mask_prob, &mut rng)?;
            let total = f64::from(terms.total.clone().detach().into_scalar::<f32>());
            let grads = GradientsParams::from_grads((terms.total * weight).backward(), m);
            let logged = [total, f64::from(terms.distance), f64::from(terms.action), f64::from(terms.states)];
            Ok((grads, logged.map(|v| v * weight)))
        })
    };
    let results: Vec<Result<(GradientsParams, [f64; 4])>> =
        if shards == 1 { vec![run(0)] } else { (0..shards).into_par_iter().map(run).collect() };
    let mut accumulator = GradientsAccumulator::<NaviBridge>::new();
    let mut logged = [0.0f64; 4];
    for result in results {
        let (grads, terms) = result?;
        accumulator.accumulate(model, grads);
        for (sum, v) in logged.iter_mut().zip(terms) {
            *sum += v;
        }
    }
    let [total, distance, action, states] = logged.map(|v| v as f32);
    Ok(StepGradients { grads: accumulator.grads(), total, distance, action, states })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // a panic in a test is its failure report
mod tests {
    use super::*;
    use crate::config::PolicyConfig;
    use burn::module::ModuleVisitor;
    use burn::module::{Param, ParamId};
    use burn::tensor::{Device, Distribution, Int, Tensor};

    fn tiny() -> PolicyConfig {
        let mut cfg = PolicyConfig::small();
        cfg.image_size = [32, 32];
        cfg.context_size = 1;
        cfg
    }

    fn batch(cfg: &PolicyConfig, b: usize, device: &Device) -> TrainBatch {
        let [w, h] = cfg.image_size;
        TrainBatch {
            obs: Tensor::random([b, 3 * cfg.num_frames(), h, w], Distribution::Normal(0.0, 1.0), device),
            goal: Tensor::random([b, 3, h, w], Distribution::Normal(0.0, 1.0), device),
            actions: Tensor::random([b, cfg.len_traj_pred, 2], Distribution::Uniform(0.0, 3.0), device),
            distance: Tensor::random([b], Distribution::Uniform(0.0, 20.0), device),
            action_mask: Tensor::ones([b], device),
            action_category: Tensor::<1, Int>::zeros([b], device),
        }
    }

    /// Every gradient of `model` in `grads`, flattened in visiting order.
    fn flat(model: &NaviBridge, grads: &GradientsParams) -> Vec<f32> {
        struct Collect<'a>(&'a GradientsParams, Vec<f32>);
        impl ModuleVisitor for Collect<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let id: ParamId = param.id;
                if let Some(g) = self.0.get::<D>(id) {
                    self.1.extend(g.try_to_vec_as::<f32>().unwrap());
                }
            }
        }
        let mut c = Collect(grads, Vec::new());
        model.visit(&mut c);
        c.1
    }

    #[test]
    fn shards_are_reproducible_and_sum_to_their_weighted_parts() {
        let dev = Device::flex().autodiff();
        let cfg = tiny();
        let model = cfg.init_model(&dev).unwrap();
        let batch = batch(&cfg, 6, &dev);
        let two = data_parallel_gradients(&model, None, &cfg, &batch, 0.5, 42, 2).unwrap();
        let again = data_parallel_gradients(&model, None, &cfg, &batch, 0.5, 42, 2).unwrap();
        let (g2, g2b) = (flat(&model, &two.grads), flat(&model, &again.grads));
        assert!(!g2.is_empty() && g2.iter().any(|v| *v != 0.0));
        assert_eq!(g2, g2b, "same seed, same shards: the same gradients (dropout included)");
        assert_eq!(two.total, again.total);

        // The same as each half run alone with its own seed, weighted by its share.
        let mut want = vec![0.0f32; g2.len()];
        let mut total = 0.0;
        for (r, (start, len)) in [(0usize, 3usize), (3, 3)].into_iter().enumerate() {
            let half = batch.shard(start, len);
            let part = data_parallel_gradients(&model, None, &cfg, &half, 0.5, shard_seed(42, r), 1).unwrap();
            for (w, g) in want.iter_mut().zip(flat(&model, &part.grads)) {
                *w += 0.5 * g;
            }
            total += 0.5 * part.total;
        }
        let worst = g2.iter().zip(&want).map(|(a, b)| (a - b).abs() / (1e-3 + b.abs())).fold(0.0, f32::max);
        assert!(worst < 1e-3, "sharded gradients differ from their parts by {worst}");
        assert!((two.total - total).abs() < 1e-4 * total.abs().max(1.0));

        // A different seed gives a different step.
        let other = data_parallel_gradients(&model, None, &cfg, &batch, 0.5, 43, 2).unwrap();
        assert_ne!(flat(&model, &other.grads), g2);
    }

    #[test]
    fn shard_counts_are_bounded_and_an_empty_batch_is_an_error() {
        let dev = Device::flex().autodiff();
        let cfg = tiny();
        let model = cfg.init_model(&dev).unwrap();
        // More shards than samples: one sample each, still the full gradient set.
        let b = batch(&cfg, 2, &dev);
        let g = data_parallel_gradients(&model, None, &cfg, &b, 0.5, 1, 64).unwrap();
        let one = data_parallel_gradients(&model, None, &cfg, &b, 0.5, 1, 1).unwrap();
        assert_eq!(flat(&model, &g.grads).len(), flat(&model, &one.grads).len());
        assert!(g.total.is_finite());
        let empty = batch(&cfg, 0, &dev);
        assert!(data_parallel_gradients(&model, None, &cfg, &empty, 0.5, 1, 2).is_err());
        assert_eq!(shard_seed(9, 0), 9);
        assert_ne!(shard_seed(9, 1), shard_seed(9, 2));
    }
}
