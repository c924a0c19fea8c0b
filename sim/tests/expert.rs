//! The expert reaches its goal in at least 99 % of sampled tasks across both scenes.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

use navifleet_sim::{EpisodeRunner, EpisodeSetup, Expert, SceneKind, SimConfig, TaskKind, TaskSampler, Termination};

struct Outcome {
    scene: SceneKind,
    world: u64,
    task: u64,
    route_m: f64,
    success: bool,
    collisions: u32,
    termination: Termination,
}

fn run_world(scene: SceneKind, world: u64, tasks: u64, cfg: &SimConfig) -> Vec<Outcome> {
    let sampler = TaskSampler::new(scene, world, cfg).unwrap();
    let mut runner = EpisodeRunner::new(&cfg.robot, &cfg.camera, &cfg.runner).unwrap();
    (0..tasks)
        .map(|t| {
            let spec = sampler.sample(TaskKind::Basic, t).unwrap();
            let path = sampler.planner().plan(spec.start.point(), spec.goal).unwrap();
            let mut expert = Expert::new(&path, &cfg.robot, &cfg.expert, t);
            let setup = EpisodeSetup {
                start: spec.start,
                goal: spec.goal,
                goal_radius_m: spec.goal_radius_m,
                time_limit_s: spec.time_limit_s,
            };
            // The expert needs no images, so the runner does not render: this stays fast.
            let r = runner.run(sampler.scene(), &setup, &mut expert).unwrap();
            Outcome {
                scene,
                world,
                task: t,
                route_m: path.length(),
                success: r.metrics.success,
                collisions: r.metrics.collisions,
                termination: r.metrics.termination,
            }
        })
        .collect()
}

fn sweep(cfg: &SimConfig, worlds: u64, tasks: u64) -> Vec<Outcome> {
    std::thread::scope(|s| {
        let handles: Vec<_> = SceneKind::ALL
            .into_iter()
            .flat_map(|scene| (0..worlds).map(move |w| (scene, 100 + w)))
            .map(|(scene, w)| s.spawn(move || run_world(scene, w, tasks, cfg)))
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap()).collect()
    })
}

#[test]
fn expert_reaches_the_goal_in_99_percent_of_tasks() {
    let cfg = SimConfig::default();
    let outcomes = sweep(&cfg, 4, 13);
    assert_eq!(outcomes.len(), 104);
    for o in &outcomes {
        assert!((20.0..=150.0).contains(&o.route_m), "route length {}", o.route_m);
    }
    let failures: Vec<String> = outcomes
        .iter()
        .filter(|o| !o.success)
        .map(|o| format!("{:?} world {} task {}: {:?}", o.scene, o.world, o.task, o.termination))
        .collect();
    let successes = outcomes.len() - failures.len();
    let collisions: u32 = outcomes.iter().map(|o| o.collisions).sum();
    println!("expert: {successes}/{} successes, {collisions} collisions; failures: {failures:?}", outcomes.len());
    assert!(successes * 100 >= outcomes.len() * 99, "failures: {failures:?}");
    assert!(collisions as usize <= outcomes.len() / 100, "{collisions} collisions");
}

#[test]
fn noisy_expert_still_recovers() {
    let mut cfg = SimConfig::default();
    cfg.expert.noise_std_rad_s = 0.15;
    let outcomes = sweep(&cfg, 1, 5);
    let successes = outcomes.iter().filter(|o| o.success).count();
    assert!(successes * 10 >= outcomes.len() * 9, "{successes}/{}", outcomes.len());
}
