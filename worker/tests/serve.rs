//! `navifleet-worker serve` end to end: the real binary as a child process, joined to a hub
//! session opened here that plays the trainer. Every check compares against what the data plane
//! contract (docs/data-plane.md, "Worker") says, with samples recomputed independently from the
//! same files.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

mod common;

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use common::*;
use navifleet_dataset::{Dataset, DatasetConfig, ImageSize, Sample, SampleConfig, file_sha256};
use navifleet_protocol::testkit::Loopback;
use navifleet_protocol::*;
use tokio::sync::mpsc::{UnboundedReceiver, unbounded_channel};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::sample::SampleKind;

/// The sample configuration of every test: small images, a shorter context than the default,
/// so the digest also shows that the `[sample]` section of the config file was applied.
fn sample_config() -> SampleConfig {
    SampleConfig { context_size: 2, image_size: ImageSize { width: 32, height: 24 }, ..SampleConfig::default() }
}

/// One episode file the worker should serve, and what the announcement must say about it.
struct ShardFile {
    path: PathBuf,
    info: ShardInfo,
}

/// Episodes and a serve config, made once per test binary.
struct Fixture {
    data: PathBuf,
    config: PathBuf,
    shards: Vec<ShardFile>,
}

fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let dir = fresh_dir("serve");
        let sim = small_sim_config(&dir);
        let data = dir.join("data");
        let nested = data.join("nested");
        synth(&nested, &sim, &["--image-size", "64x48", "--threads", "2"]).ok();
        let files = episodes_in(&nested);
        assert_eq!(files.len(), 3);
        // Not served: a cut-off recording and a file that is not an episode.
        let bytes = std::fs::read(&files[0]).unwrap();
        std::fs::write(data.join("cut.mcap.partial"), &bytes[..bytes.len() / 2]).unwrap();
        std::fs::write(data.join("broken.mcap"), b"not an episode").unwrap();
        let config = dir.join("serve.toml");
        std::fs::write(
            &config,
            "announce_interval_ms = 300\nheartbeat_ms = 100\nmax_queued_samples = 64\n\
             [sample]\ncontext_size = 2\nimage_size = { width = 32, height = 24 }\n",
        )
        .unwrap();
        let shards = files
            .into_iter()
            .map(|path| {
                let ds = dataset(&path);
                let hash = file_sha256(&path).unwrap();
                let info = ShardInfo {
                    shard: ShardId::from_content_hash(&hash),
                    samples: ds.index().samples_of(0).len() as u32,
                    content_hash: hash,
                    episode: ds.episodes()[0].meta().episode_id.clone(),
                    bytes: std::fs::metadata(&path).unwrap().len(),
                };
                assert!(info.samples >= 12, "episode too short for the tests: {}", info.samples);
                ShardFile { path, info }
            })
            .collect();
        Fixture { data, config, shards }
    })
}

/// A dataset over one file alone: a sample must not depend on which other files a worker holds.
fn dataset(path: &std::path::Path) -> Dataset {
    Dataset::open(&[path.to_path_buf()], DatasetConfig { sample: sample_config(), ..DatasetConfig::default() }).unwrap()
}

/// What the worker must send for `s`, built here from the dataset sample.
fn expected_wire(s: Sample, shard: &ShardId, index: u32) -> WireSample {
    let image = s.image_size.chw_len();
    WireSample {
        id: SampleRef { shard: shard.clone(), index },
        frames: (s.obs_images.len() / image) as u8,
        height: s.image_size.height as u16,
        width: s.image_size.width as u16,
        obs: s.obs_images,
        goal: s.goal_image,
        waypoints: (s.actions.len() / 2) as u8,
        actions: s.actions,
        distance: s.distance,
        goal_is_negative: s.goal_is_negative,
        action_mask: s.action_mask,
        action_category: s.action_category,
        goal_pos: s.goal_pos,
    }
}

/// A subscriber whose samples go to an unbounded channel, so a test that is busy elsewhere
/// never blocks the hub session's receive path.
async fn subscribe(hub: &zenoh::Session, key: String) -> (Subscriber<()>, UnboundedReceiver<zenoh::sample::Sample>) {
    let (tx, rx) = unbounded_channel();
    let sub = ztimeout!(hub.declare_subscriber(key).callback(move |s| {
        let _ = tx.send(s);
    }))
    .unwrap();
    (sub, rx)
}

async fn wait_matching(p: &Publisher<'_>) {
    ztimeout!(async {
        while !p.matching_status().await.unwrap().matching() {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    });
}

/// The worker under test and the trainer-side sessions around it. Kills the child on drop.
struct Worker {
    child: Child,
    net: Loopback,
    keys: Keys,
    id: WorkerId,
    incarnation: u64,
    stdout: UnboundedReceiver<String>,
    stderr_file: PathBuf,
    shards: UnboundedReceiver<zenoh::sample::Sample>,
    progress: UnboundedReceiver<zenoh::sample::Sample>,
    batches: UnboundedReceiver<zenoh::sample::Sample>,
    members: UnboundedReceiver<zenoh::sample::Sample>,
    lease_pub: Publisher<'static>,
    credit_pub: Publisher<'static>,
    _subs: Vec<Subscriber<()>>,
}

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Worker {
    /// Starts `serve` on the fixture with the test config plus `extra` flags, waits for its
    /// ready line and for its lease and credit subscribers to be reachable.
    async fn start(name: &str, extra: &[&str]) -> Worker {
        let f = fixture();
        let want: u64 = f.shards.iter().map(|s| u64::from(s.info.samples)).sum();
        Self::start_in(name, &f.data, &format!("serving 3 shards ({want} samples)"), extra).await
    }

    /// [`Worker::start`] serving `data`, whose ready line must start with `ready_prefix`.
    async fn start_in(name: &str, data: &std::path::Path, ready_prefix: &str, extra: &[&str]) -> Worker {
        let f = fixture();
        let net = ztimeout!(Loopback::start()).unwrap();
        let keys = Keys::new(Deployment::new(format!("serve-{name}-{}", std::process::id())).unwrap());
        let id = WorkerId::new(format!("w-{name}")).unwrap();
        let (s1, shards) = subscribe(&net.hub, keys.shards(&id)).await;
        let (s2, progress) = subscribe(&net.hub, keys.progress(&id)).await;
        let (s3, batches) = subscribe(&net.hub, keys.all_batches()).await;
        let (tx, members) = unbounded_channel();
        let s4 =
            ztimeout!(net.hub.liveliness().declare_subscriber(keys.worker(&id)).history(true).callback(move |s| {
                let _ = tx.send(s);
            }))
            .unwrap();

        let stderr_file = fresh_dir(&format!("serve-{name}")).join("stderr.log");
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_navifleet-worker"));
        for (k, _) in std::env::vars() {
            if k.starts_with("NAVIFLEET_") || k == "RUST_LOG" {
                cmd.env_remove(k);
            }
        }
        let deployment = keys.deployment().as_str().to_owned();
        let mut args = vec!["serve", "--data", s(data), "--config", s(&f.config), "--id", id.as_str()];
        args.extend_from_slice(&["--threads", "2", "--connect", &net.endpoint, "--listen", "tcp/127.0.0.1:0"]);
        args.extend_from_slice(&["--deployment", &deployment]);
        args.extend_from_slice(extra);
        let mut child = cmd
            .args(&args)
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&stderr_file).unwrap())
            .spawn()
            .unwrap();
        let out = child.stdout.take().unwrap();
        let (tx, mut stdout) = unbounded_channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let ready = ztimeout!(Duration::from_secs(30), stdout.recv());
        let ready = ready.unwrap_or_else(|| {
            panic!("serve exited before it was ready:\n{}", std::fs::read_to_string(&stderr_file).unwrap())
        });
        assert!(ready.starts_with(ready_prefix) && ready.ends_with(&format!("as worker {id}")), "{ready}");

        let lease_pub = ztimeout!(TrafficClass::Control.apply(net.hub.declare_publisher(keys.lease(&id)))).unwrap();
        let credit_pub = ztimeout!(TrafficClass::Control.apply(net.hub.declare_publisher(keys.credit(&id)))).unwrap();
        wait_matching(&lease_pub).await;
        wait_matching(&credit_pub).await;
        Worker {
            child,
            net,
            keys,
            id,
            incarnation: 0,
            stdout,
            stderr_file,
            shards,
            progress,
            batches,
            members,
            lease_pub,
            credit_pub,
            _subs: vec![s1, s2, s3, s4],
        }
    }

    /// The next announcement; also learns the worker's incarnation from it.
    async fn announcement(&mut self) -> ShardAnnouncement {
        let s = ztimeout!(self.shards.recv()).unwrap();
        let a: ShardAnnouncement = decode(&s.payload().to_bytes()).unwrap();
        assert_eq!(a.worker, self.id);
        self.incarnation = a.incarnation;
        a
    }

    fn grant(&self, lease: u64, shard: &ShardId, indices: Vec<u32>, max_batch: u32, seed: u64) -> LeaseGrant {
        LeaseGrant {
            lease,
            incarnation: self.incarnation,
            epoch: 3,
            shard: shard.clone(),
            indices,
            deadline_ms: 60_000,
            seed,
            max_batch_samples: max_batch,
        }
    }

    async fn send_grant(&self, g: &LeaseGrant) {
        ztimeout!(self.lease_pub.put(encode(g).unwrap())).unwrap();
    }

    async fn send_revoke(&self, lease: u64) {
        let r = LeaseRevoke { lease, reason: "test".into() };
        ztimeout!(self.lease_pub.put(encode(&r).unwrap())).unwrap();
    }

    async fn send_credit(&self, lease: Option<u64>, granted: u64) {
        let c = Credit { incarnation: self.incarnation, trainer: 1, lease, granted };
        ztimeout!(self.credit_pub.put(encode(&c).unwrap())).unwrap();
    }

    /// The next batch, with its raw payload; checks the key names this worker and the lease.
    async fn batch(&mut self) -> (SampleBatch, Vec<u8>) {
        let s = ztimeout!(self.batches.recv()).unwrap();
        let bytes = s.payload().to_bytes().into_owned();
        let b: SampleBatch = decode(&bytes).unwrap();
        assert_eq!(self.keys.parse_batch(s.key_expr().as_str()).unwrap(), (self.id.clone(), b.lease));
        assert_eq!(b.worker, self.id);
        assert_eq!(s.priority(), TrafficClass::Bulk.settings().priority);
        (b, bytes)
    }

    /// Batches until `n` samples of `lease` arrived (no other lease's batch may come meanwhile).
    async fn samples(&mut self, lease: u64, n: usize) -> Vec<SampleBatch> {
        let (mut got, mut batches) = (0, vec![]);
        while got < n {
            let (b, _) = self.batch().await;
            assert_eq!(b.lease, lease, "a batch of another lease arrived");
            got += b.samples.len();
            batches.push(b);
        }
        assert_eq!(got, n, "more samples than expected");
        batches
    }

    /// Asserts that no batch arrives for `d`.
    async fn no_batch_for(&mut self, d: Duration) {
        if let Ok(Some(s)) = tokio::time::timeout(d, self.batches.recv()).await {
            let b: SampleBatch = decode(&s.payload().to_bytes()).unwrap();
            panic!("unexpected batch: lease {} seq {} with {} samples", b.lease, b.seq, b.samples.len());
        }
    }

    /// The next message on the progress key that is not a heartbeat.
    async fn outcome(&mut self) -> AnyMessage {
        loop {
            let s = ztimeout!(self.progress.recv()).unwrap();
            match decode_any(&s.payload().to_bytes()).unwrap() {
                AnyMessage::WorkerProgress(_) => continue,
                other => return other,
            }
        }
    }

    /// The next heartbeat.
    async fn heartbeat(&mut self) -> WorkerProgress {
        loop {
            let s = ztimeout!(self.progress.recv()).unwrap();
            if let AnyMessage::WorkerProgress(p) = decode_any(&s.payload().to_bytes()).unwrap() {
                return p;
            }
        }
    }

    /// Waits for a heartbeat satisfying `f`, panicking after a few seconds.
    async fn heartbeat_where(&mut self, f: impl Fn(&WorkerProgress) -> bool) -> WorkerProgress {
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            let p = self.heartbeat().await;
            if f(&p) {
                return p;
            }
            assert!(Instant::now() < deadline, "no heartbeat matched; last: {p:?}");
        }
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr_file).unwrap_or_default()
    }
}

fn done(lease: u64, worker: &WorkerId, batches: u32, samples: u64) -> AnyMessage {
    AnyMessage::LeaseDone(LeaseDone { lease, worker: worker.clone(), batches, samples })
}

/// The expected samples of `indices` of a shard, from a dataset over that file alone.
fn expected(file: &ShardFile, indices: &[u32], seed: u64, epoch: u64) -> Vec<WireSample> {
    let mut ds = dataset(&file.path);
    indices
        .iter()
        .map(|&i| expected_wire(ds.shard_sample(0, i as usize, seed, epoch).unwrap(), &file.info.shard, i))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn announces_every_shard_and_serves_a_lease_byte_for_byte() {
    let f = fixture();
    let mut w = Worker::start("exact", &[]).await;

    let first = w.announcement().await;
    assert_eq!(first.sample_config, sample_config().digest());
    assert_ne!(first.sample_config, SampleConfig::default().digest());
    let mut got = first.shards.clone();
    got.sort_by(|a, b| a.shard.cmp(&b.shard));
    let mut want: Vec<ShardInfo> = f.shards.iter().map(|s| s.info.clone()).collect();
    want.sort_by(|a, b| a.shard.cmp(&b.shard));
    assert_eq!(got, want, "every episode file, and nothing else, is a shard");
    let again = w.announcement().await;
    assert!(again.seq > first.seq && again.incarnation == first.incarnation && again.shards == first.shards);

    // Indices out of order, and a seed for which they include a negative (sent with no goal).
    let file = &f.shards[1];
    let n = file.info.samples;
    let indices: Vec<u32> = (0..n).rev().step_by(2).take(10).collect();
    let seed = (0..500u64)
        .find(|&seed| expected(file, &indices, seed, 3).iter().any(|s| s.goal_is_negative))
        .expect("some seed gives a negative");
    let want = expected(file, &indices, seed, 3);
    assert!(want.iter().any(|s| s.goal_is_negative && s.goal.is_empty() && s.goal_pos == [0.0; 2]));

    w.send_credit(None, 1000).await;
    w.send_grant(&w.grant(7, &file.info.shard, indices.clone(), 4, seed)).await;
    let mut sent = vec![];
    for (seq, len) in [(0, 4), (1, 4), (2, 2)] {
        let (b, bytes) = w.batch().await;
        assert_eq!((b.lease, b.seq, b.samples.len()), (7, seq, len));
        let start = sent.len();
        let exact = SampleBatch { lease: 7, worker: w.id.clone(), seq, samples: want[start..start + len].to_vec() };
        assert_eq!(b, exact, "batch {seq} differs from Dataset::shard_sample");
        assert_eq!(bytes, encode(&exact).unwrap(), "batch {seq} is not byte for byte the expected encoding");
        sent.extend(b.samples);
    }
    assert_eq!(sent.iter().map(|s| s.id.index).collect::<Vec<_>>(), indices);
    assert_eq!(w.outcome().await, done(7, &w.id, 3, 10));

    // Heartbeats: increasing seq, the totals, no lease left.
    let a = w.heartbeat_where(|p| p.samples_sent == 10).await;
    let b = w.heartbeat().await;
    assert_eq!(a.worker, w.id);
    assert!(b.seq > a.seq && b.uptime_ms >= a.uptime_ms, "{a:?} then {b:?}");
    assert!(b.leases.is_empty() && b.queue_depth == 0, "{b:?}");
}

/// With `--rescan-ms`, an episode copied into the data folder is served without a restart: a new
/// incarnation announces it and serves its samples (the path ingested fleet episodes take).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rescanning_worker_serves_episodes_that_arrive_later() {
    let f = fixture();
    let data = fresh_dir("serve-rescan-data").join("data");
    std::fs::create_dir_all(&data).unwrap();
    let mut w = Worker::start_in("rescan", &data, "serving 0 shards (0 samples)", &["--rescan-ms", "200"]).await;
    let first = w.announcement().await;
    assert!(first.shards.is_empty(), "{first:?}");

    // A recording in progress is not served; the finished file (renamed into place) is.
    let file = &f.shards[2];
    let bytes = std::fs::read(&file.path).unwrap();
    std::fs::write(data.join("fleet-1.mcap.partial"), &bytes[..bytes.len() / 3]).unwrap();
    std::fs::write(data.join("fleet-1.mcap.tmp"), &bytes).unwrap();
    std::fs::rename(data.join("fleet-1.mcap.tmp"), data.join("fleet-1.mcap")).unwrap();
    let next = loop {
        let a = w.announcement().await;
        if a.incarnation != first.incarnation {
            break a;
        }
        assert!(a.shards.is_empty());
    };
    assert_eq!(next.shards, vec![file.info.clone()], "exactly the new episode");
    // The new incarnation serves it, byte for byte.
    let indices: Vec<u32> = (0..4).collect();
    w.send_credit(None, 100).await;
    w.send_grant(&w.grant(11, &file.info.shard, indices.clone(), 4, 5)).await;
    let (b, _) = w.batch().await;
    assert_eq!(b.samples, expected(file, &indices, 5, 3));
    assert!(w.stderr().contains("the data directories changed"), "{}", w.stderr());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn credit_stops_sending_exactly_and_more_credit_resumes() {
    let f = fixture();
    let mut w = Worker::start("credit", &[]).await;
    w.announcement().await;
    let file = &f.shards[0];
    let indices: Vec<u32> = (0..6).flat_map(|i| [11 - i, i]).collect();
    let want = expected(file, &indices, 11, 3);

    w.send_grant(&w.grant(1, &file.info.shard, indices.clone(), 5, 11)).await;
    w.no_batch_for(Duration::from_millis(500)).await; // no credit yet
    w.send_credit(None, 3).await;
    let mut all = w.samples(1, 3).await;
    w.no_batch_for(Duration::from_millis(600)).await;
    // Heartbeats queue up here: take the first that reports the 3 sent samples.
    let p = w.heartbeat_where(|p| p.samples_sent == 3).await;
    assert_eq!(p.leases, [LeaseProgress { lease: 1, sent: 3 }]);
    let p = w.heartbeat_where(|p| p.queue_depth > 0).await;
    assert_eq!((p.samples_sent, p.leases.len()), (3, 1), "built samples wait for credit: {p:?}");

    w.send_credit(None, 2).await; // smaller than what was granted: changes nothing
    w.send_credit(None, 8).await;
    all.extend(w.samples(1, 5).await);
    w.no_batch_for(Duration::from_millis(500)).await;

    // A lease credit applies too: the worker-level one is now ample, the lease's one is 10.
    w.send_credit(Some(1), 10).await;
    w.send_credit(None, 1000).await;
    all.extend(w.samples(1, 2).await);
    w.no_batch_for(Duration::from_millis(500)).await;
    w.send_credit(Some(1), 12).await;
    all.extend(w.samples(1, 2).await);

    let seqs: Vec<u32> = all.iter().map(|b| b.seq).collect();
    assert_eq!(seqs, (0..all.len() as u32).collect::<Vec<_>>());
    assert!(all.iter().all(|b| b.samples.len() <= 5));
    let samples: Vec<WireSample> = all.iter().flat_map(|b| b.samples.clone()).collect();
    assert_eq!(samples, want, "resuming after credit keeps the lease's order");
    assert_eq!(w.outcome().await, done(1, &w.id, all.len() as u32, 12));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_grants_are_ignored_or_refused_and_revoke_stops_a_lease() {
    let f = fixture();
    let mut w = Worker::start("grants", &[]).await;
    w.announcement().await;
    let file = &f.shards[2];
    let n = file.info.samples;

    // Another incarnation's grant and credit are ignored.
    let mut stale = w.grant(10, &file.info.shard, vec![0, 1], 8, 1);
    stale.incarnation = w.incarnation.wrapping_add(1);
    w.send_grant(&stale).await;
    let c = Credit { incarnation: w.incarnation.wrapping_add(1), trainer: 1, lease: None, granted: 1000 };
    ztimeout!(w.credit_pub.put(encode(&c).unwrap())).unwrap();
    // Unknown shard and out-of-range index: refused, not retryable.
    let unknown = ShardId::from_content_hash(&[0xee; 32]);
    w.send_grant(&w.grant(11, &unknown, vec![0], 8, 1)).await;
    let AnyMessage::LeaseFailed(e) = w.outcome().await else { panic!("expected LeaseFailed") };
    assert_eq!((e.lease, e.retryable, &e.worker), (11, false, &w.id));
    w.send_grant(&w.grant(12, &file.info.shard, vec![0, n], 8, 1)).await;
    let AnyMessage::LeaseFailed(e) = w.outcome().await else { panic!("expected LeaseFailed") };
    assert_eq!((e.lease, e.retryable), (12, false));
    assert!(e.reason.contains("out of range"), "{}", e.reason);

    // Lease 13 gets 4 samples, then is revoked: nothing more of it, whatever the credit.
    w.send_grant(&w.grant(13, &file.info.shard, (0..n).collect(), 2, 1)).await;
    w.no_batch_for(Duration::from_millis(400)).await; // the stale credit gave nothing
    w.send_credit(None, 4).await;
    let b13 = w.samples(13, 4).await;
    assert_eq!(b13.iter().map(|b| b.seq).collect::<Vec<_>>(), [0, 1]);
    w.send_revoke(13).await;
    w.heartbeat_where(|p| p.leases.is_empty() && p.queue_depth == 0).await;

    // Lease 14, granted twice (the copy is ignored), is served once.
    let g14 = w.grant(14, &file.info.shard, vec![3, 1, 2], 8, 5);
    w.send_grant(&g14).await;
    w.send_grant(&g14).await;
    w.send_credit(None, 1000).await;
    let b14 = w.samples(14, 3).await;
    assert_eq!(b14.iter().flat_map(|b| b.samples.clone()).collect::<Vec<_>>(), expected(file, &[3, 1, 2], 5, 3));
    assert_eq!(w.outcome().await, done(14, &w.id, 1, 3));
    w.no_batch_for(Duration::from_millis(600)).await;
    let p = w.heartbeat().await;
    assert_eq!((p.samples_sent, p.leases.len()), (7, 0), "{p:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage_is_dropped_and_sigterm_withdraws_the_token_and_exits_cleanly() {
    let f = fixture();
    let mut w = Worker::start("garbage", &[]).await;
    w.announcement().await;
    let joined = ztimeout!(w.members.recv()).unwrap();
    assert_eq!(joined.kind(), SampleKind::Put);

    let file = &f.shards[0];
    let grant = encode(&w.grant(1, &file.info.shard, vec![0, 1, 2], 2, 9)).unwrap();
    let credit = Credit { incarnation: w.incarnation, trainer: 1, lease: None, granted: 1 };
    let mut bad_version = grant.clone();
    bad_version[2] = 99;
    let lease_garbage: Vec<Vec<u8>> = vec![
        b"garbage".to_vec(),
        grant[..grant.len() - 3].to_vec(),
        encode(&credit).unwrap(), // a valid message of a kind that does not belong on this key
        bad_version,
    ];
    let credit_garbage: Vec<Vec<u8>> =
        vec![vec![0], encode(&LeaseRevoke { lease: 1, reason: "x".into() }).unwrap(), vec![0xa5; 70_000]];
    for g in &lease_garbage {
        ztimeout!(w.lease_pub.put(g.clone())).unwrap();
    }
    for g in &credit_garbage {
        ztimeout!(w.credit_pub.put(g.clone())).unwrap();
    }

    // Still serving.
    ztimeout!(w.lease_pub.put(grant)).unwrap();
    w.send_credit(None, 100).await;
    let batches = w.samples(1, 3).await;
    assert_eq!(batches.len(), 2);
    assert_eq!(w.outcome().await, done(1, &w.id, 2, 3));

    let pid = w.child.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let signalled = Instant::now();
    let left = ztimeout!(Duration::from_secs(5), w.members.recv()).unwrap();
    assert_eq!(left.kind(), SampleKind::Delete);
    let took = signalled.elapsed();
    assert!(took < Duration::from_secs(2), "token withdrawn only after {took:?}");
    let status = ztimeout!(Duration::from_secs(10), async {
        loop {
            if let Some(status) = w.child.try_wait().unwrap() {
                break status;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    });
    assert_eq!(status.code(), Some(0), "stderr:\n{}", w.stderr());
    let report = ztimeout!(w.stdout.recv()).unwrap();
    let dropped = lease_garbage.len() + credit_garbage.len();
    assert!(report.starts_with("serve: worker w-garbage stopped"), "{report}");
    assert!(report.contains("3 samples in 2 batches"), "{report}");
    assert!(report.contains(&format!("{dropped} malformed messages dropped")), "{report}");
    let stderr = w.stderr();
    assert!(stderr.contains("dropping a message"), "{stderr}");
    assert!(stderr.contains("skipping") && stderr.contains("broken.mcap"), "{stderr}");
    assert!(stderr.contains("cut.mcap.partial"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn announces_when_the_trainer_appears_and_drops_leases_when_it_leaves() {
    let f = fixture();
    // A flag beats the file's 300 ms: announcements now come only when the trainer appears.
    let mut w = Worker::start("trainer", &["--announce-interval-ms", "60000"]).await;
    let trainer = ztimeout!(w.net.hub.liveliness().declare_token(w.keys.trainer())).unwrap();
    let announced = Instant::now();
    let a = loop {
        let a = w.announcement().await;
        if a.seq >= 1 {
            break a;
        }
    };
    assert!(announced.elapsed() < Duration::from_secs(3));
    assert_eq!(a.shards.len(), 3);

    // A lease held without credit is dropped when the trainer's token goes away.
    w.send_grant(&w.grant(1, &f.shards[0].info.shard, vec![0, 1, 2, 3], 2, 1)).await;
    w.heartbeat_where(|p| p.leases.len() == 1).await;
    ztimeout!(trainer.undeclare()).unwrap();
    w.heartbeat_where(|p| p.leases.is_empty() && p.queue_depth == 0).await;

    let _trainer = ztimeout!(w.net.hub.liveliness().declare_token(w.keys.trainer())).unwrap();
    let b = w.announcement().await;
    assert!(b.seq > a.seq);
    w.send_credit(None, 100).await;
    w.no_batch_for(Duration::from_millis(500)).await;
}

#[test]
fn exit_with_parent_stops_an_orphaned_worker() {
    let f = fixture();
    let bin = env!("CARGO_BIN_EXE_navifleet-worker");
    // `sh` starts the worker in the background, prints its pid and exits a moment later: the
    // worker is re-parented and must notice.
    let script = format!(
        "{bin} serve --data {} --config {} --id w-orphan --deployment orphan-{} --no-connect \
         --listen tcp/127.0.0.1:0 --threads 1 --exit-with-parent >/dev/null 2>&1 & echo $!; sleep 0.5",
        s(&f.data),
        s(&f.config),
        std::process::id()
    );
    let out = Command::new("sh").args(["-c", &script]).output().unwrap();
    let pid = String::from_utf8(out.stdout).unwrap().trim().to_owned();
    assert!(!pid.is_empty(), "no pid printed");
    let alive = || Command::new("kill").args(["-0", &pid]).stderr(Stdio::null()).status().unwrap().success();
    let orphaned = Instant::now();
    while alive() && orphaned.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(50));
    }
    let still = alive();
    if still {
        let _ = Command::new("kill").args(["-KILL", &pid]).status();
    }
    assert!(!still, "the orphaned worker still runs after {:?}", orphaned.elapsed());
}
