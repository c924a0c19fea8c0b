//! The element-wise maths of the fused activations, on plain `f32` slices: branch-free scalar
//! code that the compiler vectorises once [`pulp`] has switched on the CPU's vector units
//! (AVX2 + FMA or AVX-512, detected at run time), split across the rayon pool for large tensors.
//!
//! burn-flex runs `exp` as one libm call per element and each Burn op as its own pass over
//! memory; a SiLU built from Burn ops costs four passes and a scalar `exp`. Here one pass reads
//! `x` (and the gradient) and writes the result.
//!
//! [`exp`] is Cephes' `expf` (range reduction by `ln 2` in two parts, a degree-5 polynomial,
//! the exponent set through the bits): within 2 ulp of libm over `[−87.3, 88.3]`, clamped
//! outside, which is below the smallest normal or at the largest finite power of two.

use pulp::Arch;
use rayon::prelude::*;

/// Elements per rayon task: below this a tensor runs on the calling thread (a fork costs a few
/// µs, a 16 K-element SiLU about as much).
pub(crate) const CHUNK: usize = 16 * 1024;

const LOG2E: f32 = std::f32::consts::LOG2_E;
/// `ln 2` split so that `n · LN2_HI` is exact for the `n` used here.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// 1.5 · 2²³: adding it rounds to the nearest integer (the "magic number" round).
const ROUND: f32 = 12_582_912.0;

/// `eˣ` for `x` in `[−87.3, 88.3]` (clamped outside), branch-free.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.3);
    let t = x.mul_add(LOG2E, ROUND);
    let n = t - ROUND;
    let r = n.mul_add(-LN2_LO, n.mul_add(-LN2_HI, x));
    let mut p: f32 = 1.987_569_1e-4;
    p = p.mul_add(r, 1.398_199_9e-3);
    p = p.mul_add(r, 8.333_452e-3);
    p = p.mul_add(r, 4.166_579_6e-2);
    p = p.mul_add(r, 1.666_666_5e-1);
    p = p.mul_add(r, 5.000_000_1e-1);
    let e = (p * r).mul_add(r, r) + 1.0;
    // n is an integer in [−126, 127]: 2ⁿ through the exponent bits.
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    e * scale
}

/// `σ(x) = 1 / (1 + e⁻ˣ)` through `e^(−|x|)`, which never overflows.
#[inline(always)]
pub(crate) fn sigmoid(x: f32) -> f32 {
    let e = exp(-x.abs());
    let num = if x >= 0.0 { 1.0 } else { e };
    num / (1.0 + e)
}

/// SiLU / swish, `x · σ(x)`.
#[inline(always)]
pub(crate) fn swish(x: f32) -> f32 {
    x * sigmoid(x)
}

/// `d swish / dx · g = g · σ(x) · (1 + x · (1 − σ(x)))`.
#[inline(always)]
pub(crate) fn swish_grad(x: f32, g: f32) -> f32 {
    let s = sigmoid(x);
    g * s * x.mul_add(1.0 - s, 1.0)
}

/// `tanh(softplus(x))`, the Mish gate, without overflow: with `e = e^(−|x|)`,
/// `(1 + 2e) / (1 + 2e + 2e²)` for `x ≥ 0` and `n / (n + 2)`, `n = e(e + 2)`, for `x < 0`.
#[inline(always)]
fn mish_gate(x: f32) -> f32 {
    let e = exp(-x.abs());
    let (num, den) = if x >= 0.0 {
        let a = e.mul_add(2.0, 1.0);
        (a, (2.0 * e).mul_add(e, a))
    } else {
        let n = e * (e + 2.0);
        (n, n + 2.0)
    };
    num / den
}

/// Mish, `x · tanh(softplus(x))`.
#[inline(always)]
pub(crate) fn mish(x: f32) -> f32 {
    x * mish_gate(x)
}

/// `d mish / dx · g = g · (t + x · (1 − t²) · σ(x))` with `t = tanh(softplus(x))`.
#[inline(always)]
pub(crate) fn mish_grad(x: f32, g: f32) -> f32 {
    let t = mish_gate(x);
    g * (x * t.mul_add(-t, 1.0)).mul_add(sigmoid(x), t)
}

/// `out[i] = f(x[i])`, vectorised and (for large slices) parallel.
pub(crate) fn map<F: Fn(f32) -> f32 + Copy + Sync>(x: &[f32], out: &mut [f32], f: F) {
    debug_assert_eq!(x.len(), out.len());
    let run = |x: &[f32], out: &mut [f32]| {
        Arch::new().dispatch(
            #[inline(always)]
            || {
                for (o, &v) in out.iter_mut().zip(x) {
                    *o = f(v);
                }
            },
        )
    };
    if x.len() <= CHUNK {
        run(x, out);
    } else {
        out.par_chunks_mut(CHUNK).zip(x.par_chunks(CHUNK)).for_each(|(o, x)| run(x, o));
    }
}

/// `x[i] = f(x[i])` in place, vectorised and (for large slices) parallel.
pub(crate) fn map_inplace<F: Fn(f32) -> f32 + Copy + Sync>(x: &mut [f32], f: F) {
    let run = |x: &mut [f32]| {
        Arch::new().dispatch(
            #[inline(always)]
            || {
                for v in x.iter_mut() {
                    *v = f(*v);
                }
            },
        )
    };
    if x.len() <= CHUNK {
        run(x);
    } else {
        x.par_chunks_mut(CHUNK).for_each(run);
    }
}

/// `g[i] = f(x[i], g[i])` in place, vectorised and (for large slices) parallel.
pub(crate) fn map2_inplace<F: Fn(f32, f32) -> f32 + Copy + Sync>(x: &[f32], g: &mut [f32], f: F) {
    debug_assert_eq!(x.len(), g.len());
    let run = |x: &[f32], g: &mut [f32]| {
        Arch::new().dispatch(
            #[inline(always)]
            || {
                for (d, &v) in g.iter_mut().zip(x) {
                    *d = f(v, *d);
                }
            },
        )
    };
    if x.len() <= CHUNK {
        run(x, g);
    } else {
        g.par_chunks_mut(CHUNK).zip(x.par_chunks(CHUNK)).for_each(|(g, x)| run(x, g));
    }
}

/// `out[i] = f(x[i], g[i])`, vectorised and (for large slices) parallel.
pub(crate) fn map2<F: Fn(f32, f32) -> f32 + Copy + Sync>(x: &[f32], g: &[f32], out: &mut [f32], f: F) {
    debug_assert!(x.len() == out.len() && g.len() == out.len());
    let run = |x: &[f32], g: &[f32], out: &mut [f32]| {
        Arch::new().dispatch(
            #[inline(always)]
            || {
                for ((o, &v), &d) in out.iter_mut().zip(x).zip(g) {
                    *o = f(v, d);
                }
            },
        )
    };
    if x.len() <= CHUNK {
        run(x, g, out);
    } else {
        out.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .zip(g.par_chunks(CHUNK))
            .for_each(|((o, x), g)| run(x, g, o));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps(a: f32, b: f32) -> u32 {
        if a == b {
            return 0;
        }
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32
    }

    fn grid() -> impl Iterator<Item = f32> {
        (-200_000..=200_000).map(|i| i as f32 * 4.36e-4)
    }

    #[test]
    fn exp_is_within_two_ulp_of_libm_in_range_and_clamped_outside() {
        for x in grid() {
            let want = x.exp();
            assert!(ulps(exp(x), want) <= 2, "exp({x}) = {} against {want}", exp(x));
        }
        assert!(exp(-1000.0) > 0.0 && exp(-1000.0) < 1e-37);
        assert!(exp(1000.0).is_finite() && exp(1000.0) > 1e38);
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn activations_match_their_f64_definitions() {
        for x in grid().chain([-1e4, -100.0, 100.0, 1e4, 0.0, -0.0]) {
            let xd = f64::from(x);
            let s = 1.0 / (1.0 + (-xd).exp());
            let sp = if xd > 30.0 { xd } else { xd.exp().ln_1p() };
            let t = sp.tanh();
            let cases = [
                ("sigmoid", f64::from(sigmoid(x)), s),
                ("swish", f64::from(swish(x)), xd * s),
                ("swish_grad", f64::from(swish_grad(x, 1.5)), 1.5 * s * (1.0 + xd * (1.0 - s))),
                ("mish", f64::from(mish(x)), xd * t),
                ("mish_grad", f64::from(mish_grad(x, -0.5)), -0.5 * (t + xd * (1.0 - t * t) * s)),
            ];
            for (name, got, want) in cases {
                let tol = 2e-6 * want.abs().max(1.0);
                assert!((got - want).abs() <= tol, "{name}({x}) = {got}, want {want}");
            }
        }
    }

    #[test]
    fn map_and_map2_cover_every_element_serial_and_parallel() {
        for n in [0, 1, 7, CHUNK, CHUNK + 3, 5 * CHUNK + 11] {
            let x: Vec<f32> = (0..n).map(|i| (i % 97) as f32 * 0.1 - 4.8).collect();
            let g: Vec<f32> = (0..n).map(|i| (i % 13) as f32 - 6.0).collect();
            let mut out = vec![f32::NAN; n];
            map(&x, &mut out, swish);
            assert!(out.iter().zip(&x).all(|(&o, &v)| o == swish(v)), "map, n = {n}");
            map2(&x, &g, &mut out, mish_grad);
            assert!(out.iter().zip(x.iter().zip(&g)).all(|(&o, (&v, &d))| o == mish_grad(v, d)), "map2, n = {n}");
        }
    }
}
