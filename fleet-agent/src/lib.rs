//! navifleet-agent: the robot side of the fleet. On each robot it pulls the checkpoint the
//! rollout controller wants (verified: signed manifest, per-chunk and whole-blob sha256), runs
//! NaviBridger in the control loop (the paper's topological navigation with the bridge sampler),
//! records every episode with its provenance, and uploads the episodes durably to the trainer,
//! where they feed fine-tuning.
//!
//! # Layout
//!
//! | module | concept |
//! |---|---|
//! | [`agent`] | `run(parts, shutdown)`: the service wiring the control thread to the network |
//! | [`config`] | `agent.toml`: every setting, defaults, validation |
//! | [`environment`] | the adapter trait a robot (or simulator) implements |
//! | [`simenv`] | the built-in simulator as an environment, with the simulated operator |
//! | [`ros2env`] | a ROS 2 robot over rmw_zenoh's wire format |
//! | [`zenohenv`] | an outside simulator over the environment protocol (`clients/python/` serves Gymnasium ones) |
//! | [`control`] | the control loop thread and one tick's decision (budget, limits, health) |
//! | [`pilot`] | a loaded checkpoint that drives (`PolicyPilot` on `TopoNavigator`), the probe |
//! | [`slots`] | the A/B model slots as a sans-I/O state machine (swap rules, rejection, retries) |
//! | [`loader`] | fetch → verify → load → probe jobs for the slots |
//! | [`status`] | `FleetStatus`: what it says and when it is published |
//! | [`persist`] | the active checkpoint across restarts (atomic state file) |
//! | [`latency`] | the p50 / p99 window |
//! | [`recorder`] | episodes into the spool with provenance |
//! | [`spool`] | the durable episode outbox |
//! | [`upload`] | offers, chunk serving and acks of spooled episodes |
//! | [`error`] | [`AgentError`], [`Result`] |
//!
//! # Use
//!
//! The binary (`navifleet-agent run --config agent.toml`) drives the built-in simulator, a ROS 2
//! robot (`kind = "ros2"`) or an outside simulator (`kind = "zenoh"`). Any other
//! robot links this library, implements [`environment::Environment`] for its stack and calls
//! [`agent::run`] with it; everything else (slots, health, recording, upload) is the same.

pub mod agent;
pub mod config;
pub mod control;
pub mod environment;
pub mod error;
pub mod latency;
pub mod loader;
pub mod persist;
pub mod pilot;
pub mod recorder;
pub mod ros2env;
pub mod simenv;
pub mod slots;
pub mod spool;
pub mod status;
pub mod task_cycle;
pub mod upload;
pub mod zenohenv;

pub use error::{AgentError, Result};
