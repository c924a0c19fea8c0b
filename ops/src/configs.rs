//! The Zenoh configs of a deployment, generated from the inventory and the PKI:
//!
//! * `router-<id>.json5`, each cluster site router (`zenohd -c router-<id>.json5`): listens on
//!   TLS only, mTLS (every client presents a certificate of the deployment's CA, and its common
//!   name is its identity), server name verification on its own outgoing links, no multicast or
//!   gossip scouting, and the access control of [`crate::acl`] with every rule's reason beside it.
//! * `robot-<id>.json5`, each robot's local router (`zenohd -c robot-<id>.json5`): listens on
//!   loopback (plain TCP, for the robot's own processes only) and connects to the site routers
//!   over TLS with the robot's certificate, so the site routers see one identity per robot, its
//!   id, whatever runs on the robot. No scouting.
//! * `node-<id>.json5`, the `--zenoh-config` base file of each trainer, worker, operator and robot
//!   process that connects to a site router directly in client mode: the TLS client settings
//!   (root CA, its certificate and key, mTLS, name verification), TLS-only links. navifleet
//!   binaries apply `--mode`/`--connect` on top of a base file, so run them with
//!   `--mode client --connect <router endpoint> --zenoh-config node-<id>.json5`; the file's own
//!   `mode`/`connect` serve other Zenoh tools. (A robot can use its node file instead of a local
//!   router when a single process talks to the network.)
//!
//! Every file is parsed back with `zenoh::Config::from_json5` before it is written, so a file
//! Zenoh would refuse is never written. Certificate paths in the files are where the PKI folder
//! will be on the nodes ([`ConfigOptions::pki_dir_on_nodes`]).

use std::path::{Path, PathBuf};

use crate::acl::{self, AccessPolicy, NodeRules};
use crate::error::{OpsError, Result};
use crate::fsutil::{PUBLIC_MODE, create_dir, write_atomic};
use crate::inventory::{Inventory, Role, RouterSpec};
use crate::json5::{Value, header};
use crate::pki::PkiPaths;

/// How [`generate`] writes paths.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ConfigOptions {
    /// Where the PKI folder (same layout) is on the nodes, e.g. `/etc/navifleet/pki`. Default:
    /// the `--pki` folder given, made absolute (right when configs run where they are made).
    pub pki_dir_on_nodes: Option<PathBuf>,
}

/// One generated file: its name and contents.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GeneratedFile {
    /// File name (`router-site.json5`, ...).
    pub name: String,
    /// JSON5 text.
    pub text: String,
}

fn path_str(p: &Path) -> String {
    p.display().to_string()
}

/// The TLS settings shared by every file: trust only the deployment's CA for peers' certificates,
/// present the node's own certificate, check the server's name.
fn tls(ca: &Path, cert: &Path, key: &Path, listener: bool) -> Value {
    let mut v = Value::map().set(
        Some("The deployment's CA: a listener accepts only client certificates it signed. (A TLS client also trusts the\npublic Web PKI roots, a zenoh 1.10 behaviour: name verification below is what pins the router's identity.)"),
        "root_ca_certificate",
        Value::str(path_str(ca)),
    );
    if listener {
        v = v
            .set(
                Some("This router's certificate (CN = its id, SANs = its hosts)."),
                "listen_certificate",
                Value::str(path_str(cert)),
            )
            .set(None, "listen_private_key", Value::str(path_str(key)));
    }
    v.set(
        Some("Outgoing links present the node's certificate: its CN is the identity the site routers' access control uses."),
        "connect_certificate",
        Value::str(path_str(cert)),
    )
    .set(None, "connect_private_key", Value::str(path_str(key)))
    .set(Some("Mutual TLS: both sides authenticate."), "enable_mtls", Value::Bool(true))
    .set(Some("A server's certificate must name the host connected to."), "verify_name_on_connect", Value::Bool(true))
    .set(Some("Drop a link when the peer's certificate expires."), "close_link_on_expiration", Value::Bool(true))
}

fn scouting() -> Value {
    Value::map()
        .set(
            Some("No multicast: it reaches beyond the host, crosses deployments and advertises locators."),
            "multicast",
            Value::map().set(None, "enabled", Value::Bool(false)),
        )
        .set(
            Some("No gossip: every link is configured explicitly, and gossip would hand out other nodes' locators."),
            "gossip",
            Value::map().set(None, "enabled", Value::Bool(false)),
        )
}

fn link(protocols: &[&str], tls: Value) -> Value {
    Value::map().set(
        None,
        "link",
        Value::map()
            .set(Some("The only link protocols this node accepts or opens."), "protocols", Value::strs(protocols))
            .set(None, "tls", tls),
    )
}

fn rule_value(r: &acl::Rule) -> Value {
    Value::map()
        .set(None, "id", Value::str(&r.id))
        .set(None, "messages", Value::strs(r.messages.iter().map(|m| m.name())))
        .set(None, "flows", Value::strs(r.flows.iter().map(|f| f.name())))
        .set(None, "permission", Value::str("allow"))
        .set(None, "key_exprs", Value::strs(&r.key_exprs))
}

fn node_header(n: &NodeRules) -> String {
    let why = match n.role {
        Role::Router => "another site router: the whole deployment",
        Role::Trainer => "the trainer: the whole deployment",
        Role::Worker => {
            "a worker: its own train/* and eval/* keys, the trainer's liveliness, checkpoint fetch and serve"
        }
        Role::Robot => "a robot (its local router or agent): only its own fleet keys, its desired state, checkpoints",
        Role::Operator => "an operator: the rollout admin queryable, read-only status and announcements",
        Role::Environment => "an environment server (outside simulator): only its own env/<id>/{reset,act} queryables",
    };
    format!("──── {} ({}) ────\n{why}", n.node, n.role.name())
}

/// The `access_control` section for `policy`.
fn access_control(policy: &AccessPolicy) -> Value {
    let mut rules = Vec::new();
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    for n in &policy.nodes {
        for (i, r) in n.rules.iter().enumerate() {
            let comment = if i == 0 {
                format!("{}\n{}: {}", node_header(n), r.id, r.why)
            } else {
                format!("{}: {}", r.id, r.why)
            };
            rules.push((Some(comment), rule_value(r)));
        }
        subjects.push((
            None,
            Value::map()
                .set(None, "id", Value::str(&n.node))
                .set(None, "cert_common_names", Value::strs([&n.node]))
                .set(None, "link_protocols", Value::strs(["tls"])),
        ));
        policies.push((
            None,
            Value::map()
                .set(None, "id", Value::str(&n.node))
                .set(None, "rules", Value::strs(n.rules.iter().map(|r| r.id.as_str())))
                .set(None, "subjects", Value::strs([&n.node])),
        ));
    }
    Value::map()
        .set(None, "enabled", Value::Bool(true))
        .set(
            Some("Anything not allowed below is refused, including every message of a link whose certificate CN is unknown."),
            "default_permission",
            Value::str("deny"),
        )
        .set(
            Some(
                "A rule allows a message when one of its key_exprs INCLUDES the message's key expression.\n\
                 `**` does not match zenoh-ext's verbatim `@adv` chunk: advanced pub/sub (history) sub-keys have rules of their own.\n\
                 History replies carry the sample's own key, not the queried <key>/@adv/**.\n\
                 Egress declare_subscriber / declare_queryable: publishers, queriers and robots' local routers only send towards\n\
                 declarations they have heard of; these reveal that someone subscribes or serves, never data.\n\
                 A denial is silent: the node's declaration succeeds locally, its data never arrives.",
            ),
            "rules",
            Value::List(rules),
        )
        .set(Some("One subject per node: its certificate common name, on TLS links."), "subjects", Value::List(subjects))
        .set(None, "policies", Value::List(policies))
}

fn check(name: &str, text: &str) -> Result<()> {
    zenoh::Config::from_json5(text)
        .map(drop)
        .map_err(|e| OpsError::GeneratedConfig { file: name.to_owned(), reason: e.to_string() })
}

fn banner(inventory_name: &str, what: &str) -> String {
    header(&[
        &format!("Generated by `navifleet-ops zenoh-config` from {inventory_name}: {what}."),
        "Do not edit: change the inventory and regenerate (the reasons for each setting are beside it).",
    ])
}

/// The files for `inventory` with the credentials in `pki` (see the module docs).
/// `inventory_name` is only quoted in the files' headers.
pub fn generate(
    inventory: &Inventory,
    pki: &Path,
    options: &ConfigOptions,
    inventory_name: &str,
) -> Result<Vec<GeneratedFile>> {
    let local = PkiPaths::new(pki);
    for node in inventory.nodes() {
        for path in [local.node_cert(&node.id), local.node_key(&node.id)] {
            if !path.exists() {
                return Err(OpsError::MissingCredential { id: node.id.clone(), path });
            }
        }
    }
    if !local.ca_cert().exists() {
        return Err(OpsError::MissingCredential { id: "CA".into(), path: local.ca_cert() });
    }
    let on_nodes = match &options.pki_dir_on_nodes {
        Some(dir) => PkiPaths::new(dir),
        None => PkiPaths::new(std::path::absolute(pki).map_err(|e| OpsError::io("resolve", pki, e))?),
    };
    let routers = inventory.all_router_endpoints()?;
    let mut files = Vec::new();
    for router in &inventory.routers {
        files.push(router_file(inventory, router, &on_nodes, inventory_name)?);
    }
    for robot in &inventory.robots {
        let name = format!("robot-{}.json5", robot.id);
        let protocols: Vec<&str> = if robot.listen.iter().any(|l| l.starts_with("unixsock-stream/")) {
            vec!["tls", "tcp", "unixsock-stream"]
        } else {
            vec!["tls", "tcp"]
        };
        let id = robot.id.as_str();
        let doc = Value::map()
            .set(Some("The robot's local router (zenohd)."), "mode", Value::str("router"))
            .set(
                Some("Loopback only, plain TCP: for the robot's own processes (agent, tools); nothing else can reach it."),
                "listen",
                Value::map().set(None, "endpoints", Value::strs(&robot.listen)),
            )
            .set(
                Some("The site routers, over TLS with this robot's certificate: they know it as its id and confine it to its keys."),
                "connect",
                Value::map().set(None, "endpoints", Value::strs(&routers)),
            )
            .set(None, "scouting", scouting())
            .set(None, "transport", link(&protocols, tls(&on_nodes.ca_cert(), &on_nodes.node_cert(id), &on_nodes.node_key(id), false)));
        let text = format!("{}{}", banner(inventory_name, &format!("the local router of robot {id}")), doc.render());
        check(&name, &text)?;
        files.push(GeneratedFile { name, text });
    }
    for node in inventory.nodes().into_iter().filter(|n| n.role != Role::Router) {
        let name = format!("node-{}.json5", node.id);
        let id = node.id.as_str();
        let doc = Value::map()
            .set(
                Some("Client of a site router. navifleet binaries apply --mode/--connect over this file: pass\n--mode client --connect <router endpoint> --zenoh-config <this file>."),
                "mode",
                Value::str("client"),
            )
            .set(None, "connect", Value::map().set(None, "endpoints", Value::strs(&routers)))
            .set(None, "scouting", Value::map().set(None, "multicast", Value::map().set(None, "enabled", Value::Bool(false))))
            .set(None, "transport", link(&["tls"], tls(&on_nodes.ca_cert(), &on_nodes.node_cert(id), &on_nodes.node_key(id), false)));
        let what = format!("the --zenoh-config of {} {id}", node.role.name());
        let text = format!("{}{}", banner(inventory_name, &what), doc.render());
        check(&name, &text)?;
        files.push(GeneratedFile { name, text });
    }
    Ok(files)
}

fn router_file(
    inventory: &Inventory,
    router: &RouterSpec,
    on_nodes: &PkiPaths,
    inventory_name: &str,
) -> Result<GeneratedFile> {
    let name = format!("router-{}.json5", router.id);
    let others: Vec<String> = inventory
        .routers
        .iter()
        .filter(|r| r.id != router.id)
        .map(Inventory::router_endpoints)
        .collect::<Result<Vec<_>>>()?
        .concat();
    let policy = acl::policy(inventory, &router.id)?;
    let id = router.id.as_str();
    let doc = Value::map()
        .set(Some("A cluster site router (zenohd)."), "mode", Value::str("router"))
        .set(
            Some("TLS only (see transport/link/protocols): plain tcp to these ports fails the handshake."),
            "listen",
            Value::map().set(None, "endpoints", Value::strs(&router.listen)),
        )
        .set(
            Some("The other site routers of the deployment, if any."),
            "connect",
            Value::map().set(None, "endpoints", Value::strs(&others)),
        )
        .set(None, "scouting", scouting())
        .set(
            None,
            "transport",
            link(&["tls"], tls(&on_nodes.ca_cert(), &on_nodes.node_cert(id), &on_nodes.node_key(id), true)),
        )
        .set(
            Some(&format!(
                "Who may do what, per certificate common name, on deployment {:?} (ops/src/acl.rs explains each role).",
                inventory.deployment
            )),
            "access_control",
            access_control(&policy),
        );
    let text = format!("{}{}", banner(inventory_name, &format!("site router {id}")), doc.render());
    check(&name, &text)?;
    Ok(GeneratedFile { name, text })
}

/// Writes `files` into `out` (created if missing), each atomically.
pub fn write(out: &Path, files: &[GeneratedFile]) -> Result<()> {
    create_dir(out, 0o755)?;
    for f in files {
        write_atomic(&out.join(&f.name), f.text.as_bytes(), PUBLIC_MODE)?;
    }
    Ok(())
}
