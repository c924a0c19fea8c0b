//! Test kit for navifleet's network tests (feature `testkit`): loopback sessions on free ports
//! with multicast off, and [`ztimeout!`](crate::ztimeout) so no awaited step can hang a test run.
//!
//! ```no_run
//! # async fn demo() -> navifleet_protocol::Result<()> {
//! use navifleet_protocol::{testkit, ztimeout};
//! let net = ztimeout!(testkit::Loopback::start())?;
//! let a = ztimeout!(net.join())?;
//! let b = ztimeout!(net.join())?;
//! # Ok(()) }
//! ```
//!
//! Panicking on a timeout is deliberate: this is test code, and the panic is the failure report.
//!
//! [`python_has`] is the one gate of every test whose other side is a Python package (the
//! independent implementations that prove our files and wire formats interoperate).

use std::future::IntoFuture;
use std::time::Duration;

use crate::error::{Error, Result};
use crate::network::{NetworkConfig, open_session};

/// Default bound on one awaited test step.
pub const STEP_TIMEOUT: Duration = Duration::from_secs(10);

/// Awaits `fut` for at most `limit`; panics naming `what` if it takes longer.
pub async fn within<F: IntoFuture>(limit: Duration, what: &str, fut: F) -> F::Output {
    match tokio::time::timeout(limit, fut).await {
        Ok(out) => out,
        Err(_) => panic!("timed out after {limit:?}: {what}"),
    }
}

/// Awaits a future with a timeout ([`STEP_TIMEOUT`] unless given), panicking with the expression
/// and location if it expires: `ztimeout!(session.get(key))`, `ztimeout!(Duration::from_secs(1), rx.recv())`.
#[macro_export]
macro_rules! ztimeout {
    ($limit:expr, $fut:expr) => {
        $crate::testkit::within($limit, concat!(stringify!($fut), " at ", file!(), ":", line!()), $fut).await
    };
    ($fut:expr) => {
        $crate::ztimeout!($crate::testkit::STEP_TIMEOUT, $fut)
    };
}

/// A peer-mode config on loopback: listens on a free port, connects to `connect`, no scouting
/// beyond gossip, a short lease so tests see a dead peer quickly.
pub fn loopback_config(connect: Vec<String>) -> NetworkConfig {
    NetworkConfig {
        listen: vec!["tcp/127.0.0.1:0".to_owned()],
        connect,
        multicast_scouting: false,
        lease_ms: 1000,
        ..NetworkConfig::default()
    }
}

/// The first TCP locator a session listens on, as a connectable endpoint string.
pub async fn listen_endpoint(session: &zenoh::Session) -> Result<String> {
    let locators = session.info().locators().await;
    locators
        .iter()
        .map(|l| l.to_string())
        .find(|l| l.starts_with("tcp/"))
        .ok_or_else(|| Error::config("listen", format!("session listens on no tcp endpoint: {locators:?}")))
}

/// A loopback network: a hub session and a way for more sessions to join it.
pub struct Loopback {
    /// The hub, listening on a free loopback port.
    pub hub: zenoh::Session,
    /// The hub's endpoint, for configs of other nodes (e.g. child processes).
    pub endpoint: String,
}

impl Loopback {
    /// Opens the hub.
    pub async fn start() -> Result<Self> {
        let hub = open_session(&loopback_config(vec![])).await?;
        let endpoint = listen_endpoint(&hub).await?;
        Ok(Self { hub, endpoint })
    }

    /// A config that joins this network (for a node under test that opens its own session).
    pub fn member_config(&self) -> NetworkConfig {
        loopback_config(vec![self.endpoint.clone()])
    }

    /// Opens a session that joins the hub and waits until it is connected.
    pub async fn join(&self) -> Result<zenoh::Session> {
        let session = open_session(&self.member_config()).await?;
        wait_connected(&session).await;
        Ok(session)
    }
}

/// Waits until `session` has at least one peer or router (peer-mode connects complete in the
/// background); bounded by [`STEP_TIMEOUT`].
pub async fn wait_connected(session: &zenoh::Session) {
    within(STEP_TIMEOUT, "session connects to a peer", async {
        loop {
            let peers = session.info().peers_zid().await.count() + session.info().routers_zid().await.count();
            if peers > 0 {
                return;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await
}

/// Opens two connected loopback sessions (the first listens, the second connects).
pub async fn loopback_pair() -> Result<(zenoh::Session, zenoh::Session)> {
    let net = Loopback::start().await?;
    let b = net.join().await?;
    Ok((net.hub, b))
}

/// True when `python3 -c "import <modules>"` works. Without them the calling test should return
/// early: it skips loudly, unless `NAVIFLEET_REQUIRE_PY=1` (CI, `ops/test.sh`), where this panics
/// naming `pip_packages`, so that no interop test passes there by skipping.
pub fn python_has(test: &str, modules: &str, pip_packages: &str) -> bool {
    let ok = std::process::Command::new("python3")
        .args(["-c", &format!("import {modules}")])
        .output()
        .is_ok_and(|o| o.status.success());
    if ok {
        return true;
    }
    let required = std::env::var("NAVIFLEET_REQUIRE_PY").is_ok_and(|v| v == "1");
    assert!(!required, "{test}: NAVIFLEET_REQUIRE_PY=1 but python3 lacks {modules} (pip install {pip_packages})");
    // Written to the stderr handle, not with eprintln!, so the test harness does not swallow it.
    use std::io::Write;
    let _ = writeln!(
        std::io::stderr(),
        "\n!!!!!!!! SKIPPED {test}: python3 lacks {modules} (pip install {pip_packages}); \
         set NAVIFLEET_REQUIRE_PY=1 to make this a failure !!!!!!!!\n"
    );
    false
}
