//! Fixtures shared by the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

use navifleet_dataset::image_io::{PixelLayout, encode_jpeg};
use navifleet_dataset::{
    Cmd, ControlSource, EpisodeMeta, EpisodeStep, EpisodeWriter, Odom, PolicyOutput, Source, WriterConfig,
};

/// A w×h JPEG whose content depends on `seed` (so frames are distinguishable).
pub fn synthetic_jpeg(w: u32, h: u32, seed: u32) -> Vec<u8> {
    let mut px = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            px.push(((x * 255) / w.max(1)) as u8);
            px.push(((y * 255) / h.max(1)) as u8);
            px.push((seed.wrapping_mul(37).wrapping_add(x ^ y) % 256) as u8);
        }
    }
    encode_jpeg(&px, w, h, PixelLayout::Rgb8, 85).unwrap()
}

/// `n` ticks at 4 Hz along a gentle arc, with cmd on every tick and a policy record on odd ones.
pub fn arc_steps(n: usize, w: u32, h: u32) -> Vec<EpisodeStep> {
    (0..n)
        .map(|i| {
            let t = i as f64 * 0.25;
            EpisodeStep {
                stamp_ns: 1_700_000_000_000_000_000 + (i as u64) * 250_000_000,
                jpeg: synthetic_jpeg(w, h, i as u32),
                odom: Odom {
                    x: t.cos() * 3.0,
                    y: t.sin() * 3.0,
                    yaw: t + std::f64::consts::FRAC_PI_2,
                    linear_x: 0.5,
                    angular_z: 0.1,
                },
                cmd: Some(Cmd { linear_x: 0.5, angular_z: 0.1 * (i % 3) as f64 }),
                policy: (i % 2 == 1).then(|| PolicyOutput {
                    checkpoint_id: format!("sha256:{i:04x}"),
                    waypoints: (0..8).map(|k| [k as f32 * 0.25, (k as f32 * 0.1).sin()]).collect(),
                    latency_ms: 12.5 + i as f32,
                    intervention: i % 4 == 3,
                    source: if i % 4 == 3 { ControlSource::Operator } else { ControlSource::Policy },
                }),
            }
        })
        .collect()
}

/// Writes `steps` as a finished fleet episode `id` in `dir`.
pub fn write_episode(dir: &Path, id: &str, steps: &[EpisodeStep], config: WriterConfig) -> PathBuf {
    let path = dir.join(navifleet_dataset::episode::episode_file_name(id));
    let mut meta = EpisodeMeta::new(id, Source::Fleet, 0.25, 4.0);
    meta.robot_id = Some("robot-7".into());
    meta.checkpoint_id = Some("sha256:cafe".into());
    meta.world_id = Some("topomap-3".into());
    let mut w = EpisodeWriter::create(&path, meta, config).unwrap();
    for s in steps {
        w.add_step(s).unwrap();
    }
    let outcome = navifleet_dataset::Outcome { success: true, collisions: 1, path_length_m: 7.25 };
    w.finish(Some(outcome)).unwrap().path
}

/// The repository's `tests-py/` folder.
pub fn tests_py() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("tests-py")
}

/// True when python3 with mcap, mcap_ros2 and numpy is usable. Without it the calling test
/// skips loudly, unless NAVIFLEET_REQUIRE_PY=1 (CI), where it fails.
pub fn python_ready(test: &str) -> bool {
    python_has(test, "mcap, mcap_ros2, numpy", "mcap mcap-ros2-support numpy")
}

/// The Python gate of the interop tests (one copy, in the protocol's test kit).
pub use navifleet_protocol::testkit::python_has;

/// Runs `python3 tests-py/<script> args...` and panics with its output on failure.
pub fn run_python(script: &str, args: &[&std::ffi::OsStr]) -> String {
    let out = Command::new("python3").arg(tests_py().join(script)).args(args).output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{script} failed:\n{text}");
    text
}
