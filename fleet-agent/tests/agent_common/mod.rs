//! Shared by the agent runtime tests: small real policies, pilots that misbehave on purpose, a
//! test configuration, and an environment wrapper that captures (and can act on) every tick.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::sync::{Arc, Mutex};

use burn::tensor::Device;
use navifleet_agent::config::AgentConfig;
use navifleet_agent::environment::{
    Applied, EndReason, EnvInfo, Environment, EpisodeOutcome, EpisodeStart, Observation,
};
use navifleet_agent::pilot::{Navigate, Pilot, PilotSettings, PolicyPilot};
use navifleet_agent::simenv::SimEnvironment;
use navifleet_dataset::ImageSize;
use navifleet_policy::checkpoint::{FORMAT_VERSION, PolicySidecar, encode_policy_blob};
use navifleet_policy::navigate::{NavStep, VelocityCommand};
use navifleet_policy::{Policy, PolicyConfig, PriorKind};
use navifleet_protocol::transfer::ManifestDraft;
use navifleet_protocol::{CheckpointId, RobotId, WireActionStats, WirePrior};
use rand::rngs::StdRng;

/// The robot of the tests.
pub fn robot() -> RobotId {
    RobotId::new("bot-7").unwrap()
}

/// A checkpoint id for pilots that are not published.
pub fn ck(n: u8) -> CheckpointId {
    CheckpointId::from_sha256(&[n; 32])
}

/// A randomly initialised `small` policy (each call draws new weights).
pub fn small_policy() -> Policy {
    let cfg = PolicyConfig::small();
    let model = cfg.init_model(&Device::flex()).unwrap();
    Policy::new(cfg, model, None).unwrap()
}

/// A policy blob (what the trainer publishes) of a fresh random `small` policy.
pub fn small_blob() -> Vec<u8> {
    let cfg = PolicyConfig::small();
    let model = cfg.init_model(&Device::flex()).unwrap();
    let side = PolicySidecar {
        format_version: FORMAT_VERSION,
        config: cfg,
        prior: PriorKind::Gaussian,
        has_cvae: false,
        origin: None,
    };
    encode_policy_blob(&side, &model, None).unwrap()
}

/// A manifest draft for [`small_blob`]s.
pub fn draft(step: u64) -> ManifestDraft {
    let cfg = PolicyConfig::small();
    let s = cfg.action_stats;
    ManifestDraft {
        parent: None,
        model_config_json: serde_json::to_string(&cfg).unwrap(),
        action_stats: WireActionStats { min: s.min, max: s.max },
        prior: WirePrior::Gaussian,
        step,
        epoch: 0,
        loader_cursor: Vec::new(),
        eval: None,
        created_at_ms: 1_700_000_000_000 + step,
    }
}

/// Settings that keep a test episode short on a 2-core debug build: a 64x48 camera, k = 2 with
/// 2 candidates, 8 ticks per episode, no wall-clock pacing, a generous latency budget, every
/// folder under `dir`.
pub fn test_config(dir: &Path) -> AgentConfig {
    let mut cfg = AgentConfig::default();
    cfg.agent.robot = robot().to_string();
    cfg.agent.groups = vec!["canary".into(), "lab".into()];
    cfg.checkpoints.trusted_keys.clear();
    cfg.checkpoints.trusted_keys_hex = vec!["00".repeat(32)];
    cfg.checkpoints.cache_dir = dir.join("cache");
    cfg.checkpoints.state_file = dir.join("state.json");
    cfg.spool.dir = dir.join("spool");
    cfg.sampler.k = 2;
    cfg.sampler.candidates = 2;
    cfg.control.max_steps = 8;
    cfg.control.latency_budget_ms = Some(30_000);
    cfg.environment.sim.image_size = "64x48".into();
    cfg.environment.sim.realtime = false;
    cfg.environment.sim.seeds = 3;
    cfg.status.interval_ms = 200;
    cfg
}

/// A pilot over a fresh random small policy, named checkpoint `id`.
pub fn pilot(id: CheckpointId, cfg: &AgentConfig) -> Arc<dyn Pilot> {
    let nav = navifleet_policy::navigate::NavigatorConfig { prior: Some(PriorKind::Gaussian), ..cfg.navigator() };
    Arc::new(PolicyPilot::new(id, small_policy(), nav).unwrap())
}

/// A pilot whose navigator emits non-finite actions from its `after`-th step on.
#[derive(Debug)]
pub struct NanAfter {
    /// The real pilot underneath.
    pub inner: Arc<dyn Pilot>,
    /// Good steps before the first NaN.
    pub after: usize,
}

struct NanNav {
    inner: Box<dyn Navigate>,
    left: usize,
}

impl Navigate for NanNav {
    fn step(&mut self, frame: &[u8], rng: &mut StdRng) -> navifleet_policy::Result<NavStep> {
        let mut s = self.inner.step(frame, rng)?;
        if self.left == 0 {
            s.waypoint = [f64::NAN, 0.0];
            s.command = VelocityCommand { v: f64::NAN, w: 0.0 };
        } else {
            self.left -= 1;
        }
        Ok(s)
    }
}

impl Pilot for NanAfter {
    fn checkpoint(&self) -> &CheckpointId {
        self.inner.checkpoint()
    }
    fn input_size(&self) -> ImageSize {
        self.inner.input_size()
    }
    fn settings(&self) -> PilotSettings {
        self.inner.settings()
    }
    fn navigator(&self, topomap: &[Vec<u8>]) -> navifleet_policy::Result<Box<dyn Navigate>> {
        Ok(Box::new(NanNav { inner: self.inner.navigator(topomap)?, left: self.after }))
    }
}

/// A pilot that always commands the same velocity (a policy that drives in circles), with a
/// finite chunk: deterministic, for tests that need the robot to leave its route.
#[derive(Debug)]
pub struct Scripted {
    /// Its checkpoint id.
    pub id: CheckpointId,
    /// The command of every step.
    pub command: VelocityCommand,
}

struct ScriptedNav(VelocityCommand);

impl Navigate for ScriptedNav {
    fn step(&mut self, _frame: &[u8], _rng: &mut StdRng) -> navifleet_policy::Result<NavStep> {
        Ok(NavStep {
            command: self.0,
            closest_node: 0,
            subgoal_node: 1,
            reached_goal: false,
            waypoint: [0.05, 0.02],
            samples: vec![vec![[0.05, 0.02]; 8]],
            inferred: true,
            inference_time: std::time::Duration::from_micros(10),
        })
    }
}

impl Pilot for Scripted {
    fn checkpoint(&self) -> &CheckpointId {
        &self.id
    }
    fn input_size(&self) -> ImageSize {
        ImageSize { width: 32, height: 24 }
    }
    fn settings(&self) -> PilotSettings {
        PilotSettings { prior: "gaussian".into(), k: 0, candidates: 1 }
    }
    fn navigator(&self, _topomap: &[Vec<u8>]) -> navifleet_policy::Result<Box<dyn Navigate>> {
        Ok(Box::new(ScriptedNav(self.command)))
    }
}

/// What the capture saw on one tick.
#[derive(Debug, Clone, PartialEq)]
pub struct Seen {
    /// Episode index (0-based).
    pub episode: usize,
    /// Tick within the episode.
    pub tick: usize,
    /// The command the agent asked for.
    pub asked: VelocityCommand,
    /// What the environment executed.
    pub applied: Applied,
}

/// A hook run inside `apply` on (episode, tick): lets a test change the slots at an exact tick.
pub type Hook = Box<dyn FnMut(usize, usize) + Send>;

/// Wraps an environment, recording every command and end reason.
pub struct Capture<E> {
    /// The environment driven.
    pub inner: E,
    /// Every tick.
    pub seen: Arc<Mutex<Vec<Seen>>>,
    /// Every end reason.
    pub ends: Arc<Mutex<Vec<EndReason>>>,
    /// Run on every tick.
    pub hook: Option<Hook>,
    episode: usize,
    tick: usize,
}

impl<E> Capture<E> {
    /// A capture around `inner`.
    pub fn new(inner: E) -> Self {
        Self { inner, seen: Arc::default(), ends: Arc::default(), hook: None, episode: 0, tick: 0 }
    }
}

impl<E: Environment> Environment for Capture<E> {
    fn info(&self) -> EnvInfo {
        self.inner.info()
    }
    fn begin(&mut self) -> navifleet_agent::Result<Option<EpisodeStart>> {
        self.tick = 0;
        self.inner.begin()
    }
    fn observe(&mut self) -> navifleet_agent::Result<Observation<'_>> {
        self.inner.observe()
    }
    fn apply(&mut self, command: VelocityCommand) -> navifleet_agent::Result<Applied> {
        let applied = self.inner.apply(command)?;
        self.seen.lock().unwrap().push(Seen { episode: self.episode, tick: self.tick, asked: command, applied });
        if let Some(h) = self.hook.as_mut() {
            h(self.episode, self.tick);
        }
        self.tick += 1;
        Ok(applied)
    }
    fn end(&mut self, reason: &EndReason) -> navifleet_agent::Result<EpisodeOutcome> {
        self.ends.lock().unwrap().push(reason.clone());
        self.episode += 1;
        self.inner.end(reason)
    }
}

/// The simulator of [`test_config`], captured.
pub fn sim(cfg: &AgentConfig) -> Capture<SimEnvironment> {
    Capture::new(SimEnvironment::new(&cfg.environment.sim, cfg.control.rate_hz).unwrap())
}

/// Logs to the test output (`RUST_LOG=debug cargo test ... -- --nocapture`).
pub fn init_logs() {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_test_writer()
        .try_init();
}
