//! Differential-drive robot: command limits, sub-stepped exact unicycle integration, and
//! collision handling. A motion that would bring the body disc into contact is cut at the
//! contact (bisection along the sub-step): the robot stops there — never teleports through a
//! wall and is never pushed. A collision *event* is counted once when contact begins; the robot
//! counts as released only after moving `contact_release_m` away, so grazing along a wall does
//! not count a collision per tick.

use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError, check_range};
use crate::geometry::{Pose2, wrap_angle};
use crate::scene::Scene;

/// Body and drive limits. Defaults follow NaviBridger's `robot.yaml` (max_v 0.3 m/s,
/// max_w 0.4 rad/s, 4 Hz) and a Jackal-sized body.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// Body radius in metres (default 0.2).
    pub radius_m: f64,
    /// Largest forward speed in m/s (default 0.3).
    pub max_v: f64,
    /// Smallest (most negative) speed in m/s (default 0.0: NoMaD's PD controller never reverses).
    pub min_v: f64,
    /// Largest turn rate magnitude in rad/s (default 0.4).
    pub max_w: f64,
    /// Control rate in Hz: one command is held for 1/rate seconds (default 4).
    pub control_hz: f64,
    /// Integration sub-steps per control period (default 8: ~1 cm per sub-step at full speed).
    pub substeps: u32,
    /// Distance the body must move clear of all surfaces before a new contact counts as a new
    /// collision (default 0.02 m).
    pub contact_release_m: f64,
}

impl Default for RobotConfig {
    fn default() -> Self {
        RobotConfig {
            radius_m: 0.2,
            max_v: 0.3,
            min_v: 0.0,
            max_w: 0.4,
            control_hz: 4.0,
            substeps: 8,
            contact_release_m: 0.02,
        }
    }
}

impl RobotConfig {
    /// Checks ranges; `prefix` is prepended to field names.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let f = |n: &str| format!("{prefix}.{n}");
        check_range(&f("radius_m"), self.radius_m, 0.01, 5.0)?;
        check_range(&f("max_v"), self.max_v, 0.01, 20.0)?;
        check_range(&f("min_v"), self.min_v, -self.max_v, 0.0)?;
        check_range(&f("max_w"), self.max_w, 0.01, 10.0)?;
        check_range(&f("control_hz"), self.control_hz, 0.5, 100.0)?;
        if !(1..=100).contains(&self.substeps) {
            return Err(SimError::config(f("substeps"), "must be in 1..=100"));
        }
        check_range(&f("contact_release_m"), self.contact_release_m, 0.0, 1.0)
    }

    /// Seconds per control step.
    pub fn dt(&self) -> f64 {
        1.0 / self.control_hz
    }

    /// Clips a command to the limits (NaN becomes 0).
    pub fn clip(&self, c: Command) -> Command {
        let fix = |x: f64| if x.is_finite() { x } else { 0.0 };
        Command { v: fix(c.v).clamp(self.min_v, self.max_v), w: fix(c.w).clamp(-self.max_w, self.max_w) }
    }
}

/// A velocity command: what every controller produces, held for one control period.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Command {
    /// Forward speed in m/s.
    pub v: f64,
    /// Turn rate in rad/s, counter-clockwise positive.
    pub w: f64,
}

/// What happened during one control step.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct StepReport {
    /// A new collision event started this step.
    pub collided: bool,
    /// Motion was cut short by contact (also true while pushing against a wall).
    pub blocked: bool,
    /// Distance travelled this step in metres.
    pub distance_m: f64,
}

/// The robot's state.
#[derive(Clone, Debug, PartialEq)]
pub struct Robot {
    /// Current pose (also the odometry: the simulator's odometry is exact).
    pub pose: Pose2,
    /// In contact since the last collision event and not yet released.
    pub in_contact: bool,
    /// Collision events so far.
    pub collisions: u32,
    /// Distance driven so far in metres.
    pub odometer_m: f64,
}

/// Pose after driving `cmd` for `dt` from `p` along the exact unicycle arc.
fn integrate(p: Pose2, cmd: Command, dt: f64) -> Pose2 {
    let th1 = p.yaw + cmd.w * dt;
    if cmd.w.abs() < 1e-9 {
        Pose2::new(p.x + cmd.v * dt * p.yaw.cos(), p.y + cmd.v * dt * p.yaw.sin(), th1)
    } else {
        let r = cmd.v / cmd.w;
        Pose2::new(p.x + r * (th1.sin() - p.yaw.sin()), p.y - r * (th1.cos() - p.yaw.cos()), th1)
    }
}

impl Robot {
    /// A robot at `pose`; fails if the body overlaps a surface there.
    pub fn new(scene: &Scene, cfg: &RobotConfig, pose: Pose2) -> Result<Robot> {
        if scene.clearance(pose.point(), cfg.radius_m + 0.5) < cfg.radius_m || scene.inside_obstacle(pose.point()) {
            return Err(SimError::PointNotFree {
                role: "robot start",
                x: pose.x,
                y: pose.y,
                reason: "the robot body overlaps a wall or obstacle",
            });
        }
        Ok(Robot { pose, in_contact: false, collisions: 0, odometer_m: 0.0 })
    }

    fn free(scene: &Scene, cfg: &RobotConfig, p: &Pose2) -> bool {
        scene.clearance(p.point(), cfg.radius_m + 0.05) >= cfg.radius_m
    }

    /// Executes one control period of `cmd` (clipped to the limits).
    pub fn step(&mut self, scene: &Scene, cfg: &RobotConfig, cmd: Command) -> StepReport {
        let cmd = cfg.clip(cmd);
        let h = cfg.dt() / cfg.substeps as f64;
        let mut report = StepReport::default();
        let start = self.pose;
        let mut p = self.pose;
        for _ in 0..cfg.substeps {
            let next = integrate(p, cmd, h);
            if Self::free(scene, cfg, &next) {
                p = next;
                continue;
            }
            // Find the last free fraction of this sub-step; the body stops there.
            let (mut lo, mut hi) = (0.0f64, 1.0f64);
            for _ in 0..12 {
                let mid = 0.5 * (lo + hi);
                if Self::free(scene, cfg, &integrate(p, cmd, h * mid)) {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            p = integrate(p, cmd, h * lo);
            report.blocked = true;
            break;
        }
        p.yaw = wrap_angle(p.yaw);
        // The chord of one control step (<= 7.5 cm and <= 0.1 rad of turn at the default limits)
        // is within 0.1 % of the arc, so it serves as path length.
        report.distance_m = (p.x - start.x).hypot(p.y - start.y);
        self.odometer_m += report.distance_m;
        self.pose = p;
        if report.blocked && !self.in_contact {
            self.in_contact = true;
            self.collisions += 1;
            report.collided = true;
        } else if self.in_contact
            && !report.blocked
            && scene.clearance(p.point(), cfg.radius_m + cfg.contact_release_m + 0.01)
                > cfg.radius_m + cfg.contact_release_m
        {
            self.in_contact = false;
        }
        report
    }
}
