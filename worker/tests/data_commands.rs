//! The data commands end to end, through the real binary: synth → inspect (text, JSON, PNG),
//! determinism across thread counts and resume, recover on a cut-off copy, both importers, and
//! the task picture.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use common::*;
use sha2::{Digest, Sha256};

/// sha256 of every file in `dir`, by name.
fn hashes(dir: &Path) -> BTreeMap<String, String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .map(|p| {
            let digest = Sha256::digest(std::fs::read(&p).unwrap());
            let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
            (p.file_name().unwrap().to_string_lossy().into_owned(), hex)
        })
        .collect()
}

/// A PNG signature, an IHDR with a sensible size, and an IEND at the end.
fn assert_png(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{} is not a PNG", path.display());
    assert_eq!(&bytes[12..16], b"IHDR");
    let w = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
    let h = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
    assert_eq!(&bytes[bytes.len() - 8..bytes.len() - 4], b"IEND");
    (w, h)
}

/// Synthesises three short episodes into a fresh folder; returns (folder, sim config).
fn synth_three(name: &str, extra: &[&str]) -> (PathBuf, PathBuf) {
    let dir = fresh_dir(name);
    let cfg = small_sim_config(&dir);
    let out = dir.join("out");
    let run = synth(&out, &cfg, extra).ok();
    assert!(run.stdout.starts_with("synth: 3 episodes written"), "{}", run.stdout);
    (out, cfg)
}

#[test]
fn synth_writes_episodes_that_inspect_describes() {
    let (out, _) = synth_three("synth-inspect", &["--threads", "2"]);
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("synth.json")).unwrap()).unwrap();
    let listed = manifest["episodes"].as_array().unwrap();
    assert_eq!(listed.len(), 3);
    assert_eq!(episodes_in(&out).len(), 3);
    assert_eq!(manifest["params"]["image_size"], "160x120");
    for entry in listed {
        assert_eq!(entry["status"], "written", "{entry}");
        let path = out.join(entry["file"].as_str().unwrap());
        let info = inspect_json(&path);
        assert_eq!(info["episode_id"], entry["episode_id"]);
        assert_eq!(info["source"], "sim_expert");
        assert_eq!(info["state"], "finished");
        assert_eq!(info["frames"], entry["frames"]);
        assert!(info["frames"].as_u64().unwrap() >= 8, "{info}");
        assert_eq!(info["image_size"], serde_json::json!([160, 120]));
        assert_eq!(info["control_rate_hz"], 4.0);
        assert!((info["metric_waypoint_spacing_m"].as_f64().unwrap() - 0.075).abs() < 1e-12);
        assert_eq!(info["outcome"]["success"], true);
        let scene = entry["scene"].as_str().unwrap();
        assert_eq!(info["world_id"], format!("sim-{scene}-w{}", entry["world_seed"]));
        assert!(info["path_length_m"].as_f64().unwrap() > 2.0, "{info}");
    }
    // Both scene families, ids from scene / world seed / task seed.
    let ids: Vec<&str> = listed.iter().map(|e| e["episode_id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["sim-indoor-basic-w0-t0", "sim-indoor-basic-w0-t1", "sim-outdoor-basic-w1-t0"]);

    let first = out.join("sim-indoor-basic-w0-t0.mcap");
    let text = worker(&["inspect", s(&first)]).ok().stdout;
    for needle in ["sim-indoor-basic-w0-t0", "sim_expert", "/camera/image/compressed", "/cmd_vel", "success"] {
        assert!(text.contains(needle), "text summary lacks {needle:?}:\n{text}");
    }
    let png = out.join("sheet.png");
    worker(&["inspect", s(&first), "--png", s(&png), "--frames", "6"]).ok();
    let (w, h) = assert_png(&png);
    assert!(w >= 640 && h >= 360, "{w}x{h}");
}

#[test]
fn synth_output_does_not_depend_on_threads_and_resumes() {
    let noisy = ["--steering-noise", "0.2", "--seed", "4"];
    let (one, cfg) = synth_three("synth-threads-1", &[&noisy[..], &["--threads", "1"]].concat());
    let (two, _) = synth_three("synth-threads-2", &[&noisy[..], &["--threads", "2"]].concat());
    let h1 = hashes(&one);
    assert_eq!(h1.len(), 5, "{h1:?}"); // 3 episodes + synth.json + sim-config.json
    assert_eq!(h1, hashes(&two), "output differs between 1 and 2 threads");

    // The same parameters again: everything is kept, nothing changes.
    let again = synth(&one, &cfg, &[&noisy[..], &["--threads", "2"]].concat()).ok();
    assert!(again.stdout.contains("3 kept from an earlier run"), "{}", again.stdout);
    assert_eq!(hashes(&one), h1);
    // An interrupted run: one episode missing, its unfinished .partial left behind. Resuming
    // regenerates exactly the same file.
    let victim = one.join("sim-outdoor-basic-w5-t0.mcap");
    let bytes = std::fs::read(&victim).unwrap();
    std::fs::remove_file(&victim).unwrap();
    std::fs::write(one.join("sim-outdoor-basic-w5-t0.mcap.partial"), &bytes[..bytes.len() / 2]).unwrap();
    let resumed = synth(&one, &cfg, &[&noisy[..], &["--threads", "1"]].concat()).ok();
    assert!(resumed.stdout.contains("2 kept from an earlier run"), "{}", resumed.stdout);
    assert_eq!(hashes(&one), h1, "a resumed run equals an uninterrupted one");

    // Other parameters into the same folder are refused.
    synth(&one, &cfg, &["--seed", "5"]).fails(1, "other parameters");
}

#[test]
fn recover_salvages_a_cut_off_copy() {
    let (out, _) = synth_three("recover", &[]);
    let original = out.join("sim-indoor-basic-w0-t0.mcap");
    let frames = inspect_json(&original)["frames"].as_u64().unwrap();
    let bytes = std::fs::read(&original).unwrap();
    let dir = out.parent().unwrap().join("cut");
    std::fs::create_dir_all(&dir).unwrap();
    let partial = dir.join("cut.mcap.partial");
    std::fs::write(&partial, &bytes[..bytes.len() * 3 / 4]).unwrap();

    worker(&["inspect", s(&partial)]).fails(1, "navifleet-worker recover");
    let run = worker(&["recover", s(&partial)]).ok();
    assert!(run.stdout.contains("recovered") && run.stdout.contains("dropped"), "{}", run.stdout);
    let fixed = dir.join("cut.mcap");
    assert!(!partial.exists(), "the partial is removed once recovered");
    let info = inspect_json(&fixed);
    assert_eq!(info["state"], "recovered");
    let kept = info["frames"].as_u64().unwrap();
    assert!(kept > 0 && kept < frames, "kept {kept} of {frames}");

    // --out leaves the input alone.
    let copy = dir.join("copy.mcap.partial");
    std::fs::write(&copy, &bytes[..bytes.len() / 2]).unwrap();
    let target = dir.join("elsewhere.mcap");
    worker(&["recover", s(&copy), "--out", s(&target)]).ok();
    assert!(copy.exists() && target.exists());
}

#[test]
fn importers_write_episodes_with_their_source() {
    let dir = fresh_dir("import");
    let data = dir.join("recon");
    gnm_trajectory(&data.join("traj_a"), 6, 6);
    gnm_trajectory(&data.join("traj_b"), 4, 4);
    let out = dir.join("gnm-out");
    let run = worker(&["import", "gnm", "--data-folder", s(&data), "--out", s(&out), "--spacing", "0.25"]).ok();
    assert!(run.stdout.starts_with("import gnm: 2 episodes, 10 frames"), "{}", run.stdout);
    let eps = episodes_in(&out);
    assert_eq!(eps.len(), 2);
    let info = inspect_json(&eps[0]);
    assert_eq!((info["source"].as_str(), info["episode_id"].as_str()), (Some("gnm_import"), Some("gnm/recon/traj_a")));
    assert!((info["path_length_m"].as_f64().unwrap() - 1.25).abs() < 1e-9, "{info}");

    // A navifleet episode is itself a ROS 2 bag (camera, odometry, cmd_vel): import it back.
    let cfg = small_sim_config(&dir);
    let sim = dir.join("sim");
    synth(&sim, &cfg, &["--episodes", "1", "--scene", "indoor"]).ok();
    let bag = &episodes_in(&sim)[0];
    let out = dir.join("bag-out");
    let run = worker(&["import", "rosbag", "--bag", s(bag), "--out", s(&out), "--spacing", "0.075"]).ok();
    assert!(run.stdout.starts_with("import rosbag: 1 episodes"), "{}", run.stdout);
    let info = inspect_json(&episodes_in(&out)[0]);
    assert_eq!(info["source"], "rosbag_import");
    assert!(info["frames"].as_u64().unwrap() >= 8, "{info}");
}

#[test]
fn picture_writes_the_png_topomap_and_task() {
    let dir = fresh_dir("picture");
    let cfg = small_sim_config(&dir);
    let out = dir.join("pic");
    let run =
        worker(&["picture", "--out", s(&out), "--scene", "outdoor", "--world-seed", "3", "--sim-config", s(&cfg)]).ok();
    assert!(run.stdout.contains("expert reached the goal"), "{}", run.stdout);
    let (w, h) = assert_png(&out.join("outdoor-basic-w3-t0.png"));
    assert!(w >= 900 && h > 600, "{w}x{h}");
    let topomap = out.join("outdoor-basic-w3-t0-topomap");
    assert!(topomap.join("0.png").is_file() && topomap.join("nodes.json").is_file());
    assert!(out.join("outdoor-basic-w3-t0.task.toml").is_file());
}
