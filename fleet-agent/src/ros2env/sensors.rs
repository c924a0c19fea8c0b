//! Sensor messages into what the control loop wants: a camera message (JPEG/PNG
//! `CompressedImage`, or a raw `Image` in rgb8, bgr8, rgba8, bgra8 or mono8) into an RGB8 HWC
//! frame, and `nav_msgs/msg/Odometry` into planar odometry. Every size a message declares is
//! checked against its bytes and the configured bound before anything is allocated.

use std::io::Cursor;

use navifleet_ros2::msgs::{self, CompressedImage, Image};

use crate::environment::Odometry;

/// Why a message was not usable (logged and dropped; the previous frame stays).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SensorError {
    /// The payload is not the declared type.
    #[error("{0}")]
    Decode(String),
    /// An image over the configured bound.
    #[error("image {width}x{height} exceeds the bound of {max_pixels} pixels")]
    TooLarge {
        /// Declared width.
        width: u64,
        /// Declared height.
        height: u64,
        /// `environment.ros2.max_image_pixels`.
        max_pixels: u64,
    },
    /// An encoding the agent does not read.
    #[error("unsupported image encoding {0:?} (rgb8, bgr8, rgba8, bgra8, mono8; or a jpeg/png CompressedImage)")]
    Encoding(String),
}

/// An RGB8 frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// `width × height × 3` bytes, row-major.
    pub rgb: Vec<u8>,
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
}

/// Which camera message the topic carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraMessage {
    /// `sensor_msgs/msg/CompressedImage` (JPEG or PNG).
    Compressed,
    /// `sensor_msgs/msg/Image`.
    Raw,
}

impl CameraMessage {
    /// The ROS type.
    pub fn type_name(self) -> &'static str {
        match self {
            CameraMessage::Compressed => navifleet_ros2::definitions::COMPRESSED_IMAGE,
            CameraMessage::Raw => navifleet_ros2::definitions::IMAGE,
        }
    }
}

fn check_size(width: u64, height: u64, max_pixels: u64) -> Result<(), SensorError> {
    if width == 0 || height == 0 || width.saturating_mul(height) > max_pixels {
        return Err(SensorError::TooLarge { width, height, max_pixels });
    }
    Ok(())
}

/// Decodes one camera payload (CDR) into an RGB8 frame.
pub fn decode_camera(kind: CameraMessage, payload: &[u8], max_pixels: u64) -> Result<Frame, SensorError> {
    match kind {
        CameraMessage::Compressed => {
            let msg: CompressedImage = msgs::decode(payload, CameraMessage::Compressed.type_name())
                .map_err(|e| SensorError::Decode(e.to_string()))?;
            decode_compressed(&msg, max_pixels)
        }
        CameraMessage::Raw => {
            let msg: Image = msgs::decode(payload, CameraMessage::Raw.type_name())
                .map_err(|e| SensorError::Decode(e.to_string()))?;
            decode_raw(&msg, max_pixels)
        }
    }
}

fn decode_compressed(msg: &CompressedImage, max_pixels: u64) -> Result<Frame, SensorError> {
    let format = msg.format.to_ascii_lowercase();
    let codec = if format.contains("jpeg") || format.contains("jpg") {
        image::ImageFormat::Jpeg
    } else if format.contains("png") {
        image::ImageFormat::Png
    } else {
        return Err(SensorError::Encoding(msg.format.clone()));
    };
    let mut reader = image::ImageReader::with_format(Cursor::new(&msg.data), codec);
    let (w, h) = reader.into_dimensions().map_err(|e| SensorError::Decode(format!("{codec:?}: {e}")))?;
    check_size(u64::from(w), u64::from(h), max_pixels)?;
    reader = image::ImageReader::with_format(Cursor::new(&msg.data), codec);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(w);
    limits.max_image_height = Some(h);
    limits.max_alloc = Some(max_pixels.saturating_mul(4).max(1 << 20));
    reader.limits(limits);
    let img = reader.decode().map_err(|e| SensorError::Decode(format!("{codec:?}: {e}")))?.to_rgb8();
    Ok(Frame { width: img.width(), height: img.height(), rgb: img.into_raw() })
}

/// One pixel's bytes to RGB.
type PixelToRgb = fn(&[u8]) -> [u8; 3];

fn decode_raw(msg: &Image, max_pixels: u64) -> Result<Frame, SensorError> {
    let (width, height) = (u64::from(msg.width), u64::from(msg.height));
    check_size(width, height, max_pixels)?;
    let (bpp, order): (u64, PixelToRgb) = match msg.encoding.as_str() {
        "rgb8" => (3, |p| [p[0], p[1], p[2]]),
        "bgr8" => (3, |p| [p[2], p[1], p[0]]),
        "rgba8" => (4, |p| [p[0], p[1], p[2]]),
        "bgra8" => (4, |p| [p[2], p[1], p[0]]),
        "mono8" => (1, |p| [p[0], p[0], p[0]]),
        other => return Err(SensorError::Encoding(other.to_string())),
    };
    let row = width * bpp;
    let step = u64::from(msg.step);
    if step < row {
        return Err(SensorError::Decode(format!("step {step} is less than a row of {row} bytes")));
    }
    let need = step * (height - 1) + row;
    if (msg.data.len() as u64) < need {
        return Err(SensorError::Decode(format!(
            "{} bytes of data, {width}x{height} step {step} needs {need}",
            msg.data.len()
        )));
    }
    let (w, bpp, step) = (width as usize, bpp as usize, step as usize);
    let mut rgb = Vec::with_capacity(w * height as usize * 3);
    for r in 0..height as usize {
        let line = &msg.data[r * step..r * step + w * bpp];
        for px in line.chunks_exact(bpp) {
            rgb.extend_from_slice(&order(px));
        }
    }
    Ok(Frame { rgb, width: msg.width, height: msg.height })
}

/// Decodes `nav_msgs/msg/Odometry` into planar odometry (x, y, yaw from the quaternion).
pub fn decode_odometry(payload: &[u8]) -> Result<Odometry, SensorError> {
    let msg: msgs::Odometry =
        msgs::decode(payload, navifleet_ros2::definitions::ODOMETRY).map_err(|e| SensorError::Decode(e.to_string()))?;
    let p = msg.pose.pose;
    let odom = Odometry { x: p.position.x, y: p.position.y, yaw: p.orientation.yaw() };
    if !(odom.x.is_finite() && odom.y.is_finite() && odom.yaw.is_finite()) {
        return Err(SensorError::Decode("non-finite odometry".into()));
    }
    Ok(odom)
}

#[cfg(test)]
mod tests {
    use super::*;
    use navifleet_ros2::msgs::Header;

    fn raw(encoding: &str, width: u32, height: u32, step: u32, data: Vec<u8>) -> Vec<u8> {
        let img =
            Image { header: Header::default(), height, width, encoding: encoding.into(), is_bigendian: 0, step, data };
        msgs::encode(&img, "sensor_msgs/msg/Image").unwrap()
    }

    #[test]
    fn raw_encodings_become_rgb_with_row_padding_honoured() {
        // 2×2 bgr8 with one padding byte per row.
        let data = vec![1, 2, 3, 4, 5, 6, 0, 7, 8, 9, 10, 11, 12, 0];
        let f = decode_camera(CameraMessage::Raw, &raw("bgr8", 2, 2, 7, data), 100).unwrap();
        assert_eq!(f.rgb, [3, 2, 1, 6, 5, 4, 9, 8, 7, 12, 11, 10]);
        let f = decode_camera(CameraMessage::Raw, &raw("mono8", 2, 1, 2, vec![5, 9]), 100).unwrap();
        assert_eq!(f.rgb, [5, 5, 5, 9, 9, 9]);
    }

    #[test]
    fn declared_sizes_are_checked_before_allocation() {
        assert!(matches!(
            decode_camera(CameraMessage::Raw, &raw("rgb8", 100_000, 100_000, 300_000, vec![0; 3]), 1 << 20),
            Err(SensorError::TooLarge { .. })
        ));
        let e = decode_camera(CameraMessage::Raw, &raw("rgb8", 2, 2, 6, vec![0; 11]), 100).unwrap_err();
        assert!(e.to_string().contains("needs 12"), "{e}");
        let e = decode_camera(CameraMessage::Raw, &raw("rgb8", 2, 2, 5, vec![0; 12]), 100).unwrap_err();
        assert!(e.to_string().contains("step"), "{e}");
        let e = decode_camera(CameraMessage::Raw, &raw("yuv422", 2, 2, 4, vec![0; 8]), 100).unwrap_err();
        assert!(matches!(e, SensorError::Encoding(_)));
        assert!(decode_camera(CameraMessage::Raw, &[0, 1, 0, 0, 9], 100).is_err());
    }

    #[test]
    fn jpeg_and_png_decode_and_garbage_is_an_error() {
        let img = image::RgbImage::from_fn(8, 6, |x, y| image::Rgb([x as u8 * 30, y as u8 * 40, 100]));
        let mut png = Vec::new();
        img.write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        let msg = CompressedImage { header: Header::default(), format: "png".into(), data: png };
        let f = decode_camera(CameraMessage::Compressed, &msgs::encode(&msg, "c").unwrap(), 100).unwrap();
        assert_eq!((f.width, f.height, f.rgb.as_slice()), (8, 6, img.as_raw().as_slice()));
        assert!(matches!(
            decode_camera(CameraMessage::Compressed, &msgs::encode(&msg, "c").unwrap(), 40),
            Err(SensorError::TooLarge { .. })
        ));
        let bad = CompressedImage { header: Header::default(), format: "jpeg".into(), data: vec![0xff, 0xd8, 1, 2] };
        assert!(decode_camera(CameraMessage::Compressed, &msgs::encode(&bad, "c").unwrap(), 100).is_err());
        let tiff = CompressedImage { header: Header::default(), format: "tiff".into(), data: vec![] };
        assert!(matches!(
            decode_camera(CameraMessage::Compressed, &msgs::encode(&tiff, "c").unwrap(), 100),
            Err(SensorError::Encoding(_))
        ));
    }
}
