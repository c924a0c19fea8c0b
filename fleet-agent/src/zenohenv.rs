//! [`ZenohEnvironment`]: an outside simulator that serves the environment protocol
//! (docs/environment-protocol.md) on the deployment's Zenoh network, as an [`Environment`]. Any
//! Gymnasium environment with image observations becomes one with the repository's Python
//! package (`clients/python/`, `python -m navifleet_env`).
//!
//! Episodes cycle through the configured `(scene, world seed, task, task seed)` combinations,
//! like the built-in simulator's: `begin` resets the server for the next one (its reply carries
//! the topological map, the goal and the first observation), `apply` sends one action per
//! control period (a velocity command, or the followed waypoint with `action = "waypoint"`) and
//! keeps the observation that comes back for the next `observe`, `end` reports the server's
//! verdict (`success`), the collisions it reported and the path driven.
//!
//! The requests go through [`navifleet_protocol::EnvClient`], the same client the evaluation
//! worker uses: bounded replies, timeouts on every request, bounded retries. While no server is
//! visible (or none answers a reset), `begin` returns `Ok(None)` and is asked again; a server
//! that refuses a task has it skipped; anything else (an undecodable reply, another protocol
//! version, a server lost mid-episode) is an environment error that stops the agent.

use std::collections::BTreeMap;

use navifleet_dataset::ControlSource;
use navifleet_dataset::env_image::decode_env_image;
use navifleet_policy::navigate::VelocityCommand;
use navifleet_protocol::{
    EnvAction, EnvActionKind, EnvClient, EnvClientConfig, EnvError, EnvErrorKind, EnvInfoEntry, EnvObservation,
    EnvTask, EnvTermination, Keys, MAX_NAME_LEN,
};
use serde::{Deserialize, Serialize};

use crate::environment::{
    Applied, EndReason, EnvInfo, Environment, EpisodeOutcome, EpisodeStart, MapNode, Observation, Odometry, Termination,
};
use crate::error::{AgentError, Result};
use crate::task_cycle::TaskCycle;

/// `[environment.zenoh]`: which environment server to drive, with which tasks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohEnvConfig {
    /// The server's environment id (`python -m navifleet_env --env-id`): it serves
    /// `nf/<deployment>/env/<env>/{reset,act}`.
    pub env: String,
    /// What the agent sends each tick: `velocity` (the PD controller's command) or `waypoint`
    /// (the followed waypoint, robot frame; the environment's controller tracks it). Must be
    /// what the server takes.
    pub action: EnvActionKind,
    /// Scene names sent in each reset (free text to the protocol).
    pub scenes: Vec<String>,
    /// World seeds per scene.
    pub world_seeds: Vec<u64>,
    /// Task names.
    pub tasks: Vec<String>,
    /// First task seed.
    pub first_seed: u64,
    /// Task seeds per (scene, world, task): `first_seed .. first_seed + seeds`, cycled forever.
    pub seeds: u64,
    /// Pace ticks by the wall clock (a simulator that runs in real time, a live demo); false runs
    /// them back to back, as fast as the server answers.
    pub realtime: bool,
    /// How long one reset waits for its reply, ms.
    pub reset_timeout_ms: u64,
    /// How long one act waits for its reply, ms.
    pub act_timeout_ms: u64,
    /// Queries per request before it fails.
    pub attempts: u32,
    /// Retry n waits `n × retry_backoff_ms`.
    pub retry_backoff_ms: u64,
    /// Largest camera frame or map image accepted, pixels.
    pub max_image_pixels: u64,
    /// Largest topological map accepted, nodes.
    pub max_map_nodes: usize,
}

impl Default for ZenohEnvConfig {
    fn default() -> Self {
        let c = EnvClientConfig::default();
        Self {
            env: c.env,
            action: EnvActionKind::Velocity,
            scenes: vec!["default".into()],
            world_seeds: vec![0],
            tasks: vec!["basic".into()],
            first_seed: 0,
            seeds: 10,
            realtime: false,
            reset_timeout_ms: c.reset_timeout_ms,
            act_timeout_ms: c.act_timeout_ms,
            attempts: c.attempts,
            retry_backoff_ms: c.retry_backoff_ms,
            max_image_pixels: c.max_image_pixels,
            max_map_nodes: c.max_map_nodes,
        }
    }
}

impl ZenohEnvConfig {
    /// The client's settings.
    pub fn client(&self) -> EnvClientConfig {
        EnvClientConfig {
            env: self.env.clone(),
            reset_timeout_ms: self.reset_timeout_ms,
            act_timeout_ms: self.act_timeout_ms,
            attempts: self.attempts,
            retry_backoff_ms: self.retry_backoff_ms,
            max_image_pixels: self.max_image_pixels,
            max_map_nodes: self.max_map_nodes,
        }
    }

    /// Names the first bad field.
    pub fn validate(&self) -> Result<()> {
        let p = "environment.zenoh";
        self.client().validate().map_err(|e| match e {
            EnvError::Config { field, reason } => AgentError::config(format!("{p}.{field}"), reason),
            other => AgentError::config(p, other.to_string()),
        })?;
        self.cycle().validate(p)?;
        for (field, names) in [("scenes", &self.scenes), ("tasks", &self.tasks)] {
            if let Some(n) = names.iter().find(|n| n.is_empty() || n.len() > MAX_NAME_LEN) {
                return Err(AgentError::config(
                    format!("{p}.{field}"),
                    format!("{n:?} is not 1..={MAX_NAME_LEN} bytes"),
                ));
            }
        }
        Ok(())
    }

    /// The task lists as the cycle of episodes the agent runs.
    fn cycle(&self) -> TaskCycle<'_> {
        TaskCycle {
            scenes: &self.scenes,
            world_seeds: &self.world_seeds,
            tasks: &self.tasks,
            first_seed: self.first_seed,
            seeds: self.seeds,
        }
    }

    /// The task of combination `n` of the cycle; `None` for a config that fails validation.
    fn task(&self, n: u64) -> Option<EnvTask> {
        self.cycle().nth(n).map(|t| EnvTask {
            scene: t.scene.to_owned(),
            world_seed: t.world_seed,
            task: t.task.to_owned(),
            seed: t.seed,
        })
    }
}

/// The running episode.
struct Running {
    task: EnvTask,
    frame: Vec<u8>,
    width: u32,
    height: u32,
    odometry: Odometry,
    time_s: f64,
    done: Option<Termination>,
    success: bool,
    collisions: u32,
    path_length_m: f64,
    steps: u32,
    info: Vec<EnvInfoEntry>,
}

/// An environment server as an [`Environment`] (see the module docs).
pub struct ZenohEnvironment {
    cfg: ZenohEnvConfig,
    client: EnvClient,
    control_rate_hz: f64,
    max_v: f64,
    next: u64,
    waiting_logged: bool,
    running: Option<Running>,
}

impl std::fmt::Debug for ZenohEnvironment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZenohEnvironment").field("env", self.client.env()).field("next", &self.next).finish()
    }
}

fn env_err(e: EnvError) -> AgentError {
    AgentError::environment(e.to_string())
}

fn termination(t: EnvTermination) -> Termination {
    match t {
        EnvTermination::GoalReached => Termination::GoalReached,
        EnvTermination::Timeout => Termination::Timeout,
        EnvTermination::Stuck => Termination::Stuck,
        EnvTermination::Cancelled => Termination::Cancelled,
        EnvTermination::Failed => Termination::Failed,
    }
}

impl ZenohEnvironment {
    /// A client of the server `cfg.env` on `session` (the deployment's), for an agent that runs
    /// at `control_rate_hz` with top speed `max_v` (the recorded waypoint spacing is
    /// `max_v / control_rate_hz`, as for the built-in simulator). Sends nothing yet.
    pub fn new(
        cfg: &ZenohEnvConfig,
        session: &zenoh::Session,
        keys: &Keys,
        control_rate_hz: f64,
        max_v: f64,
    ) -> Result<Self> {
        cfg.validate()?;
        let client = EnvClient::new(session, keys, &cfg.client()).map_err(env_err)?;
        tracing::info!(env = %client.env(), action = cfg.action.name(), "driving an environment server over Zenoh");
        Ok(Self { cfg: cfg.clone(), client, control_rate_hz, max_v, next: 0, waiting_logged: false, running: None })
    }

    fn take_observation(run: &mut Running, obs: &EnvObservation, what: &str) -> Result<()> {
        let frame = decode_env_image(&obs.image, &|| what.to_string())?;
        let odometry = Odometry { x: obs.pose.x, y: obs.pose.y, yaw: obs.pose.yaw };
        run.path_length_m += (odometry.x - run.odometry.x).hypot(odometry.y - run.odometry.y);
        (run.frame, run.width, run.height) = (frame, obs.image.width, obs.image.height);
        run.odometry = odometry;
        run.time_s = obs.time_s;
        Ok(())
    }

    fn start(&mut self, task: EnvTask) -> Result<Option<EpisodeStart>> {
        let started = match self.client.reset(task.clone()) {
            Ok(s) => s,
            Err(e) if e.is_no_reply() => {
                tracing::warn!(error = %e, "the environment server did not answer the reset; asking again");
                return Ok(None);
            }
            Err(EnvError::Refused { kind: EnvErrorKind::BadTask, message, .. }) => {
                tracing::warn!(scene = %task.scene, world = task.world_seed, task = %task.task, seed = task.seed, %message, "the environment server refused the task; skipping it");
                self.next += 1;
                return Ok(None);
            }
            Err(e) => return Err(env_err(e)),
        };
        self.next += 1;
        if (started.control_rate_hz - self.control_rate_hz).abs() > 1e-9 {
            return Err(AgentError::config(
                "control.rate_hz",
                format!(
                    "is {} Hz but environment server {} runs at {} Hz",
                    self.control_rate_hz,
                    self.client.env(),
                    started.control_rate_hz
                ),
            ));
        }
        if started.action != self.cfg.action {
            return Err(AgentError::config(
                "environment.zenoh.action",
                format!("is {} but the server takes {} actions", self.cfg.action.name(), started.action.name()),
            ));
        }
        let nodes = started
            .map
            .iter()
            .enumerate()
            .map(|(i, n)| {
                let image = decode_env_image(&n.image, &|| format!("map node {i}"))?;
                Ok(MapNode { id: u32::try_from(i).unwrap_or(u32::MAX), image })
            })
            .collect::<Result<Vec<_>>>()?;
        let first = &started.observation;
        let mut run = Running {
            task: task.clone(),
            frame: Vec::new(),
            width: 0,
            height: 0,
            odometry: Odometry { x: first.pose.x, y: first.pose.y, yaw: first.pose.yaw },
            time_s: 0.0,
            done: None,
            success: false,
            collisions: 0,
            path_length_m: 0.0,
            steps: 0,
            info: Vec::new(),
        };
        Self::take_observation(&mut run, first, "first camera frame")?;
        let mut extra = BTreeMap::from([
            ("environment".to_string(), "zenoh".to_string()),
            ("env.id".to_string(), self.client.env().to_string()),
            ("env.scene".to_string(), task.scene.clone()),
            ("env.world_seed".to_string(), task.world_seed.to_string()),
            ("env.task".to_string(), task.task.clone()),
            ("env.task_seed".to_string(), task.seed.to_string()),
            ("env.action".to_string(), self.cfg.action.name().to_string()),
        ]);
        for e in &started.info {
            extra.insert(format!("env.info.{}", e.key), e.value.clone());
        }
        let (width, height) = started.map.first().map_or((0, 0), |n| (n.image.width, n.image.height));
        self.running = Some(run);
        Ok(Some(EpisodeStart {
            map_id: started.map_id,
            world_id: started.world_id,
            nodes,
            width,
            height,
            goal_node: started.goal_node as usize,
            goal_position: started.goal_position,
            extra,
        }))
    }

    fn running(&mut self) -> Result<&mut Running> {
        self.running.as_mut().ok_or_else(|| AgentError::environment("no episode is running"))
    }
}

impl Environment for ZenohEnvironment {
    fn info(&self) -> EnvInfo {
        EnvInfo {
            name: format!("navifleet-env {} (zenoh environment {})", env!("CARGO_PKG_VERSION"), self.client.env()),
            metric_waypoint_spacing_m: self.max_v / self.control_rate_hz,
            control_rate_hz: self.control_rate_hz,
            realtime: self.cfg.realtime,
        }
    }

    fn begin(&mut self) -> Result<Option<EpisodeStart>> {
        if self.running.is_some() {
            return Err(AgentError::environment("begin while an episode is running"));
        }
        if !self.client.server_visible().map_err(env_err)? {
            if !self.waiting_logged {
                tracing::info!(env = %self.client.env(), "waiting for the environment server to appear");
                self.waiting_logged = true;
            }
            return Ok(None);
        }
        self.waiting_logged = false;
        let task =
            self.cfg.task(self.next).ok_or_else(|| AgentError::config("environment.zenoh", "no tasks to run"))?;
        self.start(task)
    }

    fn observe(&mut self) -> Result<Observation<'_>> {
        let run = self.running.as_ref().ok_or_else(|| AgentError::environment("no episode is running"))?;
        Ok(Observation {
            frame: &run.frame,
            width: run.width,
            height: run.height,
            odometry: run.odometry,
            time_s: run.time_s,
            done: run.done,
        })
    }

    fn apply(&mut self, command: VelocityCommand) -> Result<Applied> {
        self.apply_decision(command, None)
    }

    fn apply_decision(&mut self, command: VelocityCommand, waypoint: Option<[f64; 2]>) -> Result<Applied> {
        let action = match self.cfg.action {
            EnvActionKind::Velocity => EnvAction::Velocity { v: command.v, w: command.w },
            // No waypoint (no inference, an overrun, a rejection): stay where you are.
            EnvActionKind::Waypoint => {
                let [x, y] = waypoint.unwrap_or([0.0, 0.0]);
                EnvAction::Waypoint { x, y }
            }
        };
        let step = self.client.act(action).map_err(env_err)?;
        let run = self.running()?;
        run.steps = step.step;
        Self::take_observation(run, &step.observation, &format!("step {} camera frame", step.step))?;
        run.collisions += u32::from(step.collided);
        run.success = step.success;
        run.done = step.done.map(termination);
        run.info = step.info;
        Ok(Applied { command, source: ControlSource::Policy, collided: step.collided })
    }

    fn end(&mut self, reason: &EndReason) -> Result<EpisodeOutcome> {
        let run = self.running.take().ok_or_else(|| AgentError::environment("no episode is running"))?;
        let success = run.success && !matches!(reason, EndReason::Interrupted | EndReason::Error(_));
        let mut extra = BTreeMap::from([
            ("env.steps".to_string(), run.steps.to_string()),
            ("env.time_s".to_string(), format!("{:.2}", run.time_s)),
            ("env.success".to_string(), run.success.to_string()),
        ]);
        for e in &run.info {
            extra.insert(format!("env.final.{}", e.key), e.value.clone());
        }
        tracing::debug!(scene = %run.task.scene, seed = run.task.seed, steps = run.steps, success, "environment episode ended");
        Ok(EpisodeOutcome {
            success,
            collisions: run.collisions,
            path_length_m: run.path_length_m,
            termination: reason.name().to_string(),
            extra,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cycle_nests_scenes_worlds_tasks_seeds() {
        let cfg = ZenohEnvConfig {
            scenes: vec!["a".into(), "b".into()],
            world_seeds: vec![7, 8],
            tasks: vec!["basic".into()],
            first_seed: 10,
            seeds: 2,
            ..ZenohEnvConfig::default()
        };
        cfg.validate().unwrap();
        let got: Vec<(String, u64, u64)> =
            (0..9).map(|n| cfg.task(n).unwrap()).map(|t| (t.scene, t.world_seed, t.seed)).collect();
        let want = [("a", 7, 10), ("a", 7, 11), ("a", 8, 10), ("a", 8, 11), ("b", 7, 10), ("b", 7, 11), ("b", 8, 10)];
        for (g, w) in got.iter().zip(want) {
            assert_eq!((g.0.as_str(), g.1, g.2), w);
        }
        assert_eq!(got[8], got[0], "the cycle repeats");
    }

    #[test]
    fn bad_settings_name_their_field() {
        type Change = fn(&mut ZenohEnvConfig);
        let cases: [(Change, &str); 5] = [
            (|c| c.env = "two words".into(), "environment.zenoh.env"),
            (|c| c.act_timeout_ms = 0, "environment.zenoh.act_timeout_ms"),
            (|c| c.max_map_nodes = 0, "environment.zenoh.max_map_nodes"),
            (|c| c.tasks.clear(), "environment.zenoh"),
            (|c| c.scenes = vec![String::new()], "environment.zenoh.scenes"),
        ];
        for (change, field) in cases {
            let mut c = ZenohEnvConfig::default();
            change(&mut c);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
    }
}
