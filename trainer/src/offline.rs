//! Offline action error (the paper's Table 2): on held-out episodes, generate one action chunk
//! per sample with k sampler steps and compare it with the expert's, as the mean squared error
//! of the cumulative waypoints in the model's normalised units (waypoint spacing, before the
//! metric scale). Goals are given (mask 0) and negatives (whose action loss is masked in
//! training) are left out, so the number is "how close to the expert does the policy drive".

use anyhow::{Result, bail};
use burn::tensor::{Device, Tensor, TensorData};
use navifleet_policy::{GenerateOptions, Policy, PriorKind};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::loader::LoaderState;
use crate::train::BatchSource;

/// The error at one k.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionMse {
    /// Sampler steps.
    pub k: usize,
    /// Mean squared error per waypoint coordinate.
    pub mse: f64,
    /// Samples compared.
    pub samples: usize,
}

/// Action MSE of `policy` at each of `ks` over one epoch of `source` (at most `max_samples`
/// positives), drawing noise from `seed`.
pub fn action_mse(
    policy: &Policy,
    prior: PriorKind,
    source: &mut dyn BatchSource,
    ks: &[usize],
    max_samples: usize,
    seed: u64,
    device: &Device,
) -> Result<Vec<ActionMse>> {
    let mut sums = vec![0.0f64; ks.len()];
    let mut n = 0usize;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    source.begin(&LoaderState::fresh(seed, 0))?;
    while n < max_samples {
        let Some(batch) = source.next_batch()? else { break };
        let host = batch.to_host_batch()?;
        let tb = host.to_device(device)?;
        let keep: Vec<i64> = host
            .action_mask
            .iter()
            .enumerate()
            .filter(|(_, m)| **m > 0.5)
            .map(|(i, _)| i as i64)
            .take(max_samples - n)
            .collect();
        if keep.is_empty() {
            continue;
        }
        let idx = Tensor::<1, burn::tensor::Int>::from_data(TensorData::new(keep.clone(), [keep.len()]), device);
        let obs = tb.obs.select(0, idx.clone());
        let goal = tb.goal.select(0, idx.clone());
        let expert = tb.actions.select(0, idx);
        let mask = Tensor::<1>::zeros([keep.len()], device);
        let ctx = policy.encode(obs, goal, mask)?;
        for (slot, &k) in ks.iter().enumerate() {
            let opts = GenerateOptions { prior, steps: k, num_samples: 1 };
            let g = policy.generate(&ctx, &opts, &mut rng)?;
            let se: f32 = (g.waypoints - expert.clone()).powi_scalar(2).sum().into_scalar();
            sums[slot] += f64::from(se);
        }
        n += keep.len();
    }
    if n == 0 {
        bail!("the held-out data has no sample with an expert action");
    }
    let per = |s: f64| s / (n as f64 * policy.config().len_traj_pred as f64 * 2.0);
    Ok(ks.iter().zip(sums).map(|(&k, s)| ActionMse { k, mse: per(s), samples: n }).collect())
}
