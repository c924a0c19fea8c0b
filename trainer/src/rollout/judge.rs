//! Judging stages: promotion when the stage's robots run the checkpoint and both gates pass,
//! automatic rollback on a rejection, a failing gate or a timeout, and the transitions
//! themselves (release, promote, complete, roll back).
//!
//! Checked on every tick for every active rollout, in this order:
//! 1. a robot that received the checkpoint lists it as `rejected` (after acting on the desired
//!    state that gave it the checkpoint) → rollback;
//! 2. the evaluation failed, or its values fail the gate → rollback;
//! 3. the robots of the stages already promoted (still watched) ran at least `min_episodes`
//!    episodes with it and the health gate fails over them → rollback;
//! 4. the current stage's robots ran at least `min_episodes` episodes and the gate fails over
//!    them → rollback;
//! 5. the stage is older than the stage timeout (pauses excluded) → rollback;
//! 6. unless paused: every robot of the stage reports the checkpoint as active, its robots ran
//!    at least `min_episodes` episodes, the health gate holds over them and the evaluation is
//!    known (and passed, see 2) → promote.

use navifleet_protocol::{CheckpointId, EvalStatus, GateMetric, RobotId, RolloutPhase, RolloutStage, StageState};

use super::controller::{Controller, Output, describe_eval};
use super::gate::{NOT_IN_EVAL, Verdict, eval_value, fmt_value, judge};
use super::state::{Rollout, RolloutRobot, Tally};

/// Health of a set of robots with one checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Health {
    /// Their counters, summed.
    pub tally: Tally,
    /// The worst p99 inference latency among those reporting the checkpoint as active, µs.
    pub latency_p99_us: Option<u32>,
}

impl Health {
    /// The value of `metric` (None: no episodes, or no robot reporting latency).
    pub fn value(&self, metric: GateMetric) -> Option<f64> {
        let t = &self.tally;
        let per_episode = |n: u64| (t.episodes > 0).then(|| n as f64 / t.episodes as f64);
        match metric {
            GateMetric::Success => per_episode(t.successes),
            GateMetric::Collisions => per_episode(t.collisions),
            GateMetric::Interventions => per_episode(t.interventions),
            GateMetric::LatencyP99Ms => self.latency_p99_us.map(|us| f64::from(us) / 1000.0),
        }
    }
}

/// What [`Controller::judge`] decided.
enum Decision {
    /// Nothing to do yet.
    Wait,
    /// Roll back, for this reason.
    Rollback(String),
    /// Promote the current stage, with this summary of its gate values.
    Promote(String),
}

/// A stage as operators read it.
pub(super) fn stage_name(stage: RolloutStage) -> String {
    match stage {
        RolloutStage::Canary => "canary".into(),
        RolloutStage::Wave(n) => format!("wave {n}"),
        RolloutStage::Full => "full stage".into(),
        RolloutStage::Rollback => "rollback".into(),
    }
}

fn list(robots: &[&RobotId]) -> String {
    const SHOWN: usize = 10;
    let mut s: Vec<String> = robots.iter().take(SHOWN).map(|r| r.to_string()).collect();
    if robots.len() > SHOWN {
        s.push(format!("and {} more", robots.len() - SHOWN));
    }
    s.join(", ")
}

impl Controller {
    /// The health of `robots` (of rollout `r`) with its checkpoint.
    pub(super) fn health<'a>(&self, r: &Rollout, robots: impl Iterator<Item = &'a RolloutRobot>) -> Health {
        let mut h = Health::default();
        for rr in robots {
            h.tally = h.tally.plus(rr.health.total());
            let status = self.state.robots.get(&rr.robot).and_then(|rec| rec.status.as_ref());
            if let Some(s) = status.filter(|s| s.active.as_ref() == Some(&r.checkpoint)) {
                h.latency_p99_us = Some(h.latency_p99_us.map_or(s.latency_p99_us, |l| l.max(s.latency_p99_us)));
            }
        }
        h
    }

    /// Robots of `r` that received the checkpoint and are still judged.
    pub(super) fn exposed(r: &Rollout) -> impl Iterator<Item = &RolloutRobot> {
        r.robots.iter().filter(|rr| rr.received() && !rr.excluded)
    }

    /// Judges every active rollout.
    pub(super) fn judge_all(&mut self, now_ms: u64, out: &mut Output) {
        for i in 0..self.state.rollouts.len() {
            self.judge(i, now_ms, out);
        }
    }

    /// Judges rollout `i` (see the module docs) and carries out the decision; true if it
    /// changed stage or phase.
    pub(super) fn judge(&mut self, i: usize, now_ms: u64, out: &mut Output) -> bool {
        match self.decide(i, now_ms) {
            Decision::Wait => false,
            Decision::Rollback(reason) => {
                self.rollback(i, &reason, now_ms, out);
                true
            }
            Decision::Promote(detail) => {
                self.promote(i, &detail, now_ms, out);
                true
            }
        }
    }

    /// What rollout `i` should do now.
    fn decide(&self, i: usize, now_ms: u64) -> Decision {
        let Some(r) = self.state.rollouts.get(i).filter(|r| r.phase.is_active()) else { return Decision::Wait };
        let c = &r.checkpoint;
        let status = |robot: &RobotId| self.state.robots.get(robot).and_then(|rec| rec.status.as_ref());
        for rr in Self::exposed(r) {
            if let Some(s) = status(&rr.robot)
                && s.rejected.as_ref() == Some(c)
                && rr.assigned_seq.is_some_and(|seq| s.desired_seq >= seq)
            {
                let why = if s.message.is_empty() { String::new() } else { format!(": {}", s.message) };
                return Decision::Rollback(format!("robot {} rejected the checkpoint{why}", rr.robot));
            }
        }
        match &r.eval {
            EvalStatus::Failed(e) => return Decision::Rollback(format!("the evaluation could not be run ({e})")),
            EvalStatus::Known(summary) => {
                if let Verdict::Fail(why) = judge(&r.gate, |m| eval_value(summary, m), &NOT_IN_EVAL) {
                    return Decision::Rollback(format!("the evaluation fails the gate: {}", why.join(", ")));
                }
            }
            EvalStatus::Running => {}
        }
        let earlier = self.health(r, Self::exposed(r).filter(|rr| rr.stage < r.current));
        if earlier.tally.episodes >= r.min_episodes
            && let Verdict::Fail(why) = judge(&r.gate, |m| earlier.value(m), &[])
        {
            let n = earlier.tally.episodes;
            return Decision::Rollback(format!(
                "the health gate fails over {n} episodes of the earlier stages' robots: {}",
                why.join(", ")
            ));
        }
        let Some(stage) = r.stages.get(r.current) else { return Decision::Wait };
        let clock = r.paused_at_ms.unwrap_or(now_ms);
        let started = stage.started_at_ms.unwrap_or(clock);
        let stage_robots: Vec<&RolloutRobot> = r.stage_robots(r.current).filter(|rr| !rr.excluded).collect();
        let not_ready: Vec<&RobotId> = stage_robots
            .iter()
            .filter(|rr| status(&rr.robot).and_then(|s| s.active.as_ref()) != Some(c))
            .map(|rr| &rr.robot)
            .collect();
        let here = self.health(r, stage_robots.iter().copied());
        let verdict = judge(&r.gate, |m| here.value(m), &[]);
        if here.tally.episodes >= r.min_episodes
            && let Verdict::Fail(why) = &verdict
        {
            return Decision::Rollback(format!(
                "the health gate fails on the {} over {} episodes: {}",
                stage_name(stage.stage),
                here.tally.episodes,
                why.join(", ")
            ));
        }
        if clock.saturating_sub(started) > self.cfg.stage_timeout_ms {
            let mut waiting = Vec::new();
            if !not_ready.is_empty() {
                waiting.push(format!("robots not running it: {}", list(&not_ready)));
            }
            if here.tally.episodes < r.min_episodes {
                waiting.push(format!("{} of {} episodes", here.tally.episodes, r.min_episodes));
            }
            if r.eval == EvalStatus::Running {
                waiting.push("the evaluation".into());
            }
            return Decision::Rollback(format!(
                "the {} was not promoted within {} s (waiting for {})",
                stage_name(stage.stage),
                self.cfg.stage_timeout_ms / 1000,
                if waiting.is_empty() { "the health gate".into() } else { waiting.join("; ") }
            ));
        }
        if r.phase == RolloutPhase::Paused {
            return Decision::Wait;
        }
        if stage_robots.is_empty() {
            return Decision::Promote("no robots of the stage are left to judge (all pinned)".into());
        }
        if !not_ready.is_empty() || here.tally.episodes < r.min_episodes {
            return Decision::Wait;
        }
        let detail = match verdict {
            Verdict::Fail(_) | Verdict::Unknown => return Decision::Wait,
            Verdict::Pass => {
                let values: Vec<String> = r
                    .gate
                    .conditions
                    .iter()
                    .filter_map(|g| here.value(g.metric).map(|v| format!("{} {}", g.metric.name(), fmt_value(v))))
                    .collect();
                format!("{} episodes on {} robots: {}", here.tally.episodes, stage_robots.len(), values.join(", "))
            }
        };
        match &r.eval {
            EvalStatus::Known(summary) => Decision::Promote(format!("{detail}; evaluation {}", describe_eval(summary))),
            EvalStatus::Running | EvalStatus::Failed(_) => Decision::Wait,
        }
    }

    /// Marks the current stage promoted and releases the next one, or completes the rollout.
    fn promote(&mut self, i: usize, detail: &str, now_ms: u64, out: &mut Output) {
        let Some(r) = self.state.rollouts.get_mut(i) else { return };
        let cur = r.current;
        let Some(stage) = r.stages.get_mut(cur) else { return };
        stage.state = StageState::Promoted;
        let name = stage_name(stage.stage);
        r.log(now_ms, format!("{name} promoted ({detail})"));
        out.persist = true;
        if cur + 1 >= r.stages.len() {
            self.complete(i, now_ms, out);
        } else {
            self.release(i, cur + 1, now_ms);
            self.reconcile_all(now_ms, out);
        }
    }

    /// Releases stage `s` of rollout `i`: its robots get the checkpoint at the next reconcile.
    pub(super) fn release(&mut self, i: usize, s: usize, now_ms: u64) {
        let previous: Vec<(RobotId, Option<CheckpointId>)> = match self.state.rollouts.get(i) {
            Some(r) => r
                .stage_robots(s)
                .map(|rr| {
                    let rec = self.state.robots.get(&rr.robot);
                    let was = rec.and_then(|rec| {
                        rec.desired
                            .as_ref()
                            .map(|d| d.checkpoint.clone())
                            .or_else(|| rec.status.as_ref()?.active.clone())
                    });
                    (rr.robot.clone(), was)
                })
                .collect(),
            None => return,
        };
        let Some(r) = self.state.rollouts.get_mut(i) else { return };
        r.current = s;
        let Some(stage) = r.stages.get_mut(s) else { return };
        stage.state = StageState::Active;
        stage.started_at_ms = Some(now_ms);
        let (name, percent) = (stage_name(stage.stage), stage.percent);
        for (robot, was) in &previous {
            if let Some(rr) = r.robot_mut(robot) {
                rr.previous = was.clone();
            }
        }
        let ids: Vec<&RobotId> = previous.iter().map(|(r, _)| r).collect();
        let text = format!("{name} released to {} robots ({percent}% of the group): {}", ids.len(), list(&ids));
        r.log(now_ms, text);
    }

    /// Every stage passed: the checkpoint becomes the group's stable one.
    fn complete(&mut self, i: usize, now_ms: u64, out: &mut Output) {
        let Some(r) = self.state.rollouts.get_mut(i) else { return };
        r.phase = RolloutPhase::Completed;
        r.paused_at_ms = None;
        r.ended_at_ms = Some(now_ms);
        r.log(now_ms, format!("completed: {} is the stable checkpoint of group {}", r.checkpoint, r.group));
        let (group, checkpoint, id) = (r.group.clone(), r.checkpoint.clone(), r.id.clone());
        let g = self.state.groups.entry(group).or_default();
        g.previous = g.stable.take();
        g.previous_rollout = g.stable_rollout.take();
        g.stable = Some(checkpoint);
        g.stable_rollout = Some(id);
        g.stable_since_ms = now_ms;
        out.persist = true;
        self.reconcile_all(now_ms, out);
    }

    /// Ends rollout `i` as rolled back: every robot that received the checkpoint is sent the
    /// stable one (reconcile, rule 3); stages not released never will be.
    pub(super) fn rollback(&mut self, i: usize, reason: &str, now_ms: u64, out: &mut Output) {
        let Some(r) = self.state.rollouts.get_mut(i) else { return };
        r.phase = RolloutPhase::RolledBack;
        r.paused_at_ms = None;
        r.ended_at_ms = Some(now_ms);
        for s in r.stages.iter_mut().filter(|s| matches!(s.state, StageState::Active | StageState::Promoted)) {
            s.state = StageState::RolledBack;
        }
        r.log(now_ms, format!("rolled back: {reason}"));
        if r.stable_before.is_none() {
            let stuck: Vec<&RobotId> =
                r.robots.iter().filter(|rr| rr.received() && rr.previous.is_none()).map(|rr| &rr.robot).collect();
            if !stuck.is_empty() {
                let text = format!("no earlier checkpoint to return to: {} keep {}", list(&stuck), r.checkpoint);
                r.log(now_ms, text);
            }
        }
        out.persist = true;
        self.reconcile_all(now_ms, out);
    }
}
