//! Colour helpers for the generators: distinct hues per place so that images of different rooms
//! or facades differ, while staying within plausible office / city colour ranges.

use rand_chacha::ChaCha8Rng;

use crate::rng::uniform;

/// HSV (h in turns, s and v in 0..=1) to sRGB bytes.
pub(crate) fn hsv(h: f64, s: f64, v: f64) -> [u8; 3] {
    let h = h.rem_euclid(1.0) * 6.0;
    let i = h.floor() as i32;
    let f = h - i as f64;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    let (r, g, b) = match i {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    };
    [(r * 255.0).round() as u8, (g * 255.0).round() as u8, (b * 255.0).round() as u8]
}

/// Scales a colour's brightness (clamped).
pub(crate) fn scale(c: [u8; 3], k: f64) -> [u8; 3] {
    c.map(|x| (x as f64 * k).round().clamp(0.0, 255.0) as u8)
}

/// A sequence of well-separated hues (golden-ratio stepping from a random start), so
/// neighbouring places drawn in order get clearly different colours.
pub(crate) struct HueWheel {
    next: f64,
}

impl HueWheel {
    pub(crate) fn new(rng: &mut ChaCha8Rng) -> Self {
        HueWheel { next: uniform(rng, 0.0, 1.0) }
    }

    pub(crate) fn next(&mut self) -> f64 {
        let h = self.next;
        self.next = (self.next + 0.618_033_988_75).rem_euclid(1.0);
        h
    }
}

/// Picks one entry.
pub(crate) fn pick<T: Copy>(rng: &mut ChaCha8Rng, items: &[T]) -> T {
    items[crate::rng::index(rng, items.len())]
}
