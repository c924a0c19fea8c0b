//! Same seeds give identical worlds, frames, trajectories and metrics.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

use navifleet_sim::worldgen::{WorldGenConfig, generate};
use navifleet_sim::{SceneKind, SimConfig, Task, TaskKind, TaskSampler};

#[test]
fn worlds_are_a_function_of_the_seed() {
    let cfg = WorldGenConfig::default();
    for kind in SceneKind::ALL {
        let a = generate(kind, 11, &cfg).unwrap();
        assert_eq!(a, generate(kind, 11, &cfg).unwrap());
        assert_ne!(a, generate(kind, 12, &cfg).unwrap());
        let [w, h] = a.extent();
        assert!(w >= 50.0 && h >= 50.0, "{kind:?} world is {w} x {h} m");
    }
}

#[test]
fn episodes_frames_and_metrics_repeat_exactly() {
    let mut cfg = SimConfig::default();
    cfg.tasks.route_length_m = [20.0, 30.0];
    cfg.expert.noise_std_rad_s = 0.1;
    for kind in SceneKind::ALL {
        let run = || {
            let sampler = TaskSampler::new(kind, 21, &cfg).unwrap();
            let spec = sampler.sample(TaskKind::Adaptation, 4).unwrap();
            let task = Task::prepare(&spec, &cfg).unwrap();
            let demo = task.demonstration(&cfg).unwrap();
            (spec, task.topomap, demo)
        };
        let (spec_a, map_a, demo_a) = run();
        let (spec_b, map_b, demo_b) = run();
        assert_eq!(spec_a, spec_b);
        assert_eq!(map_a, map_b);
        assert_eq!(demo_a.metrics, demo_b.metrics);
        assert_eq!(demo_a.trajectory, demo_b.trajectory);
        let frames = demo_a.trajectory.frames.as_ref().unwrap();
        assert_eq!(frames.len(), demo_a.trajectory.steps.len(), "one frame per step");
        assert_eq!(frames.data, demo_b.trajectory.frames.as_ref().unwrap().data);
    }
}

#[test]
fn task_seeds_change_tasks_and_noise() {
    let mut cfg = SimConfig::default();
    cfg.tasks.route_length_m = [20.0, 30.0];
    let sampler = TaskSampler::new(SceneKind::Indoor, 21, &cfg).unwrap();
    let a = sampler.sample(TaskKind::Basic, 1).unwrap();
    let b = sampler.sample(TaskKind::Basic, 2).unwrap();
    assert_ne!(a.start, b.start);

    cfg.expert.noise_std_rad_s = 0.2;
    let task = Task::prepare(&a, &cfg).unwrap();
    let other = navifleet_sim::TaskSpec { task_seed: 99, ..a.clone() };
    let task2 = Task::prepare(&other, &cfg).unwrap();
    let d1 = task.demonstration(&cfg).unwrap();
    let d2 = task2.demonstration(&cfg).unwrap();
    assert_ne!(d1.trajectory.steps, d2.trajectory.steps, "the noise follows the task seed");
}
