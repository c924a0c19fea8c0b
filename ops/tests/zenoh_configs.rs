//! The generated Zenoh configs: every file is accepted by Zenoh (parsed with
//! `zenoh::Config::from_file`, and the router and robot configs opened as real in-process
//! routers, which compiles the access control and loads the TLS files), they hold the security
//! settings, and the access policy allows each role exactly what its code uses.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::time::Duration;

use navifleet_ops::acl::{self, AccessPolicy, Flow, Message};
use navifleet_ops::configs::{self, ConfigOptions};
use navifleet_ops::inventory::Inventory;
use navifleet_ops::pki::{self, PkiOptions};
use navifleet_protocol::{CheckpointId, Deployment, EnvId, EpisodeId, Keys, RobotId, WorkerId};
use zenoh::Wait;
use zenoh::key_expr::KeyExpr;

fn inventory_text(port: u16) -> String {
    format!(
        r#"
deployment = "lab"
[[routers]]
id = "site"
hosts = ["localhost", "127.0.0.1"]
listen = ["tls/127.0.0.1:{port}"]
[[trainers]]
id = "trainer"
[[workers]]
id = "w1"
[[workers]]
id = "w2"
[[robots]]
id = "r1"
groups = ["lab"]
[[robots]]
id = "r2"
groups = ["lab"]
listen = ["tcp/127.0.0.1:0"]
[[operators]]
id = "ops1"
[[environments]]
id = "sim-1"
[[environments]]
id = "sim-2"
"#
    )
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

struct Generated {
    dir: tempfile::TempDir,
    inventory: Inventory,
}

impl Generated {
    fn new(port: u16) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let inventory = Inventory::parse(&inventory_text(port), Path::new("inventory.toml")).unwrap();
        pki::ensure(&inventory, &dir.path().join("pki"), &PkiOptions::default(), time::OffsetDateTime::now_utc())
            .unwrap();
        let files = configs::generate(&inventory, &dir.path().join("pki"), &ConfigOptions::default(), "inventory.toml")
            .unwrap();
        configs::write(&dir.path().join("zenoh"), &files).unwrap();
        Self { dir, inventory }
    }

    fn file(&self, name: &str) -> std::path::PathBuf {
        self.dir.path().join("zenoh").join(name)
    }

    fn config(&self, name: &str) -> zenoh::Config {
        zenoh::Config::from_file(self.file(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
    }
}

fn get(c: &zenoh::Config, key: &str) -> String {
    c.get_json(key).unwrap_or_else(|e| panic!("{key}: {e}"))
}

#[test]
fn every_generated_file_is_a_zenoh_config_with_the_security_settings() {
    let g = Generated::new(7447);
    let mut names: Vec<String> = std::fs::read_dir(g.dir.path().join("zenoh"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "node-ops1.json5",
            "node-r1.json5",
            "node-r2.json5",
            "node-sim-1.json5",
            "node-sim-2.json5",
            "node-trainer.json5",
            "node-w1.json5",
            "node-w2.json5",
            "robot-r1.json5",
            "robot-r2.json5",
            "router-site.json5"
        ]
    );
    let pki = std::path::absolute(g.dir.path().join("pki")).unwrap();
    for name in &names {
        let c = g.config(name);
        assert_eq!(get(&c, "scouting/multicast/enabled"), "false", "{name}");
        assert_eq!(get(&c, "transport/link/tls/enable_mtls"), "true", "{name}");
        assert_eq!(get(&c, "transport/link/tls/verify_name_on_connect"), "true", "{name}");
        assert_eq!(
            get(&c, "transport/link/tls/root_ca_certificate"),
            format!("{:?}", pki.join("ca.crt").display().to_string())
        );
        let id = name.trim_end_matches(".json5").split_once('-').unwrap().1;
        let cert = pki.join("nodes").join(id).join("cert.pem");
        assert_eq!(
            get(&c, "transport/link/tls/connect_certificate"),
            format!("{:?}", cert.display().to_string()),
            "{name}"
        );
        // Every file names the site router by a name its certificate carries.
        assert_eq!(
            get(&c, "connect/endpoints"),
            if name.starts_with("router") { "[]" } else { "[\"tls/localhost:7447\"]" }
        );
    }
    let router = g.config("router-site.json5");
    assert_eq!(get(&router, "mode"), "\"router\"");
    assert_eq!(get(&router, "listen/endpoints"), "[\"tls/127.0.0.1:7447\"]");
    assert_eq!(get(&router, "transport/link/protocols"), "[\"tls\"]");
    assert_eq!(get(&router, "scouting/gossip/enabled"), "false");
    assert_eq!(get(&router, "access_control/enabled"), "true");
    assert_eq!(get(&router, "access_control/default_permission"), "\"deny\"");
    let subjects: serde_json::Value = serde_json::from_str(&get(&router, "access_control/subjects")).unwrap();
    let cns: Vec<&str> =
        subjects.as_array().unwrap().iter().map(|s| s["cert_common_names"][0].as_str().unwrap()).collect();
    assert_eq!(cns, ["trainer", "w1", "w2", "r1", "r2", "ops1", "sim-1", "sim-2"], "every node but the router itself");
    assert!(subjects.as_array().unwrap().iter().all(|s| s["link_protocols"] == serde_json::json!(["tls"])));
    let robot = g.config("robot-r2.json5");
    assert_eq!(get(&robot, "mode"), "\"router\"");
    assert_eq!(get(&robot, "listen/endpoints"), "[\"tcp/127.0.0.1:0\"]");
    assert_eq!(get(&robot, "access_control/enabled"), "false", "the site router enforces; the robot's router forwards");
    let node = g.config("node-w1.json5");
    assert_eq!(get(&node, "mode"), "\"client\"");
    assert_eq!(get(&node, "transport/link/protocols"), "[\"tls\"]");
    // Every rule carries its reason in the file.
    let text = std::fs::read_to_string(g.file("router-site.json5")).unwrap();
    for rule in acl::policy(&g.inventory, "site").unwrap().rules() {
        assert!(text.contains(&format!("// {}: {}", rule.id, rule.why)), "{} has no reason in the file", rule.id);
    }
}

#[test]
fn configs_need_the_pki_and_can_point_at_an_install_folder() {
    let port = 7447;
    let dir = tempfile::tempdir().unwrap();
    let inventory = Inventory::parse(&inventory_text(port), Path::new("i")).unwrap();
    let err = configs::generate(&inventory, &dir.path().join("nopki"), &ConfigOptions::default(), "i").unwrap_err();
    assert!(matches!(err, navifleet_ops::OpsError::MissingCredential { .. }), "{err}");
    pki::ensure(&inventory, dir.path(), &PkiOptions::default(), time::OffsetDateTime::now_utc()).unwrap();
    let options = ConfigOptions { pki_dir_on_nodes: Some("/etc/navifleet/pki".into()) };
    let files = configs::generate(&inventory, dir.path(), &options, "i").unwrap();
    let w1 = files.iter().find(|f| f.name == "node-w1.json5").unwrap();
    let c = zenoh::Config::from_json5(&w1.text).unwrap();
    assert_eq!(get(&c, "transport/link/tls/connect_private_key"), "\"/etc/navifleet/pki/nodes/w1/key.pem\"");
}

/// Opens a session for `config` in a thread with its own runtime (zenoh's `Wait` API).
fn open(mut config: zenoh::Config, overrides: &[(&str, &str)]) -> zenoh::Result<zenoh::Session> {
    for (k, v) in overrides {
        config.insert_json5(k, v).unwrap();
    }
    zenoh::open(config).wait()
}

#[test]
fn zenoh_opens_the_generated_router_and_robot_configs_and_enforces_the_rules() {
    let port = free_port();
    let g = Generated::new(port);
    // The site router, in process: this compiles the access control and loads its TLS files.
    let _router = open(g.config("router-site.json5"), &[]).expect("the generated router config opens");
    let endpoint = format!("[\"tls/localhost:{port}\"]");
    let client = |name: &str| open(g.config(name), &[("connect/endpoints", &endpoint)]);
    // The robot router (r2), connected to the site router over TLS with r2's certificate.
    let _robot = open(g.config("robot-r2.json5"), &[("connect/endpoints", &endpoint)]).expect("robot config opens");

    let trainer = client("node-trainer.json5").expect("the trainer connects");
    let operator = client("node-ops1.json5").expect("the operator connects");
    let keys = Keys::new(Deployment::new("lab").unwrap());
    let r1 = RobotId::new("r1").unwrap();
    let got = operator.declare_subscriber(keys.all_status()).wait().unwrap();
    let got_trainer = trainer.declare_subscriber(keys.rollout_admin()).wait().unwrap();
    // The trainer may publish fleet status and the operator reads it. Subscriber declarations
    // reach the router asynchronously (slower on a loaded 2-core CI machine), so the trainer
    // publishes until the first sample arrives, within a bound, instead of after a fixed sleep.
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    let sample = loop {
        trainer.put(keys.status(&r1), "from the trainer").wait().unwrap();
        if let Some(sample) = got.recv_timeout(Duration::from_millis(250)).unwrap() {
            break sample;
        }
        assert!(std::time::Instant::now() < deadline, "the operator never read fleet status");
    };
    assert_eq!(sample.key_expr().as_str(), keys.status(&r1));
    // The routes are up: the operator may not publish, so the trainer hears nothing. (Were the
    // trainer's subscription still in flight this could only pass wrongly, never fail wrongly.)
    std::thread::sleep(Duration::from_millis(300));
    operator.put(keys.rollout_admin(), "from the operator").wait().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    assert!(got_trainer.try_recv().unwrap().is_none(), "an operator's put was delivered");

    // No certificate: the TLS handshake fails, the session does not open.
    let mut anonymous = g.config("node-ops1.json5");
    anonymous.insert_json5("transport/link/tls/enable_mtls", "false").unwrap();
    assert!(open(anonymous, &[("connect/endpoints", &endpoint)]).is_err(), "a client without certificate connected");
}

#[test]
fn through_the_generated_router_a_worker_drives_an_environment_server_and_an_operator_cannot() {
    let port = free_port();
    let g = Generated::new(port);
    let _router = open(g.config("router-site.json5"), &[]).expect("the generated router config opens");
    let endpoint = format!("[\"tls/localhost:{port}\"]");
    let client = |name: &str| open(g.config(name), &[("connect/endpoints", &endpoint)]);
    let keys = Keys::new(Deployment::new("lab").unwrap());
    let act = keys.env_act(&EnvId::new("sim-1").unwrap());
    let server = client("node-sim-1.json5").expect("the environment server connects");
    let queryable = server.declare_queryable(act.as_str()).wait().unwrap();
    let key = act.clone();
    std::thread::spawn(move || {
        while let Ok(query) = queryable.recv() {
            let _ = query.reply(key.as_str(), "stepped").wait();
        }
    });
    let ask = |session: &zenoh::Session| -> Option<String> {
        let replies = session.get(act.as_str()).timeout(Duration::from_millis(500)).wait().unwrap();
        replies.recv().ok().and_then(|r| r.result().ok().map(|s| s.payload().try_to_string().unwrap().into_owned()))
    };
    // Positive control: the worker's query reaches the server (retried while the queryable's
    // declaration travels through the router).
    let worker = client("node-w1.json5").expect("the worker connects");
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    loop {
        if ask(&worker).as_deref() == Some("stepped") {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "the worker never reached the environment server");
    }
    // The route is up, and the operator's query is not let through.
    let operator = client("node-ops1.json5").expect("the operator connects");
    assert_eq!(ask(&operator), None, "an operator drove the simulator");
}

fn policy() -> (AccessPolicy, Keys) {
    let inventory = Inventory::parse(&inventory_text(7447), Path::new("i")).unwrap();
    (acl::policy(&inventory, "site").unwrap(), inventory.keys().unwrap())
}

use Flow::{Egress as Out, Ingress as In};
use Message::*;

#[test]
fn the_star_star_of_a_rule_does_not_reach_zenoh_ext_sub_keys() {
    // The surprise the advanced pub/sub rules exist for.
    let all = KeyExpr::try_from("nf/lab/**").unwrap();
    let adv = KeyExpr::try_from("nf/lab/ckpt/latest/@adv/pub/0123abcd/1/_").unwrap();
    assert!(!all.includes(&adv) && !all.intersects(&adv));
    assert!(KeyExpr::try_from(acl::advanced("nf/lab/ckpt/latest", "**")).unwrap().includes(&adv));
    // So the trainer has them explicitly.
    let (p, _) = policy();
    assert!(p.allows("trainer", In, LivelinessToken, adv.as_str()));
    assert!(p.allows("trainer", In, DeclareQueryable, "nf/lab/fleet/desired/r2/@adv/pub/0123abcd/7/_"));
}

#[test]
fn workers_are_confined_to_their_own_keys_and_cannot_announce_checkpoints() {
    let (p, k) = policy();
    let w1 = WorkerId::new("w1").unwrap();
    let w2 = WorkerId::new("w2").unwrap();
    let ck = CheckpointId::from_sha256(&[7; 32]);
    let allowed = [
        (In, LivelinessToken, k.worker(&w1)),
        (In, LivelinessToken, k.eval_worker(&w1)),
        (In, Put, k.shards(&w1)),
        (Out, DeclareSubscriber, k.all_shards()),
        (In, Put, k.progress(&w1)),
        (In, Put, k.batch(&w1, 42)),
        (In, Put, k.eval_results(&w1)),
        (In, DeclareSubscriber, k.lease(&w1)),
        (Out, Put, k.lease(&w1)),
        (In, DeclareSubscriber, k.credit(&w1)),
        (Out, Put, k.credit(&w1)),
        (In, DeclareSubscriber, k.eval_jobs(&w1)),
        (Out, Put, k.eval_jobs(&w1)),
        (In, DeclareLivelinessSubscriber, k.trainer()),
        (Out, LivelinessToken, k.trainer()),
        (In, Query, k.ckpt_manifest(&ck)),
        (Out, Reply, k.ckpt_chunk(&ck, 3)),
        (In, DeclareQueryable, k.all_ckpt_chunks()),
        (In, Reply, k.ckpt_manifest(&ck)),
    ];
    for (flow, msg, key) in &allowed {
        assert!(p.allows("w1", *flow, *msg, key), "w1 {flow:?} {msg:?} {key}");
    }
    let denied = [
        (In, Put, k.ckpt_latest()),
        (In, DeclareQueryable, acl::advanced(&k.ckpt_latest(), "pub/abcd/1/_")),
        (In, LivelinessToken, acl::advanced(&k.ckpt_latest(), "pub/abcd/1/_")),
        (In, Put, k.shards(&w2)),
        (In, Put, k.batch(&w2, 1)),
        (In, LivelinessToken, k.worker(&w2)),
        (In, DeclareSubscriber, k.lease(&w2)),
        (Out, Put, k.lease(&w2)),
        (In, DeclareSubscriber, k.all_batches()),
        (In, Put, k.lease(&w1)),
        (In, Put, k.eval_jobs(&w1)),
        (In, LivelinessToken, k.trainer()),
        (In, Query, k.rollout_admin()),
        (In, Put, k.status(&RobotId::new("r1").unwrap())),
        (In, Put, "nf/other/train/shards/w1".to_owned()),
        (In, Query, "@/router/**".to_owned()),
    ];
    for (flow, msg, key) in &denied {
        assert!(!p.allows("w1", *flow, *msg, key), "w1 may {flow:?} {msg:?} {key}");
    }
}

#[test]
fn robots_are_confined_to_their_own_fleet_keys() {
    let (p, k) = policy();
    let (r1, r2) = (RobotId::new("r1").unwrap(), RobotId::new("r2").unwrap());
    let ep = EpisodeId::new("ep-1").unwrap();
    let ck = CheckpointId::from_sha256(&[1; 32]);
    let adv_pub = |key: &str| acl::advanced(key, "pub/0123abcd/5/_");
    let allowed = [
        (In, LivelinessToken, k.agent(&r1)),
        (In, Put, k.status(&r1)),
        (Out, DeclareSubscriber, k.all_status()),
        (In, Put, k.episode_offer(&r1)),
        (Out, DeclareSubscriber, k.all_episode_offers()),
        (In, DeclareQueryable, k.episode_chunks(&r1)),
        (Out, Query, k.episode_chunk(&r1, &ep, 0)),
        (In, Reply, k.episode_chunk(&r1, &ep, 0)),
        (In, DeclareSubscriber, k.episode_ack(&r1)),
        (Out, Put, k.episode_ack(&r1)),
        (In, DeclareLivelinessSubscriber, k.trainer()),
        // watch_desired: subscriber, history query, reply with the sample's key, heartbeats,
        // late-publisher detection, its own presence token.
        (In, DeclareSubscriber, k.desired(&r1)),
        (Out, Put, k.desired(&r1)),
        (In, Query, acl::advanced(&k.desired(&r1), "**")),
        (Out, Reply, k.desired(&r1)),
        (Out, DeclareQueryable, adv_pub(&k.desired(&r1))),
        (In, DeclareSubscriber, acl::advanced(&k.desired(&r1), "pub/**")),
        (Out, Put, adv_pub(&k.desired(&r1))),
        (In, DeclareLivelinessSubscriber, acl::advanced(&k.desired(&r1), "pub/**")),
        (Out, LivelinessToken, adv_pub(&k.desired(&r1))),
        (In, LivelinessToken, acl::advanced(&k.desired(&r1), "sub/0123abcd/9/_")),
        (In, DeclareSubscriber, k.ckpt_latest()),
        (Out, Reply, k.ckpt_latest()),
        (In, Query, k.ckpt_manifest(&ck)),
        (Out, Reply, k.ckpt_chunk(&ck, 0)),
        (Out, DeclareQueryable, k.all_ckpt_chunks()),
        (In, DeclareQueryable, k.all_ckpt_manifests()),
        (In, Reply, k.ckpt_chunk(&ck, 0)),
    ];
    for (flow, msg, key) in &allowed {
        assert!(p.allows("r1", *flow, *msg, key), "r1 {flow:?} {msg:?} {key}");
    }
    let denied = [
        (In, Put, k.status(&r2)),
        (In, Put, k.episode_offer(&r2)),
        (In, LivelinessToken, k.agent(&r2)),
        (In, DeclareQueryable, k.episode_chunks(&r2)),
        (In, Reply, k.episode_chunk(&r2, &ep, 0)),
        (In, DeclareSubscriber, k.desired(&r2)),
        (Out, Put, k.desired(&r2)),
        (In, Query, acl::advanced(&k.desired(&r2), "**")),
        (Out, Reply, k.desired(&r2)),
        (In, DeclareSubscriber, k.all_status()),
        (In, DeclareSubscriber, "nf/lab/fleet/desired/*".to_owned()),
        (In, Put, k.desired(&r1)),
        (In, Put, k.episode_ack(&r1)),
        (In, Put, k.ckpt_latest()),
        (In, DeclareQueryable, adv_pub(&k.ckpt_latest())),
        (In, Query, k.episode_chunk(&r2, &ep, 0)),
        (In, Query, k.rollout_admin()),
        (In, DeclareLivelinessSubscriber, k.agents()),
        (In, Put, k.shards(&WorkerId::new("w1").unwrap())),
    ];
    for (flow, msg, key) in &denied {
        assert!(!p.allows("r1", *flow, *msg, key), "r1 may {flow:?} {msg:?} {key}");
    }
}

#[test]
fn operators_query_the_daemon_and_read_only() {
    let (p, k) = policy();
    let r1 = RobotId::new("r1").unwrap();
    for (flow, msg, key) in [
        (In, Query, k.rollout_admin()),
        (Out, Reply, k.rollout_admin()),
        (Out, DeclareQueryable, k.rollout_admin()),
        (In, DeclareSubscriber, k.all_status()),
        (Out, Put, k.status(&r1)),
        (In, DeclareSubscriber, k.ckpt_latest()),
    ] {
        assert!(p.allows("ops1", flow, msg, &key), "ops1 {flow:?} {msg:?} {key}");
    }
    for (flow, msg, key) in [
        (In, DeclareQueryable, k.rollout_admin()),
        (In, Put, k.status(&r1)),
        (In, Put, k.ckpt_latest()),
        (In, Put, k.desired(&r1)),
        (In, Query, k.ckpt_manifest(&CheckpointId::from_sha256(&[0; 32]))),
        (In, DeclareSubscriber, k.desired(&r1)),
    ] {
        assert!(!p.allows("ops1", flow, msg, &key), "ops1 may {flow:?} {msg:?} {key}");
    }
    // Unknown certificate names get nothing; the trainer gets the deployment and nothing else.
    assert!(!p.allows("mallory", In, Put, &k.status(&r1)));
    assert!(!p.allows("site", In, Put, &k.status(&r1)), "the router's own CN is not a subject of its policy");
    assert!(p.allows("trainer", In, Put, &k.ckpt_latest()));
    assert!(p.allows("trainer", Out, Query, &k.episode_chunk(&r1, &EpisodeId::new("e").unwrap(), 0)));
    assert!(!p.allows("trainer", In, Put, "nf/other/ckpt/latest"));
}

#[test]
fn environment_servers_serve_only_their_own_keys_and_workers_and_robots_query_them() {
    let (p, k) = policy();
    let (sim1, sim2) = (EnvId::new("sim-1").unwrap(), EnvId::new("sim-2").unwrap());
    let r1 = RobotId::new("r1").unwrap();
    for key in [k.env_reset(&sim1), k.env_act(&sim1)] {
        for (flow, msg) in [(In, DeclareQueryable), (In, Reply), (Out, Query)] {
            assert!(p.allows("sim-1", flow, msg, &key), "sim-1 {flow:?} {msg:?} {key}");
        }
        // The clients: evaluation workers and collecting robots.
        for client in ["w1", "w2", "r1", "r2"] {
            for (flow, msg) in [(In, Query), (Out, Reply), (Out, DeclareQueryable)] {
                assert!(p.allows(client, flow, msg, &key), "{client} {flow:?} {msg:?} {key}");
            }
            assert!(!p.allows(client, In, DeclareQueryable, &key), "{client} may pose as sim-1 on {key}");
        }
        assert!(!p.allows("ops1", In, Query, &key), "operators do not drive simulators");
    }
    // Not another server's keys, and nothing of the training or fleet planes.
    for (flow, msg, key) in [
        (In, DeclareQueryable, k.env_reset(&sim2)),
        (In, Reply, k.env_act(&sim2)),
        (In, Put, k.status(&r1)),
        (In, Put, k.ckpt_latest()),
        (In, Query, k.ckpt_manifest(&CheckpointId::from_sha256(&[0; 32]))),
        (In, DeclareSubscriber, k.all_status()),
        (In, LivelinessToken, k.trainer()),
    ] {
        assert!(!p.allows("sim-1", flow, msg, &key), "sim-1 may {flow:?} {msg:?} {key}");
    }
    assert!(p.allows("sim-2", In, DeclareQueryable, &k.env_act(&sim2)));
    // An id that is not an environment id is refused when the inventory is read.
    let bad = inventory_text(7447).replace("id = \"sim-2\"", "id = \"sim*2\"");
    let err = Inventory::parse(&bad, Path::new("i")).unwrap_err().to_string();
    assert!(err.contains("environments[1].id"), "{err}");
}
