//! What a real base is allowed to do, as a pure state machine: the ROS 2 environment feeds it
//! what arrives (camera frames, e-stop, teleop) and asks it, on every control tick and on every
//! watchdog check, which twist to publish. No clock or I/O inside, so every rule is
//! unit-tested with made-up instants.
//!
//! In order of precedence:
//! 1. **E-stop** (`std_msgs/msg/Bool` true): zero, at once, until a `false` arrives.
//! 2. **Stale camera**: no frame within `stale_after` (two control periods): zero, at once —
//!    the policy would be steering blind.
//! 3. **Teleop**: a teleop twist younger than `teleop_timeout` takes over; its ticks are
//!    recorded as operator interventions (the HG-DAgger data the fine-tune learns from).
//! 4. **The policy**'s command.
//!
//! Teleop and policy commands are clipped to the base's speed limits and slewed to its
//! acceleration limits; stops are never slewed. The **watchdog** covers a control loop that
//! stalls (a slow inference, a hung thread): while the last command moves the robot, nothing
//! published for `stale_after`, a stale camera or an e-stop make it ask for a zero.

use std::time::{Duration, Instant};

use navifleet_dataset::ControlSource;
use navifleet_policy::navigate::VelocityCommand;

/// The base's limits and the gate's timeouts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyLimits {
    /// No frame for this long stops the robot (two control periods).
    pub stale_after: Duration,
    /// A teleop command holds for this long.
    pub teleop_timeout: Duration,
    /// |v| limit, m/s.
    pub max_v: f64,
    /// |w| limit, rad/s.
    pub max_w: f64,
    /// |dv/dt| limit, m/s².
    pub max_accel_v: f64,
    /// |dw/dt| limit, rad/s².
    pub max_accel_w: f64,
}

/// Why the gate published what it did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// The policy's command (clipped, slewed).
    Policy,
    /// The operator's teleop command (clipped, slewed).
    Teleop,
    /// E-stop engaged: zero.
    EStop,
    /// No fresh camera frame: zero.
    StaleCamera,
    /// The control loop published nothing for `stale_after` with the robot moving: zero.
    Stalled,
}

/// One decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// What to publish.
    pub command: VelocityCommand,
    /// Why.
    pub verdict: Verdict,
}

impl Decision {
    /// Who commanded the robot, for the episode record.
    pub fn source(&self) -> ControlSource {
        if self.verdict == Verdict::Teleop { ControlSource::Operator } else { ControlSource::Policy }
    }
}

/// The gate's state.
#[derive(Debug, Clone)]
pub struct SafetyGate {
    limits: SafetyLimits,
    last_frame: Option<Instant>,
    estop: bool,
    teleop: Option<(Instant, VelocityCommand)>,
    last_out: VelocityCommand,
    last_out_at: Option<Instant>,
}

const ZERO: VelocityCommand = VelocityCommand { v: 0.0, w: 0.0 };

impl SafetyGate {
    /// A gate that has seen nothing: it stops the robot until a frame arrives.
    pub fn new(limits: SafetyLimits) -> Self {
        Self { limits, last_frame: None, estop: false, teleop: None, last_out: ZERO, last_out_at: None }
    }

    /// A camera frame arrived.
    pub fn on_frame(&mut self, at: Instant) {
        self.last_frame = Some(at);
    }

    /// An e-stop message arrived.
    pub fn on_estop(&mut self, engaged: bool) {
        self.estop = engaged;
    }

    /// A teleop twist arrived (non-finite values are ignored).
    pub fn on_teleop(&mut self, at: Instant, command: VelocityCommand) {
        if command.v.is_finite() && command.w.is_finite() {
            self.teleop = Some((at, command));
        }
    }

    /// E-stop engaged.
    pub fn estopped(&self) -> bool {
        self.estop
    }

    /// A frame younger than `stale_after` exists at `now`.
    pub fn camera_fresh(&self, now: Instant) -> bool {
        self.last_frame.is_some_and(|t| now.saturating_duration_since(t) < self.limits.stale_after)
    }

    /// The command of a control tick at `now`, the policy asking for `policy`.
    pub fn decide(&mut self, now: Instant, policy: VelocityCommand) -> Decision {
        let (target, verdict) = if self.estop {
            (ZERO, Verdict::EStop)
        } else if !self.camera_fresh(now) {
            (ZERO, Verdict::StaleCamera)
        } else if let Some((_, cmd)) =
            self.teleop.filter(|(t, _)| now.saturating_duration_since(*t) < self.limits.teleop_timeout)
        {
            (cmd, Verdict::Teleop)
        } else {
            (policy, Verdict::Policy)
        };
        let command = match verdict {
            Verdict::EStop | Verdict::StaleCamera | Verdict::Stalled => ZERO,
            Verdict::Policy | Verdict::Teleop => self.slew(now, self.clip(target)),
        };
        self.last_out = command;
        self.last_out_at = Some(now);
        Decision { command, verdict }
    }

    /// The watchdog's check at `now`: `Some(zero)` when the robot, moving under our last
    /// command, must be stopped because the control loop went quiet, the camera went stale or
    /// the e-stop engaged. A stopped robot is left alone, so an idle agent never fights another
    /// node (a joystick driver) for the base.
    pub fn watchdog(&mut self, now: Instant) -> Option<Decision> {
        if self.last_out == ZERO {
            return None;
        }
        let quiet = self.last_out_at.is_none_or(|t| now.saturating_duration_since(t) >= self.limits.stale_after);
        let verdict = if self.estop {
            Verdict::EStop
        } else if !self.camera_fresh(now) {
            Verdict::StaleCamera
        } else if quiet {
            Verdict::Stalled
        } else {
            return None;
        };
        self.last_out = ZERO;
        self.last_out_at = Some(now);
        Some(Decision { command: ZERO, verdict })
    }

    /// Stops: what `end` and shutdown publish.
    pub fn stop(&mut self, now: Instant) -> VelocityCommand {
        self.last_out = ZERO;
        self.last_out_at = Some(now);
        ZERO
    }

    fn clip(&self, c: VelocityCommand) -> VelocityCommand {
        let finite = |x: f64| if x.is_finite() { x } else { 0.0 };
        VelocityCommand {
            v: finite(c.v).clamp(-self.limits.max_v, self.limits.max_v),
            w: finite(c.w).clamp(-self.limits.max_w, self.limits.max_w),
        }
    }

    fn slew(&self, now: Instant, target: VelocityCommand) -> VelocityCommand {
        let Some(at) = self.last_out_at else {
            // First command of a run: from rest, one tick's worth of acceleration at most is
            // not knowable yet, so allow what one stale period would.
            let dt = self.limits.stale_after.as_secs_f64() / 2.0;
            return step_towards(ZERO, target, self.limits.max_accel_v * dt, self.limits.max_accel_w * dt);
        };
        let dt = now.saturating_duration_since(at).as_secs_f64().min(self.limits.stale_after.as_secs_f64());
        step_towards(self.last_out, target, self.limits.max_accel_v * dt, self.limits.max_accel_w * dt)
    }
}

fn step_towards(from: VelocityCommand, to: VelocityCommand, dv: f64, dw: f64) -> VelocityCommand {
    VelocityCommand { v: from.v + (to.v - from.v).clamp(-dv, dv), w: from.w + (to.w - from.w).clamp(-dw, dw) }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> SafetyLimits {
        SafetyLimits {
            stale_after: Duration::from_millis(500),
            teleop_timeout: Duration::from_millis(400),
            max_v: 0.5,
            max_w: 1.0,
            max_accel_v: 1.0,
            max_accel_w: 4.0,
        }
    }

    fn cmd(v: f64, w: f64) -> VelocityCommand {
        VelocityCommand { v, w }
    }

    fn ms(t0: Instant, ms: u64) -> Instant {
        t0 + Duration::from_millis(ms)
    }

    #[test]
    fn no_frame_means_no_motion_and_fresh_frames_let_the_policy_drive() {
        let t0 = Instant::now();
        let mut g = SafetyGate::new(limits());
        assert_eq!(g.decide(t0, cmd(0.3, 0.0)), Decision { command: ZERO, verdict: Verdict::StaleCamera });
        g.on_frame(ms(t0, 100));
        let d = g.decide(ms(t0, 100), cmd(0.3, 0.0));
        assert_eq!(d.verdict, Verdict::Policy);
        // Slewed: 0.1 s at 1 m/s² from rest.
        assert!((d.command.v - 0.1).abs() < 1e-9, "{d:?}");
        g.on_frame(ms(t0, 350));
        let d = g.decide(ms(t0, 350), cmd(0.3, 0.0));
        assert!((d.command.v - 0.3).abs() < 1e-9, "{d:?}");
    }

    #[test]
    fn limits_clip_speeds_and_non_finite_commands() {
        let t0 = Instant::now();
        let mut g = SafetyGate::new(limits());
        for i in 0..20 {
            g.on_frame(ms(t0, i * 100));
            g.decide(ms(t0, i * 100), cmd(5.0, -9.0));
        }
        g.on_frame(ms(t0, 2000));
        let d = g.decide(ms(t0, 2000), cmd(5.0, -9.0));
        assert_eq!(d.command, cmd(0.5, -1.0));
        g.on_frame(ms(t0, 2100));
        let d = g.decide(ms(t0, 2100), cmd(f64::NAN, f64::INFINITY));
        // Towards zero, slewed.
        assert!((d.command.v - 0.4).abs() < 1e-9 && (d.command.w + 0.6).abs() < 1e-9, "{d:?}");
    }

    #[test]
    fn estop_stops_at_once_and_holds_until_released() {
        let t0 = Instant::now();
        let mut g = SafetyGate::new(limits());
        for i in 0..10 {
            g.on_frame(ms(t0, i * 100));
            g.decide(ms(t0, i * 100), cmd(0.5, 0.0));
        }
        g.on_estop(true);
        g.on_frame(ms(t0, 1000));
        assert_eq!(g.decide(ms(t0, 1000), cmd(0.5, 0.0)), Decision { command: ZERO, verdict: Verdict::EStop });
        g.on_teleop(ms(t0, 1000), cmd(0.2, 0.0));
        assert_eq!(g.decide(ms(t0, 1050), cmd(0.5, 0.0)).verdict, Verdict::EStop);
        g.on_estop(false);
        assert_eq!(g.decide(ms(t0, 1100), cmd(0.5, 0.0)).verdict, Verdict::Teleop);
    }

    #[test]
    fn teleop_takes_over_while_fresh_and_is_an_intervention() {
        let t0 = Instant::now();
        let mut g = SafetyGate::new(limits());
        g.on_frame(t0);
        g.decide(t0, ZERO);
        g.on_teleop(ms(t0, 100), cmd(0.05, 0.2));
        g.on_frame(ms(t0, 200));
        let d = g.decide(ms(t0, 200), cmd(0.4, 0.0));
        assert_eq!(d.verdict, Verdict::Teleop);
        assert_eq!(d.source(), ControlSource::Operator);
        assert_eq!(d.command, cmd(0.05, 0.2));
        // 400 ms after the last teleop message the policy is back.
        g.on_frame(ms(t0, 500));
        assert_eq!(g.decide(ms(t0, 500), cmd(0.0, 0.0)).verdict, Verdict::Policy);
    }

    #[test]
    fn watchdog_zeroes_a_stalled_loop_or_a_stale_camera_and_is_quiet_otherwise() {
        let t0 = Instant::now();
        let mut g = SafetyGate::new(limits());
        g.on_frame(t0);
        g.decide(t0, cmd(0.5, 0.0));
        assert_eq!(g.watchdog(ms(t0, 100)), None, "fresh frame and a recent command");
        // The loop stalls: nothing published for stale_after while moving.
        g.on_frame(ms(t0, 400));
        assert_eq!(g.watchdog(ms(t0, 550)), Some(Decision { command: ZERO, verdict: Verdict::Stalled }));
        assert_eq!(g.watchdog(ms(t0, 600)), None, "already stopped, and recently");
        // The camera goes stale under a moving command.
        g.on_frame(ms(t0, 700));
        g.decide(ms(t0, 700), cmd(0.5, 0.0));
        let d = g.watchdog(ms(t0, 1300)).unwrap();
        assert_eq!((d.command, d.verdict), (ZERO, Verdict::StaleCamera));
        // Stopped: left alone (an idle agent must not fight a joystick for the base).
        assert_eq!(g.watchdog(ms(t0, 1400)), None);
        assert_eq!(g.watchdog(ms(t0, 5000)), None);
        let mut idle = SafetyGate::new(limits());
        assert_eq!(idle.watchdog(t0), None, "nothing published yet");
    }
}
