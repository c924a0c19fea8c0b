//! Interop with the reference Python MCAP stack (`mcap`, `mcap-ros2-support`, numpy).
//!
//! Skips loudly when the packages are missing; fails instead with NAVIFLEET_REQUIRE_PY=1.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests and benches may panic on failure

mod common;

use std::path::Path;

use navifleet_dataset::{EpisodeReader, WriterConfig};
use serde_json::json;

fn sidecar(path: &Path, out: &Path) {
    use sha2::Digest;
    let mut r = EpisodeReader::open(path).unwrap();
    let mut frames = Vec::new();
    for i in 0..r.len() {
        let jpeg = r.jpeg(i).unwrap();
        let f = r.frames()[i].clone();
        frames.push(json!({
            "stamp_ns": f.stamp_ns,
            "jpeg_len": jpeg.len(),
            "jpeg_sha256": format!("{:x}", sha2::Sha256::digest(&jpeg)),
            "odom": {"x": f.odom.x, "y": f.odom.y, "yaw": f.odom.yaw, "linear_x": f.odom.linear_x, "angular_z": f.odom.angular_z},
            "cmd": f.cmd.map(|c| json!({"linear_x": c.linear_x, "angular_z": c.angular_z})),
            "policy": f.policy.as_ref().map(|p| json!({
                "checkpoint_id": p.checkpoint_id,
                "waypoints": p.waypoints,
                "latency_ms": p.latency_ms,
                "intervention": p.intervention,
                "source": p.source.as_u8(),
            })),
        }));
    }
    let doc = json!({
        "meta": r.meta().to_map(),
        "topics": [
            "/camera/image/compressed", "/odom", "/cmd_vel", "/navifleet/policy_step",
            "/tf", "/camera/camera_info", "/navifleet/waypoints",
        ],
        // The camera's frame size, as CameraInfo must state it.
        "width": 160,
        "height": 120,
        "frames": frames,
    });
    std::fs::write(out, serde_json::to_vec_pretty(&doc).unwrap()).unwrap();
}

#[test]
fn python_mcap_ros2_decodes_every_message_of_a_navifleet_episode() {
    if !common::python_ready("python_mcap_ros2_decodes_every_message_of_a_navifleet_episode") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // Small chunks so the file has many of them.
    let cfg = WriterConfig { chunk_ticks: 7, ..WriterConfig::default() };
    let path = common::write_episode(dir.path(), "fleet/robot-7/ep-0001", &common::arc_steps(30, 160, 120), cfg);
    let expected = dir.path().join("expected.json");
    sidecar(&path, &expected);
    let out = common::run_python("read_episode.py", &[path.as_os_str(), expected.as_os_str()]);
    assert!(out.contains("OK 30 frames"), "{out}");
}

#[test]
fn gnm_folders_pickled_by_numpy_are_imported() {
    use navifleet_dataset::import::{GnmImportConfig, import_gnm_dataset};
    if !common::python_ready("gnm_folders_pickled_by_numpy_are_imported") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("recon");
    let names = ["traj_f64_flat", "traj_f32_col", "traj_f64_col_p5", "traj_f32_flat_fortran_p3"];
    for (k, name) in names.iter().enumerate() {
        let folder = data.join(name);
        std::fs::create_dir_all(&folder).unwrap();
        for i in 0..(14 + k) {
            std::fs::write(folder.join(format!("{i}.jpg")), common::synthetic_jpeg(160, 120, i as u32)).unwrap();
        }
    }
    common::run_python("write_gnm.py", &[data.as_os_str()]);
    let expected: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("expected.json")).unwrap()).unwrap();
    let out = dir.path().join("episodes");
    std::fs::create_dir_all(&out).unwrap();
    let imported = import_gnm_dataset(&data, &out, &GnmImportConfig::new("recon", 0.25), None).unwrap();
    assert_eq!(imported.len(), 4);
    for ep in &imported {
        let name = ep.episode_id.rsplit('/').next().unwrap();
        let exp = &expected[name];
        let mut r = EpisodeReader::open(&ep.path).unwrap();
        assert_eq!(r.meta().metric_waypoint_spacing, 0.25);
        assert_eq!(r.meta().source, navifleet_dataset::Source::GnmImport);
        let pos = exp["position"].as_array().unwrap();
        assert_eq!(r.len(), pos.len(), "{name}");
        for (i, f) in r.frames().iter().enumerate() {
            let p = pos[i].as_array().unwrap();
            // serde_json's default float parsing may be 1 ulp off; the values are exact.
            assert!((f.odom.x - p[0].as_f64().unwrap()).abs() < 1e-12, "{name} x[{i}]");
            assert!((f.odom.y - p[1].as_f64().unwrap()).abs() < 1e-12, "{name} y[{i}]");
            let yaw = exp["yaw"][i].as_f64().unwrap();
            assert!((f.odom.yaw - yaw).abs() < 1e-12, "{name} yaw[{i}] {} vs {yaw}", f.odom.yaw);
        }
        // JPEGs are carried byte for byte.
        let src = std::fs::read(data.join(name).join("3.jpg")).unwrap();
        assert_eq!(r.jpeg(3).unwrap(), src);
    }
}

fn expected_pose(t_s: f64) -> (f64, f64, f64) {
    let (r, w) = (2.0, 0.2);
    let a = w * t_s;
    (r * a.sin(), r * (1.0 - a.cos()), a)
}

#[test]
fn ros2_bags_written_by_mcap_ros2_are_imported() {
    use navifleet_dataset::import::{RosbagImportConfig, import_rosbag};
    if !common::python_ready("ros2_bags_written_by_mcap_ros2_are_imported") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let jpeg_file = dir.path().join("frame.jpg");
    std::fs::write(&jpeg_file, common::synthetic_jpeg(160, 120, 5)).unwrap();
    for mode in ["compressed", "rgb8", "bgr8", "mono8"] {
        let bag = dir.path().join(format!("bag_{mode}.mcap"));
        common::run_python("write_rosbag.py", &[bag.as_os_str(), mode.as_ref(), jpeg_file.as_os_str()]);
        let out = dir.path().join(format!("out_{mode}"));
        std::fs::create_dir_all(&out).unwrap();
        let eps = import_rosbag(&bag, &out, &RosbagImportConfig::new(0.12)).unwrap();
        // Camera gap [4 s, 6 s) with max_gap 1 s: ticks 0..=4.75 s, then 6..=10 s.
        let counts: Vec<usize> = eps.iter().map(|e| e.frames).collect();
        assert_eq!(counts, vec![20, 17], "{mode}");
        for (ep, t_start) in eps.iter().zip([0.0, 6.0]) {
            let mut r = EpisodeReader::open(&ep.path).unwrap();
            assert_eq!(r.meta().source, navifleet_dataset::Source::RosbagImport);
            let t0 = 1_700_000_000_000_000_000u64;
            for (i, f) in r.frames().iter().enumerate() {
                let t_s = t_start + i as f64 * 0.25;
                assert_eq!(f.stamp_ns, t0 + (t_s * 1e9).round() as u64, "{mode} stamp {i}");
                let (x, y, yaw) = expected_pose(t_s);
                assert!(
                    (f.odom.x - x).abs() < 1e-3 && (f.odom.y - y).abs() < 1e-3,
                    "{mode} pose {i}: {:?} vs {x},{y}",
                    f.odom
                );
                assert!((f.odom.yaw - yaw).abs() < 1e-9, "{mode} yaw {i}");
                // Commands are logged 5 ms after their tick, so the very first tick has none.
                if t_s > 0.0 {
                    let cmd = f.cmd.expect("cmd_vel imported");
                    assert!((cmd.angular_z - 0.2).abs() < 1e-12);
                } else {
                    assert!(f.cmd.is_none());
                }
            }
            let img = r.rgb(0).unwrap();
            if mode == "compressed" {
                assert_eq!(r.jpeg(0).unwrap(), std::fs::read(&jpeg_file).unwrap());
            } else {
                assert_eq!(img.dimensions(), (64, 48));
                let p = img.get_pixel(10, 10).0;
                let want = if mode == "mono8" { [128, 128, 128] } else { [200, 30, 60] };
                for c in 0..3 {
                    assert!((p[c] as i32 - want[c]).abs() <= 6, "{mode}: {p:?} vs {want:?}");
                }
            }
        }
    }
}
