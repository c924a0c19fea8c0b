//! `navifleet-trainer demo`, the one-command tour, at a tiny scale: every step runs for real
//! (synthesis, a worker process, training over Zenoh, evaluation on the worker, the daemon, two
//! robot processes, the staged rollout, upload + ingest, the fine-tune, the second evaluation)
//! and the report, the plots and the episode files are where the demo says they are.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Output};

use navifleet_dataset::EpisodeReader;
use navifleet_protocol::CheckpointId;
use navifleet_protocol::transfer::CheckpointStore;
use navifleet_tests::binary;

fn demo(out: &Path, extra: &[&str]) -> Output {
    let bin = binary("navifleet-trainer");
    let dir = bin.parent().unwrap().to_path_buf();
    Command::new(&bin)
        .arg("demo")
        .arg("--out")
        .arg(out)
        // The harness has built the binaries already: no cargo build from inside the test.
        .arg("--bin-dir")
        .arg(&dir)
        .args(extra)
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

fn mcaps(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = vec![];
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let p = entry.path();
        if p.is_dir() {
            out.extend(mcaps(&p));
        } else if p.extension().is_some_and(|e| e == "mcap") {
            out.push(p);
        }
    }
    out
}

#[test]
fn the_demo_runs_the_whole_loop_and_reports_it() {
    let _guard = navifleet_tests::exclusive();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let o = demo(
        &out,
        &[
            "--episodes",
            "4",
            "--steps",
            "6",
            "--finetune-steps",
            "4",
            "--batch-size",
            "4",
            "--eval-episodes",
            "1",
            "--fleet-episodes",
            "2",
            "--max-steps",
            "24",
            "--k",
            "2",
            // A 6-step policy reaches nothing; the default gate would (rightly) roll it back.
            // This test is about the machinery, so it gates on nothing but a finite run.
            "--gate",
            "collisions<=100",
        ],
    );
    let all = text(&o);
    assert!(o.status.success(), "{all}\n{}", std::fs::read_to_string(out.join("logs/demo.log")).unwrap_or_default());

    // The report: both evaluation rows, the completed rollout with its stages, the fleet.
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for want in ["| before (base) |", "| after (fine-tuned) |", "Completed", "canary released", "full stage promoted"] {
        assert!(report.contains(want), "report.md lacks {want:?}:\n{report}");
    }
    assert!(String::from_utf8_lossy(&o.stdout).contains("| before (base) |"), "the report is printed");
    for robot in ["robot-1", "robot-2"] {
        assert!(report.contains(&format!("| {robot} |")), "{robot} in the fleet table:\n{report}");
    }
    let csv = std::fs::read_to_string(out.join("eval.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 3, "{csv}");
    assert!(rows[1].starts_with("before (base),") && rows[2].starts_with("after (fine-tuned),"), "{csv}");
    for row in &rows[1..] {
        let episodes: u32 = row.split(',').nth(2).unwrap().parse().unwrap();
        assert_eq!(episodes, 2, "one route in each of the two worlds: {row}");
    }

    // Plots are PNG files.
    for plot in ["loss.png", "trajectories-before.png", "trajectories-after.png"] {
        let bytes = std::fs::read(out.join("plots").join(plot)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n"), "{plot} is a PNG");
    }

    // The episodes: expert ones and the fleet's, every one a readable episode file; the fleet's
    // carry their robot and the checkpoint they were driven with.
    assert_eq!(mcaps(&out.join("data/expert")).len(), 4);
    let fleet = mcaps(&out.join("fleet"));
    assert!(fleet.len() >= 2, "at least --fleet-episodes were ingested: {fleet:?}");
    let base = rows[1].split(',').nth(1).unwrap().to_owned();
    let tuned = rows[2].split(',').nth(1).unwrap().to_owned();
    for f in &fleet {
        let meta = EpisodeReader::open(f).unwrap().meta().clone();
        assert!(meta.robot_id.as_deref().is_some_and(|r| r.starts_with("robot-")), "{f:?}: {meta:?}");
        assert_eq!(meta.checkpoint_id.as_deref(), Some(base.as_str()), "{f:?} driven with the rolled-out checkpoint");
    }

    // Lineage: the fine-tuned checkpoint names the base one; both were evaluated.
    let store = CheckpointStore::open(out.join("checkpoints")).unwrap();
    let m = store.manifest(&CheckpointId::new(tuned.as_str()).unwrap()).unwrap();
    assert_eq!(m.content.parent.as_ref().map(|p| p.to_string()), Some(base.clone()));
    assert!(m.content.eval.is_some());
    assert!(store.manifest(&CheckpointId::new(base.as_str()).unwrap()).unwrap().content.eval.is_some());

    // The folder now holds a demo: a second run refuses to touch it without --force ...
    let again = demo(&out, &["--episodes", "4"]);
    assert!(!again.status.success());
    assert!(text(&again).contains("pass --force"), "{}", text(&again));
    assert!(out.join("report.md").exists(), "nothing was removed");
}

#[test]
fn bad_flags_and_foreign_folders_are_refused_before_anything_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let o = demo(&out, &["--gate", "speed>=3"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("--gate"), "{}", text(&o));
    assert!(!out.exists(), "a refused demo creates nothing");

    let o = demo(&out, &["--device", "quantum"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("--device"), "{}", text(&o));

    // --force replaces only an earlier demo's folder, never some other folder.
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("thesis.tex"), "precious").unwrap();
    let o = demo(&out, &["--force"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("not an earlier demo's folder"), "{}", text(&o));
    assert_eq!(std::fs::read_to_string(out.join("thesis.tex")).unwrap(), "precious");
}
