//! Evaluation rollouts, trainer side: [`plan`] turns `[eval]` into evaluations, [`scheduler`]
//! runs them on the deployment's workers and gathers one result per episode. The report
//! (tables, trajectory pictures) is [`crate::report`].

pub mod plan;
pub mod scheduler;

pub use plan::{EvalRequest, episodes, plan};
pub use scheduler::{EvalOutcome, SchedulerConfig, run_evaluations};
