//! One evaluation episode: a checkpoint driving the simulated robot through a task with the
//! paper's topological-map loop ([`navifleet_policy::navigate::TopoNavigator`]), scored as an
//! [`EvalResult`].
//!
//! With an oracle ([`EvalOracle`]) one part of the policy is replaced by ground truth: the
//! true-localisation oracle places the navigator at the map node nearest the exact pose
//! ([`TopoNavigator::step_at_node`]); the expert-actions oracle keeps the learned localisation
//! ([`TopoNavigator::localize_step`]) and drives to its sub-goal node with the simulator's planner
//! and path follower (`ExpertDrive`). Every episode is classified by [`super::diagnosis`].
//!
//! [`run_episode`] is blocking, does no networking and never panics on bad input: an unknown
//! scene or task name, a task that cannot be sampled, a simulator or policy error all come back
//! as a result with `error: Some(reason)`. The distributed job loop calls it from a blocking
//! thread once per [`EvalEpisodeSpec`]; `eval-local` calls it in a plain loop.

use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use navifleet_dataset::ImageSize;
use navifleet_policy::Policy;
use navifleet_policy::config::PriorKind;
use navifleet_policy::navigate::{NavigatorConfig, TopoNavigator};
use navifleet_protocol::{
    CheckpointId, EvalEpisodeSpec, EvalJob, EvalOracle, EvalResult, MAX_TEXT_LEN, MAX_TRACE_POINTS, OutcomeClass,
    WirePrior, WorkerId,
};
use navifleet_sim::{
    Command, Controller, EpisodeRunner, Expert, ExpertConfig, Observation, Planner, Point, RobotConfig, SceneKind,
    SimConfig, Task, TaskKind, TaskSampler, Termination,
};
use rand::SeedableRng;
use rand::rngs::StdRng;

use super::diagnosis::{Ending, classify, localization_stats, true_closest_node};
use navifleet_dataset::camera::FrameTransform;

/// The job-level settings every episode of a job shares, plus who runs it.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeParams {
    /// The evaluation the result belongs to.
    pub eval: u64,
    /// The job that carried the episode.
    pub job: u64,
    /// The checkpoint evaluated (reported back, not used to load anything).
    pub checkpoint: CheckpointId,
    /// This worker.
    pub worker: WorkerId,
    /// Prior that starts the bridge (ignored by DDPM checkpoints).
    pub prior: WirePrior,
    /// Sampler steps k; 0 follows the prior sample itself.
    pub k: u32,
    /// Chunks sampled per control step (the first is followed).
    pub num_samples: u32,
    /// Control-step cap on top of the task's time limit; 0 = no cap.
    pub max_steps: u32,
    /// JPEG round trip of each camera frame at this quality, as the training recordings had; `None`
    /// feeds rendered frames losslessly (see [`FrameTransform`]).
    pub jpeg_quality: Option<u8>,
    /// What is replaced with ground truth (none: the policy alone).
    pub oracle: EvalOracle,
    /// Overrides of the navigation loop's defaults (`eval-local` tuning; jobs use the defaults,
    /// which are the fleet agent's).
    pub navigator: NavigatorOverrides,
}

/// Navigation-loop settings an `eval-local` run may change from [`NavigatorConfig::default`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NavigatorOverrides {
    /// Map nodes looked at behind the closest one.
    pub radius: Option<usize>,
    /// The goal latch's distance confirmation ([`NavigatorConfig::goal_stop_distance`]).
    pub goal_stop_distance: Option<f64>,
}

impl EpisodeParams {
    /// The parameters of `job` as run by `worker` (its `jpeg_quality` 0 means lossless frames).
    pub fn from_job(job: &EvalJob, worker: WorkerId) -> Self {
        Self {
            eval: job.eval,
            job: job.job,
            checkpoint: job.checkpoint.clone(),
            worker,
            prior: job.prior,
            k: job.k,
            num_samples: job.num_samples,
            max_steps: job.max_steps,
            jpeg_quality: (job.jpeg_quality > 0).then_some(job.jpeg_quality),
            oracle: job.oracle,
            navigator: NavigatorOverrides::default(),
        }
    }
}

/// The policy crate's prior for a wire prior.
pub fn prior_kind(p: WirePrior) -> PriorKind {
    match p {
        WirePrior::Gaussian => PriorKind::Gaussian,
        WirePrior::Rule => PriorKind::Rule,
        WirePrior::Cvae => PriorKind::Cvae,
    }
}

/// The wire prior for a policy-crate prior.
pub fn wire_prior(p: PriorKind) -> WirePrior {
    match p {
        PriorKind::Gaussian => WirePrior::Gaussian,
        PriorKind::Rule => WirePrior::Rule,
        PriorKind::Cvae => WirePrior::Cvae,
    }
}

/// `indoor` / `outdoor` → the simulator's scene family.
pub fn parse_scene(name: &str) -> Result<SceneKind> {
    SceneKind::ALL
        .into_iter()
        .find(|k| k.name() == name)
        .ok_or_else(|| anyhow!("unknown scene `{name}` (expected indoor or outdoor)"))
}

/// `basic` / `adaptation` → the simulator's task family.
pub fn parse_task(name: &str) -> Result<TaskKind> {
    match name {
        "basic" => Ok(TaskKind::Basic),
        "adaptation" => Ok(TaskKind::Adaptation),
        other => bail!("unknown task `{other}` (expected basic or adaptation)"),
    }
}

/// A result for `spec` with every metric zero, no error and the class `error` (nothing ran yet):
/// what [`run_episode`] fills in, and what the job loop turns into an errored result when an
/// episode cannot run at all.
pub fn blank_result(spec: &EvalEpisodeSpec, params: &EpisodeParams) -> EvalResult {
    EvalResult {
        eval: params.eval,
        job: params.job,
        episode: spec.index,
        worker: params.worker.clone(),
        checkpoint: params.checkpoint.clone(),
        scene: spec.scene.clone(),
        world_seed: spec.world_seed,
        task: spec.task.clone(),
        seed: spec.seed,
        prior: params.prior,
        k: params.k,
        success: false,
        termination: String::new(),
        collisions: 0,
        path_length_m: 0.0,
        final_goal_distance_m: 0.0,
        time_s: 0.0,
        steps: 0,
        inference_ms: 0.0,
        trace: Vec::new(),
        error: None,
        oracle: params.oracle,
        outcome: OutcomeClass::Error,
        localization: Default::default(),
    }
}

/// Runs one episode of `spec` with `policy` in the simulator configured by `sim` and scores it.
///
/// The task is `TaskSampler::new(scene, world_seed, sim).sample(task, seed)`, prepared with
/// [`Task::prepare`]; its topological map and every camera frame go through the training
/// transform ([`FrameTransform`]) into the navigator; the sampler RNG is seeded from `spec.seed`,
/// so the same spec, config and checkpoint give the same result (except `inference_ms`, a wall
/// time). The navigator's rate and limits are the simulated robot's (`sim.robot`).
pub fn run_episode(policy: &Policy, sim: &SimConfig, spec: &EvalEpisodeSpec, params: &EpisodeParams) -> EvalResult {
    let mut result = blank_result(spec, params);
    match drive(policy, sim, spec, params) {
        Ok(run) => {
            let m = &run.metrics;
            result.success = m.success && run.error.is_none();
            result.termination = match m.termination {
                Termination::GoalReached => "goal_reached",
                Termination::Timeout if run.step_capped => "step_cap",
                Termination::Timeout => "timeout",
                Termination::Stuck => "stuck",
            }
            .to_string();
            result.collisions = m.collisions;
            result.path_length_m = m.path_length_m as f32;
            result.final_goal_distance_m = m.final_goal_distance_m as f32;
            result.time_s = m.time_s as f32;
            result.steps = u32::try_from(m.steps).unwrap_or(u32::MAX);
            result.inference_ms = run.inference_ms;
            result.trace = subsample(&run.points, MAX_TRACE_POINTS);
            result.error = run.error.map(|e| one_line(&e));
            result.localization = localization_stats(&run.abs_errors);
            let ending = Ending {
                error: result.error.is_some(),
                success: result.success,
                collisions: m.collisions,
                stuck_in_contact: m.termination == Termination::Stuck && run.ended_in_contact,
            };
            result.outcome = classify(&ending, &run.abs_errors);
        }
        Err(e) => result.error = Some(one_line(&e)),
    }
    if let Some(e) = &result.error {
        tracing::warn!(episode = spec.index, "evaluation episode failed: {e}");
    }
    result
}

/// What a completed simulator run left behind.
struct Driven {
    metrics: navifleet_sim::EpisodeMetrics,
    points: Vec<[f64; 2]>,
    inference_ms: f32,
    step_capped: bool,
    /// |localised node − true node| of every tick that localised, in order.
    abs_errors: Vec<u32>,
    /// The bumper was pressed at the last control tick.
    ended_in_contact: bool,
    /// The first error inside the control loop (the episode was then ended early).
    error: Option<anyhow::Error>,
}

fn drive(policy: &Policy, sim: &SimConfig, spec: &EvalEpisodeSpec, params: &EpisodeParams) -> Result<Driven> {
    let scene = parse_scene(&spec.scene)?;
    let kind = parse_task(&spec.task)?;
    let what = format!("{} {} task {} in world {}", spec.scene, spec.task, spec.seed, spec.world_seed);
    let task_spec = TaskSampler::new(scene, spec.world_seed, sim)
        .and_then(|s| s.sample(kind, spec.seed))
        .with_context(|| format!("sampling {what}"))?;
    let task = Task::prepare(&task_spec, sim).with_context(|| format!("preparing {what}"))?;

    let [width, height] = policy.config().image_size;
    let size = ImageSize {
        width: u32::try_from(width).context("model image width")?,
        height: u32::try_from(height).context("model image height")?,
    };
    let transform = FrameTransform { size, jpeg_quality: params.jpeg_quality };
    let map = &task.topomap;
    let nodes = (0..map.len())
        .map(|i| {
            let img = map.image(i).ok_or_else(|| anyhow!("topological map node {i} has no image"))?;
            transform.apply(img, map.width, map.height).with_context(|| format!("transforming map node {i}"))
        })
        .collect::<Result<Vec<_>>>()?;
    let node_refs: Vec<&[u8]> = nodes.iter().map(Vec::as_slice).collect();
    let robot = &sim.robot;
    let cfg = navigator_config(params, robot.control_hz, robot.max_v, robot.max_w);
    let nav = TopoNavigator::new(policy.clone(), &node_refs, cfg).context("setting up the navigator")?;
    if sim.camera.width * 3 != sim.camera.height * 4 {
        tracing::debug!(
            "camera {}x{} is not 4:3: the training crop discards part of each frame",
            sim.camera.width,
            sim.camera.height
        );
    }

    let mut setup = task.setup();
    let cap_s = f64::from(params.max_steps) * robot.dt();
    let step_capped = params.max_steps > 0 && cap_s < setup.time_limit_s;
    if step_capped {
        setup.time_limit_s = cap_s;
    }
    let node_points: Vec<Point> = map.nodes.iter().map(|n| n.pose.point()).collect();
    let mode = match params.oracle {
        EvalOracle::None => Drive::Policy,
        EvalOracle::TrueLocalisation => Drive::TrueLocalisation,
        EvalOracle::ExpertActions => Drive::ExpertActions(Box::new(
            ExpertDrive::new(&task, sim, node_points.clone(), spec.seed)
                .with_context(|| format!("planning in {what} for the expert-actions oracle"))?,
        )),
    };
    let mut controller = NavController::new(nav, transform, spec.seed).with_oracle(mode, node_points);
    let mut runner = EpisodeRunner::new(&sim.robot, &sim.camera, &sim.runner)?;
    let episode = runner.run(&task.scene, &setup, &mut controller).with_context(|| format!("running {what}"))?;
    Ok(Driven {
        points: episode.trajectory.points(),
        step_capped,
        inference_ms: controller.mean_inference_ms(),
        abs_errors: controller.abs_errors,
        ended_in_contact: controller.last_bumper,
        error: controller.error,
        metrics: episode.metrics,
    })
}

/// The navigation loop's settings for a job's `params` on a robot with this rate and these
/// limits (the simulated robot's, or what an environment server reports).
pub(super) fn navigator_config(params: &EpisodeParams, rate_hz: f64, max_v: f64, max_w: f64) -> NavigatorConfig {
    let cfg = NavigatorConfig {
        num_samples: params.num_samples as usize,
        steps: params.k as usize,
        prior: Some(prior_kind(params.prior)),
        rate_hz,
        max_v,
        max_w,
        ..NavigatorConfig::default()
    };
    NavigatorConfig {
        radius: params.navigator.radius.unwrap_or(cfg.radius),
        goal_stop_distance: params.navigator.goal_stop_distance.or(cfg.goal_stop_distance),
        ..cfg
    }
}

/// Where a tick's localisation and action come from.
pub(super) enum Drive {
    /// The policy alone ([`TopoNavigator::step`]).
    Policy,
    /// The true node, then the policy's action ([`TopoNavigator::step_at_node`]).
    TrueLocalisation,
    /// The learned localisation ([`TopoNavigator::localize_step`]), then the expert's action
    /// (boxed: the planner's grid handles are large, the other modes carry nothing).
    ExpertActions(Box<ExpertDrive>),
}

/// The expert-actions oracle's driver: the simulator's planner over the episode world (it knows
/// the adaptation obstacles, as the demonstrating expert does) and its path follower, heading for
/// the map node the learned localisation chose as the sub-goal. It replans only when the sub-goal
/// changes, so between changes it follows one path like the demonstrating expert.
pub(super) struct ExpertDrive {
    planner: Planner,
    robot: RobotConfig,
    expert: ExpertConfig,
    nodes: Vec<Point>,
    seed: u64,
    /// The sub-goal the current path was planned for, and its follower (`None`: no node from
    /// the sub-goal on could be reached, so the robot stops and the episode fails as it would).
    current: Option<(usize, Option<Expert>)>,
}

impl ExpertDrive {
    fn new(task: &Task, sim: &SimConfig, nodes: Vec<Point>, seed: u64) -> Result<Self> {
        Ok(Self {
            planner: Planner::new(&task.scene, sim.robot.radius_m, &sim.planner)?,
            robot: sim.robot.clone(),
            // A clean expert: steering noise would blur the localisation's share of a failure.
            expert: ExpertConfig { noise_std_rad_s: 0.0, ..sim.expert.clone() },
            nodes,
            seed,
            current: None,
        })
    }

    /// The expert's command towards map node `subgoal` from the observed pose.
    fn command(&mut self, subgoal: usize, obs: &Observation<'_>) -> Command {
        if self.current.as_ref().map(|(n, _)| *n) != Some(subgoal) {
            let follower = self.follower(subgoal, obs.odometry.point());
            self.current = Some((subgoal, follower));
        }
        match &mut self.current {
            Some((_, Some(expert))) => expert.act(obs),
            _ => Command::default(),
        }
    }

    /// A path follower from `from` to node `subgoal`, or to the first later node that can be
    /// reached (an adaptation obstacle may stand on a node's pose).
    fn follower(&self, subgoal: usize, from: Point) -> Option<Expert> {
        let goal = self.nodes.len().saturating_sub(1);
        (subgoal..self.nodes.len()).find_map(|i| {
            let path = self.planner.plan(from, self.nodes[i]).ok()?;
            // Slowing down belongs at the goal only; before it, sub-goals keep moving ahead.
            let slowdown = if i == goal { self.expert.goal_slowdown_m } else { 0.0 };
            let cfg = ExpertConfig { goal_slowdown_m: slowdown, ..self.expert.clone() };
            if i != subgoal {
                tracing::debug!(
                    subgoal,
                    reached_for = i,
                    "sub-goal node unreachable; the expert heads for a later one"
                );
            }
            Some(Expert::new(&path, &self.robot, &cfg, self.seed))
        })
    }
}

/// The simulator's [`Controller`] around a [`TopoNavigator`]. `act` cannot fail, so the first
/// error (a bad frame, a policy error, a non-finite action) is kept here and every later tick
/// commands a stop without calling the policy; the runner's stuck detector then ends the episode
/// within `runner.stuck_window_s` of simulated time (renders only, no inference).
///
/// Every tick that localised also records how far the navigator's node was from the node nearest
/// the exact pose, for the episode's diagnosis.
pub(super) struct NavController {
    nav: TopoNavigator,
    transform: FrameTransform,
    rng: StdRng,
    /// The first error of a control step (the robot is stopped from then on).
    pub(super) error: Option<anyhow::Error>,
    inference: Duration,
    inferred: u32,
    drive: Drive,
    /// Map node positions (the truth the localisation is compared with).
    nodes: Vec<Point>,
    /// |localised node − true node| of every tick that localised.
    pub(super) abs_errors: Vec<u32>,
    /// The bumper at the last tick.
    pub(super) last_bumper: bool,
    /// The waypoint (metres, robot frame) the last command follows; `None` when it stops.
    pub(super) last_waypoint: Option<[f64; 2]>,
}

impl NavController {
    pub(super) fn new(nav: TopoNavigator, transform: FrameTransform, seed: u64) -> Self {
        Self {
            nav,
            transform,
            rng: StdRng::seed_from_u64(seed),
            error: None,
            inference: Duration::ZERO,
            inferred: 0,
            drive: Drive::Policy,
            nodes: Vec::new(),
            abs_errors: Vec::new(),
            last_bumper: false,
            last_waypoint: None,
        }
    }

    /// Drives with `drive`, comparing the localisation with the nearest of `nodes` (the map's
    /// node positions; without them no error is recorded).
    pub(super) fn with_oracle(self, drive: Drive, nodes: Vec<Point>) -> Self {
        Self { drive, nodes, ..self }
    }

    fn try_act(&mut self, obs: &Observation<'_>) -> Result<Command> {
        self.last_bumper = obs.bumper;
        self.last_waypoint = None;
        let frame = self.transform.apply(obs.image, obs.width, obs.height)?;
        let truth = true_closest_node(&self.nodes, obs.odometry.point());
        let (step, command) = match &mut self.drive {
            Drive::Policy => {
                let s = self.nav.step(&frame, &mut self.rng)?;
                let c = Command { v: s.command.v, w: s.command.w };
                (s, c)
            }
            Drive::TrueLocalisation => {
                let s = self.nav.step_at_node(&frame, truth, &mut self.rng)?;
                let c = Command { v: s.command.v, w: s.command.w };
                (s, c)
            }
            Drive::ExpertActions(expert) => {
                let s = self.nav.localize_step(&frame)?;
                // Stopped like the navigator once it latched the goal (or while it waits).
                let c = if s.inferred && !s.reached_goal {
                    expert.command(s.subgoal_node, obs)
                } else {
                    Command::default()
                };
                (s, c)
            }
        };
        if step.inferred && !step.reached_goal && !matches!(self.drive, Drive::ExpertActions(_)) {
            self.last_waypoint = Some(step.waypoint);
        }
        if step.inferred {
            self.inference += step.inference_time;
            self.inferred += 1;
            if !self.nodes.is_empty() {
                self.abs_errors.push(u32::try_from(step.closest_node.abs_diff(truth)).unwrap_or(u32::MAX));
            }
        }
        Ok(command)
    }

    /// Mean wall time of the steps that ran the policy, in milliseconds (0 if none did).
    pub(super) fn mean_inference_ms(&self) -> f32 {
        if self.inferred == 0 { 0.0 } else { (self.inference.as_secs_f64() * 1e3 / f64::from(self.inferred)) as f32 }
    }
}

impl Controller for NavController {
    fn act(&mut self, obs: &Observation<'_>) -> Command {
        if self.error.is_some() {
            return Command::default();
        }
        match self.try_act(obs) {
            Ok(c) => c,
            Err(e) => {
                self.error = Some(e.context(format!("control step {}", obs.step)));
                Command::default()
            }
        }
    }
}

/// At most `max` points, evenly spaced over the path, first and last kept.
pub(super) fn subsample(points: &[[f64; 2]], max: usize) -> Vec<[f32; 2]> {
    let f = |p: &[f64; 2]| [p[0] as f32, p[1] as f32];
    let n = points.len();
    if n <= max {
        return points.iter().map(f).collect();
    }
    if max < 2 {
        return points.first().map(f).into_iter().take(max).collect();
    }
    (0..max).map(|i| f(&points[i * (n - 1) / (max - 1)])).collect()
}

/// The error and its causes on one line (as the binary prints them), cut to the wire's limit.
pub(super) fn one_line(e: &anyhow::Error) -> String {
    let mut s = format!("{e:#}").replace('\n', " ");
    if s.len() > MAX_TEXT_LEN {
        let mut cut = MAX_TEXT_LEN - 3;
        while !s.is_char_boundary(cut) {
            cut -= 1;
        }
        s.truncate(cut);
        s.push_str("...");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;
    use navifleet_policy::PolicyConfig;
    use navifleet_protocol::Validate;
    use navifleet_sim::FileFormat;

    /// Short routes (3-6 m) and a small camera keep an episode to a second or two.
    fn small_sim() -> SimConfig {
        SimConfig::from_text(
            "[tasks]\nroute_length_m = [3.0, 6.0]\n[camera]\nwidth = 64\nheight = 48\n",
            FileFormat::Toml,
        )
        .unwrap()
    }

    fn policy() -> Policy {
        let cfg = PolicyConfig::small();
        let model = cfg.init_model(&Device::flex()).unwrap();
        Policy::new(cfg, model, None).unwrap()
    }

    fn params(max_steps: u32) -> EpisodeParams {
        EpisodeParams {
            eval: 3,
            job: 4,
            checkpoint: CheckpointId::new("local").unwrap(),
            worker: WorkerId::new("w1").unwrap(),
            prior: WirePrior::Gaussian,
            k: 2,
            num_samples: 2,
            max_steps,
            jpeg_quality: None,
            oracle: EvalOracle::None,
            navigator: NavigatorOverrides::default(),
        }
    }

    fn spec(scene: &str, task: &str, seed: u64) -> EvalEpisodeSpec {
        EvalEpisodeSpec { index: 7, scene: scene.into(), world_seed: 1, task: task.into(), seed }
    }

    #[test]
    fn a_short_episode_is_well_formed_and_deterministic() {
        let (p, sim) = (policy(), small_sim());
        let r = run_episode(&p, &sim, &spec("indoor", "basic", 0), &params(6));
        assert_eq!(r.error, None);
        r.validate().unwrap();
        assert_eq!((r.eval, r.job, r.episode, r.world_seed, r.seed, r.k), (3, 4, 7, 1, 0, 2));
        assert_eq!((r.scene.as_str(), r.task.as_str(), r.worker.as_str()), ("indoor", "basic", "w1"));
        assert!(["goal_reached", "step_cap", "stuck", "timeout"].contains(&r.termination.as_str()), "{r:?}");
        assert!(r.steps >= 1 && r.steps <= 6, "{r:?}");
        if r.termination == "step_cap" {
            assert_eq!(r.steps, 6);
            assert!((r.time_s - 1.5).abs() < 1e-6);
        }
        for v in [r.path_length_m, r.final_goal_distance_m, r.time_s, r.inference_ms] {
            assert!(v.is_finite() && v >= 0.0, "{r:?}");
        }
        assert!(r.inference_ms > 0.0);
        // One point per step plus the final pose.
        assert_eq!(r.trace.len(), r.steps as usize + 1);
        assert!(r.trace.iter().flatten().all(|v| v.is_finite()));
        // The same spec again: the same episode (inference time is a wall clock).
        let again = run_episode(&p, &sim, &spec("indoor", "basic", 0), &params(6));
        assert_eq!(EvalResult { inference_ms: 0.0, ..again }, EvalResult { inference_ms: 0.0, ..r });
    }

    /// Every inferred tick is compared with the truth and every episode gets a class that agrees
    /// with its flags.
    #[test]
    fn the_policy_run_is_diagnosed() {
        let (p, sim) = (policy(), small_sim());
        let r = run_episode(&p, &sim, &spec("indoor", "basic", 1), &params(8));
        assert_eq!(r.error, None);
        r.validate().unwrap();
        assert_eq!(r.oracle, EvalOracle::None);
        // The default context fill infers from the first tick; random weights stop at most at the goal.
        assert!(r.localization.ticks >= 1 && r.localization.ticks <= r.steps, "{r:?}");
        let l = &r.localization;
        assert!(l.mean_abs_nodes >= 0.0 && l.mean_abs_nodes <= l.max_abs_nodes as f32 + 1e-6, "{l:?}");
        if r.success {
            assert_eq!(r.outcome, OutcomeClass::Success);
        } else {
            assert!(matches!(r.outcome, OutcomeClass::Lost | OutcomeClass::Collision | OutcomeClass::Timeout), "{r:?}");
        }
        // Errors are classified as such, before anything else.
        let bad = run_episode(&p, &sim, &spec("moon", "basic", 0), &params(4));
        assert_eq!((bad.outcome, bad.localization.ticks), (OutcomeClass::Error, 0));
        bad.validate().unwrap();
    }

    /// With the true localisation the navigator is exactly where the truth says, so the
    /// localisation error is zero on every tick and the episode can never be `lost`.
    #[test]
    fn the_true_localisation_oracle_has_no_localisation_error() {
        let (p, sim) = (policy(), small_sim());
        let oracle = EpisodeParams { oracle: EvalOracle::TrueLocalisation, ..params(8) };
        let r = run_episode(&p, &sim, &spec("indoor", "basic", 1), &oracle);
        assert_eq!(r.error, None, "{r:?}");
        r.validate().unwrap();
        assert_eq!(r.oracle, EvalOracle::TrueLocalisation);
        assert!(r.localization.ticks >= 1, "{r:?}");
        assert_eq!(
            (r.localization.mean_abs_nodes, r.localization.max_abs_nodes, r.localization.off_fraction),
            (0.0, 0, 0.0),
            "{r:?}"
        );
        assert_ne!(r.outcome, OutcomeClass::Lost);
        assert!(r.inference_ms > 0.0);
        // Reproducible like the normal run.
        let again = run_episode(&p, &sim, &spec("indoor", "basic", 1), &oracle);
        assert_eq!(EvalResult { inference_ms: 0.0, ..again }, EvalResult { inference_ms: 0.0, ..r });
    }

    /// The expert-actions oracle runs the learned localisation (its error is measured) and drives
    /// with the expert; the expert part alone, always sent to the goal node, reaches the goal.
    #[test]
    fn the_expert_actions_oracle_localises_and_the_expert_drives() {
        let (p, sim) = (policy(), small_sim());
        let oracle = EpisodeParams { oracle: EvalOracle::ExpertActions, ..params(8) };
        let r = run_episode(&p, &sim, &spec("indoor", "basic", 2), &oracle);
        assert_eq!(r.error, None, "{r:?}");
        r.validate().unwrap();
        assert_eq!(r.oracle, EvalOracle::ExpertActions);
        assert!(r.localization.ticks >= 1 && r.inference_ms > 0.0, "{r:?}");

        struct ToNode(ExpertDrive, usize);
        impl Controller for ToNode {
            fn needs_images(&self) -> bool {
                false
            }
            fn act(&mut self, obs: &Observation<'_>) -> Command {
                self.0.command(self.1, obs)
            }
        }
        // An adaptation task (obstacles on the route the expert must plan around) needs a longer
        // route than the short-episode config gives; the expert run renders nothing, so it is cheap.
        let sim = SimConfig::from_text(
            "[tasks]\nroute_length_m = [12.0, 20.0]\n[camera]\nwidth = 64\nheight = 48\n",
            FileFormat::Toml,
        )
        .unwrap();
        let sampler = TaskSampler::new(SceneKind::Indoor, 1, &sim).unwrap();
        let task = (0..20)
            .find_map(|seed| Task::prepare(&sampler.sample(TaskKind::Adaptation, seed).ok()?, &sim).ok())
            .unwrap();
        let nodes: Vec<Point> = task.topomap.nodes.iter().map(|n| n.pose.point()).collect();
        let goal = nodes.len() - 1;
        let mut to_goal = ToNode(ExpertDrive::new(&task, &sim, nodes, 0).unwrap(), goal);
        let run = task.run(&mut to_goal, &sim).unwrap();
        assert!(run.metrics.success, "{:?}", run.metrics);
        assert_eq!(to_goal.0.current.as_ref().map(|(n, e)| (*n, e.is_some())), Some((goal, true)));
    }

    #[test]
    fn bad_names_and_parameters_become_error_results() {
        let (p, sim) = (policy(), small_sim());
        let r = run_episode(&p, &sim, &spec("moon", "basic", 0), &params(4));
        let e = r.error.as_deref().unwrap();
        assert!(e.contains("unknown scene `moon`"), "{e}");
        assert!(!r.success && r.steps == 0 && r.trace.is_empty());
        r.validate().unwrap();
        let e = run_episode(&p, &sim, &spec("indoor", "sprint", 0), &params(4)).error.unwrap();
        assert!(e.contains("unknown task `sprint`"), "{e}");
        let zero = EpisodeParams { num_samples: 0, ..params(4) };
        let e = run_episode(&p, &sim, &spec("indoor", "basic", 0), &zero).error.unwrap();
        assert!(e.contains("num_samples"), "{e}");
        // The small preset has no CVAE: asking for its prior fails inside the control loop.
        let cvae = EpisodeParams { prior: WirePrior::Cvae, ..params(4) };
        let r = run_episode(&p, &sim, &spec("indoor", "basic", 0), &cvae);
        assert!(r.error.as_deref().unwrap().contains("no CVAE"), "{r:?}");
        assert!(!r.success && r.inference_ms == 0.0);
    }

    #[test]
    fn the_controller_keeps_the_first_error_and_stops() {
        let p = policy();
        let [w, h] = p.config().image_size;
        let img = vec![0u8; w * h * 3];
        let nav = TopoNavigator::new(p, &[&img], NavigatorConfig::default()).unwrap();
        let size = ImageSize { width: w as u32, height: h as u32 };
        let mut c = NavController::new(nav, FrameTransform { size, jpeg_quality: None }, 0);
        let obs = |image: &'static [u8], step| Observation {
            image,
            width: 8,
            height: 6,
            odometry: Default::default(),
            time_s: 0.0,
            step,
            bumper: false,
        };
        assert_eq!(c.act(&obs(&[1, 2, 3], 0)), Command::default());
        let first = format!("{:#}", c.error.as_ref().unwrap());
        assert!(first.contains("control step 0") && first.contains("camera frame"), "{first}");
        assert_eq!(c.act(&obs(&[0; 8 * 6 * 3], 1)), Command::default());
        assert_eq!(format!("{:#}", c.error.as_ref().unwrap()), first, "the first error is kept");
        assert_eq!(c.inferred, 0);
    }

    #[test]
    fn traces_are_subsampled_evenly() {
        let pts: Vec<[f64; 2]> = (0..10).map(|i| [i as f64, 0.0]).collect();
        let xs = |v: Vec<[f32; 2]>| v.into_iter().map(|p| p[0]).collect::<Vec<_>>();
        assert_eq!(xs(subsample(&pts, 20)), (0..10).map(|i| i as f32).collect::<Vec<_>>());
        assert_eq!(xs(subsample(&pts, 4)), vec![0.0, 3.0, 6.0, 9.0]);
        assert_eq!(xs(subsample(&pts, 2)), vec![0.0, 9.0]);
        assert_eq!(xs(subsample(&pts, 1)), vec![0.0]);
        let long: Vec<[f64; 2]> = (0..5000).map(|i| [i as f64, 1.0]).collect();
        let s = subsample(&long, MAX_TRACE_POINTS);
        assert_eq!(s.len(), MAX_TRACE_POINTS);
        assert_eq!((s[0][0], s[MAX_TRACE_POINTS - 1][0]), (0.0, 4999.0));
    }

    #[test]
    fn names_priors_and_errors_map() {
        assert_eq!(parse_scene("outdoor").unwrap(), SceneKind::Outdoor);
        assert!(parse_scene("Indoor").is_err());
        assert_eq!(parse_task("adaptation").unwrap(), TaskKind::Adaptation);
        for p in [WirePrior::Gaussian, WirePrior::Rule, WirePrior::Cvae] {
            assert_eq!(wire_prior(prior_kind(p)), p);
        }
        let long = one_line(&anyhow!("é{}", "x".repeat(5000)));
        assert!(long.len() <= MAX_TEXT_LEN && long.ends_with("..."));
        let job = EvalJob {
            eval: 1,
            job: 2,
            checkpoint: CheckpointId::new("abc").unwrap(),
            prior: WirePrior::Rule,
            k: 4,
            num_samples: 8,
            max_steps: 100,
            sim_config: String::new(),
            jpeg_quality: 90,
            oracle: EvalOracle::ExpertActions,
            episodes: vec![spec("indoor", "basic", 0)],
            deadline_ms: 1000,
        };
        let p = EpisodeParams::from_job(&job, WorkerId::new("w").unwrap());
        assert_eq!((p.eval, p.job, p.k, p.num_samples, p.max_steps, p.prior), (1, 2, 4, 8, 100, WirePrior::Rule));
        assert_eq!((p.jpeg_quality, p.oracle), (Some(90), EvalOracle::ExpertActions));
        let lossless = EpisodeParams::from_job(&EvalJob { jpeg_quality: 0, ..job }, WorkerId::new("w").unwrap());
        assert_eq!(lossless.jpeg_quality, None);
    }
}
