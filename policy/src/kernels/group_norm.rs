//! GroupNorm followed by an activation, forward and backward, on NCHW `f32` slices: one pass to
//! reduce and one to write per direction, where the composed Burn form (`encoder::ops::group_norm`
//! then SiLU) takes about ten passes forward and twenty recorded ops backward.
//!
//! A group's values are contiguous in NCHW (`channels / groups` planes of `h·w`), so every
//! (sample, group) slab is reduced and written independently: serially for small maps, on the
//! rayon pool otherwise. Statistics are the two-pass mean and biased variance, as PyTorch's.

use std::marker::PhantomData;

use super::elementwise::Pointwise;
use super::simd::{SlabKernel, for_each_slab};

/// The shape of a GroupNorm input: `n` samples, `c` channels in `groups` groups, `hw` values
/// per channel plane.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Groups {
    pub n: usize,
    pub c: usize,
    pub hw: usize,
    pub groups: usize,
}

impl Groups {
    fn channels_per_group(&self) -> usize {
        self.c / self.groups
    }

    fn slab(&self) -> usize {
        self.channels_per_group() * self.hw
    }

    pub(crate) fn len(&self) -> usize {
        self.n * self.c * self.hw
    }

    /// Number of (sample, group) slabs: the length of the mean and 1/σ vectors.
    pub(crate) fn slabs(&self) -> usize {
        self.n * self.groups
    }
}

/// Sum with 16 independent accumulators, which the compiler keeps in vector registers.
#[inline(always)]
fn sum(x: &[f32]) -> f32 {
    let mut acc = [0.0f32; 16];
    let mut chunks = x.chunks_exact(16);
    for c in &mut chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += v;
        }
    }
    acc.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>()
}

/// `Σ (x − mean)²`, as [`sum`].
#[inline(always)]
fn sum_sq_centred(x: &[f32], mean: f32) -> f32 {
    let mut acc = [0.0f32; 16];
    let mut chunks = x.chunks_exact(16);
    for c in &mut chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            let d = v - mean;
            *a += d * d;
        }
    }
    acc.iter().sum::<f32>() + chunks.remainder().iter().map(|v| (v - mean) * (v - mean)).sum::<f32>()
}

/// `(Σ g, Σ g·x̂)` over one plane, `x̂ = (x − mean)·inv`, with `g` overwritten by `act'(z)·g`
/// where `z = x̂·γ + β` (the activation's backward fused into the reduction).
#[inline(always)]
fn plane_backward<A: Pointwise>(x: &[f32], g: &mut [f32], mean: f32, inv: f32, gamma: f32, beta: f32) -> (f32, f32) {
    let mut s = [0.0f32; 8];
    let mut sx = [0.0f32; 8];
    let mut xs = x.chunks_exact(8);
    let mut gs = g.chunks_exact_mut(8);
    for (xc, gc) in (&mut xs).zip(&mut gs) {
        for i in 0..8 {
            let xhat = (xc[i] - mean) * inv;
            let dz = A::backward(xhat * gamma + beta, gc[i]);
            gc[i] = dz;
            s[i] += dz;
            sx[i] += dz * xhat;
        }
    }
    let (mut s, mut sx) = (s.iter().sum::<f32>(), sx.iter().sum::<f32>());
    for (xv, gv) in xs.remainder().iter().zip(gs.into_remainder()) {
        let xhat = (xv - mean) * inv;
        let dz = A::backward(xhat * gamma + beta, *gv);
        *gv = dz;
        s += dz;
        sx += dz * xhat;
    }
    (s, sx)
}

/// `(dγ, dβ)` from the per (sample, channel) `(Σ dz, Σ dz·x̂)`, summed over samples in order
/// (so the result does not depend on the thread count).
fn parameter_gradients(sums: &[(f32, f32)], c: usize) -> (Vec<f32>, Vec<f32>) {
    let mut dgamma = vec![0.0f32; c];
    let mut dbeta = vec![0.0f32; c];
    for sample in sums.chunks(c.max(1)) {
        for (ch, &(s, sx)) in sample.iter().enumerate() {
            dbeta[ch] += s;
            dgamma[ch] += sx;
        }
    }
    (dgamma, dbeta)
}

/// Channels-first layout `[N, C, …]`: a slab is one (sample, group).
struct First;
/// Channels-last layout `[N, T, C]`: a slab is one sample.
struct Last;

/// The forward pass on one slab of layout `L`; the aux results are `(mean, 1/σ)` per group.
struct Forward<'a, A, L> {
    gamma: &'a [f32],
    beta: &'a [f32],
    shape: Groups,
    epsilon: f32,
    types: PhantomData<(A, L)>,
}

/// The backward pass on one slab of layout `L`: the output gradient becomes the input's in
/// place; the aux results are `(Σ dz, Σ dz·x̂)` per channel.
struct Backward<'a, A, L> {
    gamma: &'a [f32],
    beta: &'a [f32],
    mean: &'a [f32],
    inv_std: &'a [f32],
    shape: Groups,
    types: PhantomData<(A, L)>,
}

impl<A: Pointwise> SlabKernel<(f32, f32)> for Forward<'_, A, First> {
    #[inline(always)]
    fn run(&self, i: usize, x: &[f32], y: &mut [f32], stats: &mut [(f32, f32)]) {
        let (cpg, hw) = (self.shape.channels_per_group(), self.shape.hw);
        let m = self.shape.slab() as f32;
        let mean = sum(x) / m;
        let inv = 1.0 / (sum_sq_centred(x, mean) / m + self.epsilon).sqrt();
        let first = (i % self.shape.groups) * cpg;
        for j in 0..cpg {
            let (a, b) = (inv * self.gamma[first + j], self.beta[first + j]);
            let plane = j * hw..(j + 1) * hw;
            for (o, &v) in y[plane.clone()].iter_mut().zip(&x[plane]) {
                *o = A::forward((v - mean) * a + b);
            }
        }
        stats[0] = (mean, inv);
    }
}

/// `y = act((x − mean)/σ · γ + β)` per group, on an `[N, C, …]` map or, `channels_last`, on an
/// `[N, T, C]` one (`shape.hw` is `T`; the UNet's layout, where a group is a block of columns,
/// so the sums run down the rows per channel, vectorised across channels, and are then added per
/// group). Returns the per-(sample, group) `(mean, 1/σ)` that the backward pass reuses.
pub(crate) fn forward<A: Pointwise>(
    shape: Groups,
    channels_last: bool,
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    epsilon: f32,
    y: &mut [f32],
) -> (Vec<f32>, Vec<f32>) {
    debug_assert!(x.len() == shape.len() && y.len() == shape.len());
    debug_assert!(gamma.len() == shape.c && beta.len() == shape.c);
    let mut stats = vec![(0.0f32, 0.0f32); shape.slabs()];
    if channels_last {
        let kernel = Forward::<A, Last> { gamma, beta, shape, epsilon, types: PhantomData };
        let sample = shape.hw * shape.c;
        for_each_slab(&kernel, (x, sample), (y, sample), (&mut stats, shape.groups));
    } else {
        let kernel = Forward::<A, First> { gamma, beta, shape, epsilon, types: PhantomData };
        for_each_slab(&kernel, (x, shape.slab()), (y, shape.slab()), (&mut stats, 1));
    }
    stats.into_iter().unzip()
}

impl<A: Pointwise> SlabKernel<(f32, f32)> for Backward<'_, A, First> {
    #[inline(always)]
    fn run(&self, i: usize, x: &[f32], g: &mut [f32], channel: &mut [(f32, f32)]) {
        let (cpg, hw) = (self.shape.channels_per_group(), self.shape.hw);
        let m = self.shape.slab() as f32;
        let (mu, inv) = (self.mean[i], self.inv_std[i]);
        let first = (i % self.shape.groups) * cpg;
        let (mut m1, mut m2) = (0.0f32, 0.0f32);
        for (j, sums) in channel.iter_mut().enumerate() {
            let plane = j * hw..(j + 1) * hw;
            let gm = self.gamma[first + j];
            *sums = plane_backward::<A>(&x[plane.clone()], &mut g[plane], mu, inv, gm, self.beta[first + j]);
            m1 += gm * sums.0;
            m2 += gm * sums.1;
        }
        let (m1, m2) = (m1 / m, m2 / m);
        for j in 0..cpg {
            let gm = self.gamma[first + j];
            let plane = j * hw..(j + 1) * hw;
            for (d, &v) in g[plane.clone()].iter_mut().zip(&x[plane]) {
                let xhat = (v - mu) * inv;
                *d = inv * (gm * *d - m1 - xhat * m2);
            }
        }
    }
}

/// The gradients of [`forward`] (same layout): `g` (the output's gradient) becomes the input's,
/// and the returned pair is `(dγ, dβ)`.
///
/// With `dz = act'(z)·g` and `x̂ = (x − mean)/σ`, per channel `dβ = Σ dz`, `dγ = Σ dz·x̂`, and
/// per group `dx = (γ·dz − mean(γ·dz) − x̂·mean(γ·dz·x̂)) / σ`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward<A: Pointwise>(
    shape: Groups,
    channels_last: bool,
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    mean: &[f32],
    inv_std: &[f32],
    g: &mut [f32],
) -> (Vec<f32>, Vec<f32>) {
    debug_assert!(x.len() == shape.len() && g.len() == shape.len());
    debug_assert!(mean.len() == shape.slabs() && inv_std.len() == shape.slabs());
    // Per (sample, channel) sums, reduced over samples at the end (deterministic order). `g` is
    // both read and written: it goes in as the output slab, with `x` as the input.
    let mut sums = vec![(0.0f32, 0.0f32); shape.n * shape.c];
    if channels_last {
        let kernel = Backward::<A, Last> { gamma, beta, mean, inv_std, shape, types: PhantomData };
        let sample = shape.hw * shape.c;
        for_each_slab(&kernel, (x, sample), (g, sample), (&mut sums, shape.c));
    } else {
        let kernel = Backward::<A, First> { gamma, beta, mean, inv_std, shape, types: PhantomData };
        let cpg = shape.channels_per_group();
        for_each_slab(&kernel, (x, shape.slab()), (g, shape.slab()), (&mut sums, cpg));
    }
    parameter_gradients(&sums, shape.c)
}

impl<A: Pointwise> SlabKernel<(f32, f32)> for Forward<'_, A, Last> {
    #[inline(always)]
    fn run(&self, _: usize, x: &[f32], y: &mut [f32], stats: &mut [(f32, f32)]) {
        let (c, cpg) = (self.shape.c, self.shape.channels_per_group());
        let m = self.shape.slab() as f32;
        let mut column = vec![0.0f32; c];
        for row in x.chunks_exact(c) {
            for (s, v) in column.iter_mut().zip(row) {
                *s += v;
            }
        }
        let mut mean = vec![0.0f32; c];
        for (g, block) in mean.chunks_mut(cpg).enumerate() {
            block.fill(column[g * cpg..(g + 1) * cpg].iter().sum::<f32>() / m);
        }
        column.fill(0.0);
        for row in x.chunks_exact(c) {
            for ((s, v), mu) in column.iter_mut().zip(row).zip(&mean) {
                let d = v - mu;
                *s += d * d;
            }
        }
        // Per channel: the scale 1/σ·γ (the column sums are done with; reuse their buffer).
        for (g, stat) in stats.iter_mut().enumerate() {
            let block = g * cpg..(g + 1) * cpg;
            let inv = 1.0 / (column[block.clone()].iter().sum::<f32>() / m + self.epsilon).sqrt();
            *stat = (mean[g * cpg], inv);
            for (a, gm) in column[block.clone()].iter_mut().zip(&self.gamma[block]) {
                *a = inv * gm;
            }
        }
        for (out, row) in y.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
            for ((((o, v), mu), a), b) in out.iter_mut().zip(row).zip(&mean).zip(&column).zip(self.beta) {
                *o = A::forward((v - mu) * a + b);
            }
        }
    }
}

impl<A: Pointwise> SlabKernel<(f32, f32)> for Backward<'_, A, Last> {
    #[inline(always)]
    fn run(&self, i: usize, x: &[f32], g: &mut [f32], channel: &mut [(f32, f32)]) {
        let (c, cpg, groups) = (self.shape.c, self.shape.channels_per_group(), self.shape.groups);
        let m = self.shape.slab() as f32;
        let (gamma, beta) = (self.gamma, self.beta);
        // Per channel: the group's mean and 1/σ.
        let mut mu = vec![0.0f32; c];
        let mut inv = vec![0.0f32; c];
        for gi in 0..groups {
            mu[gi * cpg..(gi + 1) * cpg].fill(self.mean[i * groups + gi]);
            inv[gi * cpg..(gi + 1) * cpg].fill(self.inv_std[i * groups + gi]);
        }
        let (mut s, mut sx) = (vec![0.0f32; c], vec![0.0f32; c]);
        for (grow, row) in g.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
            for ch in 0..c {
                let xhat = (row[ch] - mu[ch]) * inv[ch];
                let dz = A::backward(xhat * gamma[ch] + beta[ch], grow[ch]);
                grow[ch] = dz;
                s[ch] += dz;
                sx[ch] += dz * xhat;
            }
        }
        // Per group: mean(γ·dz) and mean(γ·dz·x̂), spread back over the group's channels.
        let (mut m1, mut m2) = (vec![0.0f32; c], vec![0.0f32; c]);
        for gi in 0..groups {
            let block = gi * cpg..(gi + 1) * cpg;
            let (mut a, mut b) = (0.0f32, 0.0f32);
            for ch in block.clone() {
                a += gamma[ch] * s[ch];
                b += gamma[ch] * sx[ch];
            }
            m1[block.clone()].fill(a / m);
            m2[block].fill(b / m);
        }
        for (grow, row) in g.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
            for ch in 0..c {
                let xhat = (row[ch] - mu[ch]) * inv[ch];
                grow[ch] = inv[ch] * (gamma[ch] * grow[ch] - m1[ch] - xhat * m2[ch]);
            }
        }
        for ((out, a), b) in channel.iter_mut().zip(s).zip(sx) {
            *out = (a, b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::elementwise::{Mish, Swish};
    use super::*;

    /// GroupNorm + activation and its gradients in f64, by the definitions (not the identities
    /// the kernel uses): the backward by central differences of the scalar loss `Σ w·y`.
    fn reference(shape: Groups, x: &[f64], gamma: &[f64], beta: &[f64], act: fn(f64) -> f64) -> Vec<f64> {
        let (cpg, hw) = (shape.channels_per_group(), shape.hw);
        let slab = shape.slab();
        let mut y = vec![0.0; x.len()];
        for s in 0..shape.slabs() {
            let xs = &x[s * slab..(s + 1) * slab];
            let mean = xs.iter().sum::<f64>() / slab as f64;
            let var = xs.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / slab as f64;
            let inv = 1.0 / (var + 1e-5).sqrt();
            for j in 0..cpg {
                let ch = (s % shape.groups) * cpg + j;
                for k in 0..hw {
                    let idx = s * slab + j * hw + k;
                    y[idx] = act((x[idx] - mean) * inv * gamma[ch] + beta[ch]);
                }
            }
        }
        y
    }

    fn silu(v: f64) -> f64 {
        v / (1.0 + (-v).exp())
    }

    fn values(n: usize, seed: u32, scale: f32, offset: f32) -> Vec<f32> {
        super::super::tests::values(n, seed).into_iter().map(|v| offset + scale * v).collect()
    }

    #[test]
    fn forward_and_backward_match_f64_definitions() {
        // One shape below the parallel threshold, one above; a mean far from zero too.
        for (shape, offset) in
            [(Groups { n: 2, c: 6, hw: 5, groups: 3 }, 0.0), (Groups { n: 3, c: 32, hw: 12 * 12, groups: 2 }, 40.0)]
        {
            let x = values(shape.len(), 1, 3.0, offset);
            let gamma = values(shape.c, 2, 1.0, 1.0);
            let beta = values(shape.c, 3, 0.5, 0.0);
            let w = values(shape.len(), 4, 1.0, 0.0);
            let f64s = |v: &[f32]| v.iter().map(|&a| f64::from(a)).collect::<Vec<_>>();
            let (xd, gd, bd, wd) = (f64s(&x), f64s(&gamma), f64s(&beta), f64s(&w));

            let mut y = vec![0.0; shape.len()];
            let (mean, inv) = forward::<Swish>(shape, false, &x, &gamma, &beta, 1e-5, &mut y);
            let want = reference(shape, &xd, &gd, &bd, silu);
            for (a, b) in y.iter().zip(&want) {
                assert!((f64::from(*a) - b).abs() < 2e-5 * b.abs().max(1.0), "forward: {a} against {b}");
            }

            let mut g = w.clone();
            let (dgamma, dbeta) = backward::<Swish>(shape, false, &x, &gamma, &beta, &mean, &inv, &mut g);
            let loss = |x: &[f64], gamma: &[f64], beta: &[f64]| -> f64 {
                reference(shape, x, gamma, beta, silu).iter().zip(&wd).map(|(y, w)| y * w).sum()
            };
            let numeric = |v: &[f64], i: usize, which: usize| {
                let h = 1e-4;
                let (mut p, mut q) = (v.to_vec(), v.to_vec());
                p[i] += h;
                q[i] -= h;
                let (lp, lq) = match which {
                    0 => (loss(&p, &gd, &bd), loss(&q, &gd, &bd)),
                    1 => (loss(&xd, &p, &bd), loss(&xd, &q, &bd)),
                    _ => (loss(&xd, &gd, &p), loss(&xd, &gd, &q)),
                };
                (lp - lq) / (2.0 * h)
            };
            for i in (0..shape.len()).step_by(7) {
                let want = numeric(&xd, i, 0);
                assert!(
                    (f64::from(g[i]) - want).abs() < 1e-3 * want.abs().max(1.0),
                    "dx[{i}]: {} against {want}",
                    g[i]
                );
            }
            for ch in 0..shape.c {
                let (wg, wb) = (numeric(&gd, ch, 1), numeric(&bd, ch, 2));
                assert!(
                    (f64::from(dgamma[ch]) - wg).abs() < 1e-3 * wg.abs().max(1.0),
                    "dγ[{ch}]: {} against {wg}",
                    dgamma[ch]
                );
                assert!(
                    (f64::from(dbeta[ch]) - wb).abs() < 1e-3 * wb.abs().max(1.0),
                    "dβ[{ch}]: {} against {wb}",
                    dbeta[ch]
                );
            }
        }
    }

    #[test]
    fn channels_last_equals_channels_first_transposed() {
        for shape in [Groups { n: 2, c: 8, hw: 8, groups: 2 }, Groups { n: 8, c: 256, hw: 8, groups: 8 }] {
            let (n, c, t) = (shape.n, shape.c, shape.hw);
            let x_last = values(shape.len(), 5, 2.0, 0.5);
            let g_last = values(shape.len(), 6, 1.0, 0.0);
            let gamma = values(c, 7, 0.5, 1.0);
            let beta = values(c, 8, 0.5, 0.0);
            // [N, T, C] → [N, C, T].
            let first = |v: &[f32]| {
                let mut out = vec![0.0; v.len()];
                for (b, ti, ch) in (0..n).flat_map(|b| (0..t).flat_map(move |ti| (0..c).map(move |ch| (b, ti, ch)))) {
                    out[b * c * t + ch * t + ti] = v[b * t * c + ti * c + ch];
                }
                out
            };
            let (mut y_last, mut y_first) = (vec![0.0; shape.len()], vec![0.0; shape.len()]);
            let (m_l, i_l) = forward::<Mish>(shape, true, &x_last, &gamma, &beta, 1e-5, &mut y_last);
            let (m_f, i_f) = forward::<Mish>(shape, false, &first(&x_last), &gamma, &beta, 1e-5, &mut y_first);
            let close = |a: &[f32], b: &[f32], tol: f32, what: &str| {
                for (i, (p, q)) in a.iter().zip(b).enumerate() {
                    assert!((p - q).abs() <= tol * q.abs().max(1.0), "{what}[{i}]: {p} against {q}");
                }
            };
            close(&first(&y_last), &y_first, 1e-5, "y");
            close(&m_l, &m_f, 1e-5, "mean");
            close(&i_l, &i_f, 1e-5, "1/σ");
            let (mut dx_last, mut dx_first) = (g_last.clone(), first(&g_last));
            let (dg_l, db_l) = backward::<Mish>(shape, true, &x_last, &gamma, &beta, &m_l, &i_l, &mut dx_last);
            let (dg_f, db_f) =
                backward::<Mish>(shape, false, &first(&x_last), &gamma, &beta, &m_f, &i_f, &mut dx_first);
            close(&first(&dx_last), &dx_first, 1e-4, "dx");
            close(&dg_l, &dg_f, 1e-4, "dγ");
            close(&db_l, &db_f, 1e-4, "dβ");
        }
    }
}
