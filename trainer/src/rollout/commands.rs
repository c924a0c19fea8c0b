//! The operator's commands on the controller: start, pause, resume, abort, rollback, pin,
//! unpin, and the read-only views. Each returns the typed reply the admin CLI prints; a refusal
//! is a [`RolloutReply::Failed`] that says why, and changes nothing.

use std::collections::BTreeSet;

use navifleet_protocol::{
    AdminErrorKind, CheckpointId, EvalStatus, MAX_REPLY_PINS, PinTarget, PinView, RobotId, RolloutId, RolloutOutcome,
    RolloutPhase, RolloutReply, StageState,
};

use super::controller::{Command, Controller, MAX_ACTIVE_ROLLOUTS, Output, StartRequest, describe_eval, groups_of};
use super::stages::plan_stages;
use super::state::{Counters, Rollout, RolloutRobot, Stage};

fn fail(kind: AdminErrorKind, message: impl Into<String>) -> RolloutReply {
    let message = message.into();
    tracing::info!(kind = kind.name(), "admin request refused: {message}");
    RolloutReply::Failed { kind, message }
}

/// Which rollout a command without an id means.
#[derive(Clone, Copy, PartialEq)]
enum Implied {
    /// The only active one.
    Active,
    /// The only active one, else the one that made its group's current stable checkpoint.
    ActiveOrLastCompleted,
}

impl Controller {
    pub(super) fn run_command(&mut self, command: Command, now_ms: u64, out: &mut Output) -> RolloutReply {
        match command {
            Command::Start(req) => self.start(req, now_ms, out),
            Command::Status(id) => match id {
                Some(id) => match self.state.rollouts.iter().find(|r| r.id == id) {
                    Some(r) => RolloutReply::Ok(RolloutOutcome::Rollouts(vec![self.rollout_view(r)])),
                    None => fail(AdminErrorKind::NotFound, format!("no rollout {id} (finished ones are kept a while)")),
                },
                None => {
                    let views = self.state.rollouts.iter().map(|r| self.rollout_view(r)).collect();
                    RolloutReply::Ok(RolloutOutcome::Rollouts(views))
                }
            },
            Command::Pause(id) => self.pause(id.as_ref(), now_ms, out),
            Command::Resume(id) => self.resume(id.as_ref(), now_ms, out),
            Command::Abort(id) => match self.find(id.as_ref(), Implied::Active) {
                Ok(i) if self.state.rollouts[i].phase.is_active() => {
                    self.rollback(i, "aborted by the operator", now_ms, out);
                    self.reply_with(i)
                }
                Ok(i) => {
                    fail(AdminErrorKind::Conflict, format!("rollout {} has already ended", self.state.rollouts[i].id))
                }
                Err(e) => e,
            },
            Command::Rollback(id) => self.rollback_command(id.as_ref(), now_ms, out),
            Command::Pin { target, checkpoint } => self.pin(target, checkpoint, now_ms, out),
            Command::Unpin(target) => self.unpin(target, now_ms, out),
            Command::Fleet => RolloutReply::Ok(self.fleet_view()),
        }
    }

    fn reply_with(&self, i: usize) -> RolloutReply {
        RolloutReply::Ok(RolloutOutcome::Rollouts(vec![self.rollout_view(&self.state.rollouts[i])]))
    }

    fn find(&self, id: Option<&RolloutId>, default: Implied) -> Result<usize, RolloutReply> {
        let rollouts = &self.state.rollouts;
        if let Some(id) = id {
            return rollouts
                .iter()
                .position(|r| &r.id == id)
                .ok_or_else(|| fail(AdminErrorKind::NotFound, format!("no rollout {id}")));
        }
        let active: Vec<usize> = (0..rollouts.len()).filter(|&i| rollouts[i].phase.is_active()).collect();
        match active.as_slice() {
            [i] => return Ok(*i),
            [] => {}
            many => {
                let ids: Vec<String> = many.iter().map(|&i| rollouts[i].id.to_string()).collect();
                return Err(fail(
                    AdminErrorKind::Conflict,
                    format!("{} rollouts are active ({}): name one", many.len(), ids.join(", ")),
                ));
            }
        }
        if default == Implied::ActiveOrLastCompleted {
            let last = (0..rollouts.len())
                .filter(|&i| {
                    let r = &rollouts[i];
                    r.phase == RolloutPhase::Completed
                        && self.state.groups.get(&r.group).and_then(|g| g.stable_rollout.as_ref()) == Some(&r.id)
                })
                .max_by_key(|&i| rollouts[i].ended_at_ms);
            if let Some(i) = last {
                return Ok(i);
            }
        }
        Err(fail(AdminErrorKind::NotFound, "no active rollout"))
    }

    fn start(&mut self, req: StartRequest, now_ms: u64, out: &mut Output) -> RolloutReply {
        let g = req.group.as_str();
        let rollouts = &self.state.rollouts;
        if let Some(r) = rollouts.iter().find(|r| r.phase.is_active() && r.group == g) {
            return fail(AdminErrorKind::Conflict, format!("rollout {} is already active in group {g}", r.id));
        }
        if rollouts.iter().filter(|r| r.phase.is_active()).count() >= MAX_ACTIVE_ROLLOUTS {
            return fail(AdminErrorKind::Busy, format!("{MAX_ACTIVE_ROLLOUTS} rollouts are active already"));
        }
        if let Some(p) = self.state.pins.iter().find(|p| p.target == PinTarget::Group(g.to_owned())) {
            return fail(AdminErrorKind::Conflict, format!("group {g} is pinned to {} (unpin it first)", p.checkpoint));
        }
        if self.state.groups.get(g).and_then(|gr| gr.stable.as_ref()) == Some(&req.checkpoint) {
            return fail(
                AdminErrorKind::Conflict,
                format!("{} is already the stable checkpoint of group {g}", req.checkpoint),
            );
        }
        let min_episodes = req.min_episodes.unwrap_or(self.cfg.min_episodes);
        if min_episodes == 0 {
            return fail(AdminErrorKind::BadRequest, "min_episodes must be at least 1");
        }
        let busy: BTreeSet<&RobotId> = rollouts
            .iter()
            .filter(|r| r.phase.is_active())
            .flat_map(|r| r.robots.iter().filter(|rr| !rr.excluded).map(|rr| &rr.robot))
            .collect();
        let (mut eligible, mut skipped) = (Vec::new(), Vec::new());
        for (robot, rec) in self.state.robots.iter().filter(|(_, rec)| rec.online) {
            let groups = groups_of(rec);
            if !groups.contains(&g) {
                continue;
            }
            if self.pin_for(robot, &groups).is_some() {
                skipped.push(format!("{robot} (pinned)"));
            } else if busy.contains(robot) {
                skipped.push(format!("{robot} (in another rollout)"));
            } else {
                eligible.push(robot.clone());
            }
        }
        if eligible.is_empty() {
            let also = if skipped.is_empty() { String::new() } else { format!("; skipped: {}", skipped.join(", ")) };
            return fail(AdminErrorKind::NotFound, format!("group {g} has no online robot to roll out to{also}"));
        }
        let canary = req.canary.unwrap_or(self.cfg.canary);
        let waves = req.waves.clone().unwrap_or_else(|| self.cfg.waves.clone());
        let gate = req.gate.clone().unwrap_or_else(|| self.cfg.gate.clone());
        let plan = plan_stages(eligible.len(), canary, &waves);
        let current_of = |robot: &RobotId| {
            let rec = self.state.robots.get(robot)?;
            rec.desired.as_ref().map(|d| d.checkpoint.clone()).or_else(|| rec.status.as_ref()?.active.clone())
        };
        let known_stable = self.state.groups.get(g).and_then(|gr| gr.stable.clone());
        let stable_before = known_stable.clone().or_else(|| {
            let first = current_of(&eligible[0])?;
            eligible.iter().all(|r| current_of(r).as_ref() == Some(&first)).then_some(first)
        });
        let Ok(id) = RolloutId::new(format!("r{}", self.state.next_rollout)) else {
            return fail(AdminErrorKind::Internal, "rollout id space exhausted");
        };
        self.state.next_rollout += 1;
        if known_stable.is_none()
            && let Some(s) = &stable_before
        {
            let gr = self.state.groups.entry(g.to_owned()).or_default();
            gr.stable = Some(s.clone());
            gr.stable_rollout = None;
            gr.stable_since_ms = now_ms;
        }
        let robots = eligible
            .iter()
            .enumerate()
            .map(|(pos, robot)| RolloutRobot {
                robot: robot.clone(),
                stage: plan.iter().position(|s| pos < s.end).unwrap_or(plan.len().saturating_sub(1)),
                previous: None,
                assigned_seq: None,
                excluded: false,
                health: Counters::default(),
            })
            .collect();
        let stages = plan
            .iter()
            .map(|p| Stage {
                stage: p.stage,
                end: p.end,
                percent: p.percent,
                state: StageState::Pending,
                started_at_ms: None,
            })
            .collect();
        let eval_running_elsewhere = self
            .state
            .rollouts
            .iter()
            .any(|r| r.phase.is_active() && r.checkpoint == req.checkpoint && r.eval == EvalStatus::Running);
        let mut rollout = Rollout {
            id,
            group: g.to_owned(),
            checkpoint: req.checkpoint.clone(),
            stable_before,
            gate,
            min_episodes,
            stages,
            robots,
            current: 0,
            phase: RolloutPhase::Running,
            paused_at_ms: None,
            eval: req.eval.clone().map_or(EvalStatus::Running, EvalStatus::Known),
            timeline: Vec::new(),
            started_at_ms: now_ms,
            ended_at_ms: None,
        };
        let plan_text: Vec<String> =
            plan.iter().map(|p| format!("{} to {}%", super::judge::stage_name(p.stage), p.percent)).collect();
        rollout.log(
            now_ms,
            format!(
                "started: {} to group {g} ({} robots; {}); gate \"{}\" over {min_episodes} episodes per stage; stable {}",
                rollout.checkpoint,
                eligible.len(),
                plan_text.join(", "),
                rollout.gate,
                rollout.stable_before.as_ref().map_or("none".to_owned(), CheckpointId::to_string),
            ),
        );
        if !skipped.is_empty() {
            rollout.log(now_ms, format!("left out: {}", skipped.join(", ")));
        }
        match &rollout.eval {
            EvalStatus::Known(s) => rollout.log(now_ms, format!("evaluation from the manifest: {}", describe_eval(s))),
            _ => {
                rollout.log(now_ms, "the manifest has no evaluation: evaluating on the workers during the canary");
                if !eval_running_elsewhere {
                    out.evaluate.push(rollout.checkpoint.clone());
                }
            }
        }
        self.state.rollouts.push(rollout);
        let i = self.state.rollouts.len() - 1;
        out.persist = true;
        // A known evaluation that fails the gate ends the rollout before any robot gets it.
        if !self.judge(i, now_ms, out) {
            self.release(i, 0, now_ms);
            self.reconcile_all(now_ms, out);
            self.judge(i, now_ms, out);
        }
        self.reply_with(i)
    }

    fn pause(&mut self, id: Option<&RolloutId>, now_ms: u64, out: &mut Output) -> RolloutReply {
        let i = match self.find(id, Implied::Active) {
            Ok(i) => i,
            Err(e) => return e,
        };
        let r = &mut self.state.rollouts[i];
        if r.phase != RolloutPhase::Running {
            return fail(AdminErrorKind::Conflict, format!("rollout {} is not running (it is {:?})", r.id, r.phase));
        }
        r.phase = RolloutPhase::Paused;
        r.paused_at_ms = Some(now_ms);
        r.log(now_ms, "paused by the operator: no promotion until resumed (robots keep what they have)");
        out.persist = true;
        self.reply_with(i)
    }

    fn resume(&mut self, id: Option<&RolloutId>, now_ms: u64, out: &mut Output) -> RolloutReply {
        let i = match self.find(id, Implied::Active) {
            Ok(i) => i,
            Err(e) => return e,
        };
        let r = &mut self.state.rollouts[i];
        let Some(paused_at) = r.paused_at_ms.filter(|_| r.phase == RolloutPhase::Paused) else {
            return fail(AdminErrorKind::Conflict, format!("rollout {} is not paused (it is {:?})", r.id, r.phase));
        };
        r.phase = RolloutPhase::Running;
        r.paused_at_ms = None;
        let current = r.current;
        if let Some(started) = r.stages.get_mut(current).and_then(|s| s.started_at_ms.as_mut()) {
            *started = started.saturating_add(now_ms.saturating_sub(paused_at));
        }
        r.log(now_ms, "resumed by the operator");
        out.persist = true;
        self.judge(i, now_ms, out);
        self.reply_with(i)
    }

    fn rollback_command(&mut self, id: Option<&RolloutId>, now_ms: u64, out: &mut Output) -> RolloutReply {
        let i = match self.find(id, Implied::ActiveOrLastCompleted) {
            Ok(i) => i,
            Err(e) => return e,
        };
        let r = &self.state.rollouts[i];
        if r.phase.is_active() {
            self.rollback(i, "rolled back by the operator", now_ms, out);
            return self.reply_with(i);
        }
        let group = self.state.groups.get(&r.group);
        if r.phase != RolloutPhase::Completed || group.and_then(|g| g.stable_rollout.as_ref()) != Some(&r.id) {
            return fail(
                AdminErrorKind::Conflict,
                format!(
                    "rollout {} cannot be rolled back: only an active rollout or the one that made its group's current stable checkpoint can",
                    r.id
                ),
            );
        }
        let Some(previous) = group.and_then(|g| g.previous.clone()) else {
            return fail(
                AdminErrorKind::Conflict,
                format!("group {} has no earlier stable checkpoint to return to", r.group),
            );
        };
        let gname = r.group.clone();
        if let Some(g) = self.state.groups.get_mut(&gname) {
            g.stable = Some(previous.clone());
            g.stable_rollout = g.previous_rollout.take();
            g.previous = None;
            g.stable_since_ms = now_ms;
        }
        let r = &mut self.state.rollouts[i];
        r.phase = RolloutPhase::RolledBack;
        r.ended_at_ms = Some(now_ms);
        for s in r.stages.iter_mut() {
            s.state = StageState::RolledBack;
        }
        r.log(now_ms, format!("rolled back by the operator after completion: group {gname} returns to {previous}"));
        out.persist = true;
        self.reconcile_all(now_ms, out);
        self.reply_with(i)
    }

    /// The pin target an operator meant: a bare name is a known robot if there is one, else a group.
    fn resolve_target(&self, target: PinTarget) -> PinTarget {
        match target {
            PinTarget::Name(n) => match RobotId::new(n.as_str()) {
                Ok(r) if self.state.robots.contains_key(&r) => PinTarget::Robot(r),
                _ => PinTarget::Group(n),
            },
            t => t,
        }
    }

    fn pin(&mut self, target: PinTarget, checkpoint: CheckpointId, now_ms: u64, out: &mut Output) -> RolloutReply {
        let target = self.resolve_target(target);
        let affected: Vec<RobotId> = match &target {
            PinTarget::Robot(r) => vec![r.clone()],
            PinTarget::Group(g) => {
                if let Some(r) = self.state.rollouts.iter().find(|r| r.phase.is_active() && &r.group == g) {
                    return fail(
                        AdminErrorKind::Conflict,
                        format!("rollout {} is active in group {g}: abort it first", r.id),
                    );
                }
                let members = self.state.robots.iter().filter(|(_, rec)| groups_of(rec).contains(&g.as_str()));
                members.map(|(r, _)| r.clone()).collect()
            }
            PinTarget::Name(_) => return fail(AdminErrorKind::BadRequest, "unresolved pin target"),
        };
        let pins = &mut self.state.pins;
        match pins.iter().position(|p| p.target == target) {
            Some(at) => pins[at].checkpoint = checkpoint.clone(),
            None if pins.len() >= MAX_REPLY_PINS => {
                return fail(AdminErrorKind::Busy, format!("{MAX_REPLY_PINS} pins exist already"));
            }
            None => {
                pins.push(PinView { target: target.clone(), checkpoint: checkpoint.clone() });
                pins.sort_by(|a, b| a.target.cmp(&b.target));
            }
        }
        for r in self.state.rollouts.iter_mut().filter(|r| r.phase.is_active()) {
            for robot in &affected {
                if let Some(rr) = r.robot_mut(robot).filter(|rr| !rr.excluded) {
                    rr.excluded = true;
                    r.log(now_ms, format!("{robot} pinned to {checkpoint}: left out of the rollout from now on"));
                }
            }
        }
        out.persist = true;
        let before = out.desired.len();
        self.reconcile_all(now_ms, out);
        let robots = out.desired[before..].iter().map(|d| d.robot.clone()).collect();
        tracing::info!(%target, %checkpoint, "pinned");
        RolloutReply::Ok(RolloutOutcome::Pinned { pin: PinView { target, checkpoint }, robots })
    }

    fn unpin(&mut self, target: PinTarget, now_ms: u64, out: &mut Output) -> RolloutReply {
        let pins = &self.state.pins;
        let found = match &target {
            PinTarget::Name(n) => pins.iter().position(|p| match &p.target {
                PinTarget::Robot(r) => r.as_str() == n,
                PinTarget::Group(g) => g == n,
                PinTarget::Name(_) => false,
            }),
            t => pins.iter().position(|p| &p.target == t),
        };
        let Some(at) = found else {
            return fail(AdminErrorKind::NotFound, format!("no pin on {target}"));
        };
        let pin = self.state.pins.remove(at);
        out.persist = true;
        let before = out.desired.len();
        self.reconcile_all(now_ms, out);
        let robots = out.desired[before..].iter().map(|d| d.robot.clone()).collect();
        tracing::info!(target = %pin.target, "unpinned");
        RolloutReply::Ok(RolloutOutcome::Unpinned { pin, robots })
    }
}
