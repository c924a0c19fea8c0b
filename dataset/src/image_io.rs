//! JPEG/PNG decoding with size limits, and JPEG encoding.
//!
//! Decoding goes through `image` (zune-jpeg inside) with its dimension and allocation limits
//! set, so a JPEG header claiming 60000×60000 pixels is an error, not a 10 GiB buffer.
//! Encoding uses `jpeg-encoder`, about 3× faster than `image`'s encoder (stack notes §5).

use std::io::Cursor;

use image::{ImageFormat, ImageReader, RgbImage};

use crate::error::{Error, Result};
use crate::limits::ReadLimits;

/// JPEG quality used when navifleet has to encode (raw bag images, non-JPEG GNM frames).
pub const DEFAULT_JPEG_QUALITY: u8 = 90;

fn limits_for(limits: &ReadLimits) -> image::Limits {
    let mut l = image::Limits::default();
    l.max_image_width = Some(limits.max_image_side);
    l.max_image_height = Some(limits.max_image_side);
    l.max_alloc = Some(limits.max_image_alloc());
    l
}

/// True when `bytes` starts with the JPEG start-of-image marker.
pub fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.len() >= 3 && bytes[..3] == [0xFF, 0xD8, 0xFF]
}

/// Decodes a JPEG (or, for imported folders, a PNG) to RGB8.
///
/// `context` names the file and frame for the error message.
pub fn decode_rgb(bytes: &[u8], limits: &ReadLimits, context: &dyn Fn() -> String) -> Result<RgbImage> {
    let err = |reason: String| Error::Image { context: context(), reason };
    let format = if is_jpeg(bytes) {
        ImageFormat::Jpeg
    } else if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        ImageFormat::Png
    } else {
        return Err(err("neither JPEG nor PNG".into()));
    };
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    reader.limits(limits_for(limits));
    let img = reader.decode().map_err(|e| err(e.to_string()))?;
    Ok(img.into_rgb8())
}

/// Width and height from the image header, without decoding pixels.
pub fn dimensions(bytes: &[u8], limits: &ReadLimits, context: &dyn Fn() -> String) -> Result<(u32, u32)> {
    let err = |reason: String| Error::Image { context: context(), reason };
    let format = if is_jpeg(bytes) { ImageFormat::Jpeg } else { ImageFormat::Png };
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    reader.limits(limits_for(limits));
    let (w, h) = reader.into_dimensions().map_err(|e| err(e.to_string()))?;
    if w == 0 || h == 0 || w > limits.max_image_side || h > limits.max_image_side {
        return Err(err(format!("{w}x{h} outside 1..={} pixels per side", limits.max_image_side)));
    }
    Ok((w, h))
}

/// Pixel layouts accepted by [`encode_jpeg`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelLayout {
    /// 3 bytes per pixel, R G B.
    Rgb8,
    /// 3 bytes per pixel, B G R (OpenCV's and many ROS drivers' default).
    Bgr8,
    /// 1 byte per pixel.
    Mono8,
}

impl PixelLayout {
    /// Bytes per pixel.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelLayout::Rgb8 | PixelLayout::Bgr8 => 3,
            PixelLayout::Mono8 => 1,
        }
    }
}

/// Encodes tightly packed pixels as a baseline JPEG.
pub fn encode_jpeg(pixels: &[u8], width: u32, height: u32, layout: PixelLayout, quality: u8) -> Result<Vec<u8>> {
    let err = |reason: String| Error::Image { context: format!("encode {width}x{height} {layout:?}"), reason };
    let (w, h) = match (u16::try_from(width), u16::try_from(height)) {
        (Ok(w), Ok(h)) if w > 0 && h > 0 => (w, h),
        _ => return Err(err("size must be 1..=65535 per side".into())),
    };
    let need = width as usize * height as usize * layout.bytes_per_pixel();
    if pixels.len() != need {
        return Err(err(format!("{} bytes given, {need} needed", pixels.len())));
    }
    let color = match layout {
        PixelLayout::Rgb8 => jpeg_encoder::ColorType::Rgb,
        PixelLayout::Bgr8 => jpeg_encoder::ColorType::Bgr,
        PixelLayout::Mono8 => jpeg_encoder::ColorType::Luma,
    };
    let mut out = Vec::with_capacity(need / 8 + 1024);
    let encoder = jpeg_encoder::Encoder::new(&mut out, quality.clamp(1, 100));
    encoder.encode(pixels, w, h, color).map_err(|e| err(e.to_string()))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encode_then_decode_keeps_size_and_colour() {
        let (w, h) = (40u32, 30u32);
        let rgb: Vec<u8> = (0..w * h).flat_map(|_| [200u8, 30, 60]).collect();
        let jpeg = encode_jpeg(&rgb, w, h, PixelLayout::Rgb8, 95).unwrap();
        assert!(is_jpeg(&jpeg));
        let img = decode_rgb(&jpeg, &ReadLimits::default(), &|| "t".into()).unwrap();
        assert_eq!(img.dimensions(), (w, h));
        let p = img.get_pixel(20, 15).0;
        assert!((p[0] as i32 - 200).abs() < 8 && (p[1] as i32 - 30).abs() < 8, "{p:?}");
        let bgr: Vec<u8> = (0..w * h).flat_map(|_| [60u8, 30, 200]).collect();
        let jpeg = encode_jpeg(&bgr, w, h, PixelLayout::Bgr8, 95).unwrap();
        let p = decode_rgb(&jpeg, &ReadLimits::default(), &|| "t".into()).unwrap().get_pixel(5, 5).0;
        assert!((p[0] as i32 - 200).abs() < 8, "{p:?}");
    }

    #[test]
    fn oversized_header_is_rejected() {
        let rgb = vec![0u8; 64 * 64 * 3];
        let jpeg = encode_jpeg(&rgb, 64, 64, PixelLayout::Rgb8, 80).unwrap();
        let small = ReadLimits { max_image_side: 32, ..ReadLimits::default() };
        assert!(decode_rgb(&jpeg, &small, &|| "t".into()).is_err());
        assert!(dimensions(&jpeg, &small, &|| "t".into()).is_err());
        assert!(decode_rgb(b"GIF89a", &ReadLimits::default(), &|| "t".into()).is_err());
    }
}
