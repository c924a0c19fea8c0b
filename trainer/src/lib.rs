//! navifleet-trainer: the trainer's library.
//!
//! Today it holds the data side of training: [`loader`], which feeds the training loop from
//! data workers over Zenoh ([`loader::DistributedLoader`]) or from local files
//! ([`loader::LocalLoader`]) with the same order, the same batches and exactly-once delivery
//! per epoch. The training loop, checkpoints and evaluation scheduling join it as modules of
//! their own.
#![deny(missing_docs)]

pub mod loader;
