//! Evaluation: gradient-free closed-loop rollouts of a checkpoint on workers (filled in by the
//! evaluation issue; the shapes are fixed here so it adds logic, not a second mechanism).

use serde::{Deserialize, Serialize};

use super::{WirePrior, check_len, invalid};
use crate::error::Result;
use crate::ids::{CheckpointId, WorkerId};
use crate::kind::{Kind, Validate};

/// Longest scene or task name.
pub const MAX_NAME_LEN: usize = 256;
/// Most episodes in one job.
pub const MAX_JOB_EPISODES: usize = 1024;

/// One episode to run: a scene, a task in it, and the seed that makes it reproducible.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EvalEpisodeSpec {
    /// Simulator scene (world) name.
    pub scene: String,
    /// Task within the scene (start/goal pair or task spec name).
    pub task: String,
    /// Seed for the episode's randomness (start jitter, sampler noise).
    pub seed: u64,
}

/// Run these episodes with this checkpoint and report one [`EvalResult`] each.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EvalJob {
    /// Unique per trainer run; results refer to it.
    pub job: u64,
    /// The checkpoint to evaluate (fetched and verified by the worker like any peer).
    pub checkpoint: CheckpointId,
    /// Prior used to start the bridge.
    pub prior: WirePrior,
    /// Candidate action samples drawn per control step (the `k` of the metrics table).
    pub k: u32,
    /// Bridge sampler steps per action.
    pub sampler_steps: u32,
    /// Step cap per episode: an episode that has not reached the goal by then fails.
    pub max_steps: u32,
    /// The episodes.
    pub episodes: Vec<EvalEpisodeSpec>,
    /// Milliseconds from receipt before the trainer reschedules the job elsewhere.
    pub deadline_ms: u64,
}

impl Validate for EvalJob {
    fn validate(&self) -> Result<()> {
        let n = self.episodes.len();
        if n == 0 || n > MAX_JOB_EPISODES {
            return Err(invalid(Kind::EvalJob, "episodes", format!("must hold 1..={MAX_JOB_EPISODES}, has {n}")));
        }
        if self.k == 0 {
            return Err(invalid(Kind::EvalJob, "k", "must be >= 1"));
        }
        self.episodes.iter().try_for_each(|e| {
            check_len(Kind::EvalJob, "episodes[].scene", &e.scene, MAX_NAME_LEN)?;
            check_len(Kind::EvalJob, "episodes[].task", &e.task, MAX_NAME_LEN)
        })
    }
}

/// Metrics of one evaluation episode, with everything needed to reproduce and group it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    /// The job.
    pub job: u64,
    /// Index of the episode in the job's list (results may arrive out of order).
    pub episode: u32,
    /// The worker that ran it.
    pub worker: WorkerId,
    /// The checkpoint evaluated.
    pub checkpoint: CheckpointId,
    /// Scene, repeated so results can be grouped without the job at hand.
    pub scene: String,
    /// Task.
    pub task: String,
    /// Seed.
    pub seed: u64,
    /// Prior used.
    pub prior: WirePrior,
    /// Action samples per step.
    pub k: u32,
    /// The goal was reached.
    pub success: bool,
    /// Collisions during the episode.
    pub collisions: u32,
    /// Distance driven, metres.
    pub path_length_m: f32,
    /// Simulated time to the end of the episode, seconds.
    pub time_s: f32,
    /// Control steps taken.
    pub steps: u32,
    /// Set when the episode could not be run (scene missing, simulator error): metrics are void.
    pub error: Option<String>,
}

impl Validate for EvalResult {
    fn validate(&self) -> Result<()> {
        check_len(Kind::EvalResult, "scene", &self.scene, MAX_NAME_LEN)?;
        check_len(Kind::EvalResult, "task", &self.task, MAX_NAME_LEN)?;
        check_len(Kind::EvalResult, "error", self.error.as_deref().unwrap_or(""), super::data::MAX_TEXT_LEN)
    }
}

/// Aggregate of a checkpoint's evaluation, carried in manifests and announcements so a rollout
/// controller can compare checkpoints without the per-episode results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// Episodes aggregated.
    pub episodes: u32,
    /// Fraction of episodes that reached the goal, 0..=1.
    pub success_rate: f32,
    /// Mean collisions per episode.
    pub collisions_per_episode: f32,
    /// Mean path length, metres.
    pub mean_path_length_m: f32,
    /// Mean episode time, seconds.
    pub mean_time_s: f32,
}
