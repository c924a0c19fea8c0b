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
/// A localisation more than this many map nodes from the true closest node counts as off
/// ([`LocalizationStats::off_fraction`]): two nodes is about 0.6 m along the route at the
/// default map spacing, more than a sub-goal step, so the action is conditioned on the wrong place.
pub const LOST_ERROR_NODES: u32 = 2;
/// The share of an episode's localised ticks, counted from its end, that decides whether a failed
/// episode was lost ([`LocalizationStats::late_off_fraction`]): a robot that recovered from an
/// early slip was not lost when it failed, one that drifted off late was.
pub const LATE_WINDOW_SHARE: f64 = 0.4;

/// What an evaluation replaces with ground truth, so a failure can be pinned on one part of the
/// policy. The normal evaluation is [`EvalOracle::None`]; the others run the same episodes beside it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalOracle {
    /// The policy alone: learned localisation, learned actions.
    #[default]
    None,
    /// The policy's actions with the true localisation: the navigator is placed at the map node
    /// closest to the robot's exact pose and heads for the next one, so only the action
    /// generator is tested.
    #[serde(alias = "true_localization")]
    TrueLocalisation,
    /// The expert's actions with the learned localisation: the distance head still picks the
    /// sub-goal node, the simulator's planner and path follower drive to that node's pose, so
    /// only the localisation is tested.
    ExpertActions,
}

impl EvalOracle {
    /// Every oracle, [`EvalOracle::None`] first.
    pub const ALL: [EvalOracle; 3] = [EvalOracle::None, EvalOracle::TrueLocalisation, EvalOracle::ExpertActions];

    /// The name in configs, CSV and JSON (`none`, `true_localisation`, `expert_actions`).
    pub fn name(self) -> &'static str {
        match self {
            EvalOracle::None => "none",
            EvalOracle::TrueLocalisation => "true_localisation",
            EvalOracle::ExpertActions => "expert_actions",
        }
    }
}

/// Why an evaluation episode ended the way it did, one class per episode, so a report can say
/// which part of the policy failed. The worker decides it from the episode's metrics and its
/// localisation error; the rule is [`OutcomeClass`]'s variants' documentation, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutcomeClass {
    /// The episode could not be run or broke off (`EvalResult::error` is set).
    #[default]
    Error,
    /// The goal was reached.
    Success,
    /// Failed while the localisation was off: more than half of the last
    /// [`LATE_WINDOW_SHARE`] of the localised ticks were more than [`LOST_ERROR_NODES`] nodes
    /// from the true closest node.
    Lost,
    /// Failed, not lost, with at least one collision (or stuck in contact with an obstacle).
    Collision,
    /// Failed otherwise: out of time, step cap, or stuck in free space.
    Timeout,
}

impl OutcomeClass {
    /// The name in reports and JSON (`success`, `lost`, `collision`, `timeout`, `error`).
    pub fn name(self) -> &'static str {
        match self {
            OutcomeClass::Error => "error",
            OutcomeClass::Success => "success",
            OutcomeClass::Lost => "lost",
            OutcomeClass::Collision => "collision",
            OutcomeClass::Timeout => "timeout",
        }
    }
}

/// How far the navigator's localisation was from the truth over one episode, measured on every
/// control tick that localised: `localised node − closest map node to the exact pose`, in nodes.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LocalizationStats {
    /// Ticks that localised (the distance head ran, or the oracle placed the navigator).
    pub ticks: u32,
    /// Mean absolute error, nodes (0 without ticks).
    pub mean_abs_nodes: f32,
    /// Largest absolute error, nodes.
    pub max_abs_nodes: u32,
    /// Fraction of the ticks more than [`LOST_ERROR_NODES`] off, 0..=1.
    pub off_fraction: f32,
    /// The same fraction over the last [`LATE_WINDOW_SHARE`] of the ticks (what classifies a
    /// failed episode as [`OutcomeClass::Lost`]), 0..=1.
    pub late_off_fraction: f32,
}

impl LocalizationStats {
    fn validate(&self) -> Result<()> {
        let bad = |field: &str, reason: &str| invalid(Kind::EvalResult, format!("localization.{field}"), reason);
        if !(self.mean_abs_nodes.is_finite() && self.mean_abs_nodes >= 0.0) {
            return Err(bad("mean_abs_nodes", "must be finite and non-negative"));
        }
        if f64::from(self.mean_abs_nodes) > f64::from(self.max_abs_nodes) + 1e-3 {
            return Err(bad("mean_abs_nodes", "exceeds max_abs_nodes"));
        }
        for (field, v) in [("off_fraction", self.off_fraction), ("late_off_fraction", self.late_off_fraction)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(bad(field, "must be within 0..=1"));
            }
        }
        if self.ticks == 0 && *self != LocalizationStats::default() {
            return Err(bad("ticks", "is 0, so every statistic must be 0"));
        }
        Ok(())
    }
}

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
    /// What the worker replaces with ground truth (the normal evaluation: none).
    pub oracle: EvalOracle,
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
    /// The job's oracle, repeated so oracle rows can be told apart without the job at hand.
    pub oracle: EvalOracle,
    /// Which part failed: success, lost (localisation), collision, timeout, error.
    pub outcome: OutcomeClass,
    /// The navigator's localisation error against the exact pose.
    pub localization: LocalizationStats,
}

impl Validate for EvalResult {
    fn validate(&self) -> Result<()> {
        check_len(Kind::EvalResult, "scene", &self.scene, MAX_NAME_LEN)?;
        check_len(Kind::EvalResult, "task", &self.task, MAX_NAME_LEN)?;
        check_len(Kind::EvalResult, "termination", &self.termination, MAX_NAME_LEN)?;
        if self.trace.len() > MAX_TRACE_POINTS {
            return Err(invalid(Kind::EvalResult, "trace", format!("more than {MAX_TRACE_POINTS} points")));
        }
        check_len(Kind::EvalResult, "error", self.error.as_deref().unwrap_or(""), super::data::MAX_TEXT_LEN)?;
        // The class must agree with the flags it refines, or a report would count one episode
        // twice (a success that is also a failure).
        let expected = match (&self.error, self.success) {
            (Some(_), _) => Some(OutcomeClass::Error),
            (None, true) => Some(OutcomeClass::Success),
            (None, false) => None,
        };
        let consistent = match expected {
            Some(class) => self.outcome == class,
            None => !matches!(self.outcome, OutcomeClass::Error | OutcomeClass::Success),
        };
        if !consistent {
            return Err(invalid(
                Kind::EvalResult,
                "outcome",
                format!(
                    "{} does not match success = {} and error {}",
                    self.outcome.name(),
                    self.success,
                    if self.error.is_some() { "set" } else { "unset" }
                ),
            ));
        }
        self.localization.validate()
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

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::{decode, encode};

    fn result() -> EvalResult {
        EvalResult {
            eval: 1,
            job: 2,
            episode: 3,
            worker: WorkerId::new("w1").unwrap(),
            checkpoint: CheckpointId::new("ckpt").unwrap(),
            scene: "indoor".into(),
            world_seed: 4,
            task: "basic".into(),
            seed: 5,
            prior: WirePrior::Gaussian,
            k: 10,
            success: false,
            termination: "stuck".into(),
            collisions: 0,
            path_length_m: 1.5,
            final_goal_distance_m: 2.0,
            time_s: 30.0,
            steps: 120,
            inference_ms: 3.0,
            trace: vec![[0.0, 0.0]],
            error: None,
            oracle: EvalOracle::ExpertActions,
            outcome: OutcomeClass::Lost,
            localization: LocalizationStats {
                ticks: 120,
                mean_abs_nodes: 2.5,
                max_abs_nodes: 6,
                off_fraction: 0.4,
                late_off_fraction: 0.75,
            },
        }
    }

    #[test]
    fn the_new_fields_round_trip() {
        let r = result();
        assert_eq!(decode::<EvalResult>(&encode(&r).unwrap()).unwrap(), r);
        for oracle in EvalOracle::ALL {
            let job = EvalJob {
                eval: 1,
                job: 2,
                checkpoint: CheckpointId::new("ckpt").unwrap(),
                prior: WirePrior::Rule,
                k: 4,
                num_samples: 2,
                max_steps: 10,
                sim_config: String::new(),
                jpeg_quality: 0,
                oracle,
                episodes: vec![EvalEpisodeSpec {
                    index: 0,
                    scene: "s".into(),
                    world_seed: 0,
                    task: "t".into(),
                    seed: 0,
                }],
                deadline_ms: 5,
            };
            assert_eq!(decode::<EvalJob>(&encode(&job).unwrap()).unwrap(), job);
        }
    }

    #[test]
    fn the_class_must_match_success_and_error() {
        let ok = |r: &EvalResult| r.validate().is_ok();
        let r = result();
        assert!(ok(&r));
        for class in [OutcomeClass::Collision, OutcomeClass::Timeout] {
            assert!(ok(&EvalResult { outcome: class, ..r.clone() }));
        }
        // A failure cannot be a success or an error without its flag.
        assert!(!ok(&EvalResult { outcome: OutcomeClass::Success, ..r.clone() }));
        assert!(!ok(&EvalResult { outcome: OutcomeClass::Error, ..r.clone() }));
        // A success must say so, and an errored episode is an error whatever else it says.
        let won = EvalResult { success: true, ..r.clone() };
        assert!(!ok(&won));
        assert!(ok(&EvalResult { outcome: OutcomeClass::Success, ..won.clone() }));
        let broken = EvalResult { error: Some("no scene".into()), ..won };
        assert!(!ok(&broken));
        assert!(ok(&EvalResult { outcome: OutcomeClass::Error, ..broken }));
        // The sender refuses it too.
        assert!(encode(&EvalResult { outcome: OutcomeClass::Success, ..r }).is_err());
    }

    #[test]
    fn localisation_statistics_are_bounded() {
        let r = result();
        let with = |f: &dyn Fn(&mut LocalizationStats)| {
            let mut r = r.clone();
            f(&mut r.localization);
            r.validate()
        };
        assert!(with(&|_| {}).is_ok());
        assert!(with(&|l| l.mean_abs_nodes = f32::NAN).is_err());
        assert!(with(&|l| l.mean_abs_nodes = -0.5).is_err());
        assert!(with(&|l| l.mean_abs_nodes = 7.0).is_err(), "mean above max");
        assert!(with(&|l| l.off_fraction = 1.5).is_err());
        assert!(with(&|l| l.late_off_fraction = f32::NAN).is_err());
        assert!(with(&|l| l.ticks = 0).is_err(), "statistics without ticks");
        assert!(with(&|l| *l = LocalizationStats::default()).is_ok());
        let e = with(&|l| l.off_fraction = -0.1).unwrap_err().to_string();
        assert!(e.contains("localization.off_fraction"), "{e}");
    }

    #[test]
    fn oracle_names_parse_back() {
        for o in EvalOracle::ALL {
            let json = serde_json::to_string(&o).unwrap();
            assert_eq!(json, format!("\"{}\"", o.name()));
            assert_eq!(serde_json::from_str::<EvalOracle>(&json).unwrap(), o);
        }
        assert_eq!(serde_json::from_str::<EvalOracle>("\"true_localization\"").unwrap(), EvalOracle::TrueLocalisation);
        assert!(serde_json::from_str::<EvalOracle>("\"perfect\"").is_err());
        assert_eq!(serde_json::to_string(&OutcomeClass::Lost).unwrap(), "\"lost\"");
    }
}
