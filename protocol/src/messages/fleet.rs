//! The fleet: desired state per robot, robot status, and durable episode upload (filled in by
//! the rollout and agent issues).
//!
//! Episode upload is at-least-once from the agent (offer until acked) and exactly-once at the
//! trainer (dedup by robot, episode id and sha256).

use serde::{Deserialize, Serialize};

use super::{check_len, invalid};
use crate::error::Result;
use crate::ids::{CheckpointId, EpisodeId, RobotId, RolloutId};
use crate::kind::{Kind, Validate};

/// Largest episode upload chunk.
pub const MAX_EPISODE_CHUNK: u32 = 16 << 20;
/// Most groups a robot may belong to.
pub const MAX_ROBOT_GROUPS: usize = 32;
/// Longest group name (ASCII letters, digits, `_-.`).
pub const MAX_GROUP_LEN: usize = 64;

/// Whether `name` is a valid robot group name: 1..=[`MAX_GROUP_LEN`] of `[A-Za-z0-9_.-]`.
pub fn valid_group_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= MAX_GROUP_LEN
        && name.bytes().all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'))
}

/// Where in a staged rollout a robot's desired checkpoint comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RolloutStage {
    /// The first few robots, watched closely.
    Canary,
    /// Wave n (1, 2, ...) after the canary held.
    Wave(u32),
    /// Every robot of the group.
    Full,
    /// Back to an earlier checkpoint after a regression.
    Rollback,
}

/// When an agent may switch to a newly verified checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SwapPolicy {
    /// Between control ticks, as soon as it is verified and loaded.
    NextTick,
    /// Only when the robot is between episodes (idle).
    BetweenEpisodes,
    /// Load it as standby but do not switch until told again.
    StageOnly,
}

/// The checkpoint a robot should run (published with history per robot).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FleetDesired {
    /// The robot (also in the key).
    pub robot: RobotId,
    /// Increases with every change for this robot; an agent ignores anything older than it has.
    pub seq: u64,
    /// The checkpoint to run.
    pub checkpoint: CheckpointId,
    /// The rollout this belongs to, echoed in status so the controller attributes health.
    pub rollout: RolloutId,
    /// Stage of the rollout.
    pub stage: RolloutStage,
    /// When to switch.
    pub swap: SwapPolicy,
}

impl Validate for FleetDesired {}

/// What an agent is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum AgentState {
    /// No checkpoint loaded yet.
    Idle,
    /// Downloading the desired checkpoint.
    Fetching,
    /// Checking hashes and signature.
    Verifying,
    /// Running the active checkpoint in the control loop.
    Running,
    /// Running, but something is wrong (see `message`).
    Degraded,
    /// Stopped on an error (see `message`).
    Failed,
}

/// A robot's version and health, published periodically and on change.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FleetStatus {
    /// The robot.
    pub robot: RobotId,
    /// Groups (tags) from the agent's config: rollouts and pins address robots by group.
    pub groups: Vec<String>,
    /// Increases with every status.
    pub seq: u64,
    /// The checkpoint in the control loop.
    pub active: Option<CheckpointId>,
    /// A verified, loaded checkpoint waiting to be swapped in (the other slot).
    pub standby: Option<CheckpointId>,
    /// The `FleetDesired::seq` the agent has acted on.
    pub desired_seq: u64,
    /// The rollout of the active checkpoint, if it came from one.
    pub rollout: Option<RolloutId>,
    /// State.
    pub state: AgentState,
    /// Inference latency per control tick, median, microseconds.
    pub latency_p50_us: u32,
    /// Inference latency, 99th percentile, microseconds: a regression signal for the rollout.
    pub latency_p99_us: u32,
    /// Control ticks with the active checkpoint whose inference overran the latency budget (the
    /// robot stopped instead of acting on a stale command).
    pub overruns: u64,
    /// Episodes run with the active checkpoint.
    pub episodes: u64,
    /// Of which reached their goal.
    pub successes: u64,
    /// Collisions with the active checkpoint.
    pub collisions: u64,
    /// Operator interventions with the active checkpoint.
    pub interventions: u64,
    /// Bytes of recorded episodes not yet acknowledged (disk pressure on the robot).
    pub spool_bytes: u64,
    /// Recorded episodes not yet acknowledged.
    pub spool_episodes: u32,
    /// The last checkpoint the agent refused (bad signature or hash, failed to load, non-finite
    /// actions, health limits), with the reason in `message`: the controller rolls back on it.
    pub rejected: Option<CheckpointId>,
    /// Milliseconds since the agent started.
    pub uptime_ms: u64,
    /// Last error or warning, empty if none.
    pub message: String,
}

impl Validate for FleetStatus {
    fn validate(&self) -> Result<()> {
        if self.groups.len() > MAX_ROBOT_GROUPS {
            let reason = format!("has {} entries, at most {MAX_ROBOT_GROUPS} allowed", self.groups.len());
            return Err(invalid(Kind::FleetStatus, "groups", reason));
        }
        if let Some(g) = self.groups.iter().find(|g| !valid_group_name(g)) {
            let reason = format!("`{}` is not 1-{MAX_GROUP_LEN} of [A-Za-z0-9_.-]", g.escape_debug());
            return Err(invalid(Kind::FleetStatus, "groups", reason));
        }
        check_len(Kind::FleetStatus, "message", &self.message, super::data::MAX_TEXT_LEN)
    }
}

/// A robot has an episode ready for upload; repeated until acked.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeOffer {
    /// The robot.
    pub robot: RobotId,
    /// The episode.
    pub episode: EpisodeId,
    /// sha256 of the episode file: ingest dedups on it and verifies the reassembled file.
    #[serde(with = "serde_bytes")]
    pub sha256: [u8; 32],
    /// File size.
    pub size: u64,
    /// Bytes per chunk served at `fleet/episodes/<robot>/<episode>/chunk/<n>` (last may be shorter).
    pub chunk_size: u32,
    /// The robot reached the goal (fine-tuning mixes successes).
    pub success: bool,
    /// Operator or expert interventions in the episode (fine-tuning weights these).
    pub interventions: u32,
    /// The checkpoint that drove the episode.
    pub checkpoint: Option<CheckpointId>,
}

impl Validate for EpisodeOffer {
    fn validate(&self) -> Result<()> {
        if self.chunk_size == 0 || self.chunk_size > MAX_EPISODE_CHUNK {
            let reason = format!("is {}, must be 1..={MAX_EPISODE_CHUNK}", self.chunk_size);
            return Err(invalid(Kind::EpisodeOffer, "chunk_size", reason));
        }
        Ok(())
    }
}

/// One chunk of an offered episode (the reply to a chunk `get`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeChunk {
    /// The robot.
    pub robot: RobotId,
    /// The episode.
    pub episode: EpisodeId,
    /// The chunk index.
    pub index: u32,
    /// The bytes.
    #[serde(with = "serde_bytes")]
    pub bytes: Vec<u8>,
}

impl Validate for EpisodeChunk {
    fn validate(&self) -> Result<()> {
        if self.bytes.len() > MAX_EPISODE_CHUNK as usize {
            return Err(invalid(Kind::EpisodeChunk, "bytes", format!("{} bytes is too large", self.bytes.len())));
        }
        Ok(())
    }
}

/// The trainer has durably stored an episode; the agent may delete its copy.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeAck {
    /// The robot.
    pub robot: RobotId,
    /// The episode.
    pub episode: EpisodeId,
    /// The sha256 that was stored: an ack for other content (a re-recorded id) deletes nothing.
    #[serde(with = "serde_bytes")]
    pub sha256: [u8; 32],
}

impl Validate for EpisodeAck {}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(groups: &[&str]) -> FleetStatus {
        FleetStatus {
            robot: RobotId::new("r1").unwrap(),
            groups: groups.iter().map(|g| g.to_string()).collect(),
            seq: 1,
            active: None,
            standby: None,
            desired_seq: 0,
            rollout: None,
            state: AgentState::Idle,
            latency_p50_us: 0,
            latency_p99_us: 0,
            overruns: 0,
            episodes: 0,
            successes: 0,
            collisions: 0,
            interventions: 0,
            spool_bytes: 0,
            spool_episodes: 0,
            rejected: None,
            uptime_ms: 0,
            message: String::new(),
        }
    }

    #[test]
    fn group_names_are_checked() {
        status(&["canary", "site-a.floor_2"]).validate().unwrap();
        for bad in ["", "a b", "wave/1", &"x".repeat(MAX_GROUP_LEN + 1)] {
            let e = status(&[bad]).validate().unwrap_err().to_string();
            assert!(e.contains("groups"), "{bad:?}: {e}");
        }
        let many: Vec<String> = (0..=MAX_ROBOT_GROUPS).map(|i| format!("g{i}")).collect();
        let refs: Vec<&str> = many.iter().map(String::as_str).collect();
        assert!(status(&refs).validate().is_err());
    }
}
