//! Agent → trainer over in-process loopback Zenoh: the real [`Uploader`] against the real
//! trainer [`EpisodeIngest`], with episodes recorded through the spool.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic: a failure is a test failure

mod upload_common;

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use navifleet_agent::upload::{UploadConfig, Uploader};
use navifleet_dataset::EpisodeReader;
use navifleet_protocol::{
    Deployment, EpisodeAck, EpisodeChunk, EpisodeId, EpisodeOffer, Keys, RobotId, decode, encode, testkit, ztimeout,
};
use navifleet_trainer::ingest::{EpisodeIngest, IngestConfig, IngestIndex};
use upload_common::*;

const WAIT: Duration = Duration::from_secs(15);

fn keys() -> Keys {
    Keys::new(Deployment::new("upload-test").unwrap())
}

fn upload_config() -> UploadConfig {
    UploadConfig {
        chunk_size: 1000,
        offer_interval_ms: 100,
        max_offer_interval_ms: 500,
        round_ms: 50,
        ..UploadConfig::default()
    }
}

fn ingest_config(dir: &Path) -> IngestConfig {
    IngestConfig { dir: dir.to_path_buf(), chunk_timeout_ms: 2000, retry_backoff_ms: 10, ..IngestConfig::default() }
}

async fn wait_until(what: &str, mut cond: impl FnMut() -> bool) {
    let start = tokio::time::Instant::now();
    while !cond() {
        assert!(start.elapsed() < WAIT, "timed out after {WAIT:?} waiting for: {what}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// A trainer (hub) session and an agent session joined to it.
async fn net() -> (zenoh::Session, zenoh::Session) {
    ztimeout!(testkit::loopback_pair()).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn episodes_reach_the_trainer_and_leave_the_spool() {
    init_logs();
    let (spool_dir, ingest_dir) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (trainer, agent) = net().await;
    let spool = open(spool_dir.path());
    let a = record(&spool, "r1-1000-0", 25);
    let b = record(&spool, "r1-1000-1", 6);
    let ingest = ztimeout!(EpisodeIngest::start(&trainer, keys(), ingest_config(ingest_dir.path()))).unwrap();
    let uploader = ztimeout!(Uploader::start(&agent, keys(), robot(), spool.clone(), upload_config())).unwrap();
    wait_until("both episodes acknowledged", || spool.pending().is_empty()).await;

    // One more while running: offered at once, without waiting for a backoff.
    let c = record(&spool, "r1-1000-2", 4);
    wait_until("the third acknowledged", || spool.pending().is_empty()).await;

    let index = IngestIndex::load(ingest_dir.path()).unwrap();
    assert_eq!(index.len(), 3);
    for ep in [&a, &b, &c] {
        let e = index.iter().find(|e| e.episode == ep.episode).unwrap();
        assert_eq!((&e.robot, e.sha256, e.size), (&robot(), ep.sha256, ep.size));
        assert_eq!((e.success, e.interventions, e.checkpoint.clone()), (true, 2, Some(checkpoint())));
        assert_eq!(sha(&e.path), ep.sha256, "the stored file is the robot's file");
        assert_eq!(e.path, ingest_dir.path().join("r1").join(format!("{}.mcap", ep.episode)));
        EpisodeReader::open(&e.path).unwrap();
    }
    assert_eq!(spool.usage().bytes, 0);
    assert!(!a.path.exists() && !b.path.exists() && !c.path.exists());
    // The spool empties inside the ack handler, just before it counts the ack.
    wait_until("the acks counted", || uploader.stats().acked == 3).await;
    let (u, i) = (uploader.stats(), ingest.stats());
    assert_eq!(u.bytes_served, a.size + b.size + c.size, "every byte served once: {u:?}");
    assert_eq!((i.ingested, i.refused, i.conflicts), (3, 0, 0), "{i:?}");
    ztimeout!(uploader.shutdown());
    ztimeout!(ingest.shutdown());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_ack_leads_to_a_reoffer_that_is_deduped_and_acked_again() {
    init_logs();
    let (spool_dir, copy_dir, ingest_dir) =
        (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (trainer, agent) = net().await;
    let spool = open(spool_dir.path());
    let ep = record(&spool, "r1-2000-0", 10);
    // The robot's disk as it would be had the ack been lost: the episode still spooled.
    for name in ["r1-2000-0.mcap", "r1-2000-0.mcap.json"] {
        std::fs::copy(spool_dir.path().join(name), copy_dir.path().join(name)).unwrap();
    }
    let ingest = ztimeout!(EpisodeIngest::start(&trainer, keys(), ingest_config(ingest_dir.path()))).unwrap();
    let uploader = ztimeout!(Uploader::start(&agent, keys(), robot(), spool.clone(), upload_config())).unwrap();
    wait_until("acknowledged", || spool.pending().is_empty()).await;
    ztimeout!(uploader.shutdown());
    drop(spool);

    // The agent restarts with the episode still in its spool.
    let spool = open(copy_dir.path());
    assert_eq!(spool.pending()[0].sha256, ep.sha256);
    let uploader = ztimeout!(Uploader::start(&agent, keys(), robot(), spool.clone(), upload_config())).unwrap();
    wait_until("acknowledged again", || spool.pending().is_empty()).await;
    wait_until("the ack counted", || uploader.stats().acked == 1).await;
    let (u, i) = (uploader.stats(), ingest.stats());
    assert_eq!(u.bytes_served, 0, "a duplicate is not transferred again: {u:?}");
    assert_eq!(i.ingested, 1, "ingested once: {i:?}");
    assert!(i.duplicates >= 1, "{i:?}");
    assert_eq!(IngestIndex::load(ingest_dir.path()).unwrap().len(), 1);
    ztimeout!(uploader.shutdown());
    ztimeout!(ingest.shutdown());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recording_cut_off_by_a_crash_is_recovered_and_uploaded() {
    init_logs();
    let (live_dir, spool_dir, ingest_dir) =
        (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    // What a crash leaves on disk: the partial as it stands mid-recording (two closed chunks),
    // then bytes of a chunk that was being written.
    {
        let live = open(live_dir.path());
        let rec = start(&live, "r1-3000-0", 47);
        let mut bytes = std::fs::read(live_dir.path().join("r1-3000-0.mcap.partial")).unwrap();
        bytes.extend_from_slice(&[0x06, 0x20, 0, 0, 0, 0, 0, 0, 0, 0xaa, 0xbb]);
        std::fs::write(spool_dir.path().join("r1-3000-0.mcap.partial"), bytes).unwrap();
        drop(rec);
    }
    let spool = open(spool_dir.path());
    assert_eq!(spool.open_report().recovered, 1);
    let ep = spool.pending()[0].clone();
    assert!(ep.recovered && !ep.success);

    let (trainer, agent) = net().await;
    let ingest = ztimeout!(EpisodeIngest::start(&trainer, keys(), ingest_config(ingest_dir.path()))).unwrap();
    let uploader = ztimeout!(Uploader::start(&agent, keys(), robot(), spool.clone(), upload_config())).unwrap();
    wait_until("acknowledged", || spool.pending().is_empty()).await;
    let index = IngestIndex::load(ingest_dir.path()).unwrap();
    assert_eq!(index.len(), 1);
    let e = &index[0];
    assert_eq!((e.sha256, e.success, e.interventions), (ep.sha256, false, 2));
    assert_eq!(EpisodeReader::open(&e.path).unwrap().len(), 40, "every tick of the closed chunks");
    ztimeout!(uploader.shutdown());
    ztimeout!(ingest.shutdown());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn acks_and_chunk_queries_that_do_not_fit_change_nothing() {
    init_logs();
    let spool_dir = tempfile::tempdir().unwrap();
    let (trainer, agent) = net().await;
    let spool = open(spool_dir.path());
    let ep = record(&spool, "r1-4000-0", 8);
    let uploader = ztimeout!(Uploader::start(&agent, keys(), robot(), spool.clone(), upload_config())).unwrap();
    let k = keys();

    // An offer arrives with what the spool says.
    let offers: Arc<Mutex<Vec<EpisodeOffer>>> = Arc::default();
    let o = offers.clone();
    let _sub = trainer
        .declare_subscriber(k.all_episode_offers())
        .callback(move |s| o.lock().unwrap().push(decode(&s.payload().to_bytes()).unwrap()))
        .await
        .unwrap();
    wait_until("an offer", || !offers.lock().unwrap().is_empty()).await;
    let offer = offers.lock().unwrap()[0].clone();
    assert_eq!((&offer.robot, &offer.episode, offer.sha256, offer.size), (&robot(), &ep.episode, ep.sha256, ep.size));
    assert_eq!((offer.chunk_size, offer.success, offer.interventions), (1000, true, 2));

    // Wrong hash, another robot's ack on our key, garbage: nothing deleted.
    let ack_key = k.episode_ack(&robot());
    let mut wrong = ep.sha256;
    wrong[31] ^= 1;
    let bad = EpisodeAck { robot: robot(), episode: ep.episode.clone(), sha256: wrong };
    trainer.put(ack_key.clone(), encode(&bad).unwrap()).await.unwrap();
    let other = EpisodeAck { robot: RobotId::new("r2").unwrap(), episode: ep.episode.clone(), sha256: ep.sha256 };
    trainer.put(ack_key.clone(), encode(&other).unwrap()).await.unwrap();
    let unknown = EpisodeAck { robot: robot(), episode: EpisodeId::new("r1-9-9").unwrap(), sha256: ep.sha256 };
    trainer.put(ack_key.clone(), encode(&unknown).unwrap()).await.unwrap();
    trainer.put(ack_key.clone(), b"garbage".to_vec()).await.unwrap();
    wait_until("acks ignored", || uploader.stats().acks_ignored == 3 && uploader.stats().malformed == 1).await;
    assert!(ep.path.exists());
    assert_eq!(spool.pending().len(), 1);

    // Chunk queries: a real one, an index past the end, an unknown episode.
    let get = |key: String| {
        let t = trainer.clone();
        async move {
            let replies = t.get(key).timeout(Duration::from_secs(2)).await.unwrap();
            let mut out = Vec::new();
            while let Ok(r) = replies.recv_async().await {
                out.push(
                    r.result()
                        .map(|s| s.payload().to_bytes().to_vec())
                        .map_err(|e| e.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_default()),
                );
            }
            out
        }
    };
    let replies = get(k.episode_chunk(&robot(), &ep.episode, 1)).await;
    let chunk: EpisodeChunk = decode(replies[0].as_ref().unwrap()).unwrap();
    assert_eq!((chunk.index, chunk.bytes.clone()), (1, spool.read_chunk(&ep.episode, 1000, 1000).unwrap()));
    let past = ep.size.div_ceil(1000) as u32;
    let replies = get(k.episode_chunk(&robot(), &ep.episode, past)).await;
    assert!(replies[0].as_ref().is_err_and(|e| e.contains("outside")), "{replies:?}");
    let replies = get(k.episode_chunk(&robot(), &EpisodeId::new("r1-9-9").unwrap(), 0)).await;
    assert!(replies[0].as_ref().is_err_and(|e| e.contains("not pending")), "{replies:?}");
    assert_eq!(uploader.stats().chunk_errors, 2);

    // The matching ack deletes it.
    let good = EpisodeAck { robot: robot(), episode: ep.episode.clone(), sha256: ep.sha256 };
    trainer.put(ack_key, encode(&good).unwrap()).await.unwrap();
    wait_until("deleted", || spool.pending().is_empty()).await;
    assert!(!ep.path.exists());
    assert_eq!(uploader.stats().acked, 1);

    // After shutdown nothing answers.
    ztimeout!(uploader.shutdown());
    record(&spool, "r1-4000-1", 2);
    assert!(get(k.episode_chunk(&robot(), &EpisodeId::new("r1-4000-1").unwrap(), 0)).await.is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn offers_back_off_while_no_trainer_takes_them() {
    let spool_dir = tempfile::tempdir().unwrap();
    let (trainer, agent) = net().await;
    let spool = open(spool_dir.path());
    record(&spool, "r1-5000-0", 3);
    let count = Arc::new(AtomicU64::new(0));
    let c = count.clone();
    let _sub = trainer
        .declare_subscriber(keys().all_episode_offers())
        .callback(move |_| {
            c.fetch_add(1, Ordering::Relaxed);
        })
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await; // the subscriber reaches the agent
    let uploader = ztimeout!(Uploader::start(&agent, keys(), robot(), spool.clone(), upload_config())).unwrap();
    tokio::time::sleep(Duration::from_millis(2000)).await;
    // Offers at 0, 0.1, 0.3, 0.7, 1.2, 1.7 s (doubling from 100 ms, capped at 500 ms): about 6.
    // Without backoff, one per 50 ms round would be 40.
    let n = count.load(Ordering::Relaxed);
    assert!((3..=9).contains(&n), "{n} offers in 2 s");
    assert_eq!(uploader.stats().offered, n);
    ztimeout!(uploader.shutdown());
}
