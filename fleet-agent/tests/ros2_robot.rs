//! The agent on a ROS 2 robot, over rmw_zenoh's wire format, against an independent
//! implementation: `tests-py/ros2_robot.py`, an emulated robot written from rmw_zenoh's
//! sources with eclipse-zenoh, rosbags (CDR, RIHS01), xxhash (GIDs) and Pillow (JPEG), in its
//! own process. It serves as the robot's router, publishes camera and odometry with rmw_zenoh
//! keys, attachments and liveliness tokens, drives a kinematic base from the agent's
//! `cmd_vel`, and runs scripted teleop, e-stop and camera-dropout phases; it checks every key,
//! hash, attachment and token it receives and what the base was told in each phase.
//!
//! On the trainer side, in-process over loopback Zenoh: the signed checkpoint the robot pulls,
//! the rollout controller's desired checkpoint, and the episode ingest that the robot's
//! recording is uploaded to. Skips loudly without the Python packages; fails instead with
//! NAVIFLEET_REQUIRE_PY=1 (CI).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod agent_common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use agent_common::*;
use navifleet_agent::agent::{AgentParts, run};
use navifleet_agent::config::{AgentConfig, EnvironmentKind};
use navifleet_agent::ros2env::Ros2Environment;
use navifleet_agent::ros2env::sensors::CameraMessage;
use navifleet_agent::spool::{Spool, SpoolConfig};
use navifleet_agent::upload::{UploadConfig, Uploader};
use navifleet_dataset::{ControlSource, EpisodeReader};
use navifleet_protocol::testkit::{self, Loopback};
use navifleet_protocol::transfer::{CheckpointServer, CheckpointStore, TrainerKey};
use navifleet_protocol::{
    Deployment, DesiredPublisher, FleetDesired, Keys, RolloutId, RolloutStage, SwapPolicy, ztimeout,
};
use navifleet_trainer::ingest::{EpisodeIngest, IngestConfig, IngestIndex};
use serde_json::Value;

const WAIT: Duration = Duration::from_secs(180);

fn keys() -> Keys {
    Keys::new(Deployment::new("ros2-test").unwrap())
}

fn python_ready(test: &str) -> bool {
    navifleet_protocol::testkit::python_has(
        test,
        "zenoh, rosbags, xxhash, PIL, numpy",
        "eclipse-zenoh==1.10.2 rosbags==0.11.9 xxhash pillow numpy",
    )
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// The emulated robot, started and ready.
struct Robot {
    child: Child,
    report: PathBuf,
}

impl Robot {
    fn start(dir: &Path, endpoint: &str, camera: &str, phases: &[&str]) -> Robot {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests-py/ros2_robot.py");
        let report = dir.join(format!("robot-{camera}.json"));
        let mut args: Vec<String> = vec![
            script.display().to_string(),
            "--listen".into(),
            endpoint.into(),
            "--namespace".into(),
            "/robot1".into(),
            "--camera".into(),
            camera.into(),
            "--control-hz".into(),
            "4".into(),
            "--report".into(),
            report.display().to_string(),
        ];
        args.extend(phases.iter().map(|s| s.to_string()));
        let log = std::fs::File::create(dir.join(format!("robot-{camera}.log"))).unwrap();
        let mut child =
            Command::new("python3").args(&args).stdout(Stdio::piped()).stderr(log).spawn().expect("python3 starts");
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
        assert!(line.starts_with("ready"), "the emulated robot did not start: {line:?} (see {})", dir.display());
        Robot { child, report }
    }

    /// SIGTERM, then its report.
    fn finish(mut self) -> Value {
        let _ = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
        let status = self.child.wait().unwrap();
        let report: Value = serde_json::from_str(&std::fs::read_to_string(&self.report).unwrap()).unwrap();
        assert!(status.success() && report["ok"] == true, "the emulated robot found problems: {report:#}");
        report
    }
}

impl Drop for Robot {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A map of 64 nodes (64x48) in NoMaD's folder layout: with a localisation radius of 1 the
/// goal is out of reach within the episode's 60 ticks, so the episode spans every phase.
fn topomap(dir: &Path) -> PathBuf {
    let map = dir.join("topomaps").join("corridor");
    std::fs::create_dir_all(&map).unwrap();
    for i in 0..64u8 {
        let img =
            image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([(x as u8).wrapping_mul(i + 1), y as u8 * 5, 4 * i]));
        img.save(map.join(format!("{i}.png"))).unwrap();
    }
    map
}

/// The trainer side: a signed checkpoint served, and desired for the robot.
struct TrainerSide {
    net: Loopback,
    trainer: TrainerKey,
    checkpoint: navifleet_protocol::CheckpointId,
    _server: CheckpointServer,
    _desired: DesiredPublisher,
}

impl TrainerSide {
    async fn start(dir: &Path) -> TrainerSide {
        let trainer = TrainerKey::from_seed(&[5; 32]);
        let net = ztimeout!(Loopback::start()).unwrap();
        let store = Arc::new(CheckpointStore::open(dir.join("trainer")).unwrap());
        let server = ztimeout!(CheckpointServer::start(&net.hub, keys(), store.clone())).unwrap();
        let checkpoint = store.publish(&small_blob(), draft(1), 256 << 10, &trainer).unwrap().content.id;
        let desired = ztimeout!(DesiredPublisher::declare(&net.hub, &keys(), &robot())).unwrap();
        let d = FleetDesired {
            robot: robot(),
            seq: 1,
            checkpoint: checkpoint.clone(),
            rollout: RolloutId::new("ro1").unwrap(),
            stage: RolloutStage::Canary,
            swap: SwapPolicy::BetweenEpisodes,
        };
        desired.put(&d).await.unwrap();
        TrainerSide { net, trainer, checkpoint, _server: server, _desired: desired }
    }
}

/// The agent's configuration for the emulated robot at `endpoint`.
fn agent_config(dir: &Path, t: &TrainerSide, endpoint: &str, camera: CameraMessage, ticks: u32) -> AgentConfig {
    let mut cfg = test_config(&dir.join("agent"));
    cfg.checkpoints.trusted_keys_hex = vec![t.trainer.public().to_string()];
    cfg.control.max_steps = ticks;
    cfg.sampler.radius = 1;
    cfg.environment.kind = EnvironmentKind::Ros2;
    let r = &mut cfg.environment.ros2;
    r.router = endpoint.to_string();
    r.namespace = "/robot1".into();
    r.camera_message = camera;
    if camera == CameraMessage::Raw {
        r.camera_topic = "camera/image_raw".into();
    }
    r.topomap = topomap(dir);
    r.site = "lab-3".into();
    r.max_v = 0.3;
    cfg.validate().unwrap();
    cfg
}

/// The ROS 2 environment of `cfg`, captured (built off the async threads: it blocks).
async fn environment(cfg: &AgentConfig) -> Capture<Ros2Environment> {
    let env_cfg = cfg.environment.ros2.clone();
    let rate = cfg.control.rate_hz;
    Capture::new(tokio::task::spawn_blocking(move || Ros2Environment::new(&env_cfg, rate)).await.unwrap().unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_agent_drives_a_ros2_robot_stops_safely_and_its_episode_is_ingested() {
    if !python_ready("the_agent_drives_a_ros2_robot_stops_safely_and_its_episode_is_ingested") {
        return;
    }
    init_logs();
    let dir = tempfile::tempdir().unwrap();
    let t = TrainerSide::start(dir.path()).await;
    let (net, checkpoint) = (&t.net, t.checkpoint.clone());
    let ingest_dir = dir.path().join("ingest");
    let ingest_cfg = IngestConfig { dir: ingest_dir.clone(), chunk_timeout_ms: 2000, ..IngestConfig::default() };
    let ingest = ztimeout!(EpisodeIngest::start(&net.hub, keys(), ingest_cfg)).unwrap();

    // Phases, seconds after the agent's first cmd_vel: teleop 2–4, e-stop 5–6.5, camera
    // dropout 8–10; the episode is 60 ticks at 4 Hz.
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let base = Robot::start(
        dir.path(),
        &endpoint,
        "compressed",
        &[
            "--teleop-at",
            "2",
            "--teleop-for",
            "2",
            "--teleop-v",
            "0.1",
            "--teleop-w",
            "0.2",
            "--estop-at",
            "5",
            "--estop-for",
            "1.5",
            "--camera-stop-at",
            "8",
            "--camera-stop-for",
            "2",
        ],
    );

    let cfg = agent_config(dir.path(), &t, &endpoint, CameraMessage::Compressed, 60);
    let env = environment(&cfg).await;
    let seen = env.seen.clone();
    let ends = env.ends.clone();

    let spool = Spool::open(&cfg.spool.dir, SpoolConfig::default()).unwrap();
    let session = ztimeout!(net.join()).unwrap();
    let upload = UploadConfig { offer_interval_ms: 200, max_offer_interval_ms: 1000, ..UploadConfig::default() };
    let uploader = ztimeout!(Uploader::start(&session, keys(), robot(), spool.clone(), upload)).unwrap();
    let parts = AgentParts {
        config: cfg.clone(),
        keys: keys(),
        session: session.clone(),
        environment: Box::new(env),
        spool: Some(spool.clone()),
        max_episodes: 1,
    };
    let report = testkit::within(WAIT, "one episode on the ROS 2 robot", run(parts, std::future::pending::<()>()))
        .await
        .unwrap();
    assert_eq!(*ends.lock().unwrap(), [navifleet_agent::environment::EndReason::StepCap]);
    assert_eq!((report.control.episodes, report.active.as_ref()), (1, Some(&checkpoint)));

    // The robot saw a well-formed rmw_zenoh node, and a base that stopped when it had to.
    let robot_report = base.finish();
    let checks = &robot_report["checks"];
    for check in ["estop_zero", "camera_stop_zero", "teleop_match", "gid_matches_token", "node_token"] {
        assert!(checks[check].as_u64().unwrap_or(0) >= 1, "{check}: {robot_report:#}");
    }

    // What the agent recorded: teleop ticks as operator interventions, safety stops as zeros.
    let seen = seen.lock().unwrap().clone();
    assert_eq!(seen.len(), 60);
    let teleop: Vec<_> = seen.iter().filter(|s| s.applied.source == ControlSource::Operator).collect();
    assert!(teleop.len() >= 4, "{} teleop ticks", teleop.len());
    assert!(teleop.iter().all(|s| s.applied.command.v <= 0.1 + 1e-9), "teleop is rate limited, never faster");
    let stopped = seen.iter().filter(|s| s.applied.command.v == 0.0 && s.applied.command.w == 0.0).count();
    assert!(stopped >= 8, "e-stop and camera dropout stop the robot: {stopped} zero ticks");
    assert!(seen.iter().all(|s| s.applied.command.v.abs() <= 0.3 + 1e-9));

    // Uploaded and ingested like a simulated episode.
    testkit::within(WAIT, "the episode is acknowledged", async {
        while !spool.pending().is_empty() {
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    })
    .await;
    let index = IngestIndex::load(&ingest_dir).unwrap();
    assert_eq!(index.len(), 1);
    let e = index.first().unwrap();
    assert_eq!((e.robot.clone(), e.checkpoint.clone(), e.success), (robot(), Some(checkpoint.clone()), false));
    // Interventions count takeovers: runs of operator ticks.
    let takeovers = seen
        .windows(2)
        .filter(|w| w[1].applied.source == ControlSource::Operator && w[0].applied.source != ControlSource::Operator)
        .count()
        + usize::from(seen[0].applied.source == ControlSource::Operator);
    assert!(takeovers >= 1);
    assert_eq!(e.interventions as usize, takeovers);
    let reader = EpisodeReader::open(&e.path).unwrap();
    let meta = reader.meta();
    assert_eq!(meta.world_id.as_deref(), Some("corridor"));
    assert_eq!(meta.extra.get("map.world_id").map(String::as_str), Some("lab-3"));
    assert_eq!(meta.extra.get("environment").map(String::as_str), Some("ros2"));
    assert_eq!(meta.extra.get("teleop_ticks"), Some(&teleop.len().to_string()));
    let frames = reader.frames();
    assert_eq!(frames.len(), 60);
    assert_eq!(frames.iter().filter(|f| f.policy.as_ref().is_some_and(|p| p.intervention)).count(), teleop.len());
    ztimeout!(uploader.shutdown());
    ztimeout!(ingest.shutdown());
}

/// Raw `sensor_msgs/msg/Image` cameras (bgr8 here; rgb8 and mono8 take the same path) drive
/// the agent too, and the robot still sees a well-formed node.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_raw_bgr8_camera_drives_the_agent() {
    if !python_ready("a_raw_bgr8_camera_drives_the_agent") {
        return;
    }
    init_logs();
    let dir = tempfile::tempdir().unwrap();
    let t = TrainerSide::start(dir.path()).await;
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let base = Robot::start(dir.path(), &endpoint, "bgr8", &[]);
    let cfg = agent_config(dir.path(), &t, &endpoint, CameraMessage::Raw, 12);
    let env = environment(&cfg).await;
    let seen = env.seen.clone();
    let session = ztimeout!(t.net.join()).unwrap();
    let parts =
        AgentParts { config: cfg, keys: keys(), session, environment: Box::new(env), spool: None, max_episodes: 1 };
    let report = testkit::within(WAIT, "one episode", run(parts, std::future::pending::<()>())).await.unwrap();
    assert_eq!((report.control.episodes, report.control.ticks), (1, 12));
    let report = base.finish();
    assert!(report["cmd_vel_samples"].as_u64().unwrap() >= 12, "{report:#}");
    assert!(seen.lock().unwrap().iter().all(|s| s.applied.source == ControlSource::Policy));
}

/// `navifleet-agent topomap record` saves a map from the robot's camera that `load` (and so
/// the agent) accepts: nodes every 0.4 s here, the emulated robot standing still.
#[test]
fn topomap_record_saves_a_map_the_agent_loads() {
    if !python_ready("topomap_record_saves_a_map_the_agent_loads") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let base = Robot::start(dir.path(), &endpoint, "rgb8", &[]);
    let out = dir.path().join("maps").join("hall");
    let config = dir.path().join("agent.toml");
    std::fs::write(&config, "[environment.ros2]\ncamera_topic = \"camera/image_raw\"\ncamera_message = \"raw\"\n")
        .unwrap();
    let run = |out: &Path| {
        Command::new(env!("CARGO_BIN_EXE_navifleet-agent"))
            .args(["topomap", "record", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(out)
            .args(["--every-m", "0", "--every-s", "0.4", "--duration-s", "3", "--ros-router", &endpoint])
            .args(["--ros-namespace", "/robot1", "--ros-domain-id", "0"])
            .env("NAVIFLEET_AGENT_ENVIRONMENT", "sim")
            .output()
            .unwrap()
    };
    let done = run(&out);
    let stdout = String::from_utf8_lossy(&done.stdout);
    assert!(done.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&done.stderr));
    let map = navifleet_agent::ros2env::topomap::load(&out, 1 << 20).unwrap();
    assert!((4..=9).contains(&map.nodes.len()), "{} nodes: {stdout}", map.nodes.len());
    assert_eq!((map.width, map.height), (160, 120));
    assert!(stdout.contains(&format!("{} nodes saved", map.nodes.len())), "{stdout}");
    assert!(std::fs::read_dir(&out).unwrap().all(|e| !e.unwrap().file_name().to_string_lossy().ends_with(".partial")));
    // An existing map is never overwritten.
    let again = run(&out);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("already holds a map"));
    drop(base);
}
