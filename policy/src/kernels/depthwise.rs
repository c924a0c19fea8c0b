//! Depthwise 2-D convolution (one filter per channel), forward and backward, on NCHW `f32`
//! slices: a direct loop per (sample, channel) plane whose inner loop runs along an output row
//! (contiguous for stride 1, so it vectorises), the planes on the rayon pool.
//!
//! burn-flex's grouped conv pays a fixed cost of a few hundred ns per plane, which dominates on
//! the small maps of EfficientNet's last stages, and its backward (a transposed conv plus a loop
//! over the groups for the weight gradient) is 5–8× its forward. Here both directions are one
//! pass over the planes.

use super::conv_geometry::ConvGeometry;
use super::simd::{SlabKernel, for_each_slab};

/// `out[lo..hi] += w · input[ix..]` with stride `sw` through the input.
#[inline(always)]
fn axpy_row(out: &mut [f32], input: &[f32], w: f32, sw: usize) {
    if sw == 1 {
        for (o, v) in out.iter_mut().zip(input) {
            *o += v * w;
        }
    } else {
        for (o, v) in out.iter_mut().zip(input.iter().step_by(sw)) {
            *o += v * w;
        }
    }
}

/// The forward pass on one (sample, channel) plane.
struct ForwardPlane<'a> {
    d: ConvGeometry,
    wo: usize,
    weight: &'a [f32],
    bias: &'a [f32],
}

impl SlabKernel<()> for ForwardPlane<'_> {
    #[inline(always)]
    fn run(&self, p: usize, x: &[f32], y: &mut [f32], _: &mut [()]) {
        let (d, wo) = (self.d, self.wo);
        let (taps, kw) = (d.taps(), d.kernel[1]);
        let ch = p % d.c;
        let wts = &self.weight[ch * taps..(ch + 1) * taps];
        y.fill(self.bias[ch]);
        for (oy, out) in y.chunks_exact_mut(wo).enumerate() {
            for ky in 0..d.kernel[0] {
                let Some(iy) = d.row(oy, ky) else { continue };
                let input = &x[iy * d.w..(iy + 1) * d.w];
                for kx in 0..kw {
                    let (lo, hi, ix) = d.columns(kx, wo);
                    axpy_row(&mut out[lo..hi], &input[ix..], wts[ky * kw + kx], d.stride[1]);
                }
            }
        }
    }
}

/// `y = depthwise(x, weight) + bias`; `weight` is `[c, kh·kw]`, `bias` `[c]`, `y` `[n, c, ho, wo]`.
pub(crate) fn forward(d: ConvGeometry, x: &[f32], weight: &[f32], bias: &[f32], y: &mut [f32]) {
    let Some([ho, wo]) = d.output() else { return };
    debug_assert!(x.len() == d.n * d.c * d.h * d.w && y.len() == d.n * d.c * ho * wo);
    let mut unit = vec![(); d.n * d.c];
    for_each_slab(&ForwardPlane { d, wo, weight, bias }, (x, d.h * d.w), (y, ho * wo), (&mut unit, 1));
}

/// The input gradient on one plane: every output pixel's gradient scattered back along its taps.
struct InputGradPlane<'a> {
    d: ConvGeometry,
    wo: usize,
    weight: &'a [f32],
}

impl SlabKernel<()> for InputGradPlane<'_> {
    #[inline(always)]
    fn run(&self, p: usize, g: &[f32], dx: &mut [f32], _: &mut [()]) {
        let (d, wo) = (self.d, self.wo);
        let (taps, kw, sw) = (d.taps(), d.kernel[1], d.stride[1]);
        let ch = p % d.c;
        let wts = &self.weight[ch * taps..(ch + 1) * taps];
        dx.fill(0.0);
        for (oy, grow) in g.chunks_exact(wo).enumerate() {
            for ky in 0..d.kernel[0] {
                let Some(iy) = d.row(oy, ky) else { continue };
                let row = &mut dx[iy * d.w..(iy + 1) * d.w];
                for kx in 0..kw {
                    let wv = wts[ky * kw + kx];
                    let (lo, hi, ix) = d.columns(kx, wo);
                    if sw == 1 {
                        for (o, v) in row[ix..].iter_mut().zip(&grow[lo..hi]) {
                            *o += v * wv;
                        }
                    } else {
                        for (o, v) in row[ix..].iter_mut().step_by(sw).zip(&grow[lo..hi]) {
                            *o += v * wv;
                        }
                    }
                }
            }
        }
    }
}

/// The weight and bias gradients' share of one plane: `taps + 1` sums (`Σ g·x` per tap, `Σ g`).
struct WeightGradPlane<'a> {
    d: ConvGeometry,
    wo: usize,
    g: &'a [f32],
}

impl SlabKernel<()> for WeightGradPlane<'_> {
    #[inline(always)]
    fn run(&self, p: usize, x: &[f32], out: &mut [f32], _: &mut [()]) {
        let (d, wo) = (self.d, self.wo);
        let (taps, kw, sw) = (d.taps(), d.kernel[1], d.stride[1]);
        let plane_out = self.g.len() / (d.n * d.c).max(1);
        let g = &self.g[p * plane_out..(p + 1) * plane_out];
        out.fill(0.0);
        let mut total = 0.0f32;
        for v in g {
            total += v;
        }
        out[taps] = total;
        for (oy, grow) in g.chunks_exact(wo).enumerate() {
            for ky in 0..d.kernel[0] {
                let Some(iy) = d.row(oy, ky) else { continue };
                let input = &x[iy * d.w..(iy + 1) * d.w];
                for kx in 0..kw {
                    let (lo, hi, ix) = d.columns(kx, wo);
                    let mut dot = 0.0f32;
                    if sw == 1 {
                        for (a, b) in grow[lo..hi].iter().zip(&input[ix..]) {
                            dot += a * b;
                        }
                    } else {
                        for (a, b) in grow[lo..hi].iter().zip(input[ix..].iter().step_by(sw)) {
                            dot += a * b;
                        }
                    }
                    out[ky * kw + kx] += dot;
                }
            }
        }
    }
}

/// The gradients of [`forward`] for the output gradient `g`: `(dx, dweight, dbias)` with
/// `dweight` `[c, kh·kw]`, summed over samples in order (independent of the thread count).
pub(crate) fn backward(d: ConvGeometry, x: &[f32], weight: &[f32], g: &[f32]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let taps = d.taps();
    let Some([ho, wo]) = d.output() else { return (vec![0.0; x.len()], vec![0.0; d.c * taps], vec![0.0; d.c]) };
    let (c, planes) = (d.c, d.n * d.c);
    let (plane_in, plane_out) = (d.h * d.w, ho * wo);
    debug_assert!(x.len() == planes * plane_in && g.len() == planes * plane_out);
    let mut unit = vec![(); planes];
    let mut dx = vec![0.0f32; x.len()];
    for_each_slab(&InputGradPlane { d, wo, weight }, (g, plane_out), (&mut dx, plane_in), (&mut unit, 1));
    let mut sums = vec![0.0f32; planes * (taps + 1)];
    for_each_slab(&WeightGradPlane { d, wo, g }, (x, plane_in), (&mut sums, taps + 1), (&mut unit, 1));
    let mut dweight = vec![0.0f32; c * taps];
    let mut dbias = vec![0.0f32; c];
    for (p, s) in sums.chunks_exact(taps + 1).enumerate() {
        let ch = p % c;
        for (a, b) in dweight[ch * taps..(ch + 1) * taps].iter_mut().zip(&s[..taps]) {
            *a += b;
        }
        dbias[ch] += s[taps];
    }
    (dx, dweight, dbias)
}

#[cfg(test)]
mod tests {
    use super::super::tests::values;
    use super::*;

    /// The conv by its definition, in f64.
    fn reference(d: ConvGeometry, x: &[f64], weight: &[f64], bias: &[f64]) -> Vec<f64> {
        let [ho, wo] = d.output().unwrap_or([0, 0]);
        let [kh, kw] = d.kernel;
        let mut y = vec![0.0; d.n * d.c * ho * wo];
        for p in 0..d.n * d.c {
            let ch = p % d.c;
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut s = bias[ch];
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let iy = (oy * d.stride[0] + ky * d.dilation[0]) as isize - d.padding[0] as isize;
                            let ix = (ox * d.stride[1] + kx * d.dilation[1]) as isize - d.padding[1] as isize;
                            if (0..d.h as isize).contains(&iy) && (0..d.w as isize).contains(&ix) {
                                s += weight[ch * kh * kw + ky * kw + kx]
                                    * x[p * d.h * d.w + iy as usize * d.w + ix as usize];
                            }
                        }
                    }
                    y[p * ho * wo + oy * wo + ox] = s;
                }
            }
        }
        y
    }

    /// EfficientNet-B0's geometries (3×3 and 5×5, stride 1 and 2 with TF-same asymmetric
    /// padding), a dilated one, and one too small for the kernel on one side.
    fn cases() -> Vec<ConvGeometry> {
        let dw = |n, c, h, w, k, s, padding| ConvGeometry {
            n,
            c,
            h,
            w,
            kernel: [k, k],
            stride: [s, s],
            dilation: [1, 1],
            padding,
        };
        let mut v = vec![
            dw(2, 3, 12, 12, 3, 1, [1, 1, 1, 1]),
            dw(2, 3, 12, 12, 3, 2, [0, 0, 1, 1]),
            dw(1, 4, 7, 9, 5, 2, [1, 1, 2, 2]),
            dw(3, 2, 6, 6, 5, 1, [2, 2, 2, 2]),
            dw(2, 2, 3, 3, 5, 1, [2, 2, 2, 2]),
            dw(1, 40, 24, 24, 5, 2, [1, 1, 2, 2]),
        ];
        v.push(ConvGeometry { dilation: [2, 2], ..dw(1, 2, 9, 10, 3, 1, [2, 2, 2, 2]) });
        v
    }

    #[test]
    fn forward_matches_the_definition() {
        for d in cases() {
            let [ho, wo] = d.output().unwrap();
            let x = values(d.n * d.c * d.h * d.w, 1);
            let wt = values(d.c * d.taps(), 2);
            let b = values(d.c, 3);
            let mut y = vec![0.0; d.n * d.c * ho * wo];
            forward(d, &x, &wt, &b, &mut y);
            let f64s = |v: &[f32]| v.iter().map(|&a| f64::from(a)).collect::<Vec<_>>();
            let want = reference(d, &f64s(&x), &f64s(&wt), &f64s(&b));
            for (i, (a, b)) in y.iter().zip(&want).enumerate() {
                assert!((f64::from(*a) - b).abs() < 1e-5, "{d:?}[{i}]: {a} against {b}");
            }
        }
    }

    #[test]
    #[allow(clippy::needless_range_loop)] // the indices pick unit perturbations too
    fn backward_matches_the_adjoint_of_forward() {
        // The conv is linear in x and in (weight, bias): <g, conv(x)> = <conv*(g), x>, so each
        // gradient equals the reference forward's response to unit perturbations.
        for d in cases() {
            let [ho, wo] = d.output().unwrap();
            let x = values(d.n * d.c * d.h * d.w, 4);
            let wt = values(d.c * d.taps(), 5);
            let g = values(d.n * d.c * ho * wo, 6);
            let (dx, dw, db) = backward(d, &x, &wt, &g);
            let f64s = |v: &[f32]| v.iter().map(|&a| f64::from(a)).collect::<Vec<_>>();
            let (xd, wd, gd) = (f64s(&x), f64s(&wt), f64s(&g));
            let loss = |x: &[f64], w: &[f64], b: &[f64]| -> f64 {
                reference(d, x, w, b).iter().zip(&gd).map(|(y, g)| y * g).sum()
            };
            let zero_b = vec![0.0; d.c];
            let unit = |len: usize, i: usize| (0..len).map(|j| f64::from(u8::from(i == j))).collect::<Vec<_>>();
            for i in (0..x.len()).step_by(5) {
                let want = loss(&unit(x.len(), i), &wd, &zero_b);
                assert!((f64::from(dx[i]) - want).abs() < 1e-4, "{d:?} dx[{i}]: {} against {want}", dx[i]);
            }
            for i in 0..wt.len() {
                let want = loss(&xd, &unit(wt.len(), i), &zero_b);
                assert!((f64::from(dw[i]) - want).abs() < 1e-3, "{d:?} dw[{i}]: {} against {want}", dw[i]);
            }
            for ch in 0..d.c {
                let want = loss(&xd, &vec![0.0; wt.len()], &unit(d.c, ch));
                assert!((f64::from(db[ch]) - want).abs() < 1e-3, "{d:?} db[{ch}]: {} against {want}", db[ch]);
            }
        }
    }
}
