//! The plug-in point for policies: anything that maps an [`Observation`] to a [`Command`] can
//! drive the simulated robot — the expert, a NaviBridger checkpoint in the worker's evaluation,
//! or a scripted test controller.

use crate::geometry::Pose2;
use crate::robot::Command;

/// What a controller sees at one control tick.
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    /// The camera frame, RGB8 row-major HWC, `width * height * 3` bytes; empty when the
    /// controller reported `needs_images() == false` and frames are not being recorded.
    pub image: &'a [u8],
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// Odometry (x, y, yaw) in the world frame; exact in simulation.
    pub odometry: Pose2,
    /// Seconds since the episode started.
    pub time_s: f64,
    /// Control step index (0-based).
    pub step: u64,
    /// True while the body is in contact with something (a bumper signal).
    pub bumper: bool,
}

/// A closed-loop policy.
pub trait Controller {
    /// Whether `act` needs camera frames. Returning `false` lets the runner skip rendering, which
    /// makes expert-only rollouts (planning checks, metric sweeps) much cheaper.
    fn needs_images(&self) -> bool {
        true
    }

    /// The command for this tick; the runner clips it to the robot's limits.
    fn act(&mut self, obs: &Observation<'_>) -> Command;
}

impl<C: Controller + ?Sized> Controller for &mut C {
    fn needs_images(&self) -> bool {
        (**self).needs_images()
    }

    fn act(&mut self, obs: &Observation<'_>) -> Command {
        (**self).act(obs)
    }
}
