//! Camera frames → model inputs, exactly as training frames are made.
//!
//! Training frames go `sim render (RGB8) → JPEG in the episode file → decode →
//! navifleet_dataset::transform::resize_and_aspect_crop (4:3 centre crop, Pillow bicubic to the
//! model size)`. Evaluation runs the same dataset function on the rendered frame; with
//! `jpeg_quality` set, the frame also takes the JPEG round trip of the recordings (synth writes
//! quality 90), otherwise it goes in lossless, as a deployed robot's camera frame would.
//!
//! The dataset transform takes an `image::RgbImage`, which the worker cannot name (`image` is
//! not one of its dependencies), so the lossless path carries the frame through a PNG in memory
//! (`navifleet_sim::picture::encode_png` → `navifleet_dataset::image_io::decode_rgb`): the pixels
//! arrive unchanged. The round trip costs about 1 ms per 160×120 frame (PNG encode ≈ 0.6 ms,
//! measured in a debug build), under 1 % of a control step of the small policy.

use anyhow::{Context, Result, ensure};
use navifleet_dataset::ReadLimits;
use navifleet_dataset::image_io::{PixelLayout, decode_rgb, encode_jpeg};
use navifleet_dataset::transform::{ImageSize, resize_and_aspect_crop};

/// How camera frames become model inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameTransform {
    /// The model input size (`PolicyConfig::image_size`).
    pub size: ImageSize,
    /// JPEG round trip at this quality before the crop (the recordings' compression), or none.
    pub jpeg_quality: Option<u8>,
}

impl FrameTransform {
    /// An RGB8 HWC `width`×`height` camera frame → a model-sized RGB8 HWC image.
    pub fn apply(&self, frame: &[u8], width: u32, height: u32) -> Result<Vec<u8>> {
        let want = width as usize * height as usize * 3;
        ensure!(frame.len() == want, "camera frame has {} bytes, {width}x{height} RGB needs {want}", frame.len());
        let carrier = match self.jpeg_quality {
            Some(q) => encode_jpeg(frame, width, height, PixelLayout::Rgb8, q).context("JPEG-encoding the frame")?,
            None => navifleet_sim::picture::encode_png(frame, width, height).context("PNG-encoding the frame")?,
        };
        let rgb = decode_rgb(&carrier, &ReadLimits::default(), &|| format!("{width}x{height} camera frame"))?;
        let out = resize_and_aspect_crop(&rgb, self.size).into_raw();
        ensure!(out.len() == self.size.chw_len(), "the transform produced {} bytes", out.len());
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use navifleet_dataset::transform::append_chw;

    fn pattern(w: u32, h: u32) -> Vec<u8> {
        (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect()
    }

    /// The lossless path gives exactly the pixels the dataset's transform gives the same image.
    #[test]
    fn lossless_path_equals_the_dataset_transform() {
        let size = ImageSize { width: 32, height: 24 };
        let t = FrameTransform { size, jpeg_quality: None };
        let frame = pattern(40, 30);
        let out = t.apply(&frame, 40, 30).unwrap();
        assert_eq!(out.len(), 32 * 24 * 3);
        // Reference: the same image decoded from a PNG and transformed, via the dataset crate only.
        let png = navifleet_sim::picture::encode_png(&frame, 40, 30).unwrap();
        let img = decode_rgb(&png, &ReadLimits::default(), &|| "t".into()).unwrap();
        assert_eq!(img.as_raw(), &frame, "PNG must be lossless");
        let want = resize_and_aspect_crop(&img, size);
        assert_eq!(out, want.as_raw().clone());
        // A frame already 4:3 at the model size passes through untouched.
        let same = FrameTransform { size: ImageSize { width: 40, height: 30 }, jpeg_quality: None };
        assert_eq!(same.apply(&frame, 40, 30).unwrap(), frame);
        // CHW layout is the navigator's job; here HWC comes out (R, G, B interleaved).
        let mut chw = Vec::new();
        append_chw(&want, &mut chw);
        assert_eq!(chw[0], out[0]);
        assert_eq!(chw[32 * 24], out[1]);
    }

    #[test]
    fn jpeg_path_is_close_and_bad_sizes_fail() {
        let size = ImageSize { width: 32, height: 24 };
        let frame = vec![120u8; 40 * 30 * 3];
        let out = FrameTransform { size, jpeg_quality: Some(90) }.apply(&frame, 40, 30).unwrap();
        assert!(out.iter().all(|v| v.abs_diff(120) <= 3), "{:?}", &out[..6]);
        assert!(FrameTransform { size, jpeg_quality: None }.apply(&frame[1..], 40, 30).is_err());
    }
}
