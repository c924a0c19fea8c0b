//! The rollout daemon's driver on a loopback Zenoh network with three scripted agents: each
//! holds a liveliness token, follows its desired state (through the protocol's history-keeping
//! watcher), runs an "episode" per status period and publishes its status. Covers a rollout from
//! canary to every robot, a failing canary rolled back without the other robots ever receiving
//! the checkpoint, the admin endpoint's typed replies (including to malformed requests and
//! when no daemon exists), and retention keeping the deployed set the daemon writes.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use navifleet_protocol::testkit::Loopback;
use navifleet_protocol::transfer::{CheckpointStore, ManifestDraft, TrainerKey};
use navifleet_protocol::{
    AdminErrorKind, AgentState, CheckpointId, CheckpointRef, Deployment, EvalSummary, FleetDesired, FleetStatus, Keys,
    RobotId, RolloutCommand, RolloutId, RolloutOutcome, RolloutPhase, RolloutReply, RolloutRequest, RolloutSpec,
    RolloutStage, RolloutView, WireActionStats, WirePrior, decode, encode, watch_desired, ztimeout,
};
use navifleet_trainer::rollout::{
    ControllerConfig, DriverConfig, DriverDeps, DriverReport, EvalFuture, Evaluator, admin, deployed, driver,
    parse_gate,
};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

const GROUP: &str = "site";
const STEP: Duration = Duration::from_millis(40);

fn eval(success: f32) -> EvalSummary {
    EvalSummary {
        episodes: 10,
        success_rate: success,
        collisions_per_episode: 0.0,
        mean_path_length_m: 1.0,
        mean_time_s: 1.0,
    }
}

fn publish(store: &CheckpointStore, key: &TrainerKey, step: u64, eval: Option<EvalSummary>) -> CheckpointId {
    let blob: Vec<u8> = (0..4096u32).map(|i| (i as u64 * 31 + step * 7) as u8).collect();
    let draft = ManifestDraft {
        parent: None,
        model_config_json: "{}".into(),
        action_stats: WireActionStats { min: [-1.0; 2], max: [1.0; 2] },
        prior: WirePrior::Gaussian,
        step,
        epoch: 0,
        loader_cursor: vec![],
        eval,
        created_at_ms: 1_700_000_000_000 + step,
    };
    store.publish(&blob, draft, 1024, key).unwrap().content.id
}

/// Scripted evaluation: a fixed summary, counting calls.
struct FakeEvaluator {
    summary: EvalSummary,
    calls: Arc<Mutex<Vec<CheckpointId>>>,
}

impl Evaluator for FakeEvaluator {
    fn evaluate(&self, checkpoint: CheckpointId) -> EvalFuture {
        self.calls.lock().unwrap().push(checkpoint);
        let s = self.summary.clone();
        Box::pin(async move { Ok(s) })
    }
}

/// A scripted agent; every desired state it received is in `received`.
struct FakeAgent {
    received: Arc<Mutex<Vec<FleetDesired>>>,
    task: JoinHandle<()>,
}

impl FakeAgent {
    async fn start(net: &Loopback, keys: &Keys, name: &str, active: CheckpointId, good: bool) -> Self {
        let robot = RobotId::new(name).unwrap();
        let session = ztimeout!(net.join()).unwrap();
        let mut watcher = ztimeout!(watch_desired(&session, keys, &robot)).unwrap();
        let token = ztimeout!(session.liveliness().declare_token(keys.agent(&robot))).unwrap();
        let received = Arc::new(Mutex::new(Vec::new()));
        let (keys, log) = (keys.clone(), received.clone());
        let task = tokio::spawn(async move {
            let _token = token;
            let mut s = FleetStatus {
                robot: robot.clone(),
                groups: vec![GROUP.into()],
                seq: 0,
                active: Some(active),
                standby: None,
                desired_seq: 0,
                rollout: None,
                state: AgentState::Running,
                latency_p50_us: 4_000,
                latency_p99_us: 8_000,
                overruns: 0,
                episodes: 0,
                successes: 0,
                collisions: 0,
                interventions: 0,
                spool_bytes: 0,
                spool_episodes: 0,
                rejected: None,
                uptime_ms: 0,
                message: String::new(),
            };
            loop {
                while let Some(d) = watcher.try_next() {
                    if d.seq <= s.desired_seq {
                        continue;
                    }
                    if s.active.as_ref() != Some(&d.checkpoint) {
                        (s.episodes, s.successes, s.collisions) = (0, 0, 0);
                    }
                    s.active = Some(d.checkpoint.clone());
                    s.rollout = Some(d.rollout.clone());
                    s.desired_seq = d.seq;
                    log.lock().unwrap().push(d);
                }
                s.seq += 1;
                s.episodes += 1;
                if good {
                    s.successes += 1;
                } else {
                    s.collisions += 1;
                }
                if session.put(keys.status(&robot), encode(&s).unwrap()).await.is_err() {
                    return;
                }
                tokio::time::sleep(STEP).await;
            }
        });
        Self { received, task }
    }

    fn sent(&self) -> Vec<CheckpointId> {
        self.received.lock().unwrap().iter().map(|d| d.checkpoint.clone()).collect()
    }

    fn last(&self) -> Option<FleetDesired> {
        self.received.lock().unwrap().last().cloned()
    }
}

impl Drop for FakeAgent {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// A daemon (driver) on its own session of `net`, with a store holding a stable checkpoint and
/// a candidate.
struct Daemon {
    keys: Keys,
    dir: tempfile::TempDir,
    store: Arc<CheckpointStore>,
    stable: CheckpointId,
    candidate: CheckpointId,
    evaluations: Arc<Mutex<Vec<CheckpointId>>>,
    stop: Option<oneshot::Sender<()>>,
    task: Option<JoinHandle<navifleet_trainer::rollout::Result<DriverReport>>>,
    admin: zenoh::Session,
}

impl Daemon {
    async fn start(net: &Loopback, deployment: &str, candidate_eval: Option<EvalSummary>) -> Self {
        let keys = Keys::new(Deployment::new(deployment).unwrap());
        let dir = tempfile::tempdir().unwrap();
        let store = Arc::new(CheckpointStore::open(dir.path().join("checkpoints")).unwrap());
        let key = TrainerKey::from_seed(&[3; 32]);
        let stable = publish(&store, &key, 1, Some(eval(0.9)));
        let candidate = publish(&store, &key, 2, candidate_eval);
        let evaluations = Arc::new(Mutex::new(Vec::new()));
        let admin = ztimeout!(net.join()).unwrap();
        let mut d = Self { keys, dir, store, stable, candidate, evaluations, stop: None, task: None, admin };
        d.run(net).await;
        d
    }

    /// (Re)starts the driver on the same state file.
    async fn run(&mut self, net: &Loopback) {
        let cfg = DriverConfig {
            keys: self.keys.clone(),
            controller: ControllerConfig {
                canary: 1,
                waves: vec![50, 100],
                gate: parse_gate("success>=0.8,collisions<=0.5").unwrap(),
                min_episodes: 3,
                stage_timeout_ms: 60_000,
                keep_finished: 5,
                max_robots: 100,
            },
            state_path: self.dir.path().join("rollout/state.json"),
            tick: Duration::from_millis(50),
        };
        let deps = DriverDeps {
            store: self.store.clone(),
            evaluator: Arc::new(FakeEvaluator { summary: eval(0.95), calls: self.evaluations.clone() }),
            on_deployed: None,
        };
        let session = ztimeout!(net.join()).unwrap();
        let (tx, rx) = oneshot::channel();
        self.stop = Some(tx);
        self.task = Some(tokio::spawn(async move {
            driver::run(cfg, deps, session, async {
                let _ = rx.await;
            })
            .await
        }));
    }

    async fn shutdown(&mut self) -> DriverReport {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        ztimeout!(self.task.take().unwrap()).unwrap().unwrap()
    }

    async fn ask(&self, command: RolloutCommand) -> RolloutReply {
        let req = RolloutRequest { command };
        ztimeout!(admin::request(&self.admin, &self.keys, &req, Duration::from_secs(5))).unwrap()
    }

    async fn start_rollout(&self) -> RolloutView {
        let spec = RolloutSpec {
            checkpoint: CheckpointRef::Prefix(self.candidate.as_str()[..10].to_owned()),
            group: GROUP.into(),
            canary: None,
            waves: None,
            gate: None,
            min_episodes: None,
        };
        match self.ask(RolloutCommand::Start(spec)).await {
            RolloutReply::Ok(RolloutOutcome::Rollouts(mut v)) => v.remove(0),
            other => panic!("start: {other:?}"),
        }
    }

    /// Waits until `n` robots are online with a status.
    async fn wait_fleet(&self, n: usize) {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            if let RolloutReply::Ok(RolloutOutcome::Fleet { robots, .. }) = self.ask(RolloutCommand::Fleet).await
                && robots.iter().filter(|r| r.online && r.state.is_some()).count() == n
            {
                return;
            }
            assert!(Instant::now() < deadline, "the fleet did not appear");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Polls the rollout until it is no longer running.
    async fn wait_end(&self, id: &RolloutId) -> RolloutView {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let view = match self.ask(RolloutCommand::Status { rollout: Some(id.clone()) }).await {
                RolloutReply::Ok(RolloutOutcome::Rollouts(mut v)) => v.remove(0),
                other => panic!("status: {other:?}"),
            };
            if !view.phase.is_active() {
                return view;
            }
            assert!(Instant::now() < deadline, "rollout still {:?}: {:?}", view.phase, view.timeline);
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

fn failed(reply: RolloutReply) -> (AdminErrorKind, String) {
    match reply {
        RolloutReply::Failed { kind, message } => (kind, message),
        other => panic!("expected a refusal, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_healthy_rollout_goes_from_the_canary_to_every_robot() {
    let net = ztimeout!(Loopback::start()).unwrap();
    let mut d = Daemon::start(&net, "rollout-ok", Some(eval(0.9))).await;
    let mut agents = Vec::new();
    for name in ["r1", "r2", "r3"] {
        agents.push(FakeAgent::start(&net, &d.keys, name, d.stable.clone(), true).await);
    }
    d.wait_fleet(3).await;
    let v = d.start_rollout().await;
    assert_eq!(v.checkpoint, d.candidate, "the id prefix resolves in the store");
    assert_eq!(v.stable, Some(d.stable.clone()));
    let stages: Vec<(RolloutStage, usize)> = v.stages.iter().map(|s| (s.stage, s.robots.len())).collect();
    assert_eq!(stages, [(RolloutStage::Canary, 1), (RolloutStage::Wave(1), 1), (RolloutStage::Full, 1)]);
    let end = d.wait_end(&v.id).await;
    assert_eq!(end.phase, RolloutPhase::Completed, "{:#?}", end.timeline);
    for a in &agents {
        let last = a.last().unwrap();
        assert_eq!(last.checkpoint, d.candidate);
        let seqs: Vec<u64> = a.received.lock().unwrap().iter().map(|d| d.seq).collect();
        assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    }
    assert!(d.evaluations.lock().unwrap().is_empty(), "the manifest's evaluation was used");
    let pinned = deployed::load(d.store.root()).unwrap();
    assert!(pinned.contains(&d.candidate) && pinned.contains(&d.stable), "{pinned:?}");
    let report = d.shutdown().await;
    assert!(report.desired_published >= 3 && report.statuses > 0, "{report:?}");

    // A restarted daemon reloads the state: the completed rollout is still there.
    d.run(&net).await;
    match d.ask(RolloutCommand::Status { rollout: None }).await {
        RolloutReply::Ok(RolloutOutcome::Rollouts(v)) => {
            assert_eq!(
                v.iter().map(|r| (r.id.clone(), r.phase)).collect::<Vec<_>>(),
                [(end.id, RolloutPhase::Completed)]
            );
        }
        other => panic!("{other:?}"),
    }
    d.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failing_canary_is_rolled_back_and_the_others_never_get_it() {
    let net = ztimeout!(Loopback::start()).unwrap();
    // No evaluation in the manifest: the daemon runs one (scripted) during the canary.
    let mut d = Daemon::start(&net, "rollout-bad", None).await;
    let mut agents = Vec::new();
    for name in ["r1", "r2", "r3"] {
        agents.push(FakeAgent::start(&net, &d.keys, name, d.stable.clone(), false).await);
    }
    d.wait_fleet(3).await;
    let v = d.start_rollout().await;
    let end = d.wait_end(&v.id).await;
    assert_eq!(end.phase, RolloutPhase::RolledBack);
    let text: Vec<&str> = end.timeline.iter().map(|e| e.text.as_str()).collect();
    assert!(text.iter().any(|t| t.contains("rolled back: the health gate fails on the canary")), "{text:#?}");
    assert_eq!(*d.evaluations.lock().unwrap(), [d.candidate.clone()]);
    // Give stray messages a moment: none may carry the checkpoint to r2 or r3.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let canary = agents[0].last().unwrap();
    assert_eq!((canary.checkpoint, canary.stage), (d.stable.clone(), RolloutStage::Rollback));
    for a in &agents[1..] {
        assert!(!a.sent().contains(&d.candidate), "{:?}", a.sent());
    }
    d.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_admin_endpoint_answers_every_request_with_a_typed_reply() {
    let net = ztimeout!(Loopback::start()).unwrap();
    let mut d = Daemon::start(&net, "rollout-admin", None).await;
    let key = d.keys.rollout_admin();
    let raw = |payload: Option<Vec<u8>>| {
        let (session, key) = (d.admin.clone(), key.clone());
        async move {
            // Wait for the queryable the same way the client does.
            let querier = session.declare_querier(key).await.unwrap();
            while !querier.matching_status().await.unwrap().matching() {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            let get = querier.get();
            let replies = match payload {
                Some(p) => get.payload(p).await.unwrap(),
                None => get.await.unwrap(),
            };
            let reply = ztimeout!(replies.recv_async()).unwrap();
            decode::<RolloutReply>(&reply.result().unwrap().payload().to_bytes()).unwrap()
        }
    };
    let (kind, message) = failed(ztimeout!(raw(Some(b"not a request".to_vec()))));
    assert_eq!(kind, AdminErrorKind::BadRequest);
    assert!(message.contains("cannot decode"), "{message}");
    assert_eq!(failed(ztimeout!(raw(None))).0, AdminErrorKind::BadRequest);
    let wrong_kind = encode(&other_kind_message()).unwrap();
    let (kind, message) = failed(ztimeout!(raw(Some(wrong_kind))));
    assert_eq!(kind, AdminErrorKind::BadRequest);
    assert!(message.contains("expected a RolloutRequest message"), "{message}");

    let unknown = RolloutId::new("r404").unwrap();
    assert_eq!(failed(d.ask(RolloutCommand::Status { rollout: Some(unknown) }).await).0, AdminErrorKind::NotFound);
    let spec = RolloutSpec {
        checkpoint: CheckpointRef::Prefix("ffff".into()),
        group: GROUP.into(),
        canary: None,
        waves: None,
        gate: None,
        min_episodes: None,
    };
    let (kind, message) = failed(d.ask(RolloutCommand::Start(spec.clone())).await);
    assert_eq!((kind, message.as_str()), (AdminErrorKind::NotFound, "no checkpoint ffff in the store"));
    let spec = RolloutSpec { checkpoint: CheckpointRef::Latest, ..spec };
    let (kind, message) = failed(d.ask(RolloutCommand::Start(spec)).await);
    assert_eq!(kind, AdminErrorKind::NotFound, "no robots online: {message}");
    match d.ask(RolloutCommand::Fleet).await {
        RolloutReply::Ok(RolloutOutcome::Fleet { robots, pins }) => assert!(robots.is_empty() && pins.is_empty()),
        other => panic!("{other:?}"),
    }
    let report = d.shutdown().await;
    assert_eq!(report.malformed, 3, "{report:?}");

    // With no daemon, the client gives up within its timeout and says so.
    let started = Instant::now();
    let req = RolloutRequest { command: RolloutCommand::Fleet };
    let err = ztimeout!(admin::request(&d.admin, &d.keys, &req, Duration::from_millis(300))).unwrap_err();
    assert!(err.to_string().contains("no rollout daemon answered"), "{err}");
    assert!(started.elapsed() < Duration::from_secs(3));
}

/// A valid message of another kind than a request.
fn other_kind_message() -> FleetStatus {
    FleetStatus {
        robot: RobotId::new("x").unwrap(),
        groups: vec![],
        seq: 0,
        active: None,
        standby: None,
        desired_seq: 0,
        rollout: None,
        state: AgentState::Idle,
        latency_p50_us: 0,
        latency_p99_us: 0,
        overruns: 0,
        episodes: 0,
        successes: 0,
        collisions: 0,
        interventions: 0,
        spool_bytes: 0,
        spool_episodes: 0,
        rejected: None,
        uptime_ms: 0,
        message: String::new(),
    }
}

#[test]
fn retention_never_prunes_a_deployed_checkpoint() {
    use navifleet_trainer::loader::LoaderState;
    use navifleet_trainer::publish::Publisher;
    use navifleet_trainer::train::PublishRequest;
    use navifleet_trainer::train::state::{STATE_FORMAT, Stage, TrainProgress};

    let dir = tempfile::tempdir().unwrap();
    let store = Arc::new(CheckpointStore::open(dir.path()).unwrap());
    let config = navifleet_policy::PolicyConfig::small();
    let mut publisher = Publisher::new(store.clone(), TrainerKey::from_seed(&[5; 32]), None, 1024, 1);
    let mut publish = |step: u64| {
        let progress = TrainProgress {
            format: STATE_FORMAT,
            stage: Stage::Policy,
            step,
            global_step: step,
            loader: LoaderState::fresh(0, 0),
            steps_per_epoch: 10,
            ema_updates: 0,
            kl: None,
            samples: 0,
            last_checkpoint: None,
            last_published_step: 0,
            model_digest: String::new(),
        };
        let blob = vec![step as u8; 100];
        let req = PublishRequest { blob, progress: &progress, config: &config, reason: "steps" };
        publisher.publish(req).unwrap().content.id
    };
    let first = publish(1);
    deployed::save(store.root(), &[first.clone()].into_iter().collect()).unwrap();
    let second = publish(2);
    let third = publish(3);
    let ids: Vec<CheckpointId> = store.list().unwrap().into_iter().map(|m| m.content.id).collect();
    assert_eq!(ids, [first.clone(), third.clone()], "keep_last 1 plus the deployed one");
    assert!(!ids.contains(&second));
    // An unreadable deployed set prunes nothing.
    std::fs::write(deployed::path(store.root()), b"{ torn").unwrap();
    let fourth = publish(4);
    let ids: Vec<CheckpointId> = store.list().unwrap().into_iter().map(|m| m.content.id).collect();
    assert_eq!(ids, [first, third, fourth]);
}
