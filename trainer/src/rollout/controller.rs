//! The rollout controller: a state machine without I/O (no Zenoh, no tokio, no files, no clock).
//! The driver steps it with [`Input`]s (statuses, liveliness, evaluation results, ticks) and
//! operator [`Command`]s, always passing the time, and carries out the [`Output`]: persist the
//! state, publish desired states, start evaluations. Everything it decides is therefore
//! reproducible from its state and its inputs, which is what the unit tests and a restarted
//! daemon rely on.
//!
//! **Desired state per robot** is recomputed by one rule ([`Controller::target`]), in order:
//! 1. a pin (the robot's own, else one of its groups') decides;
//! 2. a robot of an active rollout whose stage is released runs the rollout's checkpoint;
//! 3. a robot still told to run the checkpoint of a rollout that was rolled back gets the stable
//!    checkpoint back (the group's, else what the robot ran before);
//! 4. otherwise the robot runs its group's stable checkpoint (a robot joining mid-rollout, a
//!    wave not released yet, every robot after completion);
//! 5. a robot none of this covers is left alone.
//!
//! A change is published with the robot's next `seq` (`max(previous + 1, now_ms)`, so sequence
//! numbers keep increasing even across a lost state file). Rules 1, 3 and 4 compare checkpoints
//! only, so a robot already running the right weights is not sent the same checkpoint under
//! another label.

use std::collections::BTreeSet;

use navifleet_protocol::{
    CheckpointId, EvalStatus, EvalSummary, FleetDesired, FleetStatus, Gate, PinTarget, RobotId, RolloutId,
    RolloutPhase, RolloutReply, RolloutStage, SwapPolicy,
};

use super::error::RolloutError;
use super::state::{ControllerState, Desired, PIN_ROLLOUT, RobotRecord, STABLE_ROLLOUT, Tally};

/// The controller's settings (from `[rollout]`, see [`super::RolloutConfig`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerConfig {
    /// Default canary robots.
    pub canary: u32,
    /// Default waves, cumulative percent.
    pub waves: Vec<u8>,
    /// Default gate.
    pub gate: Gate,
    /// Default episodes per stage (at least 1).
    pub min_episodes: u64,
    /// A stage not promoted within this many ms (pauses excluded) is rolled back.
    pub stage_timeout_ms: u64,
    /// Finished rollouts kept.
    pub keep_finished: usize,
    /// Robots tracked at most.
    pub max_robots: usize,
}

impl ControllerConfig {
    /// Names the first bad setting (the driver refuses to start with one).
    pub fn validate(&self) -> Result<(), RolloutError> {
        navifleet_protocol::check_waves(&self.waves).map_err(|r| RolloutError::config("controller.waves", r))?;
        if self.min_episodes == 0 {
            return Err(RolloutError::config("controller.min_episodes", "must be at least 1"));
        }
        if self.stage_timeout_ms == 0 {
            return Err(RolloutError::config("controller.stage_timeout_ms", "must be at least 1"));
        }
        if self.max_robots == 0 || self.max_robots > super::config::MAX_ROBOTS {
            let max = super::config::MAX_ROBOTS;
            return Err(RolloutError::config("controller.max_robots", format!("must be 1..={max}")));
        }
        if self.keep_finished > navifleet_protocol::MAX_REPLY_ROLLOUTS - MAX_ACTIVE_ROLLOUTS {
            let max = navifleet_protocol::MAX_REPLY_ROLLOUTS - MAX_ACTIVE_ROLLOUTS;
            return Err(RolloutError::config("controller.keep_finished", format!("must be at most {max}")));
        }
        if self.gate.conditions.len() > navifleet_protocol::MAX_GATE_CONDITIONS {
            return Err(RolloutError::config("controller.gate", "has too many conditions"));
        }
        Ok(())
    }
}

/// Active rollouts at once (one per group).
pub const MAX_ACTIVE_ROLLOUTS: usize = navifleet_protocol::MAX_REPLY_ROLLOUTS / 2;

/// Something that happened outside the controller.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// A robot's liveliness token appeared.
    Online(RobotId),
    /// A robot's liveliness token disappeared.
    Offline(RobotId),
    /// A robot's status (already decoded and checked against its key).
    Status(Box<FleetStatus>),
    /// An evaluation the controller asked for ended.
    EvalFinished {
        /// The checkpoint evaluated.
        checkpoint: CheckpointId,
        /// Its summary, or why it could not be produced.
        result: Result<EvalSummary, String>,
    },
    /// Time passed: judge stages, check timeouts.
    Tick,
}

/// An operator's command, with checkpoint references already resolved against the store.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Start a rollout.
    Start(StartRequest),
    /// Views of one rollout or of the active and recent ones.
    Status(Option<RolloutId>),
    /// Stop promoting.
    Pause(Option<RolloutId>),
    /// Continue promoting.
    Resume(Option<RolloutId>),
    /// Roll an active rollout back.
    Abort(Option<RolloutId>),
    /// Roll an active or the last completed rollout back.
    Rollback(Option<RolloutId>),
    /// Pin a robot or group.
    Pin {
        /// What.
        target: PinTarget,
        /// To which checkpoint (in the store).
        checkpoint: CheckpointId,
    },
    /// Remove a pin.
    Unpin(PinTarget),
    /// The fleet table.
    Fleet,
}

/// A resolved `rollout start`.
#[derive(Debug, Clone, PartialEq)]
pub struct StartRequest {
    /// The checkpoint (in the store).
    pub checkpoint: CheckpointId,
    /// Its manifest's evaluation summary, if it has one.
    pub eval: Option<EvalSummary>,
    /// The group.
    pub group: String,
    /// Canary robots (default: config).
    pub canary: Option<u32>,
    /// Waves (default: config).
    pub waves: Option<Vec<u8>>,
    /// Gate (default: config).
    pub gate: Option<Gate>,
    /// Episodes per stage (default: config).
    pub min_episodes: Option<u64>,
}

/// What the driver must do, in this order: persist (when `persist`), then publish `desired`,
/// then start `evaluate`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Output {
    /// Desired states to publish, each on its robot's key.
    pub desired: Vec<FleetDesired>,
    /// Checkpoints to evaluate on the workers.
    pub evaluate: Vec<CheckpointId>,
    /// The state changed in a way that must survive a restart.
    pub persist: bool,
}

/// A robot's computed desired state.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Target {
    pub desired: Desired,
    /// Compare rollout and stage too, not just the checkpoint.
    pub strict: bool,
    /// The index of the rollout that assigns it (rule 2), to record the seq.
    pub assign: Option<usize>,
}

/// The controller (see the module docs).
#[derive(Debug, Clone)]
pub struct Controller {
    pub(super) cfg: ControllerConfig,
    pub(super) state: ControllerState,
    warned_full: bool,
}

impl Controller {
    /// A controller continuing from `state` (a fresh one: `ControllerState::default()`).
    pub fn new(cfg: ControllerConfig, state: ControllerState) -> Self {
        Self { cfg, state, warned_full: false }
    }

    /// The state, for persisting.
    pub fn state(&self) -> &ControllerState {
        &self.state
    }

    /// The settings.
    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }

    /// After loading a persisted state: every robot's current desired state again (same seq:
    /// the advanced publishers' history is gone with the old process), the evaluations that
    /// were running, and whatever the rules now say.
    pub fn restored(&mut self, now_ms: u64) -> Output {
        let mut out = Output::default();
        for (robot, rec) in &self.state.robots {
            if let Some(d) = &rec.desired {
                out.desired.push(fleet_desired(robot, rec.seq, d));
            }
        }
        for r in self.state.rollouts.iter().filter(|r| r.phase.is_active()) {
            if r.eval == EvalStatus::Running && !out.evaluate.contains(&r.checkpoint) {
                out.evaluate.push(r.checkpoint.clone());
            }
        }
        self.reconcile_all(now_ms, &mut out);
        self.judge_all(now_ms, &mut out);
        out
    }

    /// Steps the controller with one input.
    pub fn handle(&mut self, input: Input, now_ms: u64) -> Output {
        let mut out = Output::default();
        match input {
            Input::Online(robot) => {
                if let Some(rec) = self.record(&robot) {
                    rec.online = true;
                }
            }
            Input::Offline(robot) => {
                if let Some(rec) = self.state.robots.get_mut(&robot) {
                    rec.online = false;
                }
            }
            Input::Status(status) => self.on_status(*status, now_ms, &mut out),
            Input::EvalFinished { checkpoint, result } => self.on_eval(checkpoint, result, now_ms, &mut out),
            Input::Tick => self.judge_all(now_ms, &mut out),
        }
        self.prune_finished();
        out
    }

    /// Runs an operator command; the reply goes back to the operator once `Output` is carried out.
    pub fn command(&mut self, command: Command, now_ms: u64) -> (RolloutReply, Output) {
        let mut out = Output::default();
        let reply = self.run_command(command, now_ms, &mut out);
        self.prune_finished();
        (reply, out)
    }

    /// Every checkpoint a robot runs or may be sent back to: desired states, stable and previous
    /// checkpoints of groups, pins, and what active rollouts roll out or would roll back to.
    /// Retention must keep all of them.
    pub fn deployed(&self) -> BTreeSet<CheckpointId> {
        let s = &self.state;
        let mut out: BTreeSet<CheckpointId> = BTreeSet::new();
        out.extend(s.robots.values().filter_map(|r| r.desired.as_ref().map(|d| d.checkpoint.clone())));
        out.extend(s.groups.values().flat_map(|g| g.stable.iter().chain(g.previous.iter()).cloned()));
        out.extend(s.pins.iter().map(|p| p.checkpoint.clone()));
        for r in s.rollouts.iter().filter(|r| r.phase.is_active()) {
            out.insert(r.checkpoint.clone());
            out.extend(r.stable_before.iter().cloned());
            out.extend(r.robots.iter().filter_map(|rr| rr.previous.clone()));
        }
        out
    }

    /// The record of `robot`, created if there is room.
    fn record(&mut self, robot: &RobotId) -> Option<&mut RobotRecord> {
        if !self.state.robots.contains_key(robot) {
            if self.state.robots.len() >= self.cfg.max_robots {
                if !self.warned_full {
                    self.warned_full = true;
                    tracing::warn!(%robot, max = self.cfg.max_robots, "robot table full: ignoring new robots");
                }
                return None;
            }
            self.state.robots.insert(robot.clone(), RobotRecord::default());
        }
        self.state.robots.get_mut(robot)
    }

    fn on_status(&mut self, status: FleetStatus, now_ms: u64, out: &mut Output) {
        let robot = status.robot.clone();
        for r in self.state.rollouts.iter_mut().filter(|r| r.phase.is_active()) {
            let (checkpoint, id) = (r.checkpoint.clone(), r.id.clone());
            if let Some(rr) = r.robot_mut(&robot)
                && let Some(seq) = rr.assigned_seq
                && !rr.excluded
                && status.active.as_ref() == Some(&checkpoint)
                && status.rollout.as_ref() == Some(&id)
                && status.desired_seq >= seq
            {
                rr.health.observe(Tally::of(&status));
            }
        }
        let Some(rec) = self.record(&robot) else { return };
        let groups_changed = rec.status.as_ref().map(|s| &s.groups) != Some(&status.groups);
        rec.status = Some(status);
        rec.last_seen_ms = Some(now_ms);
        if groups_changed {
            self.reconcile_robot(&robot, now_ms, out);
        }
    }

    fn on_eval(
        &mut self,
        checkpoint: CheckpointId,
        result: Result<EvalSummary, String>,
        now_ms: u64,
        out: &mut Output,
    ) {
        let waiting: Vec<usize> = (0..self.state.rollouts.len())
            .filter(|&i| {
                let r = &self.state.rollouts[i];
                r.phase.is_active() && r.checkpoint == checkpoint && r.eval == EvalStatus::Running
            })
            .collect();
        if waiting.is_empty() {
            tracing::info!(%checkpoint, "evaluation result for no waiting rollout: ignored");
            return;
        }
        for i in waiting {
            let r = &mut self.state.rollouts[i];
            match &result {
                Ok(summary) => {
                    r.log(now_ms, format!("evaluation on the workers: {}", describe_eval(summary)));
                    r.eval = EvalStatus::Known(summary.clone());
                }
                Err(reason) => {
                    r.log(now_ms, format!("evaluation on the workers failed: {reason}"));
                    r.eval = EvalStatus::Failed(reason.clone());
                }
            }
            out.persist = true;
            self.judge(i, now_ms, out);
        }
    }

    /// Recomputes every robot's desired state.
    pub(super) fn reconcile_all(&mut self, now_ms: u64, out: &mut Output) {
        let robots: Vec<RobotId> = self.state.robots.keys().cloned().collect();
        for robot in robots {
            self.reconcile_robot(&robot, now_ms, out);
        }
    }

    /// Publishes `robot`'s desired state if the rules now say something else.
    pub(super) fn reconcile_robot(&mut self, robot: &RobotId, now_ms: u64, out: &mut Output) {
        let Some(target) = self.target(robot) else { return };
        let Some(rec) = self.state.robots.get_mut(robot) else { return };
        let same = rec.desired.as_ref().is_some_and(|d| {
            if target.strict { *d == target.desired } else { d.checkpoint == target.desired.checkpoint }
        });
        if same {
            return;
        }
        rec.seq = rec.seq.saturating_add(1).max(now_ms);
        rec.desired = Some(target.desired.clone());
        out.desired.push(fleet_desired(robot, rec.seq, &target.desired));
        out.persist = true;
        if let Some(i) = target.assign
            && let Some(rr) = self.state.rollouts.get_mut(i).and_then(|r| r.robot_mut(robot))
        {
            rr.assigned_seq = Some(rec.seq);
        }
    }

    /// The checkpoint `robot` should run (see the module docs), or None to leave it alone.
    pub(super) fn target(&self, robot: &RobotId) -> Option<Target> {
        let rec = self.state.robots.get(robot)?;
        let groups = groups_of(rec);
        let loose = |checkpoint: CheckpointId, rollout: RolloutId, stage: RolloutStage| Target {
            desired: Desired { checkpoint, rollout, stage },
            strict: false,
            assign: None,
        };
        if let Some(pinned) = self.pin_for(robot, &groups) {
            return Some(loose(pinned, reserved(PIN_ROLLOUT)?, RolloutStage::Full));
        }
        for (i, r) in self.state.rollouts.iter().enumerate().filter(|(_, r)| r.phase.is_active()) {
            if let Some(rr) = r.robot(robot)
                && !rr.excluded
                && r.released(rr.stage)
            {
                let desired = Desired {
                    checkpoint: r.checkpoint.clone(),
                    rollout: r.id.clone(),
                    stage: r.stages[rr.stage].stage,
                };
                return Some(Target { desired, strict: true, assign: Some(i) });
            }
        }
        if let Some(d) = &rec.desired
            && let Some(r) = self.state.rollouts.iter().find(|r| r.id == d.rollout)
            && r.phase == RolloutPhase::RolledBack
            && d.checkpoint == r.checkpoint
        {
            let back = r.stable_before.clone().or_else(|| r.robot(robot).and_then(|rr| rr.previous.clone()));
            return back.map(|c| loose(c, r.id.clone(), RolloutStage::Rollback));
        }
        let (_, g) = groups
            .iter()
            .filter_map(|name| self.state.groups.get(*name).filter(|g| g.stable.is_some()).map(|g| (*name, g)))
            .max_by(|(a, ga), (b, gb)| ga.stable_since_ms.cmp(&gb.stable_since_ms).then_with(|| b.cmp(a)))?;
        let stable = g.stable.clone()?;
        let rollout = match &g.stable_rollout {
            Some(r) => r.clone(),
            None => reserved(STABLE_ROLLOUT)?,
        };
        Some(loose(stable, rollout, RolloutStage::Full))
    }

    /// The pin deciding `robot`: its own, else the first of its groups (sorted) with one.
    pub(super) fn pin_for(&self, robot: &RobotId, groups: &[&str]) -> Option<CheckpointId> {
        let pins = &self.state.pins;
        pins.iter().find(|p| p.target == PinTarget::Robot(robot.clone())).map(|p| p.checkpoint.clone()).or_else(|| {
            groups.iter().find_map(|g| {
                pins.iter().find(|p| matches!(&p.target, PinTarget::Group(pg) if pg == g)).map(|p| p.checkpoint.clone())
            })
        })
    }

    /// Drops the oldest finished rollouts beyond `keep_finished`.
    fn prune_finished(&mut self) {
        let finished = self.state.rollouts.iter().filter(|r| !r.phase.is_active()).count();
        let mut extra = finished.saturating_sub(self.cfg.keep_finished);
        self.state.rollouts.retain(|r| {
            if extra > 0 && !r.phase.is_active() {
                extra -= 1;
                false
            } else {
                true
            }
        });
    }
}

/// The robot's groups from its last status, sorted.
pub(super) fn groups_of(rec: &RobotRecord) -> Vec<&str> {
    let mut groups: Vec<&str> = rec.status.iter().flat_map(|s| s.groups.iter().map(String::as_str)).collect();
    groups.sort_unstable();
    groups.dedup();
    groups
}

/// A reserved rollout id ([`PIN_ROLLOUT`], [`STABLE_ROLLOUT`]: valid ids, so always `Some`).
pub(super) fn reserved(name: &'static str) -> Option<RolloutId> {
    RolloutId::new(name).ok()
}

/// The message for one robot. A rollback swaps as soon as the stable checkpoint is loaded; all
/// other changes wait until the robot is between episodes.
pub(super) fn fleet_desired(robot: &RobotId, seq: u64, d: &Desired) -> FleetDesired {
    let swap = if d.stage == RolloutStage::Rollback { SwapPolicy::NextTick } else { SwapPolicy::BetweenEpisodes };
    FleetDesired {
        robot: robot.clone(),
        seq,
        checkpoint: d.checkpoint.clone(),
        rollout: d.rollout.clone(),
        stage: d.stage,
        swap,
    }
}

/// An evaluation summary in one line.
pub(super) fn describe_eval(s: &EvalSummary) -> String {
    format!(
        "success {}, collisions {} per episode over {} episodes",
        super::gate::fmt_value(f64::from(s.success_rate)),
        super::gate::fmt_value(f64::from(s.collisions_per_episode)),
        s.episodes
    )
}
