//! The reference image transform (`data_utils.resize_and_aspect_crop`): centre-crop to 4:3
//! the way torchvision's `center_crop` does (zero padding when the crop is larger than the
//! image, Python's round-half-even for the offset), then squash to the model size with
//! Pillow's bicubic resampling ([`crate::resize`]), and lay out as CHW uint8.

use crate::resize::resize_bicubic;
use image::RgbImage;

use crate::error::{Error, Result};

/// Model input size in pixels. Default 96×96 (the reference `image_size: [96, 96]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageSize {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

impl Default for ImageSize {
    fn default() -> Self {
        ImageSize { width: 96, height: 96 }
    }
}

impl ImageSize {
    /// Bytes of one CHW uint8 image of this size.
    pub fn chw_len(&self) -> usize {
        3 * self.width as usize * self.height as usize
    }

    /// Rejects empty or absurd sizes.
    pub fn validate(&self) -> Result<()> {
        if self.width == 0 || self.height == 0 || self.width > 4096 || self.height > 4096 {
            return Err(Error::config("ImageSize", "width/height", "must be 1..=4096"));
        }
        Ok(())
    }
}

/// A crop rectangle in source pixel coordinates; it may stick out of the image (padding).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CropBox {
    /// Left edge (negative when padded on the left).
    pub left: i64,
    /// Top edge (negative when padded on top).
    pub top: i64,
    /// Crop width.
    pub width: u32,
    /// Crop height.
    pub height: u32,
}

/// `int(round(diff / 2.0))` with Python's ties-to-even.
fn half_round_even(diff: u32) -> i64 {
    let k = i64::from(diff / 2);
    if diff.is_multiple_of(2) || k % 2 == 0 { k } else { k + 1 }
}

/// Offset of a centred crop of `crop` pixels in a side of `side` pixels (torchvision).
fn centre(side: u32, crop: u32) -> i64 {
    if crop > side { -i64::from((crop - side) / 2) } else { half_round_even(side - crop) }
}

/// The 4:3 centre crop of a `w`×`h` image: `(h, int(4h/3))` when w > h, else
/// `(int(3w/4), w)` as (height, width), computed in f64 exactly as the reference does.
pub fn aspect_crop_box(w: u32, h: u32) -> CropBox {
    let aspect = 4.0f64 / 3.0;
    let (ch, cw) = if w > h { (h, (f64::from(h) * aspect) as u32) } else { ((f64::from(w) / aspect) as u32, w) };
    CropBox { left: centre(w, cw), top: centre(h, ch), width: cw, height: ch }
}

/// Cuts `b` out of `img`, filling pixels outside the image with black.
pub fn crop(img: &RgbImage, b: CropBox) -> RgbImage {
    if b.left == 0 && b.top == 0 && b.width == img.width() && b.height == img.height() {
        return img.clone();
    }
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    let mut out = RgbImage::new(b.width, b.height);
    for y in 0..b.height {
        let sy = b.top + i64::from(y);
        if !(0..h).contains(&sy) {
            continue;
        }
        for x in 0..b.width {
            let sx = b.left + i64::from(x);
            if (0..w).contains(&sx) {
                out.put_pixel(x, y, *img.get_pixel(sx as u32, sy as u32));
            }
        }
    }
    out
}

/// Centre-crop to 4:3, then resize to `size` with Pillow's bicubic resampling.
pub fn resize_and_aspect_crop(img: &RgbImage, size: ImageSize) -> RgbImage {
    let b = aspect_crop_box(img.width(), img.height());
    let whole = b.left == 0 && b.top == 0 && b.width == img.width() && b.height == img.height();
    if whole {
        if img.dimensions() == (size.width, size.height) {
            return img.clone();
        }
        return resize_bicubic(img, size.width, size.height);
    }
    resize_bicubic(&crop(img, b), size.width, size.height)
}

/// Appends `img` to `out` as CHW (all R, then all G, then all B).
pub fn append_chw(img: &RgbImage, out: &mut Vec<u8>) {
    let n = img.width() as usize * img.height() as usize;
    let raw = img.as_raw();
    out.reserve(3 * n);
    for c in 0..3 {
        out.extend(raw.iter().skip(c).step_by(3));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crop_boxes_match_the_reference() {
        // 160x120 is already 4:3.
        assert_eq!(aspect_crop_box(160, 120), CropBox { left: 0, top: 0, width: 160, height: 120 });
        // 640x360 (16:9): crop to 480x360 centred.
        assert_eq!(aspect_crop_box(640, 360), CropBox { left: 80, top: 0, width: 480, height: 360 });
        // Portrait 90x200: (int(67.5), 90) = 67 high, offset round(66.5) = 66 (ties to even).
        assert_eq!(aspect_crop_box(90, 200), CropBox { left: 0, top: 66, width: 90, height: 67 });
        // 101x100: 4:3 of 100 is 133 wide > 101, torchvision pads 16 left and 16 right.
        assert_eq!(aspect_crop_box(101, 100), CropBox { left: -16, top: 0, width: 133, height: 100 });
        // Square: w <= h branch, (75, 100) from 100x100, top = round(12.5) = 12.
        assert_eq!(aspect_crop_box(100, 100), CropBox { left: 0, top: 12, width: 100, height: 75 });
    }

    #[test]
    fn padded_crop_is_black_outside_and_resize_hits_the_model_size() {
        let img = RgbImage::from_pixel(101, 100, image::Rgb([255, 255, 255]));
        let c = crop(&img, aspect_crop_box(101, 100));
        assert_eq!(c.dimensions(), (133, 100));
        assert_eq!(c.get_pixel(0, 50).0, [0, 0, 0]);
        assert_eq!(c.get_pixel(16, 50).0, [255, 255, 255]);
        assert_eq!(c.get_pixel(117, 50).0, [0, 0, 0]);
        let r = resize_and_aspect_crop(&RgbImage::new(160, 120), ImageSize::default());
        assert_eq!(r.dimensions(), (96, 96));
        let r = resize_and_aspect_crop(&RgbImage::new(640, 360), ImageSize { width: 64, height: 48 });
        assert_eq!(r.dimensions(), (64, 48));
    }

    #[test]
    fn chw_puts_channels_in_planes() {
        let mut img = RgbImage::new(2, 1);
        img.put_pixel(0, 0, image::Rgb([1, 2, 3]));
        img.put_pixel(1, 0, image::Rgb([4, 5, 6]));
        let mut out = Vec::new();
        append_chw(&img, &mut out);
        assert_eq!(out, vec![1, 4, 2, 5, 3, 6]);
    }
}
