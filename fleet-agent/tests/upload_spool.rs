//! The spool on its own: finishing, chunk reads, acks, limits, and repair after every kind of
//! crash a robot can have.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic: a failure is a test failure

mod upload_common;

use std::path::Path;

use navifleet_agent::spool::{Spool, SpoolConfig, SpoolError};
use navifleet_dataset::{EpisodeReader, Outcome, RecordingState};
use navifleet_protocol::EpisodeId;
use upload_common::*;

fn id(s: &str) -> EpisodeId {
    EpisodeId::new(s).unwrap()
}

fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> =
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    v.sort();
    v
}

#[test]
fn finish_makes_a_pending_episode_that_only_a_matching_ack_deletes() {
    init_logs();
    let dir = tempfile::tempdir().unwrap();
    let spool = open(dir.path());
    let ep = record(&spool, "r1-1000-0", 12);
    assert_eq!(ep.path, dir.path().join("r1-1000-0.mcap"));
    assert_eq!(ep.sha256, sha(&ep.path));
    assert_eq!(ep.size, std::fs::metadata(&ep.path).unwrap().len());
    assert!(ep.success && !ep.recovered);
    assert_eq!((ep.interventions, ep.checkpoint.clone()), (2, Some(checkpoint())));
    assert_eq!(spool.pending(), vec![ep.clone()]);
    assert_eq!(spool.usage().bytes, ep.size);
    assert_eq!(spool.usage().episodes, 1);
    assert_eq!(names(dir.path()), [".lock", "r1-1000-0.mcap", "r1-1000-0.mcap.json"]);
    let reader = EpisodeReader::open(&ep.path).unwrap();
    assert_eq!(reader.len(), 12);
    assert_eq!(reader.meta().state, RecordingState::Finished);

    // Chunks reassemble the file exactly; the last is shorter; past the end is an error.
    let mut whole = Vec::new();
    let mut offset = 0;
    while offset < ep.size {
        let c = spool.read_chunk(&ep.episode, offset, 1000).unwrap();
        assert!(c.len() <= 1000 && !c.is_empty());
        offset += c.len() as u64;
        whole.extend(c);
    }
    assert_eq!(whole, std::fs::read(&ep.path).unwrap());
    assert!(matches!(spool.read_chunk(&ep.episode, ep.size, 1000), Err(SpoolError::OutOfRange { .. })));
    assert!(matches!(spool.read_chunk(&ep.episode, 0, 0), Err(SpoolError::OutOfRange { .. })));
    assert!(matches!(spool.read_chunk(&ep.episode, 0, (16 << 20) + 1), Err(SpoolError::OutOfRange { .. })));
    assert!(matches!(spool.read_chunk(&id("nope"), 0, 10), Err(SpoolError::NotPending { .. })));

    // Wrong hash or unknown episode: nothing deleted.
    let mut wrong = ep.sha256;
    wrong[0] ^= 1;
    assert!(!spool.ack(&ep.episode, &wrong).unwrap());
    assert!(!spool.ack(&id("r1-9-9"), &ep.sha256).unwrap());
    assert!(ep.path.exists());
    assert_eq!(spool.pending().len(), 1);

    assert!(spool.ack(&ep.episode, &ep.sha256).unwrap());
    assert!(!spool.ack(&ep.episode, &ep.sha256).unwrap(), "a second ack finds nothing");
    assert_eq!(names(dir.path()), [".lock"]);
    assert!(spool.pending().is_empty());
    assert_eq!(spool.usage().bytes, 0);
}

#[test]
fn pending_is_oldest_first_and_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let spool = open(dir.path());
    let a = record(&spool, "r1-1000-0", 3);
    std::thread::sleep(std::time::Duration::from_millis(5));
    let b = record(&spool, "r1-1000-1", 4);
    assert_eq!(spool.pending(), vec![a.clone(), b.clone()]);
    drop(spool);
    let spool = open(dir.path());
    assert_eq!(spool.pending(), vec![a, b]);
    assert_eq!(spool.open_report().pending, 2);
}

#[test]
fn a_second_spool_on_the_same_folder_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let spool = open(dir.path());
    assert!(matches!(Spool::open(dir.path(), SpoolConfig::default()), Err(SpoolError::Locked { .. })));
    drop(spool);
    open(dir.path());
}

#[test]
fn limits_refuse_new_and_growing_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SpoolConfig { limit_bytes: 20_000, reserve_bytes: 8_000 };
    let spool = Spool::open(dir.path(), cfg).unwrap();
    let rec1 = spool.begin(meta("r1-1-0")).unwrap();
    let rec2 = spool.begin(meta("r1-1-1")).unwrap();
    assert_eq!(spool.usage().bytes, 16_000, "two reserves");
    match spool.begin(meta("r1-1-2")) {
        Err(SpoolError::Full { used, limit }) => assert_eq!((used, limit), (24_000, 20_000)),
        other => panic!("expected Full, got {other:?}"),
    }
    drop(rec2); // nothing recorded: salvaged to nothing, reserve released
    assert_eq!(spool.usage().bytes, 8_000);
    assert!(names(dir.path()).iter().all(|n| !n.starts_with("r1-1-1")), "{:?}", names(dir.path()));

    // One recording may grow past its reserve until the limit, then add_step says Full.
    let mut rec1 = rec1;
    let mut full = None;
    for i in 0..200 {
        match rec1.add_step(&step(1, i)) {
            Ok(()) => {}
            Err(e) => {
                full = Some((i, e));
                break;
            }
        }
    }
    let (ticks, e) = full.expect("the spool must fill up");
    assert!(matches!(e, SpoolError::Full { limit: 20_000, .. }), "{e}");
    assert!(spool.usage().bytes <= 20_000);
    let ep = rec1.finish(Outcome { success: false, collisions: 1, path_length_m: 0.0 }, 0).unwrap();
    assert_eq!(EpisodeReader::open(&ep.path).unwrap().len() as u64, ticks, "the refused tick was not written");
    assert_eq!(spool.usage().bytes, ep.size);
}

#[test]
fn bad_metadata_and_duplicate_ids_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let spool = open(dir.path());
    assert!(matches!(spool.begin(meta("fleet/r1/7")), Err(SpoolError::InvalidMeta { field: "episode_id", .. })));
    let mut m = meta("r1-1-0");
    m.checkpoint_id = Some("sha256:ab".into());
    assert!(matches!(spool.begin(m), Err(SpoolError::InvalidMeta { field: "checkpoint_id", .. })));
    let _rec = spool.begin(meta("r1-1-0")).unwrap();
    assert!(matches!(spool.begin(meta("r1-1-0")), Err(SpoolError::Duplicate { .. })));
    record(&spool, "r1-1-1", 2);
    assert!(matches!(spool.begin(meta("r1-1-1")), Err(SpoolError::Duplicate { .. })));
    assert!(Spool::open(dir.path(), SpoolConfig { limit_bytes: 10, reserve_bytes: 11 }).is_err());
}

#[test]
fn a_recording_dropped_without_finish_is_salvaged_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let spool = open(dir.path());
    let rec = start(&spool, "r1-2000-0", 7);
    drop(rec);
    let pending = spool.pending();
    assert_eq!(pending.len(), 1);
    let ep = &pending[0];
    assert!(ep.recovered && !ep.success);
    assert_eq!(ep.interventions, 1, "counted from the file: within 7 ticks only the takeover at 3-4");
    let reader = EpisodeReader::open(&ep.path).unwrap();
    assert_eq!(reader.meta().state, RecordingState::Recovered);
    assert_eq!(reader.len(), 7);
    assert_eq!(ep.sha256, sha(&ep.path));
    assert_eq!(names(dir.path()), [".lock", "r1-2000-0.mcap", "r1-2000-0.mcap.json"]);
}

/// The bytes a crash leaves: the `.partial` as it is on disk while recording (chunks closed
/// every 20 ticks), plus half-written garbage after the last complete chunk.
fn crashed_partial(ticks: u64) -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let spool = open(dir.path());
    let rec = start(&spool, "r1-3000-0", ticks);
    let mut bytes = std::fs::read(dir.path().join("r1-3000-0.mcap.partial")).unwrap();
    bytes.extend_from_slice(&[0x06, 0xff, 0x00, 0x13]);
    drop(rec);
    bytes
}

#[test]
fn a_partial_left_by_a_crash_is_recovered_on_open() {
    init_logs();
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("r1-3000-0.mcap.partial"), crashed_partial(45)).unwrap();
    let spool = open(dir.path());
    assert_eq!(spool.open_report().recovered, 1);
    let pending = spool.pending();
    assert_eq!(pending.len(), 1);
    let ep = &pending[0];
    assert_eq!(ep.episode, id("r1-3000-0"));
    assert!(ep.recovered && !ep.success);
    assert_eq!(ep.checkpoint, Some(checkpoint()));
    assert_eq!(ep.interventions, 2, "runs at ticks 3-4 and 8, both in the first closed chunk");
    let reader = EpisodeReader::open(&ep.path).unwrap();
    assert_eq!(reader.len(), 40, "two closed chunks of 20 ticks survive; the open one is lost");
    assert_eq!(ep.sha256, sha(&ep.path));
    assert_eq!(names(dir.path()), [".lock", "r1-3000-0.mcap", "r1-3000-0.mcap.json"]);
}

#[test]
fn a_partial_without_a_complete_tick_is_removed_and_garbage_is_quarantined() {
    let dir = tempfile::tempdir().unwrap();
    // 5 ticks: no chunk closed yet, only the metadata record made it to disk.
    std::fs::write(dir.path().join("r1-4000-0.mcap.partial"), crashed_partial(5)).unwrap();
    std::fs::write(dir.path().join("r1-4000-1.mcap.partial"), b"not an mcap at all").unwrap();
    let spool = open(dir.path());
    let r = spool.open_report();
    assert_eq!((r.empty_removed, r.quarantined, r.recovered), (1, 1, 0), "{r:?}");
    assert!(spool.pending().is_empty());
    assert_eq!(names(dir.path()), [".lock", "r1-4000-1.mcap.partial.quarantine"]);
}

#[test]
fn an_episode_without_its_sidecar_gets_it_rebuilt() {
    let dir = tempfile::tempdir().unwrap();
    let spool = open(dir.path());
    let ep = record(&spool, "r1-5000-0", 10);
    drop(spool);
    std::fs::remove_file(dir.path().join("r1-5000-0.mcap.json")).unwrap();
    let spool = open(dir.path());
    assert_eq!(spool.open_report().sidecars_rebuilt, 1);
    let back = spool.pending().pop().unwrap();
    assert_eq!((back.episode.clone(), back.sha256, back.size), (ep.episode.clone(), ep.sha256, ep.size));
    assert!(back.success, "the outcome comes from the file's metadata");
    assert!(!back.recovered);
    assert_eq!(back.interventions, 2, "counted from the file: runs 3-4 and 8");
    assert_eq!(back.checkpoint, ep.checkpoint);
    assert!(dir.path().join("r1-5000-0.mcap.json").exists());

    // A sidecar that disagrees with its file (size) is rebuilt too.
    drop(spool);
    let side = dir.path().join("r1-5000-0.mcap.json");
    let text = std::fs::read_to_string(&side).unwrap().replace(&format!("\"size\": {}", ep.size), "\"size\": 1");
    std::fs::write(&side, text).unwrap();
    let spool = open(dir.path());
    assert_eq!(spool.open_report().sidecars_rebuilt, 1);
    assert_eq!(spool.pending()[0].size, ep.size);
}

#[test]
fn leftovers_of_interrupted_acks_recoveries_and_writes_are_cleaned() {
    let dir = tempfile::tempdir().unwrap();
    let spool = open(dir.path());
    let a = record(&spool, "r1-6000-0", 3);
    let b = record(&spool, "r1-6000-1", 3);
    drop(spool);
    // Crash during an ack of `a`: its file is gone, the sidecar not yet.
    std::fs::remove_file(&a.path).unwrap();
    // Crash after a recovery of `b` persisted, before its partial was removed.
    std::fs::write(dir.path().join("r1-6000-1.mcap.partial"), b"stale").unwrap();
    // A temporary of an atomic write that never got renamed.
    std::fs::write(dir.path().join(".r1-6000-1.mcap.json.tmp-1-0"), b"{").unwrap();
    let spool = open(dir.path());
    let r = spool.open_report();
    assert_eq!((r.sidecars_dropped, r.temps_removed, r.pending), (1, 1, 1), "{r:?}");
    assert_eq!(spool.pending(), vec![b]);
    assert_eq!(names(dir.path()), [".lock", "r1-6000-1.mcap", "r1-6000-1.mcap.json"]);
}
