//! The rollout daemon's answers to [`RolloutRequest`](super::RolloutRequest)s: one
//! [`RolloutReply`] per request, carrying views (snapshots for display: rollouts with their
//! stages, gate values and timeline; the fleet table; pins) or a typed refusal. Every list is
//! bounded, so a reply always fits its kind's size class or is refused at the sender.

use serde::{Deserialize, Serialize};

use super::data::MAX_TEXT_LEN;
use super::eval::EvalSummary;
use super::fleet::{AgentState, MAX_ROBOT_GROUPS, RolloutStage, valid_group_name};
use super::rollout::{Gate, GateCondition, MAX_GATE_CONDITIONS, MAX_WAVES, PinTarget};
use super::{check_len, invalid};
use crate::error::Result;
use crate::ids::{CheckpointId, RobotId, RolloutId};
use crate::kind::{Kind, Validate};

/// Events a rollout's timeline keeps (the first, "started", is always kept).
pub const MAX_TIMELINE_EVENTS: usize = 256;
/// Rollouts one reply may list.
pub const MAX_REPLY_ROLLOUTS: usize = 64;
/// Robots one reply may list (rollout stages, the fleet table, pin results).
pub const MAX_REPLY_ROBOTS: usize = 10_000;
/// Pins one reply may list.
pub const MAX_REPLY_PINS: usize = 1024;

/// Where a rollout is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RolloutPhase {
    /// Stages are being released and promoted.
    Running,
    /// Promotion stopped by the operator (rollback on failure still applies).
    Paused,
    /// Every stage passed; the checkpoint is the group's stable one.
    Completed,
    /// Robots that received the checkpoint got their stable one back.
    RolledBack,
}

impl RolloutPhase {
    /// Whether the rollout still owns its robots (running or paused).
    pub fn is_active(self) -> bool {
        matches!(self, RolloutPhase::Running | RolloutPhase::Paused)
    }
}

/// Where one stage of a rollout is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum StageState {
    /// Not released yet: its robots keep their stable checkpoint.
    Pending,
    /// Released: its robots were sent the checkpoint; waiting for versions and the gate.
    Active,
    /// Passed its gate.
    Promoted,
    /// Its robots were sent their stable checkpoint back.
    RolledBack,
}

/// One stage for display.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageView {
    /// Canary, Wave(n) or Full.
    pub stage: RolloutStage,
    /// Cumulative share of the group reached by the end of this stage, percent.
    pub percent: u8,
    /// The robots this stage adds.
    pub robots: Vec<RobotId>,
    /// Where it is.
    pub state: StageState,
    /// Of `robots`, how many report the checkpoint as active.
    pub ready: u32,
    /// Episodes `robots` ran with the checkpoint.
    pub episodes: u64,
    /// When it was released, unix ms.
    pub started_at_ms: Option<u64>,
}

/// A gate condition with the values it is judged on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GateValue {
    /// The condition.
    pub condition: GateCondition,
    /// The fleet health value over the robots running the checkpoint (None: no data yet).
    pub health: Option<f64>,
    /// The evaluation's value (None: not known yet, or the evaluation does not measure it).
    pub eval: Option<f64>,
}

/// The checkpoint's evaluation, as the eval gate sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum EvalStatus {
    /// The manifest's summary (or the one the controller's evaluation recorded).
    Known(EvalSummary),
    /// An evaluation on the workers is running.
    Running,
    /// The evaluation could not be run.
    Failed(String),
}

/// One line of a rollout's timeline.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TimelineEvent {
    /// When, unix ms.
    pub at_ms: u64,
    /// What happened (stage released, promoted, gate values, rollback and why, operator actions).
    pub text: String,
}

/// A rollout for display.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutView {
    /// The rollout.
    pub id: RolloutId,
    /// The robot group.
    pub group: String,
    /// The checkpoint rolled out.
    pub checkpoint: CheckpointId,
    /// The group's stable checkpoint before this rollout.
    pub stable: Option<CheckpointId>,
    /// Where it is.
    pub phase: RolloutPhase,
    /// The stage being judged, while active.
    pub current: Option<RolloutStage>,
    /// Every stage, in order.
    pub stages: Vec<StageView>,
    /// The gate.
    pub gate: Gate,
    /// Episodes needed before a stage's gate is judged.
    pub min_episodes: u64,
    /// The gate's conditions with their current values.
    pub gate_values: Vec<GateValue>,
    /// Episodes with the checkpoint over every robot that has it.
    pub episodes: u64,
    /// The evaluation gate.
    pub eval: EvalStatus,
    /// What happened, oldest first.
    pub timeline: Vec<TimelineEvent>,
    /// Start, unix ms.
    pub started_at_ms: u64,
    /// End (completed or rolled back), unix ms.
    pub ended_at_ms: Option<u64>,
}

/// A robot for the fleet table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotView {
    /// The robot.
    pub robot: RobotId,
    /// Whether its agent's liveliness token is present.
    pub online: bool,
    /// Its groups, from its last status.
    pub groups: Vec<String>,
    /// The checkpoint in its control loop.
    pub active: Option<CheckpointId>,
    /// A loaded checkpoint waiting to be swapped in.
    pub standby: Option<CheckpointId>,
    /// Its agent's state (None: no status yet).
    pub state: Option<AgentState>,
    /// Median inference latency, µs.
    pub latency_p50_us: u32,
    /// 99th-percentile inference latency, µs.
    pub latency_p99_us: u32,
    /// Episodes with the active checkpoint.
    pub episodes: u64,
    /// Of which successful.
    pub successes: u64,
    /// Collisions with the active checkpoint.
    pub collisions: u64,
    /// Episodes recorded but not yet acknowledged.
    pub spool_episodes: u32,
    /// Their bytes.
    pub spool_bytes: u64,
    /// Last status, unix ms (None: never).
    pub last_seen_ms: Option<u64>,
    /// What the controller asks it to run.
    pub desired: Option<CheckpointId>,
    /// The stage of that request.
    pub desired_stage: Option<RolloutStage>,
    /// The rollout of that request.
    pub desired_rollout: Option<RolloutId>,
    /// Whether a pin decides its checkpoint.
    pub pinned: bool,
    /// Its last error or warning.
    pub message: String,
}

/// A pin for display.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PinView {
    /// Robot or group (never [`PinTarget::Name`]: resolved).
    pub target: PinTarget,
    /// The checkpoint.
    pub checkpoint: CheckpointId,
}

/// A successful answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum RolloutOutcome {
    /// The rollouts a command started, changed or listed.
    Rollouts(Vec<RolloutView>),
    /// The fleet table.
    Fleet {
        /// Every known robot, sorted by id.
        robots: Vec<RobotView>,
        /// Every pin.
        pins: Vec<PinView>,
    },
    /// A pin was set.
    Pinned {
        /// The pin, resolved.
        pin: PinView,
        /// Robots whose desired checkpoint it changed.
        robots: Vec<RobotId>,
    },
    /// A pin was removed.
    Unpinned {
        /// The pin that was removed.
        pin: PinView,
        /// Robots whose desired checkpoint changed (back to their group's stable one).
        robots: Vec<RobotId>,
    },
}

/// Why a request failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum AdminErrorKind {
    /// The request did not decode or names something invalid.
    BadRequest,
    /// A checkpoint, rollout, robot or pin does not exist.
    NotFound,
    /// Not possible in the current state (another active rollout in the group, resume of a
    /// finished rollout, an ambiguous id prefix, ...).
    Conflict,
    /// The daemon cannot take requests right now.
    Busy,
    /// The daemon failed (disk, encoding).
    Internal,
}

impl AdminErrorKind {
    /// A short name for messages.
    pub fn name(self) -> &'static str {
        match self {
            AdminErrorKind::BadRequest => "bad request",
            AdminErrorKind::NotFound => "not found",
            AdminErrorKind::Conflict => "conflict",
            AdminErrorKind::Busy => "busy",
            AdminErrorKind::Internal => "internal error",
        }
    }
}

/// The answer to a [`RolloutRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum RolloutReply {
    /// Done.
    Ok(RolloutOutcome),
    /// Refused or failed.
    Failed {
        /// The class of failure.
        kind: AdminErrorKind,
        /// What went wrong, for the operator.
        message: String,
    },
}

fn check_robots(field: &str, n: usize) -> Result<()> {
    if n > MAX_REPLY_ROBOTS {
        let reason = format!("lists {n} robots, at most {MAX_REPLY_ROBOTS} allowed");
        return Err(invalid(Kind::RolloutReply, field, reason));
    }
    Ok(())
}

fn check_rollout_view(i: usize, v: &RolloutView) -> Result<()> {
    let k = Kind::RolloutReply;
    let field = |name: &str| format!("rollouts[{i}].{name}");
    if !valid_group_name(&v.group) {
        return Err(invalid(k, field("group"), "is not a valid group name"));
    }
    if v.stages.len() > MAX_WAVES + 1 {
        return Err(invalid(k, field("stages"), format!("more than {} stages", MAX_WAVES + 1)));
    }
    check_robots(&field("stages"), v.stages.iter().map(|s| s.robots.len()).sum())?;
    v.gate.check(k, &field("gate"))?;
    if v.gate_values.len() > MAX_GATE_CONDITIONS {
        return Err(invalid(k, field("gate_values"), format!("more than {MAX_GATE_CONDITIONS} values")));
    }
    if v.timeline.len() > MAX_TIMELINE_EVENTS {
        return Err(invalid(k, field("timeline"), format!("more than {MAX_TIMELINE_EVENTS} events")));
    }
    for (j, e) in v.timeline.iter().enumerate() {
        check_len(k, &field(&format!("timeline[{j}].text")), &e.text, MAX_TEXT_LEN)?;
    }
    if let EvalStatus::Failed(reason) = &v.eval {
        check_len(k, &field("eval"), reason, MAX_TEXT_LEN)?;
    }
    Ok(())
}

impl Validate for RolloutReply {
    fn validate(&self) -> Result<()> {
        let k = Kind::RolloutReply;
        match self {
            RolloutReply::Failed { message, .. } => check_len(k, "message", message, MAX_TEXT_LEN),
            RolloutReply::Ok(RolloutOutcome::Rollouts(views)) => {
                if views.len() > MAX_REPLY_ROLLOUTS {
                    let reason = format!("lists {} rollouts, at most {MAX_REPLY_ROLLOUTS} allowed", views.len());
                    return Err(invalid(k, "rollouts", reason));
                }
                views.iter().enumerate().try_for_each(|(i, v)| check_rollout_view(i, v))
            }
            RolloutReply::Ok(RolloutOutcome::Fleet { robots, pins }) => {
                check_robots("robots", robots.len())?;
                if pins.len() > MAX_REPLY_PINS {
                    return Err(invalid(k, "pins", format!("lists {} pins, at most {MAX_REPLY_PINS}", pins.len())));
                }
                for (i, r) in robots.iter().enumerate() {
                    if r.groups.len() > MAX_ROBOT_GROUPS || !r.groups.iter().all(|g| valid_group_name(g)) {
                        return Err(invalid(k, format!("robots[{i}].groups"), "are not valid group names"));
                    }
                    check_len(k, &format!("robots[{i}].message"), &r.message, MAX_TEXT_LEN)?;
                }
                pins.iter().enumerate().try_for_each(|(i, p)| p.target.check(k, &format!("pins[{i}].target")))
            }
            RolloutReply::Ok(RolloutOutcome::Pinned { pin, robots } | RolloutOutcome::Unpinned { pin, robots }) => {
                pin.target.check(k, "pin.target")?;
                check_robots("robots", robots.len())
            }
        }
    }
}
