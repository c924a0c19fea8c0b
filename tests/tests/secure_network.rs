//! The network security of issue 7, proven with real processes: `navifleet-ops pki` and
//! `zenoh-config` make the CA, the certificates and the configs of an inventory; a real `zenohd`
//! runs the generated site-router config (TLS only, mTLS, access control) and a second `zenohd`
//! the generated robot-router config of r2. Then:
//!
//! * **Legitimate flows**, every process a real binary in client mode over TLS with its own
//!   certificate: a worker serves shards and evaluations; the trainer trains a tiny run on the
//!   worker's shards *through the router* and publishes a signed checkpoint; the rollout daemon
//!   (`trainer serve`) starts; robot r1's agent connects directly as a TLS client with r1's
//!   certificate, robot r2's agent over loopback TCP to r2's local router, which carries it to
//!   the site router with r2's certificate; the operator (`rollout start` with its certificate)
//!   rolls the checkpoint out canary → waves with a gate the daemon evaluates on the worker;
//!   both robots end up running it, their episodes are uploaded and ingested, and `rollout
//!   status` answers the operator.
//! * **Denied**: no client certificate, a certificate of another CA, plain TCP: no session. r1
//!   forging r2's status and episode offer: not delivered to a trainer subscriber, while r1's own
//!   are (positive control, sent after the forgeries on the same link). r1 following or querying
//!   r2's desired state: nothing, while r2 gets it live and from history. A worker announcing on
//!   `ckpt/latest`: not delivered, while the trainer's announcement is.
//!
//! The zenohd binary: `NAVIFLEET_ZENOHD`, else `target/zenohd-1.10.2/bin/zenohd`, else `zenohd`
//! on PATH (`ops/install-zenohd.sh` installs it).

#![allow(clippy::unwrap_used, clippy::expect_used)]
// The test holds the cross-test lock for its whole (async) body on purpose.
#![allow(clippy::await_holding_lock)]

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use navifleet_protocol::transfer::CheckpointStore;
use navifleet_protocol::{
    CheckpointId, Deployment, DesiredPublisher, FleetDesired, FleetStatus, Keys, Mode, NetworkConfig, RobotId,
    RolloutId, RolloutStage, SwapPolicy, decode, watch_desired,
};
use navifleet_tests::{Proc, binary, deployment, episode_groups};
use navifleet_trainer::ingest::IngestIndex;
use zenoh::query::ReplyKeyExpr;

/// The zenohd to run (see the module docs); panics with what to do when there is none.
fn zenohd() -> PathBuf {
    if let Some(p) = std::env::var_os("NAVIFLEET_ZENOHD") {
        let p = PathBuf::from(p);
        assert!(p.is_file(), "NAVIFLEET_ZENOHD={} does not exist; run ./ops/install-zenohd.sh", p.display());
        return p;
    }
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let local = workspace.join("target/zenohd-1.10.2/bin/zenohd");
    if local.is_file() {
        return local;
    }
    if let Some(p) =
        std::env::var_os("PATH").iter().flat_map(std::env::split_paths).map(|d| d.join("zenohd")).find(|p| p.is_file())
    {
        return p;
    }
    panic!(
        "no zenohd: run ./ops/install-zenohd.sh (installs zenohd 1.10.2 into target/zenohd-1.10.2) \
         or set NAVIFLEET_ZENOHD to a zenohd 1.10.2 binary"
    );
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Waits until something accepts TCP connections on `port`, while `proc` is still running.
fn wait_listening(proc: &mut Proc, port: u16) {
    let start = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            proc.wait_timeout(Duration::from_millis(100)).is_none(),
            "{} exited:\n{}",
            proc.name,
            proc.log_tail(30)
        );
        assert!(start.elapsed() < Duration::from_secs(30), "{} never listened on {port}", proc.name);
    }
}

fn inventory(deployment: &str, port: u16, r2_port: u16) -> String {
    format!(
        r#"deployment = "{deployment}"
[[routers]]
id = "site"
hosts = ["localhost", "127.0.0.1"]
listen = ["tls/127.0.0.1:{port}"]
[[trainers]]
id = "trainer"
[[workers]]
id = "w1"
[[robots]]
id = "r1"
groups = ["lab"]
[[robots]]
id = "r2"
groups = ["lab"]
listen = ["tcp/127.0.0.1:{r2_port}"]
[[operators]]
id = "ops1"
"#
    )
}

fn ops(args: &[&str], logs: &Path, name: &str) -> String {
    let mut p =
        Proc::spawn(name, &binary("navifleet-ops"), &args.iter().map(|s| s.to_string()).collect::<Vec<_>>(), logs);
    let status = p.wait_timeout(Duration::from_secs(60)).expect("navifleet-ops finishes");
    let out = std::fs::read_to_string(logs.join(format!("{name}.log"))).unwrap();
    assert!(status.success(), "navifleet-ops {args:?} failed:\n{out}");
    out
}

struct Net {
    dir: PathBuf,
    deployment: String,
    /// `tls/localhost:<port>`: the site router, by a name its certificate carries.
    endpoint: String,
    keys: Keys,
}

impl Net {
    fn logs(&self) -> PathBuf {
        self.dir.join("logs")
    }

    fn node_config(&self, id: &str) -> PathBuf {
        self.dir.join("zenoh").join(format!("node-{id}.json5"))
    }

    /// The network flags of a binary running as `id`: a TLS client of the site router.
    fn flags(&self, id: &str) -> Vec<String> {
        vec![
            "--deployment".into(),
            self.deployment.clone(),
            "--mode".into(),
            "client".into(),
            "--connect".into(),
            self.endpoint.clone(),
            "--zenoh-config".into(),
            self.node_config(id).display().to_string(),
        ]
    }

    /// A session of this test process with `id`'s certificate (plus raw `cfg` overrides).
    async fn session_as(&self, id: &str, cfg: &[String]) -> navifleet_protocol::Result<zenoh::Session> {
        let net = NetworkConfig {
            mode: Mode::Client,
            connect: vec![self.endpoint.clone()],
            zenoh_config_file: Some(self.node_config(id)),
            cfg: cfg.to_vec(),
            ..NetworkConfig::default()
        };
        navifleet_protocol::open_session(&net).await
    }

    async fn session(&self, id: &str) -> zenoh::Session {
        self.session_as(id, &[]).await.unwrap_or_else(|e| panic!("{id} cannot connect: {e}"))
    }

    /// Runs a trainer command to completion; (success, its output).
    fn trainer(&self, name: &str, args: &[String]) -> (bool, String) {
        let mut p = Proc::spawn(name, &binary("navifleet-trainer"), args, &self.logs());
        let status = p.wait_timeout(Duration::from_secs(300)).expect("the trainer command finishes");
        (status.success(), std::fs::read_to_string(self.logs().join(format!("{name}.log"))).unwrap())
    }

    /// `rollout ...` with the operator's certificate; panics with its output on failure.
    fn rollout(&self, name: &str, args: &[&str]) -> String {
        let mut a: Vec<String> = vec!["rollout".into()];
        a.extend(args.iter().map(|s| s.to_string()));
        a.extend(self.flags("ops1"));
        let (ok, out) = self.trainer(name, &a);
        assert!(ok, "rollout {args:?} failed:\n{out}");
        out
    }
}

/// The samples a subscriber got, drained without waiting.
fn drain(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
) -> Vec<(String, String)> {
    let mut out = Vec::new();
    while let Ok(Some(s)) = sub.try_recv() {
        out.push((s.key_expr().as_str().to_owned(), String::from_utf8_lossy(&s.payload().to_bytes()).into_owned()));
    }
    out
}

/// Waits until `sub` has received a sample with `payload`; returns everything it received.
async fn until_payload(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    payload: &str,
    what: &str,
) -> Vec<(String, String)> {
    let start = Instant::now();
    let mut got = Vec::new();
    loop {
        got.extend(drain(sub));
        if got.iter().any(|(_, p)| p == payload) {
            return got;
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "positive control failed: {what} never arrived; got {got:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Replies to a query of `key` (any reply key, as zenoh-ext history replies carry the sample's key).
async fn replies(session: &zenoh::Session, key: &str) -> usize {
    let replies = session.get(key).accept_replies(ReplyKeyExpr::Any).timeout(Duration::from_secs(2)).await.unwrap();
    let mut n = 0;
    while let Ok(r) = replies.recv_async().await {
        if r.result().is_ok() {
            n += 1;
        }
    }
    n
}

fn desired(robot: &RobotId, seq: u64) -> FleetDesired {
    FleetDesired {
        robot: robot.clone(),
        seq,
        checkpoint: CheckpointId::from_sha256(&[9; 32]),
        rollout: RolloutId::new("probe").unwrap(),
        stage: RolloutStage::Canary,
        swap: SwapPolicy::StageOnly,
    }
}

/// The denial checks, each with a positive control in the same window.
async fn denials(net: &Net) {
    let k = &net.keys;
    let (r1_id, r2_id) = (RobotId::new("r1").unwrap(), RobotId::new("r2").unwrap());

    // Who may connect at all. The control: the same file with the node's certificate connects.
    let r1 = net.session("r1").await;
    let no_cert = net.session_as("r1", &["transport/link/tls/enable_mtls:false".into()]).await;
    assert!(no_cert.is_err(), "a client without a certificate opened a session");
    let rogue = net.dir.join("pki-rogue/nodes/r1");
    let other_ca = net
        .session_as(
            "r1",
            &[
                format!("transport/link/tls/connect_certificate:{:?}", rogue.join("cert.pem").display().to_string()),
                format!("transport/link/tls/connect_private_key:{:?}", rogue.join("key.pem").display().to_string()),
            ],
        )
        .await;
    assert!(other_ca.is_err(), "a client with a certificate of another CA (same CN) opened a session");
    let port = net.endpoint.rsplit_once(':').unwrap().1;
    let plain = NetworkConfig {
        mode: Mode::Client,
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        ..NetworkConfig::default()
    };
    assert!(navifleet_protocol::open_session(&plain).await.is_err(), "plain tcp to the router port opened a session");

    let watcher = net.session("trainer").await;
    let announcer = net.session("trainer").await;
    let r2 = net.session("r2").await;
    let w1 = net.session("w1").await;
    let status = watcher.declare_subscriber(k.all_status()).await.unwrap();
    let offers = watcher.declare_subscriber(k.all_episode_offers()).await.unwrap();
    let latest = watcher.declare_subscriber(k.ckpt_latest()).await.unwrap();
    tokio::time::sleep(Duration::from_millis(800)).await;

    // r1 forges r2's status and offer, then sends its own on the same link: once its own arrived,
    // a forgery that got through would have arrived before it.
    r1.put(k.status(&r2_id), "forged by r1").await.unwrap();
    r1.put(k.episode_offer(&r2_id), "forged by r1").await.unwrap();
    r1.put(k.status(&r1_id), "r1's own").await.unwrap();
    r1.put(k.episode_offer(&r1_id), "r1's own").await.unwrap();
    let got = until_payload(&status, "r1's own", "r1's own status").await;
    assert!(got.iter().all(|(_, p)| p != "forged by r1"), "r1's forged status of r2 was delivered: {got:?}");
    assert_eq!(got, [(k.status(&r1_id), "r1's own".to_owned())]);
    let got = until_payload(&offers, "r1's own", "r1's own offer").await;
    assert_eq!(got, [(k.episode_offer(&r1_id), "r1's own".to_owned())], "r1's forged offer of r2 was delivered");

    // A worker announcing a checkpoint, then the trainer (another session: no ordering, so wait).
    w1.put(k.ckpt_latest(), "forged by w1").await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    announcer.put(k.ckpt_latest(), "the trainer's").await.unwrap();
    let mut got = until_payload(&latest, "the trainer's", "the trainer's announcement").await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    got.extend(drain(&latest));
    assert_eq!(got, [(k.ckpt_latest(), "the trainer's".to_owned())], "a worker's put on ckpt/latest was delivered");

    // r2's desired state: r2 follows it (live and, joining late, from history); r1 gets nothing
    // following it (live or late) nor querying its publisher's cache.
    let mut r2_live = watch_desired(&r2, k, &r2_id).await.unwrap();
    let mut r1_live = watch_desired(&r1, k, &r2_id).await.unwrap();
    let r1_raw = r1.declare_subscriber(k.desired(&r2_id)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(800)).await;
    let publisher = DesiredPublisher::declare(&announcer, k, &r2_id).await.unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    publisher.put(&desired(&r2_id, 1)).await.unwrap();
    let d = tokio::time::timeout(Duration::from_secs(10), r2_live.next()).await.expect("r2 receives its desired state");
    assert_eq!(d.unwrap().seq, 1);
    let mut r2_late = watch_desired(&r2, k, &r2_id).await.unwrap();
    let mut r1_late = watch_desired(&r1, k, &r2_id).await.unwrap();
    let d = tokio::time::timeout(Duration::from_secs(10), r2_late.next())
        .await
        .expect("r2 gets its desired state from history");
    assert_eq!(d.unwrap().seq, 1);
    let history = format!("{}/{}/**", k.desired(&r2_id), zenoh::KE_ADV_PREFIX);
    assert!(replies(&r2, &history).await >= 1, "r2's history query got no reply (positive control)");
    assert_eq!(replies(&r1, &history).await, 0, "r1's query of r2's desired-state cache was answered");
    assert!(r1_live.try_next().is_none(), "r1 received r2's desired state live");
    assert!(r1_late.try_next().is_none(), "r1 received r2's desired state from history");
    assert!(drain(&r1_raw).is_empty(), "r1's plain subscriber received r2's desired state");
    drop(publisher);
    for s in [r1, r2, w1, watcher, announcer] {
        s.close().await.ok();
    }
}

/// Every `FleetStatus` the robots publish, as the operator reads them.
#[derive(Default)]
struct Statuses {
    latest: HashMap<String, FleetStatus>,
}

fn active(s: &FleetStatus) -> Option<String> {
    s.active.as_ref().map(|c| c.to_string())
}

async fn until(statuses: &Arc<Mutex<Statuses>>, what: &str, limit: Duration, cond: impl Fn(&Statuses) -> bool) {
    let start = Instant::now();
    while !cond(&statuses.lock().unwrap()) {
        if start.elapsed() > limit {
            let st = statuses.lock().unwrap();
            let view: Vec<String> = st
                .latest
                .values()
                .map(|s| {
                    format!(
                        "{} active={:?} state={:?} episodes={} msg={}",
                        s.robot,
                        active(s),
                        s.state,
                        s.episodes,
                        s.message
                    )
                })
                .collect();
            panic!("timed out waiting for {what}; statuses:\n{}", view.join("\n"));
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

fn trainer_config(dir: &Path) -> PathBuf {
    let text = format!(
        r#"[run]
name = "secure"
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
source = "workers"

[checkpoint]
key = "{dir}/trainer.key"
store = "{dir}/store"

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
        dir = dir.display()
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
max_steps = 30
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
"#;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_and_access_control_confine_every_node_and_the_fleet_still_works() {
    let _guard = navifleet_tests::exclusive();
    navifleet_tests::init_logging();
    let built = Instant::now();
    let zenohd = zenohd();
    for b in ["navifleet-ops", "navifleet-trainer", "navifleet-worker", "navifleet-agent"] {
        binary(b);
    }
    let data = episode_groups(1, 4);
    let t_build = built.elapsed();
    let started = Instant::now();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_path_buf();
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    std::fs::create_dir_all(dir.join("fleet")).unwrap();
    std::fs::write(
        dir.join("sim.toml"),
        "[tasks]\nroute_length_m = [3.0, 5.0]\n\n[camera]\nwidth = 160\nheight = 120\n",
    )
    .unwrap();
    std::fs::write(dir.join("agent.toml"), AGENT_TOML).unwrap();

    // The PKI and configs, by the real CLI; a second PKI (another CA, same names) for the rogue.
    let (port, r2_port) = (free_port(), free_port());
    let d = deployment("secure");
    std::fs::write(dir.join("inventory.toml"), inventory(&d, port, r2_port)).unwrap();
    let path = |p: &str| dir.join(p).display().to_string();
    let out = ops(&["pki", "--inventory", &path("inventory.toml"), "--out", &path("pki")], &logs, "ops-pki");
    assert!(out.contains("CA: created") && out.contains("r2: issued (new)"), "{out}");
    ops(&["pki", "--inventory", &path("inventory.toml"), "--out", &path("pki-rogue")], &logs, "ops-pki-rogue");
    let args = ["zenoh-config", "--inventory", &path("inventory.toml"), "--pki", &path("pki"), "--out", &path("zenoh")];
    ops(&args, &logs, "ops-zenoh-config");

    let mut site = Proc::spawn("zenohd-site", &zenohd, &["-c".into(), path("zenoh/router-site.json5")], &logs);
    wait_listening(&mut site, port);
    let mut robot_router = Proc::spawn("zenohd-r2", &zenohd, &["-c".into(), path("zenoh/robot-r2.json5")], &logs);
    wait_listening(&mut robot_router, r2_port);
    let net = Net {
        dir: dir.clone(),
        deployment: d.clone(),
        endpoint: format!("tls/localhost:{port}"),
        keys: Keys::new(Deployment::new(d.as_str()).unwrap()),
    };
    let t_setup = started.elapsed();

    denials(&net).await;
    let t_denials = started.elapsed();

    // The legitimate flows. A worker with shards and evaluation, as w1.
    let key = dir.join("trainer.key");
    assert!(Command::new(binary("navifleet-trainer")).args(["keygen", "--out"]).arg(&key).status().unwrap().success());
    let public = key.with_extension("pub").display().to_string();
    let mut worker_args: Vec<String> = vec!["serve".into(), "--id".into(), "w1".into(), "--threads".into(), "1".into()];
    worker_args.extend(["--exit-with-parent".into(), "--data".into(), data[0].display().to_string()]);
    worker_args.extend(["--trusted-key".into(), public.clone(), "--checkpoint-cache".into(), path("worker-cache")]);
    worker_args.extend(net.flags("w1"));
    let _worker = Proc::spawn("w1", &binary("navifleet-worker"), &worker_args, &logs);

    // A tiny training run on the worker's shards, through the router, as the trainer.
    let config = trainer_config(&dir).display().to_string();
    let mut train: Vec<String> = vec!["train".into(), "--config".into(), config.clone()];
    train.extend(net.flags("trainer"));
    let (ok, out) = net.trainer("train", &train);
    assert!(ok, "training through the secured router failed:\n{out}");
    let checkpoint =
        out.lines().find_map(|l| l.strip_prefix("last checkpoint: ")).expect("a checkpoint was published").to_owned();
    let t_train = started.elapsed();

    // The daemon, as the trainer; the operator's view of the fleet.
    let mut serve: Vec<String> = vec!["serve".into(), "--config".into(), config.clone()];
    serve.extend(net.flags("trainer"));
    let mut daemon = Proc::spawn("serve", &binary("navifleet-trainer"), &serve, &logs);
    let operator = net.session("ops1").await;
    let statuses = Arc::new(Mutex::new(Statuses::default()));
    let sink = statuses.clone();
    let _status_sub = operator
        .declare_subscriber(net.keys.all_status())
        .callback(move |sample| {
            if let Ok(s) = decode::<FleetStatus>(&sample.payload().to_bytes()) {
                sink.lock().unwrap().latest.insert(s.robot.to_string(), s);
            }
        })
        .await
        .unwrap();

    // Robots: r1 a direct TLS client with its certificate, r2 through its local router.
    let agent = |robot: &str, network: Vec<String>| {
        let home = dir.join("robots").join(robot);
        let mut a: Vec<String> = vec!["run".into(), "--config".into(), path("agent.toml")];
        for (flag, value) in [
            ("--robot", robot.to_owned()),
            ("--group", "lab".to_owned()),
            ("--trusted-key", public.clone()),
            ("--cache-dir", home.join("checkpoints").display().to_string()),
            ("--state-file", home.join("state.json").display().to_string()),
            ("--spool-dir", home.join("spool").display().to_string()),
        ] {
            a.extend([flag.to_owned(), value]);
        }
        a.extend(network);
        Proc::spawn(robot, &binary("navifleet-agent"), &a, &logs)
    };
    let mut r1 = agent("r1", net.flags("r1"));
    let r2_flags = ["--deployment", &d, "--mode", "client", "--connect", &format!("tcp/127.0.0.1:{r2_port}")];
    let mut r2 = agent("r2", r2_flags.iter().map(|s| s.to_string()).collect());
    until(&statuses, "both robots online", Duration::from_secs(60), |st| {
        ["r1", "r2"].iter().all(|r| st.latest.contains_key(*r))
    })
    .await;

    // The operator rolls the checkpoint out; the gate makes the daemon evaluate it on the worker.
    let out = net.rollout(
        "rollout-start",
        &["start", &checkpoint, "--group", "lab", "--canary", "1", "--waves", "100", "--gate", "success>=0"],
    );
    assert!(out.contains("rollout"), "{out}");
    until(&statuses, "both robots run the checkpoint", Duration::from_secs(150), |st| {
        ["r1", "r2"].iter().all(|r| st.latest.get(*r).and_then(active).as_deref() == Some(checkpoint.as_str()))
    })
    .await;
    let t_rollout = started.elapsed();
    let start = Instant::now();
    let status = loop {
        let out = net.rollout("rollout-status", &["status"]);
        if out.contains("group lab: completed") {
            break out;
        }
        assert!(start.elapsed() < Duration::from_secs(120), "`rollout status` never said completed:\n{out}");
        tokio::time::sleep(Duration::from_secs(1)).await;
    };
    assert!(status.contains(&checkpoint[..8]), "{status}");
    let manifest =
        CheckpointStore::open(dir.join("store")).unwrap().manifest(&CheckpointId::new(checkpoint.as_str()).unwrap());
    assert!(manifest.unwrap().content.eval.is_some(), "the daemon evaluated the checkpoint on the worker for the gate");

    // Episodes from both robots are uploaded and ingested.
    let start = Instant::now();
    loop {
        let index = IngestIndex::load(&dir.join("fleet")).unwrap_or_default();
        let robots: HashSet<String> = index.iter().map(|e| e.robot.to_string()).collect();
        if robots.contains("r1") && robots.contains("r2") {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(120), "episodes ingested only from {robots:?}");
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    let t_ingest = started.elapsed();

    for p in [&mut r1, &mut r2] {
        p.signal("TERM");
    }
    for p in [&mut r1, &mut r2] {
        let status = p.wait_timeout(Duration::from_secs(60)).unwrap_or_else(|| panic!("{} did not stop", p.name));
        assert!(status.success(), "{}: {status}\n{}", p.name, p.log_tail(20));
    }
    daemon.signal("TERM");
    assert!(daemon.wait_timeout(Duration::from_secs(30)).is_some_and(|s| s.success()), "{}", daemon.log_tail(20));
    operator.close().await.ok();
    eprintln!(
        "secure_network timings: build + episodes {t_build:?}; setup {t_setup:?}, denials {:?}, train {:?}, rollout {:?}, ingest {:?}, total {:?}",
        t_denials - t_setup,
        t_train - t_denials,
        t_rollout - t_train,
        t_ingest - t_rollout,
        started.elapsed()
    );
}
