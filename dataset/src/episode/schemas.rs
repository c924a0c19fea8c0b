//! ROS 2 message definitions and channel metadata written into episode files.
//!
//! The MCAP `ros2` profile wants each schema as `ros2msg` text: the main `.msg` body followed
//! by every dependency, each introduced by a line of 80 `=` and a `MSG: pkg/Type` line. With
//! the full text in the file, Foxglove, `ros2 bag` and `mcap_ros2` decode our messages without
//! any ROS installation, including our own `navifleet_msgs/msg/PolicyStep`.

/// One schema: the ROS type name and the full `ros2msg` text with its dependencies.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RosSchema {
    /// Type name as rosbag2 writes it, e.g. `nav_msgs/msg/Odometry`.
    pub name: &'static str,
    /// Full `ros2msg` text.
    pub text: String,
}

const TIME: &str = "int32 sec\nuint32 nanosec\n";
const HEADER: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
const POINT: &str = "float64 x\nfloat64 y\nfloat64 z\n";
const QUATERNION: &str = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n";
const POSE: &str = "Point position\nQuaternion orientation\n";
const POSE_COV: &str = "Pose pose\nfloat64[36] covariance\n";
const VECTOR3: &str = "float64 x\nfloat64 y\nfloat64 z\n";
const TWIST: &str = "Vector3  linear\nVector3  angular\n";
const TWIST_COV: &str = "Twist twist\nfloat64[36] covariance\n";

const COMPRESSED_IMAGE: &str = "\
# Compressed image; navifleet writes format \"jpeg\".
std_msgs/Header header
string format
uint8[] data
";

const ODOMETRY: &str = "\
# Pose in the odom frame (header.frame_id), twist in the child frame.
std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
";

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

fn compose(main: &str, deps: &[(&str, &str)]) -> String {
    let mut text = String::from(main);
    for (name, body) in deps {
        text.push_str(&"=".repeat(80));
        text.push_str("\nMSG: ");
        text.push_str(name);
        text.push('\n');
        text.push_str(body);
    }
    text
}

/// `sensor_msgs/msg/CompressedImage`, the camera channel.
pub fn compressed_image() -> RosSchema {
    RosSchema {
        name: "sensor_msgs/msg/CompressedImage",
        text: compose(COMPRESSED_IMAGE, &[("std_msgs/Header", HEADER), ("builtin_interfaces/Time", TIME)]),
    }
}

/// `nav_msgs/msg/Odometry`, the pose channel.
pub fn odometry() -> RosSchema {
    RosSchema {
        name: "nav_msgs/msg/Odometry",
        text: compose(
            ODOMETRY,
            &[
                ("std_msgs/Header", HEADER),
                ("builtin_interfaces/Time", TIME),
                ("geometry_msgs/PoseWithCovariance", POSE_COV),
                ("geometry_msgs/Pose", POSE),
                ("geometry_msgs/Point", POINT),
                ("geometry_msgs/Quaternion", QUATERNION),
                ("geometry_msgs/TwistWithCovariance", TWIST_COV),
                ("geometry_msgs/Twist", TWIST),
                ("geometry_msgs/Vector3", VECTOR3),
            ],
        ),
    }
}

/// `geometry_msgs/msg/Twist`, the velocity command channel.
pub fn twist() -> RosSchema {
    RosSchema { name: "geometry_msgs/msg/Twist", text: compose(TWIST, &[("geometry_msgs/Vector3", VECTOR3)]) }
}

/// `navifleet_msgs/msg/PolicyStep`, the policy output and intervention channel.
pub fn policy_step() -> RosSchema {
    RosSchema {
        name: "navifleet_msgs/msg/PolicyStep",
        text: compose(POLICY_STEP_MSG, &[("std_msgs/Header", HEADER), ("builtin_interfaces/Time", TIME)]),
    }
}

/// Channel metadata key that rosbag2 reads to restore publisher QoS on playback.
pub const QOS_KEY: &str = "offered_qos_profiles";

/// The QoS YAML rosbag2 (Humble and later) writes for a volatile, reliable publisher.
///
/// `history: 3` / `depth: 0` is what rosbag2 records from DDS discovery (history is not
/// discoverable); the durations are rmw's "infinite" (`sec: 9223372036`, `nsec: 854775807`).
pub fn offered_qos_profiles() -> &'static str {
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 9223372036\n    nsec: 854775807\n  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n  avoid_ros_namespace_conventions: false"
}

/// Accepts both spellings of a ROS 2 type name (`pkg/msg/Type` and the older `pkg/Type`), so
/// bags from other writers match.
pub fn same_type(found: &str, wanted: &str) -> bool {
    if found == wanted {
        return true;
    }
    let strip = |s: &str| s.replacen("/msg/", "/", 1);
    strip(found) == strip(wanted)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dependencies_are_separated_by_80_equals_and_msg_lines() {
        let s = odometry();
        let sep = format!("{}\nMSG: geometry_msgs/Pose\n", "=".repeat(80));
        assert!(s.text.contains(&sep));
        assert_eq!(s.text.matches("\nMSG: ").count(), 9);
        assert!(s.text.starts_with("# Pose in the odom frame"));
    }

    #[test]
    fn type_names_match_with_or_without_msg() {
        assert!(same_type("sensor_msgs/CompressedImage", "sensor_msgs/msg/CompressedImage"));
        assert!(same_type("nav_msgs/msg/Odometry", "nav_msgs/msg/Odometry"));
        assert!(!same_type("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"));
    }
}
