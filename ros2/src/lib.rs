//! ROS 2 without a ROS installation: what the agent needs to join a robot's ROS 2 graph over
//! rmw_zenoh, and what episode files need to be ROS 2 bags that Foxglove and `ros2 bag` open.
//!
//! | module | what |
//! |---|---|
//! | [`definitions`] | the `.msg` definitions navifleet speaks, and their MCAP schemas |
//! | [`idl`] | the `.msg` language (fields, constants, defaults) |
//! | [`typehash`] | RIHS01 type hashes (REP 2011) |
//! | [`msgs`] | the message structs and their CDR encoding |
//! | [`names`] | ROS node, namespace and topic names, validated and resolved |
//! | [`rmw_zenoh`] | rmw_zenoh's key expressions, liveliness tokens, QoS and attachments |
//! | [`node`] (feature `node`) | a node, publishers and subscriptions on a Zenoh session |

pub mod definitions;
mod error;
pub mod idl;
pub mod msgs;
pub mod names;
#[cfg(feature = "node")]
pub mod node;
pub mod rmw_zenoh;
pub mod typehash;

pub use error::{Error, Result};
