//! Golden bytes of the environment protocol, shared with the Python package: the envelopes in
//! `clients/python/tests/golden/envelopes.json` must be exactly what `encode` writes for the
//! messages built here, and must decode back to them. `clients/python/tests/test_codec.py`
//! builds the same messages with the Python codec and checks the same bytes both ways, so the
//! two codecs agree byte for byte.
//!
//! `NAVIFLEET_BLESS=1 cargo test -p navifleet-protocol --test env_golden` rewrites the file
//! (after a deliberate change of the wire format, which also needs a new kind code or version).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::PathBuf;

use navifleet_protocol::*;

fn golden_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../clients/python/tests/golden/envelopes.json")
}

fn rgb(w: u32, h: u32, seed: u8) -> EnvImage {
    let data = (0..w * h * 3).map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed)).collect();
    EnvImage { encoding: ImageEncoding::Rgb8, width: w, height: h, data }
}

fn jpeg_like(w: u32, h: u32) -> EnvImage {
    // Only the start-of-image marker is checked on the wire; the decoder checks the rest.
    EnvImage { encoding: ImageEncoding::Jpeg, width: w, height: h, data: vec![0xFF, 0xD8, 0xFF, 0xE0, 0x00, 0x10] }
}

fn observation(image: EnvImage) -> EnvObservation {
    EnvObservation { image, pose: EnvPose { x: 1.5, y: -0.25, yaw: std::f64::consts::FRAC_PI_2 }, time_s: 0.75 }
}

/// The golden messages, by name (the Python test builds the same ones).
fn messages() -> BTreeMap<&'static str, AnyMessage> {
    let mut m = BTreeMap::new();
    m.insert(
        "reset",
        AnyMessage::EnvReset(EnvReset {
            episode: 0x0123_4567_89ab_cdef,
            task: EnvTask { scene: "corridor".into(), world_seed: 70_000, task: "basic".into(), seed: 3 },
        }),
    );
    m.insert(
        "started",
        AnyMessage::EnvStarted(EnvStarted {
            episode: 0x0123_4567_89ab_cdef,
            map_id: "corridor-w70000-basic-t3".into(),
            world_id: "corridor-w70000".into(),
            action: EnvActionKind::Velocity,
            control_rate_hz: 4.0,
            max_v: 0.3,
            max_w: 0.4,
            map: vec![
                EnvMapNode { image: rgb(2, 2, 1), position: Some([0.0, 0.0]) },
                EnvMapNode { image: rgb(2, 2, 2), position: None },
                EnvMapNode { image: rgb(2, 2, 3), position: Some([2.5, -1.0]) },
            ],
            goal_node: 2,
            goal_position: Some([2.5, -1.0]),
            observation: observation(jpeg_like(2, 2)),
            info: vec![EnvInfoEntry { key: "simulator".into(), value: "corridor 0.1 é".into() }],
        }),
    );
    m.insert(
        "act-velocity",
        AnyMessage::EnvAct(EnvAct {
            episode: 0x0123_4567_89ab_cdef,
            step: 1,
            action: EnvAction::Velocity { v: 0.25, w: -0.125 },
        }),
    );
    m.insert(
        "act-waypoint",
        AnyMessage::EnvAct(EnvAct { episode: 42, step: 300, action: EnvAction::Waypoint { x: 0.5, y: 0.1 } }),
    );
    m.insert(
        "step",
        AnyMessage::EnvStep(EnvStep {
            episode: 42,
            step: 300,
            observation: observation(rgb(3, 1, 9)),
            collided: true,
            success: false,
            done: None,
            info: vec![],
        }),
    );
    m.insert(
        "step-done",
        AnyMessage::EnvStep(EnvStep {
            episode: 42,
            step: 65_536,
            observation: observation(rgb(1, 1, 0)),
            collided: false,
            success: true,
            done: Some(EnvTermination::GoalReached),
            info: vec![
                EnvInfoEntry { key: "distance_m".into(), value: "0.42".into() },
                EnvInfoEntry { key: "reward".into(), value: "1".into() },
            ],
        }),
    );
    m.insert(
        "refusal",
        AnyMessage::EnvRefusal(EnvRefusal {
            episode: 42,
            kind: EnvErrorKind::NotRunning,
            message: "episode 42 is not running".into(),
        }),
    );
    m
}

#[test]
fn golden_envelopes_are_what_the_codec_writes_and_reads() {
    let want: BTreeMap<String, String> =
        messages().into_iter().map(|(name, msg)| (name.to_owned(), hex::encode(msg.encode().unwrap()))).collect();
    let path = golden_path();
    if std::env::var("NAVIFLEET_BLESS").is_ok_and(|v| v == "1") {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, serde_json::to_string_pretty(&want).unwrap() + "\n").unwrap();
    }
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let golden: BTreeMap<String, String> = serde_json::from_str(&text).unwrap();
    assert_eq!(golden.keys().collect::<Vec<_>>(), want.keys().collect::<Vec<_>>(), "the golden file's names");
    for (name, msg) in messages() {
        let bytes = hex::decode(&golden[name]).unwrap();
        assert_eq!(hex::encode(&bytes), want[name], "{name}: encode differs from the golden bytes");
        assert_eq!(decode_any(&bytes).unwrap(), msg, "{name}: the golden bytes decode to another message");
    }
}

/// A few byte rules of the page spelled out on these messages, so a reader of
/// docs/environment-protocol.md can check the examples by hand.
#[test]
fn layouts_follow_the_documented_rules() {
    let act = encode(&EnvAct { episode: 42, step: 300, action: EnvAction::Waypoint { x: 0.5, y: 0.1 } }).unwrap();
    // Header: NF, version 1, kind 0x0603, body 21 bytes.
    assert_eq!(hex::encode(&act[..10]), "4e460100030615000000");
    // episode 42, step 300 (fb 2c 01), variant 1 (Waypoint), x, y as f64 LE.
    let mut body = vec![42, 0xfb, 0x2c, 0x01, 1];
    body.extend(0.5f64.to_le_bytes());
    body.extend(0.1f64.to_le_bytes());
    assert_eq!(&act[10..], &body[..]);
    let refusal = encode(&EnvRefusal { episode: 0, kind: EnvErrorKind::BadRequest, message: "x".into() }).unwrap();
    // Body: episode 0, kind variant 0, the string "x" (length 1, then 0x78).
    assert_eq!(hex::encode(&refusal), "4e460100050604000000".to_owned() + "00" + "00" + "0178");
}

/// The other side of the golden bytes: `clients/python/tests` (the Python codec against the same
/// file, its refusals, and the server's protocol logic) under `python3 -m unittest`. Skips loudly
/// without python3 + gymnasium + numpy + Pillow, and fails instead with NAVIFLEET_REQUIRE_PY=1 (CI).
#[test]
fn the_python_package_reads_and_writes_the_same_bytes() {
    if !navifleet_protocol::testkit::python_has(
        "the_python_package_reads_and_writes_the_same_bytes",
        "gymnasium, numpy, PIL",
        "gymnasium==1.4.0 numpy pillow",
    ) {
        return;
    }
    let tests = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../clients/python/tests");
    let out = std::process::Command::new("python3")
        .args(["-m", "unittest", "discover", "-v", "-s"])
        .arg(&tests)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "clients/python tests failed:\n{text}");
    assert!(text.contains("test_encode_writes_the_rust_bytes") && text.contains("OK"), "{text}");
}
