//! Which demonstrations a run attempts, and their task specs.
//!
//! The plan is a pure function of the flags: episode `i` is task seed `i % K` in world `i / K`,
//! with world seed `seed + world` and (for `--scene both`) indoor for even and outdoor for odd
//! worlds. Specs are sampled per world so each world is generated and planned once.

use anyhow::{Context, Result};
use navifleet_sim::{SceneKind, SimConfig, TaskKind, TaskSampler, TaskSpec};

use super::{SceneChoice, SynthArgs};
use crate::{pool, progress};

/// One attempted demonstration.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Job {
    /// World index within the run (0-based).
    pub world: usize,
    /// Scene family of the world.
    pub scene: SceneKind,
    /// Seed of the world generator.
    pub world_seed: u64,
    /// Seed of the task within the world.
    pub task_seed: u64,
    /// Episode id, e.g. `sim-indoor-basic-w7-t3`; also the file name stem.
    pub id: String,
}

/// The episode id of a demonstration: everything that selects its content, readable in a
/// listing (the task kind is included so basic and adaptation runs can share a folder).
pub fn episode_id(scene: SceneKind, task: &str, world_seed: u64, task_seed: u64) -> String {
    format!("sim-{}-{task}-w{world_seed}-t{task_seed}", scene.name())
}

/// The `--scene` family of world `w`.
fn scene_of(choice: SceneChoice, w: usize) -> SceneKind {
    match choice {
        SceneChoice::Indoor => SceneKind::Indoor,
        SceneChoice::Outdoor => SceneKind::Outdoor,
        SceneChoice::Both => SceneKind::ALL[w % 2],
    }
}

/// Every demonstration of the run, in episode order (grouped by world).
pub fn jobs(args: &SynthArgs) -> Result<Vec<Job>> {
    let per_world = args.episodes_per_world as usize;
    (0..args.episodes as usize)
        .map(|i| {
            let world = i / per_world;
            let world_seed = args.seed.checked_add(world as u64).context("--seed + world index overflows u64")?;
            let scene = scene_of(args.scene, world);
            let task_seed = (i % per_world) as u64;
            Ok(Job {
                world,
                scene,
                world_seed,
                task_seed,
                id: episode_id(scene, args.task.name(), world_seed, task_seed),
            })
        })
        .collect()
}

/// A job's task spec, or why there is none.
pub type SpecResult = Result<TaskSpec, String>;

/// Samples the spec of every job, one world per pool item; worlds whose every job is `done`
/// (its episode exists from an earlier run) are not generated at all. A world that cannot be
/// generated or a task that cannot be sampled is not fatal: its jobs get the reason and are
/// skipped later.
pub fn sample_specs(
    jobs: &[Job],
    task: TaskKind,
    cfg: &SimConfig,
    threads: usize,
    done: impl Fn(&Job) -> bool + Sync,
) -> Result<Vec<SpecResult>> {
    let worlds: Vec<&[Job]> = jobs.chunk_by(|a, b| a.world == b.world).collect();
    let bar = progress::counter(worlds.len() as u64, "worlds");
    let per_world = pool::map_ordered(worlds.len(), threads, |w| {
        let group = worlds[w];
        let first = &group[0];
        if group.iter().all(&done) {
            bar.inc(1);
            return Ok(group.iter().map(|_| Err("already recorded".to_string())).collect());
        }
        let specs: Vec<SpecResult> = match TaskSampler::new(first.scene, first.world_seed, cfg) {
            Ok(sampler) => group
                .iter()
                .map(|j| sampler.sample(task, j.task_seed).map_err(|e| format!("sampling the task failed: {e}")))
                .collect(),
            Err(e) => {
                let reason = format!("generating world {} {} failed: {e}", first.scene.name(), first.world_seed);
                group.iter().map(|_| Err(reason.clone())).collect()
            }
        };
        bar.inc(1);
        Ok(specs)
    })?;
    bar.finish_and_clear();
    Ok(per_world.into_iter().flatten().collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct T {
        #[command(flatten)]
        args: SynthArgs,
    }

    #[test]
    fn plan_groups_tasks_by_world_and_alternates_scenes() {
        let t = T::parse_from(["t", "--out", "x", "--episodes", "5", "--episodes-per-world", "2", "--seed", "7"]);
        let jobs = jobs(&t.args).unwrap();
        let ids: Vec<&str> = jobs.iter().map(|j| j.id.as_str()).collect();
        assert_eq!(
            ids,
            [
                "sim-indoor-basic-w7-t0",
                "sim-indoor-basic-w7-t1",
                "sim-outdoor-basic-w8-t0",
                "sim-outdoor-basic-w8-t1",
                "sim-indoor-basic-w9-t0"
            ]
        );
        assert_eq!(jobs[4].world, 2);
    }
}
