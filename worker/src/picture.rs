//! `picture`: one task made visible — the top view with route, map nodes and the expert's drive
//! above a strip of first-person frames ([`navifleet_sim::picture::write_task_picture`]), plus the
//! task's topological map in NoMaD's folder layout and the task spec, so what a reviewer looks at
//! can be rerun exactly.

use std::fmt;
use std::path::PathBuf;

use anyhow::{Context, Result};
use navifleet_sim::picture::{PictureConfig, write_task_picture};
use navifleet_sim::{EpisodeMetrics, SceneKind, Task, TaskSampler};

use crate::simargs::{SceneArg, SimArgs, TaskArg};

/// Flags of `picture`.
#[derive(Debug, Clone, clap::Args)]
pub struct PictureArgs {
    /// Output folder (created if missing).
    #[arg(long, value_name = "DIR", env = "NAVIFLEET_PICTURE_OUT")]
    pub out: PathBuf,
    /// Scene family.
    #[arg(long, value_enum, default_value_t = SceneArg::Indoor, env = "NAVIFLEET_PICTURE_SCENE")]
    pub scene: SceneArg,
    /// Seed of the world generator.
    #[arg(long, default_value_t = 0, env = "NAVIFLEET_PICTURE_WORLD_SEED")]
    pub world_seed: u64,
    /// Seed of the task within the world.
    #[arg(long, default_value_t = 0, env = "NAVIFLEET_PICTURE_TASK_SEED")]
    pub task_seed: u64,
    /// Task family.
    #[arg(long, value_enum, default_value_t = TaskArg::Basic, env = "NAVIFLEET_PICTURE_TASK")]
    pub task: TaskArg,
    /// Simulator settings.
    #[command(flatten)]
    pub sim: SimArgs,
}

/// What `picture` wrote.
#[derive(Debug)]
pub struct PictureReport {
    /// The PNG.
    pub picture: PathBuf,
    /// The topological-map folder.
    pub topomap: PathBuf,
    /// Its node count.
    pub nodes: usize,
    /// The task spec file.
    pub task_file: PathBuf,
    /// How the expert did.
    pub metrics: EpisodeMetrics,
}

impl fmt::Display for PictureReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let m = &self.metrics;
        writeln!(
            f,
            "picture: {} (expert {}: {:.1} m in {:.0} s, {} collisions)",
            self.picture.display(),
            if m.success { "reached the goal" } else { "did not reach the goal" },
            m.path_length_m,
            m.time_s,
            m.collisions
        )?;
        writeln!(f, "topomap: {} ({} nodes)", self.topomap.display(), self.nodes)?;
        write!(f, "task:    {}", self.task_file.display())
    }
}

/// Runs `picture`: sample, prepare, drive the expert, draw, save.
pub fn run(args: &PictureArgs) -> Result<PictureReport> {
    let cfg = args.sim.load()?;
    let scene: SceneKind = args.scene.into();
    let what = format!("{} {} task {} in world {}", scene.name(), args.task.name(), args.task_seed, args.world_seed);
    let sampler = TaskSampler::new(scene, args.world_seed, &cfg).with_context(|| format!("generating {what}"))?;
    let spec = sampler.sample(args.task.into(), args.task_seed).with_context(|| format!("sampling {what}"))?;
    drop(sampler);
    let task = Task::prepare(&spec, &cfg).with_context(|| format!("preparing {what}"))?;
    let mut expert = task.expert(&cfg).with_context(|| format!("planning the expert of {what}"))?;
    let result = task.run(&mut expert, &cfg).with_context(|| format!("running the expert of {what}"))?;
    if !result.metrics.success {
        tracing::warn!(
            "the expert did not reach the goal ({:?}); drawing its drive anyway",
            result.metrics.termination
        );
    }

    std::fs::create_dir_all(&args.out).with_context(|| format!("creating output folder {}", args.out.display()))?;
    let stem = format!("{}-{}-w{}-t{}", scene.name(), args.task.name(), args.world_seed, args.task_seed);
    let picture = args.out.join(format!("{stem}.png"));
    write_task_picture(&picture, &task, Some(&result.trajectory), &PictureConfig::default())
        .with_context(|| format!("writing {}", picture.display()))?;
    let topomap = args.out.join(format!("{stem}-topomap"));
    task.topomap.save_dir(&topomap).with_context(|| format!("writing {}", topomap.display()))?;
    let task_file = args.out.join(format!("{stem}.task.toml"));
    spec.save(&task_file).with_context(|| format!("writing {}", task_file.display()))?;
    Ok(PictureReport { picture, topomap, nodes: task.topomap.len(), task_file, metrics: result.metrics })
}
