//! A small RGB raster with anti-aliased drawing primitives and PNG output, enough for legible
//! top views and frame strips without pulling in a graphics stack.

use std::path::Path;

use super::font;
use crate::error::{Result, SimError};

/// An RGB8 image, row-major HWC (the renderer's layout).
#[derive(Clone, Debug, PartialEq)]
pub struct Canvas {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Pixels, `(y * width + x) * 3`.
    pub data: Vec<u8>,
}

impl Canvas {
    /// A canvas filled with `bg`.
    pub fn new(width: usize, height: usize, bg: [u8; 3]) -> Canvas {
        let mut data = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            data.extend_from_slice(&bg);
        }
        Canvas { width, height, data }
    }

    /// Blends `c` over pixel (x, y) with opacity `a` (0..=1); out-of-range pixels are ignored.
    pub fn blend(&mut self, x: i64, y: i64, c: [u8; 3], a: f64) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height || a <= 0.0 {
            return;
        }
        let a = a.min(1.0);
        let i = (y as usize * self.width + x as usize) * 3;
        for (dst, src) in self.data[i..i + 3].iter_mut().zip(c) {
            *dst = (*dst as f64 * (1.0 - a) + src as f64 * a).round() as u8;
        }
    }

    /// Fills the pixel rectangle [x0, x1) × [y0, y1).
    pub fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: [u8; 3], a: f64) {
        for y in y0.max(0)..y1.min(self.height as i64) {
            for x in x0.max(0)..x1.min(self.width as i64) {
                self.blend(x, y, c, a);
            }
        }
    }

    /// Draws pixels whose signed distance `sdf(x, y)` (in pixels, negative inside) is below zero,
    /// with a one-pixel soft edge; `bbox` bounds the work.
    fn fill_sdf(&mut self, bbox: [f64; 4], c: [u8; 3], a: f64, sdf: impl Fn(f64, f64) -> f64) {
        let (x0, y0) = ((bbox[0] - 1.0).floor() as i64, (bbox[1] - 1.0).floor() as i64);
        let (x1, y1) = ((bbox[2] + 1.0).ceil() as i64, (bbox[3] + 1.0).ceil() as i64);
        for y in y0.max(0)..=y1.min(self.height as i64 - 1) {
            for x in x0.max(0)..=x1.min(self.width as i64 - 1) {
                let d = sdf(x as f64 + 0.5, y as f64 + 0.5);
                let cov = (0.5 - d).clamp(0.0, 1.0);
                if cov > 0.0 {
                    self.blend(x, y, c, a * cov);
                }
            }
        }
    }

    /// An anti-aliased line of `width` pixels with round caps (pixel coordinates).
    pub fn line(&mut self, p: [f64; 2], q: [f64; 2], width: f64, c: [u8; 3], a: f64) {
        let r = width / 2.0;
        let bbox = [p[0].min(q[0]) - r, p[1].min(q[1]) - r, p[0].max(q[0]) + r, p[1].max(q[1]) + r];
        self.fill_sdf(bbox, c, a, |x, y| crate::geometry::dist_point_segment([x, y], p, q) - r);
    }

    /// A filled disc.
    pub fn disc(&mut self, p: [f64; 2], r: f64, c: [u8; 3], a: f64) {
        self.fill_sdf([p[0] - r, p[1] - r, p[0] + r, p[1] + r], c, a, |x, y| (x - p[0]).hypot(y - p[1]) - r);
    }

    /// A ring of thickness `w` centred on radius `r`.
    pub fn ring(&mut self, p: [f64; 2], r: f64, w: f64, c: [u8; 3], a: f64) {
        let o = r + w / 2.0;
        self.fill_sdf([p[0] - o, p[1] - o, p[0] + o, p[1] + o], c, a, |x, y| {
            ((x - p[0]).hypot(y - p[1]) - r).abs() - w / 2.0
        });
    }

    /// A filled convex polygon (vertices in either winding).
    pub fn convex(&mut self, pts: &[[f64; 2]], c: [u8; 3], a: f64) {
        if pts.len() < 3 {
            return;
        }
        let mut bbox = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
        for p in pts {
            bbox = [bbox[0].min(p[0]), bbox[1].min(p[1]), bbox[2].max(p[0]), bbox[3].max(p[1])];
        }
        let area: f64 = (0..pts.len())
            .map(|i| {
                let (p, q) = (pts[i], pts[(i + 1) % pts.len()]);
                p[0] * q[1] - q[0] * p[1]
            })
            .sum();
        let sign = if area >= 0.0 { 1.0 } else { -1.0 };
        self.fill_sdf(bbox, c, a, |x, y| {
            let mut d = f64::MIN;
            for i in 0..pts.len() {
                let (p, q) = (pts[i], pts[(i + 1) % pts.len()]);
                let (ex, ey) = (q[0] - p[0], q[1] - p[1]);
                let len = ex.hypot(ey).max(1e-9);
                // Outward distance from the edge (positive outside for the polygon's winding).
                let s = -sign * (ex * (y - p[1]) - ey * (x - p[0])) / len;
                d = d.max(s);
            }
            d
        });
    }

    /// Copies an RGB8 image scaled by an integer factor (nearest neighbour) with its top-left at (x, y).
    pub fn blit(&mut self, img: &[u8], w: usize, h: usize, x: i64, y: i64, zoom: usize) {
        let zoom = zoom.max(1);
        for sy in 0..h * zoom {
            for sx in 0..w * zoom {
                let (px, py) = (x + sx as i64, y + sy as i64);
                if px < 0 || py < 0 || px as usize >= self.width || py as usize >= self.height {
                    continue;
                }
                let s = ((sy / zoom) * w + sx / zoom) * 3;
                let d = (py as usize * self.width + px as usize) * 3;
                if s + 3 <= img.len() {
                    self.data[d..d + 3].copy_from_slice(&img[s..s + 3]);
                }
            }
        }
    }

    /// Draws `text` with the built-in 5×7 font, `scale` pixels per font pixel; returns its width.
    pub fn text(&mut self, x: i64, y: i64, text: &str, scale: i64, c: [u8; 3]) -> i64 {
        let mut at = x;
        for ch in text.chars() {
            let glyph = font::glyph(ch);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        let (px, py) = (at + col * scale, y + row as i64 * scale);
                        self.fill_rect(px, py, px + scale, py + scale, c, 1.0);
                    }
                }
            }
            at += 6 * scale;
        }
        at - x
    }

    /// Width in pixels that [`Canvas::text`] would use.
    pub fn text_width(text: &str, scale: i64) -> i64 {
        text.chars().count() as i64 * 6 * scale
    }

    /// Encodes the canvas as PNG bytes.
    pub fn to_png(&self) -> Result<Vec<u8>> {
        encode_png(&self.data, self.width as u32, self.height as u32)
    }

    /// Writes the canvas as a PNG file (atomically).
    pub fn save_png(&self, path: &Path) -> Result<()> {
        let bytes = self.to_png().map_err(|e| match e {
            SimError::Png { message, .. } => SimError::Png { path: path.to_path_buf(), message },
            other => other,
        })?;
        crate::files::write_atomic(path, &bytes)
    }
}

/// Encodes an RGB8 buffer as PNG (also used to write topological-map node images).
pub fn encode_png(rgb: &[u8], width: u32, height: u32) -> Result<Vec<u8>> {
    let err = |e: png::EncodingError| SimError::Png { path: "<memory>".into(), message: e.to_string() };
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(err)?;
        writer.write_image_data(rgb).map_err(err)?;
        writer.finish().map_err(err)?;
    }
    Ok(out)
}
