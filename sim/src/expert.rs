//! The privileged expert: follows a planned [`Path`] with pure pursuit inside the robot's limits.
//! It is an ordinary [`Controller`] (it only reads odometry), so the same runner that evaluates
//! a policy also produces demonstrations. Optional steering noise — a seeded Ornstein–Uhlenbeck
//! process added to the turn rate — gives diverse, recoverable demonstrations; pure pursuit
//! pulls the robot back onto the path.

use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::controller::{Controller, Observation};
use crate::error::{Result, check_range};
use crate::geometry::{Point, dist, point_at_arc, wrap_angle};
use crate::planner::Path;
use crate::rng::{Stream, gaussian, stream_rng};
use crate::robot::{Command, RobotConfig};

/// Path-following settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExpertConfig {
    /// Pure-pursuit look-ahead distance in metres (default 0.8).
    pub lookahead_m: f64,
    /// Heading error above which the expert turns in place, in degrees (default 60).
    pub rotate_in_place_deg: f64,
    /// Distance from the goal at which the expert starts slowing down, in metres (default 0.6).
    pub goal_slowdown_m: f64,
    /// Standard deviation of the steering noise in rad/s (default 0: a clean expert).
    pub noise_std_rad_s: f64,
    /// Correlation time of the steering noise in seconds (default 1.5).
    pub noise_correlation_s: f64,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        ExpertConfig {
            lookahead_m: 0.8,
            rotate_in_place_deg: 60.0,
            goal_slowdown_m: 0.6,
            noise_std_rad_s: 0.0,
            noise_correlation_s: 1.5,
        }
    }
}

impl ExpertConfig {
    /// Checks ranges; `prefix` is prepended to field names.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let f = |n: &str| format!("{prefix}.{n}");
        check_range(&f("lookahead_m"), self.lookahead_m, 0.1, 5.0)?;
        check_range(&f("rotate_in_place_deg"), self.rotate_in_place_deg, 10.0, 180.0)?;
        check_range(&f("goal_slowdown_m"), self.goal_slowdown_m, 0.0, 5.0)?;
        check_range(&f("noise_std_rad_s"), self.noise_std_rad_s, 0.0, 2.0)?;
        check_range(&f("noise_correlation_s"), self.noise_correlation_s, 0.01, 60.0)
    }
}

/// A path-following expert for one episode.
#[derive(Clone, Debug)]
pub struct Expert {
    path: Vec<Point>,
    /// Arc length at each vertex.
    cum: Vec<f64>,
    seg: usize,
    progress: f64,
    cfg: ExpertConfig,
    robot: RobotConfig,
    noise: f64,
    rng: ChaCha8Rng,
}

impl Expert {
    /// An expert for `path`; `seed` drives the steering noise (unused when the noise is 0).
    pub fn new(path: &Path, robot: &RobotConfig, cfg: &ExpertConfig, seed: u64) -> Expert {
        let mut cum = vec![0.0];
        for w in path.points.windows(2) {
            let last = cum.last().copied().unwrap_or(0.0);
            cum.push(last + dist(w[0], w[1]));
        }
        Expert {
            path: path.points.clone(),
            cum,
            seg: 0,
            progress: 0.0,
            cfg: cfg.clone(),
            robot: robot.clone(),
            noise: 0.0,
            rng: stream_rng(seed, Stream::ExpertNoise, 0),
        }
    }

    /// Arc length along the path the expert has reached, in metres.
    pub fn progress_m(&self) -> f64 {
        self.progress
    }

    /// Advances the progress estimate by projecting `p` onto the path near the current segment.
    fn update_progress(&mut self, p: Point) {
        let mut best = (f64::INFINITY, self.seg, self.progress);
        let horizon = self.progress + 3.0;
        let mut k = self.seg;
        while k + 1 < self.path.len() && self.cum[k] <= horizon {
            let (a, b) = (self.path[k], self.path[k + 1]);
            let len = self.cum[k + 1] - self.cum[k];
            let t = if len > 0.0 {
                (((p[0] - a[0]) * (b[0] - a[0]) + (p[1] - a[1]) * (b[1] - a[1])) / (len * len)).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let q = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
            let d = dist(p, q);
            if d < best.0 {
                best = (d, k, self.cum[k] + t * len);
            }
            k += 1;
        }
        if best.2 >= self.progress {
            self.seg = best.1;
            self.progress = best.2;
        }
    }
}

impl Controller for Expert {
    fn needs_images(&self) -> bool {
        false
    }

    fn act(&mut self, obs: &Observation<'_>) -> Command {
        let pose = obs.odometry;
        let p = pose.point();
        let Some(&goal) = self.path.last() else {
            return Command::default();
        };
        let to_goal = dist(p, goal);
        if to_goal < 0.05 {
            return Command::default();
        }
        self.update_progress(p);
        let (target, _) = point_at_arc(&self.path, self.progress + self.cfg.lookahead_m);
        let (dx, dy) = (target[0] - p[0], target[1] - p[1]);
        let ld = dx.hypot(dy).max(1e-3);
        let alpha = wrap_angle(dy.atan2(dx) - pose.yaw);
        let (max_v, max_w) = (self.robot.max_v, self.robot.max_w);
        let mut cmd = if alpha.abs() > self.cfg.rotate_in_place_deg.to_radians() {
            Command { v: 0.0, w: max_w * alpha.signum() }
        } else {
            let kappa = 2.0 * alpha.sin() / ld;
            let mut v = max_v;
            if kappa.abs() > 1e-9 {
                v = v.min(max_w / kappa.abs());
            }
            if self.cfg.goal_slowdown_m > 0.0 {
                v = v.min((max_v * to_goal / self.cfg.goal_slowdown_m).max(0.05));
            }
            Command { v, w: v * kappa }
        };
        if self.cfg.noise_std_rad_s > 0.0 {
            let a = (-self.robot.dt() / self.cfg.noise_correlation_s).exp();
            self.noise = a * self.noise + (1.0 - a * a).sqrt() * self.cfg.noise_std_rad_s * gaussian(&mut self.rng);
            cmd.w += self.noise;
        }
        self.robot.clip(cmd)
    }
}
