//! rmw_zenoh's wire format: how a ROS 2 node on Zenoh names its data, announces itself and
//! stamps every sample, so that `ros2 node list`, `ros2 topic list/echo` and every rmw_zenoh
//! node see ours like any other.
//!
//! Taken from `rmw_zenoh_cpp` as released for ROS 2 Jazzy, Kilted and Rolling (the layout
//! with node and entity ids and type hashes in the liveliness tokens; sources
//! `rmw_zenoh_cpp/src/detail/liveliness_utils.cpp`, `attachment_helpers.cpp`, `qos.cpp`):
//!
//! | what | format | module |
//! |---|---|---|
//! | data key | `<domain>/<topic without leading slash>/<pkg>::msg::dds_::<Type>_/RIHS01_<hash>` | [`topic`] |
//! | liveliness token | `@ros2_lv/<domain>/<zid>/<nid>/<id>/<NN\|MP\|MS\|SS\|SC>/<enclave>/<ns>/<node>[/<topic>/<type>/<hash>/<qos>]`, `/` inside a part written `%` | [`liveliness`] |
//! | QoS in a token | `<rel>:<dur>:<hist>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<s>,<ns>`, a part equal to rmw_zenoh's default left empty | [`qos`] |
//! | attachment | zenoh-ext serialisation of (i64 sequence number, i64 source timestamp ns, `[u8; 16]` GID) | [`attachment`] |
//! | GID | XXH3-128 of the entity's liveliness key expression | [`liveliness::Entity::gid`] |
//!
//! Payloads are CDR ([`crate::msgs`]).

pub mod attachment;
pub mod liveliness;
pub mod qos;
pub mod topic;

pub use attachment::Attachment;
pub use liveliness::{Entity, EntityKind, TopicInfo};
pub use qos::{Durability, History, Qos, Reliability};
pub use topic::{dds_type_name, ros_type_name, topic_key_expr};
