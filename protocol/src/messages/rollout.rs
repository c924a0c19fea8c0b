//! Rollout administration: what the operator's CLI asks the trainer daemon (a query on
//! `rollout/admin` carrying a [`RolloutRequest`]); the answers are in
//! [`rollout_reply`](super::rollout_reply).
//!
//! The request is typed end to end so that the daemon never parses operator text: the CLI turns
//! `--gate "success>=0.8"` into a [`Gate`], `latest` or an id prefix into a [`CheckpointRef`], and
//! a malformed request fails to decode at the daemon, which answers
//! [`RolloutReply::Failed`](super::RolloutReply::Failed) with
//! [`AdminErrorKind::BadRequest`](super::AdminErrorKind::BadRequest) instead of staying silent.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::fleet::valid_group_name;
use super::invalid;
use crate::error::{Error, Result};
use crate::ids::{CheckpointId, RobotId, RolloutId};
use crate::kind::{Kind, Validate};

/// Most conditions one gate may have (one per metric and comparison is plenty).
pub const MAX_GATE_CONDITIONS: usize = 8;
/// Most waves a rollout may have.
pub const MAX_WAVES: usize = 16;
/// Most canary robots a rollout may ask for.
pub const MAX_CANARY: u32 = 10_000;
/// Longest checkpoint id (a sha256 in hex); a [`CheckpointRef::Prefix`] is at most this long.
pub const CHECKPOINT_ID_LEN: usize = 64;

/// A health signal a rollout gate compares against a threshold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum GateMetric {
    /// Successes per episode (0..=1).
    Success,
    /// Collisions per episode.
    Collisions,
    /// Operator interventions per episode.
    Interventions,
    /// The worst robot's 99th-percentile inference latency, milliseconds.
    LatencyP99Ms,
}

impl GateMetric {
    /// Every metric, in display order.
    pub const ALL: [GateMetric; 4] =
        [GateMetric::Success, GateMetric::Collisions, GateMetric::Interventions, GateMetric::LatencyP99Ms];

    /// The name used in gate expressions (`success`, `collisions`, `interventions`, `latency_p99_ms`).
    pub fn name(self) -> &'static str {
        match self {
            GateMetric::Success => "success",
            GateMetric::Collisions => "collisions",
            GateMetric::Interventions => "interventions",
            GateMetric::LatencyP99Ms => "latency_p99_ms",
        }
    }

    /// The metric named `name` in a gate expression.
    pub fn from_name(name: &str) -> Option<GateMetric> {
        GateMetric::ALL.into_iter().find(|m| m.name() == name)
    }
}

/// How a gate compares a metric with its threshold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum GateOp {
    /// `>=`
    AtLeast,
    /// `<=`
    AtMost,
    /// `>`
    Above,
    /// `<`
    Below,
}

impl GateOp {
    /// The operator as written in gate expressions.
    pub fn symbol(self) -> &'static str {
        match self {
            GateOp::AtLeast => ">=",
            GateOp::AtMost => "<=",
            GateOp::Above => ">",
            GateOp::Below => "<",
        }
    }

    /// Whether `value` satisfies `self threshold`.
    pub fn holds(self, value: f64, threshold: f64) -> bool {
        match self {
            GateOp::AtLeast => value >= threshold,
            GateOp::AtMost => value <= threshold,
            GateOp::Above => value > threshold,
            GateOp::Below => value < threshold,
        }
    }
}

/// One condition of a gate: `metric op threshold`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GateCondition {
    /// What is measured.
    pub metric: GateMetric,
    /// How it is compared.
    pub op: GateOp,
    /// The bound (finite).
    pub threshold: f64,
}

impl GateCondition {
    /// Whether `value` of this condition's metric passes.
    pub fn holds(&self, value: f64) -> bool {
        self.op.holds(value, self.threshold)
    }
}

impl fmt::Display for GateCondition {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}{}{}", self.metric.name(), self.op.symbol(), self.threshold)
    }
}

/// A quality gate: every condition must hold for a stage to be promoted. Empty means only the
/// episode count and the robots' versions gate a stage.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Gate {
    /// The conditions, all of which must hold.
    pub conditions: Vec<GateCondition>,
}

impl fmt::Display for Gate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, c) in self.conditions.iter().enumerate() {
            if i > 0 {
                f.write_str(",")?;
            }
            write!(f, "{c}")?;
        }
        Ok(())
    }
}

impl Gate {
    /// Fails unless the gate fits the wire's limits (count, finite thresholds).
    pub(crate) fn check(&self, kind: Kind, field: &str) -> Result<()> {
        if self.conditions.len() > MAX_GATE_CONDITIONS {
            let reason = format!("has {} conditions, at most {MAX_GATE_CONDITIONS} allowed", self.conditions.len());
            return Err(invalid(kind, field, reason));
        }
        if let Some(c) = self.conditions.iter().find(|c| !c.threshold.is_finite()) {
            return Err(invalid(kind, field, format!("threshold of {} is not finite", c.metric.name())));
        }
        Ok(())
    }
}

/// Which checkpoint an operator means: the newest in the daemon's store, or an id or a unique
/// prefix of one (lowercase hex).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum CheckpointRef {
    /// The newest checkpoint in the store (highest step).
    Latest,
    /// A full id or a prefix of one: 1..=64 lowercase hex digits.
    Prefix(String),
}

impl CheckpointRef {
    /// A reference to exactly `id`.
    pub fn exact(id: &CheckpointId) -> Self {
        CheckpointRef::Prefix(id.as_str().to_owned())
    }

    fn check(&self) -> std::result::Result<(), &'static str> {
        match self {
            CheckpointRef::Latest => Ok(()),
            CheckpointRef::Prefix(p) if p.is_empty() || p.len() > CHECKPOINT_ID_LEN => {
                Err("must be `latest` or 1-64 lowercase hex digits")
            }
            CheckpointRef::Prefix(p) if !p.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f')) => {
                Err("must be `latest` or lowercase hex digits (a checkpoint id or a prefix of one)")
            }
            CheckpointRef::Prefix(_) => Ok(()),
        }
    }
}

impl FromStr for CheckpointRef {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let r = if s == "latest" { CheckpointRef::Latest } else { CheckpointRef::Prefix(s.to_owned()) };
        r.check().map_err(|reason| Error::InvalidId { what: "checkpoint reference", value: s.to_owned(), reason })?;
        Ok(r)
    }
}

impl fmt::Display for CheckpointRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CheckpointRef::Latest => f.write_str("latest"),
            CheckpointRef::Prefix(p) => f.write_str(p),
        }
    }
}

/// What a pin applies to.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum PinTarget {
    /// One robot.
    Robot(RobotId),
    /// Every robot of a group.
    Group(String),
    /// Not said: the robot with this id if the daemon knows one, the group otherwise.
    Name(String),
}

impl PinTarget {
    /// Fails unless a group or bare name is a valid group name.
    pub(crate) fn check(&self, kind: Kind, field: &str) -> Result<()> {
        match self {
            PinTarget::Robot(_) => Ok(()),
            PinTarget::Group(g) | PinTarget::Name(g) if valid_group_name(g) => Ok(()),
            PinTarget::Group(g) | PinTarget::Name(g) => {
                Err(invalid(kind, field, format!("`{}` is not a valid robot or group name", g.escape_debug())))
            }
        }
    }
}

impl FromStr for PinTarget {
    type Err = Error;
    /// `robot:<id>`, `group:<name>`, or a bare name.
    fn from_str(s: &str) -> Result<Self> {
        let target = if let Some(r) = s.strip_prefix("robot:") {
            PinTarget::Robot(RobotId::new(r)?)
        } else if let Some(g) = s.strip_prefix("group:") {
            PinTarget::Group(g.to_owned())
        } else {
            PinTarget::Name(s.to_owned())
        };
        target.check(Kind::RolloutRequest, "target").map_err(|_| Error::InvalidId {
            what: "pin target",
            value: s.to_owned(),
            reason: "must be robot:<id>, group:<name> or a name of 1-64 of [A-Za-z0-9_.-]",
        })?;
        Ok(target)
    }
}

impl fmt::Display for PinTarget {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PinTarget::Robot(r) => write!(f, "robot:{r}"),
            PinTarget::Group(g) => write!(f, "group:{g}"),
            PinTarget::Name(n) => f.write_str(n),
        }
    }
}

/// A rollout to start; unset fields take the daemon's `[rollout]` defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutSpec {
    /// The checkpoint to roll out (must be in the daemon's store).
    pub checkpoint: CheckpointRef,
    /// The robot group.
    pub group: String,
    /// Robots of the canary stage (0: no canary).
    pub canary: Option<u32>,
    /// Waves after the canary as cumulative percentages of the group, strictly increasing,
    /// 1..=100 (100 is appended when missing).
    pub waves: Option<Vec<u8>>,
    /// The health gate every stage must pass.
    pub gate: Option<Gate>,
    /// Episodes a stage's robots must have run with the checkpoint before its gate is judged.
    pub min_episodes: Option<u64>,
}

/// The operation an admin request asks for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum RolloutCommand {
    /// Start a staged rollout.
    Start(RolloutSpec),
    /// Show one rollout, or (None) every active one and the most recent finished ones.
    Status {
        /// The rollout.
        rollout: Option<RolloutId>,
    },
    /// Stop promoting (robots keep what they have).
    Pause {
        /// The rollout; None: the only active one.
        rollout: Option<RolloutId>,
    },
    /// Continue promoting.
    Resume {
        /// The rollout; None: the only active one.
        rollout: Option<RolloutId>,
    },
    /// Roll an active rollout back now (operator-triggered).
    Abort {
        /// The rollout; None: the only active one.
        rollout: Option<RolloutId>,
    },
    /// Roll back: an active rollout like `Abort`, a completed one returns its group to the
    /// stable checkpoint it had before.
    Rollback {
        /// The rollout; None: the only active one, else the most recently completed.
        rollout: Option<RolloutId>,
    },
    /// Pin a robot or group to a checkpoint (excluded from rollouts).
    Pin {
        /// What is pinned.
        target: PinTarget,
        /// The checkpoint it runs.
        checkpoint: CheckpointRef,
    },
    /// Remove a pin.
    Unpin {
        /// What was pinned.
        target: PinTarget,
    },
    /// The fleet table: every robot the daemon knows.
    Fleet,
}

/// One admin request (the payload of a query on `rollout/admin`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutRequest {
    /// What to do.
    pub command: RolloutCommand,
}

impl Validate for RolloutRequest {
    fn validate(&self) -> Result<()> {
        let k = Kind::RolloutRequest;
        let bad_ref = |field: &str, r: &CheckpointRef| r.check().map_err(|reason| invalid(k, field, reason));
        match &self.command {
            RolloutCommand::Start(spec) => {
                bad_ref("command.checkpoint", &spec.checkpoint)?;
                if !valid_group_name(&spec.group) {
                    let reason = format!("`{}` is not 1-64 of [A-Za-z0-9_.-]", spec.group.escape_debug());
                    return Err(invalid(k, "command.group", reason));
                }
                if spec.canary.is_some_and(|c| c > MAX_CANARY) {
                    return Err(invalid(k, "command.canary", format!("must be at most {MAX_CANARY}")));
                }
                if let Some(w) = &spec.waves {
                    check_waves(w).map_err(|reason| invalid(k, "command.waves", reason))?;
                }
                if let Some(g) = &spec.gate {
                    g.check(k, "command.gate")?;
                }
                Ok(())
            }
            RolloutCommand::Pin { target, checkpoint } => {
                target.check(k, "command.target")?;
                bad_ref("command.checkpoint", checkpoint)
            }
            RolloutCommand::Unpin { target } => target.check(k, "command.target"),
            RolloutCommand::Status { .. }
            | RolloutCommand::Pause { .. }
            | RolloutCommand::Resume { .. }
            | RolloutCommand::Abort { .. }
            | RolloutCommand::Rollback { .. }
            | RolloutCommand::Fleet => Ok(()),
        }
    }
}

/// Checks wave percentages: at most [`MAX_WAVES`], each 1..=100, strictly increasing.
pub fn check_waves(waves: &[u8]) -> std::result::Result<(), String> {
    if waves.len() > MAX_WAVES {
        return Err(format!("has {} waves, at most {MAX_WAVES} allowed", waves.len()));
    }
    if let Some(w) = waves.iter().find(|&&w| w == 0 || w > 100) {
        return Err(format!("wave {w}% is not in 1..=100"));
    }
    if waves.windows(2).any(|p| p[0] >= p[1]) {
        return Err("waves must be strictly increasing cumulative percentages".into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn start(spec: impl FnOnce(&mut RolloutSpec)) -> RolloutRequest {
        let mut s = RolloutSpec {
            checkpoint: CheckpointRef::Latest,
            group: "site-a".into(),
            canary: Some(1),
            waves: Some(vec![25, 50, 100]),
            gate: None,
            min_episodes: Some(5),
        };
        spec(&mut s);
        RolloutRequest { command: RolloutCommand::Start(s) }
    }

    #[test]
    fn requests_are_checked() {
        start(|_| {}).validate().unwrap();
        type Change = fn(&mut RolloutSpec);
        let cases: [(&str, Change); 6] = [
            ("command.group", |s| s.group = "a b".into()),
            ("command.waves", |s| s.waves = Some(vec![50, 50])),
            ("command.waves", |s| s.waves = Some(vec![0, 100])),
            ("command.checkpoint", |s| s.checkpoint = CheckpointRef::Prefix("ABC".into())),
            ("command.canary", |s| s.canary = Some(MAX_CANARY + 1)),
            ("command.gate", |s| {
                let c = GateCondition { metric: GateMetric::Success, op: GateOp::AtLeast, threshold: f64::NAN };
                s.gate = Some(Gate { conditions: vec![c] })
            }),
        ];
        for (field, change) in cases {
            let e = start(change).validate().unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
    }

    #[test]
    fn references_and_targets_parse() {
        assert_eq!("latest".parse::<CheckpointRef>().unwrap(), CheckpointRef::Latest);
        assert_eq!("ab12".parse::<CheckpointRef>().unwrap(), CheckpointRef::Prefix("ab12".into()));
        for bad in ["", "AB12", "xyz", &"a".repeat(65)] {
            assert!(bad.parse::<CheckpointRef>().is_err(), "{bad:?}");
        }
        assert_eq!("robot:r1".parse::<PinTarget>().unwrap(), PinTarget::Robot(RobotId::new("r1").unwrap()));
        assert_eq!("group:site.a".parse::<PinTarget>().unwrap(), PinTarget::Group("site.a".into()));
        assert_eq!("lab".parse::<PinTarget>().unwrap(), PinTarget::Name("lab".into()));
        for bad in ["robot:a.b", "group:", "a/b", ""] {
            assert!(bad.parse::<PinTarget>().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn gates_print_as_they_are_written() {
        let gate = Gate {
            conditions: vec![
                GateCondition { metric: GateMetric::Success, op: GateOp::AtLeast, threshold: 0.8 },
                GateCondition { metric: GateMetric::LatencyP99Ms, op: GateOp::Below, threshold: 50.0 },
            ],
        };
        assert_eq!(gate.to_string(), "success>=0.8,latency_p99_ms<50");
        assert!(GateOp::AtLeast.holds(0.8, 0.8) && !GateOp::Above.holds(0.8, 0.8));
        assert!(GateOp::AtMost.holds(0.5, 0.5) && !GateOp::Below.holds(0.5, 0.5));
    }
}
