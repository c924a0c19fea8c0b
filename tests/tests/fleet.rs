//! The fleet end to end, every component a real process on loopback: the control-plane daemon
//! (`navifleet-trainer serve`: checkpoint server, rollout controller, episode ingest), an
//! evaluation worker and three simulated robots (`navifleet-agent`).
//!
//! One test walks the whole flywheel, because every phase needs the state the previous one left:
//!
//! 1. two checkpoints (A, B) are trained and a third (C) is signed by a key no robot trusts;
//! 2. A is rolled out canary → waves to the three robots (the daemon evaluates it on the worker
//!    for the gate) and every robot ends up running it;
//! 3. B is rolled out with a gate it fails: the canary is rolled back to A, and the other two
//!    robots never receive B;
//! 4. C is pinned on the whole group: every robot refuses it and keeps driving with A;
//! 5. one robot is SIGKILLed mid-episode and restarted: its cut-off recording is recovered from
//!    the spool and ingested exactly once;
//! 6. the robots stop, their episodes are all ingested, and a fine-tune of A on them publishes a
//!    checkpoint whose manifest names A as its parent.

#![allow(clippy::unwrap_used, clippy::expect_used)]
// The test holds the cross-test lock for its whole (async) body on purpose.
#![allow(clippy::await_holding_lock)]

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use navifleet_dataset::{EpisodeReader, RecordingState};
use navifleet_protocol::transfer::CheckpointStore;
use navifleet_protocol::{CheckpointId, Deployment, FleetStatus, Keys, decode};
use navifleet_tests::{Proc, binary, deployment, episode_groups, free_endpoint};
use navifleet_trainer::ingest::IngestIndex;

const ROBOTS: [&str; 3] = ["r1", "r2", "r3"];

struct Setup {
    dir: PathBuf,
    endpoint: String,
    deployment: String,
    public: PathBuf,
    base: PathBuf,
}

impl Setup {
    fn net(&self) -> Vec<String> {
        vec!["--deployment".into(), self.deployment.clone(), "--connect".into(), self.endpoint.clone()]
    }

    fn logs(&self) -> PathBuf {
        self.dir.join("logs")
    }

    /// Runs a trainer command to completion; (success, its output).
    fn trainer(&self, name: &str, args: &[&str]) -> (bool, String) {
        let args: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        let mut p = Proc::spawn(name, &binary("navifleet-trainer"), &args, &self.logs());
        let status = p.wait_timeout(Duration::from_secs(600)).expect("the trainer command finishes");
        (status.success(), std::fs::read_to_string(self.logs().join(format!("{name}.log"))).unwrap())
    }

    /// Polls `rollout status` until its output contains `want`.
    async fn status_until(&self, name: &str, want: &str, limit: Duration) -> String {
        let start = Instant::now();
        loop {
            let out = self.rollout(name, &["status"]);
            if out.contains(want) {
                return out;
            }
            assert!(start.elapsed() < limit, "`rollout status` never said {want:?}:\n{out}");
            tokio::time::sleep(Duration::from_secs(2)).await;
        }
    }

    /// `rollout ...` against the daemon; panics with its output on failure.
    fn rollout(&self, name: &str, args: &[&str]) -> String {
        let mut a = vec!["rollout"];
        a.extend_from_slice(args);
        let net = self.net();
        a.extend(net.iter().map(String::as_str));
        a.extend(["--listen", "tcp/127.0.0.1:0"]);
        let (ok, out) = self.trainer(name, &a);
        assert!(ok, "rollout {args:?} failed:\n{out}");
        out
    }

    fn agent(&self, robot: &str) -> Proc {
        let data = self.dir.join("robots").join(robot);
        // Debug lines of the checkpoint loader show a download in progress (chunk by chunk).
        let mut args: Vec<String> = vec![
            "--log-level".into(),
            "info,navifleet_agent::loader=debug".into(),
            "run".into(),
            "--config".into(),
            self.dir.join("agent.toml").display().to_string(),
        ];
        for (flag, value) in [
            ("--robot", robot.to_owned()),
            ("--group", "lab".to_owned()),
            ("--trusted-key", self.public.display().to_string()),
            ("--cache-dir", data.join("checkpoints").display().to_string()),
            ("--state-file", data.join("state.json").display().to_string()),
            ("--spool-dir", data.join("spool").display().to_string()),
            ("--listen", "tcp/127.0.0.1:0".to_owned()),
        ] {
            args.extend([flag.to_owned(), value]);
        }
        args.extend(self.net());
        Proc::spawn(robot, &binary("navifleet-agent"), &args, &self.logs())
    }
}

/// Every `FleetStatus` the robots publish, as seen from a session of the test's own.
#[derive(Default)]
struct Statuses {
    latest: HashMap<String, FleetStatus>,
    /// Every checkpoint each robot ever reported active.
    ran: HashMap<String, HashSet<String>>,
}

fn active(s: &FleetStatus) -> Option<String> {
    s.active.as_ref().map(|c| c.to_string())
}

struct Watch {
    statuses: Arc<Mutex<Statuses>>,
    _session: zenoh::Session,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Watch {
    async fn start(endpoint: &str, deployment: &str) -> Watch {
        let net = navifleet_protocol::testkit::loopback_config(vec![endpoint.to_owned()]);
        let session = navifleet_protocol::open_session(&net).await.unwrap();
        let keys = Keys::new(Deployment::new(deployment).unwrap());
        let statuses = Arc::new(Mutex::new(Statuses::default()));
        let sink = statuses.clone();
        let sub = session
            .declare_subscriber(keys.all_status())
            .callback(move |sample| {
                if let Ok(s) = decode::<FleetStatus>(&sample.payload().to_bytes()) {
                    let mut st = sink.lock().unwrap();
                    if let Some(a) = active(&s) {
                        st.ran.entry(s.robot.to_string()).or_default().insert(a);
                    }
                    st.latest.insert(s.robot.to_string(), s);
                }
            })
            .await
            .unwrap();
        Watch { statuses, _session: session, _sub: sub }
    }

    /// Waits until `cond` holds over the latest statuses.
    async fn until(&self, what: &str, limit: Duration, cond: impl Fn(&Statuses) -> bool) {
        let start = Instant::now();
        loop {
            if cond(&self.statuses.lock().unwrap()) {
                return;
            }
            if start.elapsed() > limit {
                let view: Vec<String> = self
                    .statuses
                    .lock()
                    .unwrap()
                    .latest
                    .values()
                    .map(|s| {
                        format!(
                            "{} active={:?} rejected={:?} episodes={} state={:?} msg={}",
                            s.robot,
                            active(s).map(|a| a[..8].to_owned()),
                            s.rejected.as_ref().map(|c| c.to_string()[..8].to_owned()),
                            s.episodes,
                            s.state,
                            s.message
                        )
                    })
                    .collect();
                panic!("timed out waiting for {what}; statuses:\n{}", view.join("\n"));
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
}

fn trainer_config(dir: &Path, base: &Path) -> PathBuf {
    let text = format!(
        r#"[run]
name = "base"
out_dir = "{dir}/runs"

[model]
preset = "small"

[train]
epochs = 1000
max_steps = 4
seed = 3
log_every_steps = 1
state_every_steps = 4
publish_every_steps = 4
publish_every_epochs = 0

[loader]
batch_size = 4
seed = 2

[data]
source = "local"
local = ["{base}"]

[checkpoint]
key = "{dir}/trainer.key"
store = "{dir}/store"
keep_last = 50

[eval]
scenes = ["indoor"]
world_seeds = [1]
tasks = ["basic"]
episodes = 2
k = [2]
num_samples = 2
max_steps = 16
sim_config = "{dir}/sim.toml"
episode_deadline_ms = 120000
timeout_s = 300

[fleet]
episodes_dir = "{dir}/fleet"

[rollout]
tick_ms = 300
min_episodes = 1
stage_timeout_s = 600
"#,
        dir = dir.display(),
        base = base.display()
    );
    let path = dir.join("trainer.toml");
    std::fs::write(&path, text).unwrap();
    path
}

const AGENT_TOML: &str = r#"
[checkpoints]
in_flight = 1
query_timeout_ms = 1000
retry_initial_ms = 500
retry_max_ms = 2000

[control]
latency_budget_ms = 10000
max_steps = 40
max_overrun_fraction = 1.0

[sampler]
k = 2
candidates = 2

[upload]
offer_interval_ms = 500
max_offer_interval_ms = 2000

[status]
interval_ms = 300

[environment.sim]
config_file = "sim.toml"
realtime = false
world_seeds = [1]
seeds = 4

[environment.sim.operator]
enabled = true
"#;

fn last_checkpoint(out: &str) -> String {
    out.lines().find_map(|l| l.strip_prefix("last checkpoint: ")).expect("a checkpoint was published").to_owned()
}

fn partial_size(spool: &Path) -> u64 {
    std::fs::read_dir(spool)
        .map(|d| {
            d.flatten()
                .filter(|e| e.file_name().to_string_lossy().ends_with(".mcap.partial"))
                .filter_map(|e| e.metadata().ok())
                .map(|m| m.len())
                .max()
                .unwrap_or(0)
        })
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rollouts_gates_refusals_crash_recovery_and_the_finetune_flywheel() {
    let _guard = navifleet_tests::exclusive();
    navifleet_tests::init_logging();
    let dirs = episode_groups(2, 4);
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_path_buf();
    std::fs::create_dir_all(dir.join("logs")).unwrap();
    std::fs::create_dir_all(dir.join("fleet")).unwrap();
    std::fs::write(
        dir.join("sim.toml"),
        "[tasks]\nroute_length_m = [3.0, 5.0]\n\n[camera]\nwidth = 160\nheight = 120\n",
    )
    .unwrap();
    std::fs::write(dir.join("agent.toml"), AGENT_TOML).unwrap();
    let key = dir.join("trainer.key");
    let rogue = dir.join("rogue.key");
    for k in [&key, &rogue] {
        assert!(Command::new(binary("navifleet-trainer")).args(["keygen", "--out"]).arg(k).status().unwrap().success());
    }
    let config = trainer_config(&dir, &dirs[0]);
    let s = Setup {
        endpoint: free_endpoint(),
        deployment: deployment("fleet"),
        public: key.with_extension("pub"),
        base: dirs[0].clone(),
        dir: dir.clone(),
    };
    let cfg = config.display().to_string();

    // 1. Checkpoints A and B (our key) and C (a key the robots do not trust).
    let offline = ["--listen", "tcp/127.0.0.1:0", "--no-connect"];
    let train = |name: &str, extra: &[&str]| {
        let mut a = vec!["train", "--config", &cfg, "--name", name];
        a.extend_from_slice(extra);
        a.extend_from_slice(&offline);
        let (ok, out) = s.trainer(&format!("train-{name}"), &a);
        assert!(ok, "{out}");
        last_checkpoint(&out)
    };
    let a = train("a", &[]);
    let b = train("b", &["--max-steps", "8"]);
    let c = train("c", &["--max-steps", "6", "--key", &rogue.display().to_string()]);
    // D: to be damaged in the store. E: published in 4 KiB chunks, so its download takes long
    // enough to be cut in the middle.
    let d = train("d", &["--max-steps", "10"]);
    let small_chunks = dir.join("small-chunks.toml");
    let text = std::fs::read_to_string(&config).unwrap().replace("keep_last = 50", "keep_last = 50\nchunk_size = 4096");
    std::fs::write(&small_chunks, text).unwrap();
    let e = {
        let sc = small_chunks.display().to_string();
        let mut a = vec!["train", "--config", &sc, "--name", "e", "--max-steps", "12"];
        a.extend_from_slice(&offline);
        let (ok, out) = s.trainer("train-e", &a);
        assert!(ok, "{out}");
        last_checkpoint(&out)
    };
    let ids: HashSet<&String> = [&a, &b, &c, &d, &e].into_iter().collect();
    assert_eq!(ids.len(), 5, "five different checkpoints");
    // Tamper with D's manifest on the daemon's disk: claim another step, keep the signature. The
    // daemon still serves it (it checks a manifest's form, not its signer); robots must refuse it.
    let store = CheckpointStore::open(dir.join("store")).unwrap();
    let mut forged = store.manifest(&CheckpointId::new(d.as_str()).unwrap()).unwrap();
    forged.content.step += 1000;
    std::fs::write(dir.join("store").join(&d).join("manifest.bin"), navifleet_protocol::encode(&forged).unwrap())
        .unwrap();
    drop(store);

    // The daemon, an evaluation worker, three robots.
    let mut daemon = Proc::spawn(
        "serve",
        &binary("navifleet-trainer"),
        &[
            "serve".into(),
            "--config".into(),
            cfg.clone(),
            "--deployment".into(),
            s.deployment.clone(),
            "--listen".into(),
            s.endpoint.clone(),
            "--no-connect".into(),
        ],
        &s.logs(),
    );
    std::thread::sleep(Duration::from_millis(500));
    let worker_cache = dir.join("worker-cache").display().to_string();
    let _worker = navifleet_tests::spawn_worker_with(
        "w1",
        &s.deployment,
        &s.endpoint,
        std::slice::from_ref(&s.base),
        &["--trusted-key".into(), s.public.display().to_string(), "--checkpoint-cache".into(), worker_cache],
        &s.logs(),
    );
    let watch = Watch::start(&s.endpoint, &s.deployment).await;
    let mut agents: HashMap<&str, Proc> = ROBOTS.iter().map(|r| (*r, s.agent(r))).collect();
    watch
        .until("three robots online", Duration::from_secs(120), |st| ROBOTS.iter().all(|r| st.latest.contains_key(*r)))
        .await;

    // 2. A, canary then waves, to every robot; the daemon evaluates A on the worker for the gate.
    let out = s.rollout(
        "rollout-a",
        &[
            "start",
            &a,
            "--group",
            "lab",
            "--canary",
            "1",
            "--waves",
            "50,100",
            "--gate",
            "success>=0",
            "--min-episodes",
            "1",
        ],
    );
    assert!(out.contains("started") || out.contains("rollout"), "{out}");
    watch
        .until("every robot runs A", Duration::from_secs(400), |st| {
            ROBOTS.iter().all(|r| st.latest.get(*r).and_then(active).as_deref() == Some(a.as_str()))
        })
        .await;
    s.status_until("status-a", "group lab: completed", Duration::from_secs(300)).await;
    let manifest = CheckpointStore::open(dir.join("store")).unwrap().manifest(&CheckpointId::new(a.as_str()).unwrap());
    assert!(manifest.unwrap().content.eval.is_some(), "the daemon evaluated A on the worker for the gate");

    // 3. B with a gate it cannot pass: the canary gets it and is rolled back; nobody else ever does.
    let _ = s.rollout(
        "rollout-b",
        &[
            "start",
            &b,
            "--group",
            "lab",
            "--canary",
            "1",
            "--waves",
            "100",
            "--gate",
            "success>=0.99",
            "--min-episodes",
            "1",
        ],
    );
    let out = s.status_until("status-b", "group lab: rolled back", Duration::from_secs(400)).await;
    assert!(out.contains(&b), "{out}");
    watch
        .until("every robot back on A", Duration::from_secs(200), |st| {
            ROBOTS.iter().all(|r| st.latest.get(*r).and_then(active).as_deref() == Some(a.as_str()))
        })
        .await;
    {
        let st = watch.statuses.lock().unwrap();
        let got_b: Vec<&String> = st.ran.iter().filter(|(_, ran)| ran.contains(&b)).map(|(r, _)| r).collect();
        assert!(got_b.len() <= 1, "B reached more than the canary: {got_b:?}");
    }

    // 4. C (signed by a key no robot trusts) pinned on the whole group: every robot refuses it.
    let _ = s.rollout("pin-c", &["pin", "group:lab", &c]);
    watch
        .until("every robot refused C", Duration::from_secs(200), |st| {
            ROBOTS.iter().all(|r| {
                st.latest.get(*r).is_some_and(|x| {
                    x.rejected.as_ref().map(|c| c.to_string()).as_deref() == Some(c.as_str())
                        && active(x).as_deref() == Some(a.as_str())
                })
            })
        })
        .await;
    assert!(watch.statuses.lock().unwrap().ran.values().all(|ran| !ran.contains(&c)), "nobody ran C");
    let _ = s.rollout("unpin-c", &["unpin", "group:lab"]);

    // ... and D, whose manifest no longer matches its signature: refused by every robot too.
    let _ = s.rollout("pin-d", &["pin", "group:lab", &d]);
    watch
        .until("every robot refused the forged D", Duration::from_secs(200), |st| {
            ROBOTS.iter().all(|r| {
                st.latest.get(*r).is_some_and(|x| {
                    x.rejected.as_ref().map(|c| c.to_string()).as_deref() == Some(d.as_str())
                        && active(x).as_deref() == Some(a.as_str())
                })
            })
        })
        .await;
    assert!(watch.statuses.lock().unwrap().ran.values().all(|ran| !ran.contains(&d)), "nobody ran D");
    let _ = s.rollout("unpin-d", &["unpin", "group:lab"]);

    // 4b. The network cut mid-download: r1 is told to run E; once chunks are arriving the daemon
    // (its only holder, and the hub r1 reaches everything through) is frozen for 12 s. r1 keeps
    // driving (it records episodes), then the download resumes and E is verified and swapped in.
    let log1 = s.logs().join("r1.log");
    let fetching = |log: &Path| {
        std::fs::read_to_string(log)
            .unwrap_or_default()
            .lines()
            .any(|l| l.contains("fetching checkpoint") && l.contains(&e[..16]) && !l.contains("done=0 "))
    };
    let _ = s.rollout("pin-e", &["pin", "robot:r1", &e]);
    let start = Instant::now();
    while !fetching(&log1) {
        assert!(start.elapsed() < Duration::from_secs(120), "r1 never started fetching E");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    daemon.signal("STOP");
    let episodes = |r: &str| {
        std::fs::read_dir(dir.join("robots").join(r).join("spool"))
            .map(|d| d.flatten().filter(|f| f.file_name().to_string_lossy().ends_with(".mcap")).count())
            .unwrap_or(0)
    };
    let before = episodes("r1");
    tokio::time::sleep(Duration::from_secs(12)).await;
    let during = episodes("r1");
    daemon.signal("CONT");
    assert!(during > before, "r1 kept driving and recording while cut off ({before} → {during} episodes)");
    watch
        .until("r1 runs E after the cut", Duration::from_secs(200), |st| {
            st.latest.get("r1").and_then(active).as_deref() == Some(e.as_str())
        })
        .await;
    let verified = std::fs::read_to_string(&log1)
        .unwrap()
        .lines()
        .find(|l| l.contains("checkpoint verified") && l.contains(&e[..16]))
        .expect("r1 verified E")
        .to_owned();
    assert!(!verified.contains("reused=0"), "the download resumed from the chunks it had: {verified}");

    // 5. r3 SIGKILLed in the middle of a recording (a chunk of it already on disk), restarted.
    let spool3 = dir.join("robots/r3/spool");
    let start = Instant::now();
    while partial_size(&spool3) < 60_000 {
        assert!(start.elapsed() < Duration::from_secs(300), "r3 never got far into a recording");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    agents.get_mut("r3").unwrap().kill();
    agents.insert("r3", s.agent("r3"));

    // 6. Let the robots drive a little longer, stop them (SIGTERM: the current episode is kept as
    // interrupted and the spool drained), then check the ingest.
    tokio::time::sleep(Duration::from_secs(10)).await;
    for (_, p) in agents.iter() {
        p.signal("TERM");
    }
    for (name, p) in agents.iter_mut() {
        let status = p.wait_timeout(Duration::from_secs(60)).unwrap_or_else(|| panic!("{name} did not stop"));
        assert!(status.success(), "{name}: {status}\n{}", p.log_tail(20));
    }
    for r in ROBOTS {
        let spool = dir.join("robots").join(r).join("spool");
        let left: Vec<_> = std::fs::read_dir(&spool)
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().ends_with(".mcap"))
            .map(|e| e.file_name())
            .collect();
        assert!(left.is_empty(), "{r} still holds {left:?}");
    }
    let index = IngestIndex::load(&dir.join("fleet")).unwrap();
    let ids: HashSet<String> = index.iter().map(|e| format!("{}/{}", e.robot, e.episode)).collect();
    assert_eq!(ids.len(), index.len(), "an episode was ingested twice");
    for r in ROBOTS {
        assert!(index.iter().any(|e| e.robot.as_str() == r), "nothing from {r}");
    }
    let recovered = index
        .iter()
        .filter(|e| e.robot.as_str() == "r3")
        .filter(|e| EpisodeReader::open(&e.path).is_ok_and(|rd| rd.meta().state == RecordingState::Recovered))
        .count();
    assert_eq!(recovered, 1, "r3's cut-off recording was recovered and ingested once");
    for e in &index {
        assert_eq!(navifleet_dataset::file_sha256(&e.path).unwrap(), e.sha256, "stored bytes verified");
    }

    // 7. Fine-tune A on the fleet's episodes mixed with the base data.
    let ft = s.trainer(
        "finetune",
        &[
            "finetune",
            "--config",
            &cfg,
            "--name",
            "ft",
            "--from",
            &a[..16],
            "--select",
            "all",
            "--mix",
            "fleet=0.3,base=0.7",
            "--listen",
            "tcp/127.0.0.1:0",
            "--no-connect",
        ],
    );
    assert!(ft.0, "{}", ft.1);
    assert!(ft.1.contains(&format!("fine-tune of {a} on {n} of {n} fleet episodes", n = index.len())), "{}", ft.1);
    let child = CheckpointId::new(last_checkpoint(&ft.1).as_str()).unwrap();
    let m = CheckpointStore::open(dir.join("store")).unwrap().manifest(&child).unwrap();
    assert_eq!(m.content.parent.as_ref().map(|p| p.to_string()), Some(a.clone()), "lineage");
    let fleet_line = ft.1.lines().find(|l| l.contains("fine-tune mix") && l.contains("group=fleet")).unwrap();
    assert!(!fleet_line.contains("available=0"), "the fine-tune trained on fleet samples: {fleet_line}");

    daemon.signal("TERM");
    let status = daemon.wait_timeout(Duration::from_secs(30)).expect("the daemon stops");
    assert!(status.success(), "{}", daemon.log_tail(20));
    let log = std::fs::read_to_string(dir.join("logs/serve.log")).unwrap();
    assert!(log.contains(&format!("ingest: {} episodes stored", index.len())), "{}", daemon.log_tail(10));
}
