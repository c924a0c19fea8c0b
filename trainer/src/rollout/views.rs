//! Snapshots of the controller for the admin CLI: a [`RolloutView`] per rollout (stages, robots,
//! gate values against thresholds, timeline) and the fleet table ([`RobotView`]s and pins).

use navifleet_protocol::{EvalStatus, GateValue, RobotView, RolloutOutcome, RolloutView, StageView};

use super::controller::{Controller, groups_of};
use super::gate::eval_value;
use super::state::Rollout;

impl Controller {
    /// The view of one rollout.
    pub fn rollout_view(&self, r: &Rollout) -> RolloutView {
        let stages = r
            .stages
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let robots: Vec<_> = r.stage_robots(i).collect();
                let ready = robots
                    .iter()
                    .filter(|rr| {
                        let status = self.state.robots.get(&rr.robot).and_then(|rec| rec.status.as_ref());
                        status.and_then(|s| s.active.as_ref()) == Some(&r.checkpoint)
                    })
                    .count() as u32;
                StageView {
                    stage: s.stage,
                    percent: s.percent,
                    robots: robots.iter().map(|rr| rr.robot.clone()).collect(),
                    state: s.state,
                    ready,
                    episodes: robots.iter().map(|rr| rr.health.total().episodes).sum(),
                    started_at_ms: s.started_at_ms,
                }
            })
            .collect();
        let health = self.health(r, Self::exposed(r));
        let gate_values = r
            .gate
            .conditions
            .iter()
            .map(|&condition| GateValue {
                condition,
                health: health.value(condition.metric),
                eval: match &r.eval {
                    EvalStatus::Known(s) => eval_value(s, condition.metric),
                    EvalStatus::Running | EvalStatus::Failed(_) => None,
                },
            })
            .collect();
        RolloutView {
            id: r.id.clone(),
            group: r.group.clone(),
            checkpoint: r.checkpoint.clone(),
            stable: r.stable_before.clone(),
            phase: r.phase,
            current: r.phase.is_active().then(|| r.stages.get(r.current).map(|s| s.stage)).flatten(),
            stages,
            gate: r.gate.clone(),
            min_episodes: r.min_episodes,
            gate_values,
            episodes: health.tally.episodes,
            eval: r.eval.clone(),
            timeline: r.timeline.clone(),
            started_at_ms: r.started_at_ms,
            ended_at_ms: r.ended_at_ms,
        }
    }

    /// The fleet table: every robot, sorted by id, and every pin.
    pub fn fleet_view(&self) -> RolloutOutcome {
        let robots = self
            .state
            .robots
            .iter()
            .map(|(robot, rec)| {
                let s = rec.status.as_ref();
                let groups = groups_of(rec);
                RobotView {
                    robot: robot.clone(),
                    online: rec.online,
                    groups: s.map(|s| s.groups.clone()).unwrap_or_default(),
                    active: s.and_then(|s| s.active.clone()),
                    standby: s.and_then(|s| s.standby.clone()),
                    state: s.map(|s| s.state),
                    latency_p50_us: s.map_or(0, |s| s.latency_p50_us),
                    latency_p99_us: s.map_or(0, |s| s.latency_p99_us),
                    episodes: s.map_or(0, |s| s.episodes),
                    successes: s.map_or(0, |s| s.successes),
                    collisions: s.map_or(0, |s| s.collisions),
                    spool_episodes: s.map_or(0, |s| s.spool_episodes),
                    spool_bytes: s.map_or(0, |s| s.spool_bytes),
                    last_seen_ms: rec.last_seen_ms,
                    desired: rec.desired.as_ref().map(|d| d.checkpoint.clone()),
                    desired_stage: rec.desired.as_ref().map(|d| d.stage),
                    desired_rollout: rec.desired.as_ref().map(|d| d.rollout.clone()),
                    pinned: self.pin_for(robot, &groups).is_some(),
                    message: s.map(|s| s.message.clone()).unwrap_or_default(),
                }
            })
            .collect();
        RolloutOutcome::Fleet { robots, pins: self.state.pins.clone() }
    }
}
