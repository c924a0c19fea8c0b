//! navifleet's network security tooling: one inventory of the deployment's nodes becomes a PKI
//! (a CA and a certificate per node, CN = node id) and the Zenoh configs of every site router,
//! robot router and client node, with TLS-only links, mutual TLS, and an access control that
//! confines each node to the keys its code uses.
//!
//! # Layout
//!
//! | module | what |
//! |---|---|
//! | [`inventory`] | the inventory TOML: routers, trainers, workers, robots, operators; validation |
//! | [`pki`] | CA + per-node ECDSA P-256 certificates, idempotent, `--renew`, verification |
//! | [`acl`] | the access-control policy per role, built with `navifleet_protocol::Keys`, and an offline evaluator |
//! | [`configs`] | `router-<id>.json5`, `robot-<id>.json5`, `node-<id>.json5`, checked by Zenoh's parser |
//! | [`json5`] | the commented JSON5 writer |
//! | [`fsutil`] | atomic writes (fsync + rename, keys 0600), bounded reads |
//! | [`error`] | [`OpsError`], [`Result`] |
//!
//! The binary `navifleet-ops` has two commands: `pki --inventory inv.toml --out pki/` and
//! `zenoh-config --inventory inv.toml --pki pki/ --out zenoh/`.

#![deny(missing_docs)]

pub mod acl;
pub mod configs;
pub mod error;
pub mod fsutil;
pub mod inventory;
pub mod json5;
pub mod pki;

pub use error::{OpsError, Result};
pub use inventory::{Inventory, Role};
