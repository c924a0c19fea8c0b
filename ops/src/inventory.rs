//! The inventory: one TOML file naming every node of a deployment, the single source both the
//! PKI ([`crate::pki`]) and the Zenoh configs ([`crate::configs`]) are generated from.
//!
//! ```toml
//! deployment = "lab"
//!
//! [[routers]]                 # cluster site routers (zenohd): the only listeners on the network
//! id = "site"
//! hosts = ["zenoh.lab.example", "10.0.0.2"]   # DNS names / IPs in its certificate
//! listen = ["tls/0.0.0.0:7447"]               # TLS only
//! # connect = ["tls/zenoh.lab.example:7447"]  # how others reach it (default: first host, first listen port)
//!
//! [[trainers]]
//! id = "trainer"
//!
//! [[workers]]
//! id = "w1"
//!
//! [[robots]]
//! id = "r1"
//! groups = ["lab"]
//! # listen = ["tcp/127.0.0.1:7447"]           # the robot's local router, loopback only
//!
//! [[operators]]
//! id = "ops1"
//!
//! [[environments]]            # outside simulators serving the environment protocol
//! id = "sim-1"                # = its --env-id
//! ```
//!
//! Every id is a certificate common name, and the site routers' access control tells nodes apart
//! by it alone, so ids are unique across the whole inventory (a worker may not be called like a
//! robot) and are valid navifleet key segments (`navifleet_protocol::ids`), because they appear in
//! the keys a node is confined to. [`Inventory::load`] parses and validates; every error names the
//! field (`robots[1].groups[0]`).

use std::collections::HashMap;
use std::net::IpAddr;
use std::path::Path;
use std::str::FromStr;

use navifleet_protocol::ids::validate_segment;
use navifleet_protocol::messages::fleet::{MAX_ROBOT_GROUPS, valid_group_name};
use navifleet_protocol::{Deployment, EnvId, Keys, RobotId, WorkerId};
use serde::Deserialize;

use crate::error::{OpsError, Result};

/// Largest inventory file read (a fleet of thousands of robots fits in a fraction of this).
pub const MAX_INVENTORY_BYTES: u64 = 4 << 20;
/// Most nodes (of all kinds together) in one inventory.
pub const MAX_NODES: usize = 20_000;
/// Most `hosts` per node.
pub const MAX_HOSTS: usize = 32;
/// Most endpoints in one `listen` / `connect` list.
pub const MAX_ENDPOINTS: usize = 16;
/// Where a robot's local router listens when the inventory does not say.
pub const DEFAULT_ROBOT_LISTEN: &str = "tcp/127.0.0.1:7447";

/// What a node is; decides its certificate usages, its config files and its access rules.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Role {
    /// A cluster site router (`zenohd` with the access control).
    Router,
    /// A trainer host (`navifleet-trainer train` / `serve`): the deployment's authority.
    Trainer,
    /// A data / evaluation worker (`navifleet-worker serve`).
    Worker,
    /// A robot (its local `zenohd` router and `navifleet-agent`).
    Robot,
    /// A person's admin CLI (`navifleet-trainer rollout ...`, `fleet status`).
    Operator,
    /// An outside simulator serving the environment protocol (`python -m navifleet_env`).
    Environment,
}

impl Role {
    /// The inventory section of this role (`routers`, ...).
    pub fn section(self) -> &'static str {
        match self {
            Role::Router => "routers",
            Role::Trainer => "trainers",
            Role::Worker => "workers",
            Role::Robot => "robots",
            Role::Operator => "operators",
            Role::Environment => "environments",
        }
    }

    /// The role as a word (`router`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Role::Router => "router",
            Role::Trainer => "trainer",
            Role::Worker => "worker",
            Role::Robot => "robot",
            Role::Operator => "operator",
            Role::Environment => "environment",
        }
    }
}

/// A cluster site router.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouterSpec {
    /// Its id: the common name of its certificate.
    pub id: String,
    /// DNS names and IP addresses it is reached at; all go into its certificate (clients verify
    /// the name they connect to against them). At least one.
    pub hosts: Vec<String>,
    /// Endpoints it listens on; TLS only (`tls/0.0.0.0:7447`). At least one.
    pub listen: Vec<String>,
    /// Endpoints other nodes connect to; each host must be one of `hosts`. Default: one,
    /// `tls/<hosts[0]>:<port of listen[0]>`.
    #[serde(default)]
    pub connect: Vec<String>,
}

/// A trainer, worker or operator.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeSpec {
    /// Its id: the common name of its certificate, and for a worker its `--id`.
    pub id: String,
    /// DNS names / IPs to add to its certificate (optional: these nodes only connect out).
    #[serde(default)]
    pub hosts: Vec<String>,
}

/// A robot.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSpec {
    /// Its id: the common name of its certificate and its agent's `--robot`.
    pub id: String,
    /// Rollout groups (at least one); the agent reports them in its status.
    pub groups: Vec<String>,
    /// DNS names / IPs to add to its certificate (optional).
    #[serde(default)]
    pub hosts: Vec<String>,
    /// Where the robot's local router listens for the robot's own processes: plain TCP, so
    /// loopback only (or a unix socket). Default `tcp/127.0.0.1:7447`.
    #[serde(default = "default_robot_listen")]
    pub listen: Vec<String>,
}

fn default_robot_listen() -> Vec<String> {
    vec![DEFAULT_ROBOT_LISTEN.to_owned()]
}

/// The whole inventory, as parsed. Build it with [`Inventory::load`] or [`Inventory::parse`],
/// which validate it.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Inventory {
    /// The deployment (`nf/<deployment>/...`) every rule is written for.
    pub deployment: String,
    /// Cluster site routers (at least one).
    #[serde(default)]
    pub routers: Vec<RouterSpec>,
    /// Trainer hosts.
    #[serde(default)]
    pub trainers: Vec<NodeSpec>,
    /// Workers.
    #[serde(default)]
    pub workers: Vec<NodeSpec>,
    /// Robots.
    #[serde(default)]
    pub robots: Vec<RobotSpec>,
    /// Operators.
    #[serde(default)]
    pub operators: Vec<NodeSpec>,
    /// Environment servers (outside simulators); each id is the server's `--env-id`.
    #[serde(default)]
    pub environments: Vec<NodeSpec>,
}

/// One node of any role, as the PKI sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Node {
    /// The id (certificate common name).
    pub id: String,
    /// The role.
    pub role: Role,
    /// The DNS names / IPs of its certificate, besides its id.
    pub hosts: Vec<String>,
}

impl Inventory {
    /// Reads, parses and validates the inventory at `path`.
    pub fn load(path: &Path) -> Result<Self> {
        let text = crate::fsutil::read_bounded(path, MAX_INVENTORY_BYTES, "an inventory")?;
        let text = String::from_utf8(text)
            .map_err(|_| OpsError::InventoryParse { path: path.to_owned(), reason: "not UTF-8 text".into() })?;
        Self::parse(&text, path)
    }

    /// Parses and validates inventory `text`; `path` is only used in messages.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        if text.len() as u64 > MAX_INVENTORY_BYTES {
            return Err(OpsError::TooLarge {
                path: path.to_owned(),
                what: "an inventory",
                size: text.len() as u64,
                limit: MAX_INVENTORY_BYTES,
            });
        }
        let inventory: Inventory = toml::from_str(text)
            .map_err(|e| OpsError::InventoryParse { path: path.to_owned(), reason: e.to_string() })?;
        inventory.validate()?;
        Ok(inventory)
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        Deployment::new(self.deployment.as_str()).map_err(|e| OpsError::field("deployment", e.to_string()))?;
        let total = self.routers.len()
            + self.trainers.len()
            + self.workers.len()
            + self.robots.len()
            + self.operators.len()
            + self.environments.len();
        if total > MAX_NODES {
            return Err(OpsError::field("routers", format!("the inventory has {total} nodes, at most {MAX_NODES}")));
        }
        if self.routers.is_empty() {
            return Err(OpsError::field("routers", "at least one site router is needed (every link goes through one)"));
        }
        let mut seen: HashMap<String, String> = HashMap::new();
        let mut claim = |id: &str, field: String| -> Result<()> {
            match seen.get(id) {
                Some(first) => Err(OpsError::field(
                    field,
                    format!("{id:?} is already used by `{first}`: ids are certificate names and must be unique"),
                )),
                None => {
                    seen.insert(id.to_owned(), field);
                    Ok(())
                }
            }
        };
        for (i, r) in self.routers.iter().enumerate() {
            let at = format!("routers[{i}]");
            check_segment("router id", &r.id, &format!("{at}.id"))?;
            claim(&r.id, format!("{at}.id"))?;
            check_hosts(&r.hosts, &format!("{at}.hosts"))?;
            if r.hosts.is_empty() {
                return Err(OpsError::field(format!("{at}.hosts"), "a router needs at least one DNS name or IP"));
            }
            check_endpoints(&r.listen, &format!("{at}.listen"), true)?;
            for (j, e) in r.listen.iter().enumerate() {
                let (protocol, _, _) = split_endpoint(e, &format!("{at}.listen[{j}]"))?;
                if protocol != "tls" {
                    return Err(OpsError::field(
                        format!("{at}.listen[{j}]"),
                        format!("{e:?} is not a tls/ endpoint: a site router's links are TLS only"),
                    ));
                }
            }
            check_endpoints(&r.connect, &format!("{at}.connect"), false)?;
            for (j, e) in r.connect.iter().enumerate() {
                let field = format!("{at}.connect[{j}]");
                let (protocol, host, port) = split_endpoint(e, &field)?;
                if protocol != "tls" {
                    return Err(OpsError::field(field, format!("{e:?} is not a tls/ endpoint")));
                }
                if !r.hosts.iter().any(|h| h.eq_ignore_ascii_case(&host)) {
                    return Err(OpsError::field(
                        field,
                        format!("host {host:?} is not in hosts: clients verify it against the router's certificate"),
                    ));
                }
                if port == 0 {
                    return Err(OpsError::field(field, "port 0 cannot be connected to"));
                }
            }
            if r.connect.is_empty() {
                let (_, _, port) = split_endpoint(&r.listen[0], &format!("{at}.listen[0]"))?;
                if port == 0 {
                    return Err(OpsError::field(
                        format!("{at}.connect"),
                        "listen[0] has port 0, so connect must name the endpoints clients use",
                    ));
                }
            }
        }
        for (section, list) in [
            ("trainers", &self.trainers),
            ("workers", &self.workers),
            ("operators", &self.operators),
            ("environments", &self.environments),
        ] {
            for (i, n) in list.iter().enumerate() {
                let at = format!("{section}[{i}]");
                match section {
                    "workers" => WorkerId::new(n.id.as_str())
                        .map(drop)
                        .map_err(|e| OpsError::field(format!("{at}.id"), e.to_string()))?,
                    "trainers" => check_segment("trainer id", &n.id, &format!("{at}.id"))?,
                    "environments" => EnvId::new(n.id.as_str())
                        .map(drop)
                        .map_err(|e| OpsError::field(format!("{at}.id"), e.to_string()))?,
                    _ => check_segment("operator id", &n.id, &format!("{at}.id"))?,
                }
                claim(&n.id, format!("{at}.id"))?;
                check_hosts(&n.hosts, &format!("{at}.hosts"))?;
            }
        }
        for (i, r) in self.robots.iter().enumerate() {
            let at = format!("robots[{i}]");
            RobotId::new(r.id.as_str()).map_err(|e| OpsError::field(format!("{at}.id"), e.to_string()))?;
            claim(&r.id, format!("{at}.id"))?;
            if r.groups.is_empty() {
                return Err(OpsError::field(format!("{at}.groups"), "a robot needs at least one group"));
            }
            if r.groups.len() > MAX_ROBOT_GROUPS {
                return Err(OpsError::field(
                    format!("{at}.groups"),
                    format!("has {} groups, at most {MAX_ROBOT_GROUPS}", r.groups.len()),
                ));
            }
            for (j, g) in r.groups.iter().enumerate() {
                if !valid_group_name(g) {
                    return Err(OpsError::field(
                        format!("{at}.groups[{j}]"),
                        format!("{g:?} is not a group name (1-64 of A-Z a-z 0-9 _ - .)"),
                    ));
                }
                if r.groups[..j].contains(g) {
                    return Err(OpsError::field(format!("{at}.groups[{j}]"), format!("{g:?} is listed twice")));
                }
            }
            check_hosts(&r.hosts, &format!("{at}.hosts"))?;
            check_endpoints(&r.listen, &format!("{at}.listen"), true)?;
            for (j, e) in r.listen.iter().enumerate() {
                check_local_listen(e, &format!("{at}.listen[{j}]"))?;
            }
        }
        Ok(())
    }

    /// The deployment (validated by [`Inventory::validate`]).
    pub fn deployment(&self) -> Result<Deployment> {
        Deployment::new(self.deployment.as_str()).map_err(|e| OpsError::field("deployment", e.to_string()))
    }

    /// The deployment's key space.
    pub fn keys(&self) -> Result<Keys> {
        self.deployment().map(Keys::new)
    }

    /// Every node, routers first, in inventory order.
    pub fn nodes(&self) -> Vec<Node> {
        let plain = |role: Role, list: &[NodeSpec]| {
            list.iter().map(move |n| Node { id: n.id.clone(), role, hosts: n.hosts.clone() }).collect::<Vec<_>>()
        };
        let mut nodes: Vec<Node> = self
            .routers
            .iter()
            .map(|r| Node { id: r.id.clone(), role: Role::Router, hosts: r.hosts.clone() })
            .collect();
        nodes.extend(plain(Role::Trainer, &self.trainers));
        nodes.extend(plain(Role::Worker, &self.workers));
        nodes.extend(self.robots.iter().map(|r| Node { id: r.id.clone(), role: Role::Robot, hosts: r.hosts.clone() }));
        nodes.extend(plain(Role::Operator, &self.operators));
        nodes.extend(plain(Role::Environment, &self.environments));
        nodes
    }

    /// The node with `id`, if any.
    pub fn node(&self, id: &str) -> Option<Node> {
        self.nodes().into_iter().find(|n| n.id == id)
    }

    /// The endpoints clients use to reach `router` (its `connect`, or the derived default).
    pub fn router_endpoints(router: &RouterSpec) -> Result<Vec<String>> {
        if !router.connect.is_empty() {
            return Ok(router.connect.clone());
        }
        let listen = router.listen.first().ok_or_else(|| OpsError::field("routers.listen", "is empty"))?;
        let (_, _, port) = split_endpoint(listen, "routers.listen[0]")?;
        let host = router.hosts.first().ok_or_else(|| OpsError::field("routers.hosts", "is empty"))?;
        let host = if host.contains(':') { format!("[{host}]") } else { host.clone() };
        Ok(vec![format!("tls/{host}:{port}")])
    }

    /// Every site router's client endpoints, in inventory order.
    pub fn all_router_endpoints(&self) -> Result<Vec<String>> {
        let mut out = Vec::new();
        for r in &self.routers {
            out.extend(Self::router_endpoints(r)?);
        }
        Ok(out)
    }
}

fn check_segment(what: &'static str, id: &str, field: &str) -> Result<()> {
    validate_segment(what, id).map_err(|e| OpsError::field(field, e.to_string()))
}

/// Whether `host` is a DNS name (RFC 1123 labels) or an IP address.
pub fn valid_host(host: &str) -> bool {
    if IpAddr::from_str(host).is_ok() {
        return true;
    }
    !host.is_empty()
        && host.len() <= 253
        && host.split('.').all(|label| {
            !label.is_empty()
                && label.len() <= 63
                && label.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-')
                && !label.starts_with('-')
                && !label.ends_with('-')
        })
}

fn check_hosts(hosts: &[String], field: &str) -> Result<()> {
    if hosts.len() > MAX_HOSTS {
        return Err(OpsError::field(field, format!("has {} entries, at most {MAX_HOSTS}", hosts.len())));
    }
    for (i, h) in hosts.iter().enumerate() {
        if !valid_host(h) {
            return Err(OpsError::field(format!("{field}[{i}]"), format!("{h:?} is neither a DNS name nor an IP")));
        }
        if hosts[..i].iter().any(|o| o.eq_ignore_ascii_case(h)) {
            return Err(OpsError::field(format!("{field}[{i}]"), format!("{h:?} is listed twice")));
        }
    }
    Ok(())
}

fn check_endpoints(list: &[String], field: &str, required: bool) -> Result<()> {
    if required && list.is_empty() {
        return Err(OpsError::field(field, "needs at least one endpoint"));
    }
    if list.len() > MAX_ENDPOINTS {
        return Err(OpsError::field(field, format!("has {} entries, at most {MAX_ENDPOINTS}", list.len())));
    }
    for (i, e) in list.iter().enumerate() {
        zenoh::config::EndPoint::from_str(e)
            .map_err(|err| OpsError::field(format!("{field}[{i}]"), format!("{e:?} is not a Zenoh endpoint: {err}")))?;
    }
    Ok(())
}

/// Splits `proto/host:port` into (protocol, host without IPv6 brackets, port).
pub fn split_endpoint(endpoint: &str, field: &str) -> Result<(String, String, u16)> {
    let parsed = zenoh::config::EndPoint::from_str(endpoint)
        .map_err(|e| OpsError::field(field, format!("{endpoint:?} is not a Zenoh endpoint: {e}")))?;
    let protocol = parsed.protocol().as_str().to_owned();
    let address = parsed.address().as_str().to_owned();
    let (host, port) =
        address.rsplit_once(':').ok_or_else(|| OpsError::field(field, format!("{endpoint:?} has no :port")))?;
    let port: u16 =
        port.parse().map_err(|_| OpsError::field(field, format!("{endpoint:?}: {port:?} is not a port")))?;
    let host = host.trim_start_matches('[').trim_end_matches(']').to_owned();
    if host.is_empty() {
        return Err(OpsError::field(field, format!("{endpoint:?} has no host")));
    }
    Ok((protocol, host, port))
}

/// A robot's local listener carries plain TCP with no access control: loopback only.
fn check_local_listen(endpoint: &str, field: &str) -> Result<()> {
    let parsed = zenoh::config::EndPoint::from_str(endpoint)
        .map_err(|e| OpsError::field(field, format!("{endpoint:?} is not a Zenoh endpoint: {e}")))?;
    if parsed.protocol().as_str() == "unixsock-stream" {
        return Ok(());
    }
    let (protocol, host, _) = split_endpoint(endpoint, field)?;
    let loopback = host.eq_ignore_ascii_case("localhost") || IpAddr::from_str(&host).is_ok_and(|ip| ip.is_loopback());
    if protocol != "tcp" || !loopback {
        return Err(OpsError::field(
            field,
            format!("{endpoint:?}: a robot's local router listens on tcp/ loopback or a unix socket only"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    const GOOD: &str = r#"
deployment = "lab"
[[routers]]
id = "site"
hosts = ["localhost", "127.0.0.1"]
listen = ["tls/127.0.0.1:7447"]
[[trainers]]
id = "trainer"
[[workers]]
id = "w1"
[[robots]]
id = "r1"
groups = ["lab"]
[[operators]]
id = "ops1"
"#;

    fn field_of(text: &str) -> String {
        match Inventory::parse(text, Path::new("inv.toml")).unwrap_err() {
            OpsError::Inventory { field, .. } => field,
            other => panic!("not a field error: {other}"),
        }
    }

    #[test]
    fn a_good_inventory_loads() {
        let inv = Inventory::parse(GOOD, Path::new("inv.toml")).unwrap();
        let ids: Vec<_> = inv.nodes().into_iter().map(|n| (n.id, n.role)).collect();
        assert_eq!(
            ids,
            [
                ("site".into(), Role::Router),
                ("trainer".into(), Role::Trainer),
                ("w1".into(), Role::Worker),
                ("r1".into(), Role::Robot),
                ("ops1".into(), Role::Operator)
            ]
        );
        assert_eq!(inv.robots[0].listen, [DEFAULT_ROBOT_LISTEN]);
        assert_eq!(inv.all_router_endpoints().unwrap(), ["tls/localhost:7447"]);
    }

    #[test]
    fn errors_name_the_bad_field() {
        let cases: &[(&str, &str, &str)] = &[
            ("deployment = \"lab\"", "deployment = \"a/b\"", "deployment"),
            ("id = \"w1\"", "id = \"w*\"", "workers[0].id"),
            ("id = \"w1\"", "id = \"r1\"", "robots[0].id"),
            ("id = \"ops1\"", "id = \"site\"", "operators[0].id"),
            ("id = \"trainer\"", "id = \"\"", "trainers[0].id"),
            ("groups = [\"lab\"]", "groups = []", "robots[0].groups"),
            ("groups = [\"lab\"]", "groups = [\"lab\", \"a b\"]", "robots[0].groups[1]"),
            ("groups = [\"lab\"]", "groups = [\"lab\", \"lab\"]", "robots[0].groups[1]"),
            ("listen = [\"tls/127.0.0.1:7447\"]", "listen = [\"tcp/127.0.0.1:7447\"]", "routers[0].listen[0]"),
            ("listen = [\"tls/127.0.0.1:7447\"]", "listen = []", "routers[0].listen"),
            ("listen = [\"tls/127.0.0.1:7447\"]", "listen = [\"nonsense\"]", "routers[0].listen[0]"),
            ("hosts = [\"localhost\", \"127.0.0.1\"]", "hosts = []", "routers[0].hosts"),
            ("hosts = [\"localhost\", \"127.0.0.1\"]", "hosts = [\"bad_host\"]", "routers[0].hosts[0]"),
            (
                "listen = [\"tls/127.0.0.1:7447\"]",
                "listen = [\"tls/127.0.0.1:7447\"]\nconnect = [\"tls/elsewhere:7447\"]",
                "routers[0].connect[0]",
            ),
            ("groups = [\"lab\"]", "groups = [\"lab\"]\nlisten = [\"tcp/0.0.0.0:7447\"]", "robots[0].listen[0]"),
        ];
        for (from, to, field) in cases {
            assert!(GOOD.contains(from), "{from}");
            assert_eq!(&field_of(&GOOD.replacen(from, to, 1)), field, "{to}");
        }
    }

    #[test]
    fn no_router_and_unknown_fields_are_refused() {
        let no_router = "deployment = \"lab\"\n[[trainers]]\nid = \"t\"\n";
        assert_eq!(field_of(no_router), "routers");
        let unknown = GOOD.replace("[[operators]]\nid = \"ops1\"", "[[operators]]\nid = \"ops1\"\nrole = \"x\"");
        assert!(matches!(Inventory::parse(&unknown, Path::new("i")), Err(OpsError::InventoryParse { .. })));
        assert!(matches!(Inventory::parse("deployment = ", Path::new("i")), Err(OpsError::InventoryParse { .. })));
    }

    #[test]
    fn sizes_are_bounded() {
        let many = (0..=MAX_ROBOT_GROUPS).map(|i| format!("\"g{i}\"")).collect::<Vec<_>>().join(",");
        assert_eq!(field_of(&GOOD.replace("groups = [\"lab\"]", &format!("groups = [{many}]"))), "robots[0].groups");
        let hosts = (0..=MAX_HOSTS).map(|i| format!("\"h{i}\"")).collect::<Vec<_>>().join(",");
        let text = GOOD.replace("[[workers]]\nid = \"w1\"", &format!("[[workers]]\nid = \"w1\"\nhosts = [{hosts}]"));
        assert_eq!(field_of(&text), "workers[0].hosts");
        let huge = "#".repeat(MAX_INVENTORY_BYTES as usize + 1);
        assert!(matches!(Inventory::parse(&huge, Path::new("i")), Err(OpsError::TooLarge { .. })));
    }

    #[test]
    fn hosts_and_endpoints() {
        for ok in ["localhost", "a.b-c.example", "10.0.0.1", "::1"] {
            assert!(valid_host(ok), "{ok}");
        }
        for bad in ["", "a_b", "-a", "a..b", "a b", &"x".repeat(64)] {
            assert!(!valid_host(bad), "{bad}");
        }
        assert_eq!(split_endpoint("tls/[::1]:7447", "f").unwrap(), ("tls".into(), "::1".into(), 7447));
        let r = RouterSpec {
            id: "s".into(),
            hosts: vec!["::1".into()],
            listen: vec!["tls/[::]:7000".into()],
            connect: vec![],
        };
        assert_eq!(Inventory::router_endpoints(&r).unwrap(), ["tls/[::1]:7000"]);
    }
}
