//! Offline diagnostics of one checkpoint on held-out episodes: where the policy loses, without a
//! simulator.
//!
//! - **Action error** (the paper's Table 2): for each sampler and k, N action chunks per sample,
//!   compared with the expert's as the mean squared error of the cumulative waypoints in the
//!   model's normalised units (waypoint spacing, before the metric scale) — for a single sample
//!   and as the paper measures it, the minimum over the N (which hides noisy samples, spec §7).
//!   Goals are given (mask 0) and negatives (whose action loss is masked in training) are left
//!   out. Beside it the spread: the generated last waypoint's standard deviation over the data
//!   against the expert's (1 = as varied as the expert, ≫ 1 = noise), and the mean spread between
//!   the N samples of one observation.
//! - **Denoising error per noise level**: the bridge's x̂_0 error at exactly the σ values its
//!   sampler queries (DDPM: per training timestep), so a σ the training never covered shows.
//! - **Distance head**: held-out MSE against the predict-the-mean baseline (the label variance),
//!   on every sample with its goal visible, negatives included.

use anyhow::{Result, bail};
use burn::tensor::{Device, Int, Tensor, TensorData};
use navifleet_policy::diagnostics::{LevelError, denoising_errors, query_levels};
use navifleet_policy::{EncodedContext, GenerateOptions, Method, Policy, PriorKind, SamplerKind};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::loader::LoaderState;
use crate::train::BatchSource;

/// What to measure.
#[derive(Debug, Clone, PartialEq)]
pub struct OfflineOptions {
    /// Sampler steps.
    pub ks: Vec<usize>,
    /// Bridge samplers to compare; empty is the checkpoint's own. Ignored for DDPM.
    pub samplers: Vec<SamplerKind>,
    /// Action chunks per observation (the N of the minimum-over-N error).
    pub num_samples: usize,
    /// Most held-out samples with an expert action.
    pub max_samples: usize,
    /// Seed of the sample order and every draw.
    pub seed: u64,
}

/// The action error of one (sampler, k).
#[derive(Debug, Clone, PartialEq)]
pub struct ActionMse {
    /// Sampler name (`ddpm` for the baseline).
    pub sampler: String,
    /// Sampler steps.
    pub k: usize,
    /// Network evaluations per generation.
    pub nfe: usize,
    /// MSE of one sample per observation, per waypoint coordinate.
    pub mse: f64,
    /// Mean over observations of the smallest MSE among the N samples (the paper's Table 2).
    pub min_mse: f64,
    /// Standard deviation of the generated last waypoint over the data ÷ the expert's.
    pub spread_ratio: f64,
    /// Mean over observations of the last waypoint's standard deviation across the N samples.
    pub sample_sd: f64,
    /// Observations compared.
    pub samples: usize,
}

/// The distance head on held-out data.
#[derive(Debug, Clone, PartialEq)]
pub struct DistanceError {
    /// MSE of the predicted temporal distance.
    pub mse: f64,
    /// MSE of always answering the held-out label mean (the label variance).
    pub mean_baseline_mse: f64,
    /// Samples (negatives included).
    pub samples: usize,
}

/// Everything [`evaluate_offline`] measures.
#[derive(Debug, Clone)]
pub struct OfflineReport {
    /// Per (sampler, k).
    pub actions: Vec<ActionMse>,
    /// Per noise level (bridge: σ, descending; DDPM: timestep).
    pub denoise: Vec<LevelError>,
    /// The distance head.
    pub distance: DistanceError,
}

/// Running sums of one (sampler, k) row.
#[derive(Debug, Clone, Default)]
struct ActionSums {
    nfe: usize,
    se_first: f64,
    se_min: f64,
    sd_within: f64,
    last: [Moments; 2],
}

/// Sum and sum of squares of one coordinate.
#[derive(Debug, Clone, Copy, Default)]
struct Moments {
    sum: f64,
    sq: f64,
    n: usize,
}

impl Moments {
    fn push(&mut self, v: f64) {
        self.sum += v;
        self.sq += v * v;
        self.n += 1;
    }

    fn var(&self) -> f64 {
        let n = self.n.max(1) as f64;
        (self.sq / n - (self.sum / n).powi(2)).max(0.0)
    }
}

/// Runs every diagnostic over one epoch of `source` (at most `max_samples` positives).
pub fn evaluate_offline(
    policy: &Policy,
    prior: PriorKind,
    source: &mut dyn BatchSource,
    opts: &OfflineOptions,
    device: &Device,
) -> Result<OfflineReport> {
    if opts.num_samples == 0 || opts.ks.is_empty() {
        bail!("offline diagnostics need at least one k and one sample per observation");
    }
    let cfg = policy.config().clone();
    let is_bridge = cfg.method == Method::Bridge;
    let samplers: Vec<Option<SamplerKind>> = if !is_bridge || opts.samplers.is_empty() {
        vec![None]
    } else {
        opts.samplers.iter().copied().map(Some).collect()
    };
    let sampler_name = |s: Option<SamplerKind>| match (is_bridge, s) {
        (false, _) => "ddpm".to_string(),
        (true, Some(k)) => k.name().to_string(),
        (true, None) => cfg.bridge.sampler.name().to_string(),
    };
    let levels: Vec<f64> = if is_bridge {
        query_levels(policy, None, &opts.ks)
    } else {
        (0..cfg.ddpm.num_train_timesteps).map(|t| t as f64).collect()
    };
    let t_len = cfg.len_traj_pred;
    let n_samp = opts.num_samples;
    let mut sums = vec![vec![ActionSums::default(); opts.ks.len()]; samplers.len()];
    let mut expert_last = [Moments::default(); 2];
    let mut denoise: Vec<LevelError> =
        levels.iter().map(|l| LevelError { level: *l, x0_se: 0.0, objective_se: 0.0, count: 0 }).collect();
    let (mut dist_se, mut dist_labels) = (0.0f64, Moments::default());
    let mut n = 0usize;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    source.begin(&LoaderState::fresh(opts.seed, 0))?;
    while n < opts.max_samples {
        let Some(batch) = source.next_batch()? else { break };
        let host = batch.to_host_batch()?;
        let tb = host.to_device(device)?;
        let rows = host.batch_size;
        let visible = Tensor::<1>::zeros([rows], device);
        let ctx_all = policy.encode(tb.obs.clone(), tb.goal.clone(), visible)?;

        // The distance head sees every sample with its goal, negatives included.
        let predicted = read(policy.model().distance(ctx_all.c.clone()))?;
        let labels = read(tb.distance.clone())?;
        for (p, l) in predicted.iter().zip(&labels) {
            dist_se += (p - l).powi(2);
            dist_labels.push(*l);
        }

        let keep: Vec<i64> = host
            .action_mask
            .iter()
            .enumerate()
            .filter(|(_, m)| **m > 0.5)
            .map(|(i, _)| i as i64)
            .take(opts.max_samples - n)
            .collect();
        if keep.is_empty() {
            continue;
        }
        let m = keep.len();
        let idx = Tensor::<1, Int>::from_data(TensorData::new(keep, [m]), device);
        let ctx = EncodedContext { c: ctx_all.c.select(0, idx.clone()), obs: ctx_all.obs.select(0, idx.clone()) };
        let expert = tb.actions.select(0, idx);
        let expert_host = read3(expert.clone())?;
        for i in 0..m {
            let last = &expert_host[i * t_len * 2 + (t_len - 1) * 2..][..2];
            expert_last[0].push(last[0]);
            expert_last[1].push(last[1]);
        }
        let naction = cfg.action_stats.normalize(expert.clone());
        for (level, e) in denoise.iter_mut().zip(denoising_errors(policy, &ctx, naction, prior, &levels, &mut rng)?) {
            level.add(&e);
        }

        for (si, sampler) in samplers.iter().enumerate() {
            for (ki, &k) in opts.ks.iter().enumerate() {
                let gen_opts = GenerateOptions { sampler: *sampler, ..GenerateOptions::new(prior, k, n_samp) };
                let g = policy.generate(&ctx, &gen_opts, &mut rng)?;
                let w = read3(g.waypoints)?;
                let row = &mut sums[si][ki];
                row.nfe = g.nfe;
                for i in 0..m {
                    let truth = &expert_host[i * t_len * 2..][..t_len * 2];
                    let mut best = f64::INFINITY;
                    let mut lasts = Moments::default();
                    let mut lasts_y = Moments::default();
                    for j in 0..n_samp {
                        let chunk = &w[(i * n_samp + j) * t_len * 2..][..t_len * 2];
                        let se: f64 =
                            chunk.iter().zip(truth).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / (t_len * 2) as f64;
                        if j == 0 {
                            row.se_first += se;
                            row.last[0].push(chunk[(t_len - 1) * 2]);
                            row.last[1].push(chunk[(t_len - 1) * 2 + 1]);
                        }
                        best = best.min(se);
                        lasts.push(chunk[(t_len - 1) * 2]);
                        lasts_y.push(chunk[(t_len - 1) * 2 + 1]);
                    }
                    row.se_min += best;
                    row.sd_within += ((lasts.var() + lasts_y.var()) / 2.0).sqrt();
                }
            }
        }
        n += m;
    }
    if n == 0 {
        bail!("the held-out data has no sample with an expert action");
    }
    let expert_sd = ((expert_last[0].var() + expert_last[1].var()) / 2.0).sqrt();
    let mut actions = Vec::new();
    for (si, sampler) in samplers.iter().enumerate() {
        for (ki, &k) in opts.ks.iter().enumerate() {
            let r = &sums[si][ki];
            let gen_sd = ((r.last[0].var() + r.last[1].var()) / 2.0).sqrt();
            actions.push(ActionMse {
                sampler: sampler_name(*sampler),
                k,
                nfe: r.nfe,
                mse: r.se_first / n as f64,
                min_mse: r.se_min / n as f64,
                // A ratio against an (almost) constant expert says nothing: left undefined.
                spread_ratio: if expert_sd > 1e-3 { gen_sd / expert_sd } else { f64::NAN },
                sample_sd: r.sd_within / n as f64,
                samples: n,
            });
        }
    }
    let distance = DistanceError {
        mse: dist_se / dist_labels.n.max(1) as f64,
        mean_baseline_mse: dist_labels.var(),
        samples: dist_labels.n,
    };
    Ok(OfflineReport { actions, denoise, distance })
}

fn read(t: Tensor<1>) -> Result<Vec<f64>> {
    let v = t.into_data().try_into_vec::<f32>().map_err(|e| anyhow::anyhow!("cannot read tensor: {e:?}"))?;
    Ok(v.into_iter().map(f64::from).collect())
}

fn read3(t: Tensor<3>) -> Result<Vec<f64>> {
    read(t.flatten::<1>(0, 2))
}
