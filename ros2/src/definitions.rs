//! The ROS 2 message definitions navifleet speaks, as `.msg` text: one table that the episode
//! files' MCAP schemas, the RIHS01 type hashes of rmw_zenoh's key expressions and the CDR
//! structs of [`crate::msgs`] all follow.
//!
//! A schema as the MCAP `ros2msg` profile (and rosbag2) writes it is the type's body followed
//! by every dependency, depth first in order of first use, each introduced by a line of 80 `=`
//! and a `MSG: pkg/Type` line. With the full text in a file, Foxglove, `ros2 bag` and
//! `mcap_ros2` decode our messages without any ROS installation, including navifleet's own
//! `navifleet_msgs/msg/PolicyStep`.

use crate::error::{Error, Result};
use crate::idl::{BaseType, parse_fields};

/// One schema: the ROS type name and the full `ros2msg` text with its dependencies.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RosSchema {
    /// Type name as rosbag2 writes it, e.g. `nav_msgs/msg/Odometry`.
    pub name: String,
    /// Full `ros2msg` text.
    pub text: String,
}

/// `std_msgs/msg/Bool`.
pub const BOOL: &str = "std_msgs/msg/Bool";
/// `geometry_msgs/msg/Twist`.
pub const TWIST: &str = "geometry_msgs/msg/Twist";
/// `nav_msgs/msg/Odometry`.
pub const ODOMETRY: &str = "nav_msgs/msg/Odometry";
/// `sensor_msgs/msg/CompressedImage`.
pub const COMPRESSED_IMAGE: &str = "sensor_msgs/msg/CompressedImage";
/// `sensor_msgs/msg/Image`.
pub const IMAGE: &str = "sensor_msgs/msg/Image";
/// `navifleet_msgs/msg/PolicyStep`.
pub const POLICY_STEP: &str = "navifleet_msgs/msg/PolicyStep";
/// `tf2_msgs/msg/TFMessage`.
pub const TF_MESSAGE: &str = "tf2_msgs/msg/TFMessage";
/// `sensor_msgs/msg/CameraInfo`.
pub const CAMERA_INFO: &str = "sensor_msgs/msg/CameraInfo";
/// `nav_msgs/msg/Path`.
pub const PATH: &str = "nav_msgs/msg/Path";

/// The `.msg` body of navifleet's own per-tick policy record.
pub const POLICY_STEP_MSG: &str = "\
# One control tick of a navifleet policy on a robot (or of the expert standing in for it),
# recorded next to the camera, odometry and cmd_vel messages of the same tick.
uint8 SOURCE_POLICY=0
uint8 SOURCE_OPERATOR=1
uint8 SOURCE_EXPERT=2

std_msgs/Header header
# Content id of the checkpoint that produced the waypoints (empty when none).
string checkpoint_id
# Predicted waypoints: len*2 values, row-major (x, y), metres, robot frame (+x forward, +y left).
float32[] waypoints
# Camera frame to waypoints, milliseconds.
float32 latency_ms
# True when an operator or expert overrode the policy on this tick.
bool intervention
# Who commanded the robot on this tick: one of the SOURCE_* constants.
uint8 source
";

/// Every type known here and its `.msg` body (the upstream definitions, comments trimmed).
const BODIES: &[(&str, &str)] = &[
    ("builtin_interfaces/msg/Time", "int32 sec\nuint32 nanosec\n"),
    ("std_msgs/msg/Header", "builtin_interfaces/Time stamp\nstring frame_id\n"),
    ("std_msgs/msg/Bool", "bool data\n"),
    ("geometry_msgs/msg/Point", "float64 x\nfloat64 y\nfloat64 z\n"),
    ("geometry_msgs/msg/Quaternion", "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"),
    ("geometry_msgs/msg/Pose", "Point position\nQuaternion orientation\n"),
    ("geometry_msgs/msg/PoseWithCovariance", "Pose pose\nfloat64[36] covariance\n"),
    ("geometry_msgs/msg/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
    ("geometry_msgs/msg/Twist", "Vector3  linear\nVector3  angular\n"),
    ("geometry_msgs/msg/TwistWithCovariance", "Twist twist\nfloat64[36] covariance\n"),
    (
        "sensor_msgs/msg/CompressedImage",
        "# Compressed image; navifleet writes format \"jpeg\".\nstd_msgs/Header header\nstring format\nuint8[] data\n",
    ),
    (
        "sensor_msgs/msg/Image",
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
    ),
    (
        "nav_msgs/msg/Odometry",
        "# Pose in the odom frame (header.frame_id), twist in the child frame.\nstd_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n",
    ),
    ("navifleet_msgs/msg/PolicyStep", POLICY_STEP_MSG),
    ("geometry_msgs/msg/Transform", "Vector3 translation\nQuaternion rotation\n"),
    ("geometry_msgs/msg/TransformStamped", "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"),
    ("tf2_msgs/msg/TFMessage", "geometry_msgs/TransformStamped[] transforms\n"),
    ("geometry_msgs/msg/PoseStamped", "std_msgs/Header header\nPose pose\n"),
    ("nav_msgs/msg/Path", "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses\n"),
    (
        "sensor_msgs/msg/RegionOfInterest",
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
    ),
    (
        "sensor_msgs/msg/CameraInfo",
        "# navifleet writes an uncalibrated camera (all-zero k, p): the frame size for viewers.\n\
         std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\n\
         float64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n",
    ),
];

/// The `.msg` body of `type_name` (`pkg/msg/Type`).
pub fn body(type_name: &str) -> Result<&'static str> {
    BODIES.iter().find(|(n, _)| *n == type_name).map(|(_, b)| *b).ok_or_else(|| Error::Definition {
        type_name: type_name.to_string(),
        reason: format!("unknown type (known: {})", BODIES.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")),
    })
}

/// The types `type_name` uses, transitively, depth first in order of first use (itself not
/// included).
pub fn dependencies(type_name: &str) -> Result<Vec<String>> {
    fn visit(name: &str, out: &mut Vec<String>, depth: usize) -> Result<()> {
        if depth > 32 {
            return Err(Error::Definition { type_name: name.to_string(), reason: "types nest deeper than 32".into() });
        }
        for f in parse_fields(name, body(name)?)? {
            if let BaseType::Nested(n) = f.base
                && !out.contains(&n)
            {
                out.push(n.clone());
                visit(&n, out, depth + 1)?;
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    visit(type_name, &mut out, 0)?;
    Ok(out)
}

/// The full `ros2msg` schema of `type_name`.
pub fn schema(type_name: &str) -> Result<RosSchema> {
    let mut text = String::from(body(type_name)?);
    for dep in dependencies(type_name)? {
        text.push_str(&"=".repeat(80));
        text.push_str("\nMSG: ");
        text.push_str(&dep.replacen("/msg/", "/", 1));
        text.push('\n');
        text.push_str(body(&dep)?);
    }
    Ok(RosSchema { name: type_name.to_string(), text })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn odometry_schema_lists_its_dependencies_depth_first() {
        let s = schema(ODOMETRY).unwrap();
        let sep = format!("{}\nMSG: geometry_msgs/Pose\n", "=".repeat(80));
        assert!(s.text.contains(&sep));
        let deps: Vec<&str> = s.text.lines().filter_map(|l| l.strip_prefix("MSG: ")).collect();
        assert_eq!(
            deps,
            [
                "std_msgs/Header",
                "builtin_interfaces/Time",
                "geometry_msgs/PoseWithCovariance",
                "geometry_msgs/Pose",
                "geometry_msgs/Point",
                "geometry_msgs/Quaternion",
                "geometry_msgs/TwistWithCovariance",
                "geometry_msgs/Twist",
                "geometry_msgs/Vector3",
            ]
        );
        assert!(s.text.starts_with("# Pose in the odom frame"));
    }

    #[test]
    fn every_body_parses_and_every_reference_is_known() {
        for (name, _) in BODIES {
            dependencies(name).unwrap();
        }
        assert!(body("std_msgs/msg/String").unwrap_err().to_string().contains("unknown type"));
    }
}
