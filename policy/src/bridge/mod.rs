//! The DDBM VE diffusion bridge (spec §3): preconditioning, loss weights, the bridge marginal, the
//! training loss, the σ distributions, and (in [`sampler`]) the Heun/Euler sampler.
//!
//! Notation: T = σ_max, σ_d = `sigma_data` (at x_0), σ_dT = `sigma_data_end` (at x_T), and σ (also t)
//! is the VE time. All per-σ scalars are computed on the host in f64: σ is drawn on the host in
//! training and is one scalar per step in sampling, so there is nothing to gain from tensor maths.

pub mod sampler;
pub mod sigmas;

use burn::tensor::{Device, Tensor};
use rand::Rng;

use crate::config::{BridgeConfig, SigmaSampler};

pub use sampler::{Denoiser, HostNoise, NoiseSource, SampleOutput, SamplerSettings};
pub use sigmas::karras_sigmas;

/// The σ-dependent scalars of the preconditioned denoiser
/// `D(x_t, σ) = c_skip·x_t + c_out·F(c_in·x_t, c_noise)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scalings {
    /// Weight of the skip connection.
    pub c_skip: f64,
    /// Weight of the network output.
    pub c_out: f64,
    /// Input scaling of x_t.
    pub c_in: f64,
}

/// The VE bridge with the reference's constants (`KarrasDenoiser(pred_mode="ve")`).
#[derive(Debug, Clone, PartialEq)]
pub struct VeBridge {
    /// Its configuration.
    pub config: BridgeConfig,
}

/// Result of [`VeBridge::loss`].
#[derive(Debug, Clone)]
pub struct BridgeLoss {
    /// The masked, weighted loss that is optimised (scalar, `[1]`).
    pub loss: Tensor<1>,
    /// Unweighted per-sample MSE of the denoised output, for logging (`[B]`).
    pub xs_mse: Tensor<1>,
}

impl VeBridge {
    /// A bridge from its configuration (validate the config first).
    pub fn new(config: BridgeConfig) -> Self {
        Self { config }
    }

    /// `get_bridge_scalings` for VE with cov_xy = 0.
    pub fn scalings(&self, sigma: f64) -> Scalings {
        let (sd, sdt, tt) = (self.config.sigma_data, self.config.sigma_data_end, self.config.sigma_max);
        let a_t = sigma * sigma / (tt * tt);
        let b_t = 1.0 - a_t;
        let c_t = sigma * sigma * b_t;
        let a = a_t * a_t * sdt * sdt + b_t * b_t * sd * sd + c_t;
        let c_in = 1.0 / a.sqrt();
        Scalings {
            c_skip: b_t * sd * sd / a,
            c_out: (a_t * a_t * sdt * sdt * sd * sd + sd * sd * c_t).sqrt() * c_in,
            c_in,
        }
    }

    /// The "karras" loss weight `1/σ² + 1/σ_d²`; non-finite (σ = 0) becomes 0 as the reference.
    pub fn weight(&self, sigma: f64) -> f64 {
        let w = 1.0 / (sigma * sigma) + 1.0 / (self.config.sigma_data * self.config.sigma_data);
        if w.is_finite() { w } else { 0.0 }
    }

    /// The UNet's "timestep": `1000·0.25·ln(σ + 1e-44)`, evaluated as the reference does in f32
    /// (where 1e-44 is a denormal, so σ = 0 gives −25333.3; harmless because c_out = 0 there).
    pub fn c_noise(sigma: f64) -> f32 {
        let s = sigma as f32 + 1e-44_f32;
        (250.0 * f64::from(s).ln()) as f32
    }

    /// Draws one training σ per sample with the configured sampler.
    pub fn sample_sigmas(&self, n: usize, rng: &mut impl Rng) -> Vec<f64> {
        match self.config.sigma_sampler {
            SigmaSampler::Integers { num_timesteps } => {
                (0..n).map(|_| (rng.random_range(0..num_timesteps) as f64).min(self.config.sigma_max)).collect()
            }
            SigmaSampler::Continuous => {
                (0..n).map(|_| rng.random_range(self.config.sigma_min..self.config.sigma_max)).collect()
            }
            SigmaSampler::LogNormal { p_mean, p_std } => (0..n).map(|_| self.log_normal(p_mean, p_std, rng)).collect(),
            SigmaSampler::SamplerGrid { max_steps } => {
                let grids = self.grids(max_steps);
                (0..n).map(|_| grid_sigma(&grids, rng)).collect()
            }
            SigmaSampler::LogNormalAndGrid { p_mean, p_std, grid_fraction, max_steps } => {
                let grids = self.grids(max_steps);
                (0..n)
                    .map(|_| {
                        if rng.random_bool(grid_fraction) {
                            grid_sigma(&grids, rng)
                        } else {
                            self.log_normal(p_mean, p_std, rng)
                        }
                    })
                    .collect()
            }
        }
    }

    /// One draw of ln σ ~ N(p_mean, p_std²), clamped to the sampler's range.
    fn log_normal(&self, p_mean: f64, p_std: f64, rng: &mut impl Rng) -> f64 {
        let z: f64 = rng.sample(rand_distr::StandardNormal);
        (p_mean + p_std * z).exp().clamp(self.config.sigma_min, self.config.sigma_max - 1e-4)
    }

    /// The σ grids of the configured sampler for k = 1..=max_steps.
    fn grids(&self, max_steps: usize) -> Vec<Vec<f64>> {
        (1..=max_steps).map(|k| self.sampler_settings(k).sigmas()).collect()
    }

    /// Bridge marginal sample `x_t = μ_t + s_t·noise` with μ_t = (t²/T²)x_T + (1 − t²/T²)x_0 and
    /// s_t = t·√(1 − t²/T²).
    ///
    /// # Shapes
    /// - `x0`, `x_end`, `noise`: `[B, T, 2]`; `sigmas`: B values.
    pub fn bridge_sample(&self, x0: Tensor<3>, x_end: Tensor<3>, noise: Tensor<3>, sigmas: &[f64]) -> Tensor<3> {
        let tt2 = self.config.sigma_max * self.config.sigma_max;
        let device = x0.device();
        let a = per_sample(sigmas.iter().map(|s| s * s / tt2), &device);
        let b = per_sample(sigmas.iter().map(|s| 1.0 - s * s / tt2), &device);
        let std = per_sample(sigmas.iter().map(|s| s * (1.0 - s * s / tt2).max(0.0).sqrt()), &device);
        x_end * a + x0 * b + noise * std
    }

    /// `training_bridge_losses` (spec §3.2): draws x_t from the bridge, denoises it with the raw
    /// network `f(c_in·x_t, c_noise)`, and returns the masked weighted MSE against x_0:
    /// `mean_b(w(σ_b)·mse_b·mask_b) / (mean_b(mask_b) + 0.01)`.
    ///
    /// # Shapes
    /// - `x0`, `x_end`, `noise`: `[B, T, 2]`; `sigmas`: B values; `action_mask`: `[B]` (0/1).
    /// - `f` receives `[B, T, 2]` and `[B]` and returns `[B, T, 2]`.
    pub fn loss(
        &self,
        x0: Tensor<3>,
        x_end: Tensor<3>,
        noise: Tensor<3>,
        sigmas: &[f64],
        action_mask: Tensor<1>,
        f: impl FnOnce(Tensor<3>, Tensor<1>) -> Tensor<3>,
    ) -> BridgeLoss {
        let device = x0.device();
        let x_t = self.bridge_sample(x0.clone(), x_end, noise, sigmas);
        let sc: Vec<Scalings> = sigmas.iter().map(|s| self.scalings(*s)).collect();
        let c_in = per_sample(sc.iter().map(|s| s.c_in), &device);
        let c_skip = per_sample(sc.iter().map(|s| s.c_skip), &device);
        let c_out = per_sample(sc.iter().map(|s| s.c_out), &device);
        let c_noise: Vec<f32> = sigmas.iter().map(|s| Self::c_noise(*s)).collect();
        let c_noise = Tensor::<1>::from_floats(c_noise.as_slice(), &device);
        let model_out = f(x_t.clone() * c_in, c_noise);
        let denoised = x_t * c_skip + model_out * c_out;
        let xs_mse = (denoised - x0).powi_scalar(2).mean_dim(2).mean_dim(1).flatten::<1>(0, 2);
        let weights: Vec<f32> = sigmas.iter().map(|s| self.weight(*s) as f32).collect();
        let weights = Tensor::<1>::from_floats(weights.as_slice(), &device);
        let per_sample_loss = xs_mse.clone() * weights;
        let loss = (per_sample_loss * action_mask.clone()).mean() / (action_mask.mean() + 0.01);
        BridgeLoss { loss, xs_mse }
    }

    /// Sampler settings for `steps` steps with this bridge's constants.
    pub fn sampler_settings(&self, steps: usize) -> SamplerSettings {
        SamplerSettings::from_config(&self.config, steps)
    }
}

/// A uniformly chosen grid, then one of its queried levels uniformly (its last entry is the 0 the
/// sampler steps to, never queried).
fn grid_sigma(grids: &[Vec<f64>], rng: &mut impl Rng) -> f64 {
    let grid = &grids[rng.random_range(0..grids.len())];
    grid[rng.random_range(0..grid.len() - 1)]
}

/// A `[B, 1, 1]` tensor of per-sample scalars, to broadcast over `[B, T, 2]`.
fn per_sample(values: impl Iterator<Item = f64>, device: &Device) -> Tensor<3> {
    let v: Vec<f32> = values.map(|x| x as f32).collect();
    let n = v.len();
    Tensor::<1>::from_floats(v.as_slice(), device).reshape([n, 1, 1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::BridgeConfig;
    use burn::tensor::{Device, TensorData, Tolerance};

    fn rel(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-5 * b.abs().max(1e-12) || (a - b).abs() < 1e-9
    }

    fn bridge() -> VeBridge {
        VeBridge::new(BridgeConfig::reference())
    }

    /// ddbm-vectors.md §1: (σ, c_skip, c_out, c_in, weight, c_noise f32).
    const PRECOND: [(f64, f64, f64, f64, f64, f64); 10] = [
        (0.0, 1.0, 0.0, 2.0, 0.0, -25333.3),
        (0.002, 0.999984, 0.00199998, 1.99998, 250004.0, -1553.65),
        (0.01, 0.999601, 0.00999801, 1.9996, 10004.0, -1151.29),
        (0.1, 0.961631, 0.0980628, 1.96135, 104.0, -575.646),
        (0.5, 0.500624, 0.353775, 1.41687, 8.0, -173.287),
        (1.0, 0.200397, 0.447663, 0.899824, 5.0, 0.0),
        (2.0, 0.0589565, 0.485644, 0.495633, 4.25, 173.287),
        (5.0, 0.00991736, 0.498137, 0.229984, 4.04, 402.359),
        (9.0, 0.0030521, 0.499855, 0.253485, 4.01235, 549.306),
        (9.9999, 1.9842e-05, 0.5, 1.99209, 4.01, 575.644),
    ];

    #[test]
    fn preconditioning_matches_reference() {
        let b = bridge();
        for (s, skip, out, cin, w, cn) in PRECOND {
            let sc = b.scalings(s);
            // The table is printed to 6 significant digits: compare at that resolution.
            let close6 = |a: f64, r: f64| (a - r).abs() <= 5e-6 * r.abs().max(1e-30) + 1e-12;
            assert!(close6(sc.c_skip, skip), "c_skip({s}) = {}", sc.c_skip);
            assert!(close6(sc.c_out, out), "c_out({s}) = {}", sc.c_out);
            assert!(close6(sc.c_in, cin), "c_in({s}) = {}", sc.c_in);
            assert!(close6(b.weight(s), w), "w({s}) = {}", b.weight(s));
            assert!(close6(f64::from(VeBridge::c_noise(s)), cn), "c_noise({s}) = {}", VeBridge::c_noise(s));
        }
    }

    /// ddbm-vectors.md §2: x0 = [0.3, -0.2], xT = [-0.7, 0.9].
    #[test]
    fn bridge_marginal_and_loss_match_reference() {
        let dev = Device::flex();
        let b = bridge();
        // (σ, μ_t, μ_t + std_t, xs_mse with F = 0, weighted mse)
        type Row = (f64, [f32; 2], [f32; 2], f64, f64);
        let rows: [Row; 6] = [
            (0.0, [0.3, -0.2], [0.3, -0.2], 0.0, 0.0),
            (1.0, [0.29, -0.189], [1.28499, 0.805987], 0.0423964, 0.211982),
            (2.5, [0.2375, -0.13125], [2.65811, 2.28936], 0.0612963, 0.254993),
            (5.0, [0.05, 0.075], [4.38013, 4.40513], 0.0650004, 0.262602),
            (9.0, [-0.51, 0.691], [3.41301, 4.61401], 0.0658922, 0.264382),
            (9.9999, [-0.69998, 0.899978], [-0.655259, 0.944699], 0.0650077, 0.260681),
        ];
        let x0 = || Tensor::<1>::from_floats([0.3, -0.2], &dev).reshape([1, 1, 2]);
        let xt = || Tensor::<1>::from_floats([-0.7, 0.9], &dev).reshape([1, 1, 2]);
        let tol = Tolerance::relative(1e-5).set_absolute(1e-6);
        for (s, mu, mu_std, xs_mse, weighted) in rows {
            let m = b.bridge_sample(x0(), xt(), Tensor::zeros([1, 1, 2], &dev), &[s]);
            m.into_data().assert_approx_eq::<f32>(&TensorData::new(mu.to_vec(), [1, 1, 2]), tol);
            let m1 = b.bridge_sample(x0(), xt(), Tensor::ones([1, 1, 2], &dev), &[s]);
            m1.into_data().assert_approx_eq::<f32>(&TensorData::new(mu_std.to_vec(), [1, 1, 2]), tol);
            // F = 0, noise = 0: denoised = c_skip·μ_t; the weighted loss with mask 1 is
            // w·mse / (1 + 0.01).
            let out = b
                .loss(x0(), xt(), Tensor::zeros([1, 1, 2], &dev), &[s], Tensor::ones([1], &dev), |x, _| x.zeros_like());
            let mse = f64::from(out.xs_mse.into_scalar::<f32>());
            assert!(rel(mse, xs_mse) || (mse - xs_mse).abs() < 1e-6, "xs_mse({s}) = {mse}");
            let loss = f64::from(out.loss.into_scalar::<f32>()) * 1.01;
            assert!((loss - weighted).abs() <= 1e-5 * weighted.max(1e-6) + 1e-6, "loss({s}) = {loss}");
        }
    }

    #[test]
    fn sigma_samplers_follow_config() {
        use rand::SeedableRng;
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let b = bridge();
        let s = b.sample_sigmas(2000, &mut rng);
        assert!(s.iter().all(|v| v.fract() == 0.0 && (0.0..=9.0).contains(v)));
        for k in 0..10 {
            assert!(s.contains(&(k as f64)), "integer σ {k} never drawn");
        }
        let mut cfg = BridgeConfig::reference();
        cfg.sigma_sampler = SigmaSampler::Continuous;
        let s = VeBridge::new(cfg.clone()).sample_sigmas(2000, &mut rng);
        assert!(s.iter().all(|v| (0.002..10.0).contains(v)));
        assert!(s.iter().any(|v| v.fract() != 0.0));

        cfg.sigma_sampler = SigmaSampler::LogNormal { p_mean: -1.2, p_std: 1.2 };
        let mut s = VeBridge::new(cfg.clone()).sample_sigmas(20_000, &mut rng);
        assert!(s.iter().all(|v| (0.002..=9.9999).contains(v)));
        s.sort_by(f64::total_cmp);
        let median = s[s.len() / 2];
        assert!((median.ln() + 1.2).abs() < 0.05, "median σ {median} is not e^-1.2");
        let below_one = s.iter().filter(|v| **v < 1.0).count() as f64 / s.len() as f64;
        assert!((below_one - 0.841).abs() < 0.02, "P(σ < 1) = {below_one}, expected Φ(1.2/1.2) = 0.841");

        cfg.sigma_sampler = SigmaSampler::SamplerGrid { max_steps: 4 };
        cfg.sampler_sigma_min = Some(0.1);
        let bridge = VeBridge::new(cfg);
        let allowed: Vec<f64> =
            (1..=4).flat_map(|k| bridge.sampler_settings(k).sigmas()).filter(|s| *s > 0.0).collect();
        let s = bridge.sample_sigmas(4000, &mut rng);
        assert!(s.iter().all(|v| allowed.contains(v)), "a σ the sampler never queries was drawn");
        for a in &allowed {
            assert!(s.contains(a), "grid σ {a} never drawn");
        }

        let mut cfg = BridgeConfig::reference();
        cfg.sigma_sampler =
            SigmaSampler::LogNormalAndGrid { p_mean: -1.2, p_std: 1.2, grid_fraction: 0.2, max_steps: 4 };
        let s = VeBridge::new(cfg).sample_sigmas(20_000, &mut rng);
        // σ_max − 1e-4 starts every grid: a quarter of the grid draws (k = 1..4 have 1..4 levels,
        // the first always σ_max − 1e-4, so 1/4·(1 + 1/2 + 1/3 + 1/4) ≈ 0.52 of them).
        let at_start = s.iter().filter(|v| (**v - 9.9999).abs() < 1e-9).count() as f64 / s.len() as f64;
        assert!((at_start - 0.2 * 0.5208).abs() < 0.015, "share at the grid's start {at_start}");
        assert!(s.iter().all(|v| (0.002..=9.9999).contains(v)));
    }

    #[test]
    fn masked_samples_carry_no_loss() {
        let dev = Device::flex();
        let b = bridge();
        let x0 = Tensor::<3>::ones([2, 8, 2], &dev);
        let xt = Tensor::<3>::zeros([2, 8, 2], &dev);
        let mask = Tensor::<1>::from_floats([1.0, 0.0], &dev);
        let one = b.loss(x0.clone(), xt.clone(), xt.clone(), &[3.0, 3.0], mask, |x, _| x.zeros_like());
        let solo = b.loss(
            x0.narrow(0, 0, 1),
            xt.clone().narrow(0, 0, 1),
            xt.narrow(0, 0, 1),
            &[3.0],
            Tensor::ones([1], &dev),
            |x, _| x.zeros_like(),
        );
        // mean(ℓ·m)/(mean(m)+0.01) with m = [1, 0]: ℓ_0/2 / 0.51 vs ℓ_0 / 1.01.
        let a = one.loss.into_scalar::<f32>() * 0.51 * 2.0;
        let c = solo.loss.into_scalar::<f32>() * 1.01;
        assert!((a - c).abs() < 1e-5 * c.abs(), "{a} vs {c}");
    }
}
