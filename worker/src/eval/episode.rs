//! One evaluation episode: a checkpoint driving the simulated robot through a task with the
//! paper's topological-map loop ([`navifleet_policy::navigate::TopoNavigator`]), scored as an
//! [`EvalResult`].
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
    CheckpointId, EvalEpisodeSpec, EvalJob, EvalResult, MAX_TEXT_LEN, MAX_TRACE_POINTS, WirePrior, WorkerId,
};
use navifleet_sim::{
    Command, Controller, EpisodeRunner, Observation, SceneKind, SimConfig, Task, TaskKind, TaskSampler, Termination,
};
use rand::SeedableRng;
use rand::rngs::StdRng;

use super::frames::FrameTransform;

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

/// A result for `spec` with every metric zero and no error: what [`run_episode`] fills in, and
/// what the job loop turns into an errored result when an episode cannot run at all.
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
    let cfg = NavigatorConfig {
        num_samples: params.num_samples as usize,
        steps: params.k as usize,
        prior: Some(prior_kind(params.prior)),
        rate_hz: robot.control_hz,
        max_v: robot.max_v,
        max_w: robot.max_w,
        ..NavigatorConfig::default()
    };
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
    let mut controller = NavController::new(nav, transform, spec.seed);
    let mut runner = EpisodeRunner::new(&sim.robot, &sim.camera, &sim.runner)?;
    let episode = runner.run(&task.scene, &setup, &mut controller).with_context(|| format!("running {what}"))?;
    Ok(Driven {
        points: episode.trajectory.points(),
        step_capped,
        inference_ms: controller.mean_inference_ms(),
        error: controller.error,
        metrics: episode.metrics,
    })
}

/// The simulator's [`Controller`] around a [`TopoNavigator`]. `act` cannot fail, so the first
/// error (a bad frame, a policy error, a non-finite action) is kept here and every later tick
/// commands a stop without calling the policy; the runner's stuck detector then ends the episode
/// within `runner.stuck_window_s` of simulated time (renders only, no inference).
struct NavController {
    nav: TopoNavigator,
    transform: FrameTransform,
    rng: StdRng,
    error: Option<anyhow::Error>,
    inference: Duration,
    inferred: u32,
}

impl NavController {
    fn new(nav: TopoNavigator, transform: FrameTransform, seed: u64) -> Self {
        Self { nav, transform, rng: StdRng::seed_from_u64(seed), error: None, inference: Duration::ZERO, inferred: 0 }
    }

    fn try_act(&mut self, obs: &Observation<'_>) -> Result<Command> {
        let frame = self.transform.apply(obs.image, obs.width, obs.height)?;
        let step = self.nav.step(&frame, &mut self.rng)?;
        if step.inferred {
            self.inference += step.inference_time;
            self.inferred += 1;
        }
        Ok(Command { v: step.command.v, w: step.command.w })
    }

    /// Mean wall time of the steps that ran the policy, in milliseconds (0 if none did).
    fn mean_inference_ms(&self) -> f32 {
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
fn subsample(points: &[[f64; 2]], max: usize) -> Vec<[f32; 2]> {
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
fn one_line(e: &anyhow::Error) -> String {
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
            episodes: vec![spec("indoor", "basic", 0)],
            deadline_ms: 1000,
        };
        let p = EpisodeParams::from_job(&job, WorkerId::new("w").unwrap());
        assert_eq!((p.eval, p.job, p.k, p.num_samples, p.max_steps, p.prior), (1, 2, 4, 8, 100, WirePrior::Rule));
        assert_eq!(p.jpeg_quality, Some(90));
        let lossless = EpisodeParams::from_job(&EvalJob { jpeg_quality: 0, ..job }, WorkerId::new("w").unwrap());
        assert_eq!(lossless.jpeg_quality, None);
    }
}
