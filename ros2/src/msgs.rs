//! ROS 2 message structs and their CDR encoding: what episode files store and what rmw_zenoh
//! carries on the wire (the same bytes).
//!
//! ROS 2 payloads are plain CDR (XCDR1) behind a 4-byte encapsulation header; `cdr-encoding`
//! does the body with serde. Field order here must follow the `.msg` text in
//! [`crate::definitions`] exactly: CDR has no field names (a test checks every struct against
//! its definition, and the Python interop test decodes our bytes with `rosbags`).

use byteorder::{BigEndian, LittleEndian};
use serde::de::{self, Deserializer, SeqAccess, Visitor};
use serde::ser::{SerializeTuple, Serializer};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Encapsulation header for little-endian plain CDR (`CDR_LE`).
pub const CDR_LE: [u8; 4] = [0, 1, 0, 0];

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct Time {
    /// Seconds since the epoch.
    pub sec: i32,
    /// Nanoseconds within the second.
    pub nanosec: u32,
}

impl Time {
    /// Splits nanoseconds since the epoch the way ROS does; ROS time ends in 2038 (i32 seconds).
    pub fn from_ns(ns: u64) -> Option<Time> {
        let sec = i32::try_from(ns / 1_000_000_000).ok()?;
        let nanosec = u32::try_from(ns % 1_000_000_000).ok()?;
        Some(Time { sec, nanosec })
    }

    /// Nanoseconds since the epoch, or `None` for negative or out-of-range stamps.
    pub fn to_ns(self) -> Option<u64> {
        let sec = u64::try_from(self.sec).ok()?;
        if self.nanosec >= 1_000_000_000 {
            return None;
        }
        Some(sec * 1_000_000_000 + u64::from(self.nanosec))
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Header {
    /// When the data was taken.
    pub stamp: Time,
    /// The coordinate frame the data is in.
    pub frame_id: String,
}

/// `std_msgs/msg/Bool`: the e-stop topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct Bool {
    /// The value.
    pub data: bool,
}

/// `sensor_msgs/msg/CompressedImage`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage {
    /// Camera frame and capture time.
    pub header: Header,
    /// `jpeg`, `png`, or image_transport's `rgb8; jpeg compressed bgr8` form.
    pub format: String,
    /// The encoded image.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `sensor_msgs/msg/Image`: an uncompressed image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Image {
    /// Camera frame and capture time.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Pixel layout, e.g. `rgb8`, `bgr8`, `mono8`.
    pub encoding: String,
    /// 1 when multi-byte pixel values are big-endian.
    pub is_bigendian: u8,
    /// Bytes per row (at least `width` × bytes per pixel; rows may be padded).
    pub step: u32,
    /// `step × height` bytes.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `geometry_msgs/msg/Vector3` and `geometry_msgs/msg/Point` (same layout).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Vector3 {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w.
    pub w: f64,
}

impl Quaternion {
    /// Rotation about +z by `yaw` radians (counter-clockwise seen from above).
    pub fn from_yaw(yaw: f64) -> Quaternion {
        let half = yaw * 0.5;
        Quaternion { x: 0.0, y: 0.0, z: half.sin(), w: half.cos() }
    }

    /// Heading about +z, as GNM's `quat_to_yaw` computes it (no normalisation needed).
    pub fn yaw(&self) -> f64 {
        let siny = 2.0 * (self.w * self.z + self.x * self.y);
        let cosy = 1.0 - 2.0 * (self.y * self.y + self.z * self.z);
        siny.atan2(cosy)
    }
}

/// `geometry_msgs/msg/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Position.
    pub position: Vector3,
    /// Orientation.
    pub orientation: Quaternion,
}

/// `float64[36]`: a fixed array has no length prefix in CDR, and serde stops at 32 elements.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cov36(
    /// Row-major 6×6 covariance.
    pub [f64; 36],
);

impl Serialize for Cov36 {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut t = s.serialize_tuple(36)?;
        for v in &self.0 {
            t.serialize_element(v)?;
        }
        t.end()
    }
}

impl<'de> Deserialize<'de> for Cov36 {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Cov36;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("36 float64 values")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> std::result::Result<Cov36, A::Error> {
                let mut out = [0.0; 36];
                for (i, slot) in out.iter_mut().enumerate() {
                    *slot = seq.next_element()?.ok_or_else(|| de::Error::invalid_length(i, &self))?;
                }
                Ok(Cov36(out))
            }
        }
        d.deserialize_tuple(36, V)
    }
}

/// `geometry_msgs/msg/PoseWithCovariance`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    /// The pose.
    pub pose: Pose,
    /// Its covariance (x, y, z, rotation about x, y, z).
    pub covariance: Cov36,
}

/// `geometry_msgs/msg/Twist`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Twist {
    /// Linear velocity, m/s.
    pub linear: Vector3,
    /// Angular velocity, rad/s.
    pub angular: Vector3,
}

/// `geometry_msgs/msg/TwistWithCovariance`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    /// The twist.
    pub twist: Twist,
    /// Its covariance.
    pub covariance: Cov36,
}

/// `nav_msgs/msg/Odometry`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    /// The pose's frame (`odom`) and time.
    pub header: Header,
    /// The twist's frame (`base_link`).
    pub child_frame_id: String,
    /// Pose in the header's frame.
    pub pose: PoseWithCovariance,
    /// Twist in the child frame.
    pub twist: TwistWithCovariance,
}

/// `navifleet_msgs/msg/PolicyStep` (constants are not serialised).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyStepMsg {
    /// Tick time, frame `base_link`.
    pub header: Header,
    /// Content id of the checkpoint (empty when none).
    pub checkpoint_id: String,
    /// Predicted waypoints, `len × 2` values, metres, robot frame.
    pub waypoints: Vec<f32>,
    /// Camera frame to waypoints, milliseconds.
    pub latency_ms: f32,
    /// An operator or expert overrode the policy on this tick.
    pub intervention: bool,
    /// Who commanded the robot (the `SOURCE_*` constants).
    pub source: u8,
}

/// `geometry_msgs/msg/Transform`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    /// Translation, metres.
    pub translation: Vector3,
    /// Rotation.
    pub rotation: Quaternion,
}

/// `geometry_msgs/msg/TransformStamped`: `child_frame_id` expressed in `header.frame_id`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    /// Parent frame and time.
    pub header: Header,
    /// The child frame.
    pub child_frame_id: String,
    /// The child's pose in the parent.
    pub transform: Transform,
}

/// `tf2_msgs/msg/TFMessage`, the `/tf` topic.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TfMessage {
    /// The transforms.
    pub transforms: Vec<TransformStamped>,
}

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    /// Frame and time.
    pub header: Header,
    /// The pose.
    pub pose: Pose,
}

/// `nav_msgs/msg/Path`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Path {
    /// Frame and time.
    pub header: Header,
    /// The poses, in order.
    pub poses: Vec<PoseStamped>,
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct RegionOfInterest {
    /// Left edge.
    pub x_offset: u32,
    /// Top edge.
    pub y_offset: u32,
    /// Height (0: the full image).
    pub height: u32,
    /// Width (0: the full image).
    pub width: u32,
    /// Rectify the region.
    pub do_rectify: bool,
}

/// `sensor_msgs/msg/CameraInfo`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    /// Camera frame and time.
    pub header: Header,
    /// Image rows.
    pub height: u32,
    /// Image columns.
    pub width: u32,
    /// `plumb_bob`, …; empty when uncalibrated.
    pub distortion_model: String,
    /// Distortion parameters.
    pub d: Vec<f64>,
    /// Intrinsics, row-major 3×3 (all zero: uncalibrated).
    pub k: [f64; 9],
    /// Rectification, row-major 3×3.
    pub r: [f64; 9],
    /// Projection, row-major 3×4.
    pub p: [f64; 12],
    /// Horizontal binning.
    pub binning_x: u32,
    /// Vertical binning.
    pub binning_y: u32,
    /// Region of interest.
    pub roi: RegionOfInterest,
}

/// Serialises `msg` as ROS 2 does on the wire: `CDR_LE` header, then the body.
pub fn encode<T: Serialize>(msg: &T, type_name: &'static str) -> Result<Vec<u8>> {
    let body =
        cdr_encoding::to_vec::<T, LittleEndian>(msg).map_err(|e| Error::Cdr { type_name, reason: e.to_string() })?;
    let mut out = Vec::with_capacity(body.len() + 4);
    out.extend_from_slice(&CDR_LE);
    out.extend_from_slice(&body);
    Ok(out)
}

/// Parses a ROS 2 payload, honouring the byte order its encapsulation header declares.
///
/// Only plain CDR (what rosbag2 records from every RMW in use) is accepted; XCDR2 headers
/// give a typed error instead of garbage values.
pub fn decode<'de, T: Deserialize<'de>>(bytes: &'de [u8], type_name: &'static str) -> Result<T> {
    let err = |reason: String| Error::Cdr { type_name, reason };
    if bytes.len() < 4 {
        return Err(err(format!("payload of {} bytes has no encapsulation header", bytes.len())));
    }
    let body = &bytes[4..];
    let decoded = match (bytes[0], bytes[1]) {
        (0, 1) => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        (0, 0) => cdr_encoding::from_bytes::<T, BigEndian>(body),
        (a, b) => return Err(err(format!("unsupported encapsulation 0x{a:02x}{b:02x} (only plain CDR)"))),
    };
    decoded.map(|(v, _)| v).map_err(|e| err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn odom() -> Odometry {
        Odometry {
            header: Header { stamp: Time { sec: 12, nanosec: 500 }, frame_id: "odom".into() },
            child_frame_id: "base_link".into(),
            pose: PoseWithCovariance {
                pose: Pose { position: Vector3 { x: 1.0, y: -2.0, z: 0.0 }, orientation: Quaternion::from_yaw(0.7) },
                covariance: Cov36([0.5; 36]),
            },
            twist: TwistWithCovariance { twist: Twist::default(), covariance: Cov36([0.0; 36]) },
        }
    }

    #[test]
    fn odometry_round_trips_with_header() {
        let bytes = encode(&odom(), "nav_msgs/msg/Odometry").unwrap();
        assert_eq!(&bytes[..4], &CDR_LE);
        let back: Odometry = decode(&bytes, "nav_msgs/msg/Odometry").unwrap();
        assert_eq!(back, odom());
        assert!((back.pose.pose.orientation.yaw() - 0.7).abs() < 1e-12);
    }

    #[test]
    fn truncated_and_foreign_payloads_are_errors() {
        let bytes = encode(&odom(), "nav_msgs/msg/Odometry").unwrap();
        for cut in [0, 3, 4, 20, bytes.len() - 1] {
            assert!(decode::<Odometry>(&bytes[..cut], "nav_msgs/msg/Odometry").is_err());
        }
        let mut xcdr2 = bytes.clone();
        xcdr2[1] = 7;
        assert!(decode::<Odometry>(&xcdr2, "nav_msgs/msg/Odometry").is_err());
    }

    #[test]
    fn huge_declared_sequence_length_is_an_error_not_an_allocation() {
        let msg = CompressedImage { header: Header::default(), format: "jpeg".into(), data: vec![1, 2, 3] };
        let mut bytes = encode(&msg, "c").unwrap();
        let n = bytes.len();
        // The data length prefix sits right before the last 3 bytes.
        bytes[n - 7..n - 3].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode::<CompressedImage>(&bytes, "c").is_err());
    }

    #[test]
    fn time_conversion_rejects_out_of_range() {
        assert_eq!(Time::from_ns(1_500_000_000).unwrap(), Time { sec: 1, nanosec: 500_000_000 });
        assert!(Time::from_ns(u64::MAX).is_none());
        assert!(Time { sec: -1, nanosec: 0 }.to_ns().is_none());
    }
}
