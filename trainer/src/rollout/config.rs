//! `[rollout]` of `trainer.toml`: the daemon's defaults for `rollout start` (canary, waves, gate,
//! episodes per stage), the stage timeout, and the bounds on what the controller keeps.

use std::path::{Path, PathBuf};

use navifleet_protocol::check_waves;
use serde::{Deserialize, Serialize};

use super::controller::ControllerConfig;
use super::error::{Result, RolloutError};
use super::gate::parse_gate;

/// `[rollout]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RolloutConfig {
    /// Robots in the canary stage when `rollout start` gives no `--canary` (0: no canary).
    pub canary: u32,
    /// Waves after the canary, cumulative percentages of the group (100 is appended if missing).
    pub waves: Vec<u8>,
    /// Health gate every stage must pass (see `docs/rollout.md` for the syntax).
    pub gate: String,
    /// Episodes a stage's robots must run with the checkpoint before its gate is judged.
    pub min_episodes: u64,
    /// A stage not promoted within this many seconds (pauses excluded) is rolled back.
    pub stage_timeout_s: u64,
    /// How often stages are judged and timeouts checked, milliseconds.
    pub tick_ms: u64,
    /// Finished rollouts kept in the state (for `rollout status` and `rollback`).
    pub keep_finished: usize,
    /// Robots tracked at most; statuses of further robots are dropped with a warning.
    pub max_robots: usize,
    /// The controller's state file; default `<run>/rollout/state.json`.
    pub state_file: Option<PathBuf>,
}

impl Default for RolloutConfig {
    fn default() -> Self {
        Self {
            canary: 1,
            waves: vec![25, 50, 100],
            gate: "success>=0.8,collisions<=0.5".into(),
            min_episodes: 20,
            stage_timeout_s: 3600,
            tick_ms: 1000,
            keep_finished: 20,
            max_robots: 10_000,
            state_file: None,
        }
    }
}

/// Most robots a controller may be configured to track.
pub const MAX_ROBOTS: usize = navifleet_protocol::MAX_REPLY_ROBOTS;

impl RolloutConfig {
    /// Names the first bad setting.
    pub fn validate(&self) -> Result<()> {
        check_waves(&self.waves).map_err(|reason| RolloutError::config("rollout.waves", reason))?;
        parse_gate(&self.gate)?;
        if self.canary > navifleet_protocol::MAX_CANARY {
            return Err(RolloutError::config(
                "rollout.canary",
                format!("must be at most {}", navifleet_protocol::MAX_CANARY),
            ));
        }
        if self.min_episodes == 0 {
            return Err(RolloutError::config("rollout.min_episodes", "must be at least 1"));
        }
        if self.stage_timeout_s == 0 {
            return Err(RolloutError::config("rollout.stage_timeout_s", "must be at least 1"));
        }
        if !(10..=60_000).contains(&self.tick_ms) {
            return Err(RolloutError::config("rollout.tick_ms", "must be 10..=60000"));
        }
        if self.keep_finished > navifleet_protocol::MAX_REPLY_ROLLOUTS / 2 {
            let max = navifleet_protocol::MAX_REPLY_ROLLOUTS / 2;
            return Err(RolloutError::config("rollout.keep_finished", format!("must be at most {max}")));
        }
        if self.max_robots == 0 || self.max_robots > MAX_ROBOTS {
            return Err(RolloutError::config("rollout.max_robots", format!("must be 1..={MAX_ROBOTS}")));
        }
        Ok(())
    }

    /// The state file for a run living in `run_dir`.
    pub fn state_path(&self, run_dir: &Path) -> PathBuf {
        self.state_file.clone().unwrap_or_else(|| run_dir.join("rollout").join("state.json"))
    }

    /// The controller's settings (validates first).
    pub fn controller(&self) -> Result<ControllerConfig> {
        self.validate()?;
        let cfg = ControllerConfig {
            canary: self.canary,
            waves: self.waves.clone(),
            gate: parse_gate(&self.gate)?,
            min_episodes: self.min_episodes,
            stage_timeout_ms: self.stage_timeout_s.saturating_mul(1000),
            keep_finished: self.keep_finished,
            max_robots: self.max_robots,
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    #[test]
    fn defaults_validate_and_bad_fields_are_named() {
        RolloutConfig::default().controller().unwrap();
        let bad = [
            ("rollout.waves", RolloutConfig { waves: vec![50, 25], ..Default::default() }),
            ("rollout.min_episodes", RolloutConfig { min_episodes: 0, ..Default::default() }),
            ("rollout.tick_ms", RolloutConfig { tick_ms: 0, ..Default::default() }),
            ("rollout.max_robots", RolloutConfig { max_robots: 0, ..Default::default() }),
            ("speed", RolloutConfig { gate: "speed>1".into(), ..Default::default() }),
        ];
        for (field, cfg) in bad {
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
        let p = RolloutConfig::default().state_path(Path::new("runs/a"));
        assert_eq!(p, Path::new("runs/a/rollout/state.json"));
    }
}
