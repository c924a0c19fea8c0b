//! `eval-local` end to end through the real binary: a randomly initialised `small` policy saved
//! with `save_policy`, short-route episodes with a step cap, results on stdout and as JSONL
//! (the wire's `EvalResult`), the same numbers on a rerun, and clean failures for bad input.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

mod common;

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use common::*;
use navifleet_policy::checkpoint::save_policy;
use navifleet_policy::config::{PolicyConfig, PriorKind};
use navifleet_protocol::{EvalResult, MAX_TRACE_POINTS, Validate, WirePrior};

/// A fresh folder with a random small policy (`policy/`) and the short-route sim config.
fn setup(name: &str) -> (PathBuf, PathBuf, PathBuf) {
    let dir = fresh_dir(name);
    let cfg = PolicyConfig::small();
    let model = cfg.init_model(&Device::flex()).unwrap();
    let policy = dir.join("policy");
    save_policy(&policy, &cfg, PriorKind::Gaussian, &model, None).unwrap();
    let sim = small_sim_config(&dir);
    (dir, policy, sim)
}

fn eval(policy: &Path, sim: &Path, out: &Path, extra: &[&str]) -> Run {
    let mut args = vec!["eval-local", "--policy", s(policy), "--sim-config", s(sim), "--out", s(out)];
    if !extra.contains(&"--scene") {
        args.extend_from_slice(&["--scene", "indoor"]);
    }
    args.extend_from_slice(&["--world-seed", "1", "--task", "basic"]);
    args.extend_from_slice(&["--k", "2", "--num-samples", "2", "--max-steps", "5"]);
    args.extend_from_slice(extra);
    worker(&args)
}

fn results(path: &Path) -> Vec<EvalResult> {
    std::fs::read_to_string(path).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn eval_local_writes_well_formed_reproducible_results() {
    let (dir, policy, sim) = setup("eval-local");
    let out = dir.join("results.jsonl");
    let run = eval(&policy, &sim, &out, &["--seeds", "0..2"]).ok();
    let lines: Vec<&str> = run.stdout.lines().collect();
    assert_eq!(lines.len(), 3, "two episode lines and a summary:\n{}", run.stdout);
    assert!(lines[0].starts_with("episode 0 (indoor basic world 1 seed 0): "), "{}", lines[0]);
    assert!(lines[1].starts_with("episode 1 (indoor basic world 1 seed 1): "), "{}", lines[1]);
    assert!(lines[2].starts_with("eval-local: 2 episodes, 0 failed to run; success "), "{}", lines[2]);

    let rs = results(&out);
    assert_eq!(rs.len(), 2);
    for (i, r) in rs.iter().enumerate() {
        r.validate().unwrap();
        assert_eq!(r.error, None, "{r:?}");
        assert_eq!((r.episode, r.seed, r.world_seed, r.k), (i as u32, i as u64, 1, 2));
        assert_eq!((r.worker.as_str(), r.checkpoint.as_str(), r.prior), ("local", "local", WirePrior::Gaussian));
        assert!(["goal_reached", "step_cap", "stuck"].contains(&r.termination.as_str()), "{r:?}");
        assert!((1..=5).contains(&r.steps), "{r:?}");
        for v in [r.path_length_m, r.final_goal_distance_m, r.time_s] {
            assert!(v.is_finite() && v >= 0.0, "{r:?}");
        }
        assert!(r.inference_ms.is_finite() && r.inference_ms > 0.0, "{r:?}");
        assert_eq!(r.trace.len(), r.steps as usize + 1, "one point per step plus the final pose");
        assert!(r.trace.len() <= MAX_TRACE_POINTS && r.trace.iter().flatten().all(|v| v.is_finite()));
    }

    // Again, seed 1 alone: the same episode, whatever else the run held.
    let again = dir.join("again.jsonl");
    eval(&policy, &sim, &again, &["--seeds", "1"]).ok();
    let b = results(&again).remove(0);
    let a = &rs[1];
    assert_eq!(EvalResult { inference_ms: 0.0, episode: 1, ..b }, EvalResult { inference_ms: 0.0, ..a.clone() });
}

#[test]
fn eval_local_fails_cleanly_on_bad_input() {
    let (dir, policy, sim) = setup("eval-local-bad");
    let out = dir.join("r.jsonl");
    eval(&dir.join("missing"), &sim, &out, &[]).fails(1, "loading the policy");
    eval(&policy, &sim, &out, &["--scene", "moon"]).fails(2, "moon");
    eval(&policy, &sim, &out, &["--seeds", "3..3"]).fails(2, "holds no seed");
    // The small preset has no CVAE: every episode fails to run, which fails the command.
    eval(&policy, &sim, &out, &["--prior", "cvae"]).fails(1, "no CVAE");
    let r = results(&out);
    assert_eq!(r.len(), 1);
    assert!(r[0].error.as_deref().unwrap().contains("no CVAE"), "{:?}", r[0]);
}
