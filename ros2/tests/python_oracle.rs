//! Our wire format against an independent implementation: `tests-py/ros2_wire_check.py`
//! (rosbags for RIHS01 hashes and CDR, Zenoh's own Python serializer for attachments, the
//! `xxhash` package for GIDs). Skips loudly when the packages are missing; fails instead with
//! NAVIFLEET_REQUIRE_PY=1 (CI).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Stdio};

use navifleet_protocol::testkit::python_has;
use navifleet_ros2::definitions;
use navifleet_ros2::msgs::{
    self, Bool, CompressedImage, Cov36, Header, Image, Odometry, Pose, PoseWithCovariance, Quaternion, Time, Twist,
    TwistWithCovariance, Vector3,
};
use navifleet_ros2::rmw_zenoh::liveliness::gid_of;
use navifleet_ros2::rmw_zenoh::{Attachment, Entity, EntityKind, Qos, TopicInfo};
use navifleet_ros2::typehash::rihs01;
use serde_json::Value;

fn script() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests-py/ros2_wire_check.py")
}

fn python_ready(test: &str) -> bool {
    python_has(test, "zenoh, rosbags, xxhash", "eclipse-zenoh==1.10.2 rosbags==0.11.9 xxhash")
}

fn oracle(args: &[&str], stdin: &str) -> String {
    let mut child = Command::new("python3")
        .arg(script())
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(stdin.as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "oracle {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[test]
fn type_hashes_equal_rosbags() {
    if !python_ready("type_hashes_equal_rosbags") {
        return;
    }
    let theirs: serde_json::Map<String, Value> = serde_json::from_str(&oracle(&["hashes"], "")).unwrap();
    let mut compared = 0;
    for (name, hash) in &theirs {
        if definitions::body(name).is_err() {
            continue; // a type we do not speak (std_msgs/String)
        }
        assert_eq!(rihs01(name).unwrap(), hash.as_str().unwrap(), "{name}");
        compared += 1;
    }
    assert!(compared >= 12, "only {compared} types compared: {theirs:?}");
}

#[test]
fn cdr_payloads_decode_in_rosbags_with_our_values() {
    if !python_ready("cdr_payloads_decode_in_rosbags_with_our_values") {
        return;
    }
    let header = Header { stamp: Time { sec: 1_766_400_000, nanosec: 250_000_000 }, frame_id: "base_link".into() };
    let odom = Odometry {
        header: header.clone(),
        child_frame_id: "base_link".into(),
        pose: PoseWithCovariance {
            pose: Pose { position: Vector3 { x: 1.5, y: -2.25, z: 0.0 }, orientation: Quaternion::from_yaw(0.5) },
            covariance: Cov36(std::array::from_fn(|i| i as f64)),
        },
        twist: TwistWithCovariance {
            twist: Twist { linear: Vector3 { x: 0.3, y: 0.0, z: 0.0 }, angular: Vector3 { x: 0.0, y: 0.0, z: -0.7 } },
            covariance: Cov36([0.0; 36]),
        },
    };
    let image = Image {
        header: header.clone(),
        height: 2,
        width: 3,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: 9,
        data: (0..18).collect(),
    };
    let jpeg = CompressedImage { header: header.clone(), format: "jpeg".into(), data: vec![0xff, 0xd8, 0xff, 0xd9] };
    let lines = [
        (definitions::TWIST, msgs::encode(&odom.twist.twist, definitions::TWIST).unwrap()),
        (definitions::BOOL, msgs::encode(&Bool { data: true }, definitions::BOOL).unwrap()),
        (definitions::ODOMETRY, msgs::encode(&odom, definitions::ODOMETRY).unwrap()),
        (definitions::IMAGE, msgs::encode(&image, definitions::IMAGE).unwrap()),
        (definitions::COMPRESSED_IMAGE, msgs::encode(&jpeg, definitions::COMPRESSED_IMAGE).unwrap()),
    ];
    let input: String =
        lines.iter().map(|(t, b)| format!("{}\n", serde_json::json!({"type": t, "hex": hex(b)}))).collect();
    let out: Vec<Value> = oracle(&["cdr"], &input).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(out.len(), lines.len());
    for v in &out {
        assert!(v.get("error").is_none(), "{v}");
    }
    assert_eq!(out[0]["angular"]["z"], -0.7);
    assert_eq!(out[1]["data"], true);
    assert_eq!(out[2]["pose"]["pose"]["position"]["y"], -2.25);
    assert_eq!(out[2]["pose"]["covariance"][35], 35.0);
    assert_eq!(out[2]["header"]["stamp"]["nanosec"], 250_000_000);
    assert_eq!(out[2]["child_frame_id"], "base_link");
    assert_eq!(
        (out[3]["width"].clone(), out[3]["step"].clone(), out[3]["data"][17].clone()),
        (3.into(), 9.into(), 17.into())
    );
    assert_eq!(out[4]["format"], "jpeg");
    assert_eq!(out[4]["data"], serde_json::json!([255, 216, 255, 217]));
}

#[test]
fn attachments_and_gids_equal_zenoh_and_xxhash() {
    if !python_ready("attachments_and_gids_equal_zenoh_and_xxhash") {
        return;
    }
    let entity = Entity {
        domain: 7,
        zid: "1f2e3d4c5b6a79880123456789abcdef".into(),
        node_id: 2,
        id: 5,
        kind: EntityKind::Publisher,
        enclave: "/".into(),
        namespace: "/fleet/robot_1".into(),
        node_name: "navifleet_agent".into(),
        topic: Some(TopicInfo {
            name: "/fleet/robot_1/cmd_vel".into(),
            type_name: "geometry_msgs::msg::dds_::Twist_".into(),
            type_hash: rihs01(definitions::TWIST).unwrap(),
            qos: Qos::DEFAULT,
        }),
    };
    let key = entity.keyexpr();
    let theirs = oracle(&["gid", &key], "");
    assert_eq!(theirs.trim(), hex(&gid_of(&key)));
    let a = Attachment { sequence_number: 42, source_timestamp: 1_766_400_000_123_456_789, source_gid: entity.gid() };
    let v: Value = serde_json::from_str(&oracle(&["attachment", &hex(&a.encode())], "")).unwrap();
    assert_eq!(v["sequence_number"], 42);
    assert_eq!(v["source_timestamp"], 1_766_400_000_123_456_789i64);
    assert_eq!(v["gid_hex"], hex(&entity.gid()));
}
