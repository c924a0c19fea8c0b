//! What one control tick of an episode holds: the step handed to the writer and the frame
//! a reader gives back.

use serde::{Deserialize, Serialize};

/// Planar odometry of the robot base in the odom frame.
///
/// Sample construction only needs x, y and yaw; the velocities are kept because fleet
/// episodes are also used to diagnose controllers.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Odom {
    /// Position x in metres (odom frame).
    pub x: f64,
    /// Position y in metres (odom frame).
    pub y: f64,
    /// Heading in radians, counter-clockwise from +x (ROS convention, GNM's `quat_to_yaw`).
    pub yaw: f64,
    /// Forward velocity in m/s (child frame). 0 when the source does not know it.
    pub linear_x: f64,
    /// Yaw rate in rad/s. 0 when the source does not know it.
    pub angular_z: f64,
}

/// The velocity command sent to the base on this tick (`geometry_msgs/Twist`, planar part).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Cmd {
    /// Forward velocity command in m/s.
    pub linear_x: f64,
    /// Yaw-rate command in rad/s.
    pub angular_z: f64,
}

/// Who commanded the robot on a tick; stored as `uint8 source` in `PolicyStep`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum ControlSource {
    /// The navifleet policy (`SOURCE_POLICY = 0`).
    #[default]
    Policy,
    /// A human operator (`SOURCE_OPERATOR = 1`).
    Operator,
    /// A scripted expert, e.g. the simulator's planner (`SOURCE_EXPERT = 2`).
    Expert,
}

impl ControlSource {
    /// The wire value of the `source` field.
    pub fn as_u8(self) -> u8 {
        match self {
            ControlSource::Policy => 0,
            ControlSource::Operator => 1,
            ControlSource::Expert => 2,
        }
    }

    /// Parses the wire value; unknown values are rejected so a newer writer is noticed.
    pub fn from_u8(v: u8) -> Option<Self> {
        match v {
            0 => Some(ControlSource::Policy),
            1 => Some(ControlSource::Operator),
            2 => Some(ControlSource::Expert),
            _ => None,
        }
    }
}

/// What the policy produced on a tick, and whether someone overrode it.
///
/// Fine-tuning selects intervention ticks and compares them with the policy's waypoints.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PolicyOutput {
    /// Content id of the checkpoint that ran (empty when none).
    pub checkpoint_id: String,
    /// Predicted waypoints (x, y) in metres in the robot frame (+x forward, +y left).
    pub waypoints: Vec<[f32; 2]>,
    /// Camera frame to waypoints, milliseconds.
    pub latency_ms: f32,
    /// True when an operator or expert overrode the policy on this tick.
    pub intervention: bool,
    /// Who actually commanded the robot.
    pub source: ControlSource,
}

/// One tick handed to [`crate::EpisodeWriter::add_step`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct EpisodeStep {
    /// Time of the tick in nanoseconds since the Unix epoch (or since the episode start for
    /// synthetic sources); strictly increasing within an episode.
    pub stamp_ns: u64,
    /// The camera frame as a baseline JPEG.
    pub jpeg: Vec<u8>,
    /// Odometry at `stamp_ns`.
    pub odom: Odom,
    /// The command sent on this tick, where known.
    pub cmd: Option<Cmd>,
    /// The policy's output on this tick, where a policy ran.
    pub policy: Option<PolicyOutput>,
}

/// One tick read back by [`crate::EpisodeReader`]; the JPEG is fetched on demand.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frame {
    /// Time of the tick in nanoseconds (the MCAP log time and the header stamp).
    pub stamp_ns: u64,
    /// Odometry at `stamp_ns`.
    pub odom: Odom,
    /// The command sent on this tick, where recorded.
    pub cmd: Option<Cmd>,
    /// The policy's output on this tick, where recorded.
    pub policy: Option<PolicyOutput>,
    /// Size of the JPEG payload in bytes (lets callers budget before fetching it).
    pub jpeg_len: usize,
}
