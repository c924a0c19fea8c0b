//! The data plane across processes: real `navifleet-worker serve` children on a loopback Zenoh
//! network feed the trainer's `DistributedLoader` (in this process), while workers are killed,
//! frozen, added, and a hostile peer sends garbage. The reference for every run is the
//! `LocalLoader` over the same files: the distributed epoch must equal it batch for batch, byte
//! for byte — which is exactly-once delivery, the deterministic order, and worker-independent
//! samples in one comparison.

#![allow(clippy::unwrap_used, clippy::expect_used)]
// test code: a panic is the failure report
// Each test holds `exclusive()` (a std mutex) across its awaits on purpose: the tests run on
// separate runtimes and threads, and the lock only serialises them.
#![allow(clippy::await_holding_lock)]

use std::collections::HashSet;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use navifleet_dataset::{DatasetConfig, SampleConfig};
use navifleet_protocol::testkit::Loopback;
use navifleet_protocol::{Deployment, Keys, TrafficClass, WorkerId, ztimeout};
use navifleet_tests::{Proc, deployment, episode_groups, exclusive, spawn_worker};
use navifleet_trainer::loader::{Batch, DistributedLoader, LoaderConfig, LoaderError, LoaderState, LocalLoader};

/// Three folders of four episodes (different worlds each).
fn groups() -> Vec<PathBuf> {
    episode_groups(3, 4)
}

fn loader_config(min_workers: usize) -> LoaderConfig {
    LoaderConfig {
        seed: 11,
        batch_size: 16,
        window: 96,
        shuffle_block: 256,
        worker_outstanding: 32,
        worker_credit: 24,
        max_batch_samples: 8,
        catalogue_settle_ms: 800,
        min_workers,
        ..LoaderConfig::default()
    }
}

/// The reference epoch: the in-process loader over the same files.
fn local_epoch(dirs: &[PathBuf], epoch: u64) -> Vec<Batch> {
    let mut local = LocalLoader::open(dirs, DatasetConfig::default(), loader_config(1), 2).unwrap();
    local.begin(&LoaderState::fresh(11, epoch)).unwrap();
    let mut out = Vec::new();
    while let Some(b) = local.next_batch().unwrap() {
        out.push(b);
    }
    out
}

fn ids(batches: &[Batch]) -> Vec<(String, u32)> {
    batches.iter().flat_map(|b| b.samples.iter().map(|s| (s.id.shard.to_string(), s.id.index))).collect()
}

/// Asserts `got` is the reference epoch, with a readable message on the first difference.
fn assert_same_epoch(got: &[Batch], want: &[Batch]) {
    let (g, w) = (ids(got), ids(want));
    assert_eq!(g.iter().collect::<HashSet<_>>().len(), g.len(), "a sample was delivered twice");
    assert_eq!(g.len(), w.len(), "delivered {} samples, the epoch has {}", g.len(), w.len());
    if let Some(i) = (0..g.len()).find(|&i| g[i] != w[i]) {
        panic!("order differs at position {i}: got {:?}, want {:?}", g[i], w[i]);
    }
    for (a, b) in got.iter().zip(want) {
        assert_eq!(a, b, "batch at {} differs in content", a.first);
    }
}

struct Trainer {
    net: Loopback,
    keys: Keys,
    deployment: String,
    logs: tempfile::TempDir,
}

impl Trainer {
    async fn start(tag: &str) -> Self {
        navifleet_tests::init_logging();
        let deployment = deployment(tag);
        let net = ztimeout!(Loopback::start()).unwrap();
        let keys = Keys::new(Deployment::new(deployment.as_str()).unwrap());
        Self { net, keys, deployment, logs: tempfile::tempdir().unwrap() }
    }

    fn worker(&self, id: &str, data: &[PathBuf]) -> Proc {
        spawn_worker(id, &self.deployment, &self.net.endpoint, data, self.logs.path())
    }

    fn loader(&self, cfg: LoaderConfig) -> DistributedLoader {
        DistributedLoader::start(self.net.hub.clone(), self.keys.clone(), cfg, &SampleConfig::default()).unwrap()
    }
}

/// Takes batches until the epoch ends, spending `step` per batch (a training step) and calling
/// `each(batch_no)` after every one (faults).
async fn drain(loader: &mut DistributedLoader, step: Duration, mut each: impl FnMut(usize)) -> Vec<Batch> {
    let mut out = Vec::new();
    loop {
        match ztimeout!(Duration::from_secs(60), loader.next_batch()) {
            Ok(Some(b)) => {
                out.push(b);
                tokio::time::sleep(step).await;
                each(out.len());
            }
            Ok(None) => return out,
            Err(e) => panic!("epoch failed after {} batches: {e}", out.len()),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_workers_one_killed_one_joining_deliver_every_sample_once() {
    let _one_at_a_time = exclusive();
    let g = groups();
    let want = local_epoch(&g, 0);
    let t = Trainer::start("kill").await;
    // Every folder is on two workers, so losing any one keeps every shard reachable.
    let mut w1 = t.worker("w1", &[g[0].clone(), g[1].clone()]);
    let _w2 = t.worker("w2", &[g[1].clone(), g[2].clone()]);
    let _w3 = t.worker("w3", &[g[2].clone(), g[0].clone()]);
    let mut loader = t.loader(loader_config(3));
    let info = ztimeout!(Duration::from_secs(30), loader.begin(&LoaderState::fresh(11, 0))).unwrap();
    assert_eq!(info.samples as usize, ids(&want).len());

    let total = want.len();
    let mut w4 = None;
    let got = drain(&mut loader, Duration::from_millis(40), |n| {
        if n == total / 4 {
            w1.signal("KILL");
        }
        if n == total / 3 {
            w4 = Some(t.worker("w4", &g));
        }
    })
    .await;
    assert_same_epoch(&got, &want);
    let stats = loader.stats();
    println!("{stats:#?}");
    assert!(stats.worker_losses.get("left").copied().unwrap_or(0) >= 1, "w1's death was not noticed");
    assert!(stats.delivered_by.get("w4").copied().unwrap_or(0) > 0, "the joining worker took no lease");
    w1.kill();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frozen_worker_is_detected_within_3_s_and_its_leases_reassigned() {
    let _one_at_a_time = exclusive();
    let g = groups();
    let want = local_epoch(&g, 1);
    let t = Trainer::start("stop").await;
    let w1 = t.worker("w1", &g);
    let _w2 = t.worker("w2", &g);
    let mut loader = t.loader(loader_config(2));
    ztimeout!(Duration::from_secs(30), loader.begin(&LoaderState::fresh(11, 1))).unwrap();

    let mut stopped_at = None;
    let mut detected = None;
    let mut got = Vec::new();
    loop {
        match ztimeout!(Duration::from_secs(60), loader.next_batch()) {
            Ok(Some(b)) => got.push(b),
            Ok(None) => break,
            Err(e) => panic!("epoch failed: {e}"),
        }
        tokio::time::sleep(Duration::from_millis(30)).await;
        if got.len() == 3 {
            w1.signal("STOP");
            stopped_at = Some(Instant::now());
        }
        if detected.is_none()
            && let Some(at) = stopped_at
            && loader.stats().worker_losses.get("stalled").copied().unwrap_or(0) > 0
        {
            detected = Some(at.elapsed());
        }
    }
    // The epoch may end before the probe saw it; then look once more.
    if detected.is_none() && loader.stats().worker_losses.contains_key("stalled") {
        detected = stopped_at.map(|t| t.elapsed());
    }
    assert_same_epoch(&got, &want);
    let detected = detected.expect("the frozen worker was never detected");
    println!("frozen worker detected after {detected:?}");
    assert!(detected < Duration::from_secs(3), "detection took {detected:?}");
    w1.signal("CONT");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_worker_and_three_give_the_same_order_and_resume_continues_it() {
    let _one_at_a_time = exclusive();
    let g = groups();
    let want = local_epoch(&g, 2);

    // One worker holding everything.
    let t1 = Trainer::start("one").await;
    let _solo = t1.worker("solo", &g);
    let mut loader = t1.loader(loader_config(1));
    ztimeout!(Duration::from_secs(30), loader.begin(&LoaderState::fresh(11, 2))).unwrap();
    let one = drain(&mut loader, Duration::ZERO, |_| {}).await;
    assert_same_epoch(&one, &want);
    drop(loader);

    // Three workers with a third each, a hostile peer, and a stop + resume half way.
    let t3 = Trainer::start("three").await;
    let _ws: Vec<Proc> = (0..3).map(|i| t3.worker(&format!("p{i}"), &[g[i].clone()])).collect();
    let hostile = ztimeout!(t3.net.join()).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let spam = {
        let (keys, stop) = (t3.keys.clone(), stop.clone());
        tokio::spawn(async move {
            let p0 = WorkerId::new("p0").unwrap();
            let mut n = 0u32;
            while !stop.load(Ordering::Relaxed) {
                let junk = vec![n as u8; (n % 40) as usize];
                for key in [keys.batch(&p0, u64::from(n)), keys.progress(&p0), keys.shards(&p0)] {
                    let _ = TrafficClass::Control.apply(hostile.put(key, junk.clone())).await;
                }
                // A well-formed envelope header claiming a huge body.
                let mut lie = b"NF\x01\x00\x0a\x00".to_vec();
                lie.extend_from_slice(&u32::MAX.to_le_bytes());
                let _ = hostile.put(keys.batch(&p0, 1), lie).await;
                n += 1;
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        })
    };
    let mut first = t3.loader(loader_config(3));
    let info = ztimeout!(Duration::from_secs(30), first.begin(&LoaderState::fresh(11, 2))).unwrap();
    let half = want.len() / 2;
    let mut got = Vec::new();
    while got.len() < half {
        got.push(ztimeout!(first.next_batch()).unwrap().expect("epoch ended early"));
    }
    let saved = first.state().to_json();
    let malformed = first.stats().malformed_total();
    drop(first);

    let state = LoaderState::from_json(&saved).unwrap();
    let cursor = got.last().map(|b| b.first + b.len() as u64).unwrap();
    assert_eq!((state.epoch, state.cursor, state.catalogue.as_str()), (2, cursor, info.catalogue.as_str()));
    let mut resumed = t3.loader(loader_config(3));
    let again = ztimeout!(Duration::from_secs(30), resumed.begin(&state)).unwrap();
    assert_eq!(again.start, state.cursor);
    got.extend(drain(&mut resumed, Duration::ZERO, |_| {}).await);
    stop.store(true, Ordering::Relaxed);
    spam.await.unwrap();

    assert_same_epoch(&got, &want);
    assert_eq!(ids(&got), ids(&one), "three workers gave another order than one");
    let malformed = malformed + resumed.stats().malformed_total();
    println!("malformed messages dropped: {malformed}, {:?}", resumed.stats().malformed);
    assert!(malformed > 0, "the hostile peer's garbage was not even seen");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_epoch_whose_shards_lose_every_worker_fails_naming_them() {
    let _one_at_a_time = exclusive();
    let g = groups();
    let t = Trainer::start("lost").await;
    let _keep = t.worker("keep", &[g[0].clone()]);
    let mut lose = t.worker("lose", &[g[1].clone()]);
    let cfg = LoaderConfig { unreachable_timeout_ms: 1500, ..loader_config(2) };
    let mut loader = t.loader(cfg);
    ztimeout!(Duration::from_secs(30), loader.begin(&LoaderState::fresh(11, 0))).unwrap();
    ztimeout!(loader.next_batch()).unwrap().expect("a first batch");
    lose.kill();
    let err = loop {
        match ztimeout!(Duration::from_secs(30), loader.next_batch()) {
            Ok(Some(_)) => continue,
            Ok(None) => panic!("the epoch ended although a shard group was lost"),
            Err(e) => break e,
        }
    };
    let LoaderError::ShardsUnreachable { shards, missing, .. } = &err else { panic!("unexpected error: {err}") };
    println!("{err}");
    let lost = navifleet_dataset::find_episodes(&[g[1].clone()]).unwrap().episodes.len();
    assert_eq!(shards.len(), lost, "every episode of the lost folder is named");
    assert!(*missing > 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_synchronous_training_loop_can_use_the_blocking_api() {
    let _one_at_a_time = exclusive();
    let g = groups();
    let want = local_epoch(&g[..1], 3);
    let t = Trainer::start("blocking").await;
    let _w = t.worker("b1", &g[..1]);
    let mut loader = t.loader(loader_config(1));
    // A plain thread, as a Burn training loop would be: no runtime context there.
    let got = std::thread::spawn(move || {
        loader.blocking_begin(&LoaderState::fresh(11, 3)).unwrap();
        let mut out = Vec::new();
        while let Some(b) = loader.blocking_next_batch().unwrap() {
            out.push(b);
        }
        (out, loader.state())
    });
    let (got, state) =
        ztimeout!(Duration::from_secs(60), tokio::task::spawn_blocking(move || got.join().unwrap())).unwrap();
    assert_same_epoch(&got, &want);
    assert!(state.epoch_done() && state.continuation() == LoaderState::fresh(11, 4));
}
