//! The site routers' access-control policy, generated from the inventory with
//! `navifleet_protocol::Keys` (no key is written by hand here), and an offline evaluator of it
//! ([`AccessPolicy::allows`]) with Zenoh's semantics, so tests can ask "may r1 put on r2's
//! status?" without a router.
//!
//! # Model
//!
//! The router checks every message on every link: *ingress* (from the node to the router) and
//! *egress* (from the router to the node), against the rules of the link's subject, which is
//! the common name of the node's TLS certificate (`cert_common_names`, with `link_protocols:
//! ["tls"]`). `default_permission` is `deny`, so a node may do exactly what its rules allow. A
//! rule allows a message when one of its key expressions **includes** the message's key
//! expression (a rule on `nf/d/fleet/status/r1` does not allow a subscription on
//! `nf/d/fleet/status/*`).
//!
//! Each kind of use of a key is one capability with the messages it needs in both flows
//! (`Grants::publish`, `subscribe`, `serve`, `query`, `token`, `watch`, `follow`), so the rules read
//! like the code that needs them.
//!
//! # Roles (from the code that uses each key)
//!
//! * **trainer**: everything of the deployment, both flows: it owns the control plane (leases,
//!   credits, eval jobs, desired state, acks), publishes `ckpt/latest` and serves checkpoints.
//!   `nf/<d>/**` does not match zenoh-ext's `@adv` sub-keys (see below), so they are listed too.
//! * **worker W** (`worker/src/serve`, `worker/src/eval`): its liveliness tokens `workers/W` and
//!   `eval/workers/W`; publishes its own `train/shards/W`, `train/progress/W`,
//!   `train/batch/W/*`, `eval/results/W`; subscribes to its own `train/lease/W`,
//!   `train/credit/W`, `eval/jobs/W`; watches the trainer's liveliness; fetches checkpoints
//!   (manifest and chunk queries) and serves the ones in its cache (`CheckpointServer` in
//!   `worker/src/eval/net.rs`: "any holder can feed another"). It can **not** publish, serve
//!   history for, or hold a token on `ckpt/latest`: it cannot announce a checkpoint.
//! * **robot R** (`fleet-agent/src`): its agent token `fleet/agents/R`; publishes its own
//!   `fleet/status/R` and `fleet/episodes/R/offer`; serves its own episode chunks
//!   `fleet/episodes/R/*/chunk/*`; subscribes to its own `fleet/episodes/R/ack`; watches the
//!   trainer's liveliness (uploads wait for it); follows its own `fleet/desired/R` (advanced
//!   subscriber with history); reads `ckpt/latest` (advanced subscriber, read only); fetches
//!   checkpoint manifests and chunks, and serves the checkpoints it holds to its peers (the
//!   agent's `checkpoints.serve_peers`, on by default). Nothing of another robot.
//! * **environment server E** (an outside simulator, `python -m navifleet_env --env-id E`):
//!   serves its own `env/E/reset` and `env/E/act` and nothing else; it cannot read or write any
//!   training, fleet or checkpoint key.
//! * **workers and robots** also query every environment server's `env/*/reset` and
//!   `env/*/act` (`--eval-environment zenoh`, the agent's `kind = "zenoh"`): a client of a
//!   simulator sends actions and receives camera frames, and the server it talks to is the one
//!   holding the certificate of that id.
//! * **operator**: queries the rollout daemon's `rollout/admin` (every `rollout ...` and
//!   `fleet status` command is one typed request there), reads `fleet/status/*` and
//!   `ckpt/latest`. It cannot publish anything.
//! * **other site routers** (several in one inventory): everything of the deployment, like the
//!   trainer: they forward every node's traffic and are as trusted as this one.
//!
//! Serving checkpoints is safe to grant to holders: every manifest is signed by the trainer and
//! every chunk is checked against the signed manifest's sha256 (`protocol/src/transfer`), and a
//! fetcher reads all replies (no consolidation), so a bad holder cannot make anyone load a
//! checkpoint; at worst it wastes a fetcher's bandwidth.
//!
//! # Zenoh ACL semantics that matter here (zenoh 1.10.2)
//!
//! * **`**` does not match `@`-chunks.** zenoh-ext's advanced publisher/subscriber (history,
//!   miss detection, used on `ckpt/latest` and `fleet/desired/<robot>`) talk on
//!   `<key>/@adv/pub/<zid>/<eid>/...` (cache queryable, heartbeats, publisher liveliness) and
//!   `<key>/@adv/sub/...` (subscriber liveliness). `@adv` is a verbatim chunk: neither `**` nor
//!   `*` matches it, so `nf/<d>/**` does not cover these keys and they get rules of their own.
//! * **History replies carry the sample's key.** A late joiner queries `<key>/@adv/**`; the
//!   publisher's cache answers with the cached sample, whose key is `<key>`. So the query is
//!   allowed on `<key>/@adv/**` and the reply on `<key>`.
//! * **Egress declarations matter.** A declared publisher (`declare_publisher`) sends only once it
//!   has heard of a matching subscriber (write-side filtering), and a declared querier (the admin
//!   CLI waits for `matching_status`) only once it has heard of a queryable; a robot's local
//!   router, a router itself, routes a message only towards declarations it received. Those
//!   declarations are *egress* `declare_subscriber` / `declare_queryable` messages on the node's
//!   link, so a publisher gets egress `declare_subscriber` on the consumer's subscription (often a
//!   wildcard, `fleet/status/*`), a querier egress `declare_queryable`. They reveal that someone
//!   subscribes or serves, never data.
//! * **Denials are silent.** A refused declaration still succeeds in the node's session; its data
//!   simply never arrives. Tests must use positive controls.

use std::fmt;

use navifleet_protocol::{EnvId, Keys, RobotId, WorkerId};
use zenoh::key_expr::KeyExpr;

use crate::error::{OpsError, Result};
use crate::inventory::{Inventory, Role};

/// A Zenoh ACL message kind (the `messages` of a rule).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Message {
    /// A publication.
    Put,
    /// A deletion.
    Delete,
    /// A subscriber declaration (and its undeclaration).
    DeclareSubscriber,
    /// A query.
    Query,
    /// A reply to a query.
    Reply,
    /// A queryable declaration.
    DeclareQueryable,
    /// A liveliness token declaration (and its undeclaration).
    LivelinessToken,
    /// A one-shot liveliness query (`liveliness().get`).
    LivelinessQuery,
    /// A liveliness subscriber declaration.
    DeclareLivelinessSubscriber,
}

impl Message {
    /// Every message kind.
    pub const ALL: [Message; 9] = [
        Message::Put,
        Message::Delete,
        Message::DeclareSubscriber,
        Message::Query,
        Message::Reply,
        Message::DeclareQueryable,
        Message::LivelinessToken,
        Message::LivelinessQuery,
        Message::DeclareLivelinessSubscriber,
    ];

    /// The name in a Zenoh config.
    pub fn name(self) -> &'static str {
        match self {
            Message::Put => "put",
            Message::Delete => "delete",
            Message::DeclareSubscriber => "declare_subscriber",
            Message::Query => "query",
            Message::Reply => "reply",
            Message::DeclareQueryable => "declare_queryable",
            Message::LivelinessToken => "liveliness_token",
            Message::LivelinessQuery => "liveliness_query",
            Message::DeclareLivelinessSubscriber => "declare_liveliness_subscriber",
        }
    }
}

/// Direction of a message on a node's link, seen from the router.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Flow {
    /// From the node into the router.
    Ingress,
    /// From the router to the node.
    Egress,
}

impl Flow {
    /// The name in a Zenoh config.
    pub fn name(self) -> &'static str {
        match self {
            Flow::Ingress => "ingress",
            Flow::Egress => "egress",
        }
    }
}

/// One allow rule.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rule {
    /// Unique id, `<node>.<capability>.<part>`.
    pub id: String,
    /// The messages it allows.
    pub messages: Vec<Message>,
    /// The flows it applies to.
    pub flows: Vec<Flow>,
    /// The key expressions (a message is allowed when one of them includes its key).
    pub key_exprs: Vec<String>,
    /// Why the node needs it (goes into the generated file as a comment).
    pub why: String,
}

/// The rules of one node (one ACL subject: its certificate common name).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeRules {
    /// The node id = certificate common name.
    pub node: String,
    /// Its role.
    pub role: Role,
    /// Its rules.
    pub rules: Vec<Rule>,
}

/// The access control of one site router: every other node's rules.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AccessPolicy {
    /// The router this policy is for.
    pub router: String,
    /// Per node, in inventory order.
    pub nodes: Vec<NodeRules>,
}

impl AccessPolicy {
    /// Offline evaluation with Zenoh's semantics: may the node whose certificate CN is
    /// `common_name` send (`Ingress`) or receive (`Egress`) `message` on `key`? Deny unless a
    /// rule of that node lists the message and flow and one of its key expressions includes
    /// `key`. An unknown CN (or no certificate) gets the default: deny.
    pub fn allows(&self, common_name: &str, flow: Flow, message: Message, key: &str) -> bool {
        let Ok(key) = KeyExpr::try_from(key) else { return false };
        self.nodes.iter().filter(|n| n.node == common_name).flat_map(|n| &n.rules).any(|r| {
            r.flows.contains(&flow)
                && r.messages.contains(&message)
                && r.key_exprs.iter().any(|k| KeyExpr::try_from(k.as_str()).is_ok_and(|rule| rule.includes(&key)))
        })
    }

    /// Every rule, in order.
    pub fn rules(&self) -> impl Iterator<Item = &Rule> {
        self.nodes.iter().flat_map(|n| &n.rules)
    }
}

/// zenoh-ext's sub-key `<key>/@adv/<rest>` (see the module docs), from Zenoh's own constants.
pub fn advanced(key: &str, rest: &str) -> String {
    format!("{key}/{}/{rest}", zenoh::KE_ADV_PREFIX.as_str())
}

/// `<key>/@adv/**`: everything zenoh-ext does under `key`.
fn adv_all(key: &str) -> String {
    advanced(key, "**")
}

/// `<key>/@adv/pub/**`: publishers' cache queryables, heartbeats and liveliness tokens.
fn adv_pub(key: &str) -> String {
    advanced(key, &format!("{}/**", zenoh::KE_PUB.as_str()))
}

/// `<key>/@adv/sub/**`: subscribers' liveliness tokens.
fn adv_sub(key: &str) -> String {
    advanced(key, &format!("{}/**", zenoh::KE_SUB.as_str()))
}

/// Accumulates one node's rules, one capability at a time.
struct Grants<'a> {
    node: &'a str,
    rules: Vec<Rule>,
}

impl<'a> Grants<'a> {
    fn new(node: &'a str) -> Self {
        Self { node, rules: vec![] }
    }

    fn add(&mut self, name: &str, messages: &[Message], flows: &[Flow], keys: &[String], why: &str) {
        self.rules.push(Rule {
            id: format!("{}.{name}", self.node),
            messages: messages.to_vec(),
            flows: flows.to_vec(),
            key_exprs: keys.to_vec(),
            why: why.to_owned(),
        });
    }

    /// Publishes on `keys`, consumed by subscribers on `watchers`.
    fn publish(&mut self, name: &str, keys: &[String], watchers: &[String], why: &str) {
        self.add(&format!("{name}.put"), &[Message::Put], &[Flow::Ingress], keys, why);
        self.add(
            &format!("{name}.matching"),
            &[Message::DeclareSubscriber],
            &[Flow::Egress],
            watchers,
            "its publisher (or the robot's local router) only sends once it has heard of the consumer's subscription",
        );
    }

    /// Subscribes to `keys`.
    fn subscribe(&mut self, name: &str, keys: &[String], why: &str) {
        self.add(&format!("{name}.sub"), &[Message::DeclareSubscriber], &[Flow::Ingress], keys, why);
        self.add(&format!("{name}.data"), &[Message::Put], &[Flow::Egress], keys, "the samples of that subscription");
    }

    /// Declares a queryable on `keys` and answers its queries.
    fn serve(&mut self, name: &str, keys: &[String], why: &str) {
        self.add(&format!("{name}.serve"), &[Message::DeclareQueryable, Message::Reply], &[Flow::Ingress], keys, why);
        self.add(&format!("{name}.queries"), &[Message::Query], &[Flow::Egress], keys, "the queries it answers");
    }

    /// Queries `keys`.
    fn query(&mut self, name: &str, keys: &[String], why: &str) {
        self.add(&format!("{name}.query"), &[Message::Query], &[Flow::Ingress], keys, why);
        self.add(
            &format!("{name}.replies"),
            &[Message::Reply, Message::DeclareQueryable],
            &[Flow::Egress],
            keys,
            "the replies, and the queryables' declarations (a querier, or the robot's local router, routes on them)",
        );
    }

    /// Holds liveliness tokens on `keys`.
    fn token(&mut self, name: &str, keys: &[String], why: &str) {
        self.add(&format!("{name}.token"), &[Message::LivelinessToken], &[Flow::Ingress], keys, why);
    }

    /// Watches liveliness tokens on `keys` (with history).
    fn watch(&mut self, name: &str, keys: &[String], why: &str) {
        self.add(
            &format!("{name}.watch"),
            &[Message::DeclareLivelinessSubscriber, Message::LivelinessQuery],
            &[Flow::Ingress],
            keys,
            why,
        );
        self.add(
            &format!("{name}.tokens"),
            &[Message::LivelinessToken],
            &[Flow::Egress],
            keys,
            "the tokens it watches",
        );
    }

    /// Follows `key` with a zenoh-ext advanced subscriber with history, late-publisher detection,
    /// heartbeat recovery and subscriber detection (`watch_desired`, `watch_latest`).
    fn follow(&mut self, name: &str, key: &str, why: &str) {
        let key = key.to_owned();
        self.subscribe(name, &[key.clone(), adv_pub(&key)], why);
        self.add(
            &format!("{name}.history"),
            &[Message::Query],
            &[Flow::Ingress],
            &[adv_all(&key)],
            "history and missed-sample queries go to the publishers' caches under <key>/@adv",
        );
        self.add(
            &format!("{name}.history-replies"),
            &[Message::Reply],
            &[Flow::Egress],
            std::slice::from_ref(&key),
            "a cache replies with the cached sample, whose key is <key> itself",
        );
        self.add(
            &format!("{name}.caches"),
            &[Message::DeclareQueryable],
            &[Flow::Egress],
            &[adv_all(&key)],
            "the caches' queryable declarations (a robot's local router routes history queries on them)",
        );
        self.watch(
            &format!("{name}.publishers"),
            &[adv_pub(&key)],
            "late-publisher detection: the publishers' liveliness",
        );
        self.token(
            &format!("{name}.presence"),
            &[adv_sub(&key)],
            "subscriber detection: its own liveliness under <key>/@adv/sub",
        );
    }

    /// Everything of the deployment.
    fn everything(&mut self, keys: &Keys, why: &str) {
        let all = [keys.everything(), adv_all(&keys.ckpt_latest()), adv_all(&keys.all_desired())];
        self.add("all", &Message::ALL, &[Flow::Ingress, Flow::Egress], &all, why);
    }
}

fn worker_rules(keys: &Keys, id: &str) -> Result<Vec<Rule>> {
    let w = WorkerId::new(id).map_err(|e| OpsError::field("workers.id", e.to_string()))?;
    let mut g = Grants::new(id);
    g.token("membership", &[keys.worker(&w)], "its membership token: the trainer leases shards only to live workers");
    g.token("eval-capable", &[keys.eval_worker(&w)], "tells the trainer's eval scheduler it can run evaluation jobs");
    g.publish("shards", &[keys.shards(&w)], &[keys.all_shards()], "announces the shards it serves to the trainer");
    g.publish("progress", &[keys.progress(&w)], &[keys.all_progress()], "heartbeats and lease outcomes to the trainer");
    g.publish("batches", &[keys.worker_batches(&w)], &[keys.all_batches()], "the sample batches of its leases");
    g.publish("eval-results", &[keys.eval_results(&w)], &[keys.all_eval_results()], "its evaluation results");
    g.subscribe("leases", &[keys.lease(&w)], "lease grants and revokes addressed to it");
    g.subscribe("credits", &[keys.credit(&w)], "flow-control credits addressed to it");
    g.subscribe("eval-jobs", &[keys.eval_jobs(&w)], "evaluation jobs addressed to it");
    g.watch("trainer", &[keys.trainer()], "the trainer's liveliness (a worker drops its leases when the trainer goes)");
    let ckpt = [keys.all_ckpt_manifests(), keys.all_ckpt_chunks()];
    g.query("ckpt-fetch", &ckpt, "fetches the checkpoint of an eval job (signed manifest, verified chunks)");
    g.query("env", &env_keys(keys), "runs evaluation episodes on an environment server (--eval-environment zenoh)");
    g.serve(
        "ckpt-serve",
        &ckpt,
        "serves its checkpoint cache to peers; safe: manifests are signed, chunks checked against them",
    );
    Ok(g.rules)
}

fn robot_rules(keys: &Keys, id: &str) -> Result<Vec<Rule>> {
    let r = RobotId::new(id).map_err(|e| OpsError::field("robots.id", e.to_string()))?;
    let mut g = Grants::new(id);
    g.token("agent", &[keys.agent(&r)], "its agent's liveliness: the rollout controller sees it online");
    g.publish("status", &[keys.status(&r)], &[keys.all_status()], "its own fleet status (version, health)");
    g.publish("offers", &[keys.episode_offer(&r)], &[keys.all_episode_offers()], "offers of its recorded episodes");
    g.serve("episodes", &[keys.episode_chunks(&r)], "serves the chunks of its own episodes to the trainer's ingest");
    g.subscribe("acks", &[keys.episode_ack(&r)], "the trainer's acks of its episodes (then it deletes them)");
    g.watch("trainer", &[keys.trainer()], "the trainer's liveliness (uploads resume when it appears)");
    g.follow("desired", &keys.desired(&r), "its own desired state, with history so it converges after a reboot");
    g.follow("latest", &keys.ckpt_latest(), "read-only checkpoint announcements (cannot announce: no put, no cache)");
    let ckpt = [keys.all_ckpt_manifests(), keys.all_ckpt_chunks()];
    g.query("ckpt-fetch", &ckpt, "fetches the checkpoint it is told to run (signed manifest, verified chunks)");
    g.query("env", &env_keys(keys), "drives an outside simulator (the agent's [environment] kind = \"zenoh\")");
    g.serve(
        "ckpt-serve",
        &ckpt,
        "serves checkpoints it holds to peers (agent checkpoints.serve_peers); safe: signed, verified",
    );
    Ok(g.rules)
}

/// Every environment server's queryables, for the clients (workers, robots).
fn env_keys(keys: &Keys) -> [String; 2] {
    [keys.all_env_resets(), keys.all_env_acts()]
}

fn environment_rules(keys: &Keys, id: &str) -> Result<Vec<Rule>> {
    let e = EnvId::new(id).map_err(|e| OpsError::field("environments.id", e.to_string()))?;
    let mut g = Grants::new(id);
    g.serve("env", &[keys.env_reset(&e), keys.env_act(&e)], "its own reset and act queryables, nothing else");
    Ok(g.rules)
}

fn operator_rules(keys: &Keys, id: &str) -> Vec<Rule> {
    let mut g = Grants::new(id);
    g.query(
        "admin",
        &[keys.rollout_admin()],
        "rollout and fleet commands: typed requests to the daemon's admin queryable",
    );
    g.subscribe("status", &[keys.all_status()], "read-only fleet status");
    g.follow("latest", &keys.ckpt_latest(), "read-only checkpoint announcements");
    g.rules
}

/// The policy of site router `router`: the rules of every other node of `inventory`.
pub fn policy(inventory: &Inventory, router: &str) -> Result<AccessPolicy> {
    let keys = inventory.keys()?;
    let mut nodes = Vec::new();
    for node in inventory.nodes() {
        let rules = match node.role {
            Role::Router if node.id == router => continue,
            Role::Router => {
                let mut g = Grants::new(&node.id);
                g.everything(
                    &keys,
                    "another site router: it forwards every node's traffic and is as trusted as this one",
                );
                g.rules
            }
            Role::Trainer => {
                let mut g = Grants::new(&node.id);
                g.everything(&keys, "the trainer owns the control plane, announces and serves checkpoints");
                g.rules
            }
            Role::Worker => worker_rules(&keys, &node.id)?,
            Role::Robot => robot_rules(&keys, &node.id)?,
            Role::Operator => operator_rules(&keys, &node.id),
            Role::Environment => environment_rules(&keys, &node.id)?,
        };
        nodes.push(NodeRules { node: node.id.clone(), role: node.role, rules });
    }
    Ok(AccessPolicy { router: router.to_owned(), nodes })
}

impl fmt::Display for AccessPolicy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for n in &self.nodes {
            writeln!(f, "{} ({}):", n.node, n.role.name())?;
            for r in &n.rules {
                let m: Vec<_> = r.messages.iter().map(|m| m.name()).collect();
                let fl: Vec<_> = r.flows.iter().map(|f| f.name()).collect();
                writeln!(f, "  {} [{}] {} {:?}  // {}", r.id, fl.join(","), m.join(","), r.key_exprs, r.why)?;
            }
        }
        Ok(())
    }
}
