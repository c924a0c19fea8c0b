//! Procedural surface patterns and colour mixing used by the renderer's inner loops. Kept
//! branch-light and allocation-free; every function here runs per pixel.

use crate::world::Pattern;

/// `floor` without a libm call or an int conversion (x86-64's baseline SSE2 has no rounding
/// instruction, and saturating float-to-int casts cost several instructions): adding and
/// subtracting 1.5 * 2^23 rounds to the nearest integer for |x| < 2^22, which covers every
/// pattern coordinate (world size <= 2 km, pattern scale >= 5 cm). Beyond that it degrades to a
/// wrong but harmless pattern, never a panic.
#[inline(always)]
pub(crate) fn ffloor(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    let r = (x + MAGIC) - MAGIC;
    if r > x { r - 1.0 } else { r }
}

/// Whether integer-valued `n` is odd, without converting to an integer.
#[inline(always)]
fn odd(n: f32) -> bool {
    fract(n * 0.5) >= 0.25
}

/// Fractional part in `[0, 1)`.
#[inline(always)]
pub(crate) fn fract(x: f32) -> f32 {
    x - ffloor(x)
}

/// Which of a material's three colours (0 base, 1 accent, 2 dark base) covers the point.
/// `u`, `v` are surface coordinates already divided by the pattern scale; `v_m` is the height
/// above the floor in metres (wall features like skirting are sized in metres, not in periods).
#[inline(always)]
pub(crate) fn pattern_index(p: Pattern, u: f32, v: f32, v_m: f32) -> usize {
    match p {
        Pattern::Plain => 0,
        Pattern::Stripes => (fract(u) >= 0.5) as usize,
        Pattern::Bands => (fract(v) >= 0.5) as usize,
        Pattern::Checker => odd(ffloor(u) + ffloor(v)) as usize,
        Pattern::Bricks => {
            let course = v * 4.0;
            let shift = if odd(ffloor(course)) { 0.5 } else { 0.0 };
            let mortar = fract(course) < 0.12 || fract(u * 2.0 + shift) < 0.06;
            mortar as usize
        }
        Pattern::Windows => {
            if v_m < 0.45 {
                2
            } else {
                let (fu, fv) = (fract(u), fract(v));
                (fu > 0.22 && fu < 0.78 && fv > 0.3 && fv < 0.85) as usize
            }
        }
        Pattern::Tiles => (fract(u) < 0.05 || fract(v) < 0.05) as usize,
        Pattern::Panels => {
            if v_m < 0.12 {
                2
            } else if v_m < 1.0 {
                1
            } else if fract(u) < 0.02 {
                2
            } else {
                0
            }
        }
    }
}

/// Level of detail of a pattern: (share of the surface in the accent colour, pixel footprint in
/// pattern periods above which its features turn into speckle). Beyond that footprint the
/// renderer draws the mean colour instead, like a coarse mipmap.
pub(crate) fn pattern_lod(p: Pattern) -> (f32, f32) {
    match p {
        Pattern::Plain => (0.0, f32::INFINITY),
        Pattern::Stripes | Pattern::Bands => (0.5, 0.25),
        Pattern::Checker => (0.5, 0.5),
        Pattern::Bricks => (0.3, 0.05),
        Pattern::Windows => (0.31, 0.45),
        Pattern::Tiles => (0.1, 0.3),
        // Panel features are sized in metres (wainscot, skirting); only the seams are fine.
        Pattern::Panels => (0.0, f32::INFINITY),
    }
}

/// `c * light * vis + fog * (1 - vis)`, rounded to sRGB bytes.
#[inline(always)]
pub(crate) fn shade(c: [f32; 3], light: f32, vis: f32, fog: [f32; 3]) -> [u8; 3] {
    let k = light * vis;
    let f = 1.0 - vis;
    [
        (c[0] * k + fog[0] * f + 0.5).min(255.0) as u8,
        (c[1] * k + fog[1] * f + 0.5).min(255.0) as u8,
        (c[2] * k + fog[2] * f + 0.5).min(255.0) as u8,
    ]
}

/// The three palette entries of a material (base, accent, darkened base).
#[inline(always)]
pub(crate) fn palette(base: [f32; 3], accent: [f32; 3], light: f32, vis: f32, fog: [f32; 3]) -> [[u8; 3]; 3] {
    [shade(base, light, vis, fog), shade(accent, light, vis, fog), shade(base, light * 0.55, vis, fog)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_matches_std() {
        for x in [-2.5f32, -1.0, -0.2, 0.0, 0.3, 0.5, 1.0, 1.5, 2.5, 7.9, 40_000.3, -40_000.7] {
            assert_eq!(ffloor(x), x.floor(), "{x}");
        }
        for k in -2000..2000 {
            let x = k as f32 * 0.37;
            assert_eq!(ffloor(x), x.floor(), "{x}");
        }
        assert!(odd(3.0) && !odd(4.0) && odd(-3.0) && !odd(-2.0) && !odd(0.0));
    }

    #[test]
    fn patterns_alternate() {
        assert_ne!(pattern_index(Pattern::Checker, 0.5, 0.5, 1.5), pattern_index(Pattern::Checker, 1.5, 0.5, 1.5));
        assert_eq!(pattern_index(Pattern::Panels, 0.5, 0.5, 0.5), 1);
        assert_eq!(pattern_index(Pattern::Plain, 0.5, 0.5, 0.5), 0);
    }
}
