//! The control loop on the built-in simulator with real (randomly initialised) `small`
//! policies: commands are finite and inside the limits and every tick is recorded with its
//! provenance; overruns stop the robot and are counted; non-finite actions stop it, reject the
//! checkpoint and revert to the previous one mid-episode; `BetweenEpisodes` swaps only at an
//! episode boundary while `NextTick` swaps at once; a full spool leaves the robot driving.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod agent_common;

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};

use agent_common::*;
use navifleet_agent::config::AgentConfig;
use navifleet_agent::control::{ControlReport, ControlSettings, Shared, SharedPilot, run_control};
use navifleet_agent::environment::{EndReason, Environment};
use navifleet_agent::recorder::Recorder;
use navifleet_agent::simenv::SimEnvironment;
use navifleet_agent::slots::{Event, Slot, Slots};
use navifleet_agent::spool::{Spool, SpoolConfig};
use navifleet_agent::status::{StatusInputs, build_status};
use navifleet_dataset::{ControlSource, EpisodeReader, Source};
use navifleet_protocol::{AgentState, CheckpointId, FleetDesired, RolloutId, RolloutStage, SwapPolicy};

fn slot(p: &SharedPilot) -> Slot<SharedPilot> {
    Slot { checkpoint: p.checkpoint().clone(), rollout: None, model: p.clone() }
}

fn shared(cfg: &AgentConfig, active: &SharedPilot, previous: Option<&SharedPilot>) -> Arc<Shared> {
    let mut slots = Slots::new(cfg.backoff());
    slots.restore(Some(slot(active)), previous.map(slot), 0, None);
    Arc::new(Shared::new(slots, 64))
}

fn spool(dir: &Path, limit: u64, reserve: u64) -> Arc<Spool> {
    Spool::open(&dir.join("spool"), SpoolConfig { limit_bytes: limit, reserve_bytes: reserve }).unwrap()
}

fn drive(
    cfg: &AgentConfig,
    env: &mut dyn Environment,
    shared: &Shared,
    spool: Option<Arc<Spool>>,
    episodes: u64,
) -> ControlReport {
    let mut recorder = Recorder::new(spool, robot(), cfg.agent.groups.clone(), cfg.recording.jpeg_quality);
    run_control(env, shared, &mut recorder, &ControlSettings::from_config(cfg), &AtomicBool::new(false), episodes)
        .unwrap()
}

/// Per pending episode (oldest first): the checkpoint of every recorded tick.
fn recorded_checkpoints(spool: &Spool) -> Vec<Vec<String>> {
    spool
        .pending()
        .iter()
        .map(|p| {
            let r = EpisodeReader::open(&p.path).unwrap();
            r.frames().iter().map(|f| f.policy.as_ref().unwrap().checkpoint_id.clone()).collect()
        })
        .collect()
}

#[test]
fn a_small_policy_drives_within_limits_and_every_tick_is_recorded() {
    init_logs();
    let dir = tempfile::tempdir().unwrap();
    let cfg = test_config(dir.path());
    let a = pilot(ck(1), &cfg);
    let shared = shared(&cfg, &a, None);
    let spool = spool(dir.path(), 1 << 30, 1 << 20);
    let mut env = sim(&cfg);
    let seen = env.seen.clone();
    let report = drive(&cfg, &mut env, &shared, Some(spool.clone()), 2);
    assert_eq!((report.episodes, report.recorded, report.overruns), (2, 2, 0));
    let seen = seen.lock().unwrap().clone();
    assert_eq!(seen.len() as u64, report.ticks);
    for s in &seen {
        let c = s.asked;
        assert!(c.v.is_finite() && c.w.is_finite(), "{s:?}");
        assert!((0.0..=cfg.control.max_v).contains(&c.v) && c.w.abs() <= cfg.control.max_w, "{s:?}");
        assert_eq!(s.applied.source, ControlSource::Policy);
    }
    assert!(seen.iter().any(|s| s.asked.v != 0.0 || s.asked.w != 0.0), "a random policy still moves the robot");

    let pending = spool.pending();
    assert_eq!(pending.len(), 2);
    for (i, p) in pending.iter().enumerate() {
        assert_eq!(p.checkpoint, Some(ck(1)));
        let reader = EpisodeReader::open(&p.path).unwrap();
        let meta = reader.meta();
        assert_eq!(meta.source, Source::Fleet);
        assert_eq!(meta.robot_id.as_deref(), Some("bot-7"));
        assert_eq!(meta.checkpoint_id, Some(ck(1).to_string()));
        assert_eq!(meta.world_id, Some(format!("sim-indoor-w1-basic-t{i}")));
        // The synth recorder's spacing and rate: max_v / control_hz, control_hz.
        assert_eq!((meta.metric_waypoint_spacing, meta.control_rate_hz), (0.3 / 4.0, 4.0));
        for (k, v) in [("sim.scene", "indoor"), ("sim.task", "basic"), ("policy.k", "2"), ("policy.prior", "gaussian")]
        {
            assert_eq!(meta.extra.get(k).map(String::as_str), Some(v), "{k}");
        }
        assert_eq!(meta.extra["agent.groups"], "canary,lab");
        assert!(meta.extra.contains_key("agent.version") && meta.outcome.is_some());
        // Known only at the end: why the episode ended and the environment's final state.
        let termination = meta.extra.get("termination").map(String::as_str).unwrap_or_default();
        let known = ["goal_reached", "timeout", "stuck", "cancelled", "policy_at_goal", "step_cap", "interrupted"];
        assert!(known.contains(&termination), "termination {termination:?} in {:?}", meta.extra);
        assert!(meta.extra.contains_key("sim.final_goal_distance_m"), "{:?}", meta.extra);
        let ticks: Vec<_> = seen.iter().filter(|s| s.episode == i).collect();
        assert_eq!(reader.len(), ticks.len(), "one recorded step per tick");
        for (f, s) in reader.frames().iter().zip(&ticks) {
            let cmd = f.cmd.unwrap();
            assert_eq!((cmd.linear_x, cmd.angular_z), (s.applied.command.v, s.applied.command.w));
            let p = f.policy.as_ref().unwrap();
            assert_eq!(p.waypoints.len(), 8, "the followed chunk, in metres");
            assert!(p.latency_ms > 0.0 && !p.intervention && p.source == ControlSource::Policy);
        }
        let stamps: Vec<u64> = reader.frames().iter().map(|f| f.stamp_ns).collect();
        assert!(stamps.windows(2).all(|w| w[0] < w[1]));
    }
    let slots = shared.slots();
    assert_eq!(slots.counters().episodes, 2);
    assert!(!slots.in_episode());
}

#[test]
fn overruns_stop_the_robot_are_counted_and_reject_the_checkpoint() {
    init_logs();
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = test_config(dir.path());
    cfg.control.latency_budget_ms = Some(1);
    cfg.control.health_min_ticks = 4;
    cfg.control.max_overrun_fraction = 0.5;
    let (a, b) = (pilot(ck(1), &cfg), pilot(ck(2), &cfg));
    let shared = shared(&cfg, &a, Some(&b));
    let mut env = sim(&cfg);
    let seen = env.seen.clone();
    let report = drive(&cfg, &mut env, &shared, None, 1);
    let seen = seen.lock().unwrap().clone();
    assert_eq!(report.ticks, 8);
    // Every inference takes more than 1 ms: every tick stops the robot and is counted.
    assert!(seen.iter().all(|s| s.asked.v == 0.0 && s.asked.w == 0.0), "{seen:?}");
    assert_eq!(report.overruns, 8);
    assert_eq!(shared.metrics().overruns, 8);
    let slots = shared.slots();
    let rejected = slots.rejected().unwrap();
    assert_eq!(rejected.checkpoint, ck(1));
    assert!(rejected.reason.contains("overran"), "{}", rejected.reason);
    assert_eq!(slots.active().unwrap().checkpoint, ck(2), "reverted to the previous checkpoint");
}

#[test]
fn non_finite_actions_stop_reject_and_revert_mid_episode() {
    init_logs();
    let dir = tempfile::tempdir().unwrap();
    let cfg = test_config(dir.path());
    let good = pilot(ck(1), &cfg);
    let bad: SharedPilot = Arc::new(NanAfter { inner: pilot(ck(2), &cfg), after: 2 });
    let shared = shared(&cfg, &bad, Some(&good));
    let spool = spool(dir.path(), 1 << 30, 1 << 20);
    let mut env = sim(&cfg);
    let seen = env.seen.clone();
    let report = drive(&cfg, &mut env, &shared, Some(spool.clone()), 1);
    assert_eq!(report.ticks, 8, "the episode goes on with the previous checkpoint");
    let seen = seen.lock().unwrap().clone();
    assert_eq!((seen[2].asked.v, seen[2].asked.w), (0.0, 0.0), "the non-finite tick stops the robot");
    let slots = shared.slots();
    assert_eq!(slots.rejected().unwrap().checkpoint, ck(2));
    assert!(slots.rejected().unwrap().reason.contains("non-finite"));
    assert_eq!(slots.active().unwrap().checkpoint, ck(1));
    let ticks = &recorded_checkpoints(&spool)[0];
    let (b, g) = (ck(2).to_string(), ck(1).to_string());
    assert_eq!(ticks[..3], [b.clone(), b.clone(), b], "ticks 0-2 ran the bad checkpoint");
    assert!(ticks[3..].iter().all(|c| *c == g), "{ticks:?}");
    // The status reports the rejection while the robot keeps running.
    let metrics = shared.metrics().clone();
    let robot = robot();
    let status = build_status(&StatusInputs {
        robot: &robot,
        groups: &[],
        slots: &slots,
        metrics: &metrics,
        spool: Some(spool.usage()),
        uptime_ms: 1,
    });
    assert_eq!(
        (status.state, status.rejected.clone(), status.active.clone()),
        (AgentState::Running, Some(ck(2)), Some(ck(1)))
    );
    assert!(status.message.contains("non-finite"), "{}", status.message);
    assert_eq!(status.spool_episodes, 1);
}

fn desired(seq: u64, checkpoint: CheckpointId, swap: SwapPolicy) -> FleetDesired {
    FleetDesired {
        robot: robot(),
        seq,
        checkpoint,
        rollout: RolloutId::new("wave-1").unwrap(),
        stage: RolloutStage::Wave(1),
        swap,
    }
}

/// Runs two episodes; at tick 3 of the first, a desired state for `b` arrives and `b` becomes
/// ready (as the loader would report it). Returns the recorded checkpoints per episode.
fn swap_during_first_episode(swap: SwapPolicy) -> (Vec<Vec<String>>, Arc<Shared>) {
    let dir = tempfile::tempdir().unwrap();
    let cfg = test_config(dir.path());
    let (a, b) = (pilot(ck(1), &cfg), pilot(ck(2), &cfg));
    let shared = shared(&cfg, &a, None);
    let spool = spool(dir.path(), 1 << 30, 1 << 20);
    let mut env = sim(&cfg);
    let (hook_shared, standby) = (shared.clone(), Mutex::new(Some(b)));
    env.hook = Some(Box::new(move |episode, tick| {
        if (episode, tick) == (0, 3)
            && let Some(b) = standby.lock().unwrap().take()
        {
            hook_shared.handle(Event::Desired(desired(1, ck(2), swap)));
            hook_shared.handle(Event::Fetched { seq: 1 });
            hook_shared.handle(Event::Ready { seq: 1, model: b });
        }
    }));
    drive(&cfg, &mut env, &shared, Some(spool.clone()), 2);
    (recorded_checkpoints(&spool), shared)
}

#[test]
fn between_episodes_swaps_at_the_boundary_and_next_tick_at_once() {
    init_logs();
    let (a, b) = (ck(1).to_string(), ck(2).to_string());
    let (episodes, shared) = swap_during_first_episode(SwapPolicy::BetweenEpisodes);
    assert!(episodes[0].iter().all(|c| *c == a), "first episode stays on the old checkpoint: {:?}", episodes[0]);
    assert!(episodes[1].iter().all(|c| *c == b), "second episode runs the new one: {:?}", episodes[1]);
    {
        let slots = shared.slots();
        assert_eq!(
            (slots.active().unwrap().checkpoint.clone(), slots.previous().unwrap().checkpoint.clone()),
            (ck(2), ck(1))
        );
        assert_eq!(slots.active().unwrap().rollout.as_ref().unwrap().as_str(), "wave-1");
    }

    let (episodes, _) = swap_during_first_episode(SwapPolicy::NextTick);
    assert!(episodes[0][..4].iter().all(|c| *c == a), "{:?}", episodes[0]);
    assert!(episodes[0][4..].iter().all(|c| *c == b), "swapped on the next tick: {:?}", episodes[0]);
}

#[test]
fn a_full_spool_keeps_the_robot_driving_and_degrades_the_status() {
    init_logs();
    let dir = tempfile::tempdir().unwrap();
    let cfg = test_config(dir.path());
    let a = pilot(ck(1), &cfg);
    let shared = shared(&cfg, &a, None);
    // Room for one short episode: the second one begins with too little space.
    let spool = spool(dir.path(), 60_000, 60_000);
    let mut env = sim(&cfg);
    let report = drive(&cfg, &mut env, &shared, Some(spool.clone()), 2);
    assert_eq!((report.episodes, report.recorded, report.ticks), (2, 1, 16));
    let metrics = shared.metrics().clone();
    assert!(metrics.spool_full && metrics.skipped_full == 1);
    let slots = shared.slots();
    let robot = robot();
    let status = build_status(&StatusInputs {
        robot: &robot,
        groups: &[],
        slots: &slots,
        metrics: &metrics,
        spool: Some(spool.usage()),
        uptime_ms: 1,
    });
    assert_eq!(status.state, AgentState::Degraded);
    assert!(status.message.contains("spool full"), "{}", status.message);
    assert_eq!(status.episodes, 2, "both episodes count for the checkpoint");
}

#[test]
fn stopping_interrupts_the_episode_and_still_records_it() {
    init_logs();
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = test_config(dir.path());
    cfg.control.max_steps = 0;
    let a = pilot(ck(1), &cfg);
    let shared = shared(&cfg, &a, None);
    let spool = spool(dir.path(), 1 << 30, 1 << 20);
    let stop = Arc::new(AtomicBool::new(false));
    let mut env = Capture::new(SimEnvironment::new(&cfg.environment.sim, 4.0).unwrap());
    let ends = env.ends.clone();
    let flag = stop.clone();
    env.hook = Some(Box::new(move |_, tick| {
        if tick == 4 {
            flag.store(true, std::sync::atomic::Ordering::Relaxed);
        }
    }));
    let mut recorder = Recorder::new(Some(spool.clone()), robot(), vec![], 90);
    let report = run_control(&mut env, &shared, &mut recorder, &ControlSettings::from_config(&cfg), &stop, 0).unwrap();
    assert_eq!((report.episodes, report.ticks, report.successes), (1, 5, 0));
    assert_eq!(*ends.lock().unwrap(), vec![EndReason::Interrupted]);
    let pending = spool.pending();
    assert_eq!(pending.len(), 1);
    let reader = EpisodeReader::open(&pending[0].path).unwrap();
    assert_eq!(reader.len(), 5);
    assert!(!reader.meta().outcome.unwrap().success && !pending[0].success);
}

#[test]
fn operator_takeovers_are_recorded_as_interventions() {
    init_logs();
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = test_config(dir.path());
    cfg.control.max_steps = 60;
    cfg.environment.sim.operator.enabled = true;
    cfg.environment.sim.operator.takeover_ticks = 4;
    // A policy that drives in circles strays from the route: the expert takes over, repeatedly.
    let circling: SharedPilot =
        Arc::new(Scripted { id: ck(5), command: navifleet_policy::navigate::VelocityCommand { v: 0.3, w: 0.4 } });
    let shared = shared(&cfg, &circling, None);
    let spool = spool(dir.path(), 1 << 30, 1 << 20);
    let mut env = sim(&cfg);
    let seen = env.seen.clone();
    drive(&cfg, &mut env, &shared, Some(spool.clone()), 1);
    let seen = seen.lock().unwrap().clone();
    let expert: Vec<bool> = seen.iter().map(|s| s.applied.source == ControlSource::Expert).collect();
    let takeovers =
        expert.iter().zip(std::iter::once(&false).chain(&expert)).filter(|(now, before)| **now && !**before).count();
    assert!(takeovers >= 1 && expert.iter().any(|e| !e), "{expert:?}");
    let pending = spool.pending();
    assert_eq!(pending[0].interventions as usize, takeovers, "interventions count takeovers, not ticks");
    assert_eq!(shared.slots().counters().interventions, takeovers as u64);
    let reader = EpisodeReader::open(&pending[0].path).unwrap();
    for (f, s) in reader.frames().iter().zip(&seen) {
        let p = f.policy.as_ref().unwrap();
        assert_eq!(p.intervention, s.applied.source == ControlSource::Expert);
        assert_eq!(p.source, s.applied.source);
        // The policy's own prediction is kept beside the expert's command.
        assert_eq!(p.waypoints, vec![[0.05, 0.02]; 8]);
        let c = f.cmd.unwrap();
        assert_eq!((c.linear_x, c.angular_z), (s.applied.command.v, s.applied.command.w));
    }
    assert_eq!(reader.meta().extra["sim.operator"], "hg_dagger_expert");
}
