//! Task specs round-trip and reject hostile input; topological maps and pictures are written.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

use navifleet_sim::picture::{PictureConfig, task_picture, write_task_picture};
use navifleet_sim::{
    FileFormat, MetricsSummary, SceneKind, SimConfig, SimError, Task, TaskKind, TaskSampler, TaskSpec,
};

fn tmp(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(name)
}

fn small_cfg() -> SimConfig {
    let mut cfg = SimConfig::default();
    cfg.tasks.route_length_m = [20.0, 30.0];
    cfg
}

#[test]
fn task_specs_round_trip_and_validate() {
    let cfg = small_cfg();
    let sampler = TaskSampler::new(SceneKind::Outdoor, 2, &cfg).unwrap();
    let spec = sampler.sample(TaskKind::Adaptation, 9).unwrap();
    for format in [FileFormat::Json, FileFormat::Toml] {
        let text = spec.to_text(format).unwrap();
        assert_eq!(TaskSpec::from_text(&text, format).unwrap(), spec, "{format:?}: {text}");
    }
    let path = tmp("task.toml");
    spec.save(&path).unwrap();
    assert_eq!(TaskSpec::load(&path).unwrap(), spec);

    let text = spec.to_text(FileFormat::Json).unwrap();
    assert!(matches!(
        TaskSpec::from_text(&text.replace("\"goal\"", "\"gaol\""), FileFormat::Json),
        Err(SimError::Format { .. })
    ));
    let bad = TaskSpec { time_limit_s: f64::INFINITY, ..spec.clone() };
    assert!(matches!(bad.validate(), Err(SimError::InvalidConfig { field, .. }) if field == "task.time_limit_s"));
    let bad = TaskSpec { version: 7, ..spec.clone() };
    assert!(matches!(
        TaskSpec::from_text(&bad.to_text(FileFormat::Json).unwrap(), FileFormat::Json),
        Err(SimError::UnsupportedVersion { .. })
    ));
    // A start inside a wall is refused when the task is prepared.
    let inside = TaskSpec { start: navifleet_sim::Pose2::new(0.0, 0.0, 0.0), ..spec };
    assert!(Task::prepare(&inside, &cfg).is_err());
}

#[test]
fn topomap_and_picture_are_written() {
    let cfg = small_cfg();
    let sampler = TaskSampler::new(SceneKind::Indoor, 2, &cfg).unwrap();
    let spec = sampler.sample(TaskKind::Adaptation, 1).unwrap();
    let task = Task::prepare(&spec, &cfg).unwrap();
    assert!(task.topomap.len() >= 2);
    let goal = task.topomap.nodes[task.topomap.goal_node()].pose.point();
    assert!(navifleet_sim::geometry::dist(goal, spec.goal) < 0.2, "the last node is at the goal");

    let dir = tmp("topomap");
    task.topomap.save_dir(&dir).unwrap();
    assert!(dir.join("0.png").exists() && dir.join(format!("{}.png", task.topomap.goal_node())).exists());
    assert!(dir.join("nodes.json").exists());

    let mut expert = task.expert(&cfg).unwrap();
    let result = task.run(&mut expert, &cfg).unwrap();
    let summary = MetricsSummary::from_episodes(std::slice::from_ref(&result.metrics));
    assert_eq!(summary.success_rate, 1.0);
    let canvas = task_picture(&task, Some(&result.trajectory), &PictureConfig::default()).unwrap();
    assert!(canvas.width >= 900 && canvas.height > 600);
    let path = tmp("picture.png");
    write_task_picture(&path, &task, Some(&result.trajectory), &PictureConfig::default()).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
}
