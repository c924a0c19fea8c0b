//! Every sampler run with the *exact* denoiser of a known data distribution, so whatever goes wrong
//! belongs to the sampler, not to a network (the Rust twin of `shared/reference/sampler`).
//!
//! Data per coordinate: unimodal N(0.2, 0.1²), or a two-way choice ½N(−0.4, 0.05²) + ½N(0.4, 0.05²).
//! Prior x_T ~ N(0, 1), independent of x_0. The network never sees x_T, so the best denoiser it can
//! approach is E[x_0 | x_t], with x_T folded into the noise: x_t = b·x_0 + n, n ~ N(0, a² + s²)
//! (a = t²/T², b = 1 − a, s² = t²(1 − a)).
//!
//! What is pinned here:
//! - the product default (the `small` preset's sampler) at every k ≥ 4 keeps the mean within 0.02,
//!   adds no spread (≤ 1.25× the data's), keeps both modes (each ≥ 40 % of samples, spread ≥ 0.8×
//!   the data's); at k ≤ 2 it is never noise, and at k = 2 it keeps both modes too;
//! - the reference (Heun + churn 0.33) returns noise at k ≤ 2 and is too wide at k = 4 — its known
//!   failure, kept as a documented property — and is right from k = 7;
//! - with the reference grid (last σ 0.002) the one-call samplers collapse to the conditional mean
//!   at k ≤ 2, which is why the default grid ends at σ = 0.1.

use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand::rngs::StdRng;

use super::*;
use crate::config::{BridgeConfig, PolicyConfig};

/// Rows of 8×2 coordinates per run: 12,000 independent draws.
const ROWS: usize = 750;

/// A Gaussian mixture per coordinate, with its exact bridge denoiser.
struct Mixture {
    weights: Vec<f64>,
    means: Vec<f64>,
    sds: Vec<f64>,
}

impl Mixture {
    fn unimodal() -> Self {
        Self { weights: vec![1.0], means: vec![0.2], sds: vec![0.1] }
    }

    fn two_modes() -> Self {
        Self { weights: vec![0.5, 0.5], means: vec![-0.4, 0.4], sds: vec![0.05, 0.05] }
    }

    /// Standard deviation of the data itself.
    fn sd(&self) -> f64 {
        let mean: f64 = self.weights.iter().zip(&self.means).map(|(w, m)| w * m).sum();
        let second: f64 =
            self.weights.iter().zip(&self.means).zip(&self.sds).map(|((w, m), s)| w * (m * m + s * s)).sum();
        (second - mean * mean).sqrt()
    }

    /// E[x_0 | x_t] for the bridge with end time `t_max`.
    fn denoise(&self, x: f64, t: f64, t_max: f64) -> f64 {
        let a = t * t / (t_max * t_max);
        let b = 1.0 - a;
        let v = a * a + t * t * (1.0 - a);
        let comps: Vec<(f64, f64)> = (0..self.weights.len())
            .map(|j| {
                let var = b * b * self.sds[j] * self.sds[j] + v;
                let logp = self.weights[j].ln() - 0.5 * var.ln() - 0.5 * (x - b * self.means[j]).powi(2) / var;
                let post_mean = self.means[j] + (b * self.sds[j] * self.sds[j] / var) * (x - b * self.means[j]);
                (logp, post_mean)
            })
            .collect();
        let max = comps.iter().map(|c| c.0).fold(f64::NEG_INFINITY, f64::max);
        let (num, den) = comps.iter().fold((0.0, 0.0), |(n, d), (lp, m)| {
            let p = (lp - max).exp();
            (n + p * m, d + p)
        });
        num / den
    }
}

/// Summary of the generated coordinates.
#[derive(Debug)]
struct Stats {
    mean: f64,
    sd: f64,
    share_below_zero: f64,
}

fn run(settings: &SamplerSettings, data: &Mixture, seed: u64) -> (Stats, usize) {
    let dev = Device::flex();
    let mut rng = StdRng::seed_from_u64(seed);
    let x_end = crate::prior::normal([ROWS, 8, 2], &mut rng, &dev);
    let t_max = settings.sigma_max;
    let mut denoise = |x: Tensor<3>, sigma: f64| {
        let shape = x.dims();
        let host = x.into_data().try_into_vec::<f32>().unwrap_or_default();
        let out: Vec<f32> = host.iter().map(|v| data.denoise(f64::from(*v), sigma, t_max) as f32).collect();
        Tensor::from_data(TensorData::new(out, shape), &dev)
    };
    let out = sample(settings, &mut denoise, x_end, &mut HostNoise(StdRng::seed_from_u64(seed + 1)));
    let v: Vec<f64> =
        out.x.into_data().try_into_vec::<f32>().unwrap_or_default().iter().map(|x| f64::from(*x)).collect();
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    let share_below_zero = v.iter().filter(|x| **x < 0.0).count() as f64 / n;
    (Stats { mean, sd, share_below_zero }, out.nfe)
}

fn reference_settings(k: usize) -> SamplerSettings {
    SamplerSettings::from_config(&BridgeConfig::reference(), k)
}

fn default_settings(k: usize) -> SamplerSettings {
    SamplerSettings::from_config(&PolicyConfig::small().bridge, k)
}

/// The product default keeps the mean, adds no spread and keeps both modes at every k ≥ 4.
fn assert_right(settings: &SamplerSettings, what: &str) {
    let k = settings.steps;
    let uni = Mixture::unimodal();
    let (s, _) = run(settings, &uni, 10 + k as u64);
    assert!((s.mean - 0.2).abs() <= 0.02, "{what} k={k}: unimodal mean {s:?}");
    assert!(s.sd <= 1.25 * uni.sd(), "{what} k={k}: unimodal spread {s:?} over 1.25× the data's");
    let two = Mixture::two_modes();
    let (s, _) = run(settings, &two, 20 + k as u64);
    assert!(s.share_below_zero >= 0.4 && s.share_below_zero <= 0.6, "{what} k={k}: a mode was dropped {s:?}");
    assert!(s.sd >= 0.8 * two.sd(), "{what} k={k}: two-mode spread {s:?} under 0.8× the data's {}", two.sd());
    assert!(s.sd <= 1.25 * two.sd(), "{what} k={k}: two-mode spread {s:?} over 1.25× the data's");
}

#[test]
fn the_default_sampler_is_right_from_four_steps() {
    for k in [4, 7, 10] {
        let s = default_settings(k);
        assert_eq!(s.nfe(), k, "one network call per step");
        assert_right(&s, "default");
    }
}

#[test]
fn the_default_sampler_is_never_noise_at_one_or_two_steps() {
    let uni = Mixture::unimodal();
    let two = Mixture::two_modes();
    for k in [1, 2] {
        let (s, nfe) = run(&default_settings(k), &uni, 30 + k as u64);
        assert_eq!(nfe, k);
        assert!((s.mean - 0.2).abs() <= 0.02 && s.sd <= uni.sd(), "k={k}: unimodal {s:?}");
        let (s, _) = run(&default_settings(k), &two, 40 + k as u64);
        assert!(s.sd <= two.sd() * 1.05, "k={k}: two-mode wider than the data {s:?}");
        assert!((0.4..=0.6).contains(&s.share_below_zero), "k={k}: two-mode {s:?}");
    }
    // k = 1 is the conditional mean (the MSE floor); k = 2 beats it by keeping both modes.
    let (s, _) = run(&default_settings(1), &two, 51);
    assert!(s.sd < 0.02, "k=1 is the conditional mean: {s:?}");
    let (s, _) = run(&default_settings(2), &two, 52);
    assert!(s.sd >= 0.25, "k=2 keeps most of the two modes' spread: {s:?}");
}

#[test]
fn the_reference_sampler_is_noise_at_few_steps_and_right_at_seven() {
    let uni = Mixture::unimodal();
    for k in [1, 2] {
        let (s, nfe) = run(&reference_settings(k), &uni, 60 + k as u64);
        assert_eq!(nfe, 3 * k - 1);
        // The churn half-step's noise reaches the action: most coordinates are clamped at ±1.
        assert!(s.sd > 0.8, "k={k}: the reference's known failure changed {s:?}");
    }
    let (s, _) = run(&reference_settings(4), &uni, 64);
    assert!(s.sd > 2.5 * uni.sd(), "k=4: the reference is known to be far too wide, got {s:?}");
    for k in [7, 10] {
        let (s, _) = run(&reference_settings(k), &uni, 60 + k as u64);
        assert!((s.mean - 0.2).abs() <= 0.02 && s.sd <= 1.5 * uni.sd(), "k={k}: {s:?}");
    }
}

#[test]
fn one_call_samplers_on_the_reference_grid_collapse_at_two_steps() {
    let two = Mixture::two_modes();
    for kind in [SamplerKind::Ancestral, SamplerKind::Dbim] {
        let (s, _) = run(&reference_settings(2).with_kind(kind), &two, 70);
        assert!(s.sd < 0.02, "{kind}: with the grid ending at 0.002 k=2 is the conditional mean, got {s:?}");
        for k in [4, 7, 10] {
            let settings = reference_settings(k).with_kind(kind);
            assert_eq!(settings.nfe(), k);
            assert_right(&settings, kind.name());
        }
    }
}

#[test]
fn dbim_is_right_from_four_steps_on_the_default_grid() {
    for k in [4, 7, 10] {
        assert_right(&default_settings(k).with_kind(SamplerKind::Dbim), "dbim");
    }
}

#[test]
fn the_probability_flow_ode_returns_the_mean_in_one_step() {
    let mut s = reference_settings(1);
    s.churn_step_ratio = 0.0;
    let (st, nfe) = run(&s, &Mixture::two_modes(), 80);
    assert_eq!(nfe, 1);
    assert!(st.sd < 0.02 && st.mean.abs() < 0.02, "{st:?}");
}
