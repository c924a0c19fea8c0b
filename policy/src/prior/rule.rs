//! The rule-based ("handcraft") prior of the reference, `Prior_HandCraft` (spec §4.2), plus the
//! direction labels its states head is trained on (spec §1.4 step 5) and that head's loss.
//!
//! Sampling runs on the host, one batch row at a time, as the reference does with numpy. The
//! states head's output is small (`B×(C + 2T)` values), so the copy to the host is cheap.
//!
//! # The (y, x) swap
//!
//! The reference builds the parabola as (x = linear coordinate, y = parabola value) and then
//! emits `stack(ys, xs)`, so a sampled angle θ ends up at robot-frame angle 90° − θ: class 1
//! ("left" in the labels) yields a straight-ahead prior and class 4 (ahead-right) a back-left
//! one. `fixed_axes = false` keeps that for parity with trained checkpoints; `true` emits
//! `(xs, ys)`, which matches the labels.

use burn::tensor::activation::softmax;
use burn::tensor::{Int, Tensor};
use rand::Rng;
use rand_distr::StandardNormal;

use super::check_shape;
use crate::actions::ActionStats;
use crate::config::RulePriorConfig;
use crate::error::{PolicyError, Result};

/// The reference's rule-based prior: samples a parabola whose end point direction and length
/// follow the states head, then maps it to normalised deltas.
#[derive(Debug, Clone, PartialEq)]
pub struct RulePrior {
    config: RulePriorConfig,
    stats: ActionStats,
}

/// The random choices behind one trajectory, kept apart from the geometry so tests can check the
/// geometry against the reference formula.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RuleDraw {
    /// Sampled direction class.
    pub category: usize,
    /// End point (x_e, y_e) before the optional axis swap.
    pub end: [f64; 2],
    /// h / x_e, the vertex abscissa relative to x_e: U[1, 2) if y_e ≥ 0, else U[1/4, 3/8).
    pub h_ratio: f64,
}

impl RulePrior {
    /// Builds the prior; fails if the config or the stats are invalid.
    pub fn new(config: RulePriorConfig, stats: ActionStats) -> Result<Self> {
        config.validate()?;
        stats.validate()?;
        Ok(Self { config, stats })
    }

    /// The rule-prior parameters this prior samples with.
    pub fn config(&self) -> &RulePriorConfig {
        &self.config
    }

    /// Draws one prior trajectory per batch row, spec §4.2 steps 1–9, as normalised deltas.
    ///
    /// `probs` are the states head's class probabilities (softmax output; they need not sum to
    /// one exactly, as with `torch.multinomial`) and `coords_last` its last coordinate row,
    /// `coords[:, -1, :]`. For several samples per observation, repeat the rows.
    ///
    /// Per row the rng is used in this order: class (one U[0,1)), angle (one N(0,1)), length
    /// (one N(0,1)), vertex (one U[0,1)).
    ///
    /// # Shapes
    /// - `probs`: `B×C` row-major, C = `class_num`
    /// - `coords_last`: `B×2` row-major
    /// - output: `B×len×2` row-major normalised deltas; the first delta of every row is the
    ///   origin's, (−1/3, 0) with the reference stats
    ///
    /// # Errors
    /// [`PolicyError::Shape`] on mismatched lengths or `len == 0`; [`PolicyError::Unsupported`]
    /// if a probability row is not a distribution or a coordinate is not finite (the reference
    /// would raise in `torch.multinomial` or emit NaN), or if a point overflows f32 (only for
    /// coordinates near f32::MAX).
    pub fn sample(&self, probs: &[f32], coords_last: &[f32], len: usize, rng: &mut impl Rng) -> Result<Vec<f32>> {
        let c = self.config.class_num;
        let b = coords_last.len() / 2;
        check_shape("RulePrior::sample(probs)", "[B, class_num]", &[probs.len()], &[b * c])?;
        check_shape("RulePrior::sample(coords_last)", "[B, 2]", &[coords_last.len()], &[b * 2])?;
        if len == 0 {
            return Err(PolicyError::Shape {
                op: "RulePrior::sample",
                expected: "len ≥ 1".to_string(),
                got: vec![len],
            });
        }
        let mut out = Vec::with_capacity(b * len * 2);
        for (row, last) in probs.chunks_exact(c).zip(coords_last.chunks_exact(2)) {
            if !(last[0].is_finite() && last[1].is_finite()) {
                return Err(PolicyError::Unsupported(format!(
                    "rule prior: states-head coordinates must be finite, got {last:?}"
                )));
            }
            // Step 1: the norm of the last *normalised delta*, not the path length (spec §4.2).
            let l_mean = f64::from(last[0]).hypot(f64::from(last[1]));
            let draw = self.draw(row, l_mean, rng)?;
            let nd = self.stats.normalize_slice(&self.positions(&draw, len));
            if nd.iter().any(|v| !v.is_finite()) {
                return Err(PolicyError::Unsupported(format!(
                    "rule prior: the sampled end point {:?} overflows f32",
                    draw.end
                )));
            }
            out.extend(nd);
        }
        Ok(out)
    }

    /// [`sample`](Self::sample) on the states head's tensors; the result lives on `coords`'s
    /// device.
    ///
    /// # Shapes
    /// - `probs`: `[B, class_num]`
    /// - `coords`: `[B, T, 2]`
    /// - output: `[B, T, 2]`
    pub fn sample_tensor(&self, probs: Tensor<2>, coords: Tensor<3>, rng: &mut impl Rng) -> Result<Tensor<3>> {
        let [b, t, two] = coords.dims();
        check_shape("RulePrior::sample_tensor(coords)", "[B, T, 2], T ≥ 1", &[b, t, two], &[b, t.max(1), 2])?;
        check_shape("RulePrior::sample_tensor(probs)", "[B, class_num]", &probs.dims(), &[b, self.config.class_num])?;
        let device = coords.device();
        let read = |x: Tensor<2>| {
            x.try_into_vec_as::<f32>()
                .map_err(|e| PolicyError::Unsupported(format!("rule prior: cannot read tensor: {e:?}")))
        };
        let p = read(probs)?;
        let last = read(coords.narrow(1, t - 1, 1).reshape([b, 2]))?;
        let nd = self.sample(&p, &last, t, rng)?;
        Ok(Tensor::<1>::from_floats(nd.as_slice(), &device).reshape([b, t, 2]))
    }

    /// The states head's training loss (spec §4.2 "Training of the head", §5), both weights 1:
    /// `NLL(log(softmax(logits) + 1e-8), category) + MSE(coords, naction)`.
    ///
    /// The +1e-8 inside the log (rather than `log_softmax`) is the reference's; it caps the NLL of
    /// a confidently wrong class at ≈18.4.
    ///
    /// # Shapes
    /// - `states_logits`: `[B, class_num]`
    /// - `coords`, `naction`: `[B, T, 2]` (coords regress the normalised deltas)
    /// - `action_category`: `[B]`, values in `0..class_num`; not checked, because reading them
    ///   back would sync the device every step (out-of-range gathers are backend-defined)
    /// - output: `[1]`
    pub fn loss(
        &self,
        states_logits: Tensor<2>,
        coords: Tensor<3>,
        action_category: Tensor<1, Int>,
        naction: Tensor<3>,
    ) -> Result<Tensor<1>> {
        let [b, c] = states_logits.dims();
        check_shape("RulePrior::loss(states_logits)", "[B, class_num]", &[b, c], &[b, self.config.class_num])?;
        let [_, t, _] = naction.dims();
        check_shape("RulePrior::loss(naction)", "[B, T, 2]", &naction.dims(), &[b, t, 2])?;
        check_shape("RulePrior::loss(coords)", "[B, T, 2]", &coords.dims(), &[b, t, 2])?;
        check_shape("RulePrior::loss(action_category)", "[B]", &action_category.dims(), &[b])?;
        let log_probs = softmax(states_logits, 1).add_scalar(1e-8).log();
        let nll = log_probs.gather(1, action_category.reshape([b, 1])).mean().neg();
        let mse = (coords - naction).square().mean();
        Ok(nll + mse)
    }

    /// Spec §4.2 steps 2–6 for one row: class, angle, length, end point, vertex.
    pub(crate) fn draw(&self, probs: &[f32], l_mean: f64, rng: &mut impl Rng) -> Result<RuleDraw> {
        let category = categorical(probs, rng)?;
        let [lo, hi] = self.config.angle_ranges[category];
        // The reference reads the raw probability, not the renormalised one.
        let p = f64::from(probs[category]).clamp(0.0, 1.0);
        let spread = |min: f64, max: f64| min + (max - min) * (1.0 - p);
        let std_angle = spread(self.config.min_std_angle, self.config.max_std_angle);
        let std_len = spread(self.config.min_std_length, self.config.max_std_length);
        let theta = (lo + hi) / 2.0 + std_angle * rng.sample::<f64, _>(StandardNormal);
        // L may come out negative (std_len ≥ 1 ≫ L_mean); the reference keeps it, so do we.
        let length = l_mean + std_len * rng.sample::<f64, _>(StandardNormal);
        let (sin, cos) = theta.to_radians().sin_cos();
        let end = [length * cos, length * sin];
        // numpy's uniform(low, high) = low + (high − low)·U[0,1), also for low > high. Both of the
        // reference's ranges scale with x_e, so h / x_e is drawn directly (see `positions`).
        let u = rng.random::<f64>();
        let h_ratio = if end[1] >= 0.0 { 1.0 + u } else { 0.25 + 0.125 * u };
        Ok(RuleDraw { category, end, h_ratio })
    }

    /// Spec §4.2 steps 7–8: `len` points of the parabola through (0, 0) and the end point, in
    /// output order (swapped unless `fixed_axes`), `len×2` row-major.
    ///
    /// The reference computes `a = y_e / (x_e (x_e − 2h))`, `k = −a h²`, `ys = a (xs − h)² + k`,
    /// which is 0/0 at x_e = 0 and loses precision near it. With `t = xs / x_e ∈ [0, 1]` and
    /// `r = h / x_e` the same curve is `ys = y_e · t (t − 2r) / (1 − 2r)`: no division by x_e,
    /// and |1 − 2r| ≥ 1/4 for both of the reference's ranges of r, so every point is finite. At
    /// x_e = 0 it is the reference's limit (a path along the y axis that ends at y_e).
    pub(crate) fn positions(&self, draw: &RuleDraw, len: usize) -> Vec<f32> {
        let [x_e, y_e] = draw.end;
        let r = draw.h_ratio;
        let steps = len.saturating_sub(1).max(1) as f64;
        (0..len)
            .flat_map(|i| {
                let t = i as f64 / steps;
                let (x, y) = (x_e * t, y_e * (t * (t - 2.0 * r) / (1.0 - 2.0 * r)));
                let p = if self.config.fixed_axes { [x, y] } else { [y, x] };
                p.map(|v| v as f32)
            })
            .collect()
    }
}

/// `torch.multinomial(probs, 1)`: index i with probability probs[i] / Σ probs.
fn categorical(probs: &[f32], rng: &mut impl Rng) -> Result<usize> {
    let total: f64 = probs.iter().map(|p| f64::from(*p)).sum();
    if probs.iter().any(|p| !p.is_finite() || *p < 0.0) || !(total > 0.0 && total.is_finite()) {
        return Err(PolicyError::Unsupported(format!(
            "rule prior: class probabilities must be finite, non-negative and not all zero, got {probs:?}"
        )));
    }
    let target = rng.random::<f64>() * total;
    let mut acc = 0.0;
    let mut last_positive = 0;
    for (i, p) in probs.iter().enumerate() {
        if *p > 0.0 {
            acc += f64::from(*p);
            last_positive = i;
            if target < acc {
                return Ok(i);
            }
        }
    }
    // Only reachable through rounding of the running sum; a zero-probability class is never drawn.
    Ok(last_positive)
}

/// The direction class of a trajectory (spec §1.4 step 5), as the dataset labels it: the angle
/// θ = atan2(y, x) of the last waypoint, in degrees, classified by [`angle_class`]. This is the
/// label the rule prior's states head learns, so the dataset crate uses it too.
pub fn direction_class(last_waypoint: [f32; 2], angle_ranges: &[[f64; 2]]) -> usize {
    let [x, y] = last_waypoint.map(f64::from);
    angle_class(y.atan2(x).to_degrees(), angle_ranges)
}

/// The reference's `_theta2category` after `_calculate_angle`: a negative θ (degrees) gets +360,
/// then the first bin with lo ≤ θ < hi wins. If none matches (θ ≥ 360, e.g. a tiny negative
/// angle that rounds to 360.0, or NaN), the last class, because the reference returns its leaked
/// loop variable. Returns 0 for empty `angle_ranges`.
pub fn angle_class(theta_deg: f64, angle_ranges: &[[f64; 2]]) -> usize {
    let theta = if theta_deg < 0.0 { theta_deg + 360.0 } else { theta_deg };
    angle_ranges.iter().position(|[lo, hi]| *lo <= theta && theta < *hi).unwrap_or(angle_ranges.len().saturating_sub(1))
}

#[cfg(test)]
#[path = "rule_tests.rs"]
mod tests;
