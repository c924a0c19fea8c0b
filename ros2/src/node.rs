//! A minimal ROS 2 node on a Zenoh session, as rmw_zenoh would run it: a node token, and
//! publishers and subscriptions with their tokens, keys and attachments. Enough to be a
//! first-class member of a robot's ROS 2 graph without a ROS installation.
//!
//! The API is blocking (Zenoh's `wait()`): it is called from the agent's control thread,
//! never from inside an async runtime. Subscriptions deliver on Zenoh's threads through a
//! callback, which must return quickly (store the latest sample and leave).

use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::Serialize;
use zenoh::Wait;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher as ZPublisher, Subscriber};
use zenoh::qos::{CongestionControl, Reliability as ZReliability};
use zenoh::sample::Sample;

use crate::error::{Error, Result};
use crate::msgs;
use crate::names::{resolve_topic, validate_namespace, validate_node_name};
use crate::rmw_zenoh::{Attachment, Entity, EntityKind, Qos, Reliability, TopicInfo, dds_type_name, topic_key_expr};
use crate::typehash::rihs01;

fn zerr(what: &'static str) -> impl Fn(zenoh::Error) -> Error {
    move |e| Error::Zenoh { what, reason: e.to_string() }
}

/// Opens a session the way rmw_zenoh's default session config does: a peer that connects to
/// the robot's router (`rmw_zenohd`, default `tcp/127.0.0.1:7447`), with multicast scouting
/// off (peers learn each other through the router's gossip) and listening on loopback only.
pub fn open_session(router: &str) -> Result<zenoh::Session> {
    let mut config = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, key: &str, value: String| {
        c.insert_json5(key, &value).map_err(|e| Error::Zenoh { what: "session config", reason: format!("{key}: {e}") })
    };
    set(&mut config, "mode", "\"peer\"".into())?;
    let endpoint = serde_json_string(router);
    set(&mut config, "connect/endpoints", format!("[{endpoint}]"))?;
    set(&mut config, "listen/endpoints", "[\"tcp/127.0.0.1:0\"]".into())?;
    set(&mut config, "scouting/multicast/enabled", "false".into())?;
    zenoh::open(config).wait().map_err(zerr("open session"))
}

/// A JSON string literal of `s` (endpoints are ASCII; quotes and backslashes escaped).
fn serde_json_string(s: &str) -> String {
    let mut out = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// Nanoseconds since the Unix epoch, for attachments and headers.
pub fn now_ns() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
}

/// A node: its identity in the graph, and the counter its endpoints take their ids from.
pub struct Node {
    session: zenoh::Session,
    identity: Entity,
    next_id: AtomicU64,
    _token: LivelinessToken,
}

/// A publisher with its token; every sample carries the next sequence number.
pub struct Publisher {
    publisher: ZPublisher<'static>,
    type_name: &'static str,
    gid: [u8; 16],
    sequence: AtomicI64,
    topic: String,
    _token: LivelinessToken,
}

/// A subscription with its token; dropping it stops the callback and removes the token.
pub struct Subscription {
    topic: String,
    _subscriber: Subscriber<()>,
    _token: LivelinessToken,
}

/// One received sample.
pub struct Received<'a> {
    /// The CDR payload.
    pub payload: &'a [u8],
    /// The rmw_zenoh attachment, when the sample carries a valid one.
    pub attachment: Option<Attachment>,
}

impl Node {
    /// Declares node `name` in namespace `namespace` on ROS domain `domain`.
    pub fn new(session: zenoh::Session, domain: u32, namespace: &str, name: &str) -> Result<Node> {
        validate_namespace(namespace)?;
        validate_node_name(name)?;
        let identity = Entity {
            domain,
            zid: session.zid().to_string(),
            node_id: 0,
            id: 0,
            kind: EntityKind::Node,
            enclave: "/".into(),
            namespace: namespace.to_string(),
            node_name: name.to_string(),
            topic: None,
        };
        let token =
            session.liveliness().declare_token(identity.keyexpr()).wait().map_err(zerr("declare node token"))?;
        Ok(Node { session, identity, next_id: AtomicU64::new(1), _token: token })
    }

    /// The node's own token.
    pub fn identity(&self) -> &Entity {
        &self.identity
    }

    /// The fully qualified name of `topic` for this node.
    pub fn resolve(&self, topic: &str) -> Result<String> {
        resolve_topic(topic, &self.identity.namespace, &self.identity.node_name)
    }

    fn endpoint(&self, kind: EntityKind, topic: &str, type_name: &str, qos: Qos) -> Result<(Entity, String)> {
        let name = self.resolve(topic)?;
        let hash = rihs01(type_name)?;
        let key = topic_key_expr(self.identity.domain, &name, type_name, &hash)?;
        let entity = Entity {
            id: self.next_id.fetch_add(1, Ordering::Relaxed),
            kind,
            topic: Some(TopicInfo { name, type_name: dds_type_name(type_name)?, type_hash: hash, qos }),
            ..self.identity.clone()
        };
        Ok((entity, key))
    }

    /// A publisher of `type_name` (`pkg/msg/Type`, one of [`crate::definitions`]) on `topic`.
    pub fn publisher(&self, topic: &str, type_name: &'static str, qos: Qos) -> Result<Publisher> {
        let (entity, key) = self.endpoint(EntityKind::Publisher, topic, type_name, qos)?;
        let reliability =
            if qos.reliability == Reliability::BestEffort { ZReliability::BestEffort } else { ZReliability::Reliable };
        // Commands must not queue behind a slow link: a late twist is worse than a dropped one.
        let publisher = self
            .session
            .declare_publisher(key)
            .reliability(reliability)
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(zerr("declare publisher"))?;
        let token = self
            .session
            .liveliness()
            .declare_token(entity.keyexpr())
            .wait()
            .map_err(zerr("declare publisher token"))?;
        let topic = entity.topic.as_ref().map(|t| t.name.clone()).unwrap_or_default();
        Ok(Publisher { publisher, type_name, gid: entity.gid(), sequence: AtomicI64::new(0), topic, _token: token })
    }

    /// A subscription to `topic` of `type_name`; `on_sample` runs on Zenoh's threads.
    pub fn subscribe<F>(&self, topic: &str, type_name: &str, qos: Qos, on_sample: F) -> Result<Subscription>
    where
        F: Fn(Received<'_>) + Send + Sync + 'static,
    {
        let (entity, key) = self.endpoint(EntityKind::Subscription, topic, type_name, qos)?;
        let subscriber = self
            .session
            .declare_subscriber(key)
            .callback(move |sample: Sample| {
                let payload = sample.payload().to_bytes();
                let attachment = sample.attachment().and_then(|a| Attachment::decode(&a.to_bytes()).ok());
                on_sample(Received { payload: &payload, attachment });
            })
            .wait()
            .map_err(zerr("declare subscriber"))?;
        let token = self
            .session
            .liveliness()
            .declare_token(entity.keyexpr())
            .wait()
            .map_err(zerr("declare subscription token"))?;
        let topic = entity.topic.as_ref().map(|t| t.name.clone()).unwrap_or_default();
        Ok(Subscription { topic, _subscriber: subscriber, _token: token })
    }
}

impl Publisher {
    /// Publishes `msg` (CDR) with the next attachment.
    pub fn publish<T: Serialize>(&self, msg: &T) -> Result<()> {
        let payload = msgs::encode(msg, self.type_name)?;
        let attachment = Attachment {
            sequence_number: self.sequence.fetch_add(1, Ordering::Relaxed) + 1,
            source_timestamp: now_ns(),
            source_gid: self.gid,
        };
        self.publisher.put(payload).attachment(attachment.encode()).wait().map_err(zerr("put"))
    }

    /// The fully qualified topic.
    pub fn topic(&self) -> &str {
        &self.topic
    }

    /// Samples published so far.
    pub fn published(&self) -> i64 {
        self.sequence.load(Ordering::Relaxed)
    }
}

impl Subscription {
    /// The fully qualified topic.
    pub fn topic(&self) -> &str {
        &self.topic
    }
}
