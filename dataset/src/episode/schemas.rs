//! Channel metadata of episode files: the ROS 2 schema of each channel and the QoS YAML
//! rosbag2 reads back.
//!
//! The definitions themselves live in [`navifleet_ros2::definitions`], the one table that the
//! CDR structs, the MCAP schemas and rmw_zenoh's type hashes all follow; an episode's schema
//! text is that table's `ros2msg` composition (the main body, then each dependency after a
//! line of 80 `=` and `MSG: pkg/Type`).

use navifleet_ros2::definitions::{
    self, CAMERA_INFO, COMPRESSED_IMAGE, ODOMETRY, PATH, POLICY_STEP, TF_MESSAGE, TWIST,
};
pub use navifleet_ros2::definitions::{POLICY_STEP_MSG, RosSchema};

use super::{TOPIC_CAMERA, TOPIC_CAMERA_INFO, TOPIC_CMD_VEL, TOPIC_ODOM, TOPIC_POLICY, TOPIC_TF, TOPIC_WAYPOINTS};
use crate::error::Result;

/// Every channel an episode file may carry, with its ROS type, in the writer's channel order.
pub const CHANNELS: [(&str, &str); 7] = [
    (TOPIC_CAMERA, COMPRESSED_IMAGE),
    (TOPIC_ODOM, ODOMETRY),
    (TOPIC_CMD_VEL, TWIST),
    (TOPIC_POLICY, POLICY_STEP),
    (TOPIC_TF, TF_MESSAGE),
    (TOPIC_CAMERA_INFO, CAMERA_INFO),
    (TOPIC_WAYPOINTS, PATH),
];

/// The full `ros2msg` schema of `type_name` as the episode files store it.
pub fn schema(type_name: &str) -> Result<RosSchema> {
    Ok(definitions::schema(type_name)?)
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
    fn every_channel_has_its_schema() {
        for (_, type_name) in CHANNELS {
            assert!(!schema(type_name).unwrap().text.is_empty());
        }
    }

    #[test]
    fn type_names_match_with_or_without_msg() {
        assert!(same_type("sensor_msgs/CompressedImage", "sensor_msgs/msg/CompressedImage"));
        assert!(same_type("nav_msgs/msg/Odometry", "nav_msgs/msg/Odometry"));
        assert!(!same_type("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"));
    }
}
