//! An outside simulator serving both fleet collection and distributed evaluation over the
//! environment protocol (docs/environment-protocol.md), every side its own process on loopback
//! Zenoh:
//!
//! * the repository's Python package (`python -m navifleet_env`, `clients/python/`) serving a
//!   Gymnasium environment written for the tests (`tests-py/gym_corridor.py`: a kinematic robot
//!   in a walled room, a ray-cast camera, a topological-map task), which logs every episode it
//!   ran (task, actions, poses);
//! * `navifleet-worker serve --eval-environment zenoh`, evaluating a signed checkpoint that the
//!   trainer side (in this process: checkpoint server + the trainer's eval scheduler) sends it;
//! * `navifleet-agent run --environment zenoh`, collecting an episode with the desired
//!   checkpoint, recording it and uploading it to the trainer's episode ingest (in this process);
//!   twice, once with velocity commands and once against a second server of the same room that
//!   takes waypoints (`--action waypoint`) and tracks them with its own controller.
//!
//! What each side saw is compared with what the simulator logged: the tasks, the step counts,
//! the poses (the evaluation's trace, the recorded odometry) and the commands (the recorded
//! cmd_vel). A task the simulator refuses comes back as an errored result, not a stuck worker.
//! Skips loudly without python3 + eclipse-zenoh + gymnasium; fails instead with
//! NAVIFLEET_REQUIRE_PY=1 (CI).

#![allow(clippy::unwrap_used, clippy::expect_used)]
// The test holds the cross-test lock for its whole (async) body on purpose.
#![allow(clippy::await_holding_lock)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use burn::tensor::Device;
use navifleet_dataset::EpisodeReader;
use navifleet_policy::PolicyConfig;
use navifleet_policy::checkpoint::{FORMAT_VERSION, PolicySidecar, encode_policy_blob};
use navifleet_protocol::testkit::{self, Loopback};
use navifleet_protocol::transfer::{CheckpointServer, CheckpointStore, ManifestDraft, TrainerKey};
use navifleet_protocol::{
    CheckpointId, Deployment, DesiredPublisher, EvalEpisodeSpec, EvalOracle, FleetDesired, Keys, OutcomeClass, RobotId,
    RolloutId, RolloutStage, SwapPolicy, WireActionStats, WirePrior, ztimeout,
};
use navifleet_tests::{Proc, binary, deployment, python_has, repo_root, spawn_worker_with};
use navifleet_trainer::eval::{EvalRequest, SchedulerConfig, run_evaluations};
use navifleet_trainer::ingest::{EpisodeIngest, IngestConfig, IngestIndex};
use serde_json::Value;

const ENV_ID: &str = "corridor";
/// The same room served with waypoint actions (its own controller tracks them).
const WAYPOINT_ENV_ID: &str = "corridor-wp";
const STEPS: u32 = 6;

/// The Python environment server, ready; SIGTERM on `finish`, SIGKILL on drop.
struct Simulator {
    child: Child,
    log: PathBuf,
}

impl Simulator {
    /// Serves `tests-py/gym_corridor.py` as `env_id`, with `extra` flags.
    fn start(dir: &Path, deployment: &str, endpoint: &str, env_id: &str, extra: &[&str]) -> Simulator {
        let root = repo_root();
        let log = dir.join(format!("episodes-{env_id}.jsonl"));
        let stderr = std::fs::File::create(dir.join(format!("simulator-{env_id}.log"))).unwrap();
        let mut child = Command::new("python3")
            .args(["-m", "navifleet_env", "--env"])
            .arg(format!("{}:make_env", root.join("tests-py/gym_corridor.py").display()))
            .args(["--env-id", env_id, "--deployment", deployment, "--connect", endpoint])
            .args(["--listen", "tcp/127.0.0.1:0", "--image-encoding", "jpeg"])
            .args(extra)
            .arg("--episode-log")
            .arg(&log)
            .env("PYTHONPATH", root.join("clients/python"))
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .expect("python3 starts");
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
        let log_text = || std::fs::read_to_string(dir.join(format!("simulator-{env_id}.log"))).unwrap_or_default();
        assert!(line.starts_with("ready nf/"), "the simulator did not start: {line:?}\n{}", log_text());
        Simulator { child, log }
    }

    /// Stops it (its episode log is complete after a clean exit) and returns the episodes.
    fn finish(mut self) -> Vec<Value> {
        let _ = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
        let status = self.child.wait().unwrap();
        assert!(status.success(), "the simulator exited with {status}");
        let text = std::fs::read_to_string(&self.log).unwrap();
        text.lines().map(|l| serde_json::from_str(l).unwrap()).collect()
    }
}

impl Drop for Simulator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A signed random `small` policy in the trainer's store, served on the hub.
fn publish_checkpoint(dir: &Path, key: &TrainerKey) -> (Arc<CheckpointStore>, CheckpointId) {
    let cfg = PolicyConfig::small();
    let model = cfg.init_model(&Device::flex()).unwrap();
    let side = PolicySidecar {
        format_version: FORMAT_VERSION,
        config: cfg.clone(),
        prior: navifleet_policy::PriorKind::Gaussian,
        has_cvae: false,
        origin: None,
    };
    let blob = encode_policy_blob(&side, &model, None).unwrap();
    let s = cfg.action_stats;
    let draft = ManifestDraft {
        parent: None,
        model_config_json: serde_json::to_string(&cfg).unwrap(),
        action_stats: WireActionStats { min: s.min, max: s.max },
        prior: WirePrior::Gaussian,
        step: 1,
        epoch: 0,
        loader_cursor: Vec::new(),
        eval: None,
        created_at_ms: 1_700_000_000_000,
    };
    let store = Arc::new(CheckpointStore::open(dir.join("trainer-store")).unwrap());
    let id = store.publish(&blob, draft, 1 << 20, key).unwrap().content.id;
    (store, id)
}

fn spec(index: u32, world_seed: u64, task: &str, seed: u64) -> EvalEpisodeSpec {
    EvalEpisodeSpec { index, scene: "hall".into(), world_seed, task: task.into(), seed }
}

fn request(eval: u64, checkpoint: &CheckpointId, oracle: EvalOracle, episodes: Vec<EvalEpisodeSpec>) -> EvalRequest {
    EvalRequest {
        eval,
        checkpoint: checkpoint.clone(),
        prior: WirePrior::Gaussian,
        k: 2,
        num_samples: 2,
        max_steps: STEPS,
        sim_config: String::new(),
        jpeg_quality: 0,
        oracle,
        episodes,
    }
}

/// The logged episode of `task` (scene, world seed, task, seed), exactly one.
fn logged(episodes: &[Value], world_seed: u64, seed: u64) -> &Value {
    let found: Vec<&Value> = episodes
        .iter()
        .filter(|e| e["task"]["world_seed"] == world_seed && e["task"]["seed"] == seed && e["task"]["task"] == "basic")
        .collect();
    assert_eq!(found.len(), 1, "episodes of world {world_seed} seed {seed}: {episodes:#?}");
    found[0]
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_gymnasium_simulator_serves_distributed_evaluation_and_fleet_collection() {
    let test = "a_gymnasium_simulator_serves_distributed_evaluation_and_fleet_collection";
    if !python_has(test, "zenoh, gymnasium, numpy, PIL", "eclipse-zenoh==1.10.2 gymnasium==1.4.0 numpy pillow") {
        return;
    }
    let _guard = navifleet_tests::exclusive();
    navifleet_tests::init_logging();
    let started = Instant::now();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let d = deployment("env");
    let keys = Keys::new(Deployment::new(d.as_str()).unwrap());
    let net = ztimeout!(Loopback::start()).unwrap();
    let key = TrainerKey::from_seed(&[9; 32]);
    let public = dir.join("trainer.pub");
    std::fs::write(&public, format!("{}\n", key.public())).unwrap();
    let (store, checkpoint) = publish_checkpoint(dir, &key);
    let _server = ztimeout!(CheckpointServer::start(&net.hub, keys.clone(), store)).unwrap();
    // Built before anything starts, so no process waits for a build.
    let (worker_bin, agent_bin) = (binary("navifleet-worker"), binary("navifleet-agent"));
    assert!(worker_bin.exists() && agent_bin.exists());

    let sim = Simulator::start(dir, &d, &net.endpoint, ENV_ID, &[]);
    let waypoint_sim = Simulator::start(
        dir,
        &d,
        &net.endpoint,
        WAYPOINT_ENV_ID,
        &["--action", "waypoint", "--env-arg", "action=waypoint"],
    );

    // ---- (a) distributed evaluation on the simulator ------------------------------------------
    std::fs::create_dir_all(dir.join("no-data")).unwrap();
    let eval_flags = [
        "--trusted-key".to_string(),
        public.display().to_string(),
        "--checkpoint-cache".into(),
        dir.join("worker-cache").display().to_string(),
        "--eval-environment".into(),
        "zenoh".into(),
        "--eval-env-id".into(),
        ENV_ID.into(),
        // An evaluation-only worker: no episodes to serve yet (an empty folder, polled).
        "--rescan-ms".into(),
        "60000".into(),
    ];
    let _worker = spawn_worker_with("w1", &d, &net.endpoint, &[dir.join("no-data")], &eval_flags, dir);
    let requests = [
        request(
            1,
            &checkpoint,
            EvalOracle::None,
            vec![spec(0, 1, "basic", 0), spec(1, 2, "basic", 1), spec(2, 1, "flying", 0)],
        ),
        request(2, &checkpoint, EvalOracle::TrueLocalisation, vec![spec(0, 1, "basic", 5)]),
    ];
    let scheduler = SchedulerConfig {
        episodes_per_job: 2,
        episode_deadline: Duration::from_secs(60),
        timeout: Duration::from_secs(120),
    };
    let outcome = testkit::within(
        Duration::from_secs(150),
        "the evaluation on the simulator",
        run_evaluations(&net.hub, &keys, &requests, &scheduler, |_, _| {}),
    )
    .await
    .unwrap();
    assert_eq!(outcome.results.len(), 4);
    assert_eq!(outcome.by_worker.get("w1"), Some(&4));
    let result = |eval: u64, episode: u32| {
        outcome
            .results
            .iter()
            .find(|r| r.eval == eval && r.episode == episode)
            .unwrap_or_else(|| panic!("{eval}/{episode}"))
    };
    // The refused task is an errored result with the simulator's reason.
    let refused = result(1, 2);
    assert_eq!(refused.outcome, OutcomeClass::Error);
    assert!(refused.error.as_deref().unwrap().contains("unknown task 'flying'"), "{refused:?}");

    // ---- (b) fleet collection on the same simulator -------------------------------------------
    let ingest_dir = dir.join("ingest");
    let ingest_cfg = IngestConfig { dir: ingest_dir.clone(), chunk_timeout_ms: 2000, ..IngestConfig::default() };
    let ingest = ztimeout!(EpisodeIngest::start(&net.hub, keys.clone(), ingest_cfg)).unwrap();
    // Two robots: r1 sends velocity commands, r2 waypoints to the room that tracks them itself.
    for (robot, env_id, action) in [("r1", ENV_ID, "velocity"), ("r2", WAYPOINT_ENV_ID, "waypoint")] {
        let robot = RobotId::new(robot).unwrap();
        let desired = ztimeout!(DesiredPublisher::declare(&net.hub, &keys, &robot)).unwrap();
        let want = FleetDesired {
            robot: robot.clone(),
            seq: 1,
            checkpoint: checkpoint.clone(),
            rollout: RolloutId::new("ro1").unwrap(),
            stage: RolloutStage::Canary,
            swap: SwapPolicy::BetweenEpisodes,
        };
        desired.put(&want).await.unwrap();
        let agent_toml = dir.join(format!("agent-{robot}.toml"));
        std::fs::write(
            &agent_toml,
            format!(
                "[agent]\nshutdown_upload_grace_ms = 30000\n[control]\nmax_steps = {STEPS}\nlatency_budget_ms = 30000\n\
                 [sampler]\nk = 2\ncandidates = 2\nradius = 1\n[status]\ninterval_ms = 200\n[upload]\noffer_interval_ms = 200\n\
                 [environment]\nkind = \"zenoh\"\n[environment.zenoh]\naction = \"{action}\"\nscenes = [\"hall\"]\n\
                 world_seeds = [3]\nfirst_seed = 7\nseeds = 1\n"
            ),
        )
        .unwrap();
        let agent_dir = dir.join(format!("robot-{robot}"));
        let mut args: Vec<String> = vec!["run".into(), "--config".into(), agent_toml.display().to_string()];
        for (flag, value) in [
            ("--robot", robot.to_string()),
            ("--trusted-key", public.display().to_string()),
            ("--cache-dir", agent_dir.join("cache").display().to_string()),
            ("--state-file", agent_dir.join("state.json").display().to_string()),
            ("--spool-dir", agent_dir.join("spool").display().to_string()),
            ("--env-id", env_id.to_string()),
            ("--episodes", "1".to_string()),
            ("--deployment", d.clone()),
            ("--connect", net.endpoint.clone()),
            ("--listen", "tcp/127.0.0.1:0".to_string()),
        ] {
            args.extend([flag.to_string(), value]);
        }
        let name = format!("agent-{robot}");
        let mut agent = Proc::spawn(&name, &agent_bin, &args, dir);
        let status = tokio::task::spawn_blocking(move || {
            let status = agent.wait_timeout(Duration::from_secs(150));
            (status, agent)
        })
        .await
        .unwrap();
        let (status, agent) = status;
        let status = status.unwrap_or_else(|| panic!("{name} did not finish:\n{}", agent.log_tail(30)));
        assert!(status.success(), "{name} failed:\n{}", agent.log_tail(30));
        let log = std::fs::read_to_string(dir.join(format!("{name}.log"))).unwrap();
        assert!(log.contains("1 episodes") && log.contains("1 recorded"), "{}", agent.log_tail(10));
    }

    let episodes = sim.finish();
    let waypoint_episodes = waypoint_sim.finish();

    // What the evaluation reported is what the simulator did.
    for (eval, episode, world, seed) in [(1, 0, 1, 0), (1, 1, 2, 1), (2, 0, 1, 5)] {
        let r = result(eval, episode);
        assert_eq!(r.error, None, "{r:?}");
        let e = logged(&episodes, world, seed);
        assert_eq!(e["task"]["scene"], "hall");
        assert_eq!(r.steps as u64, e["steps"].as_u64().unwrap(), "{r:?}\n{e:#}");
        assert!(r.steps >= 1 && r.steps <= STEPS);
        let poses = e["poses"].as_array().unwrap();
        assert_eq!(r.trace.len(), poses.len(), "one trace point per pose");
        for (t, p) in r.trace.iter().zip(poses) {
            assert_eq!((t[0], t[1]), (f(&p[0]) as f32, f(&p[1]) as f32));
        }
        let driven: f64 = poses.windows(2).map(|w| (f(&w[1][0]) - f(&w[0][0])).hypot(f(&w[1][1]) - f(&w[0][1]))).sum();
        assert!((f64::from(r.path_length_m) - driven).abs() < 1e-4, "{} vs {driven}", r.path_length_m);
        assert_eq!(r.success, e["success"] == true);
        assert_eq!(r.termination, e["done"].as_str().unwrap_or("step_cap"), "{r:?}");
        for a in e["actions"].as_array().unwrap() {
            assert_eq!(a[0], "velocity");
            assert!(f(&a[1]) >= 0.0 && f(&a[1]) <= 0.3 + 1e-9 && f(&a[2]).abs() <= 0.4 + 1e-9, "{a}");
        }
    }
    // The map carries node positions: the localisation is measured, and the oracle is exact.
    assert!(result(1, 0).localization.ticks >= 1);
    let oracle = result(2, 0);
    assert!(oracle.localization.ticks >= 1 && oracle.localization.max_abs_nodes == 0, "{oracle:?}");

    // The agent's episode: uploaded, ingested, and recorded exactly as the simulator ran it.
    testkit::within(Duration::from_secs(30), "the agents' episodes are ingested", async {
        while IngestIndex::load(&ingest_dir).unwrap().len() < 2 {
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    })
    .await;
    let index = IngestIndex::load(&ingest_dir).unwrap();
    assert_eq!(index.len(), 2);
    let of = |robot: &str| {
        let robot = RobotId::new(robot).unwrap();
        let entry = index.iter().find(|e| e.robot == robot).unwrap_or_else(|| panic!("no episode of {robot}"));
        assert_eq!(entry.checkpoint.as_ref(), Some(&checkpoint));
        EpisodeReader::open(&entry.path).unwrap()
    };
    let e = logged(&episodes, 3, 7);
    let reader = of("r1");
    let meta = reader.meta();
    assert_eq!(meta.world_id.as_deref(), Some("room-hall-w3-basic"));
    assert_eq!(meta.extra.get("environment").map(String::as_str), Some("zenoh"));
    assert_eq!(meta.extra.get("env.id").map(String::as_str), Some(ENV_ID));
    assert_eq!(meta.extra.get("env.task_seed").map(String::as_str), Some("7"));
    let frames = reader.frames();
    let (actions, poses) = (e["actions"].as_array().unwrap(), e["poses"].as_array().unwrap());
    assert_eq!(frames.len(), actions.len(), "one recorded tick per simulator step");
    assert_eq!(frames.len() as u32, STEPS);
    for (i, frame) in frames.iter().enumerate() {
        assert_eq!((frame.odom.x, frame.odom.y), (f(&poses[i][0]), f(&poses[i][1])), "tick {i}");
        // The yaw is stored as the odometry's quaternion: equal up to its rounding.
        assert!((frame.odom.yaw - f(&poses[i][2])).abs() < 1e-12, "tick {i}");
        let cmd = frame.cmd.unwrap();
        assert_eq!((cmd.linear_x, cmd.angular_z), (f(&actions[i][1]), f(&actions[i][2])), "tick {i}");
    }
    // The waypoint robot: every tick sent the waypoint the policy followed (one of the recorded
    // chunk's), and the room's own controller drove it.
    let e = logged(&waypoint_episodes, 3, 7);
    let reader = of("r2");
    assert_eq!(reader.meta().extra.get("env.id").map(String::as_str), Some(WAYPOINT_ENV_ID));
    let frames = reader.frames();
    let (actions, poses) = (e["actions"].as_array().unwrap(), e["poses"].as_array().unwrap());
    assert_eq!(frames.len(), actions.len(), "one recorded tick per simulator step");
    assert_eq!(frames.len() as u32, STEPS);
    let mut moved = false;
    for (i, (frame, a)) in frames.iter().zip(actions).enumerate() {
        assert_eq!(a[0], "waypoint", "tick {i}: {a}");
        let sent = [f(&a[1]), f(&a[2])];
        let chunk = &frame.policy.as_ref().unwrap().waypoints;
        assert!(
            chunk.iter().any(|w| (f64::from(w[0]) - sent[0]).abs() < 1e-6 && (f64::from(w[1]) - sent[1]).abs() < 1e-6),
            "tick {i}: sent {sent:?}, not in the followed chunk {chunk:?}"
        );
        assert_eq!((frame.odom.x, frame.odom.y), (f(&poses[i][0]), f(&poses[i][1])), "tick {i}");
        moved |= (f(&poses[i + 1][0]) - f(&poses[i][0])).hypot(f(&poses[i + 1][1]) - f(&poses[i][1])) > 1e-6;
    }
    assert!(moved, "the room's controller never moved the robot on the sent waypoints");
    ztimeout!(ingest.shutdown());
    let elapsed = started.elapsed();
    eprintln!("environment protocol end to end: {elapsed:.1?}");
}
