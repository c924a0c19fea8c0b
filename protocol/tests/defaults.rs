//! The default network settings work on one machine: a hub (`Role::Hub` defaults, listening on
//! tcp/127.0.0.1:7447) and two members (`NetworkConfig::default()`) find each other with no
//! flags at all, and the commented default config file is exactly the default.
//! Needs port 7447 free on 127.0.0.1.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic on failure

use std::time::Duration;

use navifleet_protocol::*;
use zenoh::sample::SampleKind;

#[test]
fn commented_default_file_is_the_default() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/network.toml")).unwrap();
    let net: NetworkConfig = toml::from_str(&text).unwrap();
    assert_eq!(net, NetworkConfig::default());
    net.validate().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hub_and_members_with_defaults_find_each_other() {
    let keys = Keys::new(Deployment::new("defaults-test").unwrap());
    // Members first: they must keep retrying until the hub is up.
    let a = ztimeout!(open_session(&NetworkConfig::default())).unwrap();
    let b = ztimeout!(open_session(&NetworkConfig::default())).unwrap();
    let hub = match ztimeout!(open_session(&NetworkConfig::for_role(Role::Hub))) {
        Ok(hub) => hub,
        Err(e) => panic!("cannot open the hub on {}: is the port taken? {e}", network::DEFAULT_HUB_ENDPOINT),
    };

    // The hub sees a member's liveliness.
    let w = WorkerId::new("w-default").unwrap();
    let members = ztimeout!(hub.liveliness().declare_subscriber(keys.workers()).history(true)).unwrap();
    let _token = ztimeout!(a.liveliness().declare_token(keys.worker(&w))).unwrap();
    let seen = ztimeout!(Duration::from_secs(20), members.recv_async()).unwrap();
    assert_eq!((seen.kind(), keys.parse_worker(seen.key_expr().as_str()).unwrap()), (SampleKind::Put, w.clone()));

    // Member to member, neither configured with the other's address.
    let sub = ztimeout!(b.declare_subscriber(keys.all_progress())).unwrap();
    let beat =
        WorkerProgress { worker: w.clone(), seq: 1, leases: vec![], samples_sent: 0, queue_depth: 0, uptime_ms: 5 };
    let payload = encode(&beat).unwrap();
    let got = ztimeout!(Duration::from_secs(20), async {
        loop {
            a.put(keys.progress(&w), payload.clone()).await.unwrap();
            if let Ok(Ok(s)) = tokio::time::timeout(Duration::from_millis(100), sub.recv_async()).await {
                break s;
            }
        }
    });
    assert_eq!(decode::<WorkerProgress>(&got.payload().to_bytes()).unwrap(), beat);
}
