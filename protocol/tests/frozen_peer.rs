//! The default lease detects a frozen peer: a child process (this test binary, re-run as a
//! member with `NetworkConfig` defaults) declares a worker liveliness token and is then stopped
//! with SIGSTOP, so its socket stays open but it sends nothing. The hub must see the token
//! withdrawn within about the 3 s lease (Zenoh's own default would take ~10 s).

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic on failure

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use navifleet_protocol::testkit::listen_endpoint;
use navifleet_protocol::*;
use zenoh::sample::SampleKind;

const CHILD_ENV: &str = "NAVIFLEET_FROZEN_PEER_HUB";

fn keys() -> Keys {
    Keys::new(Deployment::new("frozen-peer-test").unwrap())
}

/// Kills the child however the test ends (SIGKILL also ends a stopped process).
struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The child's side: a no-op unless started by the parent test.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frozen_peer_child() {
    let Ok(hub) = std::env::var(CHILD_ENV) else { return };
    let net = NetworkConfig { connect: vec![hub], ..NetworkConfig::default() };
    let session = open_session(&net).await.unwrap();
    navifleet_protocol::testkit::wait_connected(&session).await;
    let _token = session.liveliness().declare_token(keys().worker(&WorkerId::new("frozen").unwrap())).await.unwrap();
    println!("ready");
    tokio::time::sleep(Duration::from_secs(60)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frozen_peer_is_detected_within_the_lease() {
    let hub_net = NetworkConfig { listen: vec!["tcp/127.0.0.1:0".into()], ..NetworkConfig::for_role(Role::Hub) };
    let hub = ztimeout!(open_session(&hub_net)).unwrap();
    let endpoint = ztimeout!(listen_endpoint(&hub)).unwrap();
    let members = ztimeout!(hub.liveliness().declare_subscriber(keys().workers()).history(true)).unwrap();

    let child = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "frozen_peer_child", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, &endpoint)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut child = KillOnDrop(child);
    let stdout = child.0.stdout.take().unwrap();
    let ready = tokio::task::spawn_blocking(move || {
        BufReader::new(stdout).lines().map_while(Result::ok).any(|line| line.contains("ready"))
    });
    assert!(ztimeout!(Duration::from_secs(30), ready).unwrap(), "child never became ready");

    let joined = ztimeout!(members.recv_async()).unwrap();
    assert_eq!(joined.kind(), SampleKind::Put);

    let status = Command::new("kill").args(["-STOP", &child.0.id().to_string()]).status().unwrap();
    assert!(status.success(), "kill -STOP failed");
    let frozen_at = Instant::now();
    let left = ztimeout!(Duration::from_secs(15), members.recv_async()).unwrap();
    let took = frozen_at.elapsed();
    assert_eq!(left.kind(), SampleKind::Delete);
    println!("frozen peer's token withdrawn after {took:?} (lease {} ms)", network::DEFAULT_LEASE_MS);
    assert!(took < Duration::from_millis(network::DEFAULT_LEASE_MS + 2000), "took {took:?}");
}
