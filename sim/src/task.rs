//! Task specifications: everything needed to reproduce one navigation trial, small enough to
//! put in an evaluation job message or a TOML file. The world itself is regenerated from
//! `(scene, world_seed)`; adaptation obstacles from `task_seed`.

use std::path::Path as FsPath;

use serde::{Deserialize, Serialize};

use crate::config::SimConfig;
use crate::error::{Result, SimError, check_range};
use crate::files::{self, FileFormat};
use crate::geometry::{Point, Pose2, dist, point_at_arc};
use crate::planner::Planner;
use crate::rng::{Stream, index, stream_rng, uniform};
use crate::scene::Scene;
use crate::world::{SceneKind, World};
use crate::worldgen::generate;

/// Version written into task files.
pub const TASK_FORMAT_VERSION: u32 = 1;

/// The paper's two task families.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskKind {
    /// The world is exactly as the topological map recorded it.
    Basic,
    /// Extra obstacles (boxes indoor, vehicles outdoor) stand on or near the route; the map's
    /// images do not show them.
    Adaptation,
}

/// One reproducible trial.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskSpec {
    /// File format version, [`TASK_FORMAT_VERSION`].
    pub version: u32,
    /// Scene family.
    pub scene: SceneKind,
    /// Seed of the world generator.
    pub world_seed: u64,
    /// Basic or adaptation.
    pub task: TaskKind,
    /// Seed for task-specific randomness (adaptation obstacles, expert noise).
    pub task_seed: u64,
    /// Start pose (the robot faces along the route).
    pub start: Pose2,
    /// Goal position.
    pub goal: Point,
    /// Time limit in seconds.
    pub time_limit_s: f64,
    /// Success radius in metres.
    pub goal_radius_m: f64,
}

impl TaskSpec {
    /// Checks the spec's own fields (not whether start/goal are free: that needs the world).
    pub fn validate(&self) -> Result<()> {
        if self.version != TASK_FORMAT_VERSION {
            return Err(SimError::UnsupportedVersion {
                what: "task",
                found: self.version,
                supported: TASK_FORMAT_VERSION,
            });
        }
        for (n, v) in [
            ("start.x", self.start.x),
            ("start.y", self.start.y),
            ("start.yaw", self.start.yaw),
            ("goal[0]", self.goal[0]),
            ("goal[1]", self.goal[1]),
        ] {
            check_range(&format!("task.{n}"), v, -1.0e6, 1.0e6)?;
        }
        check_range("task.time_limit_s", self.time_limit_s, 1.0, 1.0e5)?;
        check_range("task.goal_radius_m", self.goal_radius_m, 0.05, 10.0)
    }

    /// Serialises as JSON or TOML.
    pub fn to_text(&self, format: FileFormat) -> Result<String> {
        files::to_text(self, format, "task spec")
    }

    /// Parses and validates.
    pub fn from_text(text: &str, format: FileFormat) -> Result<TaskSpec> {
        let t: TaskSpec = files::from_text(text, format, "task spec")?;
        t.validate()?;
        Ok(t)
    }

    /// Writes to `path` (`.toml` or JSON by extension).
    pub fn save(&self, path: &FsPath) -> Result<()> {
        files::save(self, path, "task spec")
    }

    /// Reads and validates a task file.
    pub fn load(path: &FsPath) -> Result<TaskSpec> {
        let t: TaskSpec = files::load(path, "task spec")?;
        t.validate()?;
        Ok(t)
    }
}

/// How tasks are sampled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskSamplingConfig {
    /// Route length range in metres, measured along the expert's path (default [20, 150]).
    pub route_length_m: [f64; 2],
    /// Success radius in metres (default 1.0).
    pub goal_radius_m: f64,
    /// Time limit = `time_margin_s + time_factor * route / max_v` (default factor 2).
    pub time_factor: f64,
    /// See `time_factor` (default 60 s).
    pub time_margin_s: f64,
    /// Room beyond the planner's hard margin required at start and goal, metres (default 0.3).
    pub min_endpoint_clearance_m: f64,
    /// Start/goal draws before giving up (default 60).
    pub max_attempts: u32,
}

impl Default for TaskSamplingConfig {
    fn default() -> Self {
        TaskSamplingConfig {
            route_length_m: [20.0, 150.0],
            goal_radius_m: 1.0,
            time_factor: 2.0,
            time_margin_s: 60.0,
            min_endpoint_clearance_m: 0.3,
            max_attempts: 60,
        }
    }
}

impl TaskSamplingConfig {
    /// Checks ranges; `prefix` is prepended to field names.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let f = |n: &str| format!("{prefix}.{n}");
        check_range(&f("route_length_m[0]"), self.route_length_m[0], 1.0, 2000.0)?;
        check_range(&f("route_length_m[1]"), self.route_length_m[1], self.route_length_m[0], 4000.0)?;
        check_range(&f("goal_radius_m"), self.goal_radius_m, 0.05, 10.0)?;
        check_range(&f("time_factor"), self.time_factor, 1.0, 100.0)?;
        check_range(&f("time_margin_s"), self.time_margin_s, 0.0, 3600.0)?;
        check_range(&f("min_endpoint_clearance_m"), self.min_endpoint_clearance_m, 0.0, 5.0)?;
        if !(1..=10_000).contains(&self.max_attempts) {
            return Err(SimError::config(f("max_attempts"), "must be in 1..=10000"));
        }
        Ok(())
    }
}

/// Samples many tasks in one world without regenerating it (world, scene and planner are built once).
#[derive(Debug)]
pub struct TaskSampler {
    scene_kind: SceneKind,
    world_seed: u64,
    world: World,
    scene: Scene,
    planner: Planner,
    /// Free cells of the largest connected region with enough clearance for an endpoint.
    candidates: Vec<u32>,
    cfg: SimConfig,
}

impl TaskSampler {
    /// Generates the world for `(scene, world_seed)` and prepares sampling.
    pub fn new(scene: SceneKind, world_seed: u64, cfg: &SimConfig) -> Result<TaskSampler> {
        cfg.validate()?;
        let world = generate(scene, world_seed, &cfg.worldgen)?;
        let compiled = Scene::compile(&world)?;
        let planner = Planner::new(&compiled, cfg.robot.radius_m, &cfg.planner)?;
        let (labels, sizes) = planner.grid().components();
        let main = sizes.iter().enumerate().max_by_key(|(_, s)| **s).map(|(i, _)| i as u32);
        let (nx, _) = planner.grid().size();
        let min_clear = cfg.tasks.min_endpoint_clearance_m;
        // Every third cell in each direction (0.3 m at the default resolution) is plenty of
        // choice and keeps the goal filter cheap.
        let candidates = labels
            .iter()
            .enumerate()
            .filter(|(k, l)| {
                let (i, j) = (k % nx, k / nx);
                i % 3 == 0
                    && j % 3 == 0
                    && Some(**l) == main
                    && planner.grid().clearance_at(planner.grid().center(i, j)) >= min_clear
            })
            .map(|(k, _)| k as u32)
            .collect();
        Ok(TaskSampler { scene_kind: scene, world_seed, world, scene: compiled, planner, candidates, cfg: cfg.clone() })
    }

    /// The generated world.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The compiled scene.
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// The planner of the world.
    pub fn planner(&self) -> &Planner {
        &self.planner
    }

    /// Draws a start/goal pair whose expert route length lies in the configured range.
    pub fn sample(&self, task: TaskKind, task_seed: u64) -> Result<TaskSpec> {
        let tc = &self.cfg.tasks;
        let mut rng = stream_rng(task_seed, Stream::TaskSample, self.world_seed ^ ((self.scene_kind as u64) << 62));
        let grid = self.planner.grid();
        let (nx, _) = grid.size();
        let mut reason = String::from("no free space in the world");
        if self.candidates.is_empty() {
            return Err(SimError::SamplingFailed { what: "task endpoints", attempts: 0, reason });
        }
        let [lo, hi] = tc.route_length_m;
        for _ in 0..tc.max_attempts {
            let s = self.candidates[index(&mut rng, self.candidates.len())] as usize;
            let start = grid.center(s % nx, s / nx);
            let field = self.planner.distance_field(start);
            let want = uniform(&mut rng, lo, hi);
            // Grid paths run a few percent longer than the smoothed route; aim slightly high.
            let goals: Vec<u32> = self
                .candidates
                .iter()
                .copied()
                .filter(|&g| {
                    (field.at(grid.center(g as usize % nx, g as usize / nx)) as f64 - want * 1.04).abs()
                        < 0.05 * want + 0.5
                })
                .collect();
            if goals.is_empty() {
                reason = format!("no goal about {want:.1} m from ({:.1}, {:.1})", start[0], start[1]);
                continue;
            }
            let g = goals[index(&mut rng, goals.len())] as usize;
            let goal = grid.center(g % nx, g / nx);
            let path = match self.planner.plan(start, goal) {
                Ok(p) => p,
                Err(e) => {
                    reason = e.to_string();
                    continue;
                }
            };
            let len = path.length();
            if len < lo || len > hi {
                reason = format!("route of {len:.1} m is outside [{lo}, {hi}]");
                continue;
            }
            let (ahead, _) = point_at_arc(&path.points, 0.5_f64.min(len));
            let yaw = if dist(ahead, start) > 1e-6 { (ahead[1] - start[1]).atan2(ahead[0] - start[0]) } else { 0.0 };
            return Ok(TaskSpec {
                version: TASK_FORMAT_VERSION,
                scene: self.scene_kind,
                world_seed: self.world_seed,
                task,
                task_seed,
                start: Pose2::new(start[0], start[1], yaw),
                goal,
                time_limit_s: tc.time_margin_s + tc.time_factor * len / self.cfg.robot.max_v,
                goal_radius_m: tc.goal_radius_m,
            });
        }
        Err(SimError::SamplingFailed { what: "task endpoints", attempts: tc.max_attempts, reason })
    }
}
