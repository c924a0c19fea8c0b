//! Pillow's bicubic resampling for 8-bit RGB, reproduced operation for operation.
//!
//! The reference resizes with PIL (`img.resize((96, 96))`, BICUBIC). Pillow's
//! `ImagingResample` does a horizontal pass then a vertical pass, each with a kernel widened
//! by the scale factor when shrinking, coefficients rounded to 22-bit fixed point and the
//! intermediate image rounded and clamped to uint8. Doing the same here gives the same pixels
//! for the same input, and is several times faster than `image`'s generic float resize.

use image::RgbImage;

const PRECISION_BITS: u32 = 32 - 8 - 2;
const SUPPORT: f64 = 2.0;

/// Pillow's bicubic kernel (a = −0.5).
fn bicubic(x: f64) -> f64 {
    let a = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * a
    } else {
        0.0
    }
}

/// Per output pixel: first input index and fixed-point weights (`precompute_coeffs` +
/// `normalize_coeffs_8bpc`).
fn coefficients(in_size: u32, out_size: u32) -> Vec<(usize, Vec<i32>)> {
    let scale = f64::from(in_size) / f64::from(out_size);
    let filterscale = scale.max(1.0);
    let support = SUPPORT * filterscale;
    let ss = 1.0 / filterscale;
    let one = f64::from(1u32 << PRECISION_BITS);
    (0..out_size)
        .map(|xx| {
            let center = (f64::from(xx) + 0.5) * scale;
            // Pillow truncates with a C cast after adding 0.5.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(i64::from(in_size)) as usize;
            let w: Vec<f64> = (xmin..xmax).map(|x| bicubic((x as f64 - center + 0.5) * ss)).collect();
            let total: f64 = w.iter().sum();
            let k = w
                .iter()
                .map(|&v| {
                    let v = if total != 0.0 { v / total } else { v };
                    if v < 0.0 { (-0.5 + v * one) as i32 } else { (0.5 + v * one) as i32 }
                })
                .collect();
            (xmin, k)
        })
        .collect()
}

/// Pillow accumulates in a C `int`: 22-bit weights times 255 stay below 2^31.
fn clip8(v: i32) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resizes `img` to `width`×`height` like Pillow's `Image.resize(..., BICUBIC)`.
pub fn resize_bicubic(img: &RgbImage, width: u32, height: u32) -> RgbImage {
    let (w0, h0) = img.dimensions();
    if w0 == 0 || h0 == 0 || width == 0 || height == 0 {
        return RgbImage::new(width, height);
    }
    let src = img.as_raw();
    let half = 1i32 << (PRECISION_BITS - 1);
    // Horizontal pass: h0 rows of `width` pixels (skipped when the width is unchanged).
    let (tmp, tw) = if width == w0 {
        (src.clone(), w0)
    } else {
        let cx = coefficients(w0, width);
        let mut tmp = vec![0u8; (width * h0 * 3) as usize];
        for (row, out_row) in src.chunks_exact(w0 as usize * 3).zip(tmp.chunks_exact_mut(width as usize * 3)) {
            for ((xmin, k), out) in cx.iter().zip(out_row.chunks_exact_mut(3)) {
                let mut acc = [half; 3];
                for (px, &kv) in row[xmin * 3..].chunks_exact(3).zip(k) {
                    acc[0] += i32::from(px[0]) * kv;
                    acc[1] += i32::from(px[1]) * kv;
                    acc[2] += i32::from(px[2]) * kv;
                }
                out.copy_from_slice(&acc.map(clip8));
            }
        }
        (tmp, width)
    };
    if height == h0 {
        return RgbImage::from_raw(tw, h0, tmp).unwrap_or_else(|| RgbImage::new(tw, h0));
    }
    // Vertical pass over the intermediate image.
    let cy = coefficients(h0, height);
    let stride = tw as usize * 3;
    let mut out = vec![0u8; stride * height as usize];
    let mut acc = vec![0i32; stride];
    for ((ymin, k), out_row) in cy.iter().zip(out.chunks_exact_mut(stride)) {
        acc.fill(half);
        for (i, &kv) in k.iter().enumerate() {
            let row = &tmp[(ymin + i) * stride..(ymin + i + 1) * stride];
            for (a, &p) in acc.iter_mut().zip(row) {
                *a += i32::from(p) * kv;
            }
        }
        for (o, &a) in out_row.iter_mut().zip(&acc) {
            *o = clip8(a);
        }
    }
    RgbImage::from_raw(tw, height, out).unwrap_or_else(|| RgbImage::new(tw, height))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_and_flat_images_stay_flat() {
        for (i, o) in [(160, 96), (120, 96), (96, 160), (7, 3)] {
            for (_, k) in coefficients(i, o) {
                let s: i64 = k.iter().map(|&v| i64::from(v)).sum();
                assert!((s - (1 << PRECISION_BITS)).abs() <= k.len() as i64, "{i}->{o}: {s}");
            }
        }
        let img = RgbImage::from_pixel(160, 120, image::Rgb([12, 200, 99]));
        let r = resize_bicubic(&img, 96, 96);
        assert!(r.pixels().all(|p| p.0 == [12, 200, 99]));
    }

    fn pattern(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([0u32, 1, 2].map(|c| ((x * 37 + y * 101 + c * 53 + x * y * 7) % 256) as u8))
        })
    }

    /// Golden values from Pillow 13.0.0: `Image.fromarray(pattern).resize(size)` (BICUBIC),
    /// pattern[y][x][c] = (37x + 101y + 53c + 7xy) mod 256.
    #[test]
    fn matches_pillow_exactly() {
        let mut ramp = RgbImage::new(8, 1);
        for x in 0..8 {
            ramp.put_pixel(x, 0, image::Rgb([(x * 32) as u8; 3]));
        }
        let got: Vec<u8> = resize_bicubic(&ramp, 4, 1).pixels().map(|p| p.0[0]).collect();
        assert_eq!(got, vec![17, 79, 145, 207]);
        let down: [u8; 90] = [
            114, 141, 150, 131, 144, 139, 132, 135, 107, 123, 137, 136, 135, 152, 119, 149, 101, 105, 141, 126, 137,
            120, 116, 100, 141, 143, 130, 146, 138, 133, 140, 125, 110, 120, 140, 167, 146, 129, 134, 130, 116, 113,
            135, 125, 123, 128, 132, 139, 104, 147, 121, 153, 110, 106, 134, 132, 149, 133, 143, 110, 137, 138, 126,
            104, 161, 129, 127, 115, 142, 124, 115, 114, 156, 150, 133, 101, 160, 105, 115, 106, 154, 130, 119, 120,
            138, 121, 131, 99, 107, 139,
        ];
        assert_eq!(resize_bicubic(&pattern(16, 12), 6, 5).as_raw().as_slice(), &down[..]);
        let up: [u8; 189] = [
            0, 42, 95, 1, 54, 106, 25, 78, 130, 44, 96, 159, 65, 118, 191, 84, 150, 213, 107, 179, 232, 144, 203, 255,
            163, 214, 255, 25, 76, 139, 36, 92, 155, 61, 123, 180, 87, 151, 161, 114, 167, 133, 143, 140, 149, 150,
            119, 177, 119, 145, 208, 101, 161, 223, 90, 142, 203, 104, 159, 226, 132, 192, 255, 160, 232, 161, 188,
            241, 42, 230, 122, 51, 217, 26, 91, 82, 57, 124, 6, 80, 141, 163, 219, 126, 184, 193, 145, 214, 130, 176,
            174, 142, 143, 119, 172, 97, 146, 125, 126, 162, 91, 138, 110, 123, 75, 79, 143, 49, 194, 251, 48, 219,
            194, 64, 251, 64, 97, 163, 56, 125, 49, 102, 151, 64, 128, 197, 106, 156, 189, 137, 189, 59, 152, 205, 2,
            93, 147, 112, 114, 140, 136, 150, 120, 173, 141, 148, 125, 123, 176, 60, 161, 110, 88, 173, 63, 116, 100,
            100, 96, 57, 124, 89, 30, 82, 156, 48, 107, 185, 86, 158, 224, 128, 209, 127, 172, 225, 2, 225, 100, 18,
            216, 3, 69, 75, 42, 120, 0, 71, 145,
        ];
        assert_eq!(resize_bicubic(&pattern(5, 4), 9, 7).as_raw().as_slice(), &up[..]);
    }
}
