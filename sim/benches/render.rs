//! Renderer throughput: frames/s on one core for indoor and outdoor scenes at 96×96 (the model
//! input) and 160×120 (recorded datasets), over poses along an expert route so the views are
//! typical (corridors, streets, turns). Criterion reports `thrpt` in frames (elements) per
//! second; a plain summary with medians follows at the end.
//!
//! `CARGO_TARGET_DIR=/work/target-sim cargo bench -p navifleet-sim --bench render`

// A benchmark that cannot set up has nothing to report: aborting with the reason is intended.
#![allow(clippy::expect_used)]

use std::hint::black_box;
use std::time::Instant;

use criterion::{Criterion, Throughput};
use navifleet_sim::geometry::{dist, point_at_arc};
use navifleet_sim::{CameraConfig, Pose2, Renderer, Scene, SceneKind, SimConfig, TaskKind, TaskSampler};

/// A compiled world and 200 poses along an expert route, facing along the route.
fn setup(kind: SceneKind) -> (Scene, Vec<Pose2>) {
    let cfg = SimConfig::default();
    let sampler = TaskSampler::new(kind, 7, &cfg).expect("world");
    let spec = sampler.sample(TaskKind::Basic, 1).expect("task");
    let path = sampler.planner().plan(spec.start.point(), spec.goal).expect("path");
    let len = path.length();
    let poses = (0..200)
        .map(|k| {
            let s = len * k as f64 / 200.0;
            let (p, _) = point_at_arc(&path.points, s);
            let (q, _) = point_at_arc(&path.points, s + 0.5);
            let yaw = if dist(p, q) > 1e-9 { (q[1] - p[1]).atan2(q[0] - p[0]) } else { 0.0 };
            Pose2::new(p[0], p[1], yaw)
        })
        .collect();
    (sampler.scene().clone(), poses)
}

const SIZES: [(u32, u32); 2] = [(96, 96), (160, 120)];

fn benches(c: &mut Criterion, worlds: &[(SceneKind, Scene, Vec<Pose2>)]) {
    let mut group = c.benchmark_group("render");
    group.throughput(Throughput::Elements(1));
    for (kind, scene, poses) in worlds {
        for (w, h) in SIZES {
            let cam = CameraConfig { width: w, height: h, ..CameraConfig::default() };
            let mut r = Renderer::new(&cam).expect("camera");
            let mut buf = vec![0u8; cam.frame_len()];
            let mut i = 0usize;
            group.bench_function(format!("{}_{w}x{h}", kind.name()), |b| {
                b.iter(|| {
                    r.render_into(scene, poses[i % poses.len()], &mut buf).expect("render");
                    i += 1;
                    black_box(&buf);
                })
            });
        }
    }
    group.finish();
}

/// CPU time this thread has run, from Linux's schedstat (ns); `None` elsewhere. Frames per
/// CPU-second is the per-core rate even when other processes share the cores.
fn thread_cpu_ns() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    text.split_whitespace().next()?.parse().ok()
}

/// Median frames/s over 15 passes of all poses, for a one-line-per-case summary.
fn summary(worlds: &[(SceneKind, Scene, Vec<Pose2>)]) {
    println!("\nrender summary (single thread, median of 15 passes over 200 route poses;");
    println!("wall = frames per wall-clock second, cpu = frames per second of this thread's CPU time):");
    for (kind, scene, poses) in worlds {
        for (w, h) in SIZES {
            let cam = CameraConfig { width: w, height: h, ..CameraConfig::default() };
            let mut r = Renderer::new(&cam).expect("camera");
            let mut buf = vec![0u8; cam.frame_len()];
            let (mut wall, mut cpu): (Vec<f64>, Vec<f64>) = (0..15)
                .map(|_| {
                    let (t, c) = (Instant::now(), thread_cpu_ns());
                    for p in poses {
                        r.render_into(scene, *p, &mut buf).expect("render");
                        black_box(&buf);
                    }
                    let n = poses.len() as f64;
                    let cpu_s = match (c, thread_cpu_ns()) {
                        (Some(a), Some(b)) if b > a => (b - a) as f64 * 1e-9,
                        _ => f64::NAN,
                    };
                    (n / t.elapsed().as_secs_f64(), n / cpu_s)
                })
                .unzip();
            wall.sort_by(f64::total_cmp);
            cpu.sort_by(f64::total_cmp);
            println!(
                "  {:<8} {w:>3}x{h:<3}  wall {:>8.0} frames/s   cpu {:>8.0} frames/s",
                kind.name(),
                wall[wall.len() / 2],
                cpu[cpu.len() / 2]
            );
        }
    }
}

fn main() {
    let worlds: Vec<_> = SceneKind::ALL
        .into_iter()
        .map(|k| {
            let (s, p) = setup(k);
            (k, s, p)
        })
        .collect();
    let mut c = Criterion::default().configure_from_args();
    benches(&mut c, &worlds);
    c.final_summary();
    summary(&worlds);
}
