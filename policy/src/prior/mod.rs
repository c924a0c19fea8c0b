//! Priors: the distributions x_T is drawn from before the bridge carries it to an action (spec §4).
//!
//! Every prior produces x_T in *normalised-delta* space, `[B, T, 2]`, the same space as x_0:
//!
//! - [`gaussian`]: x_T ~ N(0, I), independent of the observation (spec §4.1).
//! - [`rule::RulePrior`]: the reference's "handcraft" parabola, steered by the states head's class
//!   probabilities and last coordinate row (spec §4.2).
//! - [`cvae::Cvae`]: a conditional VAE whose decoder maps [o ‖ z], z ~ N(0, I), to x_T (spec §4.3).
//!
//! # Randomness
//!
//! Host-side sampling takes `&mut impl rand::Rng` instead of using a global or backend RNG, so a
//! caller that owns a `StdRng::seed_from_u64(s)` gets the same x_T on every backend and in every
//! test. The crate keeps no RNG state of its own; [`normal`] is the one helper every stochastic
//! part (priors, CVAE latents and reparameterisation noise, sampler churn) can share.

use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use rand_distr::StandardNormal;

use crate::error::{PolicyError, Result};

pub mod cvae;
pub mod rule;

pub use cvae::{Cvae, CvaeLoss, KlSchedule, Mlp};
pub use rule::{RulePrior, angle_class, direction_class};

/// A tensor of i.i.d. N(0, 1) values drawn on the host from `rng`, row-major over `shape`.
///
/// Drawing on the host, not with `Tensor::random`, is what makes samples reproducible across
/// backends and independent of the device's seed.
///
/// # Shapes
/// - output: `shape`
pub fn normal<const D: usize>(shape: [usize; D], rng: &mut impl Rng, device: &Device) -> Tensor<D> {
    let n = shape.iter().product::<usize>();
    let values: Vec<f32> = (0..n).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// The Gaussian prior (spec §4.1): `n` independent trajectories x_T ~ N(0, I).
///
/// # Shapes
/// - output: `[n, len, 2]`
pub fn gaussian(n: usize, len: usize, rng: &mut impl Rng, device: &Device) -> Tensor<3> {
    normal([n, len, 2], rng, device)
}

/// Returns a [`PolicyError::Shape`] unless `got == expected`. `expected` is written for humans.
pub(crate) fn check_shape(op: &'static str, expected: &str, got: &[usize], want: &[usize]) -> Result<()> {
    if got == want { Ok(()) } else { Err(PolicyError::Shape { op, expected: expected.to_string(), got: got.to_vec() }) }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    #[test]
    fn gaussian_is_seeded_and_standard() {
        let dev = Device::flex();
        let a = gaussian(256, 8, &mut StdRng::seed_from_u64(7), &dev);
        let b = gaussian(256, 8, &mut StdRng::seed_from_u64(7), &dev);
        let c = gaussian(256, 8, &mut StdRng::seed_from_u64(8), &dev);
        assert_eq!(a.dims(), [256, 8, 2]);
        let (va, vb, vc) = (
            a.try_into_vec_as::<f32>().unwrap(),
            b.try_into_vec_as::<f32>().unwrap(),
            c.try_into_vec_as::<f32>().unwrap(),
        );
        assert_eq!(va, vb, "the same seed must give the same prior");
        assert_ne!(va, vc);
        let n = va.len() as f64;
        let mean = va.iter().map(|v| f64::from(*v)).sum::<f64>() / n;
        let var = va.iter().map(|v| (f64::from(*v) - mean).powi(2)).sum::<f64>() / n;
        // 4096 draws: the standard error of the mean is 1/64.
        assert!(mean.abs() < 0.06, "mean {mean}");
        assert!((var - 1.0).abs() < 0.08, "variance {var}");
    }

    #[test]
    fn shape_errors_name_the_operation() {
        let e = check_shape("op", "[B, 2]", &[3, 4], &[3, 2]).unwrap_err();
        assert!(matches!(e, PolicyError::Shape { op: "op", .. }), "{e}");
        assert!(check_shape("op", "[B, 2]", &[3, 2], &[3, 2]).is_ok());
    }
}
