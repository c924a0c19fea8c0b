//! Evaluation: gradient-free closed-loop rollouts of a checkpoint on workers.
//!
//! The trainer splits one *evaluation* (a checkpoint × a list of episodes) into jobs, one per
//! worker. Every episode keeps its index in the evaluation, so when a worker dies its unfinished
//! episodes are sent elsewhere in a new job and the results are still counted once, by
//! (evaluation, index).

use serde::{Deserialize, Serialize};

use super::{WirePrior, check_len, invalid};
use crate::error::Result;
use crate::ids::{CheckpointId, WorkerId};
use crate::kind::{Kind, Validate};

/// Longest scene or task name.
pub const MAX_NAME_LEN: usize = 256;
/// Most episodes in one job.
pub const MAX_JOB_EPISODES: usize = 1024;
/// Largest simulator configuration carried in a job (TOML text).
pub const MAX_SIM_CONFIG_LEN: usize = 256 << 10;
/// Most candidate action chunks per control step.
pub const MAX_NUM_SAMPLES: u32 = 256;
/// Most bridge sampler steps.
pub const MAX_SAMPLER_STEPS: u32 = 1000;
/// Most (x, y) points of a returned trajectory trace (the worker subsamples longer ones).
pub const MAX_TRACE_POINTS: usize = 2048;

/// One episode to run: a scene, a task in it, and the seed that makes it reproducible.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EvalEpisodeSpec {
    /// Position of the episode in its evaluation; results are keyed by it.
    pub index: u32,
    /// Scene family (`indoor`, `outdoor` for the built-in simulator).
    pub scene: String,
    /// Seed of the world the scene generator builds.
    pub world_seed: u64,
    /// Task kind within the world (`basic`, `adaptation`).
    pub task: String,
    /// Seed of the task (start/goal pair, adaptation obstacles) and of the sampler noise.
    pub seed: u64,
}

/// Run these episodes with this checkpoint and report one [`EvalResult`] each.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EvalJob {
    /// The evaluation this job belongs to (unique per trainer run); results refer to it.
    pub eval: u64,
    /// Unique per trainer run; a re-sent job (after a worker died) gets a new number.
    pub job: u64,
    /// The checkpoint to evaluate (fetched and verified by the worker like any peer).
    pub checkpoint: CheckpointId,
    /// Prior used to start the bridge (ignored by a DDPM checkpoint, which starts from noise).
    pub prior: WirePrior,
    /// Sampler steps k (the paper's Table 2/3 axis). 0 runs the prior alone ("source").
    pub k: u32,
    /// Candidate action chunks generated per control step (the first one is followed).
    pub num_samples: u32,
    /// Control-step cap per episode on top of the simulator's own time limit.
    pub max_steps: u32,
    /// The simulator configuration (TOML), so every worker runs the same protocol whatever its
    /// local settings.
    pub sim_config: String,
    /// JPEG quality of the round trip each camera frame takes before the model sees it, so
    /// evaluation frames look like the (JPEG-recorded) training frames; 0 feeds them losslessly.
    pub jpeg_quality: u8,
    /// The episodes.
    pub episodes: Vec<EvalEpisodeSpec>,
    /// Milliseconds from receipt before the trainer reschedules unfinished episodes elsewhere.
    pub deadline_ms: u64,
}

impl Validate for EvalJob {
    fn validate(&self) -> Result<()> {
        let n = self.episodes.len();
        if n == 0 || n > MAX_JOB_EPISODES {
            return Err(invalid(Kind::EvalJob, "episodes", format!("must hold 1..={MAX_JOB_EPISODES}, has {n}")));
        }
        if self.num_samples == 0 || self.num_samples > MAX_NUM_SAMPLES {
            return Err(invalid(Kind::EvalJob, "num_samples", format!("must be 1..={MAX_NUM_SAMPLES}")));
        }
        if self.k > MAX_SAMPLER_STEPS {
            return Err(invalid(Kind::EvalJob, "k", format!("must be 0..={MAX_SAMPLER_STEPS}")));
        }
        check_len(Kind::EvalJob, "sim_config", &self.sim_config, MAX_SIM_CONFIG_LEN)?;
        if self.jpeg_quality > 100 {
            return Err(invalid(Kind::EvalJob, "jpeg_quality", "must be 0 (lossless) or 1..=100"));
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
    /// The evaluation.
    pub eval: u64,
    /// The job that carried the episode.
    pub job: u64,
    /// [`EvalEpisodeSpec::index`] (results may arrive out of order and more than once).
    pub episode: u32,
    /// The worker that ran it.
    pub worker: WorkerId,
    /// The checkpoint evaluated.
    pub checkpoint: CheckpointId,
    /// Scene, repeated so results can be grouped without the job at hand.
    pub scene: String,
    /// World seed.
    pub world_seed: u64,
    /// Task kind.
    pub task: String,
    /// Task seed.
    pub seed: u64,
    /// Prior used.
    pub prior: WirePrior,
    /// Sampler steps.
    pub k: u32,
    /// The goal was reached.
    pub success: bool,
    /// Why the episode ended (`goal_reached`, `timeout`, `stuck`, `step_cap`).
    pub termination: String,
    /// Collisions during the episode.
    pub collisions: u32,
    /// Distance driven, metres.
    pub path_length_m: f32,
    /// Distance to the goal at the end, metres.
    pub final_goal_distance_m: f32,
    /// Simulated time to the end of the episode, seconds.
    pub time_s: f32,
    /// Control steps taken.
    pub steps: u32,
    /// Mean policy inference time per control step, milliseconds.
    pub inference_ms: f32,
    /// The driven path, (x, y) in world metres, subsampled to at most [`MAX_TRACE_POINTS`].
    pub trace: Vec<[f32; 2]>,
    /// Set when the episode could not be run (scene missing, simulator error): metrics are void.
    pub error: Option<String>,
}

impl Validate for EvalResult {
    fn validate(&self) -> Result<()> {
        check_len(Kind::EvalResult, "scene", &self.scene, MAX_NAME_LEN)?;
        check_len(Kind::EvalResult, "task", &self.task, MAX_NAME_LEN)?;
        check_len(Kind::EvalResult, "termination", &self.termination, MAX_NAME_LEN)?;
        if self.trace.len() > MAX_TRACE_POINTS {
            return Err(invalid(Kind::EvalResult, "trace", format!("more than {MAX_TRACE_POINTS} points")));
        }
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
