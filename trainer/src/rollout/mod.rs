//! Staged, quality-gated rollouts of checkpoints to robot groups (`docs/rollout.md`): a canary,
//! then waves, each promoted only when its robots run the checkpoint and its health gate and the
//! checkpoint's evaluation pass; rolled back automatically on a failing gate, a rejection or a
//! timeout; state persisted so a restarted daemon continues where it was.
//!
//! | file | what |
//! |---|---|
//! | [`controller`] | [`Controller`]: the sans-I/O state machine (inputs, commands, desired-state rule) |
//! | [`judge`] | promotion, rollback, completion; [`judge::Health`] |
//! | [`commands`] | start, pause, resume, abort, rollback, pin, unpin |
//! | [`views`] | rollout and fleet views for the admin CLI |
//! | [`stages`] | canary + waves → robots per stage ([`plan_stages`]) |
//! | [`gate`] | gate syntax ([`parse_gate`]) and judging |
//! | [`state`] | what is persisted, atomic load/save |
//! | [`deployed`] | the deployed set in the store, read by retention |
//! | [`resolve`] | `latest` / id prefixes → a stored checkpoint |
//! | [`driver`] | the async I/O loop on a Zenoh session ([`driver::run`]) |
//! | [`admin`] | the admin client ([`admin::request`]) and request decoding |
//! | [`render`] | tables the CLI prints |
//! | [`config`] | `[rollout]` of `trainer.toml` ([`RolloutConfig`]) |
//! | [`error`] | [`RolloutError`] |

pub mod admin;
pub mod commands;
pub mod config;
pub mod controller;
pub mod deployed;
pub mod driver;
pub mod error;
pub mod gate;
pub mod judge;
pub mod render;
pub mod resolve;
pub mod stages;
pub mod state;
pub mod views;

#[cfg(test)]
mod tests;

pub use config::RolloutConfig;
pub use controller::{Command, Controller, ControllerConfig, Input, Output, StartRequest};
pub use driver::{DeployedHook, DriverConfig, DriverDeps, DriverReport, EvalFuture, Evaluator};
pub use error::{Result, RolloutError};
pub use gate::{GateError, parse_gate};
pub use stages::plan_stages;
pub use state::ControllerState;
