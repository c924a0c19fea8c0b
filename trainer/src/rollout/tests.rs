//! The controller as a state machine, without Zenoh: scripted robots that adopt every desired
//! state at once and report counters on demand, a clock that only moves when told.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use navifleet_protocol::{
    AdminErrorKind, AgentState, CheckpointId, EvalStatus, EvalSummary, FleetDesired, FleetStatus, PinTarget, RobotId,
    RolloutId, RolloutOutcome, RolloutPhase, RolloutReply, RolloutStage, RolloutView, SwapPolicy,
};

use super::controller::{Command, Controller, ControllerConfig, Input, Output, StartRequest};
use super::gate::parse_gate;
use super::state::ControllerState;

const GROUP: &str = "site-a";

fn ck(b: u8) -> CheckpointId {
    CheckpointId::from_sha256(&[b; 32])
}
fn rid(n: u32) -> RobotId {
    RobotId::new(format!("r{n}")).unwrap()
}

fn good_eval() -> EvalSummary {
    EvalSummary {
        episodes: 20,
        success_rate: 0.9,
        collisions_per_episode: 0.1,
        mean_path_length_m: 5.0,
        mean_time_s: 9.0,
    }
}

/// A scripted robot.
#[derive(Debug, Clone)]
struct Agent {
    groups: Vec<String>,
    active: Option<CheckpointId>,
    rollout: Option<RolloutId>,
    desired_seq: u64,
    seq: u64,
    episodes: u64,
    successes: u64,
    collisions: u64,
    rejected: Option<CheckpointId>,
    message: String,
}

impl Agent {
    fn status(&mut self, robot: &RobotId) -> FleetStatus {
        self.seq += 1;
        FleetStatus {
            robot: robot.clone(),
            groups: self.groups.clone(),
            seq: self.seq,
            active: self.active.clone(),
            standby: None,
            desired_seq: self.desired_seq,
            rollout: self.rollout.clone(),
            state: AgentState::Running,
            latency_p50_us: 5_000,
            latency_p99_us: 9_000,
            overruns: 0,
            episodes: self.episodes,
            successes: self.successes,
            collisions: self.collisions,
            interventions: 0,
            spool_bytes: 0,
            spool_episodes: 0,
            rejected: self.rejected.clone(),
            uptime_ms: 1,
            message: self.message.clone(),
        }
    }
}

/// The controller and its fleet.
struct Harness {
    c: Controller,
    now: u64,
    agents: BTreeMap<RobotId, Agent>,
    /// Every desired state published, in order.
    published: Vec<FleetDesired>,
    /// Evaluations asked for.
    evaluations: Vec<CheckpointId>,
    /// Adopt desired states (false: robots ignore them, e.g. offline or stuck).
    adopt: bool,
}

fn config() -> ControllerConfig {
    ControllerConfig {
        canary: 1,
        waves: vec![50, 100],
        gate: parse_gate("success>=0.8,collisions<=0.5").unwrap(),
        min_episodes: 3,
        stage_timeout_ms: 600_000,
        keep_finished: 5,
        max_robots: 100,
    }
}

impl Harness {
    /// `n` robots of [`GROUP`], online, running checkpoint `stable`.
    fn new(n: u32, stable: Option<CheckpointId>) -> Self {
        let mut h = Self {
            c: Controller::new(config(), ControllerState::default()),
            now: 1_000_000,
            agents: BTreeMap::new(),
            published: vec![],
            evaluations: vec![],
            adopt: true,
        };
        for i in 1..=n {
            h.join(rid(i), stable.clone());
        }
        h
    }

    fn join(&mut self, robot: RobotId, active: Option<CheckpointId>) {
        let agent = Agent {
            groups: vec![GROUP.into()],
            active,
            rollout: None,
            desired_seq: 0,
            seq: 0,
            episodes: 0,
            successes: 0,
            collisions: 0,
            rejected: None,
            message: String::new(),
        };
        self.agents.insert(robot.clone(), agent);
        self.input(Input::Online(robot.clone()));
        self.report(&robot);
    }

    fn absorb(&mut self, out: Output) -> Output {
        for d in &out.desired {
            if let Some(prev) = self.published.iter().rev().find(|p| p.robot == d.robot) {
                assert!(d.seq > prev.seq, "seq of {} went from {} to {}", d.robot, prev.seq, d.seq);
            }
            self.published.push(d.clone());
            if self.adopt
                && let Some(a) = self.agents.get_mut(&d.robot)
            {
                if a.active.as_ref() != Some(&d.checkpoint) {
                    a.episodes = 0;
                    a.successes = 0;
                    a.collisions = 0;
                }
                a.active = Some(d.checkpoint.clone());
                a.rollout = Some(d.rollout.clone());
                a.desired_seq = d.seq;
            }
        }
        self.evaluations.extend(out.evaluate.iter().cloned());
        out
    }

    fn input(&mut self, input: Input) -> Output {
        self.now += 100;
        let out = self.c.handle(input, self.now);
        self.absorb(out)
    }

    fn command(&mut self, command: Command) -> RolloutReply {
        self.now += 100;
        let (reply, out) = self.c.command(command, self.now);
        self.absorb(out);
        reply
    }

    fn report(&mut self, robot: &RobotId) -> Output {
        let status = self.agents.get_mut(robot).unwrap().status(robot);
        self.input(Input::Status(Box::new(status)))
    }

    fn report_all(&mut self) {
        let robots: Vec<RobotId> = self.agents.keys().cloned().collect();
        for r in robots {
            self.report(&r);
        }
    }

    /// `n` episodes on `robot`, all successful or all failed, then a status.
    fn episodes(&mut self, robot: &RobotId, n: u64, success: bool) {
        let a = self.agents.get_mut(robot).unwrap();
        a.episodes += n;
        if success {
            a.successes += n;
        } else {
            a.collisions += n;
        }
        self.report(robot);
    }

    fn tick(&mut self) -> Output {
        self.input(Input::Tick)
    }

    fn start(&mut self, checkpoint: CheckpointId, eval: Option<EvalSummary>) -> RolloutView {
        let req = StartRequest {
            checkpoint,
            eval,
            group: GROUP.into(),
            canary: None,
            waves: None,
            gate: None,
            min_episodes: None,
        };
        only_view(self.command(Command::Start(req)))
    }

    /// The newest rollout.
    fn view(&mut self) -> RolloutView {
        match self.command(Command::Status(None)) {
            RolloutReply::Ok(RolloutOutcome::Rollouts(mut v)) if !v.is_empty() => v.remove(v.len() - 1),
            other => panic!("expected rollouts, got {other:?}"),
        }
    }

    /// Every checkpoint `robot` was ever sent.
    fn sent(&self, robot: &RobotId) -> Vec<CheckpointId> {
        self.published.iter().filter(|d| &d.robot == robot).map(|d| d.checkpoint.clone()).collect()
    }

    fn last(&self, robot: &RobotId) -> &FleetDesired {
        self.published.iter().rev().find(|d| &d.robot == robot).unwrap()
    }

    fn timeline(&mut self) -> String {
        self.view().timeline.iter().map(|e| e.text.as_str()).collect::<Vec<_>>().join("\n")
    }
}

fn only_view(reply: RolloutReply) -> RolloutView {
    match reply {
        RolloutReply::Ok(RolloutOutcome::Rollouts(mut v)) if v.len() == 1 => v.remove(0),
        other => panic!("expected one rollout, got {other:?}"),
    }
}

fn failed(reply: RolloutReply) -> AdminErrorKind {
    match reply {
        RolloutReply::Failed { kind, .. } => kind,
        other => panic!("expected a refusal, got {other:?}"),
    }
}

#[test]
fn canary_passes_then_waves_then_complete() {
    let (s, c) = (ck(1), ck(2));
    let mut h = Harness::new(4, Some(s.clone()));
    let v = h.start(c.clone(), Some(good_eval()));
    assert_eq!(v.phase, RolloutPhase::Running);
    assert_eq!(v.stable, Some(s.clone()), "the stable checkpoint is what the robots ran");
    let stages: Vec<(RolloutStage, usize)> = v.stages.iter().map(|s| (s.stage, s.robots.len())).collect();
    assert_eq!(stages, [(RolloutStage::Canary, 1), (RolloutStage::Wave(1), 1), (RolloutStage::Full, 2)]);
    let d = h.last(&rid(1));
    assert_eq!((&d.checkpoint, d.stage, d.swap), (&c, RolloutStage::Canary, SwapPolicy::BetweenEpisodes));
    for r in [2, 3, 4] {
        assert_eq!(h.sent(&rid(r)), std::slice::from_ref(&s), "r{r} is told to keep the stable checkpoint");
    }

    // Not enough episodes yet: no promotion.
    h.episodes(&rid(1), 2, true);
    h.tick();
    assert_eq!(h.view().current, Some(RolloutStage::Canary));
    h.episodes(&rid(1), 1, true);
    h.tick();
    assert_eq!(h.view().current, Some(RolloutStage::Wave(1)));
    assert_eq!(h.last(&rid(2)).checkpoint, c);
    assert_eq!(h.last(&rid(2)).stage, RolloutStage::Wave(1));
    assert_eq!(h.sent(&rid(3)), std::slice::from_ref(&s), "later waves wait");

    h.report(&rid(2)); // the wave's robot now runs it
    h.episodes(&rid(2), 3, true);
    h.tick();
    assert_eq!(h.view().current, Some(RolloutStage::Full));
    for r in [3, 4] {
        h.report(&rid(r));
        h.episodes(&rid(r), 2, true);
    }
    h.tick();
    let v = h.view();
    assert_eq!(v.phase, RolloutPhase::Completed, "{}", h.timeline());
    assert!(h.timeline().contains("canary promoted (3 episodes on 1 robots: success 1, collisions 0"));
    let g = &h.c.state().groups[GROUP];
    assert_eq!((g.stable.as_ref(), g.previous.as_ref()), (Some(&c), Some(&s)));
    assert!(h.c.deployed().contains(&c) && h.c.deployed().contains(&s));

    // A robot joining the group afterwards gets the new stable checkpoint.
    h.join(rid(9), None);
    assert_eq!(h.last(&rid(9)).checkpoint, c);
    assert_eq!(h.last(&rid(9)).stage, RolloutStage::Full);
}

#[test]
fn canary_failing_its_gate_rolls_back_and_later_waves_never_get_it() {
    let (s, c) = (ck(1), ck(2));
    let mut h = Harness::new(3, Some(s.clone()));
    h.start(c.clone(), Some(good_eval()));
    h.episodes(&rid(1), 3, false);
    h.tick();
    let v = h.view();
    assert_eq!(v.phase, RolloutPhase::RolledBack);
    let d = h.last(&rid(1));
    assert_eq!((&d.checkpoint, d.stage, d.swap), (&s, RolloutStage::Rollback, SwapPolicy::NextTick));
    for _ in 0..5 {
        h.report_all();
        h.tick();
    }
    for r in [2, 3] {
        assert!(!h.sent(&rid(r)).contains(&c), "r{r} must never get the failed checkpoint");
    }
    let t = h.timeline();
    assert!(t.contains("rolled back: the health gate fails on the canary over 3 episodes: success 0"), "{t}");
    // The group may get another rollout now.
    assert_eq!(h.start(ck(3), Some(good_eval())).phase, RolloutPhase::Running);
}

#[test]
fn a_rejected_checkpoint_rolls_back_but_not_a_stale_rejection() {
    let (s, c) = (ck(1), ck(2));
    let mut h = Harness::new(2, Some(s.clone()));
    // A rejection from before the robot acted on the rollout's desired state does not count.
    h.adopt = false;
    h.start(c.clone(), Some(good_eval()));
    let a = h.agents.get_mut(&rid(1)).unwrap();
    a.rejected = Some(c.clone());
    h.report(&rid(1));
    h.tick();
    assert_eq!(h.view().phase, RolloutPhase::Running);
    // Now it acted on it and refuses the checkpoint.
    let seq = h.last(&rid(1)).seq;
    let a = h.agents.get_mut(&rid(1)).unwrap();
    a.desired_seq = seq;
    a.message = "manifest signature invalid".into();
    h.report(&rid(1));
    h.adopt = true;
    h.tick();
    let v = h.view();
    assert_eq!(v.phase, RolloutPhase::RolledBack);
    assert!(h.timeline().contains("robot r1 rejected the checkpoint: manifest signature invalid"));
    assert_eq!(h.last(&rid(1)).checkpoint, s);
    assert!(!h.sent(&rid(2)).contains(&c));
}

#[test]
fn the_evaluation_gate_blocks_promotion_and_a_failing_one_rolls_back() {
    let (s, c) = (ck(1), ck(2));
    let mut h = Harness::new(3, Some(s.clone()));
    let v = h.start(c.clone(), None);
    assert_eq!(v.eval, EvalStatus::Running);
    assert_eq!(h.evaluations, std::slice::from_ref(&c), "the controller asks for an evaluation while the canary runs");
    assert_eq!(h.last(&rid(1)).checkpoint, c, "the canary runs during the evaluation");
    h.episodes(&rid(1), 5, true);
    h.tick();
    assert_eq!(h.view().current, Some(RolloutStage::Canary), "no promotion before the evaluation");
    let bad = EvalSummary { success_rate: 0.5, ..good_eval() };
    h.input(Input::EvalFinished { checkpoint: c.clone(), result: Ok(bad) });
    assert_eq!(h.view().phase, RolloutPhase::RolledBack);
    assert!(h.timeline().contains("the evaluation fails the gate: success 0.5 (needs >=0.8)"));
    assert!(!h.sent(&rid(2)).contains(&c));

    // A passing evaluation promotes a canary that already passed its health gate.
    let c2 = ck(3);
    h.start(c2.clone(), None);
    h.episodes(&rid(1), 3, true);
    h.tick();
    h.input(Input::EvalFinished { checkpoint: c2.clone(), result: Ok(good_eval()) });
    assert_eq!(h.view().current, Some(RolloutStage::Wave(1)));
    // An evaluation that cannot run rolls back.
    h.input(Input::Tick);
    let c3 = ck(4);
    h.command(Command::Abort(None));
    h.start(c3.clone(), None);
    h.input(Input::EvalFinished { checkpoint: c3, result: Err("no eval worker".into()) });
    assert!(h.timeline().contains("the evaluation could not be run (no eval worker)"));
}

#[test]
fn pause_stops_promotion_and_the_stage_clock_until_resumed() {
    let (s, c) = (ck(1), ck(2));
    let mut h = Harness::new(3, Some(s));
    h.start(c, Some(good_eval()));
    only_view(h.command(Command::Pause(None)));
    assert_eq!(failed(h.command(Command::Pause(None))), AdminErrorKind::Conflict);
    h.episodes(&rid(1), 3, true);
    h.tick();
    assert_eq!(h.view().phase, RolloutPhase::Paused);
    assert_eq!(h.view().current, Some(RolloutStage::Canary));
    // Paused far longer than the stage timeout: not rolled back, on resume or after.
    h.now += 10 * config().stage_timeout_ms;
    h.tick();
    assert_eq!(h.view().phase, RolloutPhase::Paused);
    let v = only_view(h.command(Command::Resume(None)));
    assert_eq!(v.phase, RolloutPhase::Running);
    assert_eq!(v.current, Some(RolloutStage::Wave(1)), "resume judges at once: {}", h.timeline());
    assert_eq!(failed(h.command(Command::Resume(None))), AdminErrorKind::Conflict);
}

#[test]
fn a_stage_that_times_out_rolls_back() {
    let (s, c) = (ck(1), ck(2));
    let mut h = Harness::new(2, Some(s.clone()));
    h.start(c.clone(), Some(good_eval()));
    h.episodes(&rid(1), 1, true);
    h.now += config().stage_timeout_ms - 1_000;
    h.tick();
    assert_eq!(h.view().phase, RolloutPhase::Running);
    h.now += 2_000;
    h.tick();
    assert_eq!(h.view().phase, RolloutPhase::RolledBack);
    let t = h.timeline();
    assert!(t.contains("the canary was not promoted within 600 s (waiting for 1 of 3 episodes)"), "{t}");
    assert_eq!(h.last(&rid(1)).checkpoint, s);
}

#[test]
fn pinned_robots_and_groups_are_left_out() {
    let (s, c, p) = (ck(1), ck(2), ck(7));
    let mut h = Harness::new(3, Some(s.clone()));
    let reply = h.command(Command::Pin { target: PinTarget::Name("r1".into()), checkpoint: p.clone() });
    match reply {
        RolloutReply::Ok(RolloutOutcome::Pinned { pin, robots }) => {
            assert_eq!(pin.target, PinTarget::Robot(rid(1)), "a known robot's name pins the robot");
            assert_eq!(robots, [rid(1)]);
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(h.last(&rid(1)).checkpoint, p);
    let v = h.start(c.clone(), Some(good_eval()));
    let in_rollout: Vec<RobotId> = v.stages.iter().flat_map(|s| s.robots.clone()).collect();
    assert_eq!(in_rollout, [rid(2), rid(3)], "the pinned robot is not part of the rollout");
    assert_eq!(h.last(&rid(2)).checkpoint, c, "the canary is the first unpinned robot");
    // Run to completion: the pinned robot keeps its pin throughout.
    for _ in 0..4 {
        for r in [2, 3] {
            h.report(&rid(r));
            h.episodes(&rid(r), 3, true);
        }
        h.tick();
    }
    assert_eq!(h.view().phase, RolloutPhase::Completed, "{}", h.timeline());
    assert_eq!(h.sent(&rid(1)), std::slice::from_ref(&p));
    // Unpinned, it joins its group's stable checkpoint.
    match h.command(Command::Unpin(PinTarget::Robot(rid(1)))) {
        RolloutReply::Ok(RolloutOutcome::Unpinned { robots, .. }) => assert_eq!(robots, [rid(1)]),
        other => panic!("{other:?}"),
    }
    assert_eq!(h.last(&rid(1)).checkpoint, c);
    assert_eq!(failed(h.command(Command::Unpin(PinTarget::Robot(rid(1))))), AdminErrorKind::NotFound);
    // A pinned group cannot take a rollout.
    h.command(Command::Pin { target: PinTarget::Group(GROUP.into()), checkpoint: p.clone() });
    for r in 1..=3 {
        assert_eq!(h.last(&rid(r)).checkpoint, p);
    }
    let req = StartRequest {
        checkpoint: ck(9),
        eval: None,
        group: GROUP.into(),
        canary: None,
        waves: None,
        gate: None,
        min_episodes: None,
    };
    assert_eq!(failed(h.command(Command::Start(req))), AdminErrorKind::Conflict);
}

#[test]
fn one_active_rollout_per_group_and_joiners_get_the_stable_checkpoint() {
    let (s, c) = (ck(1), ck(2));
    let mut h = Harness::new(2, Some(s.clone()));
    h.start(c.clone(), Some(good_eval()));
    let req = StartRequest {
        checkpoint: ck(3),
        eval: None,
        group: GROUP.into(),
        canary: None,
        waves: None,
        gate: None,
        min_episodes: None,
    };
    assert_eq!(failed(h.command(Command::Start(req))), AdminErrorKind::Conflict);
    h.join(rid(7), None);
    assert_eq!(h.sent(&rid(7)), std::slice::from_ref(&s), "a robot joining mid-rollout gets the stable checkpoint");
    let v = h.view();
    assert!(v.stages.iter().all(|st| !st.robots.contains(&rid(7))));
    // Rollback after completion returns the group to the previous stable checkpoint.
    for _ in 0..3 {
        for r in [1, 2] {
            h.report(&rid(r));
            h.episodes(&rid(r), 3, true);
        }
        h.tick();
    }
    assert_eq!(h.view().phase, RolloutPhase::Completed, "{}", h.timeline());
    assert_eq!(h.last(&rid(7)).checkpoint, c);
    only_view(h.command(Command::Rollback(None)));
    for r in [1, 2, 7] {
        assert_eq!(h.last(&rid(r)).checkpoint, s, "r{r}");
    }
    assert_eq!(h.c.state().groups[GROUP].stable, Some(s));
    assert_eq!(failed(h.command(Command::Rollback(None))), AdminErrorKind::NotFound);
}

#[test]
fn a_restart_from_the_persisted_state_mid_wave_continues_identically() {
    let (s, c) = (ck(1), ck(2));
    let mut a = Harness::new(5, Some(s));
    a.start(c.clone(), Some(good_eval()));
    a.episodes(&rid(1), 3, true);
    a.tick();
    assert_eq!(a.view().current, Some(RolloutStage::Wave(1)));
    a.report(&rid(2));
    a.report(&rid(3));
    a.episodes(&rid(2), 1, true);
    // The state as the driver saves it, read back as a new daemon reads it.
    let json = serde_json::to_vec(a.c.state()).unwrap();
    let loaded: ControllerState = serde_json::from_slice(&json).unwrap();
    let mut b = Harness {
        c: Controller::new(config(), loaded),
        now: a.now,
        agents: a.agents.clone(),
        published: a.published.clone(),
        evaluations: vec![],
        adopt: true,
    };
    for r in 1..=5 {
        b.input(Input::Online(rid(r)));
        a.input(Input::Online(rid(r)));
    }
    // The restarted controller republishes every robot's desired state, unchanged.
    let restored = b.c.restored(b.now);
    let current: Vec<FleetDesired> = (1..=5).map(|r| a.last(&rid(r)).clone()).collect();
    assert_eq!(restored.desired, current);
    assert!(restored.evaluate.is_empty());
    // Then both see the same inputs and decide the same, step by step.
    let mut steps = 0;
    // (The loop reads the phase from the state: a status command would move only a's clock.)
    while a.c.state().rollouts[0].phase == RolloutPhase::Running {
        steps += 1;
        assert!(steps < 20, "no completion: {}", a.timeline());
        for h in [&mut a, &mut b] {
            for r in 1..=5 {
                h.report(&rid(r));
                h.episodes(&rid(r), 1, true);
            }
        }
        let (oa, ob) = (a.tick(), b.tick());
        assert_eq!(oa, ob, "step {steps}");
        assert_eq!(a.published, b.published, "step {steps}");
    }
    assert_eq!(a.view().phase, RolloutPhase::Completed);
    assert_eq!(serde_json::to_value(a.c.state()).unwrap(), serde_json::to_value(b.c.state()).unwrap());
}

#[test]
fn start_refusals_are_typed() {
    let mut h = Harness::new(0, None);
    let req = |group: &str| StartRequest {
        checkpoint: ck(2),
        eval: None,
        group: group.into(),
        canary: None,
        waves: None,
        gate: None,
        min_episodes: None,
    };
    assert_eq!(failed(h.command(Command::Start(req(GROUP)))), AdminErrorKind::NotFound, "no robots");
    assert_eq!(failed(h.command(Command::Status(Some(RolloutId::new("r9").unwrap())))), AdminErrorKind::NotFound);
    assert_eq!(failed(h.command(Command::Abort(None))), AdminErrorKind::NotFound);
    h.join(rid(1), Some(ck(2)));
    let mut zero = req(GROUP);
    zero.min_episodes = Some(0);
    assert_eq!(failed(h.command(Command::Start(zero))), AdminErrorKind::BadRequest);
    // Robots that ran nothing: no stable checkpoint; a rollback leaves them on the checkpoint.
    let mut h = Harness::new(1, None);
    h.start(ck(5), Some(good_eval()));
    h.command(Command::Abort(None));
    assert!(h.timeline().contains("no earlier checkpoint to return to: r1 keep"));
    assert_eq!(h.sent(&rid(1)), [ck(5)]);
}
