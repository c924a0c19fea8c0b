//! The element-wise maths of the fused activations, on plain `f32` slices: branch-free scalar
//! code that the compiler vectorises inside `simd`'s dispatch (AVX2 + FMA or AVX-512, detected
//! at run time), split across the rayon pool for large tensors.
//!
//! burn-flex runs `exp` as one libm call per element and each Burn op as its own pass over
//! memory; a SiLU built from Burn ops costs four passes and a scalar `exp`. Here one pass reads
//! `x` (and the gradient) and writes the result.
//!
//! [`exp`] is Cephes' `expf` (range reduction by `ln 2` in two parts, a degree-5 polynomial,
//! the exponent set through the bits): within 2 ulp of libm over `[−87.3, 88.3]`, clamped
//! outside, which is below the smallest normal or at the largest finite power of two.

use std::marker::PhantomData;

use super::simd::{CHUNK, SlabKernel, for_each_slab};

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
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p: f32 = 1.987_569_1e-4;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let e = (p * r * r + r) + 1.0;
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
    g * s * (x * (1.0 - s) + 1.0)
}

/// `tanh(softplus(x))`, the Mish gate, without overflow: with `e = e^(−|x|)`,
/// `(1 + 2e) / (1 + 2e + 2e²)` for `x ≥ 0` and `n / (n + 2)`, `n = e(e + 2)`, for `x < 0`.
#[inline(always)]
fn mish_gate(x: f32) -> f32 {
    let e = exp(-x.abs());
    let (num, den) = if x >= 0.0 {
        let a = 2.0 * e + 1.0;
        (a, 2.0 * e * e + a)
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
    g * (x * (1.0 - t * t) * sigmoid(x) + t)
}

/// An element-wise activation as a type: kernels are generic over it, so each activation gets
/// its own vectorised loop with [`forward`](Self::forward) / [`backward`](Self::backward)
/// inlined (a fn item would be called through a `FnOnce` shim the compiler may leave out of the
/// vectorised context; see `simd`).
pub(crate) trait Pointwise: Copy + Send + Sync + 'static {
    /// `act(x)`.
    fn forward(x: f32) -> f32;
    /// `act'(x) · g`.
    fn backward(x: f32, g: f32) -> f32;
}

/// No activation (a plain GroupNorm).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Identity;

impl Pointwise for Identity {
    #[inline(always)]
    fn forward(x: f32) -> f32 {
        x
    }
    #[inline(always)]
    fn backward(_: f32, g: f32) -> f32 {
        g
    }
}

/// SiLU, [`swish`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct Swish;

impl Pointwise for Swish {
    #[inline(always)]
    fn forward(x: f32) -> f32 {
        swish(x)
    }
    #[inline(always)]
    fn backward(x: f32, g: f32) -> f32 {
        swish_grad(x, g)
    }
}

/// [`mish`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct Mish;

impl Pointwise for Mish {
    #[inline(always)]
    fn forward(x: f32) -> f32 {
        mish(x)
    }
    #[inline(always)]
    fn backward(x: f32, g: f32) -> f32 {
        mish_grad(x, g)
    }
}

/// `A` forward on one slab (`out` from `x`, or in place when `x` is empty).
struct Forward<A>(PhantomData<A>);

impl<A: Pointwise> SlabKernel<()> for Forward<A> {
    #[inline(always)]
    fn run(&self, _: usize, x: &[f32], out: &mut [f32], _: &mut [()]) {
        for (o, &v) in out.iter_mut().zip(x) {
            *o = A::forward(v);
        }
    }
}

/// `A` backward on one slab: `g` (the output) becomes `A'(x)·g` in place.
struct Backward<A>(PhantomData<A>);

impl<A: Pointwise> SlabKernel<()> for Backward<A> {
    #[inline(always)]
    fn run(&self, _: usize, x: &[f32], g: &mut [f32], _: &mut [()]) {
        for (d, &v) in g.iter_mut().zip(x) {
            *d = A::backward(v, *d);
        }
    }
}

/// `out[i] = A(x[i])`, vectorised and (for large slices) parallel.
pub(crate) fn map<A: Pointwise>(x: &[f32], out: &mut [f32]) {
    debug_assert_eq!(x.len(), out.len());
    let mut unit = vec![(); x.len().div_ceil(CHUNK)];
    for_each_slab(&Forward::<A>(PhantomData), (x, CHUNK), (out, CHUNK), (&mut unit, 1));
}

/// `g[i] = A'(x[i]) · g[i]` in place, vectorised and (for large slices) parallel.
pub(crate) fn map2_inplace<A: Pointwise>(x: &[f32], g: &mut [f32]) {
    debug_assert_eq!(x.len(), g.len());
    let mut unit = vec![(); x.len().div_ceil(CHUNK)];
    for_each_slab(&Backward::<A>(PhantomData), (x, CHUNK), (g, CHUNK), (&mut unit, 1));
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
    fn map_and_map2_inplace_cover_every_element_serial_and_parallel() {
        for n in [0, 1, 7, CHUNK, CHUNK + 3, 5 * CHUNK + 11] {
            let x: Vec<f32> = (0..n).map(|i| (i % 97) as f32 * 0.1 - 4.8).collect();
            let g: Vec<f32> = (0..n).map(|i| (i % 13) as f32 - 6.0).collect();
            let mut out = vec![f32::NAN; n];
            map::<Swish>(&x, &mut out);
            assert!(out.iter().zip(&x).all(|(&o, &v)| o == swish(v)), "map, n = {n}");
            let mut dg = g.clone();
            map2_inplace::<Mish>(&x, &mut dg);
            assert!(dg.iter().zip(x.iter().zip(&g)).all(|(&o, (&v, &d))| o == mish_grad(v, d)), "map2, n = {n}");
        }
    }
}
