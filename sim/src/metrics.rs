//! Episode metrics as the paper reports them (success rate, collisions per trial, path length),
//! per episode and aggregated over a set of trials.

use serde::{Deserialize, Serialize};

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// The robot came within the goal radius.
    GoalReached,
    /// The time limit passed.
    Timeout,
    /// The robot moved less than the stuck threshold over the stuck window.
    Stuck,
}

/// The outcome of one episode. Deterministic given (world seed, task seed, controller).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeMetrics {
    /// Goal reached within the radius before the time limit and without getting stuck.
    pub success: bool,
    /// Why the episode ended.
    pub termination: Termination,
    /// Collision events (contact starts).
    pub collisions: u32,
    /// Distance driven in metres.
    pub path_length_m: f64,
    /// Simulated time in seconds.
    pub time_s: f64,
    /// Control steps executed.
    pub steps: u64,
    /// Distance to the goal at the end, in metres.
    pub final_goal_distance_m: f64,
}

/// Aggregate over trials, in the shape of the paper's Table 1.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetricsSummary {
    /// Number of episodes.
    pub episodes: usize,
    /// Share of successful episodes (0..=1).
    pub success_rate: f64,
    /// Mean collision events per episode.
    pub collisions_per_trial: f64,
    /// Mean path length over all episodes, metres.
    pub path_length_mean_m: f64,
    /// Standard deviation of the path length over all episodes, metres.
    pub path_length_std_m: f64,
    /// Mean path length over successful episodes (0 if none), metres.
    pub success_path_length_mean_m: f64,
    /// Mean episode time, seconds.
    pub time_mean_s: f64,
}

impl MetricsSummary {
    /// Aggregates `episodes` (an empty slice gives zeros).
    pub fn from_episodes(episodes: &[EpisodeMetrics]) -> MetricsSummary {
        let n = episodes.len();
        let nf = n.max(1) as f64;
        let mean = |f: &dyn Fn(&EpisodeMetrics) -> f64| episodes.iter().map(f).sum::<f64>() / nf;
        let len_mean = mean(&|e| e.path_length_m);
        let var = mean(&|e| (e.path_length_m - len_mean).powi(2));
        let succ: Vec<&EpisodeMetrics> = episodes.iter().filter(|e| e.success).collect();
        MetricsSummary {
            episodes: n,
            success_rate: succ.len() as f64 / nf,
            collisions_per_trial: mean(&|e| e.collisions as f64),
            path_length_mean_m: len_mean,
            path_length_std_m: var.sqrt(),
            success_path_length_mean_m: succ.iter().map(|e| e.path_length_m).sum::<f64>() / succ.len().max(1) as f64,
            time_mean_s: mean(&|e| e.time_s),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(success: bool, collisions: u32, len: f64) -> EpisodeMetrics {
        EpisodeMetrics {
            success,
            termination: if success { Termination::GoalReached } else { Termination::Timeout },
            collisions,
            path_length_m: len,
            time_s: len / 0.3,
            steps: 1,
            final_goal_distance_m: 0.0,
        }
    }

    #[test]
    fn summary_matches_hand_computation() {
        let s = MetricsSummary::from_episodes(&[
            ep(true, 0, 10.0),
            ep(false, 2, 20.0),
            ep(true, 1, 30.0),
            ep(true, 1, 20.0),
        ]);
        assert_eq!(s.episodes, 4);
        assert!((s.success_rate - 0.75).abs() < 1e-12);
        assert!((s.collisions_per_trial - 1.0).abs() < 1e-12);
        assert!((s.path_length_mean_m - 20.0).abs() < 1e-12);
        assert!((s.path_length_std_m - 50f64.sqrt()).abs() < 1e-12);
        assert!((s.success_path_length_mean_m - 20.0).abs() < 1e-12);
        assert_eq!(MetricsSummary::from_episodes(&[]).success_rate, 0.0);
    }
}
