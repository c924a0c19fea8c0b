//! What an episode leaves behind: per control step the pose the command was issued at, the
//! command, the time and whether a collision started — and optionally the camera frame. With
//! frames this is a demonstration episode (image, odometry, command, timestamp per step) ready
//! for the dataset crate to write as MCAP.

use serde::{Deserialize, Serialize};

use crate::geometry::{Point, Pose2};
use crate::robot::Command;

/// One control step.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryStep {
    /// Seconds since the episode started, at which the observation was taken.
    pub time_s: f64,
    /// Odometry when the command was issued.
    pub pose: Pose2,
    /// The (clipped) command that was executed for one control period.
    pub command: Command,
    /// Whether a collision event started during this step.
    pub collision: bool,
}

/// Frames recorded alongside the steps: frame `i` is the observation of step `i`.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Frames {
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// Concatenated RGB8 HWC frames.
    pub data: Vec<u8>,
}

impl Frames {
    /// Bytes per frame.
    pub fn frame_len(&self) -> usize {
        self.width as usize * self.height as usize * 3
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.data.len().checked_div(self.frame_len()).unwrap_or(0)
    }

    /// Whether there are no frames.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Frame `i`.
    pub fn get(&self, i: usize) -> Option<&[u8]> {
        let n = self.frame_len();
        self.data.get(i * n..(i + 1) * n)
    }
}

/// A driven episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Trajectory {
    /// Control steps in order.
    pub steps: Vec<TrajectoryStep>,
    /// Pose after the last step.
    pub final_pose: Pose2,
    /// Camera frames per step, when recording was requested (not serialised: frames go to the
    /// dataset crate's episode files, not JSON).
    #[serde(skip)]
    pub frames: Option<Frames>,
}

impl Trajectory {
    /// Every visited position, the final one included (for pictures and path length).
    pub fn points(&self) -> Vec<Point> {
        self.steps.iter().map(|s| s.pose.point()).chain(std::iter::once(self.final_pose.point())).collect()
    }

    /// Positions where collision events started (the pose at the start of that step).
    pub fn collision_points(&self) -> Vec<Point> {
        self.steps.iter().filter(|s| s.collision).map(|s| s.pose.point()).collect()
    }
}
