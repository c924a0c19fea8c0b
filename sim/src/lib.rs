//! navifleet-sim: the built-in visual-navigation simulator for NaviBridger experiments.
//!
//! It reproduces the paper's simulation protocol without an external simulator: indoor office
//! floors and outdoor city districts generated from a seed, a fast first-person renderer, a
//! differential-drive robot with collisions, a privileged expert that produces demonstrations,
//! topological maps recorded along expert routes, *basic* and *adaptation* tasks, and the
//! paper's metrics (success rate, collisions per trial, path length).
//!
//! # Typical use
//!
//! ```no_run
//! use navifleet_sim::{SimConfig, SceneKind, Task, TaskKind, TaskSampler, MetricsSummary};
//! # fn main() -> navifleet_sim::Result<()> {
//! let cfg = SimConfig::default();
//! let sampler = TaskSampler::new(SceneKind::Indoor, 7, &cfg)?;
//! let spec = sampler.sample(TaskKind::Adaptation, 1)?; // serialisable, send it to a worker
//! let task = Task::prepare(&spec, &cfg)?;               // world, route, topomap, obstacles
//! let mut policy = task.expert(&cfg)?;                  // or any `impl Controller`
//! let result = task.run(&mut policy, &cfg)?;
//! println!("{:?}", MetricsSummary::from_episodes(&[result.metrics]));
//! # Ok(()) }
//! ```
//!
//! # Layout
//!
//! | module | concept |
//! |---|---|
//! | [`world`] | the world description (walls, obstacles, regions, materials), validation and file format |
//! | [`worldgen`] | seeded generators: office floors and city districts |
//! | [`scene`] | a world compiled for queries: primitives, uniform grid, region raster |
//! | [`render`], `shade` | the first-person column raycaster and its surface patterns |
//! | [`robot`] | differential drive, limits, collisions, odometry |
//! | [`occupancy`], [`planner`] | inflated occupancy grid, A* with clearance cost, shortcutting |
//! | [`controller`], [`expert`] | the policy plug-in trait and the path-following expert |
//! | [`runner`], [`trajectory`], [`metrics`] | the closed loop, what it records, how it is scored |
//! | [`task`], [`adaptation`], [`prepared`], [`topomap`] | task specs and sampling, adaptation obstacles, runnable tasks, topological maps |
//! | [`picture`] | top-view + frame-strip PNGs for people |
//! | [`config`], [`files`], [`error`], [`geometry`] | one config for everything, file I/O, errors, 2-D helpers |
//!
//! Nothing here depends on Burn, Zenoh or other navifleet crates; randomness is ChaCha8 from
//! user seeds, so worlds, tasks and metrics are reproducible.
#![deny(missing_docs)]

pub mod adaptation;
pub mod config;
pub mod controller;
pub mod error;
pub mod expert;
pub mod files;
pub mod geometry;
pub mod metrics;
pub mod occupancy;
pub mod picture;
pub mod planner;
pub mod prepared;
pub mod render;
mod rng;
pub mod robot;
pub mod runner;
pub mod scene;
mod shade;
pub mod task;
pub mod topomap;
pub mod trajectory;
pub mod world;
pub mod worldgen;

pub use config::SimConfig;
pub use controller::{Controller, Observation};
pub use error::{Result, SimError};
pub use expert::{Expert, ExpertConfig};
pub use files::FileFormat;
pub use geometry::{Point, Pose2};
pub use metrics::{EpisodeMetrics, MetricsSummary, Termination};
pub use planner::{Path, Planner, PlannerConfig};
pub use prepared::Task;
pub use render::{CameraConfig, Renderer};
pub use robot::{Command, Robot, RobotConfig};
pub use runner::{EpisodeResult, EpisodeRunner, EpisodeSetup, RunnerConfig};
pub use scene::Scene;
pub use task::{TaskKind, TaskSampler, TaskSamplingConfig, TaskSpec};
pub use topomap::{TopoMap, TopoMapConfig};
pub use trajectory::{Frames, Trajectory, TrajectoryStep};
pub use world::{SceneKind, World};
