//! Writes `indoor.png` and `outdoor.png` into the directory given as the first argument
//! (default: the current directory): an adaptation task per scene with the expert's drive.
//!
//! `cargo run --release -p navifleet-sim --example picture -- OUT_DIR [WORLD_SEED]`

use std::path::PathBuf;

use navifleet_sim::picture::{PictureConfig, write_task_picture};
use navifleet_sim::{SceneKind, SimConfig, Task, TaskKind, TaskSampler};

fn main() -> navifleet_sim::Result<()> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(args.next().unwrap_or_else(|| ".".into()));
    let seed: u64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(7);
    let cfg = SimConfig::default();
    for kind in SceneKind::ALL {
        let sampler = TaskSampler::new(kind, seed, &cfg)?;
        let spec = sampler.sample(TaskKind::Adaptation, 1)?;
        let task = Task::prepare(&spec, &cfg)?;
        let mut expert = task.expert(&cfg)?;
        let result = task.run(&mut expert, &cfg)?;
        let path = out.join(format!("{}.png", kind.name()));
        write_task_picture(&path, &task, Some(&result.trajectory), &PictureConfig::default())?;
        println!("{}: {:?} -> {}", kind.name(), result.metrics, path.display());
    }
    Ok(())
}
