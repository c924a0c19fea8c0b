//! The geometry of a 2-D convolution, shared by the depthwise and the dense conv kernels: which
//! input pixel each (output pixel, tap) reads, computed once per row or column so that the
//! kernels' inner loops run over plain ranges without bounds tests.

/// A 2-D conv on an NCHW input `[n, c, h, w]`: kernel `kh × kw`, stride, dilation, padding
/// `[top, left, bottom, right]` (TF "same" padding is asymmetric). `c` is the input channel
/// count (a depthwise conv's output has as many; a dense conv's output channels come with its
/// weights).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct ConvGeometry {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub dilation: [usize; 2],
    pub padding: [usize; 4],
}

impl ConvGeometry {
    /// The output map's `[h, w]`; `None` if the kernel does not fit the padded input (or a
    /// stride is zero).
    pub(crate) fn output(&self) -> Option<[usize; 2]> {
        let [kh, kw] = self.kernel;
        let [sh, sw] = self.stride;
        let [dh, dw] = self.dilation;
        let [top, left, bottom, right] = self.padding;
        let span_h = dh * kh.checked_sub(1)? + 1;
        let span_w = dw * kw.checked_sub(1)? + 1;
        let (ph, pw) = (self.h + top + bottom, self.w + left + right);
        if sh == 0 || sw == 0 || ph < span_h || pw < span_w {
            return None;
        }
        Some([(ph - span_h) / sh + 1, (pw - span_w) / sw + 1])
    }

    /// Taps per channel, `kh · kw`.
    pub(crate) fn taps(&self) -> usize {
        self.kernel[0] * self.kernel[1]
    }

    /// For tap column `kx`: the output columns `lo..hi` whose input column is inside the map, and
    /// the input column of output column `lo` (`ix = ox·sw + kx·dw − left`).
    #[inline(always)]
    pub(crate) fn columns(&self, kx: usize, wo: usize) -> (usize, usize, usize) {
        let (sw, offset) = (self.stride[1], kx * self.dilation[1]);
        let left = self.padding[1];
        // Smallest ox with ox·sw + offset ≥ left; one past the largest with ix ≤ w − 1.
        let lo = left.saturating_sub(offset).div_ceil(sw);
        let hi = if self.w + left > offset { ((self.w + left - offset - 1) / sw + 1).min(wo) } else { 0 };
        if lo >= hi {
            return (0, 0, 0);
        }
        (lo, hi, lo * sw + offset - left)
    }

    /// The input row of output row `oy` and tap row `ky`, if inside the map.
    #[inline(always)]
    pub(crate) fn row(&self, oy: usize, ky: usize) -> Option<usize> {
        (oy * self.stride[0] + ky * self.dilation[0]).checked_sub(self.padding[0]).filter(|&iy| iy < self.h)
    }
}
