//! One evaluation episode against an environment server (`--eval-environment zenoh`): the same
//! navigation loop and scoring as [`super::episode::run_episode`], with the world on the other
//! side of [`EnvClient`] (docs/environment-protocol.md) instead of the built-in simulator.
//!
//! The episode's [`EvalEpisodeSpec`] (scene, world seed, task, task seed) is the reset's task;
//! the server's reply gives the map, the goal and the robot's rate and limits (the navigator
//! runs with them); each control step sends the navigator's command (or, for a server that takes
//! waypoints, its followed waypoint) and reads back the observation, collisions, success and
//! done. The localisation error is measured, and the true-localisation oracle runs, when the
//! server gives every map node's position; the expert-actions oracle needs the simulator's
//! planner and is refused. Like `run_episode` this never panics: every failure is a result with
//! `error` set.

use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use navifleet_dataset::ImageSize;
use navifleet_dataset::env_image::decode_env_image;
use navifleet_policy::Policy;
use navifleet_policy::navigate::TopoNavigator;
use navifleet_protocol::{
    EnvAction, EnvActionKind, EnvClient, EnvObservation, EnvTask, EnvTermination, EvalEpisodeSpec, EvalOracle,
    EvalResult, MAX_TRACE_POINTS,
};
use navifleet_sim::{Controller, Observation, Point, Pose2};

use super::diagnosis::{Ending, classify, localization_stats};
use super::episode::{Drive, EpisodeParams, NavController, blank_result, navigator_config, one_line, subsample};
use navifleet_dataset::camera::FrameTransform;

/// Control steps an episode is given at most when the job sets no cap (the server is expected
/// to end its episodes itself; this only bounds one that never does).
pub const MAX_REMOTE_STEPS: u32 = 100_000;

/// Runs one episode of `spec` on the environment server behind `client` and scores it.
pub fn run_remote_episode(
    policy: &Policy,
    client: &mut EnvClient,
    spec: &EvalEpisodeSpec,
    params: &EpisodeParams,
) -> EvalResult {
    let mut result = blank_result(spec, params);
    match drive(policy, client, spec, params) {
        Ok(run) => {
            let error = run.error.map(|e| one_line(&e));
            result.success = run.success && error.is_none();
            result.termination = run.termination;
            result.collisions = run.collisions;
            result.path_length_m = run.path_length_m as f32;
            result.final_goal_distance_m = run.final_goal_distance_m as f32;
            result.time_s = run.time_s as f32;
            result.steps = run.steps;
            result.inference_ms = run.inference_ms;
            result.trace = subsample(&run.points, MAX_TRACE_POINTS);
            result.localization = localization_stats(&run.abs_errors);
            let ending = Ending {
                error: error.is_some(),
                success: result.success,
                collisions: run.collisions,
                stuck_in_contact: run.stuck_in_contact,
            };
            result.outcome = classify(&ending, &run.abs_errors);
            result.error = error;
        }
        Err(e) => {
            result.termination = "error".into();
            result.error = Some(one_line(&e));
        }
    }
    if let Some(e) = &result.error {
        tracing::warn!(episode = spec.index, env = %client.env(), "remote evaluation episode failed: {e}");
    }
    result
}

/// What a finished remote episode left behind.
struct Remote {
    success: bool,
    termination: String,
    collisions: u32,
    path_length_m: f64,
    final_goal_distance_m: f64,
    time_s: f64,
    steps: u32,
    inference_ms: f32,
    points: Vec<[f64; 2]>,
    abs_errors: Vec<u32>,
    stuck_in_contact: bool,
    error: Option<anyhow::Error>,
}

fn frame(obs: &EnvObservation, what: &str) -> Result<Vec<u8>> {
    decode_env_image(&obs.image, &|| what.to_string()).map_err(anyhow::Error::from)
}

fn drive(policy: &Policy, client: &mut EnvClient, spec: &EvalEpisodeSpec, params: &EpisodeParams) -> Result<Remote> {
    if params.oracle == EvalOracle::ExpertActions {
        bail!(
            "the expert-actions oracle needs the built-in simulator's planner; environment server {} has none",
            client.env()
        );
    }
    let wait = Duration::from_millis(client.config().reset_timeout_ms);
    if !client.wait_for_server(wait)? {
        bail!("no environment server {} is visible on the network (waited {wait:?})", client.env());
    }
    let what = format!(
        "{} {} task {} in world {} on environment {}",
        spec.scene,
        spec.task,
        spec.seed,
        spec.world_seed,
        client.env()
    );
    let task =
        EnvTask { scene: spec.scene.clone(), world_seed: spec.world_seed, task: spec.task.clone(), seed: spec.seed };
    let started = client.reset(task).with_context(|| format!("resetting for {what}"))?;

    let [width, height] = policy.config().image_size;
    let size = ImageSize {
        width: u32::try_from(width).context("model image width")?,
        height: u32::try_from(height).context("model image height")?,
    };
    let transform = FrameTransform { size, jpeg_quality: params.jpeg_quality };
    let last = started.goal_node as usize;
    let nodes = started.map[..=last]
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let rgb = decode_env_image(&n.image, &|| format!("map node {i}"))?;
            transform.apply(&rgb, n.image.width, n.image.height).with_context(|| format!("transforming map node {i}"))
        })
        .collect::<Result<Vec<_>>>()?;
    let node_refs: Vec<&[u8]> = nodes.iter().map(Vec::as_slice).collect();
    let positions: Option<Vec<Point>> = started.map[..=last].iter().map(|n| n.position).collect();
    let cfg = navigator_config(params, started.control_rate_hz, started.max_v, started.max_w);
    let nav = TopoNavigator::new(policy.clone(), &node_refs, cfg).context("setting up the navigator")?;
    let mode = match params.oracle {
        EvalOracle::TrueLocalisation if positions.is_none() => {
            bail!("the true-localisation oracle needs every map node's position; {what} gives none for some")
        }
        EvalOracle::TrueLocalisation => Drive::TrueLocalisation,
        _ => Drive::Policy,
    };
    let goal = started.goal_position.or_else(|| positions.as_ref().and_then(|p| p.last().copied()));
    let mut controller = NavController::new(nav, transform, spec.seed).with_oracle(mode, positions.unwrap_or_default());

    let cap = if params.max_steps > 0 { params.max_steps } else { MAX_REMOTE_STEPS };
    let mut obs = started.observation;
    let mut rgb = frame(&obs, "first camera frame")?;
    let mut points = vec![[obs.pose.x, obs.pose.y]];
    let (mut steps, mut collisions, mut path, mut success, mut collided) = (0u32, 0u32, 0.0f64, false, false);
    let mut done: Option<EnvTermination> = None;
    let mut capped = false;
    loop {
        if done.is_some() {
            break;
        }
        if steps >= cap {
            capped = true;
            break;
        }
        let sim_obs = Observation {
            image: &rgb,
            width: obs.image.width,
            height: obs.image.height,
            odometry: Pose2::new(obs.pose.x, obs.pose.y, obs.pose.yaw),
            time_s: obs.time_s,
            step: u64::from(steps),
            bumper: collided,
        };
        let command = controller.act(&sim_obs);
        if controller.error.is_some() {
            break;
        }
        let action = match started.action {
            EnvActionKind::Velocity => EnvAction::Velocity { v: command.v, w: command.w },
            EnvActionKind::Waypoint => {
                let [x, y] = controller.last_waypoint.unwrap_or([0.0, 0.0]);
                EnvAction::Waypoint { x, y }
            }
        };
        let step = client.act(action).with_context(|| format!("control step {steps} of {what}"))?;
        steps = step.step;
        rgb = frame(&step.observation, &format!("step {steps} camera frame"))?;
        let p = [step.observation.pose.x, step.observation.pose.y];
        let prev = points.last().copied().unwrap_or(p);
        path += (p[0] - prev[0]).hypot(p[1] - prev[1]);
        points.push(p);
        collided = step.collided;
        collisions += u32::from(step.collided);
        success = step.success;
        done = step.done;
        obs = step.observation;
    }
    let termination = match (&controller.error, done, capped) {
        (Some(_), _, _) => "error".to_string(),
        (None, Some(t), _) => t.name().to_string(),
        (None, None, true) if params.max_steps > 0 => "step_cap".to_string(),
        _ => "timeout".to_string(),
    };
    let end = points.last().copied().ok_or_else(|| anyhow!("no pose was observed"))?;
    Ok(Remote {
        success,
        termination,
        collisions,
        path_length_m: path,
        final_goal_distance_m: goal.map_or(0.0, |g| (end[0] - g[0]).hypot(end[1] - g[1])),
        time_s: obs.time_s,
        steps,
        inference_ms: controller.mean_inference_ms(),
        stuck_in_contact: done == Some(EnvTermination::Stuck) && collided,
        abs_errors: std::mem::take(&mut controller.abs_errors),
        error: controller.error.take(),
        points,
    })
}
