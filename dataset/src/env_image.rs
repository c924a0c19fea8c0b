//! Environment-protocol images (feature `wire`): an [`EnvImage`] from an outside simulator →
//! RGB8 HWC pixels, the one decoder both its users share (the agent's `kind = "zenoh"`
//! environment and the worker's remote evaluation episodes).
//!
//! The image is untrusted: its declared size is checked against the protocol's bounds, a JPEG
//! is decoded with the declared size as the decoder's dimension limit (so a header claiming
//! more cannot allocate more), and the decoded size must equal the declared one.

use navifleet_protocol::{EnvImage, ImageEncoding, Kind};

use crate::error::{Error, Result};
use crate::image_io::{decode_rgb, is_jpeg};
use crate::limits::ReadLimits;

/// The pixels of `image`, RGB8 row-major HWC, `width × height × 3` bytes. `context` names the
/// image in errors (`map node 3`, `step 12 camera frame`).
pub fn decode_env_image(image: &EnvImage, context: &dyn Fn() -> String) -> Result<Vec<u8>> {
    let bad = |reason: String| Error::Image { context: context(), reason };
    image.check(Kind::EnvStep, "image").map_err(|e| bad(e.to_string()))?;
    match image.encoding {
        ImageEncoding::Rgb8 => Ok(image.data.clone()),
        ImageEncoding::Jpeg => {
            if !is_jpeg(&image.data) {
                return Err(bad("not a JPEG".into()));
            }
            let limits = ReadLimits { max_image_side: image.width.max(image.height), ..ReadLimits::default() };
            let rgb = decode_rgb(&image.data, &limits, context)?;
            if (rgb.width(), rgb.height()) != (image.width, image.height) {
                return Err(bad(format!(
                    "the JPEG is {}x{}, the message says {}x{}",
                    rgb.width(),
                    rgb.height(),
                    image.width,
                    image.height
                )));
            }
            Ok(rgb.into_raw())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image_io::{PixelLayout, encode_jpeg};

    fn ctx() -> String {
        "test image".into()
    }

    #[test]
    fn raw_and_jpeg_images_decode_and_lies_are_refused() {
        let pixels: Vec<u8> = (0..8 * 6 * 3).map(|i| (i * 5 % 256) as u8).collect();
        let raw = EnvImage { encoding: ImageEncoding::Rgb8, width: 8, height: 6, data: pixels.clone() };
        assert_eq!(decode_env_image(&raw, &ctx).unwrap(), pixels);
        let flat = vec![100u8; 8 * 6 * 3];
        let jpeg = encode_jpeg(&flat, 8, 6, PixelLayout::Rgb8, 95).unwrap();
        let img = EnvImage { encoding: ImageEncoding::Jpeg, width: 8, height: 6, data: jpeg.clone() };
        let out = decode_env_image(&img, &ctx).unwrap();
        assert_eq!(out.len(), flat.len());
        assert!(out.iter().all(|v| v.abs_diff(100) <= 2));
        // A JPEG larger than declared is refused before its pixels are allocated.
        let small = EnvImage { width: 4, height: 3, ..img.clone() };
        assert!(decode_env_image(&small, &ctx).unwrap_err().to_string().contains("test image"));
        let larger = EnvImage { width: 16, height: 12, ..img };
        assert!(decode_env_image(&larger, &ctx).unwrap_err().to_string().contains("16x12"));
        let short = EnvImage { data: pixels[1..].to_vec(), ..raw };
        assert!(decode_env_image(&short, &ctx).is_err());
        let garbage = EnvImage { encoding: ImageEncoding::Jpeg, width: 8, height: 6, data: vec![0xFF, 0xD8, 0xFF, 1] };
        assert!(decode_env_image(&garbage, &ctx).is_err());
    }
}
