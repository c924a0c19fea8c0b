//! Helpers for driving the real `navifleet-worker` binary: a fresh folder per test, a runner that
//! captures exit status and output, and a small sim config with short routes so a demonstration
//! takes well under a second.
#![allow(dead_code)] // each test binary uses a different subset
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Routes of 3-6 m: about 40-80 control steps, two to four MCAP chunks per episode.
pub const SMALL_SIM: &str = "[tasks]\nroute_length_m = [3.0, 6.0]\n";

/// An empty folder for `name` under cargo's per-target test temp dir.
pub fn fresh_dir(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("worker-tests").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Writes [`SMALL_SIM`] into `dir` and returns its path.
pub fn small_sim_config(dir: &Path) -> PathBuf {
    let path = dir.join("sim.toml");
    std::fs::write(&path, SMALL_SIM).unwrap();
    path
}

/// What one run of the binary did.
pub struct Run {
    pub code: Option<i32>,
    pub stdout: String,
    pub stderr: String,
}

impl Run {
    /// Panics with the output unless the run succeeded.
    pub fn ok(self) -> Run {
        assert_eq!(self.code, Some(0), "expected success\nstdout:\n{}\nstderr:\n{}", self.stdout, self.stderr);
        self
    }

    /// Panics unless the run failed cleanly with `code` and `needle` in stderr (and no panic).
    pub fn fails(self, code: i32, needle: &str) -> Run {
        assert_eq!(self.code, Some(code), "expected exit {code}\nstdout:\n{}\nstderr:\n{}", self.stdout, self.stderr);
        assert!(self.stderr.contains(needle), "stderr lacks {needle:?}:\n{}", self.stderr);
        assert!(!self.stderr.contains("panicked"), "the binary panicked:\n{}", self.stderr);
        self
    }
}

/// Runs the binary with `args`, isolated from the caller's `NAVIFLEET_*` and `RUST_LOG`.
pub fn worker(args: &[&str]) -> Run {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_navifleet-worker"));
    for (k, _) in std::env::vars() {
        if k.starts_with("NAVIFLEET_") || k == "RUST_LOG" {
            cmd.env_remove(k);
        }
    }
    let Output { status, stdout, stderr } = cmd.args(args).output().expect("starting navifleet-worker");
    Run {
        code: status.code(),
        stdout: String::from_utf8_lossy(&stdout).into_owned(),
        stderr: String::from_utf8_lossy(&stderr).into_owned(),
    }
}

/// `path` as the `&str` the command line takes.
pub fn s(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// Runs `synth` with the small config into `out`: three episodes in two worlds unless `extra`
/// sets `--episodes` itself; extra flags are appended.
pub fn synth(out: &Path, config: &Path, extra: &[&str]) -> Run {
    let mut args = vec!["synth", "--out", s(out), "--sim-config", s(config), "--episodes-per-world", "2"];
    if !extra.contains(&"--episodes") {
        args.extend_from_slice(&["--episodes", "3"]);
    }
    args.extend_from_slice(extra);
    worker(&args)
}

/// `inspect --json` of an episode, parsed.
pub fn inspect_json(path: &Path) -> serde_json::Value {
    let run = worker(&["inspect", s(path), "--json"]).ok();
    serde_json::from_str(&run.stdout).unwrap_or_else(|e| panic!("inspect --json is not JSON ({e}):\n{}", run.stdout))
}

/// The `.mcap` files in `dir`, sorted.
pub fn episodes_in(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    v.sort();
    v
}

/// A protocol-2 pickle of `{"position": [[x, y], ...], "yaw": [...]}` with plain float lists,
/// the shape GNM's processing scripts produce before numpy conversion.
fn traj_pickle(points: &[[f64; 3]]) -> Vec<u8> {
    let mut p = vec![0x80, 2, b'}', b'('];
    let key = |p: &mut Vec<u8>, k: &str| {
        p.push(b'X');
        p.extend_from_slice(&(k.len() as u32).to_le_bytes());
        p.extend_from_slice(k.as_bytes());
    };
    let float = |p: &mut Vec<u8>, v: f64| {
        p.push(b'G');
        p.extend_from_slice(&v.to_be_bytes());
    };
    key(&mut p, "position");
    p.extend_from_slice(b"](");
    for q in points {
        p.extend_from_slice(b"](");
        float(&mut p, q[0]);
        float(&mut p, q[1]);
        p.push(b'e');
    }
    p.push(b'e');
    key(&mut p, "yaw");
    p.extend_from_slice(b"](");
    for q in points {
        float(&mut p, q[2]);
    }
    p.extend_from_slice(b"eu.");
    p
}

/// A GNM trajectory folder: `n` poses 0.25 m apart along x, and the first `jpegs` frames.
pub fn gnm_trajectory(traj: &Path, n: usize, jpegs: usize) {
    use navifleet_dataset::image_io::{PixelLayout, encode_jpeg};
    std::fs::create_dir_all(traj).unwrap();
    let pts: Vec<[f64; 3]> = (0..n).map(|i| [i as f64 * 0.25, 0.0, 0.0]).collect();
    std::fs::write(traj.join("traj_data.pkl"), traj_pickle(&pts)).unwrap();
    for i in 0..jpegs {
        let rgb: Vec<u8> = (0..32 * 24).flat_map(|k| [(k + i * 40) as u8, 90, 160]).collect();
        let jpeg = encode_jpeg(&rgb, 32, 24, PixelLayout::Rgb8, 90).unwrap();
        std::fs::write(traj.join(format!("{i}.jpg")), jpeg).unwrap();
    }
}
