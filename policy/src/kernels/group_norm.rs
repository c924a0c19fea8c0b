//! GroupNorm followed by an activation, forward and backward, on NCHW `f32` slices: one pass to
//! reduce and one to write per direction, where the composed Burn form (`encoder::ops::group_norm`
//! then SiLU) takes about ten passes forward and twenty recorded ops backward.
//!
//! A group's values are contiguous in NCHW (`channels / groups` planes of `h·w`), so every
//! (sample, group) slab is reduced and written independently: serially for small maps, on the
//! rayon pool otherwise. Statistics are the two-pass mean and biased variance, as PyTorch's.

use pulp::Arch;
use rayon::prelude::*;

use super::elementwise::CHUNK;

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
            *a = d.mul_add(d, *a);
        }
    }
    acc.iter().sum::<f32>() + chunks.remainder().iter().map(|v| (v - mean) * (v - mean)).sum::<f32>()
}

/// `(Σ g, Σ g·x̂)` over one plane, `x̂ = (x − mean)·inv`, with `g` overwritten by `act'(z)·g`
/// where `z = x̂·γ + β` (the activation's backward fused into the reduction).
#[inline(always)]
fn plane_backward<G: Fn(f32, f32) -> f32>(
    x: &[f32],
    g: &mut [f32],
    mean: f32,
    inv: f32,
    gamma: f32,
    beta: f32,
    act_grad: G,
) -> (f32, f32) {
    let mut s = [0.0f32; 8];
    let mut sx = [0.0f32; 8];
    let mut xs = x.chunks_exact(8);
    let mut gs = g.chunks_exact_mut(8);
    for (xc, gc) in (&mut xs).zip(&mut gs) {
        for i in 0..8 {
            let xhat = (xc[i] - mean) * inv;
            let dz = act_grad(xhat.mul_add(gamma, beta), gc[i]);
            gc[i] = dz;
            s[i] += dz;
            sx[i] = dz.mul_add(xhat, sx[i]);
        }
    }
    let (mut s, mut sx) = (s.iter().sum::<f32>(), sx.iter().sum::<f32>());
    for (xv, gv) in xs.remainder().iter().zip(gs.into_remainder()) {
        let xhat = (xv - mean) * inv;
        let dz = act_grad(xhat.mul_add(gamma, beta), *gv);
        *gv = dz;
        s += dz;
        sx = dz.mul_add(xhat, sx);
    }
    (s, sx)
}

/// Runs `f(slab index, x slab, out slab, aux slab)` over every (sample, group) slab, in
/// parallel when the tensor is large; `aux` holds `aux_per_slab` results per slab.
fn for_each_slab<T, F>(shape: Groups, x: &[f32], out: &mut [f32], aux: &mut [T], aux_per_slab: usize, f: F)
where
    T: Send,
    F: Fn(usize, &[f32], &mut [f32], &mut [T]) + Sync,
{
    let slab = shape.slab();
    if slab == 0 || aux_per_slab == 0 {
        return;
    }
    let run = |(i, ((x, out), aux)): (usize, ((&[f32], &mut [f32]), &mut [T]))| {
        Arch::new().dispatch(
            #[inline(always)]
            || f(i, x, out, aux),
        )
    };
    if shape.len() <= CHUNK {
        x.chunks(slab).zip(out.chunks_mut(slab)).zip(aux.chunks_mut(aux_per_slab)).enumerate().for_each(run);
    } else {
        x.par_chunks(slab)
            .zip(out.par_chunks_mut(slab))
            .zip(aux.par_chunks_mut(aux_per_slab))
            .enumerate()
            .for_each(run);
    }
}

/// `y = act((x − mean)/σ · γ + β)` per group; returns the per-slab `(mean, 1/σ)` that the
/// backward pass reuses.
pub(crate) fn forward<A: Fn(f32) -> f32 + Copy + Sync>(
    shape: Groups,
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    epsilon: f32,
    y: &mut [f32],
    act: A,
) -> (Vec<f32>, Vec<f32>) {
    debug_assert!(x.len() == shape.len() && y.len() == shape.len());
    debug_assert!(gamma.len() == shape.c && beta.len() == shape.c);
    let (cpg, hw, groups) = (shape.channels_per_group(), shape.hw, shape.groups);
    let m = shape.slab() as f32;
    let mut stats = vec![(0.0f32, 0.0f32); shape.slabs()];
    for_each_slab(shape, x, y, &mut stats, 1, |i, x, y, stats| {
        let mean = sum(x) / m;
        let inv = 1.0 / (sum_sq_centred(x, mean) / m + epsilon).sqrt();
        let first = (i % groups) * cpg;
        for j in 0..cpg {
            let (a, b) = (inv * gamma[first + j], beta[first + j]);
            let plane = j * hw..(j + 1) * hw;
            for (o, &v) in y[plane.clone()].iter_mut().zip(&x[plane]) {
                *o = act((v - mean).mul_add(a, b));
            }
        }
        stats[0] = (mean, inv);
    });
    stats.into_iter().unzip()
}

/// The gradients of [`forward`]: `g` (the output's gradient) becomes the input's, and the
/// returned pair is `(dγ, dβ)`.
///
/// With `dz = act'(z)·g` and `x̂ = (x − mean)/σ`, per channel `dβ = Σ dz`, `dγ = Σ dz·x̂`, and
/// per group `dx = (γ·dz − mean(γ·dz) − x̂·mean(γ·dz·x̂)) / σ`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward<G: Fn(f32, f32) -> f32 + Copy + Sync>(
    shape: Groups,
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    mean: &[f32],
    inv_std: &[f32],
    g: &mut [f32],
    act_grad: G,
) -> (Vec<f32>, Vec<f32>) {
    debug_assert!(x.len() == shape.len() && g.len() == shape.len());
    debug_assert!(mean.len() == shape.slabs() && inv_std.len() == shape.slabs());
    let (cpg, hw, groups) = (shape.channels_per_group(), shape.hw, shape.groups);
    let m = shape.slab() as f32;
    // Per (sample, channel) sums, reduced over samples at the end (deterministic order).
    let mut sums = vec![(0.0f32, 0.0f32); shape.n * shape.c];
    // `g` is both read and written: it goes in as the output slab, with `x` alongside.
    for_each_slab(shape, x, g, &mut sums, cpg, |i, x, g, channel| {
        let (mu, inv) = (mean[i], inv_std[i]);
        let first = (i % groups) * cpg;
        let (mut m1, mut m2) = (0.0f32, 0.0f32);
        for (j, sums) in channel.iter_mut().enumerate() {
            let plane = j * hw..(j + 1) * hw;
            let gm = gamma[first + j];
            *sums = plane_backward(&x[plane.clone()], &mut g[plane], mu, inv, gm, beta[first + j], act_grad);
            m1 += gm * sums.0;
            m2 += gm * sums.1;
        }
        let (m1, m2) = (m1 / m, m2 / m);
        for j in 0..cpg {
            let gm = gamma[first + j];
            let plane = j * hw..(j + 1) * hw;
            for (d, &v) in g[plane.clone()].iter_mut().zip(&x[plane]) {
                let xhat = (v - mu) * inv;
                *d = inv * (gm * *d - m1 - xhat * m2);
            }
        }
    });
    let mut dgamma = vec![0.0f32; shape.c];
    let mut dbeta = vec![0.0f32; shape.c];
    for sample in sums.chunks(shape.c.max(1)) {
        for (ch, &(s, sx)) in sample.iter().enumerate() {
            dbeta[ch] += s;
            dgamma[ch] += sx;
        }
    }
    (dgamma, dbeta)
}

#[cfg(test)]
mod tests {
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
        // A small deterministic generator (xorshift) is enough for test data.
        let mut s = seed.wrapping_mul(2_654_435_761).max(1);
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                offset + scale * ((s as f32 / u32::MAX as f32) * 2.0 - 1.0)
            })
            .collect()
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
            let (mean, inv) = forward(shape, &x, &gamma, &beta, 1e-5, &mut y, super::super::elementwise::swish);
            let want = reference(shape, &xd, &gd, &bd, silu);
            for (a, b) in y.iter().zip(&want) {
                assert!((f64::from(*a) - b).abs() < 2e-5 * b.abs().max(1.0), "forward: {a} against {b}");
            }

            let mut g = w.clone();
            let (dgamma, dbeta) =
                backward(shape, &x, &gamma, &beta, &mean, &inv, &mut g, super::super::elementwise::swish_grad);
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
}
