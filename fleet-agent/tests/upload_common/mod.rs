//! Shared by the upload tests: synthetic fleet episodes recorded through the spool.
#![allow(dead_code)]

use std::path::Path;
use std::sync::Arc;

use navifleet_agent::spool::{Recording, Spool, SpoolConfig, SpooledEpisode};
use navifleet_dataset::image_io::{PixelLayout, encode_jpeg};
use navifleet_dataset::{ControlSource, EpisodeMeta, EpisodeStep, Odom, Outcome, PolicyOutput, Source};
use navifleet_protocol::{CheckpointId, RobotId};

/// The robot of the tests.
pub fn robot() -> RobotId {
    RobotId::new("r1").unwrap()
}

/// A checkpoint id.
pub fn checkpoint() -> CheckpointId {
    CheckpointId::from_sha256(&[7; 32])
}

/// Fleet metadata for `id`.
pub fn meta(id: &str) -> EpisodeMeta {
    let mut m = EpisodeMeta::new(id, Source::Fleet, 0.25, 4.0);
    m.robot_id = Some(robot().to_string());
    m.checkpoint_id = Some(checkpoint().to_string());
    m
}

/// Tick `i` of a synthetic episode: a small JPEG whose pixels depend on `seed` and `i`,
/// odometry along a line, a policy record, an intervention on ticks 3..5 and 8.
pub fn step(seed: u8, i: u64) -> EpisodeStep {
    let (w, h) = (16u32, 12u32);
    let pixels: Vec<u8> =
        (0..w * h * 3).map(|p| (p as u64).wrapping_mul(31).wrapping_add(i * 7 + u64::from(seed) * 13) as u8).collect();
    let jpeg = encode_jpeg(&pixels, w, h, PixelLayout::Rgb8, 80).unwrap();
    let intervention = (3..5).contains(&i) || i == 8;
    EpisodeStep {
        stamp_ns: 1_000_000_000 + i * 250_000_000,
        jpeg,
        odom: Odom { x: i as f64 * 0.1, y: 0.0, yaw: 0.0, linear_x: 0.4, angular_z: 0.0 },
        cmd: None,
        policy: Some(PolicyOutput {
            checkpoint_id: checkpoint().to_string(),
            waypoints: vec![[0.1, 0.0]; 8],
            latency_ms: 5.0,
            intervention,
            source: if intervention { ControlSource::Operator } else { ControlSource::Policy },
        }),
    }
}

/// Begins `id` and records `ticks` ticks.
pub fn start(spool: &Spool, id: &str, ticks: u64) -> Recording {
    let mut rec = spool.begin(meta(id)).unwrap();
    let seed = id.bytes().fold(0u8, |a, b| a.wrapping_add(b));
    for i in 0..ticks {
        rec.add_step(&step(seed, i)).unwrap();
    }
    rec
}

/// Records and finishes `id` (success, 2 interventions).
pub fn record(spool: &Spool, id: &str, ticks: u64) -> SpooledEpisode {
    start(spool, id, ticks).finish(Outcome { success: true, collisions: 0, path_length_m: 1.5 }, 2).unwrap()
}

/// A spool with generous limits.
pub fn open(dir: &Path) -> Arc<Spool> {
    Spool::open(dir, SpoolConfig { limit_bytes: 1 << 30, reserve_bytes: 1 << 20 }).unwrap()
}

/// sha256 of a file.
pub fn sha(path: &Path) -> [u8; 32] {
    navifleet_dataset::file_sha256(path).unwrap()
}

/// Logs to the test output (`RUST_LOG=debug cargo test ... -- --nocapture`).
pub fn init_logs() {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_test_writer()
        .try_init();
}
