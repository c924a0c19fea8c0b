//! Liveliness tokens: how each node, publisher and subscription announces itself. The ROS 2
//! graph (`ros2 node list`, `ros2 topic list`, matched-endpoint counts) is built from them
//! alone, and a token vanishes when its session dies, so the graph heals by itself.

use xxhash_rust::xxh3::xxh3_128;

use super::qos::Qos;
use crate::error::{Error, Result};

/// The admin space every token lives under.
pub const ADMIN_SPACE: &str = "@ros2_lv";

/// What `/` inside a token part is written as.
const SLASH_REPLACEMENT: char = '%';

/// The most parts a token may have (admin space … QoS).
const MAX_PARTS: usize = 13;
/// The parts a node token has.
const NODE_PARTS: usize = 9;

/// What kind of graph entity a token announces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EntityKind {
    /// A node (`NN`).
    Node,
    /// A publisher (`MP`).
    Publisher,
    /// A subscription (`MS`).
    Subscription,
    /// A service server (`SS`).
    Service,
    /// A service client (`SC`).
    Client,
}

impl EntityKind {
    /// The token's two-letter code.
    pub fn code(self) -> &'static str {
        match self {
            EntityKind::Node => "NN",
            EntityKind::Publisher => "MP",
            EntityKind::Subscription => "MS",
            EntityKind::Service => "SS",
            EntityKind::Client => "SC",
        }
    }

    fn parse(code: &str) -> Option<EntityKind> {
        Some(match code {
            "NN" => EntityKind::Node,
            "MP" => EntityKind::Publisher,
            "MS" => EntityKind::Subscription,
            "SS" => EntityKind::Service,
            "SC" => EntityKind::Client,
            _ => return None,
        })
    }
}

/// The topic part of an endpoint's token.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    /// Fully qualified topic name, e.g. `/robot1/cmd_vel`.
    pub name: String,
    /// The DDS-style type name (`geometry_msgs::msg::dds_::Twist_`).
    pub type_name: String,
    /// `RIHS01_…`.
    pub type_hash: String,
    /// The endpoint's QoS.
    pub qos: Qos,
}

/// One graph entity, as its token describes it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Entity {
    /// ROS domain id.
    pub domain: u32,
    /// The Zenoh session id, lowercase hex.
    pub zid: String,
    /// The node's id within its session.
    pub node_id: u64,
    /// The entity's id within its session (a node's equals its `node_id`).
    pub id: u64,
    /// The kind.
    pub kind: EntityKind,
    /// The security enclave (`/` when none).
    pub enclave: String,
    /// The node's namespace (`/` for the root).
    pub namespace: String,
    /// The node's name.
    pub node_name: String,
    /// For publishers, subscriptions, services and clients.
    pub topic: Option<TopicInfo>,
}

/// `/` → `%`, as rmw_zenoh writes names into a single key expression part.
pub fn mangle(name: &str) -> String {
    name.replace('/', &SLASH_REPLACEMENT.to_string())
}

/// `%` → `/`.
pub fn demangle(part: &str) -> String {
    part.replace(SLASH_REPLACEMENT, "/")
}

impl Entity {
    /// The token's key expression.
    pub fn keyexpr(&self) -> String {
        let mut parts = vec![
            ADMIN_SPACE.to_string(),
            self.domain.to_string(),
            self.zid.clone(),
            self.node_id.to_string(),
            self.id.to_string(),
            self.kind.code().to_string(),
            mangle(&self.enclave),
            mangle(&self.namespace),
            mangle(&self.node_name),
        ];
        if let Some(t) = &self.topic {
            parts.extend([mangle(&t.name), mangle(&t.type_name), mangle(&t.type_hash), t.qos.to_keyexpr()]);
        }
        parts.join("/")
    }

    /// The entity's GID (what every sample's attachment carries as its source): XXH3-128 of
    /// the token's key expression, low 64 bits first, each little-endian.
    pub fn gid(&self) -> [u8; 16] {
        gid_of(&self.keyexpr())
    }

    /// Parses a token's key expression (another node's, seen on the liveliness subscriber).
    pub fn parse(keyexpr: &str) -> Result<Entity> {
        let bad = |reason: String| Error::wire("liveliness token", format!("{keyexpr:?}: {reason}"));
        let parts: Vec<&str> = keyexpr.split('/').collect();
        if parts.len() != NODE_PARTS && parts.len() != MAX_PARTS {
            return Err(bad(format!("{} parts, expected {NODE_PARTS} or {MAX_PARTS}", parts.len())));
        }
        if parts.iter().any(|p| p.is_empty()) {
            return Err(bad("an empty part".into()));
        }
        if parts[0] != ADMIN_SPACE {
            return Err(bad(format!("not under {ADMIN_SPACE}")));
        }
        let number = |s: &str, what: &str| s.parse::<u64>().map_err(|_| bad(format!("{what} {s:?} is not a number")));
        let domain = u32::try_from(number(parts[1], "domain")?).map_err(|_| bad("domain out of range".into()))?;
        let zid = parts[2];
        if !zid.chars().all(|c| c.is_ascii_hexdigit()) {
            return Err(bad(format!("zid {zid:?} is not hex")));
        }
        let kind = EntityKind::parse(parts[5]).ok_or_else(|| bad(format!("unknown entity kind {:?}", parts[5])))?;
        let topic = match (kind, parts.len()) {
            (EntityKind::Node, NODE_PARTS) => None,
            (EntityKind::Node, _) => return Err(bad("a node token with a topic".into())),
            (_, MAX_PARTS) => Some(TopicInfo {
                name: demangle(parts[9]),
                type_name: demangle(parts[10]),
                type_hash: demangle(parts[11]),
                qos: Qos::parse(parts[12])?,
            }),
            _ => return Err(bad("an endpoint token without its topic".into())),
        };
        Ok(Entity {
            domain,
            zid: zid.to_string(),
            node_id: number(parts[3], "node id")?,
            id: number(parts[4], "entity id")?,
            kind,
            enclave: demangle(parts[6]),
            namespace: demangle(parts[7]),
            node_name: demangle(parts[8]),
            topic,
        })
    }
}

/// The GID of the entity whose token is `keyexpr`.
pub fn gid_of(keyexpr: &str) -> [u8; 16] {
    let h = xxh3_128(keyexpr.as_bytes());
    let mut gid = [0u8; 16];
    gid[..8].copy_from_slice(&(h as u64).to_le_bytes());
    gid[8..].copy_from_slice(&((h >> 64) as u64).to_le_bytes());
    gid
}

#[cfg(test)]
mod tests {
    use super::*;

    fn publisher() -> Entity {
        Entity {
            domain: 0,
            zid: "a1b2c3d4e5f60718293a4b5c6d7e8f90".into(),
            node_id: 0,
            id: 3,
            kind: EntityKind::Publisher,
            enclave: "/".into(),
            namespace: "/robot1".into(),
            node_name: "navifleet_agent".into(),
            topic: Some(TopicInfo {
                name: "/robot1/cmd_vel".into(),
                type_name: "geometry_msgs::msg::dds_::Twist_".into(),
                type_hash: "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a".into(),
                qos: Qos::DEFAULT,
            }),
        }
    }

    #[test]
    fn tokens_have_rmw_zenohs_layout_and_parse_back() {
        let p = publisher();
        assert_eq!(
            p.keyexpr(),
            "@ros2_lv/0/a1b2c3d4e5f60718293a4b5c6d7e8f90/0/3/MP/%/%robot1/navifleet_agent/%robot1%cmd_vel/\
             geometry_msgs::msg::dds_::Twist_/RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a/::,10:,:,:,,"
        );
        assert_eq!(Entity::parse(&p.keyexpr()).unwrap(), p);
        let node = Entity { kind: EntityKind::Node, id: 0, topic: None, namespace: "/".into(), ..p };
        assert_eq!(node.keyexpr(), "@ros2_lv/0/a1b2c3d4e5f60718293a4b5c6d7e8f90/0/0/NN/%/%/navifleet_agent");
        assert_eq!(Entity::parse(&node.keyexpr()).unwrap(), node);
    }

    #[test]
    fn malformed_tokens_are_errors() {
        let good = publisher().keyexpr();
        for bad in [
            "".to_string(),
            good.replace("@ros2_lv", "@ros3_lv"),
            good.replace("/MP/", "/XX/"),
            good.replace("/0/3/", "/0/x/"),
            good.replace("/0/a1b2", "/0/zz"),
            good.replace("::,10:,:,:,,", "bad"),
            good.rsplit_once('/').map(|(a, _)| a.to_string()).unwrap_or_default(),
            good.replace("/MP/", "/NN/"),
            good.replace("/%/%robot1/", "//%robot1/"),
        ] {
            assert!(Entity::parse(&bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn gid_is_the_xxh3_of_the_token() {
        let p = publisher();
        let gid = p.gid();
        assert_eq!(gid, gid_of(&p.keyexpr()));
        let other = Entity { id: 4, ..publisher() };
        assert_ne!(other.gid(), gid);
    }
}
