//! Adaptation tasks change the world but not the map: the topological map (poses and images) is
//! identical to the basic task's, and the episode world renders differently near the obstacles.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

use navifleet_sim::{SceneKind, SimConfig, Task, TaskKind, TaskSampler, TaskSpec};

fn pair(scene: SceneKind, world: u64, task_seed: u64, cfg: &SimConfig) -> (Task, Task) {
    let sampler = TaskSampler::new(scene, world, cfg).unwrap();
    let spec = sampler.sample(TaskKind::Adaptation, task_seed).unwrap();
    let basic = TaskSpec { task: TaskKind::Basic, ..spec.clone() };
    (Task::prepare(&basic, cfg).unwrap(), Task::prepare(&spec, cfg).unwrap())
}

#[test]
fn obstacles_change_the_world_but_not_the_map() {
    let mut cfg = SimConfig::default();
    // Short routes keep the test quick; the paper's adaptation routes are ~20 m indoors.
    cfg.tasks.route_length_m = [20.0, 40.0];
    for scene in SceneKind::ALL {
        let (basic, adapted) = pair(scene, 5, 3, &cfg);
        assert_eq!(basic.world, basic.map_world, "a basic task runs in the mapped world");
        assert_eq!(adapted.map_world, basic.map_world);
        assert_eq!(adapted.topomap, basic.topomap, "map poses and images are those of the basic task");
        assert_eq!(adapted.route, basic.route);

        let added: Vec<_> = adapted.world.obstacles.iter().filter(|o| o.is_added()).collect();
        assert!((cfg.adaptation.obstacles[0] as usize..=cfg.adaptation.obstacles[1] as usize).contains(&added.len()));
        assert_eq!(adapted.world.obstacles.len(), basic.world.obstacles.len() + added.len());

        // Some map node sees an obstacle: its image differs from a render of the episode world.
        let mut renderer = navifleet_sim::Renderer::new(&cfg.camera).unwrap();
        let differing = (0..adapted.topomap.len())
            .filter(|&i| {
                let pose = adapted.topomap.nodes[i].pose;
                renderer.render(&adapted.scene, pose) != adapted.topomap.image(i).unwrap()
            })
            .count();
        assert!(differing > 0, "{scene:?}: the obstacles are visible from the route");
        // And the map images are exactly renders of the mapped world.
        for i in [0, adapted.topomap.len() / 2, adapted.topomap.goal_node()] {
            let pose = adapted.topomap.nodes[i].pose;
            assert_eq!(renderer.render(&adapted.map_scene, pose), adapted.topomap.image(i).unwrap());
        }

        // The privileged expert still gets through.
        let mut expert = adapted.expert(&cfg).unwrap();
        let r = adapted.run(&mut expert, &cfg).unwrap();
        assert!(r.metrics.success, "{scene:?}: {:?}", r.metrics);
        assert_eq!(r.metrics.collisions, 0);
    }
}

#[test]
fn replaying_the_mapped_route_hits_the_adaptation_obstacles() {
    let mut cfg = SimConfig::default();
    cfg.tasks.route_length_m = [20.0, 40.0];
    cfg.adaptation.lateral_offset_m = 0.0;
    let (_, adapted) = pair(SceneKind::Indoor, 6, 2, &cfg);
    // An expert that follows the mapped route blindly, as a map-replaying policy would.
    let mut blind = navifleet_sim::Expert::new(&adapted.route, &cfg.robot, &cfg.expert, 0);
    let r = adapted.run(&mut blind, &cfg).unwrap();
    assert!(r.metrics.collisions >= 1, "{:?}", r.metrics);
}

#[test]
fn short_routes_get_obstacles_too() {
    // The claims experiment's routes (3–8 m): a fixed 2.5 m keep-clear from both ends left no
    // room on routes under about 6.5 m, and half its adaptation episodes errored.
    let mut cfg = SimConfig::default();
    cfg.tasks.route_length_m = [3.0, 8.0];
    let mut failures = Vec::new();
    for scene in SceneKind::ALL {
        for world in [111, 112] {
            let sampler = TaskSampler::new(scene, world, &cfg).unwrap();
            for task_seed in 100..106 {
                let spec = sampler.sample(TaskKind::Adaptation, task_seed).unwrap();
                match Task::prepare(&spec, &cfg) {
                    Ok(task) => {
                        assert!(task.world.obstacles.iter().any(|o| o.is_added()));
                        let r = task.run(&mut task.expert(&cfg).unwrap(), &cfg).unwrap();
                        assert!(r.metrics.success, "{scene:?} world {world} task {task_seed}: {:?}", r.metrics);
                    }
                    Err(e) => failures.push(format!("{scene:?} world {world} task {task_seed}: {e}")),
                }
            }
        }
    }
    assert!(failures.is_empty(), "{} of 24 failed:\n{}", failures.len(), failures.join("\n"));
}
