//! Episode files: one MCAP file (ROS 2 profile) per demonstration or fleet run.
//!
//! Layout of a navifleet episode file (format [`FORMAT_VERSION`]):
//!
//! | topic | type | per tick |
//! |---|---|---|
//! | [`TOPIC_CAMERA`] | `sensor_msgs/msg/CompressedImage` (JPEG) | always |
//! | [`TOPIC_ODOM`] | `nav_msgs/msg/Odometry` | always |
//! | [`TOPIC_CMD_VEL`] | `geometry_msgs/msg/Twist` | where known |
//! | [`TOPIC_POLICY`] | `navifleet_msgs/msg/PolicyStep` | where a policy ran |
//! | [`TOPIC_TF`] | `tf2_msgs/msg/TFMessage` (odom → base_link) | always |
//! | [`TOPIC_CAMERA_INFO`] | `sensor_msgs/msg/CameraInfo` (frame size, uncalibrated) | always |
//! | [`TOPIC_WAYPOINTS`] | `nav_msgs/msg/Path` (the policy's waypoints, base_link) | where a policy ran |
//!
//! The last three are for ROS tooling (Foxglove's 3D panel, RViz): readers of this format
//! ignore topics they do not know, so files with and without them read the same.
//!
//! All messages of a tick share one log time (= header stamp), which is how a reader groups
//! them into a [`Frame`]. Chunks are zstd-compressed and closed only between ticks, so a file
//! cut off at any byte can be recovered to whole ticks. The metadata record [`META_RECORD`]
//! carries [`EpisodeMeta`].

mod frame;
mod meta;
mod reader;
mod recover;
pub mod schemas;
mod writer;

pub use frame::{Cmd, ControlSource, EpisodeStep, Frame, Odom, PolicyOutput};
pub use meta::{EpisodeMeta, FORMAT_VERSION, META_RECORD, Outcome, RecordingState, Source};
pub use reader::EpisodeReader;
pub use recover::{RecoveryReport, recover, recover_to};
pub use writer::{EpisodeWriter, FinishedEpisode, WriterConfig};

/// Camera topic (JPEG `CompressedImage`).
pub const TOPIC_CAMERA: &str = "/camera/image/compressed";
/// Odometry topic.
pub const TOPIC_ODOM: &str = "/odom";
/// Velocity command topic.
pub const TOPIC_CMD_VEL: &str = "/cmd_vel";
/// Policy output and intervention topic.
pub const TOPIC_POLICY: &str = "/navifleet/policy_step";
/// The robot's pose as a transform (odom → base_link), for 3D viewers.
pub const TOPIC_TF: &str = "/tf";
/// The camera's frame size.
pub const TOPIC_CAMERA_INFO: &str = "/camera/camera_info";
/// The policy's waypoints as a path in the robot frame.
pub const TOPIC_WAYPOINTS: &str = "/navifleet/waypoints";

/// `header.frame_id` of camera messages.
pub const FRAME_CAMERA: &str = "camera";
/// `header.frame_id` of odometry messages.
pub const FRAME_ODOM: &str = "odom";
/// `child_frame_id` of odometry and `header.frame_id` of policy steps (waypoints are in
/// the robot frame).
pub const FRAME_BASE: &str = "base_link";

/// File extension of episode files.
pub const EPISODE_EXTENSION: &str = "mcap";

/// The file name an episode id is stored under: `/` becomes `__` so ids like
/// `gnm/recon/traj_7` stay one flat, unique file name.
pub fn episode_file_name(episode_id: &str) -> String {
    format!("{}.{EPISODE_EXTENSION}", episode_id.replace('/', "__"))
}
