//! Action representation (spec §1.5): cumulative waypoints ↔ per-step deltas ↔ deltas normalised to
//! [-1, 1] with the dataset's action statistics, and back to metric waypoints.
//!
//! The model (bridge, priors, DDPM) works only in *normalised-delta* space, shape `[B, T, 2]`.
//! Datasets produce *cumulative* waypoints in "waypoint-spacing" units; robots want metres.

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use crate::error::{PolicyError, Result};

/// Per-dimension min/max of the waypoint deltas, in normalised (waypoint-spacing) units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionStats {
    /// Minimum of (dx, dy).
    pub min: [f64; 2],
    /// Maximum of (dx, dy).
    pub max: [f64; 2],
}

impl ActionStats {
    /// The reference's `data_config.yaml` stats: min [-2.5, -4], max [5, 4].
    pub fn reference() -> Self {
        Self { min: [-2.5, -4.0], max: [5.0, 4.0] }
    }

    /// Checks that each max exceeds its min and both are finite.
    pub fn validate(&self) -> Result<()> {
        for d in 0..2 {
            if !(self.min[d].is_finite() && self.max[d].is_finite() && self.max[d] > self.min[d]) {
                return Err(PolicyError::config(
                    "action_stats",
                    format!("dimension {d}: need finite min < max, got {} / {}", self.min[d], self.max[d]),
                ));
            }
        }
        Ok(())
    }

    /// Cumulative waypoints `[B, T, 2]` → normalised deltas `[B, T, 2]` (`get_delta` then
    /// `normalize_data`). No clipping, as the reference.
    pub fn normalize(&self, waypoints: Tensor<3>) -> Tensor<3> {
        let deltas = to_deltas(waypoints);
        let (scale, offset) = self.affine(&deltas, true);
        deltas * scale + offset
    }

    /// Normalised deltas `[B, T, 2]` → cumulative waypoints `[B, T, 2]` in normalised units
    /// (`get_action`).
    pub fn unnormalize(&self, ndeltas: Tensor<3>) -> Tensor<3> {
        let (scale, offset) = self.affine(&ndeltas, false);
        to_cumulative(ndeltas * scale + offset)
    }

    /// Host-side version of [`normalize`](Self::normalize) for one trajectory, `T×2` row-major.
    pub fn normalize_slice(&self, waypoints: &[f32]) -> Vec<f32> {
        let mut prev = [0.0f32; 2];
        waypoints
            .chunks_exact(2)
            .flat_map(|p| {
                let d = [p[0] - prev[0], p[1] - prev[1]];
                prev = [p[0], p[1]];
                [0, 1].map(|k| (2.0 * (f64::from(d[k]) - self.min[k]) / (self.max[k] - self.min[k]) - 1.0) as f32)
            })
            .collect()
    }

    /// Host-side version of [`unnormalize`](Self::unnormalize) for one trajectory, `T×2` row-major.
    pub fn unnormalize_slice(&self, ndeltas: &[f32]) -> Vec<f32> {
        let mut acc = [0.0f64; 2];
        ndeltas
            .chunks_exact(2)
            .flat_map(|nd| {
                [0, 1].map(|k| {
                    acc[k] += (f64::from(nd[k]) + 1.0) / 2.0 * (self.max[k] - self.min[k]) + self.min[k];
                    acc[k] as f32
                })
            })
            .collect()
    }

    /// `(scale, offset)` tensors of shape `[1, 1, 2]` for the affine map to (`forward`) or from
    /// normalised space.
    fn affine(&self, like: &Tensor<3>, forward: bool) -> (Tensor<3>, Tensor<3>) {
        let device = like.device();
        let (s, o): (Vec<f32>, Vec<f32>) = (0..2)
            .map(|k| {
                let range = self.max[k] - self.min[k];
                if forward {
                    ((2.0 / range) as f32, (-2.0 * self.min[k] / range - 1.0) as f32)
                } else {
                    ((range / 2.0) as f32, (range / 2.0 + self.min[k]) as f32)
                }
            })
            .unzip();
        (
            Tensor::<1>::from_floats(s.as_slice(), &device).reshape([1, 1, 2]),
            Tensor::<1>::from_floats(o.as_slice(), &device).reshape([1, 1, 2]),
        )
    }
}

/// `get_delta`: d_1 = a_1 − 0, d_k = a_k − a_{k−1}, over axis 1 of `[B, T, 2]`.
pub fn to_deltas(waypoints: Tensor<3>) -> Tensor<3> {
    let [b, t, c] = waypoints.dims();
    let zero = Tensor::<3>::zeros([b, 1, c], &waypoints.device());
    let prev = Tensor::cat(vec![zero, waypoints.clone().narrow(1, 0, t - 1)], 1);
    waypoints - prev
}

/// Cumulative sum over axis 1 of `[B, T, 2]` (inverse of [`to_deltas`]).
pub fn to_cumulative(deltas: Tensor<3>) -> Tensor<3> {
    deltas.cumsum(1)
}

/// Metres per normalised waypoint unit at deployment: `scale_factor = 3·max_v / rate` in the
/// reference demo (0.225 for 0.3 m/s at 4 Hz); NoMaD's navigate.py uses `max_v / rate`.
pub fn metric_scale(max_v: f64, rate_hz: f64, multiplier: f64) -> f64 {
    multiplier * max_v / rate_hz
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData, Tolerance};

    // ddbm-vectors.md §5.
    const ACTIONS: [f32; 16] = [1., 0., 2., 0.1, 3., 0.3, 3.9, 0.6, 4.8, 1., 5.6, 1.5, 6.3, 2.1, 6.9, 2.8];
    const DELTAS: [f32; 16] = [1., 0., 1., 0.1, 1., 0.2, 0.9, 0.3, 0.9, 0.4, 0.8, 0.5, 0.7, 0.6, 0.6, 0.7];
    const NDELTAS: [f32; 16] = [
        -0.0666667, 0., -0.0666667, 0.025, -0.0666667, 0.05, -0.0933333, 0.075, -0.0933333, 0.1, -0.12, 0.125,
        -0.146667, 0.15, -0.173333, 0.175,
    ];
    const ZERO_ACTION: [f32; 16] = [1.25, 0., 2.5, 0., 3.75, 0., 5., 0., 6.25, 0., 7.5, 0., 8.75, 0., 10., 0.];

    fn t(v: &[f32]) -> Tensor<3> {
        Tensor::<1>::from_floats(v, &Device::flex()).reshape([1, 8, 2])
    }

    fn close(a: Tensor<3>, b: &[f32]) {
        a.into_data().assert_approx_eq::<f32>(
            &TensorData::new(b.to_vec(), [1, 8, 2]),
            Tolerance::relative(1e-5).set_absolute(1e-6),
        );
    }

    fn close_slice(a: &[f32], b: &[f32]) {
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= 1e-5 * y.abs().max(1.0), "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn deltas_match_reference() {
        close(to_deltas(t(&ACTIONS)), &DELTAS);
    }

    #[test]
    fn normalisation_matches_reference() {
        let s = ActionStats::reference();
        close(s.normalize(t(&ACTIONS)), &NDELTAS);
        close(s.unnormalize(t(&NDELTAS)), &ACTIONS);
        close(s.unnormalize(Tensor::zeros([1, 8, 2], &Device::flex())), &ZERO_ACTION);
        close_slice(&s.normalize_slice(&ACTIONS), &NDELTAS);
        close_slice(&s.unnormalize_slice(&NDELTAS), &ACTIONS);
        close_slice(&s.unnormalize_slice(&[0.0; 16]), &ZERO_ACTION);
    }

    #[test]
    fn bad_stats_are_refused() {
        let s = ActionStats { min: [0.0, 0.0], max: [1.0, f64::NAN] };
        assert!(s.validate().is_err());
    }
}
