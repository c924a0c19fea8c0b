//! The trainer as users run it: `navifleet-trainer train` with two `navifleet-worker serve`
//! children on loopback. The trainer is SIGKILLed mid-run and restarted with `--resume`; the run
//! then finishes, evaluates its final checkpoint on both workers and writes the table. Every
//! logged loss of the resumed run equals, bit for bit, that of an uninterrupted reference run
//! with the same seeds (on local files: the loaders deliver the same batches).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use navifleet_tests::{Proc, binary, deployment, episode_groups, free_endpoint, spawn_worker_with};

const STEPS: u64 = 120;

fn config(dir: &Path, name: &str, source: &str, data: &[PathBuf]) -> PathBuf {
    let list = data.iter().map(|d| format!("{:?}", d.display().to_string())).collect::<Vec<_>>().join(", ");
    let text = format!(
        r#"[run]
name = "{name}"
out_dir = "{out}"

[model]
preset = "small"

[optim]
lr = 5e-4

[train]
epochs = 1000
max_steps = {STEPS}
seed = 11
log_every_steps = 1
state_every_steps = 20
publish_every_steps = 60
publish_every_epochs = 0

[loader]
batch_size = 4
seed = 5

[data]
source = "{source}"
local = [{list}]

[checkpoint]
key = "{key}"
keep_last = 3

[eval]
at_end = {at_end}
scenes = ["indoor"]
world_seeds = [1]
tasks = ["basic"]
episodes = 4
k = [2]
num_samples = 4
max_steps = 20
sim_config = "{sim}"
episode_deadline_ms = 120000
timeout_s = 600
"#,
        out = dir.join("runs").display(),
        key = dir.join("trainer.key").display(),
        sim = dir.join("sim.toml").display(),
        at_end = source == "workers",
    );
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// (step, lr, loss, distance, action) of every record, as exact bits.
fn losses(run: &Path) -> Vec<(u64, u64, u64, u64, u64)> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let f = |k: &str| v[k].as_f64().map(f64::to_bits).unwrap_or(0);
            (v["step"].as_u64().unwrap(), f("lr"), f("loss_total"), f("loss_distance"), f("loss_action"))
        })
        .collect()
}

fn last_step(run: &Path) -> u64 {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .ok()
        .and_then(|t| t.lines().rev().find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()))
        .and_then(|v| v["step"].as_u64())
        .unwrap_or(0)
}

fn trainer(name: &str, args: &[String], logs: &Path) -> Proc {
    Proc::spawn(name, &binary("navifleet-trainer"), args, logs)
}

#[test]
fn killed_trainer_resumes_bit_exact_and_evaluates_on_both_workers() {
    let _guard = navifleet_tests::exclusive();
    navifleet_tests::init_logging();
    let dirs = episode_groups(3, 4);
    let tmp = tempfile::tempdir().unwrap();
    let logs = tmp.path();
    std::fs::write(
        tmp.path().join("sim.toml"),
        "[tasks]\nroute_length_m = [4.0, 7.0]\n\n[camera]\nwidth = 160\nheight = 120\n",
    )
    .unwrap();
    let key = tmp.path().join("trainer.key");
    let status = Command::new(binary("navifleet-trainer")).args(["keygen", "--out"]).arg(&key).status().unwrap();
    assert!(status.success());
    let public = key.with_extension("pub");

    // Reference: the same run, uninterrupted, on local files.
    let reference = config(tmp.path(), "reference", "local", &dirs);
    let mut r = trainer(
        "reference",
        &[
            "train".into(),
            "--config".into(),
            reference.display().to_string(),
            "--listen".into(),
            free_endpoint(),
            "--no-connect".into(),
        ],
        logs,
    );
    let status = r.wait_timeout(Duration::from_secs(600)).expect("reference run finishes");
    assert!(status.success(), "reference run failed:\n{}", r.log_tail(20));
    let want = losses(&tmp.path().join("runs/reference"));
    assert_eq!(want.len() as u64, STEPS);

    // The distributed run: two workers (each folder held by at least one), killed and resumed.
    let d = deployment("trainer");
    let endpoint = free_endpoint();
    let dist = config(tmp.path(), "dist", "workers", &[]);
    let eval_flags = |w: &str| {
        vec![
            "--trusted-key".to_string(),
            public.display().to_string(),
            "--checkpoint-cache".into(),
            tmp.path().join(format!("cache-{w}")).display().to_string(),
        ]
    };
    let _w1 = spawn_worker_with("w1", &d, &endpoint, &dirs[0..2], &eval_flags("w1"), logs);
    let _w2 = spawn_worker_with("w2", &d, &endpoint, &dirs[1..3], &eval_flags("w2"), logs);
    let args = |resume: bool| {
        let mut a: Vec<String> = vec!["train".into(), "--config".into(), dist.display().to_string()];
        a.extend(["--deployment".into(), d.clone(), "--listen".into(), endpoint.clone(), "--no-connect".into()]);
        if resume {
            a.push("--resume".into());
        }
        a
    };
    let run = tmp.path().join("runs/dist");
    let mut t = trainer("trainer-1", &args(false), logs);
    let started = Instant::now();
    while last_step(&run) < 50 {
        assert!(t.wait_timeout(Duration::from_millis(200)).is_none(), "trainer exited early:\n{}", t.log_tail(20));
        assert!(started.elapsed() < Duration::from_secs(600), "no progress:\n{}", t.log_tail(20));
    }
    t.signal("KILL");
    t.kill();
    let killed_at = last_step(&run);
    assert!(killed_at < STEPS, "killed too late");

    let mut t2 = trainer("trainer-2", &args(true), logs);
    let status = t2.wait_timeout(Duration::from_secs(900)).expect("resumed run finishes");
    assert!(status.success(), "resumed run failed:\n{}", t2.log_tail(30));
    let log = std::fs::read_to_string(logs.join("trainer-2.log")).unwrap();
    assert!(log.contains("resuming"), "the second trainer did not resume:\n{}", t2.log_tail(20));

    // Every step once, and each equal to the uninterrupted run's.
    let got = losses(&run);
    assert_eq!(got.len(), want.len(), "steps logged: {:?}", got.iter().map(|g| g.0).collect::<Vec<_>>());
    for (g, w) in got.iter().zip(&want) {
        assert_eq!(g, w, "step {} differs from the uninterrupted run (killed at step {killed_at})", w.0);
    }

    // The final checkpoint was evaluated on both workers; the report exists.
    let eval_dirs: Vec<PathBuf> = std::fs::read_dir(run.join("eval")).unwrap().flatten().map(|e| e.path()).collect();
    assert_eq!(eval_dirs.len(), 1, "{eval_dirs:?}");
    let report = &eval_dirs[0];
    for f in ["table.md", "table.csv", "results.jsonl", "trajectories.png"] {
        assert!(report.join(f).exists(), "{f} missing in {}", report.display());
    }
    let results: Vec<serde_json::Value> = std::fs::read_to_string(report.join("results.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(results.len(), 4);
    assert!(results.iter().all(|r| r["error"].is_null()), "{results:?}");
    let workers: BTreeSet<&str> = results.iter().map(|r| r["worker"].as_str().unwrap()).collect();
    assert_eq!(workers, BTreeSet::from(["w1", "w2"]), "episodes were not spread over both workers");
    let table = std::fs::read_to_string(report.join("table.md")).unwrap();
    assert!(table.contains("Gaussian prior, k=2"), "{table}");

    // The store holds signed checkpoints; the evaluated one carries its summary.
    let out = Command::new(binary("navifleet-trainer"))
        .args(["checkpoints", "--store"])
        .arg(run.join("checkpoints"))
        .output()
        .unwrap();
    let listing = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && listing.lines().count() >= 4, "{listing}");
    assert!(
        listing.lines().last().is_some_and(|l| !l.contains("| — | — |")),
        "the final checkpoint has no eval summary:\n{listing}"
    );
}
