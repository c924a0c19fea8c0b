//! [`SimEnvironment`]: the built-in simulator as an [`Environment`], so an agent runs on a laptop
//! exactly as on a robot (and the tests drive the whole agent without hardware).
//!
//! Episodes cycle through the configured `(scene, world seed, task kind, task seed)`
//! combinations in that nesting order, forever, like the worker's evaluation episodes: the task
//! is `TaskSampler::new(scene, world_seed).sample(task, seed)` made runnable with
//! [`Task::prepare`] (world, expert route, topological map recorded along it, adaptation
//! obstacles). A combination that cannot be sampled or prepared is skipped with a log line.
//!
//! Each tick is the sim's closed loop (`navifleet_sim::EpisodeRunner`) turned inside out so the
//! agent owns the loop: [`Environment::observe`] checks termination (goal radius, time limit, the
//! stuck window) and renders the camera frame; [`Environment::apply`] clips the command to the
//! simulated robot's limits and integrates it for one control period with collisions. The
//! simulated operator ([`operator`]) may take over in `apply`.
//!
//! The simulated robot's control rate must equal the agent's (`control.rate_hz`): each command
//! is held for one period, and the episode is recorded at that rate.

pub mod operator;

use std::collections::BTreeMap;
use std::path::PathBuf;

use navifleet_dataset::ControlSource;
use navifleet_policy::navigate::VelocityCommand;
use navifleet_sim::geometry::dist;
use navifleet_sim::{
    Command, EpisodeSetup, Expert, ExpertConfig, Planner, Point, Renderer, Robot, SceneKind, SimConfig, Task, TaskKind,
    TaskSampler,
};
use serde::{Deserialize, Serialize};

use crate::environment::{
    Applied, EndReason, EnvInfo, Environment, EpisodeOutcome, EpisodeStart, MapNode, Observation, Odometry, Termination,
};
use crate::error::{AgentError, Result};
use crate::task_cycle::TaskCycle;
use operator::{OperatorConfig, SimOperator};

/// `[environment.sim]`: which simulated episodes to run and how.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimEnvConfig {
    /// A simulator TOML (`sim/config/default.toml` layout); default: the simulator's defaults.
    pub config_file: Option<PathBuf>,
    /// Camera resolution `WxH` set over the sim config; 160x120 is what `navifleet-worker synth`
    /// records, so the model sees frames cropped and resized like its training frames.
    pub image_size: String,
    /// Pace ticks at the control rate by the wall clock (a live demo); false runs them back to
    /// back (tests, batch data collection). Default true.
    pub realtime: bool,
    /// Scene families: `indoor`, `outdoor`.
    pub scenes: Vec<String>,
    /// World seeds per scene.
    pub world_seeds: Vec<u64>,
    /// Task kinds: `basic`, `adaptation`.
    pub tasks: Vec<String>,
    /// First task seed.
    pub first_seed: u64,
    /// Task seeds per (scene, world, task): `first_seed .. first_seed + seeds`.
    pub seeds: u64,
    /// The simulated operator (HG-DAgger-style interventions).
    pub operator: OperatorConfig,
}

impl Default for SimEnvConfig {
    fn default() -> Self {
        Self {
            config_file: None,
            image_size: "160x120".into(),
            realtime: true,
            scenes: vec!["indoor".into()],
            world_seeds: vec![1],
            tasks: vec!["basic".into()],
            first_seed: 0,
            seeds: 10,
            operator: OperatorConfig::default(),
        }
    }
}

impl SimEnvConfig {
    /// Names the first bad field.
    pub fn validate(&self) -> Result<()> {
        let p = "environment.sim";
        parse_image_size(&self.image_size).map_err(|r| AgentError::config(format!("{p}.image_size"), r))?;
        for s in &self.scenes {
            parse_scene(s).map_err(|r| AgentError::config(format!("{p}.scenes"), r))?;
        }
        for t in &self.tasks {
            parse_task(t).map_err(|r| AgentError::config(format!("{p}.tasks"), r))?;
        }
        self.cycle().validate(p)?;
        self.operator.validate(&format!("{p}.operator"))
    }

    /// The task lists as the cycle of episodes the agent runs.
    pub fn cycle(&self) -> TaskCycle<'_> {
        TaskCycle {
            scenes: &self.scenes,
            world_seeds: &self.world_seeds,
            tasks: &self.tasks,
            first_seed: self.first_seed,
            seeds: self.seeds,
        }
    }

    /// The simulator config: the file (or defaults) with the camera set to `image_size`.
    pub fn sim_config(&self) -> Result<SimConfig> {
        let mut sim = match &self.config_file {
            Some(path) => SimConfig::load(path)?,
            None => SimConfig::default(),
        };
        let (w, h) =
            parse_image_size(&self.image_size).map_err(|r| AgentError::config("environment.sim.image_size", r))?;
        sim.camera.width = w;
        sim.camera.height = h;
        sim.validate()?;
        Ok(sim)
    }
}

/// `WxH` → (width, height), each 8..=4096.
pub fn parse_image_size(s: &str) -> std::result::Result<(u32, u32), String> {
    let bad = || format!("{s:?} is not WxH (e.g. 160x120)");
    let (w, h) = s.split_once('x').ok_or_else(bad)?;
    let (w, h) = (w.trim().parse::<u32>().map_err(|_| bad())?, h.trim().parse::<u32>().map_err(|_| bad())?);
    if !(8..=4096).contains(&w) || !(8..=4096).contains(&h) {
        return Err(format!("{s:?}: each side must be 8..=4096 pixels"));
    }
    Ok((w, h))
}

/// `indoor` / `outdoor`.
pub fn parse_scene(name: &str) -> std::result::Result<SceneKind, String> {
    SceneKind::ALL
        .into_iter()
        .find(|k| k.name() == name)
        .ok_or_else(|| format!("unknown scene `{name}` (expected indoor or outdoor)"))
}

/// `basic` / `adaptation`.
pub fn parse_task(name: &str) -> std::result::Result<TaskKind, String> {
    match name {
        "basic" => Ok(TaskKind::Basic),
        "adaptation" => Ok(TaskKind::Adaptation),
        other => Err(format!("unknown task `{other}` (expected basic or adaptation)")),
    }
}

fn task_name(kind: TaskKind) -> &'static str {
    match kind {
        TaskKind::Basic => "basic",
        TaskKind::Adaptation => "adaptation",
    }
}

/// One combination of the cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SimEpisode {
    /// Scene family.
    pub scene: SceneKind,
    /// World seed.
    pub world_seed: u64,
    /// Task kind.
    pub task: TaskKind,
    /// Task seed.
    pub seed: u64,
}

/// The running episode.
struct Running {
    episode: SimEpisode,
    task: Task,
    setup: EpisodeSetup,
    robot: Robot,
    /// Position before each applied step (the stuck window looks back over it).
    positions: Vec<Point>,
    operator: Option<SimOperator>,
    last_collided: bool,
}

/// The simulator as an environment (see the module docs).
pub struct SimEnvironment {
    sim: SimConfig,
    cfg: SimEnvConfig,
    cycle: Vec<SimEpisode>,
    next: usize,
    sampler: Option<(SceneKind, u64, TaskSampler)>,
    renderer: Renderer,
    frame: Vec<u8>,
    running: Option<Running>,
}

impl std::fmt::Debug for SimEnvironment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimEnvironment")
            .field("cycle", &self.cycle.len())
            .field("next", &self.next)
            .field("running", &self.running.as_ref().map(|r| r.episode))
            .finish_non_exhaustive()
    }
}

impl SimEnvironment {
    /// An environment cycling through `cfg`'s combinations; the simulated robot must run at
    /// `control_rate_hz`.
    pub fn new(cfg: &SimEnvConfig, control_rate_hz: f64) -> Result<Self> {
        cfg.validate()?;
        let sim = cfg.sim_config()?;
        if (sim.robot.control_hz - control_rate_hz).abs() > 1e-9 {
            return Err(AgentError::config(
                "environment.sim.config_file",
                format!(
                    "the simulated robot runs at robot.control_hz = {} Hz but control.rate_hz is {control_rate_hz}",
                    sim.robot.control_hz
                ),
            ));
        }
        let tasks = cfg.cycle();
        let cycle = (0..tasks.len())
            .filter_map(|n| tasks.nth(n))
            .map(|t| {
                let scene = parse_scene(t.scene).map_err(|r| AgentError::config("environment.sim.scenes", r))?;
                let task = parse_task(t.task).map_err(|r| AgentError::config("environment.sim.tasks", r))?;
                Ok(SimEpisode { scene, world_seed: t.world_seed, task, seed: t.seed })
            })
            .collect::<Result<Vec<_>>>()?;
        let renderer = Renderer::new(&sim.camera)?;
        let frame = vec![0; sim.camera.frame_len()];
        Ok(Self { sim, cfg: cfg.clone(), cycle, next: 0, sampler: None, renderer, frame, running: None })
    }

    /// The simulator config in use.
    pub fn sim_config(&self) -> &SimConfig {
        &self.sim
    }

    /// The combinations of one cycle, in order.
    pub fn cycle(&self) -> &[SimEpisode] {
        &self.cycle
    }

    fn prepare(&mut self, e: SimEpisode) -> Result<Task> {
        let reuse = matches!(&self.sampler, Some((s, w, _)) if *s == e.scene && *w == e.world_seed);
        if !reuse {
            self.sampler = Some((e.scene, e.world_seed, TaskSampler::new(e.scene, e.world_seed, &self.sim)?));
        }
        let Some((_, _, sampler)) = &self.sampler else {
            return Err(AgentError::environment("task sampler missing"));
        };
        let spec = sampler.sample(e.task, e.seed)?;
        Ok(Task::prepare(&spec, &self.sim)?)
    }

    /// The expert's path in the episode world (the mapped route; around the obstacles for
    /// adaptation tasks), as `Task::expert` plans it.
    fn expert_path(&self, task: &Task) -> Result<navifleet_sim::Path> {
        Ok(match task.spec.task {
            TaskKind::Basic => task.route.clone(),
            TaskKind::Adaptation => Planner::new(&task.scene, self.sim.robot.radius_m, &self.sim.planner)?.plan_near(
                task.spec.start.point(),
                task.spec.goal,
                &task.route,
                self.sim.adaptation.max_route_deviation_m,
            )?,
        })
    }

    fn start(&mut self, e: SimEpisode) -> Result<EpisodeStart> {
        let task = self.prepare(e)?;
        let operator = if self.cfg.operator.enabled {
            let path = self.expert_path(&task)?;
            // The operator steers cleanly: its commands are the labels fine-tuning learns from.
            let clean = ExpertConfig { noise_std_rad_s: 0.0, ..self.sim.expert.clone() };
            let expert = Expert::new(&path, &self.sim.robot, &clean, e.seed);
            Some(SimOperator::new(expert, &path, self.cfg.operator.clone()))
        } else {
            None
        };
        let map = &task.topomap;
        let nodes = (0..map.len())
            .map(|i| {
                let image =
                    map.image(i).ok_or_else(|| AgentError::environment(format!("map node {i} has no image")))?;
                Ok(MapNode { id: u32::try_from(i).unwrap_or(u32::MAX), image: image.to_vec() })
            })
            .collect::<Result<Vec<_>>>()?;
        let setup = task.setup();
        let robot = Robot::new(&task.scene, &self.sim.robot, setup.start)?;
        let world_id = format!("sim-{}-w{}", e.scene.name(), e.world_seed);
        let map_id = format!("{world_id}-{}-t{}", task_name(e.task), e.seed);
        let cam = &self.sim.camera;
        let mut extra = BTreeMap::new();
        for (k, v) in [
            ("sim.scene", e.scene.name().to_string()),
            ("sim.world_seed", e.world_seed.to_string()),
            ("sim.task", task_name(e.task).to_string()),
            ("sim.task_seed", e.seed.to_string()),
            ("sim.image_size", format!("{}x{}", cam.width, cam.height)),
            ("sim.operator", if operator.is_some() { "hg_dagger_expert" } else { "off" }.to_string()),
        ] {
            extra.insert(k.to_string(), v);
        }
        let start = EpisodeStart {
            map_id,
            world_id,
            goal_node: nodes.len().saturating_sub(1),
            nodes,
            width: map.width,
            height: map.height,
            goal_position: Some(setup.goal),
            extra,
        };
        self.running =
            Some(Running { episode: e, task, setup, robot, positions: Vec::new(), operator, last_collided: false });
        Ok(start)
    }

    fn running(&mut self) -> Result<&mut Running> {
        self.running.as_mut().ok_or_else(|| AgentError::environment("no episode is running"))
    }
}

impl Environment for SimEnvironment {
    fn info(&self) -> EnvInfo {
        let r = &self.sim.robot;
        EnvInfo {
            name: format!("navifleet-sim {}", env!("CARGO_PKG_VERSION")),
            metric_waypoint_spacing_m: r.max_v / r.control_hz,
            control_rate_hz: r.control_hz,
            realtime: self.cfg.realtime,
        }
    }

    fn begin(&mut self) -> Result<Option<EpisodeStart>> {
        if self.running.is_some() {
            return Err(AgentError::environment("begin while an episode is running"));
        }
        let mut last = String::new();
        for _ in 0..self.cycle.len() {
            let e = self.cycle[self.next % self.cycle.len()];
            self.next = (self.next + 1) % self.cycle.len();
            match self.start(e) {
                Ok(start) => return Ok(Some(start)),
                Err(error) => {
                    tracing::warn!(scene = e.scene.name(), world = e.world_seed, task = task_name(e.task), seed = e.seed, %error, "skipping a simulated task");
                    last = error.to_string();
                }
            }
        }
        Err(AgentError::environment(format!("no task of the cycle could be prepared (last: {last})")))
    }

    fn observe(&mut self) -> Result<Observation<'_>> {
        let dt = self.sim.robot.dt();
        let window = (self.sim.runner.stuck_window_s / dt).ceil() as usize;
        let min_progress = self.sim.runner.stuck_min_progress_m;
        let run = self.running.as_ref().ok_or_else(|| AgentError::environment("no episode is running"))?;
        let pose = run.robot.pose;
        let steps = run.positions.len();
        let t = steps as f64 * dt;
        let done = if dist(pose.point(), run.setup.goal) <= run.setup.goal_radius_m {
            Some(Termination::GoalReached)
        } else if t >= run.setup.time_limit_s - 1e-9 {
            Some(Termination::Timeout)
        } else if steps >= window && dist(pose.point(), run.positions[steps - window]) < min_progress {
            Some(Termination::Stuck)
        } else {
            None
        };
        if done.is_none() {
            self.renderer.render_into(&run.task.scene, pose, &mut self.frame)?;
        }
        let cam = self.renderer.camera();
        Ok(Observation {
            frame: if done.is_none() { &self.frame } else { &[] },
            width: cam.width,
            height: cam.height,
            odometry: Odometry { x: pose.x, y: pose.y, yaw: pose.yaw },
            time_s: t,
            done,
        })
    }

    fn apply(&mut self, command: VelocityCommand) -> Result<Applied> {
        let robot_cfg = self.sim.robot.clone();
        let dt = robot_cfg.dt();
        let run = self.running()?;
        let pose = run.robot.pose;
        let step = run.positions.len() as u64;
        let takeover = run.operator.as_mut().and_then(|op| op.decide(pose, step as f64 * dt, step, run.last_collided));
        let (cmd, source) = match takeover {
            Some(c) => (c, ControlSource::Expert),
            None => (Command { v: command.v, w: command.w }, ControlSource::Policy),
        };
        let cmd = robot_cfg.clip(cmd);
        run.positions.push(pose.point());
        let report = run.robot.step(&run.task.scene, &robot_cfg, cmd);
        run.last_collided = report.collided;
        Ok(Applied { command: VelocityCommand { v: cmd.v, w: cmd.w }, source, collided: report.collided })
    }

    fn end(&mut self, reason: &EndReason) -> Result<EpisodeOutcome> {
        let run = self.running.take().ok_or_else(|| AgentError::environment("no episode is running"))?;
        let goal_distance = dist(run.robot.pose.point(), run.setup.goal);
        let at_goal = goal_distance <= run.setup.goal_radius_m;
        let success = at_goal && !matches!(reason, EndReason::Interrupted | EndReason::Error(_));
        let mut extra = BTreeMap::new();
        extra.insert("sim.final_goal_distance_m".to_string(), format!("{goal_distance:.3}"));
        extra.insert("sim.time_s".to_string(), format!("{:.2}", run.positions.len() as f64 * self.sim.robot.dt()));
        if let Some(op) = &run.operator {
            extra.insert("sim.operator_takeovers".to_string(), op.takeovers().to_string());
        }
        Ok(EpisodeOutcome {
            success,
            collisions: run.robot.collisions,
            path_length_m: run.robot.odometer_m,
            termination: reason.name().to_string(),
            extra,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(operator: bool) -> SimEnvConfig {
        SimEnvConfig {
            image_size: "64x48".into(),
            realtime: false,
            seeds: 2,
            operator: OperatorConfig { enabled: operator, ..OperatorConfig::default() },
            ..SimEnvConfig::default()
        }
    }

    #[test]
    fn an_expert_driving_through_the_adapter_reaches_the_goal() {
        let mut env = SimEnvironment::new(&small(false), 4.0).unwrap();
        assert_eq!(env.cycle().len(), 2);
        let start = env.begin().unwrap().unwrap();
        assert!(start.nodes.len() >= 2 && start.goal_node == start.nodes.len() - 1);
        assert_eq!(start.nodes[0].image.len(), 64 * 48 * 3);
        assert_eq!((start.world_id.as_str(), start.map_id.as_str()), ("sim-indoor-w1", "sim-indoor-w1-basic-t0"));
        assert!(env.begin().is_err(), "one episode at a time");
        // Drive with the privileged expert (the operator's controller) through observe/apply.
        let task = env.running.as_ref().unwrap().task.clone();
        let mut expert = task.expert(env.sim_config()).unwrap();
        let mut ticks = 0;
        let termination = loop {
            let obs = env.observe().unwrap();
            if let Some(t) = obs.done {
                break t;
            }
            assert_eq!(obs.frame.len(), 64 * 48 * 3);
            let pose = navifleet_sim::Pose2::new(obs.odometry.x, obs.odometry.y, obs.odometry.yaw);
            let sim_obs = navifleet_sim::Observation {
                image: &[],
                width: 0,
                height: 0,
                odometry: pose,
                time_s: obs.time_s,
                step: ticks,
                bumper: false,
            };
            let c = navifleet_sim::Controller::act(&mut expert, &sim_obs);
            let applied = env.apply(VelocityCommand { v: c.v, w: c.w }).unwrap();
            assert_eq!(applied.source, ControlSource::Policy);
            ticks += 1;
        };
        assert_eq!(termination, Termination::GoalReached);
        let out = env.end(&EndReason::Environment(termination)).unwrap();
        assert!(out.success && out.path_length_m > 1.0 && out.termination == "goal_reached", "{out:?}");
        // The cycle moves on, and an interrupted episode is never a success.
        let next = env.begin().unwrap().unwrap();
        assert_eq!(next.map_id, "sim-indoor-w1-basic-t1");
        assert!(!env.end(&EndReason::Interrupted).unwrap().success);
        assert!(env.observe().is_err());
    }

    #[test]
    fn a_stopped_robot_is_stuck_and_the_operator_drives_a_strayed_one() {
        // A policy that drives in circles leaves the route: the simulated operator takes over.
        let mut env = SimEnvironment::new(&small(true), 4.0).unwrap();
        env.begin().unwrap().unwrap();
        let (mut policy_ticks, mut expert_ticks) = (0, 0);
        for _ in 0..200 {
            if env.observe().unwrap().done.is_some() {
                break;
            }
            match env.apply(VelocityCommand { v: 0.3, w: 0.4 }).unwrap().source {
                ControlSource::Expert => expert_ticks += 1,
                _ => policy_ticks += 1,
            }
        }
        assert!(expert_ticks >= 8 && policy_ticks >= 1, "{expert_ticks} expert, {policy_ticks} policy ticks");
        let out = env.end(&EndReason::StepCap).unwrap();
        assert!(out.extra["sim.operator_takeovers"].parse::<u32>().unwrap() >= 1);

        // Without any command the stuck window ends the episode.
        let mut idle = SimEnvironment::new(&small(false), 4.0).unwrap();
        idle.begin().unwrap().unwrap();
        let window = (idle.sim.runner.stuck_window_s * 4.0).ceil() as usize;
        let mut ticks = 0;
        let t = loop {
            if let Some(t) = idle.observe().unwrap().done {
                break t;
            }
            idle.apply(VelocityCommand::default()).unwrap();
            ticks += 1;
        };
        assert_eq!((t, ticks), (Termination::Stuck, window));
    }

    #[test]
    fn configs_are_checked() {
        assert!(SimEnvironment::new(&small(false), 5.0).unwrap_err().to_string().contains("control_hz"));
        for bad in [
            SimEnvConfig { image_size: "160".into(), ..SimEnvConfig::default() },
            SimEnvConfig { scenes: vec!["moon".into()], ..SimEnvConfig::default() },
            SimEnvConfig { tasks: vec![], ..SimEnvConfig::default() },
            SimEnvConfig { seeds: 0, ..SimEnvConfig::default() },
            SimEnvConfig { first_seed: u64::MAX, ..SimEnvConfig::default() },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        assert_eq!(parse_image_size("160x120"), Ok((160, 120)));
        assert!(parse_image_size("4x4").is_err());
    }
}
