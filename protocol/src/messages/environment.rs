//! The environment protocol: an outside simulator (or any environment server) that the agent's
//! fleet collection and the workers' distributed evaluation drive over Zenoh queries
//! (`env/<env>/reset`, `env/<env>/act`; docs/environment-protocol.md).
//!
//! ```text
//! client                                   environment server
//!   EnvReset { episode, task }       ──►   reset the environment for the task
//!                                    ◄──   EnvStarted { map, goal, first observation, ... }
//!   EnvAct { episode, step: 1, action } ─► one control period
//!                                    ◄──   EnvStep { observation, collided, success, done, info }
//!   EnvAct { episode, step: 2, ... } ...
//! ```
//!
//! Either request may instead be answered with an [`EnvRefusal`]. The messages are deliberately
//! plain (no maps, no nested options beyond one level) so that a codec in another language is
//! small and exact: the repository's Python package (`clients/python/`) writes and reads them
//! with a hand-written bincode-2 codec, checked against golden bytes this crate produces.
//!
//! Retries are safe: the client chooses the `episode` nonce and numbers its steps, so a server
//! that receives a request again (its reply was lost) answers it again without stepping twice.

use serde::{Deserialize, Serialize};

use super::eval::MAX_NAME_LEN;
use super::{check_len, invalid};
use crate::error::Result;
use crate::kind::{Kind, Validate};

/// Largest width or height of an environment image, pixels.
pub const MAX_ENV_IMAGE_SIDE: u32 = 4096;
/// Most nodes of a topological map in an [`EnvStarted`].
pub const MAX_ENV_MAP_NODES: usize = 1024;
/// Most `info` entries in one reply.
pub const MAX_ENV_INFO: usize = 32;
/// Longest `info` key.
pub const MAX_ENV_INFO_KEY: usize = 64;
/// Longest refusal message.
pub const MAX_ENV_MESSAGE: usize = super::data::MAX_TEXT_LEN;

/// What the client asks the environment to set up: the same four coordinates as an evaluation
/// episode (`EvalEpisodeSpec`), free text to the protocol; a server maps them onto its own
/// worlds and tasks (the Python package passes them to `gymnasium.Env.reset` as `seed` and
/// `options`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EnvTask {
    /// Scene or world family, e.g. `indoor`.
    pub scene: String,
    /// Seed of the world generator (or the world's number).
    pub world_seed: u64,
    /// Task family, e.g. `basic`.
    pub task: String,
    /// Task seed: start, goal and route within the world.
    pub seed: u64,
}

/// Query payload on `env/<env>/reset`: start an episode of `task`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EnvReset {
    /// Chosen by the client, non-zero, new per episode; every step of the episode repeats it. A
    /// reset with the episode the server is already running is answered again, not re-run.
    pub episode: u64,
    /// What to set up.
    pub task: EnvTask,
}

/// How an [`EnvImage`]'s bytes are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageEncoding {
    /// Raw RGB, 8 bits per channel, row-major HWC: exactly `width × height × 3` bytes.
    Rgb8,
    /// A baseline JPEG whose decoded size must be `width × height`.
    Jpeg,
}

/// A camera frame or map image.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EnvImage {
    /// Byte layout.
    pub encoding: ImageEncoding,
    /// Pixels, 1..=[`MAX_ENV_IMAGE_SIDE`].
    pub width: u32,
    /// Pixels, 1..=[`MAX_ENV_IMAGE_SIDE`].
    pub height: u32,
    /// The pixels (RGB8) or the JPEG file.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// A planar pose in the environment's odometry frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EnvPose {
    /// Metres.
    pub x: f64,
    /// Metres.
    pub y: f64,
    /// Radians, counter-clockwise from +x.
    pub yaw: f64,
}

/// What the robot senses at one instant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvObservation {
    /// The camera frame.
    pub image: EnvImage,
    /// Odometry at the frame's time.
    pub pose: EnvPose,
    /// Seconds since the episode began (simulated time for a simulator).
    pub time_s: f64,
}

/// One node of the topological map, start to goal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvMapNode {
    /// What the camera saw at the node.
    pub image: EnvImage,
    /// Where the node is in the odometry frame, when the environment knows it (evaluation then
    /// measures the localisation error and can run the true-localisation oracle).
    pub position: Option<[f64; 2]>,
}

/// Which action the environment's robot takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnvActionKind {
    /// A velocity command (v, ω) held for one control period.
    #[default]
    Velocity,
    /// The followed waypoint in the robot frame; the environment's own controller tracks it.
    Waypoint,
}

impl EnvActionKind {
    /// The name in configs (`velocity`, `waypoint`).
    pub fn name(self) -> &'static str {
        match self {
            EnvActionKind::Velocity => "velocity",
            EnvActionKind::Waypoint => "waypoint",
        }
    }
}

/// A free-form key/value the environment reports (recorded as provenance).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EnvInfoEntry {
    /// 1..=[`MAX_ENV_INFO_KEY`] bytes.
    pub key: String,
    /// At most [`MAX_NAME_LEN`] bytes.
    pub value: String,
}

/// The reply to an [`EnvReset`]: the episode is running.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvStarted {
    /// The reset's `episode`, echoed.
    pub episode: u64,
    /// Names the route (recorded as the episode's `world_id`).
    pub map_id: String,
    /// The world the route is in.
    pub world_id: String,
    /// The action the environment takes.
    pub action: EnvActionKind,
    /// Control periods per second: each `act` advances the environment by one period.
    pub control_rate_hz: f64,
    /// The robot's top forward speed, m/s (with the rate it sets the waypoint scale max_v / rate).
    pub max_v: f64,
    /// The robot's top turn rate, rad/s.
    pub max_w: f64,
    /// The topological map from start to goal, every image of one size.
    pub map: Vec<EnvMapNode>,
    /// Index into `map` of the goal.
    pub goal_node: u32,
    /// The goal in the odometry frame, when known.
    pub goal_position: Option<[f64; 2]>,
    /// The first observation.
    pub observation: EnvObservation,
    /// Provenance of the episode (simulator version, world file, ...).
    pub info: Vec<EnvInfoEntry>,
}

/// An action for one control period.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum EnvAction {
    /// m/s forward and rad/s counter-clockwise.
    Velocity {
        /// Forward speed, m/s.
        v: f64,
        /// Turn rate, rad/s.
        w: f64,
    },
    /// A waypoint in the robot frame, metres (x forward, y left).
    Waypoint {
        /// Forward, m.
        x: f64,
        /// Left, m.
        y: f64,
    },
}

impl EnvAction {
    /// The kind of action this is.
    pub fn kind(&self) -> EnvActionKind {
        match self {
            EnvAction::Velocity { .. } => EnvActionKind::Velocity,
            EnvAction::Waypoint { .. } => EnvActionKind::Waypoint,
        }
    }
}

/// Query payload on `env/<env>/act`: one control period of the running episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EnvAct {
    /// The episode's nonce (the [`EnvReset`]'s).
    pub episode: u64,
    /// 1, 2, 3, ... within the episode. Repeating the last step gets its reply again.
    pub step: u32,
    /// What to do.
    pub action: EnvAction,
}

/// Why the environment ended an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum EnvTermination {
    /// The robot is at the goal (gymnasium: `terminated` with `info["is_success"]`).
    GoalReached,
    /// The time limit passed (gymnasium: `truncated`).
    Timeout,
    /// The robot made no progress for too long.
    Stuck,
    /// The episode was cancelled (an operator, the simulator shutting down).
    Cancelled,
    /// The episode ended in failure for another reason (gymnasium: `terminated` without success).
    Failed,
}

impl EnvTermination {
    /// The snake_case name recorded in episode files and results.
    pub fn name(self) -> &'static str {
        match self {
            EnvTermination::GoalReached => "goal_reached",
            EnvTermination::Timeout => "timeout",
            EnvTermination::Stuck => "stuck",
            EnvTermination::Cancelled => "cancelled",
            EnvTermination::Failed => "failed",
        }
    }
}

/// The reply to an [`EnvAct`]: what the control period did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvStep {
    /// The request's `episode`, echoed.
    pub episode: u64,
    /// The request's `step`, echoed.
    pub step: u32,
    /// The observation after the period.
    pub observation: EnvObservation,
    /// The robot touched something during the period.
    pub collided: bool,
    /// The task counts as accomplished at this step.
    pub success: bool,
    /// Set when the episode is over: no more `act` is answered for it.
    pub done: Option<EnvTermination>,
    /// Anything else the environment reports.
    pub info: Vec<EnvInfoEntry>,
}

/// Why a server refused a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum EnvErrorKind {
    /// The payload did not decode (wrong kind, another protocol version, broken invariants).
    BadRequest,
    /// An `act` for an episode that is not running, or a step out of order.
    NotRunning,
    /// The task cannot be set up in this environment.
    BadTask,
    /// The environment itself failed (an exception in the simulator).
    Failed,
}

/// A refusal, in place of [`EnvStarted`] or [`EnvStep`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EnvRefusal {
    /// The request's `episode` (0 when the request did not decode).
    pub episode: u64,
    /// What went wrong.
    pub kind: EnvErrorKind,
    /// For the client's error message, at most [`MAX_ENV_MESSAGE`] bytes.
    pub message: String,
}

fn check_finite(kind: Kind, field: &str, values: &[f64]) -> Result<()> {
    if values.iter().all(|v| v.is_finite()) { Ok(()) } else { Err(invalid(kind, field, "must be finite")) }
}

impl EnvImage {
    /// The image's invariants, reported as `field` of `kind`.
    pub fn check(&self, kind: Kind, field: &str) -> Result<()> {
        let side = 1..=MAX_ENV_IMAGE_SIDE;
        if !side.contains(&self.width) || !side.contains(&self.height) {
            let reason = format!("is {}x{}, each side must be 1..={MAX_ENV_IMAGE_SIDE}", self.width, self.height);
            return Err(invalid(kind, field, reason));
        }
        let raw = self.width as usize * self.height as usize * 3;
        match self.encoding {
            ImageEncoding::Rgb8 if self.data.len() != raw => Err(invalid(
                kind,
                format!("{field}.data"),
                format!("has {} bytes, {}x{} RGB8 is {raw}", self.data.len(), self.width, self.height),
            )),
            ImageEncoding::Jpeg if self.data.len() < 3 || self.data[..3] != [0xFF, 0xD8, 0xFF] => {
                Err(invalid(kind, format!("{field}.data"), "is not a JPEG (no start-of-image marker)"))
            }
            _ => Ok(()),
        }
    }
}

impl EnvObservation {
    fn check(&self, kind: Kind) -> Result<()> {
        self.image.check(kind, "observation.image")?;
        check_finite(kind, "observation.pose", &[self.pose.x, self.pose.y, self.pose.yaw])?;
        if !(self.time_s.is_finite() && self.time_s >= 0.0) {
            return Err(invalid(kind, "observation.time_s", "must be finite and non-negative"));
        }
        Ok(())
    }
}

fn check_info(kind: Kind, info: &[EnvInfoEntry]) -> Result<()> {
    if info.len() > MAX_ENV_INFO {
        return Err(invalid(kind, "info", format!("has {} entries, at most {MAX_ENV_INFO}", info.len())));
    }
    for (i, e) in info.iter().enumerate() {
        if e.key.is_empty() {
            return Err(invalid(kind, format!("info[{i}].key"), "is empty"));
        }
        check_len(kind, &format!("info[{i}].key"), &e.key, MAX_ENV_INFO_KEY)?;
        check_len(kind, &format!("info[{i}].value"), &e.value, MAX_NAME_LEN)?;
    }
    Ok(())
}

impl Validate for EnvReset {
    fn validate(&self) -> Result<()> {
        if self.episode == 0 {
            return Err(invalid(Kind::EnvReset, "episode", "must be non-zero"));
        }
        check_len(Kind::EnvReset, "task.scene", &self.task.scene, MAX_NAME_LEN)?;
        check_len(Kind::EnvReset, "task.task", &self.task.task, MAX_NAME_LEN)
    }
}

impl Validate for EnvStarted {
    fn validate(&self) -> Result<()> {
        let k = Kind::EnvStarted;
        check_len(k, "map_id", &self.map_id, MAX_NAME_LEN)?;
        check_len(k, "world_id", &self.world_id, MAX_NAME_LEN)?;
        for (field, v) in [("control_rate_hz", self.control_rate_hz), ("max_v", self.max_v), ("max_w", self.max_w)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(k, field, format!("is {v}, must be finite and positive")));
            }
        }
        if self.map.is_empty() || self.map.len() > MAX_ENV_MAP_NODES {
            return Err(invalid(k, "map", format!("has {} nodes, must be 1..={MAX_ENV_MAP_NODES}", self.map.len())));
        }
        let (w, h) = (self.map[0].image.width, self.map[0].image.height);
        for (i, node) in self.map.iter().enumerate() {
            node.image.check(k, &format!("map[{i}].image"))?;
            if (node.image.width, node.image.height) != (w, h) {
                let reason = format!("is {}x{}, node 0 is {w}x{h}", node.image.width, node.image.height);
                return Err(invalid(k, format!("map[{i}].image"), reason));
            }
            check_finite(k, &format!("map[{i}].position"), &node.position.unwrap_or_default())?;
        }
        if self.goal_node as usize >= self.map.len() {
            return Err(invalid(
                k,
                "goal_node",
                format!("{} is past the map's {} nodes", self.goal_node, self.map.len()),
            ));
        }
        check_finite(k, "goal_position", &self.goal_position.unwrap_or_default())?;
        self.observation.check(k)?;
        check_info(k, &self.info)
    }
}

impl Validate for EnvAct {
    fn validate(&self) -> Result<()> {
        if self.episode == 0 {
            return Err(invalid(Kind::EnvAct, "episode", "must be non-zero"));
        }
        if self.step == 0 {
            return Err(invalid(Kind::EnvAct, "step", "counts from 1"));
        }
        let values = match self.action {
            EnvAction::Velocity { v, w } => [v, w],
            EnvAction::Waypoint { x, y } => [x, y],
        };
        check_finite(Kind::EnvAct, "action", &values)
    }
}

impl Validate for EnvStep {
    fn validate(&self) -> Result<()> {
        self.observation.check(Kind::EnvStep)?;
        check_info(Kind::EnvStep, &self.info)
    }
}

impl Validate for EnvRefusal {
    fn validate(&self) -> Result<()> {
        check_len(Kind::EnvRefusal, "message", &self.message, MAX_ENV_MESSAGE)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::envelope::{decode, encode};

    fn image(w: u32, h: u32) -> EnvImage {
        EnvImage { encoding: ImageEncoding::Rgb8, width: w, height: h, data: vec![7; (w * h * 3) as usize] }
    }

    fn observation() -> EnvObservation {
        EnvObservation { image: image(4, 3), pose: EnvPose { x: 1.0, y: -2.0, yaw: 0.5 }, time_s: 0.25 }
    }

    pub(crate) fn started() -> EnvStarted {
        EnvStarted {
            episode: 9,
            map_id: "corridor-t1".into(),
            world_id: "corridor".into(),
            action: EnvActionKind::Velocity,
            control_rate_hz: 4.0,
            max_v: 0.3,
            max_w: 0.4,
            map: vec![EnvMapNode { image: image(4, 3), position: Some([0.0, 0.0]) }; 3],
            goal_node: 2,
            goal_position: Some([2.0, 0.0]),
            observation: observation(),
            info: vec![EnvInfoEntry { key: "sim".into(), value: "corridor 1.0".into() }],
        }
    }

    #[test]
    fn messages_round_trip() {
        let s = started();
        assert_eq!(decode::<EnvStarted>(&encode(&s).unwrap()).unwrap(), s);
        let act = EnvAct { episode: 9, step: 1, action: EnvAction::Waypoint { x: 0.1, y: -0.05 } };
        assert_eq!(decode::<EnvAct>(&encode(&act).unwrap()).unwrap(), act);
        assert_eq!(act.action.kind(), EnvActionKind::Waypoint);
        let step = EnvStep {
            episode: 9,
            step: 1,
            observation: observation(),
            collided: true,
            success: false,
            done: Some(EnvTermination::Timeout),
            info: vec![],
        };
        assert_eq!(decode::<EnvStep>(&encode(&step).unwrap()).unwrap(), step);
    }

    #[test]
    fn bad_shapes_and_values_are_refused_with_the_field() {
        type Change = fn(&mut EnvStarted);
        let cases: [(Change, &str); 9] = [
            (|s| s.map.clear(), "map"),
            (|s| s.goal_node = 3, "goal_node"),
            (|s| s.control_rate_hz = 0.0, "control_rate_hz"),
            (|s| s.max_v = f64::NAN, "max_v"),
            (|s| s.map[1].image = image(5, 3), "map[1].image"),
            (|s| s.map[2].image.data.pop().map(drop).unwrap_or(()), "map[2].image.data"),
            (|s| s.observation.pose.yaw = f64::INFINITY, "observation.pose"),
            (|s| s.observation.image.width = MAX_ENV_IMAGE_SIDE + 1, "observation.image"),
            (|s| s.info[0].key.clear(), "info[0].key"),
        ];
        for (change, field) in cases {
            let mut s = started();
            change(&mut s);
            let e = encode(&s).unwrap_err().to_string();
            assert!(e.contains(&format!("`{field}`")), "{field}: {e}");
        }
        let jpeg = EnvImage { encoding: ImageEncoding::Jpeg, width: 4, height: 3, data: vec![0x89, b'P', b'N'] };
        assert!(jpeg.check(Kind::EnvStep, "image").is_err());
        let act = EnvAct { episode: 1, step: 0, action: EnvAction::Velocity { v: 0.0, w: 0.0 } };
        assert!(encode(&act).unwrap_err().to_string().contains("`step`"));
        let reset =
            EnvReset { episode: 0, task: EnvTask { scene: "s".into(), world_seed: 0, task: "t".into(), seed: 0 } };
        assert!(encode(&reset).is_err());
    }
}
