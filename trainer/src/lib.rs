//! navifleet-trainer: the library behind the `navifleet-trainer` binary.
//!
//! | module | what |
//! |---|---|
//! | [`config`] | `trainer.toml`: [`config::TrainerConfig`] |
//! | [`loader`] | the data side: workers over Zenoh ([`loader::DistributedLoader`]) or local files ([`loader::LocalLoader`]), same order, same batches, exactly once per epoch |
//! | [`report`] | what people look at: metrics log (JSONL + CSV), loss/lr charts, evaluation tables (Markdown + CSV), trajectory pictures |
//! | [`train`] | the training loop, lr schedule, EMA, resumable state |
//! | [`publish`] | signed checkpoints into the store, announced on `ckpt/latest`, pruned |
//! | [`offline`] | action MSE against expert actions on held-out episodes (Table 2) |
//! | [`eval`] | evaluation plans and the scheduler that runs them on workers |
//! | [`finetune`] | fine-tuning on fleet episodes: the starting checkpoint, the frozen episode selection, the fleet/base mix |
//! | [`rollout`] | staged, quality-gated rollouts to robot groups: the controller, its daemon driver, the admin client |
#![deny(missing_docs)]

pub mod config;
pub mod eval;
pub mod finetune;
pub mod ingest;
pub mod loader;
pub mod offline;
pub mod publish;
pub mod report;
pub mod rollout;
pub mod train;
