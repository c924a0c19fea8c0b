//! Camera frames → model inputs, exactly as training frames are made, plus the JPEG an episode
//! file records: the one transform that keeps evaluation (`navifleet-worker`'s episodes) and
//! deployment (`navifleet-agent`'s control loop) consistent with training.
//!
//! Training frames go `camera (RGB8) → JPEG in the episode file → decode →
//! [`resize_and_aspect_crop`] (4:3 centre crop, Pillow bicubic to the model size)`. With
//! `jpeg_quality` set (90 is what `navifleet-worker synth` records), the model sees the frame
//! after the same JPEG round trip as its training data; when a recording uses the same quality,
//! the recorded JPEG *is* the one decoded, so a tick costs one encode and one decode. With
//! `jpeg_quality = None` the crop and resize run on the raw pixels.

use image::RgbImage;

use crate::error::{Error, Result};
use crate::image_io::{PixelLayout, decode_rgb, encode_jpeg};
use crate::limits::ReadLimits;
use crate::transform::{ImageSize, resize_and_aspect_crop};

/// A frame ready for one tick: the model input and, when recording, the JPEG to store.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PreparedFrame {
    /// Model-sized RGB8 HWC.
    pub model_input: Vec<u8>,
    /// The camera frame as a baseline JPEG at the recording quality, when asked for.
    pub jpeg: Option<Vec<u8>>,
}

/// How camera frames become model inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameTransform {
    /// The model input size (`PolicyConfig::image_size`).
    pub size: ImageSize,
    /// JPEG round trip at this quality before the crop (the recordings' compression), or none.
    pub jpeg_quality: Option<u8>,
}

impl FrameTransform {
    /// An RGB8 HWC `width`×`height` frame → a model-sized RGB8 HWC image.
    pub fn apply(&self, frame: &[u8], width: u32, height: u32) -> Result<Vec<u8>> {
        Ok(self.prepare(frame, width, height, None)?.model_input)
    }

    /// [`FrameTransform::apply`], and the frame as a JPEG at `record_quality` if given (shared
    /// with the model's round trip when the qualities are equal).
    pub fn prepare(&self, frame: &[u8], width: u32, height: u32, record_quality: Option<u8>) -> Result<PreparedFrame> {
        let want = width as usize * height as usize * 3;
        if frame.len() != want || want == 0 {
            return Err(Error::Image {
                context: format!("{width}x{height} camera frame"),
                reason: format!("has {} bytes, RGB8 needs {want}", frame.len()),
            });
        }
        let jpeg = match record_quality {
            Some(q) => Some(encode_jpeg(frame, width, height, PixelLayout::Rgb8, q)?),
            None => None,
        };
        let rgb = match self.jpeg_quality {
            Some(q) => {
                let own;
                let carrier = match (&jpeg, record_quality) {
                    (Some(j), Some(r)) if r == q => j,
                    _ => {
                        own = encode_jpeg(frame, width, height, PixelLayout::Rgb8, q)?;
                        &own
                    }
                };
                decode_rgb(carrier, &ReadLimits::default(), &|| format!("{width}x{height} camera frame"))?
            }
            None => RgbImage::from_raw(width, height, frame.to_vec()).ok_or_else(|| Error::Image {
                context: format!("{width}x{height} camera frame"),
                reason: "does not fit its bytes".into(),
            })?,
        };
        let model_input = resize_and_aspect_crop(&rgb, self.size).into_raw();
        if model_input.len() != self.size.chw_len() {
            return Err(Error::Image {
                context: format!("{width}x{height} camera frame"),
                reason: format!("the transform produced {} bytes, not {}", model_input.len(), self.size.chw_len()),
            });
        }
        Ok(PreparedFrame { model_input, jpeg })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(w: u32, h: u32) -> Vec<u8> {
        (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect()
    }

    #[test]
    fn lossless_path_equals_the_dataset_transform() {
        let size = ImageSize { width: 32, height: 24 };
        let frame = pattern(40, 30);
        let out = FrameTransform { size, jpeg_quality: None }.apply(&frame, 40, 30).unwrap();
        let img = RgbImage::from_raw(40, 30, frame.clone()).unwrap();
        assert_eq!(out, resize_and_aspect_crop(&img, size).into_raw());
        // Already 4:3 at the model size: untouched.
        let same = FrameTransform { size: ImageSize { width: 40, height: 30 }, jpeg_quality: None };
        assert_eq!(same.apply(&frame, 40, 30).unwrap(), frame);
    }

    #[test]
    fn the_recorded_jpeg_is_what_the_model_decodes() {
        let size = ImageSize { width: 32, height: 24 };
        let frame = pattern(40, 30);
        let t = FrameTransform { size, jpeg_quality: Some(90) };
        let p = t.prepare(&frame, 40, 30, Some(90)).unwrap();
        let jpeg = p.jpeg.unwrap();
        let decoded = decode_rgb(&jpeg, &ReadLimits::default(), &|| "t".into()).unwrap();
        assert_eq!(p.model_input, resize_and_aspect_crop(&decoded, size).into_raw());
        // Another recording quality: the model still sees a q90 round trip.
        let q50 = t.prepare(&frame, 40, 30, Some(50)).unwrap();
        assert_eq!(q50.model_input, p.model_input);
        assert_ne!(q50.jpeg.unwrap(), jpeg);
        assert!(t.prepare(&frame, 40, 30, None).unwrap().jpeg.is_none());
    }

    #[test]
    fn the_jpeg_path_is_close_to_the_frame() {
        let size = ImageSize { width: 32, height: 24 };
        let frame = vec![120u8; 40 * 30 * 3];
        let out = FrameTransform { size, jpeg_quality: Some(90) }.apply(&frame, 40, 30).unwrap();
        assert!(out.iter().all(|v| v.abs_diff(120) <= 3), "{:?}", &out[..6]);
    }

    #[test]
    fn bad_sizes_are_errors() {
        let t = FrameTransform { size: ImageSize { width: 8, height: 6 }, jpeg_quality: None };
        assert!(t.apply(&[0; 10], 40, 30).is_err());
        assert!(t.apply(&[], 0, 0).is_err());
    }
}
