//! The whole agent in-process over Zenoh loopback: a trainer-side `CheckpointServer` with signed
//! checkpoints, a controller publishing `FleetDesired` with history, and `agent::run` driving the
//! simulator. A desired checkpoint is fetched, verified, loaded and swapped in; one signed by an
//! untrusted key and one whose chunks are tampered with on the wire are refused and reported in
//! `FleetStatus` while the old one keeps driving; a checkpoint nobody serves yet is retried until
//! it appears; after a restart without any network peer the agent reloads the last active
//! checkpoint from its cache and drives.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod agent_common;

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use agent_common::*;
use navifleet_agent::agent::{AgentParts, AgentReport, run};
use navifleet_agent::config::AgentConfig;
use navifleet_agent::persist::PersistedState;
use navifleet_agent::simenv::SimEnvironment;
use navifleet_agent::spool::{Spool, SpoolConfig};
use navifleet_dataset::EpisodeReader;
use navifleet_protocol::testkit::{self, Loopback};
use navifleet_protocol::transfer::{CheckpointServer, CheckpointStore, TrainerKey};
use navifleet_protocol::{
    AgentState, CheckpointId, Chunk, Deployment, DesiredPublisher, FleetDesired, FleetStatus, Keys, RolloutId,
    RolloutStage, SwapPolicy, TrafficClass, decode, encode, ztimeout,
};
use tokio::sync::{mpsc, oneshot};
use zenoh::Wait;
use zenoh::query::{Query, Queryable};

const CHUNK: u32 = 256 << 10;
const WAIT: Duration = Duration::from_secs(90);

fn keys() -> Keys {
    Keys::new(Deployment::new("agent-test").unwrap())
}

fn agent_config(dir: &Path, trainer: &TrainerKey) -> AgentConfig {
    let mut cfg = test_config(dir);
    cfg.checkpoints.trusted_keys_hex = vec![trainer.public().to_string()];
    cfg.checkpoints.query_timeout_ms = 700;
    cfg.checkpoints.attempts = 2;
    cfg.checkpoints.deadline_s = 30;
    cfg.checkpoints.retry_initial_ms = 200;
    cfg.checkpoints.retry_max_ms = 800;
    // Wall-clock pacing keeps the control thread from monopolising the test machine's cores.
    cfg.environment.sim.realtime = true;
    cfg.control.max_steps = 6;
    cfg
}

fn start_agent(
    cfg: AgentConfig,
    session: zenoh::Session,
    spool: Arc<Spool>,
    max_episodes: u64,
) -> (oneshot::Sender<()>, tokio::task::JoinHandle<navifleet_agent::Result<AgentReport>>) {
    let environment = Box::new(SimEnvironment::new(&cfg.environment.sim, cfg.control.rate_hz).unwrap());
    let parts = AgentParts { config: cfg, keys: keys(), session, environment, spool: Some(spool), max_episodes };
    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let handle = tokio::spawn(run(parts, async move {
        let _ = stop_rx.await;
    }));
    (stop_tx, handle)
}

/// Every status the robot publishes, decoded.
async fn watch_status(
    session: &zenoh::Session,
) -> (mpsc::UnboundedReceiver<FleetStatus>, zenoh::pubsub::Subscriber<()>) {
    let (tx, rx) = mpsc::unbounded_channel();
    let sub = session
        .declare_subscriber(keys().status(&robot()))
        .callback(move |s| {
            let status: FleetStatus = decode(&s.payload().to_bytes()).unwrap();
            let _ = tx.send(status);
        })
        .await
        .unwrap();
    (rx, sub)
}

async fn wait_status(
    rx: &mut mpsc::UnboundedReceiver<FleetStatus>,
    what: &str,
    pred: impl Fn(&FleetStatus) -> bool,
) -> FleetStatus {
    testkit::within(WAIT, what, async {
        loop {
            let s = rx.recv().await.expect("status stream ended");
            if pred(&s) {
                return s;
            }
        }
    })
    .await
}

async fn desire(publisher: &DesiredPublisher, seq: u64, checkpoint: &CheckpointId, swap: SwapPolicy) {
    let d = FleetDesired {
        robot: robot(),
        seq,
        checkpoint: checkpoint.clone(),
        rollout: RolloutId::new(format!("ro{seq}")).unwrap(),
        stage: RolloutStage::Canary,
        swap,
    };
    publisher.put(&d).await.unwrap();
}

/// Serves `id` from `source` with one byte of every chunk flipped (a corrupt holder).
async fn tampering_server(
    session: &zenoh::Session,
    source: CheckpointStore,
    id: &CheckpointId,
) -> (Queryable<()>, Queryable<()>) {
    let manifest = encode(&source.manifest(id).unwrap()).unwrap();
    let m = session
        .declare_queryable(keys().ckpt_manifest(id))
        .callback(move |q: Query| {
            let _ = q.reply(q.key_expr().clone(), manifest.clone()).wait();
        })
        .await
        .unwrap();
    let c = session
        .declare_queryable(keys().ckpt_chunks(id))
        .callback(move |q: Query| {
            let (id, index) = keys().parse_ckpt_chunk(q.key_expr().as_str()).unwrap();
            let mut bytes = source.read_chunk(&id, index).unwrap();
            bytes[7] ^= 0x40;
            let chunk = encode(&Chunk { checkpoint: id, index, bytes }).unwrap();
            let _ = TrafficClass::Bulk.apply(q.reply(q.key_expr().clone(), chunk)).wait();
        })
        .await
        .unwrap();
    (m, c)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn desired_checkpoints_are_verified_swapped_refused_retried_and_survive_a_reboot() {
    init_logs();
    let dir = tempfile::tempdir().unwrap();
    let trainer = TrainerKey::from_seed(&[1; 32]);
    let rogue = TrainerKey::from_seed(&[2; 32]);
    let net = ztimeout!(Loopback::start()).unwrap();
    let store = Arc::new(CheckpointStore::open(dir.path().join("trainer")).unwrap());
    let _server = ztimeout!(CheckpointServer::start(&net.hub, keys(), store.clone())).unwrap();
    let good = store.publish(&small_blob(), draft(1), CHUNK, &trainer).unwrap().content.id;
    let untrusted = store.publish(&small_blob(), draft(2), CHUNK, &rogue).unwrap().content.id;
    let side = CheckpointStore::open(dir.path().join("side")).unwrap();
    let tampered = side.publish(&small_blob(), draft(3), CHUNK, &trainer).unwrap().content.id;
    let _tamper = tampering_server(&net.hub, side, &tampered).await;
    let late_blob = small_blob();

    let cfg = agent_config(&dir.path().join("agent"), &trainer);
    let spool = Spool::open(&cfg.spool.dir, SpoolConfig::default()).unwrap();
    let (mut status, _sub) = watch_status(&net.hub).await;
    let session = ztimeout!(net.join()).unwrap();
    let (stop, agent) = start_agent(cfg.clone(), session.clone(), spool.clone(), 0);
    let first = wait_status(&mut status, "first status", |_| true).await;
    assert_eq!(
        (first.state, first.active.clone(), first.groups.clone()),
        (AgentState::Idle, None, vec!["canary".to_string(), "lab".into()])
    );
    let token = ztimeout!(net.hub.liveliness().get(keys().agent(&robot()))).unwrap();
    assert!(ztimeout!(token.recv_async()).unwrap().result().is_ok(), "the agent holds its liveliness token");

    // 1. The desired checkpoint is fetched, verified, loaded, probed and swapped in.
    // The rollout controller's publisher (one-sample cache, publisher detection).
    let publisher = ztimeout!(DesiredPublisher::declare(&net.hub, &keys(), &robot())).unwrap();
    desire(&publisher, 1, &good, SwapPolicy::BetweenEpisodes).await;
    let s = wait_status(&mut status, "the good checkpoint drives", |s| s.active.as_ref() == Some(&good)).await;
    assert_eq!((s.desired_seq, s.rollout.as_ref().map(RolloutId::as_str)), (1, Some("ro1")));
    let s = wait_status(&mut status, "an episode with it ends", |s| s.episodes >= 1).await;
    assert_eq!(s.state, AgentState::Running);
    assert!(s.latency_p50_us > 0 && s.latency_p99_us >= s.latency_p50_us, "{s:?}");

    // 2. Signed by a key the robot does not trust: refused, reported, the good one keeps driving.
    desire(&publisher, 2, &untrusted, SwapPolicy::NextTick).await;
    let s =
        wait_status(&mut status, "the untrusted checkpoint is rejected", |s| s.rejected.as_ref() == Some(&untrusted))
            .await;
    assert_eq!((s.active.as_ref(), s.desired_seq), (Some(&good), 2));
    assert!(s.message.contains("untrusted"), "{}", s.message);
    let cache = CheckpointStore::open(&cfg.checkpoints.cache_dir).unwrap();
    assert!(cache.contains(&good) && !cache.contains(&untrusted), "nothing of an untrusted checkpoint is kept");

    // 3. Chunks tampered with on the wire: every reply fails its hash, the checkpoint is refused.
    desire(&publisher, 3, &tampered, SwapPolicy::NextTick).await;
    let s = wait_status(&mut status, "the tampered checkpoint is rejected", |s| s.rejected.as_ref() == Some(&tampered))
        .await;
    assert_eq!(s.active.as_ref(), Some(&good));
    assert!(s.message.contains("corrupt"), "{}", s.message);
    let episodes_before = s.episodes;
    let s = wait_status(&mut status, "the good checkpoint is still driving", |s| s.episodes > episodes_before).await;
    assert_eq!(s.active.as_ref(), Some(&good));

    // 4. Nobody serves it yet: retried with backoff while driving, taken when it appears.
    let late = CheckpointId::from_sha256(&sha2_digest(&late_blob));
    desire(&publisher, 4, &late, SwapPolicy::BetweenEpisodes).await;
    let s = wait_status(&mut status, "the fetch is being retried", |s| {
        s.state == AgentState::Degraded && s.message.contains("retrying")
    })
    .await;
    assert_eq!(s.active.as_ref(), Some(&good));
    assert_eq!(store.publish(&late_blob, draft(4), CHUNK, &trainer).unwrap().content.id, late);
    let s = wait_status(&mut status, "the late checkpoint drives", |s| s.active.as_ref() == Some(&late)).await;
    assert_eq!(
        (s.standby.as_ref(), s.desired_seq, s.episodes),
        (None, 4, 0),
        "counters restart with the new checkpoint"
    );

    // Shutdown: the running episode is finished as interrupted, the state is saved.
    stop.send(()).unwrap();
    let report = testkit::within(WAIT, "the agent stops", agent).await.unwrap().unwrap();
    assert_eq!(report.active.as_ref(), Some(&late));
    let saved = PersistedState::load(&cfg.checkpoints.state_file).unwrap().unwrap();
    assert_eq!(saved.active.unwrap().checkpoint, late);
    assert_eq!(saved.previous.unwrap().checkpoint, good);
    assert_eq!(saved.rejected.unwrap().checkpoint, tampered);
    let drove: std::collections::BTreeSet<String> = spool
        .pending()
        .iter()
        .filter_map(|p| EpisodeReader::open(&p.path).unwrap().meta().checkpoint_id.clone())
        .collect();
    assert!(drove.contains(good.as_str()), "{drove:?}");
    assert!(!drove.contains(untrusted.as_str()) && !drove.contains(tampered.as_str()));
    drop(spool);
    session.close().await.unwrap();

    // 5. Reboot with no trainer and no controller reachable: the cached checkpoint drives.
    let offline = ztimeout!(Loopback::start()).unwrap();
    let spool = Spool::open(&cfg.spool.dir, SpoolConfig::default()).unwrap();
    let (_stop, agent) = start_agent(cfg.clone(), offline.hub.clone(), spool, 1);
    let report = testkit::within(WAIT, "one offline episode", agent).await.unwrap().unwrap();
    assert_eq!((report.active.as_ref(), report.control.episodes), (Some(&late), 1));
    assert!(report.control.ticks > 0);
}

fn sha2_digest(bytes: &[u8]) -> [u8; 32] {
    use sha2::Digest;
    sha2::Sha256::digest(bytes).into()
}
