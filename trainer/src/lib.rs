//! navifleet-trainer: the library behind the `navifleet-trainer` binary.
//!
//! | module | what |
//! |---|---|
//! | [`config`] | `trainer.toml`: [`config::TrainerConfig`] |
//! | [`loader`] | the data side: workers over Zenoh ([`loader::DistributedLoader`]) or local files ([`loader::LocalLoader`]), same order, same batches, exactly once per epoch |
//! | [`report`] | what people look at: metrics log (JSONL + CSV), loss/lr charts, evaluation tables (Markdown + CSV), trajectory pictures |
//! | [`train`] | the training loop, lr schedule, EMA, resumable state |
#![deny(missing_docs)]

pub mod loader;
pub mod config;
pub mod train;
