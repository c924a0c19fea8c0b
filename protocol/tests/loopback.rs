//! Two Zenoh sessions on loopback in one process exchange navifleet messages on keys built by
//! the key module: pub/sub, liveliness, a queryable, and a late joiner's history.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic on failure

use std::time::Duration;

use navifleet_protocol::testkit::{self, Loopback};
use navifleet_protocol::*;
use zenoh::sample::SampleKind;

fn keys() -> Keys {
    Keys::new(Deployment::new("loopback-test").unwrap())
}

fn announcement(worker: &WorkerId) -> ShardAnnouncement {
    let hash = [0x5a; 32];
    ShardAnnouncement {
        worker: worker.clone(),
        incarnation: 11,
        seq: 1,
        sample_config: [7; 32],
        shards: vec![ShardInfo {
            shard: ShardId::from_content_hash(&hash),
            samples: 120,
            content_hash: hash,
            episode: "sim/office/ep-3".into(),
            bytes: 4096,
        }],
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shard_announcement_over_pub_sub() {
    let (trainer, worker) = ztimeout!(testkit::loopback_pair()).unwrap();
    let keys = keys();
    let me = WorkerId::new("worker-1").unwrap();

    let sub = ztimeout!(trainer.declare_subscriber(keys.all_shards())).unwrap();
    let publisher = ztimeout!(TrafficClass::Control.apply(worker.declare_publisher(keys.shards(&me)))).unwrap();
    ztimeout!(wait_matching(&publisher));
    let msg = announcement(&me);
    ztimeout!(publisher.put(encode(&msg).unwrap())).unwrap();

    let sample = ztimeout!(sub.recv_async()).unwrap();
    assert_eq!(keys.parse_shards(sample.key_expr().as_str()).unwrap(), me);
    let got: ShardAnnouncement = decode(&sample.payload().to_bytes()).unwrap();
    assert_eq!(got, msg);
    assert_eq!(sample.priority(), TrafficClass::Control.settings().priority);
}

async fn wait_matching(publisher: &zenoh::pubsub::Publisher<'_>) {
    while !publisher.matching_status().await.unwrap().matching() {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn worker_liveliness_appears_and_disappears() {
    let (trainer, worker) = ztimeout!(testkit::loopback_pair()).unwrap();
    let keys = keys();
    let me = WorkerId::new("worker-2").unwrap();

    let members = ztimeout!(trainer.liveliness().declare_subscriber(keys.workers()).history(true)).unwrap();
    let token = ztimeout!(worker.liveliness().declare_token(keys.worker(&me))).unwrap();

    let joined = ztimeout!(members.recv_async()).unwrap();
    assert_eq!(joined.kind(), SampleKind::Put);
    assert_eq!(keys.parse_worker(joined.key_expr().as_str()).unwrap(), me);

    ztimeout!(token.undeclare()).unwrap();
    let left = ztimeout!(members.recv_async()).unwrap();
    assert_eq!(left.kind(), SampleKind::Delete);
    assert_eq!(keys.parse_worker(left.key_expr().as_str()).unwrap(), me);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn chunk_queryable_answers_a_get() {
    let (holder, fetcher) = ztimeout!(testkit::loopback_pair()).unwrap();
    let keys = keys();
    let id = CheckpointId::from_sha256(&[3; 32]);

    let queryable = ztimeout!(holder.declare_queryable(keys.ckpt_chunks(&id))).unwrap();
    let serve_keys = keys.clone();
    let server = tokio::spawn(async move {
        let query = queryable.recv_async().await.unwrap();
        let (checkpoint, index) = serve_keys.parse_ckpt_chunk(query.key_expr().as_str()).unwrap();
        let chunk = Chunk { checkpoint, index, bytes: vec![index as u8; 1000] };
        let reply = TrafficClass::Bulk.apply(query.reply(query.key_expr().clone(), encode(&chunk).unwrap()));
        reply.await.unwrap();
    });

    let key = keys.ckpt_chunk(&id, 7);
    let replies = loop {
        // The queryable's declaration reaches the fetcher asynchronously: retry until answered.
        let replies = ztimeout!(fetcher.get(key.as_str()).timeout(Duration::from_secs(2))).unwrap();
        if let Ok(reply) = ztimeout!(replies.recv_async()) {
            break reply;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let chunk: Chunk = decode(&replies.result().unwrap().payload().to_bytes()).unwrap();
    assert_eq!((chunk.checkpoint, chunk.index, chunk.bytes.len()), (id, 7, 1000));
    ztimeout!(server).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn late_joiner_gets_latest_checkpoint_from_history() {
    use zenoh_ext::{AdvancedPublisherBuilderExt, AdvancedSubscriberBuilderExt, CacheConfig, HistoryConfig};
    let net = ztimeout!(Loopback::start()).unwrap();
    let keys = keys();
    let publisher =
        ztimeout!(net.hub.declare_publisher(keys.ckpt_latest()).cache(CacheConfig::default().max_samples(1))).unwrap();
    let announce = |step| CheckpointAnnouncement {
        id: CheckpointId::from_sha256(&[step as u8; 32]),
        parent: None,
        step,
        epoch: 0,
        total_size: 10,
        created_at_ms: 0,
        eval: None,
    };
    for step in [1, 2] {
        ztimeout!(publisher.put(encode(&announce(step)).unwrap())).unwrap();
    }

    let agent = ztimeout!(net.join()).unwrap();
    let sub = ztimeout!(agent.declare_subscriber(keys.ckpt_latest()).history(HistoryConfig::default())).unwrap();
    let sample = ztimeout!(sub.recv_async()).unwrap();
    let got: CheckpointAnnouncement = decode(&sample.payload().to_bytes()).unwrap();
    assert_eq!(got, announce(2), "the cache keeps only the newest");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rebooted_robot_learns_its_newest_desired_state_and_drops_foreign_ones() {
    let net = ztimeout!(Loopback::start()).unwrap();
    let keys = keys();
    let robot = RobotId::new("robot-7").unwrap();
    let publisher = ztimeout!(DesiredPublisher::declare(&net.hub, &keys, &robot)).unwrap();
    let desired = |seq| FleetDesired {
        robot: robot.clone(),
        seq,
        checkpoint: CheckpointId::from_sha256(&[seq as u8; 32]),
        rollout: RolloutId::new("r1").unwrap(),
        stage: RolloutStage::Canary,
        swap: SwapPolicy::BetweenEpisodes,
    };
    for seq in [1, 2] {
        ztimeout!(publisher.put(&desired(seq))).unwrap();
    }
    let other = FleetDesired { robot: RobotId::new("robot-8").unwrap(), ..desired(3) };
    assert!(ztimeout!(publisher.put(&other)).is_err(), "a publisher only speaks for its robot");

    // The robot (re)boots after both were published: it gets the newest from the cache.
    let agent = ztimeout!(net.join()).unwrap();
    let mut watcher = ztimeout!(watch_desired(&agent, &keys, &robot)).unwrap();
    assert_eq!(ztimeout!(watcher.next()).unwrap(), desired(2));
    // Live updates follow; a sample addressed to another robot on this key is dropped. (The
    // history came by query: wait until the live subscription has reached the hub too.)
    let stray = ztimeout!(net.hub.declare_publisher(keys.desired(&robot))).unwrap();
    ztimeout!(wait_matching(&stray));
    ztimeout!(stray.put(encode(&other).unwrap())).unwrap();
    ztimeout!(async {
        while watcher.malformed() == 0 {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    });
    ztimeout!(publisher.put(&desired(4))).unwrap();
    assert_eq!(ztimeout!(watcher.next()).unwrap(), desired(4));
    assert_eq!(watcher.malformed(), 1);
    assert!(watcher.try_next().is_none(), "the stray sample was not delivered");
}
