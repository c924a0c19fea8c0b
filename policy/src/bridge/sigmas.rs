//! The Karras σ grid the bridge sampler walks (`get_sigmas_karras` + `append_zero`).

/// `n` Karras noise levels from `sigma_max` down to `sigma_min` with exponent `rho`, followed by 0.
///
/// σ_i = (σ_max^{1/ρ} + i/(n−1)·(σ_min^{1/ρ} − σ_max^{1/ρ}))^ρ for i = 0..n−1. With n = 1 the
/// reference's `linspace(0, 1, 1)` is `[0]`, so the grid is `[σ_max, 0]`. Note the reference calls
/// this with σ_max − 1e-4 (spec §3.3); [`SamplerSettings`](super::SamplerSettings) does that.
pub fn karras_sigmas(n: usize, sigma_min: f64, sigma_max: f64, rho: f64) -> Vec<f64> {
    let (lo, hi) = (sigma_min.powf(1.0 / rho), sigma_max.powf(1.0 / rho));
    let mut out: Vec<f64> = (0..n)
        .map(|i| {
            let ramp = if n > 1 { i as f64 / (n - 1) as f64 } else { 0.0 };
            (hi + ramp * (lo - hi)).powf(rho)
        })
        .collect();
    out.push(0.0);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(n: usize, want: &[f64]) {
        let got = karras_sigmas(n, 0.002, 10.0 - 1e-4, 7.0);
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() <= 5e-6 * w.abs() + 1e-12, "n={n}: {got:?}");
        }
    }

    /// ddbm-vectors.md §3.
    #[test]
    fn grids_match_reference() {
        check(1, &[9.9999, 0.0]);
        check(4, &[9.9999, 1.53889, 0.118711, 0.002, 0.0]);
        check(7, &[9.9999, 4.17527, 1.53889, 0.480259, 0.118711, 0.0206675, 0.002, 0.0]);
        check(10, &[9.9999, 5.65523, 3.04051, 1.53889, 0.723712, 0.310671, 0.118711, 0.0389015, 0.0103111, 0.002, 0.0]);
    }
}
