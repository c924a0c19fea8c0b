//! Zenoh session setup: [`NetworkConfig`] (what navifleet lets you set, with defaults that work
//! on one machine) turned into a `zenoh::Config` in exactly one place, [`zenoh_config`].
//!
//! # Defaults: a hub on a well-known loopback port
//!
//! One node, the *hub* (the trainer), listens on `tcp/127.0.0.1:7447` ([`DEFAULT_HUB_ENDPOINT`]).
//! Every other node (workers, agents, tools) is a *member*: it connects to the hub and listens
//! on `tcp/127.0.0.1:0` (a free port). All run in peer mode; Zenoh's gossip scouting, which
//! travels over the established sessions, tells members about each other, so they form a full
//! mesh and a member can query another member directly (a checkpoint from a peer that has it).
//! Multicast scouting is off: it reaches beyond the machine and across deployments, and on
//! many hosts multicast is not even routed; loopback-only by default means nothing is exposed
//! until a deployment says so (ops configs listen on real interfaces, with TLS).
//! Port 7447 is Zenoh's registered port; a machine that also runs `zenohd` puts navifleet in
//! client mode against it (`--mode client --connect tcp/127.0.0.1:7447`) or moves the hub
//! (`--listen`/`--connect`).
//!
//! Members retry the hub in the background (peer mode does not fail when the hub is not up yet)
//! and reconnect when it restarts. The link lease is 3000 ms (Zenoh's default is 10 s), so a
//! frozen peer (SIGSTOP, hung host: no TCP FIN) loses its liveliness tokens within about 3 s.

use std::path::PathBuf;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Where the hub listens and members connect by default.
pub const DEFAULT_HUB_ENDPOINT: &str = "tcp/127.0.0.1:7447";
/// Where members listen by default: loopback, any free port.
pub const DEFAULT_MEMBER_LISTEN: &str = "tcp/127.0.0.1:0";
/// Default link lease: a peer that sends nothing (not even keep-alives) for this long is gone.
pub const DEFAULT_LEASE_MS: u64 = 3000;

/// Zenoh node mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Peer to peer (default): one machine or a LAN without a router.
    #[default]
    Peer,
    /// Through a `zenohd` router (many machines, robots behind NAT): connect is required.
    Client,
    /// A router itself (rare for navifleet nodes; `zenohd` is the usual router).
    Router,
}

impl Mode {
    fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

/// Which default endpoints a node starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The node others connect to (the trainer): listens on [`DEFAULT_HUB_ENDPOINT`].
    Hub,
    /// Everyone else: connects to the hub, listens on a free loopback port.
    Member,
}

/// The network settings of a navifleet node. Every field has a default; unknown fields are errors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetworkConfig {
    /// Zenoh mode. Default `peer`.
    pub mode: Mode,
    /// Endpoints to accept connections on (`tcp/127.0.0.1:7447`, `tls/0.0.0.0:7447`, ...).
    /// Ignored in client mode, which cannot accept connections. Default `[tcp/127.0.0.1:0]`.
    pub listen: Vec<String>,
    /// Endpoints to connect to. Default `[tcp/127.0.0.1:7447]` (the hub).
    pub connect: Vec<String>,
    /// Multicast scouting (UDP 224.0.0.224:7446). Default off: see the module docs.
    pub multicast_scouting: bool,
    /// Gossip scouting over established sessions, which meshes members. Default on.
    pub gossip_scouting: bool,
    /// Link lease in milliseconds: how long a silent peer is kept. Default 3000.
    pub lease_ms: u64,
    /// Keep-alive messages per lease period. Default 4 (one every 750 ms).
    pub keep_alive: u32,
    /// Default timeout of `get` queries, milliseconds. Default 10000.
    pub query_timeout_ms: u64,
    /// Stamp every publication with an HLC timestamp. Default on: zenoh-ext's advanced publishers
    /// (`ckpt/latest`, `fleet/desired/*` with history) refuse to start without it, and Zenoh
    /// enables it only for routers by default.
    pub timestamping: bool,
    /// A Zenoh JSON5 config file used as the base (TLS, auth, ACL, anything not modelled here);
    /// the fields above and then `cfg` are applied on top of it. Default none.
    pub zenoh_config_file: Option<PathBuf>,
    /// Raw overrides, `KEY:VALUE` with a `/`-separated Zenoh config key and a JSON5 value, applied
    /// last, in order (`transport/link/tx/batch_size:8192`). Default none.
    pub cfg: Vec<String>,
}

impl Default for NetworkConfig {
    fn default() -> Self {
        Self::for_role(Role::Member)
    }
}

impl NetworkConfig {
    /// The defaults for `role` (see the module docs).
    pub fn for_role(role: Role) -> Self {
        let (listen, connect) = match role {
            Role::Hub => (vec![DEFAULT_HUB_ENDPOINT.to_owned()], vec![]),
            Role::Member => (vec![DEFAULT_MEMBER_LISTEN.to_owned()], vec![DEFAULT_HUB_ENDPOINT.to_owned()]),
        };
        Self {
            mode: Mode::Peer,
            listen,
            connect,
            multicast_scouting: false,
            gossip_scouting: true,
            lease_ms: DEFAULT_LEASE_MS,
            keep_alive: 4,
            query_timeout_ms: 10_000,
            timestamping: true,
            zenoh_config_file: None,
            cfg: vec![],
        }
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        for (name, list) in [("listen", &self.listen), ("connect", &self.connect)] {
            for (i, endpoint) in list.iter().enumerate() {
                zenoh::config::EndPoint::from_str(endpoint).map_err(|e| {
                    Error::config(format!("{name}[{i}]"), format!("{endpoint:?} is not an endpoint: {e}"))
                })?;
            }
        }
        if self.mode == Mode::Client && self.connect.is_empty() {
            return Err(Error::config("connect", "client mode needs at least one router to connect to"));
        }
        if self.mode == Mode::Router && self.listen.is_empty() {
            return Err(Error::config("listen", "router mode needs at least one endpoint to listen on"));
        }
        if !(100..=600_000).contains(&self.lease_ms) {
            return Err(Error::config("lease_ms", format!("is {}, must be 100..=600000", self.lease_ms)));
        }
        if self.keep_alive == 0 || self.lease_ms / u64::from(self.keep_alive) < 10 {
            return Err(Error::config("keep_alive", "must be >= 1 with at least 10 ms between keep-alives"));
        }
        if self.query_timeout_ms == 0 {
            return Err(Error::config("query_timeout_ms", "must be >= 1"));
        }
        for (i, entry) in self.cfg.iter().enumerate() {
            split_cfg(entry).map_err(|reason| Error::config(format!("cfg[{i}]"), reason))?;
        }
        Ok(())
    }
}

/// Splits `KEY:VALUE` at the first `:` (JSON5 values may contain more).
fn split_cfg(entry: &str) -> std::result::Result<(&str, &str), String> {
    match entry.split_once(':') {
        Some((key, value)) if !key.is_empty() && !value.is_empty() => Ok((key, value)),
        _ => Err(format!("{entry:?} is not KEY:VALUE (e.g. transport/link/tx/lease:5000)")),
    }
}

fn insert(config: &mut zenoh::Config, field: &str, key: &str, value: String) -> Result<()> {
    config.insert_json5(key, &value).map_err(|e| Error::config(field, format!("zenoh rejects {key}={value}: {e}")))
}

fn json(value: impl Serialize) -> Result<String> {
    serde_json::to_string(&value).map_err(|e| Error::config("network", e.to_string()))
}

/// The Zenoh config for `net`: the one place navifleet settings become Zenoh keys.
pub fn zenoh_config(net: &NetworkConfig) -> Result<zenoh::Config> {
    net.validate()?;
    let mut config = match &net.zenoh_config_file {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|e| Error::config("zenoh_config_file", format!("cannot load {}: {e}", path.display())))?,
        None => zenoh::Config::default(),
    };
    insert(&mut config, "mode", "mode", json(net.mode.as_str())?)?;
    if net.mode != Mode::Client {
        insert(&mut config, "listen", "listen/endpoints", json(&net.listen)?)?;
    }
    insert(&mut config, "connect", "connect/endpoints", json(&net.connect)?)?;
    insert(&mut config, "multicast_scouting", "scouting/multicast/enabled", json(net.multicast_scouting)?)?;
    insert(&mut config, "gossip_scouting", "scouting/gossip/enabled", json(net.gossip_scouting)?)?;
    insert(&mut config, "lease_ms", "transport/link/tx/lease", json(net.lease_ms)?)?;
    insert(&mut config, "keep_alive", "transport/link/tx/keep_alive", json(net.keep_alive)?)?;
    insert(&mut config, "query_timeout_ms", "queries_default_timeout", json(net.query_timeout_ms)?)?;
    insert(&mut config, "timestamping", "timestamping/enabled", json(net.timestamping)?)?;
    for (i, entry) in net.cfg.iter().enumerate() {
        let field = format!("cfg[{i}]");
        let (key, value) = split_cfg(entry).map_err(|reason| Error::config(&field, reason))?;
        insert(&mut config, &field, key, value.to_owned())?;
    }
    Ok(config)
}

/// Opens a Zenoh session for `net`.
pub async fn open_session(net: &NetworkConfig) -> Result<zenoh::Session> {
    let config = zenoh_config(net)?;
    zenoh::open(config).await.map_err(|e| Error::zenoh("open session", e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn get(c: &zenoh::Config, key: &str) -> String {
        c.get_json(key).unwrap()
    }

    #[test]
    fn defaults_map_to_loopback_peer() {
        let c = zenoh_config(&NetworkConfig::default()).unwrap();
        assert_eq!(get(&c, "mode"), "\"peer\"");
        assert_eq!(get(&c, "listen/endpoints"), "[\"tcp/127.0.0.1:0\"]");
        assert_eq!(get(&c, "connect/endpoints"), "[\"tcp/127.0.0.1:7447\"]");
        assert_eq!(get(&c, "scouting/multicast/enabled"), "false");
        assert_eq!(get(&c, "transport/link/tx/lease"), "3000");
        assert_eq!(get(&c, "timestamping/enabled"), "true");
        let hub = zenoh_config(&NetworkConfig::for_role(Role::Hub)).unwrap();
        assert_eq!(get(&hub, "listen/endpoints"), "[\"tcp/127.0.0.1:7447\"]");
        assert_eq!(get(&hub, "connect/endpoints"), "[]");
    }

    #[test]
    fn cfg_overrides_apply_last() {
        let net = NetworkConfig { cfg: vec!["transport/link/tx/lease:5000".into()], ..Default::default() };
        assert_eq!(get(&zenoh_config(&net).unwrap(), "transport/link/tx/lease"), "5000");
    }

    #[test]
    fn validate_names_the_bad_field() {
        let field = |net: NetworkConfig| match net.validate().unwrap_err() {
            Error::Config { field, .. } => field,
            other => panic!("{other}"),
        };
        let d = NetworkConfig::default;
        assert_eq!(field(NetworkConfig { connect: vec!["tcp/ok:1".into(), "nonsense".into()], ..d() }), "connect[1]");
        assert_eq!(field(NetworkConfig { mode: Mode::Client, connect: vec![], ..d() }), "connect");
        assert_eq!(field(NetworkConfig { mode: Mode::Router, listen: vec![], ..d() }), "listen");
        assert_eq!(field(NetworkConfig { lease_ms: 10, ..d() }), "lease_ms");
        assert_eq!(field(NetworkConfig { keep_alive: 0, ..d() }), "keep_alive");
        assert_eq!(field(NetworkConfig { query_timeout_ms: 0, ..d() }), "query_timeout_ms");
        assert_eq!(field(NetworkConfig { cfg: vec!["nocolon".into()], ..d() }), "cfg[0]");
    }

    #[test]
    fn zenoh_rejections_name_the_field() {
        let net = NetworkConfig { cfg: vec!["no/such/key:1".into()], ..Default::default() };
        assert!(matches!(zenoh_config(&net), Err(Error::Config { field, .. }) if field == "cfg[0]"));
        let net = NetworkConfig { zenoh_config_file: Some("/nonexistent/z.json5".into()), ..Default::default() };
        assert!(matches!(zenoh_config(&net), Err(Error::Config { field, .. }) if field == "zenoh_config_file"));
    }

    #[test]
    fn unknown_fields_are_refused() {
        assert!(toml::from_str::<NetworkConfig>("lease = 5").is_err());
        let net: NetworkConfig = toml::from_str("mode = \"client\"\nconnect = [\"tcp/zenohd.example:7447\"]").unwrap();
        assert_eq!(net.mode, Mode::Client);
        assert_eq!(net.lease_ms, DEFAULT_LEASE_MS);
    }
}
