//! The trainer's episode ingest against a scripted agent on in-process loopback sessions:
//! storing and acknowledging, dedupe, refusals (corrupt, not an episode, too large, foreign),
//! conflicts, resume after a disconnect, restart mid-transfer, and index repair.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic: a failure is a test failure

mod ingest_common;

use std::time::Duration;

use ingest_common::*;
use navifleet_protocol::{Deployment, EpisodeId, Keys, RobotId, ShardId, encode, testkit, ztimeout};
use navifleet_trainer::ingest::{EpisodeIngest, IngestConfig, IngestIndex, episode_path};

const WAIT: Duration = Duration::from_secs(10);

fn keys() -> Keys {
    Keys::new(Deployment::new("ingest-test").unwrap())
}

fn robot() -> RobotId {
    RobotId::new("r1").unwrap()
}

fn config(dir: &std::path::Path) -> IngestConfig {
    IngestConfig {
        dir: dir.to_path_buf(),
        max_episode_bytes: 1 << 20,
        chunk_concurrency: 3,
        chunk_timeout_ms: 2000,
        chunk_retries: 1,
        retry_backoff_ms: 10,
        max_concurrent_episodes: 2,
    }
}

/// A trainer session (the hub) and an agent session joined to it.
async fn net() -> (zenoh::Session, zenoh::Session) {
    ztimeout!(testkit::loopback_pair()).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stores_verifies_acknowledges_and_dedupes() {
    init_logs();
    let dir = tempfile::tempdir().unwrap();
    let (trainer, agent) = net().await;
    let ingest = ztimeout!(EpisodeIngest::start(&trainer, keys(), config(dir.path()))).unwrap();
    let fake = FakeAgent::start(&agent, &keys(), &robot(), 1000).await;
    let bytes = episode_bytes(&robot(), "r1-1000-0", 30);
    let offer = fake.hold("r1-1000-0", bytes.clone());
    assert!(offer.size > 3000, "several chunks");
    offer_until(&fake, &offer, WAIT, "the ack", || !fake.acks().is_empty()).await;

    let ack = &fake.acks()[0];
    assert_eq!((&ack.robot, &ack.episode, ack.sha256), (&robot(), &offer.episode, offer.sha256));
    let path = episode_path(dir.path(), &robot(), &offer.episode);
    assert_eq!(std::fs::read(&path).unwrap(), bytes, "stored byte for byte");
    let index = IngestIndex::load(dir.path()).unwrap();
    assert_eq!(index.len(), 1);
    let e = &index[0];
    assert_eq!((&e.robot, &e.episode, e.sha256, e.size), (&robot(), &offer.episode, sha(&bytes), offer.size));
    assert_eq!((e.success, e.interventions, e.checkpoint.clone()), (true, 1, Some(checkpoint())));
    assert_eq!(e.path, path);
    assert_eq!(e.shard(), ShardId::from_content_hash(&sha(&bytes)), "the shard id a worker would announce");
    assert!(e.ingested_at_ms > 0);
    assert_eq!(ingest.episodes(), index);
    assert_eq!(files(dir.path()), [".lock", "r1/r1-1000-0.mcap", "r1/r1-1000-0.mcap.json"]);

    // The ack was lost (or the agent restarted): the re-offer is acknowledged, nothing fetched.
    let served = fake.served();
    offer_until(&fake, &offer, WAIT, "the second ack", || fake.acks().len() >= 2).await;
    assert_eq!(fake.served(), served, "no chunk fetched for a duplicate");
    let s = ingest.stats();
    assert_eq!((s.ingested, s.refused, s.conflicts), (1, 0, 0), "{s:?}");
    assert!(s.duplicates >= 1);
    let expected = (s.ingested + s.duplicates) as usize;
    wait_until(WAIT, "one ack per stored or re-acked offer", || fake.acks().len() == expected).await;
    assert_eq!(s.bytes_received, offer.size);
    assert_eq!(IngestIndex::load(dir.path()).unwrap().len(), 1);
    ztimeout!(ingest.shutdown());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_corrupt_chunk_fails_verification_and_nothing_is_stored_or_acked() {
    init_logs();
    let dir = tempfile::tempdir().unwrap();
    let (trainer, agent) = net().await;
    let ingest = ztimeout!(EpisodeIngest::start(&trainer, keys(), config(dir.path()))).unwrap();
    let fake = FakeAgent::start(&agent, &keys(), &robot(), 1000).await;
    let bytes = episode_bytes(&robot(), "r1-1000-0", 20);
    let offer = fake.hold("r1-1000-0", bytes.clone());

    // Byte 29 is the first letter of the MCAP header's `library` string, which no CRC covers:
    // flipped, the file still opens as an episode, so only the sha256 check can refuse it.
    let mut flipped = bytes.clone();
    assert_eq!(&flipped[29..38], b"navifleet");
    flipped[29] ^= 0x20;
    let probe = tempfile::tempdir().unwrap();
    std::fs::write(probe.path().join("f.mcap"), &flipped).unwrap();
    navifleet_dataset::EpisodeReader::open(probe.path().join("f.mcap")).unwrap();
    fake.set_mode(Mode::FlipCase(29));
    offer_until(&fake, &offer, WAIT, "the hash refusal", || ingest.stats().refused >= 1).await;

    // A flipped byte inside a compressed chunk.
    tokio::time::sleep(Duration::from_millis(300)).await; // let queued re-offers settle
    let before = ingest.stats().refused;
    fake.set_mode(Mode::Corrupt(2));
    offer_until(&fake, &offer, WAIT, "the chunk refusal", || ingest.stats().refused > before).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(fake.acks().is_empty(), "a corrupt file is never acknowledged");
    assert!(IngestIndex::load(dir.path()).unwrap().is_empty());
    assert_eq!(files(dir.path()), [".lock"], "nothing stored, the partial removed");

    // The next offer, served honestly, restarts from nothing and succeeds.
    fake.set_mode(Mode::Honest);
    offer_until(&fake, &offer, WAIT, "the ack", || !fake.acks().is_empty()).await;
    assert_eq!(IngestIndex::load(dir.path()).unwrap()[0].sha256, offer.sha256);
    ztimeout!(ingest.shutdown());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_file_that_is_not_an_episode_is_refused_even_with_the_right_hash() {
    let dir = tempfile::tempdir().unwrap();
    let (trainer, agent) = net().await;
    let ingest = ztimeout!(EpisodeIngest::start(&trainer, keys(), config(dir.path()))).unwrap();
    let fake = FakeAgent::start(&agent, &keys(), &robot(), 1000).await;
    let mut junk = episode_bytes(&robot(), "r1-1000-0", 20);
    junk.truncate(junk.len() - 100); // a cut-off file: the hash in the offer is of these bytes
    let offer = fake.hold("r1-1000-0", junk);
    offer_until(&fake, &offer, WAIT, "the refusal", || ingest.stats().refused >= 1).await;
    assert!(fake.acks().is_empty());
    assert_eq!(files(dir.path()), [".lock"]);

    // An episode file whose metadata names another episode is refused too.
    let other = fake.hold("r1-1000-1", episode_bytes(&robot(), "r1-9999-9", 5));
    tokio::time::sleep(Duration::from_millis(300)).await; // let queued re-offers settle
    let before = ingest.stats().refused;
    offer_until(&fake, &other, WAIT, "the second refusal", || ingest.stats().refused > before).await;
    assert!(fake.acks().is_empty());
    assert_eq!(files(dir.path()), [".lock"]);
    ztimeout!(ingest.shutdown());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn too_large_foreign_and_malformed_offers_are_refused_without_fetching() {
    let dir = tempfile::tempdir().unwrap();
    let (trainer, agent) = net().await;
    let cfg = IngestConfig { max_episode_bytes: 2000, ..config(dir.path()) };
    let ingest = ztimeout!(EpisodeIngest::start(&trainer, keys(), cfg)).unwrap();
    let fake = FakeAgent::start(&agent, &keys(), &robot(), 1000).await;
    let big = fake.hold("r1-1000-0", episode_bytes(&robot(), "r1-1000-0", 20));
    assert!(big.size > 2000);
    offer_until(&fake, &big, WAIT, "the size refusal", || ingest.stats().refused >= 1).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let before = ingest.stats().refused;

    // An offer naming r1 published on r2's key.
    let mut foreign = big.clone();
    foreign.size = 100;
    agent.put(keys().episode_offer(&RobotId::new("r2").unwrap()), encode(&foreign).unwrap()).await.unwrap();
    wait_until(WAIT, "the robot refusal", || ingest.stats().refused > before).await;

    agent.put(keys().episode_offer(&robot()), b"garbage".to_vec()).await.unwrap();
    wait_until(WAIT, "the malformed count", || ingest.stats().malformed == 1).await;
    assert_eq!(fake.served(), 0, "nothing fetched");
    assert!(fake.acks().is_empty());
    assert_eq!(files(dir.path()), [".lock"]);
    ztimeout!(ingest.shutdown());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_episode_id_with_other_content_keeps_the_stored_one() {
    let dir = tempfile::tempdir().unwrap();
    let (trainer, agent) = net().await;
    let ingest = ztimeout!(EpisodeIngest::start(&trainer, keys(), config(dir.path()))).unwrap();
    let fake = FakeAgent::start(&agent, &keys(), &robot(), 1000).await;
    let first = episode_bytes(&robot(), "r1-1000-0", 10);
    let offer = fake.hold("r1-1000-0", first.clone());
    offer_until(&fake, &offer, WAIT, "the ack", || !fake.acks().is_empty()).await;

    tokio::time::sleep(Duration::from_millis(300)).await; // let re-offers and their acks settle
    let acks = fake.acks().len();
    let second = fake.hold("r1-1000-0", episode_bytes(&robot(), "r1-1000-0", 11));
    assert_ne!(second.sha256, offer.sha256);
    offer_until(&fake, &second, WAIT, "the conflict", || ingest.stats().conflicts >= 1).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(fake.acks().len(), acks, "no ack for the conflicting content");
    assert_eq!(std::fs::read(episode_path(dir.path(), &robot(), &offer.episode)).unwrap(), first);
    assert_eq!(IngestIndex::load(dir.path()).unwrap()[0].sha256, offer.sha256);
    ztimeout!(ingest.shutdown());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_transfer_cut_by_a_disconnect_resumes_on_the_next_offer() {
    init_logs();
    let dir = tempfile::tempdir().unwrap();
    let (trainer, agent) = net().await;
    let ingest = ztimeout!(EpisodeIngest::start(&trainer, keys(), config(dir.path()))).unwrap();
    let fake = FakeAgent::start(&agent, &keys(), &robot(), 1000).await;
    let offer = fake.hold("r1-1000-0", episode_bytes(&robot(), "r1-1000-0", 30));
    let chunks = offer.size.div_ceil(1000);
    fake.set_mode(Mode::SilentFrom(4));
    offer_until(&fake, &offer, WAIT, "the pause", || ingest.stats().transfer_failures >= 1).await;
    assert!(fake.acks().is_empty());
    assert_eq!(files(dir.path()), [".lock", "r1/r1-1000-0.mcap.partial"]);
    assert_eq!(ingest.stats().bytes_received, 4000);

    fake.set_mode(Mode::Honest);
    offer_until(&fake, &offer, WAIT, "the ack", || !fake.acks().is_empty()).await;
    let s = ingest.stats();
    assert_eq!(s.bytes_received, offer.size, "the first four chunks were not fetched again: {s:?}");
    assert_eq!(fake.served(), chunks);
    assert_eq!(s.ingested, 1);
    assert_eq!(IngestIndex::load(dir.path()).unwrap()[0].sha256, offer.sha256);
    assert_eq!(files(dir.path()), [".lock", "r1/r1-1000-0.mcap", "r1/r1-1000-0.mcap.json"]);
    ztimeout!(ingest.shutdown());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ingest_restarted_mid_transfer_completes_on_the_next_offer_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    let (trainer, agent) = net().await;
    let fake = FakeAgent::start(&agent, &keys(), &robot(), 1000).await;
    let offer = fake.hold("r1-1000-0", episode_bytes(&robot(), "r1-1000-0", 30));
    let ingest = ztimeout!(EpisodeIngest::start(&trainer, keys(), config(dir.path()))).unwrap();
    fake.set_mode(Mode::SilentFrom(3));
    offer_until(&fake, &offer, WAIT, "the pause", || ingest.stats().transfer_failures >= 1).await;
    ztimeout!(ingest.shutdown());
    assert_eq!(files(dir.path()), [".lock", "r1/r1-1000-0.mcap.partial"]);

    let ingest = ztimeout!(EpisodeIngest::start(&trainer, keys(), config(dir.path()))).unwrap();
    assert_eq!(files(dir.path()), [".lock"], "the interrupted transfer is removed on start");
    fake.set_mode(Mode::Honest);
    offer_until(&fake, &offer, WAIT, "the ack", || !fake.acks().is_empty()).await;
    offer_until(&fake, &offer, WAIT, "the re-ack", || fake.acks().len() >= 2).await;
    let s = ingest.stats();
    assert_eq!((s.ingested, s.bytes_received), (1, offer.size), "{s:?}");
    let expected = (1 + s.duplicates) as usize;
    wait_until(WAIT, "one ack per stored or re-acked offer", || fake.acks().len() == expected).await;
    assert_eq!(IngestIndex::load(dir.path()).unwrap().len(), 1);
    assert_eq!(files(dir.path()), [".lock", "r1/r1-1000-0.mcap", "r1/r1-1000-0.mcap.json"]);
    ztimeout!(ingest.shutdown());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn many_robots_and_episodes_are_each_ingested_once() {
    let dir = tempfile::tempdir().unwrap();
    let (trainer, agent) = net().await;
    let ingest = ztimeout!(EpisodeIngest::start(&trainer, keys(), config(dir.path()))).unwrap();
    let mut fakes = Vec::new();
    for r in ["r1", "r2"] {
        let robot = RobotId::new(r).unwrap();
        let fake = FakeAgent::start(&agent, &keys(), &robot, 700).await;
        let offers: Vec<_> = (0..3)
            .map(|i| {
                let id = format!("{r}-1000-{i}");
                fake.hold(&id, episode_bytes(&robot, &id, 8 + i))
            })
            .collect();
        fakes.push((fake, offers));
    }
    // Offer everything several times, as agents re-offering would; two transfer slots only.
    for _ in 0..3 {
        for (fake, offers) in &fakes {
            for o in offers {
                fake.offer(o).await;
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    for _ in 0..50 {
        if ingest.stats().ingested == 6 {
            break;
        }
        for (fake, offers) in &fakes {
            for o in offers {
                fake.offer(o).await;
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let s = ingest.stats();
    assert_eq!(s.ingested, 6, "{s:?}");
    let index = IngestIndex::load(dir.path()).unwrap();
    assert_eq!(index.len(), 6);
    for (fake, offers) in &fakes {
        for o in offers {
            let e = index.iter().find(|e| e.robot == fake.robot && e.episode == o.episode).unwrap();
            assert_eq!(e.sha256, o.sha256);
            assert_eq!(navifleet_dataset::file_sha256(&e.path).unwrap(), o.sha256);
        }
    }
    ztimeout!(ingest.shutdown());
}

#[test]
fn open_repairs_what_a_crash_left() {
    let dir = tempfile::tempdir().unwrap();
    let r = robot();
    let rdir = dir.path().join("r1");
    std::fs::create_dir_all(&rdir).unwrap();
    // A file stored without its record (a record lost): rebuilt from the file.
    let bytes = episode_bytes(&r, "r1-1-0", 9);
    std::fs::write(rdir.join("r1-1-0.mcap"), &bytes).unwrap();
    // A record whose file never got renamed in (crash before the rename): dropped.
    let ghost = episode_bytes(&r, "r1-1-1", 3);
    std::fs::write(rdir.join("r1-1-1.mcap"), &ghost).unwrap();
    {
        let index = IngestIndex::open(dir.path()).unwrap();
        assert_eq!(index.len(), 2);
    }
    std::fs::remove_file(rdir.join("r1-1-1.mcap")).unwrap();
    // An interrupted transfer, a stale temporary, and a file that is not an episode.
    std::fs::write(rdir.join("r1-1-2.mcap.partial"), b"half").unwrap();
    std::fs::write(rdir.join(".r1-1-0.mcap.json.tmp-1-0"), b"{").unwrap();
    std::fs::write(rdir.join("r1-1-3.mcap"), b"garbage").unwrap();

    let index = IngestIndex::open(dir.path()).unwrap();
    assert_eq!(index.len(), 1);
    let e = index.get(&r, &EpisodeId::new("r1-1-0").unwrap()).unwrap();
    assert_eq!(e.sha256, sha(&bytes));
    assert!(e.success, "from the file's metadata");
    assert_eq!(e.interventions, 1, "counted from the file");
    assert_eq!(e.checkpoint, Some(checkpoint()));
    drop(index);
    assert_eq!(files(dir.path()), [".lock", "r1/r1-1-0.mcap", "r1/r1-1-0.mcap.json", "r1/r1-1-3.mcap.quarantine"]);
    assert_eq!(IngestIndex::load(dir.path()).unwrap().len(), 1);
}
