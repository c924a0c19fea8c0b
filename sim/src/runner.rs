//! The closed loop: render → controller → clip → integrate with collisions → record → check
//! termination, at the robot's control rate. One [`EpisodeRunner`] can run many episodes; it
//! owns the renderer and one frame buffer, so the per-step loop does not allocate (except the
//! trajectory it records).

use serde::{Deserialize, Serialize};

use crate::controller::{Controller, Observation};
use crate::error::{Result, check_range};
use crate::geometry::{Point, Pose2, dist};
use crate::metrics::{EpisodeMetrics, Termination};
use crate::render::{CameraConfig, Renderer};
use crate::robot::{Robot, RobotConfig};
use crate::scene::Scene;
use crate::trajectory::{Frames, Trajectory, TrajectoryStep};

/// Termination and recording settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunnerConfig {
    /// Window over which the robot must make progress, in seconds (default 30).
    pub stuck_window_s: f64,
    /// Smallest displacement over the window not to count as stuck, in metres (default 0.3).
    pub stuck_min_progress_m: f64,
    /// Keep every observation frame in the trajectory (default false; demonstrations set it).
    pub record_frames: bool,
}

impl Default for RunnerConfig {
    fn default() -> Self {
        RunnerConfig { stuck_window_s: 30.0, stuck_min_progress_m: 0.3, record_frames: false }
    }
}

impl RunnerConfig {
    /// Checks ranges; `prefix` is prepended to field names.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        check_range(&format!("{prefix}.stuck_window_s"), self.stuck_window_s, 1.0, 3600.0)?;
        check_range(&format!("{prefix}.stuck_min_progress_m"), self.stuck_min_progress_m, 0.0, 100.0)
    }
}

/// Where an episode starts and what counts as arriving.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeSetup {
    /// Start pose.
    pub start: Pose2,
    /// Goal position.
    pub goal: Point,
    /// Success radius around the goal, metres.
    pub goal_radius_m: f64,
    /// Time limit, seconds.
    pub time_limit_s: f64,
}

/// Metrics plus the recorded trajectory.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeResult {
    /// Outcome.
    pub metrics: EpisodeMetrics,
    /// What was driven.
    pub trajectory: Trajectory,
}

/// Runs episodes for one robot and camera configuration.
#[derive(Clone, Debug)]
pub struct EpisodeRunner {
    robot: RobotConfig,
    cfg: RunnerConfig,
    renderer: Renderer,
    frame: Vec<u8>,
}

impl EpisodeRunner {
    /// Validates the configs and allocates the renderer and frame buffer.
    pub fn new(robot: &RobotConfig, camera: &CameraConfig, cfg: &RunnerConfig) -> Result<EpisodeRunner> {
        robot.validate("robot")?;
        cfg.validate("runner")?;
        Ok(EpisodeRunner {
            robot: robot.clone(),
            cfg: cfg.clone(),
            renderer: Renderer::new(camera)?,
            frame: vec![0; camera.frame_len()],
        })
    }

    /// The renderer (e.g. to draw extra frames with the same camera).
    pub fn renderer_mut(&mut self) -> &mut Renderer {
        &mut self.renderer
    }

    /// Drives `controller` in `scene` from `setup.start` until it reaches the goal, runs out of
    /// time or gets stuck. Fails only if the start pose is not free.
    pub fn run(
        &mut self,
        scene: &Scene,
        setup: &EpisodeSetup,
        controller: &mut dyn Controller,
    ) -> Result<EpisodeResult> {
        let mut robot = Robot::new(scene, &self.robot, setup.start)?;
        let dt = self.robot.dt();
        let render = controller.needs_images() || self.cfg.record_frames;
        let cam = self.renderer.camera().clone();
        let mut frames =
            self.cfg.record_frames.then(|| Frames { width: cam.width, height: cam.height, data: Vec::new() });
        let window = (self.cfg.stuck_window_s / dt).ceil() as usize;
        let mut steps: Vec<TrajectoryStep> = Vec::new();
        let termination = loop {
            let t = steps.len() as f64 * dt;
            if dist(robot.pose.point(), setup.goal) <= setup.goal_radius_m {
                break Termination::GoalReached;
            }
            if t >= setup.time_limit_s - 1e-9 {
                break Termination::Timeout;
            }
            if steps.len() >= window
                && dist(robot.pose.point(), steps[steps.len() - window].pose.point()) < self.cfg.stuck_min_progress_m
            {
                break Termination::Stuck;
            }
            if render {
                self.renderer.render_into(scene, robot.pose, &mut self.frame)?;
            }
            let obs = Observation {
                image: if render { &self.frame } else { &[] },
                width: cam.width,
                height: cam.height,
                odometry: robot.pose,
                time_s: t,
                step: steps.len() as u64,
                bumper: robot.in_contact,
            };
            let command = self.robot.clip(controller.act(&obs));
            if let Some(f) = frames.as_mut() {
                f.data.extend_from_slice(&self.frame);
            }
            let pose = robot.pose;
            let report = robot.step(scene, &self.robot, command);
            steps.push(TrajectoryStep { time_s: t, pose, command, collision: report.collided });
        };
        let metrics = EpisodeMetrics {
            success: termination == Termination::GoalReached,
            termination,
            collisions: robot.collisions,
            path_length_m: robot.odometer_m,
            time_s: steps.len() as f64 * dt,
            steps: steps.len() as u64,
            final_goal_distance_m: dist(robot.pose.point(), setup.goal),
        };
        Ok(EpisodeResult { metrics, trajectory: Trajectory { steps, final_pose: robot.pose, frames } })
    }
}
