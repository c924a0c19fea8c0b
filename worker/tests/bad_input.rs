//! Bad input ends in a non-zero exit and one clear message, never a panic: missing paths,
//! corrupt files, malformed flags, unknown values, invalid configs.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

mod common;

use common::*;

#[test]
fn missing_paths_are_named() {
    let dir = fresh_dir("bad-missing");
    let nowhere = dir.join("nowhere");
    worker(&["inspect", s(&nowhere.join("x.mcap"))]).fails(1, "does not exist");
    worker(&["recover", s(&nowhere.join("x.mcap.partial"))]).fails(1, "does not exist");
    let out = dir.join("out");
    worker(&["import", "gnm", "--data-folder", s(&nowhere), "--out", s(&out), "--spacing", "0.25"])
        .fails(1, "reading data folder");
    worker(&["import", "rosbag", "--bag", s(&nowhere.join("b.mcap")), "--out", s(&out), "--spacing", "0.25"])
        .fails(1, "does not exist");
    worker(&["synth", "--out", s(&out), "--sim-config", s(&nowhere.join("sim.toml"))]).fails(1, "loading sim config");
}

#[test]
fn corrupt_files_are_refused() {
    let dir = fresh_dir("bad-corrupt");
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"this is not an episode at all, just text").unwrap();
    let run = worker(&["inspect", s(&junk)]).fails(1, "not an MCAP file");
    assert_eq!(run.stderr.trim().lines().count(), 1, "one line: {}", run.stderr);
    assert!(run.stderr.starts_with("error: "), "{}", run.stderr);
    worker(&["recover", s(&junk)]).fails(1, "recovering");

    let cfg = dir.join("sim.toml");
    std::fs::write(&cfg, "[robot]\nmax_speed = 3.0\n").unwrap();
    worker(&["synth", "--out", s(&dir.join("o")), "--sim-config", s(&cfg)]).fails(1, "max_speed");
    std::fs::write(&cfg, "[tasks]\nroute_length_m = [3.0, 6.0]\n").unwrap();
    worker(&["synth", "--out", s(&dir.join("o")), "--sim-config", s(&cfg), "--steering-noise", "9"])
        .fails(1, "expert.noise_std_rad_s");
}

#[test]
fn a_failed_import_leaves_nothing_that_blocks_a_retry() {
    let dir = fresh_dir("bad-import");
    let data = dir.join("set");
    gnm_trajectory(&data.join("t0"), 5, 3); // frames 3 and 4 are missing
    let out = dir.join("out");
    let args = ["import", "gnm", "--data-folder", s(&data), "--out", s(&out), "--spacing", "0.25"];
    worker(&args).fails(1, "3.jpg");
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 0, "no stale .partial is left behind");
    gnm_trajectory(&data.join("t0"), 5, 5);
    worker(&args).ok();
    assert_eq!(episodes_in(&out).len(), 1);
}

#[test]
fn synth_does_not_adopt_files_it_did_not_write() {
    let dir = fresh_dir("bad-foreign");
    let cfg = small_sim_config(&dir);
    let out = dir.join("out");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("sim-indoor-basic-w0-t0.mcap"), b"someone else's file").unwrap();
    synth(&out, &cfg, &["--episodes", "1", "--scene", "indoor"]).fails(1, "not from a synth run in this folder");
}

#[test]
fn malformed_flags_are_usage_errors() {
    let dir = fresh_dir("bad-flags");
    let out = dir.join("out");
    for size in ["160", "160x", "axb", "2x2", "160x120x3"] {
        worker(&["synth", "--out", s(&out), "--image-size", size]).fails(2, "--image-size");
    }
    worker(&["synth", "--out", s(&out), "--scene", "mars"]).fails(2, "invalid value 'mars'");
    worker(&["picture", "--out", s(&out), "--scene", "both"]).fails(2, "invalid value 'both'");
    worker(&["synth", "--out", s(&out), "--episodes", "0"]).fails(2, "--episodes");
    worker(&["synth", "--out", s(&out), "--jpeg-quality", "101"]).fails(2, "--jpeg-quality");
    worker(&["synth"]).fails(2, "--out");
    worker(&["synth", "--out", s(&out), "--log-level", "[nonsense"]).fails(1, "invalid --log-level");
    assert!(!out.exists(), "nothing is written on a usage error");
}
