//! A [`TaskSpec`] made runnable: the world regenerated from its seed, the expert route, the
//! topological map recorded along it in the world as mapped, and — for adaptation tasks — the
//! world with the extra obstacles that episodes actually run in.

use crate::adaptation::add_obstacles;
use crate::config::SimConfig;
use crate::controller::Controller;
use crate::error::{Result, SimError};
use crate::expert::{Expert, ExpertConfig};
use crate::planner::{Path, Planner};
use crate::render::Renderer;
use crate::runner::{EpisodeResult, EpisodeRunner, EpisodeSetup, RunnerConfig};
use crate::scene::Scene;
use crate::task::{TaskKind, TaskSpec};
use crate::topomap::TopoMap;
use crate::world::World;
use crate::worldgen::generate;

/// Goal radius of the mapping traversal: small, so the goal node is taken at the goal.
const MAPPING_GOAL_RADIUS_M: f64 = 0.15;

/// A ready-to-run task.
#[derive(Clone, Debug)]
pub struct Task {
    /// The spec it was prepared from.
    pub spec: TaskSpec,
    /// The world as the topological map saw it.
    pub map_world: World,
    /// The world episodes run in (equal to `map_world` for basic tasks).
    pub world: World,
    /// Compiled `map_world`.
    pub map_scene: Scene,
    /// Compiled `world`.
    pub scene: Scene,
    /// The expert's route in the mapped world (the one the topological map follows).
    pub route: Path,
    /// Node images and poses along `route`.
    pub topomap: TopoMap,
}

impl Task {
    /// Regenerates the world, plans the route, records the topological map and (for adaptation)
    /// places the obstacles. Deterministic in (spec, config).
    pub fn prepare(spec: &TaskSpec, cfg: &SimConfig) -> Result<Task> {
        spec.validate()?;
        cfg.validate()?;
        let map_world = generate(spec.scene, spec.world_seed, &cfg.worldgen)?;
        let map_scene = Scene::compile(&map_world)?;
        let planner = Planner::new(&map_scene, cfg.robot.radius_m, &cfg.planner)?;
        let route = planner.plan(spec.start.point(), spec.goal)?;

        // The mapping run: a clean expert, no frames needed until the nodes are chosen.
        let mut runner = EpisodeRunner::new(&cfg.robot, &cfg.camera, &RunnerConfig::default())?;
        let clean = ExpertConfig { noise_std_rad_s: 0.0, ..cfg.expert.clone() };
        let mut expert = Expert::new(&route, &cfg.robot, &clean, spec.task_seed);
        let setup = EpisodeSetup {
            start: spec.start,
            goal: spec.goal,
            goal_radius_m: MAPPING_GOAL_RADIUS_M,
            time_limit_s: spec.time_limit_s,
        };
        let mapping = runner.run(&map_scene, &setup, &mut expert)?;
        if !mapping.metrics.success {
            return Err(SimError::SamplingFailed {
                what: "topological map traversal",
                attempts: 1,
                reason: format!("the expert ended with {:?}", mapping.metrics.termination),
            });
        }
        let mut renderer = Renderer::new(&cfg.camera)?;
        let topomap =
            TopoMap::from_trajectory(&mapping.trajectory, cfg.topomap.every_n_steps, &map_scene, &mut renderer)?;

        let (world, scene) = match spec.task {
            TaskKind::Basic => (map_world.clone(), map_scene.clone()),
            TaskKind::Adaptation => {
                let w = add_obstacles(
                    &map_world,
                    &map_scene,
                    &route,
                    cfg.robot.radius_m,
                    &cfg.planner,
                    &cfg.adaptation,
                    spec.task_seed,
                )?;
                let s = Scene::compile(&w)?;
                (w, s)
            }
        };
        Ok(Task { spec: spec.clone(), map_world, world, map_scene, scene, route, topomap })
    }

    /// Start, goal, radius and time limit of the trial.
    pub fn setup(&self) -> EpisodeSetup {
        EpisodeSetup {
            start: self.spec.start,
            goal: self.spec.goal,
            goal_radius_m: self.spec.goal_radius_m,
            time_limit_s: self.spec.time_limit_s,
        }
    }

    /// A privileged expert for the episode world: it plans around adaptation obstacles while
    /// staying near the mapped route.
    pub fn expert(&self, cfg: &SimConfig) -> Result<Expert> {
        let path = match self.spec.task {
            TaskKind::Basic => self.route.clone(),
            TaskKind::Adaptation => Planner::new(&self.scene, cfg.robot.radius_m, &cfg.planner)?.plan_near(
                self.spec.start.point(),
                self.spec.goal,
                &self.route,
                cfg.adaptation.max_route_deviation_m,
            )?,
        };
        Ok(Expert::new(&path, &cfg.robot, &cfg.expert, self.spec.task_seed))
    }

    /// Runs one episode of `controller` in the episode world with `cfg`'s robot, camera and runner.
    pub fn run(&self, controller: &mut dyn Controller, cfg: &SimConfig) -> Result<EpisodeResult> {
        let mut runner = EpisodeRunner::new(&cfg.robot, &cfg.camera, &cfg.runner)?;
        runner.run(&self.scene, &self.setup(), controller)
    }
}

impl Task {
    /// An expert demonstration in the episode world: frames at `cfg.camera` every step, the
    /// expert's configured steering noise seeded by the task seed. The caller decides what to
    /// keep (e.g. only `metrics.success` episodes).
    pub fn demonstration(&self, cfg: &SimConfig) -> Result<EpisodeResult> {
        let mut expert = self.expert(cfg)?;
        let runner_cfg = RunnerConfig { record_frames: true, ..cfg.runner.clone() };
        let mut runner = EpisodeRunner::new(&cfg.robot, &cfg.camera, &runner_cfg)?;
        runner.run(&self.scene, &self.setup(), &mut expert)
    }
}
