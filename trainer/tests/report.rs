//! The report API from outside the crate: a run's metrics log survives a kill -9 and a resume
//! unchanged, its charts are written, and evaluation results become Markdown/CSV tables and a
//! manifest summary.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

use std::io::Write;

use navifleet_protocol::{CheckpointId, EvalOracle, EvalResult, OutcomeClass, WirePrior, WorkerId};
use navifleet_trainer::report::{
    MetricsLog, MetricsRecord, Stage, eval_summary, metrics_log, wilson_interval, write_eval_report, write_loss_charts,
};

fn record(step: u64) -> MetricsRecord {
    MetricsRecord {
        step,
        epoch: step / 10,
        stage: if step < 15 { Stage::Cvae } else { Stage::Policy },
        lr: 1e-4,
        loss_total: 3.0 / (step as f64 + 1.0),
        loss_distance: (step >= 15).then_some(0.01),
        loss_action: Some(2.0 / (step as f64 + 1.0)),
        loss_states: None,
        loss_kl: (step < 15).then_some(0.1),
        samples_per_s: 512.0,
        data_wait_fraction: 0.1,
        wall_time_s: step as f64 * 0.5,
    }
}

#[test]
fn a_killed_and_resumed_run_logs_like_an_uninterrupted_one_and_charts_it() {
    let tmp = tempfile::tempdir().unwrap();
    let (clean, crashed) = (tmp.path().join("clean"), tmp.path().join("crashed"));
    let mut log = MetricsLog::open(&clean, None).unwrap();
    (0..30).for_each(|s| log.append(&record(s)).unwrap());
    drop(log);

    let mut log = MetricsLog::open(&crashed, None).unwrap();
    (0..=20).for_each(|s| {
        log.append(&record(s)).unwrap();
        if s == 12 {
            log.flush_durable().unwrap(); // checkpoint at step 12
        }
    });
    drop(log);
    let mut f = std::fs::OpenOptions::new().append(true).open(crashed.join(metrics_log::METRICS_JSONL)).unwrap();
    f.write_all(b"{\"step\":21,\"epoch\":2,\"sta").unwrap();
    drop(f);

    let mut log = MetricsLog::open(&crashed, Some(12)).unwrap();
    assert_eq!(log.records().unwrap().last().map(|r| r.step), Some(12));
    (13..30).for_each(|s| log.append(&record(s)).unwrap());
    for name in [metrics_log::METRICS_JSONL, metrics_log::METRICS_CSV] {
        assert_eq!(std::fs::read(crashed.join(name)).unwrap(), std::fs::read(clean.join(name)).unwrap(), "{name}");
    }

    let charts = write_loss_charts(&log.records().unwrap(), &tmp.path().join("charts")).unwrap();
    for p in charts {
        let bytes = std::fs::read(&p).unwrap();
        let img =
            navifleet_dataset::image_io::decode_rgb(&bytes, &Default::default(), &|| p.display().to_string()).unwrap();
        assert_eq!((img.width(), img.height()), (960, 540));
    }
}

fn result(episode: u32, k: u32, success: bool) -> EvalResult {
    EvalResult {
        eval: 3,
        job: 1,
        episode,
        worker: WorkerId::new("w").unwrap(),
        checkpoint: CheckpointId::new("c0ffee").unwrap(),
        scene: "outdoor".into(),
        world_seed: 1,
        task: "adaptation".into(),
        seed: u64::from(episode),
        prior: WirePrior::Cvae,
        k,
        success,
        termination: if success { "goal_reached" } else { "stuck" }.into(),
        collisions: u32::from(!success),
        path_length_m: 20.0,
        final_goal_distance_m: 0.0,
        time_s: 60.0,
        steps: 100,
        inference_ms: 9.5,
        trace: vec![],
        error: None,
        oracle: EvalOracle::None,
        outcome: if success { OutcomeClass::Success } else { OutcomeClass::Collision },
        localization: Default::default(),
    }
}

#[test]
fn evaluation_results_become_tables_and_a_summary() {
    // 8 of 10 succeed with the bridge; 1 of 5 with the prior alone.
    let mut results: Vec<EvalResult> = (0..10).map(|i| result(i, 10, i < 8)).collect();
    results.extend((10..15).map(|i| result(i, 0, i == 10)));
    results.push(result(3, 10, false)); // a late duplicate of episode 3
    let tmp = tempfile::tempdir().unwrap();
    let table = write_eval_report(&results, &Default::default(), tmp.path(), "eval-3").unwrap();
    assert_eq!(table.duplicates, 1);
    let bridge = table.rows.iter().find(|r| r.group.k == 10).unwrap();
    assert_eq!((bridge.episodes, bridge.successes), (10, 8));
    assert_eq!(bridge.success_ci95, wilson_interval(8, 10));
    let md = std::fs::read_to_string(tmp.path().join("eval-3.md")).unwrap();
    assert!(md.contains("| Outdoor | Learning-based prior alone (source) |"), "{md}");
    assert!(md.contains("| 80% [49, 94] |"), "{md}");
    assert!(
        md.contains("| Outdoor | adaptation | Learning-based prior | 20.00 ± 0.00 / 0.80 / 20% [4, 62] | 10 | 20.00 ± 0.00 / 0.20 / 80% [49, 94] |"),
        "{md}"
    );
    let csv = std::fs::read_to_string(tmp.path().join("eval-3.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3);
    assert!(csv.contains(
        "c0ffee,outdoor,adaptation,cvae,10,\"Learning-based prior, k=10\",10,0,8,0.800000,0.490162,0.943318,"
    ));

    let s = eval_summary(&results);
    assert_eq!(s.episodes, 15);
    assert!((s.success_rate - 9.0 / 15.0).abs() < 1e-6);
    assert!((s.collisions_per_episode - 6.0 / 15.0).abs() < 1e-6);
}
