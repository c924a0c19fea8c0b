//! The environment adapter: the one trait a robot (or a simulator) implements so the agent can
//! drive it. The agent's control loop calls it in this order, once per episode:
//!
//! ```text
//! begin() ─► Some(EpisodeStart)        topological map (images + ids), world/map id, goal
//!   loop:  observe() ─► Observation    RGB frame + odometry, or `done` (the environment ended it)
//!          apply(command) ─► Applied   what the base actually executed (an operator may override)
//! end(reason) ─► EpisodeOutcome        goal reached, collisions, path length, termination
//! ```
//!
//! A real-robot adapter maps these onto its stack: `begin` waits (briefly: return `Ok(None)` to
//! be asked again) for a mission with a recorded topological map, `observe` returns the newest
//! camera frame and wheel/visual odometry, `apply` publishes the twist and reports whether a
//! teleoperator's joystick overrode it (those ticks are recorded as interventions, the data
//! HG-DAgger-style fine-tuning learns from) and whether the bumper fired, and `end` reports what
//! the mission system knows about the outcome. The adapter must not block for long in any call:
//! the control loop owns the tick deadline and measures every inference against it.
//!
//! Frames are RGB8, row-major HWC, at the camera's resolution; the agent crops and resizes them
//! to the model's input exactly like training frames (see [`crate::frames`]). Map images use the
//! same convention.

use std::collections::BTreeMap;

use navifleet_dataset::ControlSource;
use navifleet_policy::navigate::VelocityCommand;

use crate::error::Result;

/// One node of a topological map.
#[derive(Debug, Clone, PartialEq)]
pub struct MapNode {
    /// The node's id in the environment's map (recorded for provenance).
    pub id: u32,
    /// RGB8 HWC image, `width × height` of the [`EpisodeStart`].
    pub image: Vec<u8>,
}

/// What an episode is: where the robot is and the map it follows to its goal.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeStart {
    /// Identifies the topological map (route) driven: recorded as the episode's `world_id`.
    pub map_id: String,
    /// The world (building, site, simulator world) the map lives in.
    pub world_id: String,
    /// Map images from start to goal.
    pub nodes: Vec<MapNode>,
    /// Width of the map images in pixels.
    pub width: u32,
    /// Height of the map images in pixels.
    pub height: u32,
    /// Index into `nodes` of the goal; nodes after it are not used (the navigator's goal is the
    /// last node it is given).
    pub goal_node: usize,
    /// Where the goal is in the odometry frame, when the environment knows it.
    pub goal_position: Option<[f64; 2]>,
    /// Provenance for the episode file (`extra.<key>`): scene, seeds, task, site, ...
    pub extra: BTreeMap<String, String>,
}

/// Planar odometry in the environment's odom frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Odometry {
    /// x in metres.
    pub x: f64,
    /// y in metres.
    pub y: f64,
    /// Heading in radians, counter-clockwise from +x.
    pub yaw: f64,
}

/// Why the environment ended the episode on its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Termination {
    /// The robot is at the goal.
    GoalReached,
    /// The time limit passed.
    Timeout,
    /// The robot made no progress for too long.
    Stuck,
    /// The mission was cancelled (operator, mission system).
    Cancelled,
    /// The environment ended the episode as failed for its own reason (an outside simulator's
    /// `terminated` without success).
    Failed,
}

impl Termination {
    /// The snake_case name recorded in episode files.
    pub fn name(self) -> &'static str {
        match self {
            Termination::GoalReached => "goal_reached",
            Termination::Timeout => "timeout",
            Termination::Stuck => "stuck",
            Termination::Cancelled => "cancelled",
            Termination::Failed => "failed",
        }
    }
}

/// One control tick's sensor data.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// The camera frame, RGB8 HWC, `width × height × 3` bytes (may be empty when `done`).
    pub frame: &'a [u8],
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// Odometry at the frame's time.
    pub odometry: Odometry,
    /// Seconds since the episode began (monotonic).
    pub time_s: f64,
    /// The environment ended the episode before this tick; no command is applied.
    pub done: Option<Termination>,
}

/// What the base executed on a tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Applied {
    /// The command executed (the agent's, or an operator's / expert's when they took over).
    pub command: VelocityCommand,
    /// Who commanded the robot.
    pub source: ControlSource,
    /// The body touched something during the tick.
    pub collided: bool,
}

/// Why the agent ends an episode.
#[derive(Debug, Clone, PartialEq)]
pub enum EndReason {
    /// The environment said so in an [`Observation`].
    Environment(Termination),
    /// The navigator localised at the goal node and stopped the robot.
    PolicyAtGoal,
    /// The agent's step cap (`control.max_steps`) was reached.
    StepCap,
    /// The agent is shutting down (SIGINT/SIGTERM): recorded as interrupted, never a success.
    Interrupted,
    /// No checkpoint can drive any more (the active one was rejected and none is left).
    NoCheckpoint,
    /// The environment failed mid-episode.
    Error(String),
}

impl EndReason {
    /// The termination name recorded in episode files.
    pub fn name(&self) -> &'static str {
        match self {
            EndReason::Environment(t) => t.name(),
            EndReason::PolicyAtGoal => "policy_at_goal",
            EndReason::StepCap => "step_cap",
            EndReason::Interrupted => "interrupted",
            EndReason::NoCheckpoint => "no_checkpoint",
            EndReason::Error(_) => "error",
        }
    }
}

/// How an episode went, as far as the environment knows.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeOutcome {
    /// The goal was reached (always false for [`EndReason::Interrupted`]).
    pub success: bool,
    /// Collision events.
    pub collisions: u32,
    /// Distance driven, metres.
    pub path_length_m: f64,
    /// Termination name (see [`EndReason::name`]).
    pub termination: String,
    /// More provenance for the episode file, known only at the end.
    pub extra: BTreeMap<String, String>,
}

/// Static facts about an environment, for provenance and pacing.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvInfo {
    /// Adapter name and version, e.g. `navifleet-sim`.
    pub name: String,
    /// Metres per step at the robot's nominal speed: what the episode file records as
    /// `metric_waypoint_spacing` (actions are normalised by it in training).
    pub metric_waypoint_spacing_m: f64,
    /// Ticks per second the episode is recorded at.
    pub control_rate_hz: f64,
    /// Pace ticks by the wall clock at the control rate (a robot, a live demo); false runs them
    /// back to back (a simulator in tests).
    pub realtime: bool,
}

/// A robot or simulator the agent drives (see the module docs for the call order).
pub trait Environment: Send {
    /// What the agent records about this environment.
    fn info(&self) -> EnvInfo;

    /// The next episode, or `Ok(None)` if none is ready yet (the agent asks again after one
    /// control period, so shutdown is never held up).
    fn begin(&mut self) -> Result<Option<EpisodeStart>>;

    /// The newest frame and odometry of the running episode.
    fn observe(&mut self) -> Result<Observation<'_>>;

    /// Executes `command` for one control period and reports what was actually done.
    fn apply(&mut self, command: VelocityCommand) -> Result<Applied>;

    /// Executes one tick's decision: `command`, and the followed waypoint (metres, robot frame)
    /// it was computed from, `None` when the robot is to stop (no inference this tick, an
    /// overrun, a rejected checkpoint). The control loop calls this; the default executes
    /// `command` with [`apply`](Self::apply). An environment whose robot tracks waypoints with
    /// its own controller (an outside simulator with `action = "waypoint"`) overrides it.
    fn apply_decision(&mut self, command: VelocityCommand, waypoint: Option<[f64; 2]>) -> Result<Applied> {
        let _ = waypoint;
        self.apply(command)
    }

    /// Ends the running episode (stopping the robot) and reports its outcome.
    fn end(&mut self, reason: &EndReason) -> Result<EpisodeOutcome>;
}
