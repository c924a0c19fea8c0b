//! One control tick's decision, apart from any I/O: camera frame → model input → navigation
//! step → a command that respects the budget and the limits, or a stop and the reason.
//!
//! Rules, in order:
//! 1. The navigation step fails (non-finite distances or waypoints, a model error): stop, and the
//!    checkpoint is unhealthy.
//! 2. The command or the followed chunk is not finite: stop, unhealthy.
//! 3. Frame-to-command time over the latency budget: stop (an overrun; the command was computed
//!    from a frame that is now stale).
//! 4. Otherwise the PD controller's command clamped to `v ∈ [0, max_v]`, `|ω| ≤ max_w`.

use std::time::{Duration, Instant};

use navifleet_policy::navigate::{NavStep, VelocityCommand};
use rand::rngs::StdRng;

use crate::pilot::Navigate;
use navifleet_dataset::camera::{FrameTransform, PreparedFrame};

/// The limits a tick is judged by.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickLimits {
    /// Frame-to-command budget.
    pub budget: Duration,
    /// Largest forward speed, m/s.
    pub max_v: f64,
    /// Largest turn-rate magnitude, rad/s.
    pub max_w: f64,
}

/// What one tick decided.
#[derive(Debug, Clone, PartialEq)]
pub struct TickDecision {
    /// The command to execute.
    pub command: VelocityCommand,
    /// The navigation step, when it succeeded.
    pub step: Option<NavStep>,
    /// Frame-to-command time.
    pub latency: Duration,
    /// The latency exceeded the budget (the robot is stopped this tick).
    pub overrun: bool,
    /// The checkpoint must be rejected, and why.
    pub unhealthy: Option<String>,
}

impl TickDecision {
    /// Whether the policy ran this tick.
    pub fn inferred(&self) -> bool {
        self.step.as_ref().is_some_and(|s| s.inferred)
    }

    /// The followed chunk in metres (empty without inference).
    pub fn waypoints(&self) -> Vec<[f32; 2]> {
        self.step.as_ref().and_then(|s| s.samples.first().cloned()).unwrap_or_default()
    }

    /// The waypoint (metres, robot frame) the command follows, when the robot is to drive on
    /// it: the policy ran, the goal is not latched, no overrun, nothing unhealthy.
    pub fn followed_waypoint(&self) -> Option<[f64; 2]> {
        let s = self.step.as_ref()?;
        (s.inferred && !s.reached_goal && !self.overrun && self.unhealthy.is_none()).then_some(s.waypoint)
    }

    /// The navigator localised at the goal and stopped for good.
    pub fn at_goal(&self) -> bool {
        self.step.as_ref().is_some_and(|s| s.reached_goal)
    }
}

/// Clamps a finite command to the limits.
pub fn clamp(c: VelocityCommand, max_v: f64, max_w: f64) -> VelocityCommand {
    VelocityCommand { v: c.v.clamp(0.0, max_v), w: c.w.clamp(-max_w, max_w) }
}

/// Runs one tick: `frame` (camera size) through `transform`, then `nav.step`, judged by
/// `limits` (see the module docs). `started` is when the frame arrived; the frame is also
/// encoded for recording at `record_quality`. A frame that cannot be transformed is an
/// environment error, returned as `Err`.
pub fn run_tick(
    nav: &mut dyn Navigate,
    transform: &FrameTransform,
    frame: (&[u8], u32, u32),
    record_quality: Option<u8>,
    rng: &mut StdRng,
    limits: &TickLimits,
    started: Instant,
) -> crate::error::Result<(TickDecision, PreparedFrame)> {
    let prepared = transform.prepare(frame.0, frame.1, frame.2, record_quality)?;
    let result = nav.step(&prepared.model_input, rng);
    let latency = started.elapsed();
    Ok((judge(result, latency, limits), prepared))
}

/// The decision for a navigation step's result (rules 1–4 of the module docs).
pub fn judge(result: navifleet_policy::Result<NavStep>, latency: Duration, limits: &TickLimits) -> TickDecision {
    let stop = VelocityCommand::default();
    let step = match result {
        Ok(step) => step,
        Err(error) => {
            return TickDecision {
                command: stop,
                step: None,
                latency,
                overrun: false,
                unhealthy: Some(format!("inference failed: {error}")),
            };
        }
    };
    let finite = step.command.v.is_finite()
        && step.command.w.is_finite()
        && step.waypoint.iter().all(|v| v.is_finite())
        && step.samples.iter().flatten().flatten().all(|v| v.is_finite());
    if !finite {
        let reason = format!("non-finite action (command {:?}, waypoint {:?})", step.command, step.waypoint);
        return TickDecision { command: stop, step: Some(step), latency, overrun: false, unhealthy: Some(reason) };
    }
    let overrun = latency > limits.budget;
    let command = if overrun { stop } else { clamp(step.command, limits.max_v, limits.max_w) };
    TickDecision { command, step: Some(step), latency, overrun, unhealthy: None }
}

#[cfg(test)]
mod tests {
    use super::*;
    use navifleet_policy::PolicyError;

    const LIMITS: TickLimits = TickLimits { budget: Duration::from_millis(100), max_v: 0.2, max_w: 0.3 };

    fn step(v: f64, w: f64) -> NavStep {
        NavStep {
            command: VelocityCommand { v, w },
            closest_node: 1,
            subgoal_node: 2,
            reached_goal: false,
            waypoint: [0.1, 0.0],
            samples: vec![vec![[0.05, 0.0], [0.1, 0.0]]],
            inferred: true,
            inference_time: Duration::from_millis(5),
        }
    }

    #[test]
    fn commands_are_clamped_within_budget_and_stopped_past_it() {
        let d = judge(Ok(step(0.3, -0.5)), Duration::from_millis(10), &LIMITS);
        assert_eq!((d.command, d.overrun, d.unhealthy.clone()), (VelocityCommand { v: 0.2, w: -0.3 }, false, None));
        assert_eq!(d.waypoints(), vec![[0.05, 0.0], [0.1, 0.0]]);
        assert!(d.inferred() && !d.at_goal());
        assert_eq!(d.followed_waypoint(), Some([0.1, 0.0]));
        let late = judge(Ok(step(0.1, 0.1)), Duration::from_millis(101), &LIMITS);
        assert_eq!((late.command, late.overrun), (VelocityCommand::default(), true));
        assert_eq!(late.followed_waypoint(), None, "an overrun stops a waypoint-following robot too");
        assert!(late.unhealthy.is_none(), "an overrun alone does not reject; the episode's fraction does");
    }

    #[test]
    fn failures_and_non_finite_actions_stop_and_reject() {
        let failed = judge(Err(PolicyError::Unsupported("localisation: NaN".into())), Duration::ZERO, &LIMITS);
        assert_eq!(failed.command, VelocityCommand::default());
        assert!(failed.unhealthy.unwrap().contains("NaN"));
        let mut nan = step(0.1, 0.0);
        nan.samples[0][1][0] = f32::NAN;
        let d = judge(Ok(nan), Duration::ZERO, &LIMITS);
        assert_eq!(d.command, VelocityCommand::default());
        assert!(d.unhealthy.unwrap().contains("non-finite"));
        let d = judge(Ok(step(f64::INFINITY, 0.0)), Duration::ZERO, &LIMITS);
        assert!(d.unhealthy.is_some() && d.command == VelocityCommand::default());
    }
}
