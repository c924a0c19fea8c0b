//! The evaluation scheduler against scripted workers on a loopback Zenoh network: episodes are
//! spread over the eval-capable workers, a worker that leaves mid-job has its unfinished
//! episodes run elsewhere, late and repeated results are counted once, and misattributed or
//! garbage results are dropped and counted.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeSet;
use std::time::Duration;

use navifleet_protocol::testkit::Loopback;
use navifleet_protocol::{
    CheckpointId, Deployment, EvalJob, EvalResult, Keys, OutcomeClass, WirePrior, WorkerId, decode, encode,
};
use navifleet_trainer::config::EvalConfig;
use navifleet_trainer::eval::{SchedulerConfig, plan, run_evaluations};
use tokio::sync::mpsc;

fn result_for(job: &EvalJob, index: u32, worker: &WorkerId) -> EvalResult {
    let spec = job.episodes.iter().find(|e| e.index == index).unwrap();
    EvalResult {
        eval: job.eval,
        job: job.job,
        episode: index,
        worker: worker.clone(),
        checkpoint: job.checkpoint.clone(),
        scene: spec.scene.clone(),
        world_seed: spec.world_seed,
        task: spec.task.clone(),
        seed: spec.seed,
        prior: job.prior,
        k: job.k,
        success: index.is_multiple_of(2),
        termination: "goal_reached".into(),
        collisions: 0,
        path_length_m: 5.0,
        final_goal_distance_m: 0.1,
        time_s: 20.0,
        steps: 80,
        inference_ms: 10.0,
        trace: vec![[0.0, 0.0], [1.0, 1.0]],
        error: None,
        oracle: job.oracle,
        outcome: if index.is_multiple_of(2) { OutcomeClass::Success } else { OutcomeClass::Timeout },
        localization: Default::default(),
    }
}

/// A scripted worker: declares its eval token, forwards the jobs it receives.
struct FakeWorker {
    id: WorkerId,
    session: zenoh::Session,
    token: Option<zenoh::liveliness::LivelinessToken>,
    jobs: mpsc::UnboundedReceiver<EvalJob>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl FakeWorker {
    async fn start(net: &Loopback, keys: &Keys, id: &str) -> Self {
        let id = WorkerId::new(id).unwrap();
        let session = net.join().await.unwrap();
        let (tx, jobs) = mpsc::unbounded_channel();
        let sub = session
            .declare_subscriber(keys.eval_jobs(&id))
            .callback(move |s| {
                let _ = tx.send(decode::<EvalJob>(&s.payload().to_bytes()).unwrap());
            })
            .await
            .unwrap();
        let token = Some(session.liveliness().declare_token(keys.eval_worker(&id)).await.unwrap());
        Self { id, session, token, jobs, _sub: sub }
    }

    async fn send(&self, keys: &Keys, r: &EvalResult) {
        self.session.put(keys.eval_results(&self.id), encode(r).unwrap()).await.unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lost_workers_episodes_run_elsewhere_and_count_once() {
    let net = Loopback::start().await.unwrap();
    let keys = Keys::new(Deployment::new("sched-test").unwrap());
    let cfg = EvalConfig { episodes: 6, k: vec![2], ..EvalConfig::default() };
    let ckpt = CheckpointId::from_sha256(&[9; 32]);
    let requests = plan(&cfg, &ckpt, WirePrior::Gaussian, "", 42);
    let sched = SchedulerConfig {
        episodes_per_job: 2,
        episode_deadline: Duration::from_secs(30),
        timeout: Duration::from_secs(60),
    };

    let mut a = FakeWorker::start(&net, &keys, "a").await;
    let mut b = FakeWorker::start(&net, &keys, "b").await;
    let hub = net.hub.clone();
    let (k2, r2) = (keys.clone(), requests.clone());
    let run = tokio::spawn(async move { run_evaluations(&hub, &k2, &r2, &sched, |_, _| {}).await });

    // A answers one episode of its first job, then dies; its other episode must go to B.
    let job_a = tokio::time::timeout(Duration::from_secs(10), a.jobs.recv()).await.unwrap().unwrap();
    assert_eq!(job_a.episodes.len(), 2);
    let first = job_a.episodes[0].index;
    let orphan = job_a.episodes[1].index;
    a.send(&keys, &result_for(&job_a, first, &a.id)).await;
    // Noise the scheduler must drop: garbage, and a result claiming to come from another worker.
    a.session.put(keys.eval_results(&a.id), b"not a message".to_vec()).await.unwrap();
    a.send(&keys, &result_for(&job_a, first, &b.id)).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    drop(a.token.take());

    // B serves every job it gets, answering each episode twice (a retried publish).
    let mut served = BTreeSet::new();
    while !run.is_finished() {
        let Ok(Some(job)) = tokio::time::timeout(Duration::from_secs(5), b.jobs.recv()).await else { break };
        for e in &job.episodes {
            b.send(&keys, &result_for(&job, e.index, &b.id)).await;
            b.send(&keys, &result_for(&job, e.index, &b.id)).await;
            served.insert(e.index);
        }
    }
    let outcome = tokio::time::timeout(Duration::from_secs(20), run).await.unwrap().unwrap().unwrap();
    assert!(served.contains(&orphan), "the dead worker's unfinished episode was not re-run: {served:?}");
    assert_eq!(outcome.results.len(), 6, "one result per episode");
    let indices: Vec<u32> = outcome.results.iter().map(|r| r.episode).collect();
    assert_eq!(indices, (0..6).collect::<Vec<_>>());
    assert_eq!(outcome.results.iter().find(|r| r.episode == first).unwrap().worker.as_str(), "a");
    assert!(outcome.reassigned >= 1, "{outcome:?}");
    assert!(outcome.duplicates >= 4, "B's repeated results count as duplicates: {outcome:?}");
    assert_eq!(outcome.malformed.get("result/decode"), Some(&1));
    assert_eq!(outcome.malformed.get("result/worker"), Some(&1));
    assert_eq!(outcome.by_worker.get("a"), Some(&1));
    assert_eq!(outcome.by_worker.get("b"), Some(&5));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_worker_is_timed_out_and_nothing_is_lost() {
    let net = Loopback::start().await.unwrap();
    let keys = Keys::new(Deployment::new("sched-stall").unwrap());
    let cfg = EvalConfig { episodes: 2, k: vec![1], ..EvalConfig::default() };
    let requests = plan(&cfg, &CheckpointId::from_sha256(&[3; 32]), WirePrior::Gaussian, "", 1);
    let sched = SchedulerConfig {
        episodes_per_job: 2,
        episode_deadline: Duration::from_millis(800),
        timeout: Duration::from_secs(30),
    };
    // The only worker takes the job and never answers; a second one joins later and answers.
    let mut silent = FakeWorker::start(&net, &keys, "silent").await;
    let hub = net.hub.clone();
    let (k2, r2) = (keys.clone(), requests.clone());
    let run = tokio::spawn(async move { run_evaluations(&hub, &k2, &r2, &sched, |_, _| {}).await });
    let _ = tokio::time::timeout(Duration::from_secs(10), silent.jobs.recv()).await.unwrap().unwrap();
    let mut late = FakeWorker::start(&net, &keys, "late").await;
    // The stalled job is re-sent after its deadline; the late worker gets it.
    let job = tokio::time::timeout(Duration::from_secs(10), late.jobs.recv())
        .await
        .expect("the stalled job was never re-sent")
        .unwrap();
    for e in &job.episodes {
        late.send(&keys, &result_for(&job, e.index, &late.id)).await;
    }
    let outcome = tokio::time::timeout(Duration::from_secs(20), run).await.unwrap().unwrap().unwrap();
    assert_eq!(outcome.results.len(), 2);
    assert!(outcome.results.iter().all(|r| r.worker.as_str() == "late"));
    assert!(outcome.reassigned >= 2);
}
