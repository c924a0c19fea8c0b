//! The bridge samplers. [`SamplerKind::Heun`] is `karras_sample` → `sample_heun` exactly (spec
//! §3.3): Heun with the reference's downward churn half-step, guidance, clipping and a final Euler
//! step; Euler is its first-order variant. [`SamplerKind::Ancestral`] and [`SamplerKind::Dbim`]
//! spend one network call per step and stay right at few steps, where the reference's churn turns
//! into noise (`shared/reference/sampler`; the exact-denoiser tests in `exact_tests.rs` pin what
//! each does at k = 1, 2, 4, 7, 10).
//!
//! It is generic over the denoiser (any `(x, σ) → D(x, σ)`) and over its noise source, so tests run
//! it with a toy denoiser and fixed noise, and the model plugs in its preconditioned UNet.

use burn::tensor::{Device, Tensor};
use rand::Rng;

use super::sigmas::karras_sigmas;
use crate::config::{BridgeConfig, SamplerKind};

/// Everything the sampler needs besides the denoiser and the noise.
#[derive(Debug, Clone, PartialEq)]
pub struct SamplerSettings {
    /// Number of steps k.
    pub steps: usize,
    /// Smallest grid σ.
    pub sigma_min: f64,
    /// T = σ_max used by the h-transform term; the grid starts at σ_max − 1e-4 (spec §10 #4).
    pub sigma_max: f64,
    /// Karras ρ.
    pub rho: f64,
    /// Churn ratio r (0 disables the stochastic half-step).
    pub churn_step_ratio: f64,
    /// Guidance weight w on the h-transform term.
    pub guidance: f64,
    /// Clamp D̂ and the final x to [-1, 1].
    pub clip: bool,
    /// Which sampler walks the grid.
    pub kind: SamplerKind,
    /// The last nonzero σ of the grid (the reference: `sigma_min`).
    pub grid_sigma_min: f64,
    /// Keep every intermediate x (for visualising the denoising path).
    pub record_path: bool,
}

impl SamplerSettings {
    /// Settings for `steps` steps from a bridge config.
    pub fn from_config(c: &BridgeConfig, steps: usize) -> Self {
        Self {
            steps,
            sigma_min: c.sigma_min,
            sigma_max: c.sigma_max,
            rho: c.rho,
            churn_step_ratio: c.churn_step_ratio,
            guidance: c.guidance,
            clip: c.clip_denoised,
            kind: c.sampler,
            grid_sigma_min: c.sampler_sigma_min.unwrap_or(c.sigma_min),
            record_path: false,
        }
    }

    /// The same settings with another sampler kind.
    pub fn with_kind(mut self, kind: SamplerKind) -> Self {
        self.kind = kind;
        self
    }

    /// The σ grid, `steps + 1` values ending in 0.
    pub fn sigmas(&self) -> Vec<f64> {
        karras_sigmas(self.steps, self.grid_sigma_min, self.sigma_max - 1e-4, self.rho)
    }

    /// Network evaluations one call costs: 3k − 1 for Heun with churn, 2k − 1 without churn;
    /// k for Euler without churn, the ancestral and the DBIM samplers.
    pub fn nfe(&self) -> usize {
        let churn = usize::from(self.churn_step_ratio > 0.0);
        match self.kind {
            SamplerKind::Heun => self.steps * (2 + churn) - 1,
            SamplerKind::Euler => self.steps * (1 + churn),
            SamplerKind::Ancestral | SamplerKind::Dbim => self.steps,
        }
    }
}

/// The preconditioned denoiser D(x, σ) the sampler integrates with.
pub trait Denoiser {
    /// D(x, σ) for a batch `x: [N, T, 2]` at one noise level σ; returns `[N, T, 2]`.
    fn denoise(&mut self, x: Tensor<3>, sigma: f64) -> Tensor<3>;
}

impl<F: FnMut(Tensor<3>, f64) -> Tensor<3>> Denoiser for F {
    fn denoise(&mut self, x: Tensor<3>, sigma: f64) -> Tensor<3> {
        self(x, sigma)
    }
}

/// Where the churn step's Gaussian noise comes from.
pub trait NoiseSource {
    /// A standard-normal tensor of `shape` on `device`.
    fn standard_normal(&mut self, shape: [usize; 3], device: &Device) -> Tensor<3>;
}

/// Noise drawn on the host from a seeded RNG: identical on every backend, so a sample is a
/// function of (seed, inputs) alone.
#[derive(Debug, Clone)]
pub struct HostNoise<R>(pub R);

impl<R: Rng> NoiseSource for HostNoise<R> {
    fn standard_normal(&mut self, shape: [usize; 3], device: &Device) -> Tensor<3> {
        crate::prior::normal(shape, &mut self.0, device)
    }
}

/// What one sampler call returns.
#[derive(Debug, Clone)]
pub struct SampleOutput {
    /// The final sample x_0, `[N, T, 2]` (clamped when `clip`).
    pub x: Tensor<3>,
    /// Network evaluations spent.
    pub nfe: usize,
    /// Every intermediate x (only when `record_path`), starting with x_T.
    pub path: Vec<Tensor<3>>,
}

/// ODE drift with guidance: `d = (x − D̂)/σ + w·σ·(x_T − x)/(T² − σ²)` (spec §3.3 step 3).
pub fn ode_drift(x: Tensor<3>, denoised: Tensor<3>, x_end: Tensor<3>, sigma: f64, t_max: f64, w: f64) -> Tensor<3> {
    let h = w * sigma / (t_max * t_max - sigma * sigma);
    (x.clone() - denoised) / sigma + (x_end - x) * h
}

/// Churn (SDE) drift without the h-term: `d₁ = 2(x − D̂)/σ` (spec §3.3 step 4).
pub fn sde_drift(x: Tensor<3>, denoised: Tensor<3>, sigma: f64) -> Tensor<3> {
    (x - denoised) * (2.0 / sigma)
}

/// Runs the bridge from `x_end` (the prior sample x_T, `[N, T, 2]`) to x_0 with the settings'
/// sampler.
pub fn sample(
    settings: &SamplerSettings,
    denoiser: &mut impl Denoiser,
    x_end: Tensor<3>,
    noise: &mut impl NoiseSource,
) -> SampleOutput {
    match settings.kind {
        SamplerKind::Heun | SamplerKind::Euler => sample_karras(settings, denoiser, x_end, noise),
        SamplerKind::Ancestral | SamplerKind::Dbim => sample_one_call_per_step(settings, denoiser, x_end, noise),
    }
}

/// The one-network-call-per-step samplers. Both query D̂ once at each grid σ_i and move to σ_{i+1}:
/// - ancestral: x ← x̂_0 + r(x − x̂_0) + √(u²(1 − r))·ε with r = u²/t² (t = σ_i, u = σ_{i+1});
/// - DBIM (η = 0): x ← a_u·x_T + b_u·x̂_0 + s_u·ε̂, with ε fresh on the first step and afterwards
///   the noise the current x implies, ε̂ = (x − a_t·x_T − b_t·x̂_0)/s_t (a = t²/T², b = 1 − a,
///   s = t√(1 − a), the bridge marginal of spec §3.1).
///
/// At u = 0 both return x̂_0, so the last step is the denoiser's answer at the grid's last σ.
fn sample_one_call_per_step(
    settings: &SamplerSettings,
    denoiser: &mut impl Denoiser,
    x_end: Tensor<3>,
    noise: &mut impl NoiseSource,
) -> SampleOutput {
    let sigmas = settings.sigmas();
    let device = x_end.device();
    let shape = x_end.dims();
    let t_max2 = settings.sigma_max * settings.sigma_max;
    let marginal = |t: f64| {
        let a = t * t / t_max2;
        (a, 1.0 - a, t * (1.0 - a).max(0.0).sqrt())
    };
    let mut x = x_end.clone();
    let mut path = Vec::new();
    if settings.record_path {
        path.push(x.clone());
    }
    for i in 0..settings.steps {
        let (t, u) = (sigmas[i], sigmas[i + 1]);
        let d = denoiser.denoise(x.clone(), t);
        let x0 = if settings.clip { d.clamp(-1.0, 1.0) } else { d };
        x = if u == 0.0 {
            x0
        } else {
            match settings.kind {
                SamplerKind::Dbim => {
                    let (a_u, b_u, s_u) = marginal(u);
                    let eps = if i == 0 {
                        noise.standard_normal(shape, &device)
                    } else {
                        let (a_t, b_t, s_t) = marginal(t);
                        (x - x_end.clone() * a_t - x0.clone() * b_t) / s_t
                    };
                    x_end.clone() * a_u + x0 * b_u + eps * s_u
                }
                _ => {
                    let r = u * u / (t * t);
                    let std = (u * u * (1.0 - r)).max(0.0).sqrt();
                    x0.clone() + (x - x0) * r + noise.standard_normal(shape, &device) * std
                }
            }
        };
        if settings.record_path {
            path.push(x.clone());
        }
    }
    let x = if settings.clip { x.clamp(-1.0, 1.0) } else { x };
    SampleOutput { x, nfe: settings.steps, path }
}

/// `sample_heun` (and its Euler variant): the reference's sampler, step for step.
fn sample_karras(
    settings: &SamplerSettings,
    denoiser: &mut impl Denoiser,
    x_end: Tensor<3>,
    noise: &mut impl NoiseSource,
) -> SampleOutput {
    let sigmas = settings.sigmas();
    let device = x_end.device();
    let shape = x_end.dims();
    let clip = settings.clip;
    let t_max = settings.sigma_max;
    let w = settings.guidance;
    let mut nfe = 0usize;
    let mut d_hat = |x: Tensor<3>, s: f64, nfe: &mut usize| {
        *nfe += 1;
        let d = denoiser.denoise(x, s);
        if clip { d.clamp(-1.0, 1.0) } else { d }
    };
    let mut x = x_end.clone();
    let mut path = Vec::new();
    if settings.record_path {
        path.push(x.clone());
    }
    for i in 0..settings.steps {
        let (s_i, s_next) = (sigmas[i], sigmas[i + 1]);
        let mut s_hat = s_i;
        if settings.churn_step_ratio > 0.0 {
            // The reference's churn moves *down* to σ̂ between σ_i and σ_{i+1} with an SDE step.
            s_hat = s_i + settings.churn_step_ratio * (s_next - s_i);
            let d = d_hat(x.clone(), s_i, &mut nfe);
            let dt = s_hat - s_i;
            let eps = noise.standard_normal(shape, &device);
            x = x.clone() + sde_drift(x, d, s_i) * dt + eps * (dt.abs().sqrt() * (2.0 * s_i).sqrt());
        }
        let d = ode_drift(x.clone(), d_hat(x.clone(), s_hat, &mut nfe), x_end.clone(), s_hat, t_max, w);
        let dt = s_next - s_hat;
        if s_next == 0.0 || settings.kind == SamplerKind::Euler {
            x = x + d * dt;
        } else {
            let x2 = x.clone() + d.clone() * dt;
            let d2 = ode_drift(x2.clone(), d_hat(x2, s_next, &mut nfe), x_end.clone(), s_next, t_max, w);
            x = x + (d + d2) * (0.5 * dt);
        }
        if settings.record_path {
            path.push(x.clone());
        }
    }
    let x = if clip { x.clamp(-1.0, 1.0) } else { x };
    SampleOutput { x, nfe, path }
}

#[cfg(test)]
#[path = "exact_tests.rs"]
mod exact_tests;

#[cfg(test)]
mod tests {
    use super::*;

    fn dev() -> Device {
        Device::flex()
    }

    fn t(v: &[f32]) -> Tensor<3> {
        Tensor::<1>::from_floats(v, &dev()).reshape([1, v.len() / 2, 2])
    }

    fn assert_close(a: &Tensor<3>, b: &[f32], tol: f32) {
        let got = a.clone().into_data().try_into_vec::<f32>().unwrap_or_default();
        assert_eq!(got.len(), b.len());
        for (g, w) in got.iter().zip(b) {
            assert!((g - w).abs() <= tol * w.abs().max(1e-3), "{got:?} vs {b:?}");
        }
    }

    /// A noise source that must never be called (churn disabled).
    struct NoNoise;
    impl NoiseSource for NoNoise {
        fn standard_normal(&mut self, _: [usize; 3], _: &Device) -> Tensor<3> {
            panic!("noise drawn without churn")
        }
    }

    /// Fixed noise: returns `value` everywhere and counts calls.
    struct ConstNoise(f32, usize);
    impl NoiseSource for ConstNoise {
        fn standard_normal(&mut self, shape: [usize; 3], device: &Device) -> Tensor<3> {
            self.1 += 1;
            Tensor::full(shape, self.0, device)
        }
    }

    fn settings(kind: SamplerKind, churn: f64, clip: bool, steps: usize) -> SamplerSettings {
        let mut s = SamplerSettings::from_config(&BridgeConfig::reference(), steps);
        s.kind = kind;
        s.churn_step_ratio = churn;
        s.clip = clip;
        s
    }

    /// ddbm-vectors.md §6.
    #[test]
    fn drift_variants_match_reference() {
        let (x, d, xt) = (t(&[0.2, -0.4]), t(&[0.1, 0.1]), t(&[0.5, 0.5]));
        assert_close(&ode_drift(x.clone(), d.clone(), xt.clone(), 2.0, 10.0, 1.0), &[0.05625, -0.23125], 1e-5);
        assert_close(&ode_drift(x.clone(), d.clone(), xt, 2.0, 10.0, 0.5), &[0.053125, -0.240625], 1e-5);
        assert_close(&sde_drift(x, d, 2.0), &[0.1, -0.5], 1e-5);
    }

    /// ddbm-vectors.md §4a: Euler, D(x) = 0.5x, no churn, no clamp; every intermediate x.
    #[test]
    fn euler_trajectory_matches_reference() {
        let mut s = settings(SamplerKind::Euler, 0.0, false, 10);
        s.record_path = true;
        let out = sample(&s, &mut |x: Tensor<3>, _s: f64| x * 0.5, t(&[0.8, -0.6, 0.3, 1.5]), &mut NoNoise);
        let want: [[f32; 4]; 10] = [
            [0.626212, -0.469659, 0.234829, 1.17415],
            [0.443665, -0.332749, 0.166374, 0.831872],
            [0.316182, -0.237136, 0.118568, 0.592841],
            [0.226222, -0.169666, 0.0848331, 0.424166],
            [0.159942, -0.119957, 0.0599783, 0.299892],
            [0.110147, -0.0826101, 0.0413051, 0.206525],
            [0.0730556, -0.0547917, 0.0273959, 0.136979],
            [0.0462016, -0.0346512, 0.0173256, 0.0866281],
            [0.0275809, -0.0206857, 0.0103429, 0.0517143],
            [0.0137904, -0.0103428, 0.00517142, 0.0258571],
        ];
        assert_eq!(out.path.len(), 11);
        for (i, w) in want.iter().enumerate() {
            assert_close(&out.path[i + 1], w, 1e-5);
        }
        assert_eq!(out.nfe, 10);
    }

    /// Heun with churn, written out by hand for k = 1 and k = 2 with D(x) = 0.5x and noise ≡ 0.3.
    #[test]
    fn heun_with_churn_matches_hand_computation() {
        let t_max = 10.0f64;
        let r = 0.33f64;
        let xt = [0.8f64, -0.6];
        let drift = |x: f64, s: f64, xe: f64| (x - 0.5 * x) / s + (xe - x) * s / (t_max * t_max - s * s);
        let grid = karras_sigmas(2, 0.002, t_max - 1e-4, 7.0);
        let mut want = xt;
        for (k, xe) in xt.iter().enumerate() {
            let mut x = *xe;
            for i in 0..2 {
                let (si, sn) = (grid[i], grid[i + 1]);
                let sh = si + r * (sn - si);
                let dt = sh - si;
                x += 2.0 * (x - 0.5 * x) / si * dt + 0.3 * dt.abs().sqrt() * (2.0 * si).sqrt();
                let d = drift(x, sh, *xe);
                let dt = sn - sh;
                if sn == 0.0 {
                    x += d * dt;
                } else {
                    let x2 = x + d * dt;
                    x += 0.5 * (d + drift(x2, sn, *xe)) * dt;
                }
            }
            want[k] = x;
        }
        let mut noise = ConstNoise(0.3, 0);
        let s = settings(SamplerKind::Heun, r, false, 2);
        let out = sample(&s, &mut |x: Tensor<3>, _s: f64| x * 0.5, t(&[0.8, -0.6]), &mut noise);
        assert_close(&out.x, &[want[0] as f32, want[1] as f32], 1e-5);
        assert_eq!(out.nfe, 5);
        assert_eq!(noise.1, 2);
    }

    #[test]
    fn nfe_counts_follow_the_reference() {
        for (k, want) in [(1, 2), (4, 11), (7, 20), (10, 29)] {
            let s = settings(SamplerKind::Heun, 0.33, true, k);
            assert_eq!(s.nfe(), want);
            let mut calls = 0usize;
            let out = sample(
                &s,
                &mut |x: Tensor<3>, _s: f64| {
                    calls += 1;
                    x * 0.5
                },
                t(&[0.1, 0.2]),
                &mut ConstNoise(0.0, 0),
            );
            assert_eq!(out.nfe, want);
            assert_eq!(calls, want);
        }
        assert_eq!(settings(SamplerKind::Heun, 0.0, true, 10).nfe(), 19);
    }

    #[test]
    fn clip_bounds_denoiser_and_output() {
        let s = settings(SamplerKind::Heun, 0.33, true, 4);
        let mut seen_max = 0.0f32;
        let mut big = |x: Tensor<3>, _s: f64| x * 0.0 + 5.0;
        let rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(1);
        let out = sample(&s, &mut big, t(&[3.0, -3.0]), &mut HostNoise(rng));
        for v in out.x.into_data().try_into_vec::<f32>().unwrap_or_default() {
            seen_max = seen_max.max(v.abs());
        }
        assert!(seen_max <= 1.0);
    }
}
