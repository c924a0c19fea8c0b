//! The simulated operator: an HG-DAgger-style supervisor for simulated fleet episodes.
//!
//! In HG-DAgger (Kelly et al., 2019) a human expert watches the learner drive and takes over
//! when it goes wrong; the takeover segments are labelled by the expert and are exactly the
//! states the learner's own mistakes lead to, which is what fine-tuning needs. In simulation the
//! sim's privileged expert ([`navifleet_sim::Expert`], pure pursuit on the planned path, the
//! same one that records the demonstrations) plays the human: when the policy's robot strays
//! more than `max_route_deviation_m` from the expert's path, or collides (if `on_collision`), the
//! expert drives for `takeover_ticks` ticks and hands control back. Those ticks are recorded with
//! `source = Expert` and `intervention = true`; the policy's own prediction for the tick is
//! recorded beside the expert's command, so fine-tuning can compare the two.
//!
//! The expert runs on every tick, also while the policy drives, so its progress estimate along
//! the path stays current and a takeover continues from where the robot is.

use navifleet_sim::geometry::dist_point_segment;
use navifleet_sim::{Command, Controller, Expert, Observation as SimObservation, Path, Point, Pose2};
use serde::{Deserialize, Serialize};

use crate::error::{AgentError, Result};

/// When the simulated operator takes over.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OperatorConfig {
    /// Simulate the operator at all. Default off: episodes are the policy's alone.
    pub enabled: bool,
    /// Take over when the robot is farther than this from the expert's path, metres (default 1.0).
    pub max_route_deviation_m: f64,
    /// Take over after a collision (default true).
    pub on_collision: bool,
    /// Ticks the expert drives per takeover (default 8: two seconds at 4 Hz).
    pub takeover_ticks: u32,
}

impl Default for OperatorConfig {
    fn default() -> Self {
        Self { enabled: false, max_route_deviation_m: 1.0, on_collision: true, takeover_ticks: 8 }
    }
}

impl OperatorConfig {
    /// Names the first bad field (under `prefix`).
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let d = self.max_route_deviation_m;
        if !(d.is_finite() && d > 0.0 && d <= 100.0) {
            return Err(AgentError::config(
                format!("{prefix}.max_route_deviation_m"),
                format!("{d} is not in (0, 100]"),
            ));
        }
        if !(1..=10_000).contains(&self.takeover_ticks) {
            return Err(AgentError::config(format!("{prefix}.takeover_ticks"), "must be in 1..=10000"));
        }
        Ok(())
    }
}

/// The operator of one episode.
#[derive(Debug, Clone)]
pub struct SimOperator {
    expert: Expert,
    path: Vec<Point>,
    cfg: OperatorConfig,
    remaining: u32,
    takeovers: u32,
}

impl SimOperator {
    /// An operator following `path` with `expert` (built on that path).
    pub fn new(expert: Expert, path: &Path, cfg: OperatorConfig) -> Self {
        Self { expert, path: path.points.clone(), cfg, remaining: 0, takeovers: 0 }
    }

    /// Distance from `p` to the expert's path, metres.
    pub fn deviation(&self, p: Point) -> f64 {
        match self.path.as_slice() {
            [] => 0.0,
            [only] => navifleet_sim::geometry::dist(p, *only),
            pts => pts.windows(2).map(|w| dist_point_segment(p, w[0], w[1])).fold(f64::INFINITY, f64::min),
        }
    }

    /// Takeovers so far.
    pub fn takeovers(&self) -> u32 {
        self.takeovers
    }

    /// The command for this tick at `pose`: `Some(expert command)` while the operator drives,
    /// `None` when the policy's command stands. `collided` is whether the last tick collided.
    pub fn decide(&mut self, pose: Pose2, time_s: f64, step: u64, collided: bool) -> Option<Command> {
        let obs = SimObservation { image: &[], width: 0, height: 0, odometry: pose, time_s, step, bumper: collided };
        let expert = self.expert.act(&obs);
        if self.remaining == 0 {
            let strayed = self.deviation(pose.point()) > self.cfg.max_route_deviation_m;
            if strayed || (self.cfg.on_collision && collided) {
                self.remaining = self.cfg.takeover_ticks;
                self.takeovers += 1;
                tracing::debug!(step, strayed, collided, "simulated operator takes over");
            }
        }
        if self.remaining == 0 {
            return None;
        }
        self.remaining -= 1;
        Some(expert)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use navifleet_sim::{ExpertConfig, RobotConfig};

    fn operator(cfg: OperatorConfig) -> SimOperator {
        let path = Path { points: vec![[0.0, 0.0], [10.0, 0.0]] };
        let expert = Expert::new(&path, &RobotConfig::default(), &ExpertConfig::default(), 0);
        SimOperator::new(expert, &path, cfg)
    }

    #[test]
    fn takes_over_when_strayed_or_collided_for_the_configured_ticks() {
        let cfg = OperatorConfig { enabled: true, takeover_ticks: 3, ..OperatorConfig::default() };
        let mut op = operator(cfg.clone());
        assert!((op.deviation([5.0, 2.0]) - 2.0).abs() < 1e-12);
        // On the path, no collision: the policy drives.
        assert_eq!(op.decide(Pose2::new(1.0, 0.1, 0.0), 0.0, 0, false), None);
        // Two metres off: three ticks of expert commands, then the policy again.
        let off = Pose2::new(2.0, 2.0, 0.0);
        let cmds: Vec<_> = (0..4).map(|i| op.decide(off, 0.25 * f64::from(i), i as u64 + 1, false)).collect();
        assert!(cmds[..3].iter().all(Option::is_some) && cmds[3].is_some(), "still off the path: a new takeover");
        assert_eq!(op.takeovers(), 2);
        // A collision triggers it too, unless disabled.
        let mut op = operator(cfg.clone());
        assert!(op.decide(Pose2::new(1.0, 0.0, 0.0), 0.0, 0, true).is_some());
        let mut calm = operator(OperatorConfig { on_collision: false, ..cfg });
        assert!(calm.decide(Pose2::new(1.0, 0.0, 0.0), 0.0, 0, true).is_none());
        // The expert steers back towards the path (it is to the robot's right).
        let c =
            operator(OperatorConfig { enabled: true, ..OperatorConfig::default() }).decide(off, 0.0, 0, false).unwrap();
        assert!(c.w < 0.0, "{c:?}");
    }

    #[test]
    fn bad_settings_are_named() {
        let bad = OperatorConfig { max_route_deviation_m: 0.0, ..OperatorConfig::default() };
        assert!(bad.validate("op").unwrap_err().to_string().contains("op.max_route_deviation_m"));
        let bad = OperatorConfig { takeover_ticks: 0, ..OperatorConfig::default() };
        assert!(bad.validate("op").unwrap_err().to_string().contains("op.takeover_ticks"));
    }
}
