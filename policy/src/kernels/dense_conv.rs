//! The weight gradient of a dense 2-D convolution (groups = 1) as matrix products: the input
//! unrolled into patch rows ("im2row": one row of `C·kh·kw` input values per output pixel),
//! then `dW = Σₙ gradₙ · rowsₙ` by flex's gemm (`extension`'s `fused_conv2d_weight_grad`).
//!
//! Burn's default weight gradient is itself a conv — input and gradient with batch and channels
//! swapped, the whole output map as its kernel — which burn-flex runs as a direct loop behind
//! an expand copy: 24 % of the `small` training step, more than every other conv pass together.
//! Here it is one unroll pass and gemm.
//!
//! Two ways to form the sum, by which costs fewer memory passes (this machine's element-wise
//! passes are bandwidth-bound): with `K = C·kh·kw` taps and `P` output pixels per sample,
//!
//! - `K ≤ P` (the early, large maps): one `[O, P] · [P, K]` product per sample, then the `N`
//!   products of `O·K` values summed ([`sum_over_batch`]);
//! - `K > P` (the late, small maps): the gradient reordered to `[O, N·P]`
//!   ([`channels_major`], `N·O·P` values, fewer than `N·O·K`) and one `[O, N·P] · [N·P, K]`
//!   product.

use super::conv_geometry::ConvGeometry;
use super::simd::{SlabKernel, for_each_slab};

/// One sample's patch rows: `rows[(oy·wo + ox)·K + (ch·kh + ky)·kw + kx] = x[ch, iy, ix]`, zero
/// where the tap falls in the padding. (The slab is zeroed here although the allocator's pages
/// are zero already: leaving it out was measured no faster, 4 interleaved blocks.)
struct Im2RowSample {
    g: ConvGeometry,
    wo: usize,
}

impl SlabKernel<()> for Im2RowSample {
    #[inline(always)]
    fn run(&self, _: usize, x: &[f32], rows: &mut [f32], _: &mut [()]) {
        let (g, wo) = (self.g, self.wo);
        let [kh, kw] = g.kernel;
        let (taps, sw) = (g.c * g.taps(), g.stride[1]);
        rows.fill(0.0);
        // One output row at a time: its `wo · K` values stay in L1 while every tap of every
        // channel is scattered into them.
        for (oy, block) in rows.chunks_exact_mut(wo * taps).enumerate() {
            for ch in 0..g.c {
                let plane = &x[ch * g.h * g.w..(ch + 1) * g.h * g.w];
                for ky in 0..kh {
                    let Some(iy) = g.row(oy, ky) else { continue };
                    let input = &plane[iy * g.w..(iy + 1) * g.w];
                    for kx in 0..kw {
                        let (lo, hi, ix) = g.columns(kx, wo);
                        let tap = (ch * kh + ky) * kw + kx;
                        let outputs = block[lo * taps + tap..].iter_mut().step_by(taps).take(hi - lo);
                        for (o, v) in outputs.zip(input[ix..].iter().step_by(sw)) {
                            *o = *v;
                        }
                    }
                }
            }
        }
    }
}

/// The patch rows of every sample, `[n, ho·wo, c·kh·kw]` (that is, `[n·ho·wo, c·kh·kw]`), for the
/// NCHW input `x` (`n·c·h·w` values); empty if the kernel does not fit the padded map.
pub(crate) fn im2row(g: ConvGeometry, x: &[f32]) -> Vec<f32> {
    let Some([ho, wo]) = g.output() else { return Vec::new() };
    debug_assert_eq!(x.len(), g.n * g.c * g.h * g.w);
    let per_sample = ho * wo * g.c * g.taps();
    let mut rows = vec![0.0f32; g.n * per_sample];
    let mut unit = vec![(); g.n];
    for_each_slab(&Im2RowSample { g, wo }, (x, g.c * g.h * g.w), (&mut rows, per_sample), (&mut unit, 1));
    rows
}

/// `Σₙ products[n]` for `products` of `n` consecutive blocks of `len` values, summed in sample
/// order (the same bits whatever the thread count).
pub(crate) fn sum_over_batch(products: &[f32], len: usize) -> Vec<f32> {
    let mut sum = vec![0.0f32; len];
    if len == 0 {
        return sum;
    }
    for block in products.chunks_exact(len) {
        for (s, v) in sum.iter_mut().zip(block) {
            *s += v;
        }
    }
    sum
}

/// The `[n, o, p]` gradient reordered to `[o, n, p]` (that is, `[o, n·p]`).
pub(crate) fn channels_major(grad: &[f32], n: usize, o: usize, p: usize) -> Vec<f32> {
    debug_assert_eq!(grad.len(), n * o * p);
    let mut out = vec![0.0f32; grad.len()];
    if p == 0 {
        return out;
    }
    for (i, run) in grad.chunks_exact(p).enumerate() {
        let (sample, channel) = (i / o.max(1), i % o.max(1));
        let at = (channel * n + sample) * p;
        out[at..at + p].copy_from_slice(run);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::tests::values;
    use super::*;

    /// The weight gradient by its definition, in f64: `dW[o, ch, ky, kx] = Σ g[n, o, oy, ox] ·
    /// x[n, ch, iy, ix]` over the taps inside the map.
    fn reference_weight_grad(g: ConvGeometry, o: usize, x: &[f32], grad: &[f32]) -> Vec<f64> {
        let [ho, wo] = g.output().unwrap_or([0, 0]);
        let [kh, kw] = g.kernel;
        let mut dw = vec![0.0; o * g.c * kh * kw];
        for n in 0..g.n {
            for oc in 0..o {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let gv = f64::from(grad[((n * o + oc) * ho + oy) * wo + ox]);
                        for ch in 0..g.c {
                            for ky in 0..kh {
                                for kx in 0..kw {
                                    let iy = (oy * g.stride[0] + ky * g.dilation[0]) as isize - g.padding[0] as isize;
                                    let ix = (ox * g.stride[1] + kx * g.dilation[1]) as isize - g.padding[1] as isize;
                                    if (0..g.h as isize).contains(&iy) && (0..g.w as isize).contains(&ix) {
                                        let xv = x[((n * g.c + ch) * g.h + iy as usize) * g.w + ix as usize];
                                        dw[((oc * g.c + ch) * kh + ky) * kw + kx] += gv * f64::from(xv);
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        dw
    }

    /// The small CNN's geometry (3×3, stride 2, padding 1) on even and odd maps, stride 1, an
    /// asymmetric padding, a dilated kernel and a map smaller than the kernel on one side.
    fn cases() -> Vec<ConvGeometry> {
        let conv = |n, c, h, w, k, s, padding| ConvGeometry {
            n,
            c,
            h,
            w,
            kernel: [k, k],
            stride: [s, s],
            dilation: [1, 1],
            padding,
        };
        vec![
            conv(2, 3, 12, 12, 3, 2, [1, 1, 1, 1]),
            conv(3, 4, 7, 9, 3, 2, [1, 1, 1, 1]),
            conv(2, 2, 6, 5, 3, 1, [1, 1, 1, 1]),
            conv(1, 3, 9, 9, 5, 2, [1, 1, 2, 2]),
            conv(2, 2, 2, 3, 3, 1, [1, 1, 1, 1]),
            ConvGeometry { dilation: [2, 2], ..conv(1, 2, 9, 10, 3, 1, [2, 2, 2, 2]) },
        ]
    }

    #[test]
    fn both_sums_give_the_definitions_weight_gradient() {
        for g in cases() {
            let [ho, wo] = g.output().unwrap();
            let (o, p, k) = (3, ho * wo, g.c * g.taps());
            let x = values(g.n * g.c * g.h * g.w, 11);
            let grad = values(g.n * o * p, 12);
            let rows = im2row(g, &x);
            assert_eq!(rows.len(), g.n * p * k);
            // Per sample [O, P]·[P, K], summed over the batch.
            let mut products = vec![0.0f32; g.n * o * k];
            for n in 0..g.n {
                for oc in 0..o {
                    for t in 0..k {
                        products[(n * o + oc) * k + t] =
                            (0..p).map(|q| grad[(n * o + oc) * p + q] * rows[(n * p + q) * k + t]).sum();
                    }
                }
            }
            let per_sample = sum_over_batch(&products, o * k);
            // One [O, N·P]·[N·P, K] product of the reordered gradient.
            let major = channels_major(&grad, g.n, o, p);
            let one_product: Vec<f32> = (0..o * k)
                .map(|i| (0..g.n * p).map(|q| major[(i / k) * g.n * p + q] * rows[q * k + i % k]).sum())
                .collect();
            let want = reference_weight_grad(g, o, &x, &grad);
            for (i, w) in want.iter().enumerate() {
                for (name, got) in [("per sample", &per_sample), ("one product", &one_product)] {
                    assert!((f64::from(got[i]) - w).abs() < 1e-4, "{g:?} {name} dw[{i}]: {} against {w}", got[i]);
                }
            }
        }
    }

    #[test]
    fn im2row_writes_every_value_and_zero_padding() {
        let g = ConvGeometry {
            n: 1,
            c: 1,
            h: 2,
            w: 2,
            kernel: [3, 3],
            stride: [1, 1],
            dilation: [1, 1],
            padding: [1, 1, 1, 1],
        };
        let rows = im2row(g, &[1.0, 2.0, 3.0, 4.0]);
        // Output pixel (0, 0): the 3×3 window centred on input (0, 0).
        assert_eq!(&rows[..9], &[0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 0.0, 3.0, 4.0]);
        // Output pixel (1, 1): centred on input (1, 1).
        assert_eq!(&rows[27..], &[1.0, 2.0, 0.0, 3.0, 4.0, 0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn channels_major_reorders_blocks() {
        // n = 2, o = 3, p = 2: block (sample, channel) moves to (channel, sample).
        let grad: Vec<f32> = (0..12).map(|v| v as f32).collect();
        let out = channels_major(&grad, 2, 3, 2);
        assert_eq!(out, vec![0.0, 1.0, 6.0, 7.0, 2.0, 3.0, 8.0, 9.0, 4.0, 5.0, 10.0, 11.0]);
        assert_eq!(sum_over_batch(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 2), vec![9.0, 12.0]);
    }
}
