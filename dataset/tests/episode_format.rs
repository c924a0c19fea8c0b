//! Episode files: round trip of every field, writer validation, version handling.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests and benches may panic on failure

mod common;

use std::collections::BTreeMap;

use navifleet_dataset::{
    EpisodeMeta, EpisodeReader, EpisodeStep, EpisodeWriter, Error, RecordingState, Source, WriterConfig,
};

#[test]
fn every_field_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let steps = common::arc_steps(25, 160, 120);
    let path = common::write_episode(
        dir.path(),
        "fleet/robot-7/ep-2",
        &steps,
        WriterConfig { chunk_ticks: 6, ..WriterConfig::default() },
    );
    assert_eq!(path.file_name().unwrap(), "fleet__robot-7__ep-2.mcap");
    let mut r = EpisodeReader::open(&path).unwrap();
    let m = r.meta();
    assert_eq!(
        (m.episode_id.as_str(), m.source, m.state),
        ("fleet/robot-7/ep-2", Source::Fleet, RecordingState::Finished)
    );
    assert_eq!(m.outcome.unwrap().path_length_m, 7.25);
    assert_eq!(m.world_id.as_deref(), Some("topomap-3"));
    assert_eq!(r.len(), 25);
    for (i, s) in steps.iter().enumerate() {
        let f = r.frames()[i].clone();
        assert_eq!(f.stamp_ns, s.stamp_ns);
        assert_eq!((f.odom.x, f.odom.y, f.odom.linear_x), (s.odom.x, s.odom.y, s.odom.linear_x));
        let dyaw = (f.odom.yaw - s.odom.yaw).rem_euclid(std::f64::consts::TAU);
        assert!(!(1e-9..=std::f64::consts::TAU - 1e-9).contains(&dyaw));
        assert_eq!(f.cmd, s.cmd);
        assert_eq!(f.policy, s.policy);
        assert_eq!(r.jpeg(i).unwrap(), s.jpeg);
    }
    assert_eq!(r.rgb(24).unwrap().dimensions(), (160, 120));
    // Random access backwards works too (chunk cache miss path).
    assert_eq!(r.jpeg(0).unwrap(), steps[0].jpeg);
}

/// What is known only at the end (why the episode ended) lands in the final metadata record;
/// an empty key is refused at finish, not silently written.
#[test]
fn annotations_made_during_recording_are_in_the_finished_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a.mcap");
    let mut w =
        EpisodeWriter::create(&path, EpisodeMeta::new("a", Source::Fleet, 0.25, 4.0), WriterConfig::default()).unwrap();
    w.add_step(&common::arc_steps(1, 32, 24)[0]).unwrap();
    w.annotate("termination", "step_cap");
    w.finish(None).unwrap();
    let r = EpisodeReader::open(&path).unwrap();
    assert_eq!(r.meta().extra.get("termination").map(String::as_str), Some("step_cap"));

    let mut w = EpisodeWriter::create(
        dir.path().join("b.mcap"),
        EpisodeMeta::new("b", Source::Fleet, 0.25, 4.0),
        WriterConfig::default(),
    )
    .unwrap();
    w.add_step(&common::arc_steps(1, 32, 24)[0]).unwrap();
    w.annotate("", "x");
    assert!(w.finish(None).is_err());
}

#[test]
fn writer_rejects_bad_steps_and_overwrites() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("w.mcap");
    let mut w =
        EpisodeWriter::create(&path, EpisodeMeta::new("w", Source::SimExpert, 0.25, 4.0), WriterConfig::default())
            .unwrap();
    let mut s = common::arc_steps(2, 32, 24);
    w.add_step(&s[0]).unwrap();
    assert!(matches!(w.add_step(&s[0]), Err(Error::Episode { .. })), "repeated stamp");
    s[1].jpeg = b"not a jpeg".to_vec();
    assert!(w.add_step(&s[1]).is_err());
    let nan = EpisodeStep {
        odom: navifleet_dataset::Odom { x: f64::NAN, ..Default::default() },
        ..common::arc_steps(3, 32, 24).remove(2)
    };
    assert!(w.add_step(&nan).is_err());
    let done = w.finish(None).unwrap();
    assert_eq!(done.frames, 1);
    assert!(
        EpisodeWriter::create(&path, EpisodeMeta::new("w", Source::SimExpert, 0.25, 4.0), WriterConfig::default())
            .is_err()
    );
    assert!(WriterConfig { chunk_ticks: 0, ..WriterConfig::default() }.validate().is_err());
    assert!(
        EpisodeWriter::create(
            dir.path().join("x.mcap"),
            EpisodeMeta::new("bad id", Source::Fleet, 0.25, 4.0),
            WriterConfig::default()
        )
        .is_err()
    );
}

#[test]
fn unknown_format_versions_fail_with_what_to_do() {
    let dir = tempfile::tempdir().unwrap();
    for (version, hint) in [("0", "re-import"), ("2", "upgrade navifleet")] {
        let path = dir.path().join(format!("v{version}.mcap"));
        let mut map: BTreeMap<String, String> = EpisodeMeta::new("v", Source::Fleet, 0.25, 4.0).to_map();
        map.insert("format_version".into(), version.into());
        let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
        let mut w = mcap::WriteOptions::new().profile("ros2").create(file).unwrap();
        w.write_metadata(&mcap::records::Metadata { name: "navifleet.episode".into(), metadata: map }).unwrap();
        w.finish().unwrap();
        drop(w);
        let err = EpisodeReader::open(&path).unwrap_err();
        assert!(matches!(err, Error::UnsupportedVersion { .. }), "{err}");
        assert!(err.to_string().contains(hint), "{err}");
    }
    // An MCAP without navifleet metadata is not an episode.
    let path = dir.path().join("plain.mcap");
    let mut w = mcap::WriteOptions::new()
        .profile("ros2")
        .create(std::io::BufWriter::new(std::fs::File::create(&path).unwrap()))
        .unwrap();
    w.finish().unwrap();
    drop(w);
    assert!(matches!(EpisodeReader::open(&path), Err(Error::BadMeta { .. })));
}
