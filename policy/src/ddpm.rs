//! The NoMaD baseline's noise scheduler: diffusers 0.11.1
//! `DDPMScheduler(num_train_timesteps=10, beta_schedule="squaredcos_cap_v2", clip_sample=True,
//! prediction_type="epsilon")` (spec §3.6), with its exact timestep selection and step rule.
//!
//! diffusers keeps betas and ᾱ in f32; so do we, because ᾱ_9 = ᾱ_8·(1 − 0.999) is visibly different
//! in f32 (2.40914e-5) and f64 (2.40917e-5).

use burn::tensor::{Device, Tensor};

use crate::bridge::NoiseSource;

/// The DDPM noise schedule and sampler step.
#[derive(Debug, Clone, PartialEq)]
pub struct DdpmScheduler {
    /// β_t, t = 0..N−1.
    pub betas: Vec<f32>,
    /// α_t = 1 − β_t.
    pub alphas: Vec<f32>,
    /// ᾱ_t = Π_{s ≤ t} α_s.
    pub alphas_cumprod: Vec<f32>,
    /// Clamp the predicted x_0 to [-1, 1] in each step.
    pub clip_sample: bool,
}

impl DdpmScheduler {
    /// `squaredcos_cap_v2` betas (`betas_for_alpha_bar` with max β 0.999) over `n` train steps.
    pub fn new(num_train_timesteps: usize, clip_sample: bool) -> Self {
        let n = num_train_timesteps;
        let alpha_bar = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        let betas: Vec<f32> = (0..n)
            .map(|i| {
                let (t1, t2) = (i as f64 / n as f64, (i + 1) as f64 / n as f64);
                (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(0.999) as f32
            })
            .collect();
        let alphas: Vec<f32> = betas.iter().map(|b| 1.0 - b).collect();
        let mut acc = 1.0f32;
        let alphas_cumprod = alphas
            .iter()
            .map(|a| {
                acc *= a;
                acc
            })
            .collect();
        Self { betas, alphas, alphas_cumprod, clip_sample }
    }

    /// Number of training timesteps N.
    pub fn num_train_timesteps(&self) -> usize {
        self.betas.len()
    }

    /// diffusers 0.11.1 `set_timesteps(k)`: `arange(0, N, N // k)[::-1]`. For N = 10 this gives
    /// 10 steps for both k = 10 and k = 7, and `[8, 6, 4, 2, 0]` for k = 4 (spec §3.6).
    pub fn timesteps(&self, k: usize) -> Vec<usize> {
        let n = self.num_train_timesteps();
        let ratio = (n / k.clamp(1, n)).max(1);
        (0..n).step_by(ratio).rev().collect()
    }

    /// Forward process `x_t = √ᾱ_t·x_0 + √(1 − ᾱ_t)·ε`, one timestep per sample.
    ///
    /// # Shapes
    /// - `x0`, `noise`: `[B, T, 2]`; `timesteps`: B values.
    pub fn add_noise(&self, x0: Tensor<3>, noise: Tensor<3>, timesteps: &[usize]) -> Tensor<3> {
        let device = x0.device();
        let a = per_sample(timesteps.iter().map(|t| self.alphas_cumprod[*t].sqrt()), &device);
        let b = per_sample(timesteps.iter().map(|t| (1.0 - self.alphas_cumprod[*t]).sqrt()), &device);
        x0 * a + noise * b
    }

    /// One reverse step of diffusers 0.11.1 `DDPMScheduler.step` with ε-prediction and
    /// `variance_type="fixed_small"`. As in that version, the previous timestep is always t − 1,
    /// whatever `set_timesteps` chose (so k < N skips steps of the schedule without adjusting the
    /// coefficients, exactly as NoMaD ran it).
    pub fn step(&self, eps: Tensor<3>, t: usize, sample: Tensor<3>, noise: &mut impl NoiseSource) -> Tensor<3> {
        let a_t = self.alphas_cumprod[t];
        let a_prev = if t > 0 { self.alphas_cumprod[t - 1] } else { 1.0 };
        let (b_t, b_prev) = (1.0 - a_t, 1.0 - a_prev);
        let mut x0 = (sample.clone() - eps * b_t.sqrt()) / a_t.sqrt();
        if self.clip_sample {
            x0 = x0.clamp(-1.0, 1.0);
        }
        let x0_coeff = a_prev.sqrt() * self.betas[t] / b_t;
        let x_coeff = self.alphas[t].sqrt() * b_prev / b_t;
        let prev = x0 * x0_coeff + sample.clone() * x_coeff;
        if t == 0 {
            return prev;
        }
        let variance = (b_prev / b_t * self.betas[t]).max(1e-20);
        let z = noise.standard_normal(sample.dims(), &sample.device());
        prev + z * variance.sqrt()
    }

    /// The full reverse loop from Gaussian `x_t` with `k` requested steps; `eps_model(x, t)`
    /// predicts ε. Returns the sample and the number of network evaluations.
    pub fn sample(
        &self,
        k: usize,
        x_t: Tensor<3>,
        mut eps_model: impl FnMut(Tensor<3>, usize) -> Tensor<3>,
        noise: &mut impl NoiseSource,
    ) -> (Tensor<3>, usize) {
        let steps = self.timesteps(k);
        let mut x = x_t;
        for t in &steps {
            let eps = eps_model(x.clone(), *t);
            x = self.step(eps, *t, x, noise);
        }
        (x, steps.len())
    }
}

fn per_sample(values: impl Iterator<Item = f32>, device: &Device) -> Tensor<3> {
    let v: Vec<f32> = values.collect();
    let n = v.len();
    Tensor::<1>::from_floats(v.as_slice(), device).reshape([n, 1, 1])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(got: &[f32], want: &[f32]) {
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() <= 5e-6 * w.abs(), "{got:?} vs {want:?}");
        }
    }

    /// ddbm-vectors.md §10.
    #[test]
    fn schedule_matches_diffusers() {
        let s = DdpmScheduler::new(10, true);
        close(
            &s.betas,
            &[0.0279073, 0.0754936, 0.124396, 0.17719, 0.237282, 0.309883, 0.404003, 0.536998, 0.743829, 0.999],
        );
        close(
            &s.alphas_cumprod,
            &[0.972093, 0.898706, 0.786911, 0.647478, 0.493844, 0.34081, 0.203121, 0.0940456, 0.0240917, 2.40914e-05],
        );
        assert_eq!(s.timesteps(10), vec![9, 8, 7, 6, 5, 4, 3, 2, 1, 0]);
        assert_eq!(s.timesteps(7), vec![9, 8, 7, 6, 5, 4, 3, 2, 1, 0]);
        assert_eq!(s.timesteps(4), vec![8, 6, 4, 2, 0]);
        assert_eq!(s.timesteps(1), vec![0]);
    }

    /// With the true ε, the step's x_0 prediction is exact; at t = 0 the step returns it.
    #[test]
    fn exact_epsilon_recovers_x0_at_the_last_step() {
        struct Zero;
        impl NoiseSource for Zero {
            fn standard_normal(&mut self, shape: [usize; 3], device: &Device) -> Tensor<3> {
                Tensor::zeros(shape, device)
            }
        }
        let dev = Device::flex();
        let s = DdpmScheduler::new(10, true);
        let x0 = Tensor::<1>::from_floats([0.3, -0.2, 0.5, 0.1], &dev).reshape([1, 2, 2]);
        let eps = Tensor::<1>::from_floats([1.0, -0.5, 0.2, 0.7], &dev).reshape([1, 2, 2]);
        let xt = s.add_noise(x0.clone(), eps.clone(), &[0]);
        let back = s.step(eps, 0, xt, &mut Zero);
        let d: Vec<f32> = (back - x0).abs().into_data().try_into_vec().unwrap_or_default();
        assert!(d.iter().all(|v| *v < 1e-5), "{d:?}");
    }
}
