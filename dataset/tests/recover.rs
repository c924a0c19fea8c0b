//! Crash tolerance: files cut off at any byte are recovered to their complete chunks.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests and benches may panic on failure

mod common;

use navifleet_dataset::{
    EpisodeMeta, EpisodeReader, EpisodeWriter, Error, PARTIAL_SUFFIX, RecordingState, Source, WriterConfig, recover,
};

fn frames_equal(a: &mut EpisodeReader, b: &mut EpisodeReader, n: usize) {
    for i in 0..n {
        assert_eq!(a.frames()[i], b.frames()[i], "frame {i}");
        assert_eq!(a.jpeg(i).unwrap(), b.jpeg(i).unwrap(), "jpeg {i}");
    }
}

#[test]
fn truncated_files_recover_to_whole_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = WriterConfig { chunk_ticks: 5, fsync_chunks: false, ..WriterConfig::default() };
    let steps = common::arc_steps(32, 96, 72);
    let full = common::write_episode(dir.path(), "fleet/r/ep-9", &steps, cfg);
    let bytes = std::fs::read(&full).unwrap();
    let mut original = EpisodeReader::open(&full).unwrap();
    let len = bytes.len();
    let mut cuts: Vec<usize> =
        vec![8, 9, 200, len / 5, len / 3, len / 2, 2 * len / 3, len - 600, len - 200, len - 40, len - 1];
    cuts.extend((1..40).map(|k| k * len / 40));
    let mut last_frames = 0;
    cuts.sort();
    cuts.dedup();
    for cut in cuts {
        let partial = dir.path().join(format!("cut-{cut}.mcap{PARTIAL_SUFFIX}"));
        std::fs::write(&partial, &bytes[..cut]).unwrap();
        // A cut-off file is refused with a pointer to recovery.
        match EpisodeReader::open(&partial) {
            Err(Error::Incomplete { .. }) => {}
            other => panic!("cut {cut}: expected Incomplete, got {other:?}"),
        }
        match recover(&partial) {
            Ok(report) => {
                let out = dir.path().join(format!("cut-{cut}.mcap"));
                assert_eq!(report.output, out);
                assert!(!partial.exists(), "partial removed once the recovered file is durable");
                let mut r = EpisodeReader::open(&out).unwrap();
                assert_eq!(r.len(), report.frames);
                assert!(
                    r.len().is_multiple_of(5) || r.len() == 32,
                    "cut {cut}: {} frames is not whole chunks",
                    r.len()
                );
                assert!(r.len() >= last_frames, "more bytes never recover fewer frames");
                last_frames = r.len();
                let n = r.len();
                frames_equal(&mut r, &mut original, n);
                assert_eq!(r.meta().episode_id, "fleet/r/ep-9");
                assert_eq!(r.meta().robot_id.as_deref(), Some("robot-7"));
                if r.meta().state == RecordingState::Recovered {
                    // The outcome survives only when the cut falls after the final metadata.
                    if let Some(o) = r.meta().outcome {
                        assert_eq!(r.len(), 32);
                        assert_eq!(o.collisions, 1);
                    }
                    // A cut exactly between two records drops nothing, but the file still ends early.
                    assert!(
                        report.stop_reason.is_some() && report.dropped_bytes < cut as u64,
                        "cut {cut} of {len}: {report:?}"
                    );
                }
            }
            // Before the metadata record nothing identifies the episode.
            Err(Error::BadMeta { .. }) | Err(Error::Incomplete { .. }) if cut < 400 => {}
            Err(e) => panic!("cut {cut}: {e}"),
        }
    }
    assert_eq!(last_frames, 32, "a cut in the summary keeps every frame");
}

#[test]
fn a_writer_that_dies_leaves_a_recoverable_partial() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("crash.mcap");
    let meta = EpisodeMeta::new("fleet/r/crash", Source::Fleet, 0.25, 4.0);
    let mut w = EpisodeWriter::create(&path, meta, WriterConfig { chunk_ticks: 4, ..WriterConfig::default() }).unwrap();
    let steps = common::arc_steps(23, 64, 48);
    for s in &steps {
        w.add_step(s).unwrap();
    }
    let partial = w.partial_path().to_path_buf();
    // Simulate a crash: no finish, no destructor, buffered bytes are lost.
    std::mem::forget(w);
    assert!(!path.exists());
    assert!(
        EpisodeWriter::create(
            &path,
            EpisodeMeta::new("fleet/r/crash", Source::Fleet, 0.25, 4.0),
            WriterConfig::default()
        )
        .is_err(),
        "a stale partial blocks a new recording"
    );
    let report = recover(&partial).unwrap();
    assert_eq!(report.frames, 20, "5 closed chunks of 4 ticks survive, the open one is lost");
    let r = EpisodeReader::open(&path).unwrap();
    assert_eq!(r.meta().state, RecordingState::Recovered);
    let (got, want) = (r.frames()[19].odom, steps[19].odom);
    assert_eq!((got.x, got.y), (want.x, want.y));
    // Yaw is stored as a quaternion, so it comes back wrapped to (-pi, pi].
    assert!(
        (got.yaw - want.yaw)
            .rem_euclid(std::f64::consts::TAU)
            .min((want.yaw - got.yaw).rem_euclid(std::f64::consts::TAU))
            < 1e-9
    );
}

#[test]
fn recovering_a_complete_file_is_lossless() {
    let dir = tempfile::tempdir().unwrap();
    let full = common::write_episode(dir.path(), "ok", &common::arc_steps(12, 64, 48), WriterConfig::default());
    let report = recover(&full).unwrap();
    assert!(report.was_complete && report.dropped_bytes == 0 && report.frames == 12);
    let r = EpisodeReader::open(&full).unwrap();
    assert_eq!(r.meta().state, RecordingState::Finished);
    assert!(r.meta().outcome.is_some());
}
