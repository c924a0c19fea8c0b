//! Closed-loop topological-map navigation, as the paper deploys NaviBridger (spec §6): NoMaD's
//! `navigate.py` (localise on the map, pick a sub-goal, sample action chunks) with NaviBridger's
//! bridge sampler in place of the DDPM loop, plus `pd_controller.py` (waypoint → (v, ω)).
//!
//! Nothing here knows about a simulator, a network or ROS: a caller hands in model-sized camera
//! frames (RGB8 HWC, already cropped and resized exactly like the training frames) at the control
//! rate and gets a velocity command back, so the worker's evaluation and a robot run the same code.
//!
//! Per control step ([`TopoNavigator::step`]):
//! 1. push the frame into the context queue (the last `context_size + 1` frames);
//! 2. candidates = map nodes `start..=end` with `start = max(closest − r, 0)` and
//!    `end = min(closest + r + 1, goal)` ([`candidate_window`]);
//! 3. batch-encode (context, candidate) with goal mask 0 and run the distance head — each
//!    camera frame's observation token is encoded once, when the frame arrives, and reused for
//!    the next `context_size` steps and every candidate; only the goal backbone runs per
//!    candidate;
//! 4. `closest = start + argmin`, sub-goal `= start + min(argmin + [d_min < close_threshold],
//!    len − 1)` ([`localize`]);
//! 5. generate `num_samples` chunks from the sub-goal's context vector with the configured prior
//!    and k steps, take sample 0, waypoint `waypoint_index`, scale to metres by `max_v / rate`;
//! 6. PD controller ([`PdController`]) → (v, ω); `reached_goal = (closest == goal)`, after which
//!    the robot is stopped for good (the reference PD node publishes a zero twist and exits).
//!
//! **Context queue when short.** The reference does *not* pad: `navigate.py` skips inference and
//! publishes a zero waypoint (the PD controller turns it into v = ω = 0) until the queue holds
//! `context_size + 1` frames, and training never pads either (a sample's current frame is at
//! least `context_size` frames into its episode). [`ContextFill::RepeatFirst`] (the default)
//! instead pads by repeating the oldest frame so the robot acts from the first tick; for a robot
//! that starts at rest this is the same input the reference sees once its queue is full (the
//! frames of a standing robot are identical), only three ticks earlier. [`ContextFill::Wait`]
//! reproduces the reference timing exactly.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use burn::tensor::{Tensor, TensorData};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::actions::metric_scale;
use crate::config::{Method, PriorKind};
use crate::error::{PolicyError, Result};
use crate::inference::{EncodedContext, GenerateOptions, Policy};
use crate::processor::images_to_tensor;

/// `pd_controller.py`'s `EPS`: below this |dx| the waypoint counts as straight sideways.
const PD_EPS: f64 = 1e-8;

/// How the context queue is filled before `context_size + 1` frames have been seen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ContextFill {
    /// Pad at the front with the oldest frame and act from the first frame on.
    #[default]
    RepeatFirst,
    /// Reference behaviour: no inference and a stop command until the queue is full.
    Wait,
}

/// Settings of the navigation loop. The defaults are the reference's (`navigate.py` arguments,
/// NaviBridger's `robot.yaml`), so a robot or an evaluation changes only what it means to change,
/// with one exception: the goal latch also asks the distance head to agree
/// (`goal_stop_distance = 1`), which doubled the demo policy's success on unseen routes (3 → 6 of
/// 16) by no longer stopping robots a few nodes short of the goal. [`NavigatorConfig::reference`]
/// is the reference exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NavigatorConfig {
    /// Map nodes looked at behind the closest node (`--radius`, 4); `radius + 1` are looked at ahead.
    pub radius: usize,
    /// Predicted temporal distance below which the sub-goal advances one node (`--close-threshold`, 3).
    pub close_threshold: f64,
    /// Index of the followed waypoint within the chunk (`--waypoint`, 2).
    pub waypoint_index: usize,
    /// Action chunks sampled per step (`--num-samples`, 8); the first is followed.
    pub num_samples: usize,
    /// Bridge sampler steps k (10; 0 follows the prior sample itself).
    pub steps: usize,
    /// The prior that starts the bridge; `None` uses the checkpoint's (`prior.kind` of its config).
    pub prior: Option<PriorKind>,
    /// Control rate in Hz (`frame_rate`, 4); the PD controller's DT is its inverse.
    pub rate_hz: f64,
    /// Largest forward speed in m/s (`max_v`, 0.3 in NaviBridger's robot.yaml; NoMaD uses 0.2).
    pub max_v: f64,
    /// Largest turn-rate magnitude in rad/s (`max_w`, 0.4).
    pub max_w: f64,
    /// Multiplier of the metric scale `max_v / rate` applied to normalised waypoints (1, as
    /// `navigate.py`; 3 reproduces the offline demo's 0.225 m per unit).
    pub metric_scale_multiplier: f64,
    /// What happens while the context queue is short.
    pub context_fill: ContextFill,
    /// Latch the goal only when the goal node is the closest one *and* its predicted temporal
    /// distance is at most this; `None` is the reference (the goal node being closest is enough).
    /// With an imperfect distance head the goal node is often the argmin of a window a few nodes
    /// short of it, and the reference then stops the robot for good before the goal.
    pub goal_stop_distance: Option<f64>,
}

impl Default for NavigatorConfig {
    fn default() -> Self {
        Self {
            radius: 4,
            close_threshold: 3.0,
            waypoint_index: 2,
            num_samples: 8,
            steps: 10,
            prior: None,
            rate_hz: 4.0,
            max_v: 0.3,
            max_w: 0.4,
            metric_scale_multiplier: 1.0,
            context_fill: ContextFill::RepeatFirst,
            goal_stop_distance: Some(1.0),
        }
    }
}

impl NavigatorConfig {
    /// `navigate.py` exactly: the goal latches as soon as the goal node is the closest one.
    pub fn reference() -> Self {
        Self { goal_stop_distance: None, ..Self::default() }
    }
}

impl NavigatorConfig {
    /// Refuses values the loop cannot run with, naming the field.
    pub fn validate(&self) -> Result<()> {
        let positive = |field: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(PolicyError::config(format!("navigator.{field}"), format!("must be finite and positive, got {v}")))
            }
        };
        if self.radius > 1000 {
            return Err(PolicyError::config("navigator.radius", "must be at most 1000"));
        }
        if !self.close_threshold.is_finite() {
            return Err(PolicyError::config("navigator.close_threshold", "must be finite"));
        }
        if let Some(d) = self.goal_stop_distance
            && !d.is_finite()
        {
            return Err(PolicyError::config("navigator.goal_stop_distance", "must be finite"));
        }
        if self.num_samples == 0 || self.num_samples > 1024 {
            return Err(PolicyError::config("navigator.num_samples", "must be within 1..=1024"));
        }
        if self.steps > 1000 {
            return Err(PolicyError::config("navigator.steps", "must be at most 1000"));
        }
        positive("rate_hz", self.rate_hz)?;
        positive("max_v", self.max_v)?;
        positive("max_w", self.max_w)?;
        positive("metric_scale_multiplier", self.metric_scale_multiplier)
    }

    /// Metres per normalised waypoint unit ([`metric_scale`] of `max_v`, `rate_hz`).
    pub fn metric_scale(&self) -> f64 {
        metric_scale(self.max_v, self.rate_hz, self.metric_scale_multiplier)
    }
}

/// A velocity command: forward speed and turn rate, what the PD controller publishes as a Twist.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct VelocityCommand {
    /// Forward speed, m/s.
    pub v: f64,
    /// Turn rate, rad/s, counter-clockwise positive.
    pub w: f64,
}

/// `pd_controller.py`: turns a metric waypoint in the robot frame (x forward, y left) into a
/// velocity command that reaches it in one control period, clipped to the robot's limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PdController {
    dt: f64,
    max_v: f64,
    max_w: f64,
}

impl PdController {
    /// A controller for `rate_hz` (DT = 1 / rate) and the given limits.
    pub fn new(rate_hz: f64, max_v: f64, max_w: f64) -> Result<Self> {
        let cfg = NavigatorConfig { rate_hz, max_v, max_w, ..NavigatorConfig::default() };
        cfg.validate()?;
        Ok(Self::from_config(&cfg))
    }

    /// The controller of a (validated) navigator config.
    pub fn from_config(cfg: &NavigatorConfig) -> Self {
        Self { dt: 1.0 / cfg.rate_hz, max_v: cfg.max_v, max_w: cfg.max_w }
    }

    /// |dx| < 1e-8: v = 0, ω = sign(dy)·π/(2·DT) (numpy's sign: 0 for 0); else v = dx/DT,
    /// ω = atan(dy/dx)/DT. Then v is clipped to [0, max_v] and ω to [−max_w, max_w]. Non-finite
    /// input gives non-finite output; the navigator refuses such waypoints before calling this.
    pub fn command(&self, waypoint: [f64; 2]) -> VelocityCommand {
        let [dx, dy] = waypoint;
        let (v, w) = if dx.abs() < PD_EPS {
            let sign = if dy > 0.0 {
                1.0
            } else if dy < 0.0 {
                -1.0
            } else {
                dy // 0, -0 or NaN, as np.sign
            };
            (0.0, sign * std::f64::consts::PI / (2.0 * self.dt))
        } else {
            (dx / self.dt, (dy / dx).atan() / self.dt)
        };
        VelocityCommand { v: clip(v, 0.0, self.max_v), w: clip(w, -self.max_w, self.max_w) }
    }
}

/// `np.clip` semantics: NaN stays NaN (f64::clamp would too, but is explicit about it).
fn clip(x: f64, lo: f64, hi: f64) -> f64 {
    if x.is_nan() { x } else { x.clamp(lo, hi) }
}

/// The map nodes to compare the observation with, as an inclusive range `(start, end)`:
/// `start = max(closest − radius, 0)`, `end = min(closest + radius + 1, goal)` (`navigate.py`;
/// note the one extra node ahead).
pub fn candidate_window(closest: usize, goal: usize, radius: usize) -> (usize, usize) {
    let start = closest.saturating_sub(radius);
    let end = closest.saturating_add(radius).saturating_add(1).min(goal);
    (start, end.max(start))
}

/// Where localisation put the robot, in map node indices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Localization {
    /// `start + argmin(dists)`.
    pub closest: usize,
    /// The node whose image conditions the action: the closest one, or the next one when the
    /// robot is already within `close_threshold` of it (never past the window's end).
    pub subgoal: usize,
    /// Index of the sub-goal within the window (row of the batched encoding).
    pub subgoal_row: usize,
}

/// `min_idx = argmin(dists)` (first minimum, as numpy), `closest = start + min_idx`,
/// `sg = min(min_idx + [dists[min_idx] < close_threshold], len − 1)`. Fails on an empty or
/// non-finite distance list (numpy would silently pick a NaN).
pub fn localize(start: usize, dists: &[f32], close_threshold: f64) -> Result<Localization> {
    let bad = |reason: String| PolicyError::Unsupported(format!("localisation: {reason}"));
    if dists.is_empty() {
        return Err(bad("no candidate distances".to_string()));
    }
    if let Some(i) = dists.iter().position(|d| !d.is_finite()) {
        return Err(bad(format!("distance to candidate {i} is {}", dists[i])));
    }
    let mut min_idx = 0;
    for (i, d) in dists.iter().enumerate() {
        if *d < dists[min_idx] {
            min_idx = i;
        }
    }
    let advance = usize::from(f64::from(dists[min_idx]) < close_threshold);
    let subgoal_row = (min_idx + advance).min(dists.len() - 1);
    Ok(Localization { closest: start + min_idx, subgoal: start + subgoal_row, subgoal_row })
}

/// What one control step decided, with everything worth recording.
#[derive(Debug, Clone, PartialEq)]
pub struct NavStep {
    /// The command to execute for one control period (zero once the goal is reached).
    pub command: VelocityCommand,
    /// The map node the robot is localised at.
    pub closest_node: usize,
    /// The node whose image conditioned the action.
    pub subgoal_node: usize,
    /// `closest_node == goal_node` (now or at an earlier step: the navigator then stays stopped).
    pub reached_goal: bool,
    /// The followed waypoint in metres, robot frame (x forward, y left); zero without inference.
    pub waypoint: [f64; 2],
    /// Every sampled chunk in metres, `num_samples × len_traj_pred` points; empty without inference.
    pub samples: Vec<Vec<[f32; 2]>>,
    /// Whether the policy ran this step (false while waiting for context or after the goal).
    pub inferred: bool,
    /// Wall time of localisation + generation (zero without inference).
    pub inference_time: Duration,
}

/// The navigation loop over one topological map: owns the policy, the map's node images and the
/// context queue; call [`step`](Self::step) once per control period with the newest frame.
#[derive(Debug, Clone)]
pub struct TopoNavigator {
    policy: Policy,
    cfg: NavigatorConfig,
    pd: PdController,
    prior: PriorKind,
    /// `[H, W]` of model inputs.
    hw: [usize; 2],
    /// Node images, CHW uint8, model-sized.
    nodes: Vec<Vec<u8>>,
    /// The last `context_size + 1` frames, CHW uint8, oldest first.
    context: VecDeque<Vec<u8>>,
    /// Each context frame's observation token `[1, E]`, encoded once when the frame arrives
    /// and reused for the next `context_size` steps (same order as `context`).
    tokens: VecDeque<Tensor<2>>,
    closest_node: usize,
    goal_node: usize,
    reached_goal: bool,
    /// The distance head's last prediction for the goal node, when it was in the window.
    goal_distance: Option<f32>,
}

impl TopoNavigator {
    /// A navigator at node 0 with the last node as the goal (`--goal-node -1`). `topomap` holds
    /// one model-sized (`policy.config().image_size`) RGB8 HWC image per node, start to goal.
    pub fn new(policy: Policy, topomap: &[&[u8]], cfg: NavigatorConfig) -> Result<Self> {
        cfg.validate()?;
        let pc = policy.config();
        if cfg.waypoint_index >= pc.len_traj_pred {
            return Err(PolicyError::config(
                "navigator.waypoint_index",
                format!("must be below the checkpoint's len_traj_pred {}", pc.len_traj_pred),
            ));
        }
        if topomap.is_empty() {
            return Err(PolicyError::config("topomap", "needs at least one node"));
        }
        let prior = cfg.prior.unwrap_or(pc.prior.kind);
        if prior == PriorKind::Cvae && pc.method == Method::Bridge && policy.cvae().is_none() {
            return Err(PolicyError::Unsupported(
                "the cvae prior was asked for, but this checkpoint has no CVAE".into(),
            ));
        }
        let [w, h] = pc.image_size;
        let hw = [h, w];
        let nodes = topomap
            .iter()
            .enumerate()
            .map(|(i, img)| hwc_to_chw(img, hw).map_err(|e| node_error(i, e)))
            .collect::<Result<Vec<_>>>()?;
        let capacity = pc.num_frames();
        Ok(Self {
            pd: PdController::from_config(&cfg),
            policy,
            cfg,
            prior,
            hw,
            goal_node: nodes.len() - 1,
            nodes,
            context: VecDeque::with_capacity(capacity),
            tokens: VecDeque::with_capacity(capacity),
            closest_node: 0,
            reached_goal: false,
            goal_distance: None,
        })
    }

    /// The map node the robot was last localised at.
    pub fn closest_node(&self) -> usize {
        self.closest_node
    }

    /// The goal node (the last one).
    pub fn goal_node(&self) -> usize {
        self.goal_node
    }

    /// Whether the goal node was reached (the navigator then only commands stops).
    pub fn reached_goal(&self) -> bool {
        self.reached_goal
    }

    /// The loop settings.
    pub fn config(&self) -> &NavigatorConfig {
        &self.cfg
    }

    /// The prior actually used (the configured one or the checkpoint's).
    pub fn prior(&self) -> PriorKind {
        self.prior
    }

    /// Swaps in another policy between two control steps, keeping the context queue, the
    /// localisation and the goal state, so a robot that changes checkpoints mid-route (a fleet
    /// agent's hot swap) does not restart localisation at node 0. The new policy must take the
    /// same inputs (image size, frame count) and have the configured waypoint; the prior is
    /// re-resolved (`cfg.prior`, else the new checkpoint's). On error nothing changes.
    pub fn replace_policy(&mut self, policy: Policy) -> Result<()> {
        let (old, new) = (self.policy.config(), policy.config());
        if old.image_size != new.image_size || old.num_frames() != new.num_frames() {
            return Err(PolicyError::config(
                "policy",
                format!(
                    "takes {:?} images × {} frames, the running one {:?} × {}",
                    new.image_size,
                    new.num_frames(),
                    old.image_size,
                    old.num_frames()
                ),
            ));
        }
        if self.cfg.waypoint_index >= new.len_traj_pred {
            return Err(PolicyError::config(
                "navigator.waypoint_index",
                format!("must be below the checkpoint's len_traj_pred {}", new.len_traj_pred),
            ));
        }
        let prior = self.cfg.prior.unwrap_or(new.prior.kind);
        if prior == PriorKind::Cvae && new.method == Method::Bridge && policy.cvae().is_none() {
            return Err(PolicyError::Unsupported(
                "the cvae prior was asked for, but this checkpoint has no CVAE".into(),
            ));
        }
        // The cached tokens are the old encoder's: encode the context again with the new one.
        let tokens = self.context.iter().map(|f| frame_token(&policy, f, self.hw)).collect::<Result<VecDeque<_>>>()?;
        self.policy = policy;
        self.prior = prior;
        self.tokens = tokens;
        Ok(())
    }

    /// One control step with the newest camera frame (model-sized RGB8 HWC). `rng` drives the
    /// prior and the sampler's churn noise; a seeded rng makes the whole loop reproducible.
    pub fn step(&mut self, frame_hwc: &[u8], rng: &mut impl Rng) -> Result<NavStep> {
        if !self.push_frame(frame_hwc)? {
            return Ok(self.idle_step());
        }
        let started = Instant::now();
        let obs = self.context_tensor()?;
        let (loc, c) = self.localize_window()?;
        let ctx = EncodedContext { c: c.narrow(0, loc.subgoal_row, 1), obs };
        self.act(ctx, loc.subgoal, started, rng)
    }

    /// One control step like [`step`](Self::step), but with the localisation given instead of
    /// learned: the navigator is placed at `closest` (clamped to the goal) and conditions the
    /// action on the next node (the goal at the end), without running the distance head. This is
    /// the evaluation's true-localisation oracle: fed the map node closest to the exact pose, it
    /// tests the action generator alone. The goal latch and the context queue behave as in `step`.
    pub fn step_at_node(&mut self, frame_hwc: &[u8], closest: usize, rng: &mut impl Rng) -> Result<NavStep> {
        if !self.push_frame(frame_hwc)? {
            return Ok(self.idle_step());
        }
        let started = Instant::now();
        let obs = self.context_tensor()?;
        self.closest_node = closest.min(self.goal_node);
        self.goal_distance = None;
        let subgoal = (self.closest_node + 1).min(self.goal_node);
        let goal = images_to_tensor(&self.nodes[subgoal], 1, 1, self.hw, &self.policy.device())?;
        let c = self.context_vectors(goal)?;
        let ctx = EncodedContext { c, obs };
        self.act(ctx, subgoal, started, rng)
    }

    /// Whether the goal is reached now: the goal node is the closest one and, with
    /// `goal_stop_distance`, the distance head also puts it within that many steps (without a
    /// learned distance — the true-localisation oracle — the node alone decides).
    fn goal_latched(&self) -> bool {
        let at_goal = self.closest_node == self.goal_node;
        match (self.cfg.goal_stop_distance, self.goal_distance) {
            (Some(limit), Some(d)) => at_goal && f64::from(d) <= limit,
            _ => at_goal,
        }
    }

    /// The localisation half of [`step`](Self::step): pushes the frame, runs the distance head
    /// over the candidate window and updates the closest node and the goal latch exactly as
    /// `step` would, but generates no action (the command is a stop, `samples` empty). The
    /// evaluation's expert-actions oracle uses it: the sub-goal still comes from the learned
    /// localisation, the action from the simulator's expert.
    pub fn localize_step(&mut self, frame_hwc: &[u8]) -> Result<NavStep> {
        if !self.push_frame(frame_hwc)? {
            return Ok(self.idle_step());
        }
        let started = Instant::now();
        let (loc, _) = self.localize_window()?;
        self.reached_goal = self.goal_latched();
        Ok(NavStep {
            command: VelocityCommand::default(),
            closest_node: self.closest_node,
            subgoal_node: loc.subgoal,
            reached_goal: self.reached_goal,
            waypoint: [0.0; 2],
            samples: Vec::new(),
            inferred: true,
            inference_time: started.elapsed(),
        })
    }

    /// Pushes a frame into the context queue; whether this step infers (false while the goal
    /// latch holds or while waiting for context).
    fn push_frame(&mut self, frame_hwc: &[u8]) -> Result<bool> {
        let frame = hwc_to_chw(frame_hwc, self.hw)?;
        // Once the goal is latched nothing is inferred again: no token to encode.
        let token = if self.reached_goal { None } else { Some(frame_token(&self.policy, &frame, self.hw)?) };
        let frames = self.policy.config().num_frames();
        if self.context.len() == frames {
            self.context.pop_front();
            self.tokens.pop_front();
        }
        self.context.push_back(frame);
        if let Some(t) = token {
            self.tokens.push_back(t);
        }
        Ok(!(self.reached_goal || (self.cfg.context_fill == ContextFill::Wait && self.context.len() < frames)))
    }

    /// The context's tokens, oldest first, padded at the front like [`Self::context_tensor`],
    /// as `[1, F, E]`.
    fn context_tokens(&self) -> Result<Tensor<3>> {
        let frames = self.policy.config().num_frames();
        let Some(oldest) = self.tokens.front() else {
            return Err(PolicyError::Unsupported("no context frame yet".into()));
        };
        let pad = frames - self.tokens.len();
        let rows: Vec<Tensor<2>> =
            std::iter::repeat_n(oldest.clone(), pad).chain(self.tokens.iter().cloned()).collect();
        Ok(Tensor::stack::<3>(rows, 1))
    }

    /// Context vectors `[K, E]` of the context with each of `goals` (`[K, 3, H, W]`): the
    /// cached frame tokens, one goal-backbone pass per goal over [current frame ‖ goal], and
    /// the transformer. The same maths as `Policy::encode` on the stacked frames, without
    /// encoding each context frame again for every goal and every step.
    fn context_vectors(&self, goals: Tensor<4>) -> Result<Tensor<2>> {
        let [k, _, h, w] = goals.dims();
        let device = self.policy.device();
        let current = self.context.back().ok_or_else(|| PolicyError::Unsupported("no context frame yet".into()))?;
        let current = images_to_tensor(current, 1, 1, self.hw, &device)?.expand([k, 3, h, w]);
        let encoder = &self.policy.model().vision_encoder;
        let goal_tokens = encoder.try_encode_goal(current, goals)?;
        let tokens = self.context_tokens()?;
        let [_, f, e] = tokens.dims();
        encoder.try_fuse(tokens.expand([k, f, e]), goal_tokens, Tensor::<1>::zeros([k], &device))
    }

    /// The context, oldest first, padded at the front with the oldest frame, as `[1, 3·F, H, W]`.
    fn context_tensor(&self) -> Result<Tensor<4>> {
        let frames = self.policy.config().num_frames();
        let [h, w] = self.hw;
        let pad = frames - self.context.len();
        let mut obs_px = Vec::with_capacity(frames * 3 * h * w);
        for _ in 0..pad {
            obs_px.extend_from_slice(&self.context[0]);
        }
        for f in &self.context {
            obs_px.extend_from_slice(f);
        }
        images_to_tensor(&obs_px, 1, frames, self.hw, &self.policy.device())
    }

    /// Encodes (context, candidate) for the window around the closest node, runs the distance
    /// head and moves the closest node; returns the localisation and the window's context vectors.
    fn localize_window(&mut self) -> Result<(Localization, Tensor<2>)> {
        let device = self.policy.device();
        let (start, end) = candidate_window(self.closest_node, self.goal_node, self.cfg.radius);
        let k = end - start + 1;
        let cand_px: Vec<u8> = self.nodes[start..=end].concat();
        let candidates = images_to_tensor(&cand_px, k, 1, self.hw, &device)?;
        let c = self.context_vectors(candidates)?;
        let dists = read_f32(self.policy.model().distance(c.clone()).into_data())?;
        let loc = localize(start, &dists, self.cfg.close_threshold)?;
        self.closest_node = loc.closest;
        self.goal_distance = (end == self.goal_node).then(|| dists[end - start]);
        Ok((loc, c))
    }

    /// Generates the chunks from `ctx` (one row: the sub-goal's context), follows sample 0's
    /// waypoint with the PD controller and latches the goal.
    fn act(&mut self, ctx: EncodedContext, subgoal: usize, started: Instant, rng: &mut impl Rng) -> Result<NavStep> {
        let opts = GenerateOptions::new(self.prior, self.cfg.steps, self.cfg.num_samples);
        let generated = self.policy.generate(&ctx, &opts, rng)?;
        let t = self.policy.config().len_traj_pred;
        let raw = read_f32(generated.waypoints.into_data())?;
        if raw.len() != self.cfg.num_samples * t * 2 {
            return Err(PolicyError::Shape {
                op: "TopoNavigator::step",
                expected: format!("[{}, {t}, 2] waypoints", self.cfg.num_samples),
                got: vec![raw.len()],
            });
        }
        let inference_time = started.elapsed();

        let scale = self.cfg.metric_scale();
        let base = 2 * self.cfg.waypoint_index;
        let waypoint = [f64::from(raw[base]) * scale, f64::from(raw[base + 1]) * scale];
        if !waypoint.iter().all(|v| v.is_finite()) {
            return Err(PolicyError::Unsupported(format!(
                "the policy produced a non-finite waypoint {waypoint:?} (sample 0, index {})",
                self.cfg.waypoint_index
            )));
        }
        let samples = raw
            .chunks_exact(2 * t)
            .map(|s| {
                s.chunks_exact(2)
                    .map(|p| [(f64::from(p[0]) * scale) as f32, (f64::from(p[1]) * scale) as f32])
                    .collect()
            })
            .collect();
        self.reached_goal = self.goal_latched();
        let command = if self.reached_goal { VelocityCommand::default() } else { self.pd.command(waypoint) };
        if !(command.v.is_finite() && command.w.is_finite()) {
            return Err(PolicyError::Unsupported(format!(
                "the PD controller produced a non-finite command {command:?}"
            )));
        }
        Ok(NavStep {
            command,
            closest_node: self.closest_node,
            subgoal_node: subgoal,
            reached_goal: self.reached_goal,
            waypoint,
            samples,
            inferred: true,
            inference_time,
        })
    }

    /// A stop without inference: waiting for context, or after the goal was reached.
    fn idle_step(&self) -> NavStep {
        NavStep {
            command: VelocityCommand::default(),
            closest_node: self.closest_node,
            subgoal_node: self.closest_node,
            reached_goal: self.reached_goal,
            waypoint: [0.0; 2],
            samples: Vec::new(),
            inferred: false,
            inference_time: Duration::ZERO,
        }
    }
}

/// One frame's observation token `[1, E]` (CHW uint8 in, normalised like every model input).
fn frame_token(policy: &Policy, frame_chw: &[u8], hw: [usize; 2]) -> Result<Tensor<2>> {
    let t = images_to_tensor(frame_chw, 1, 1, hw, &policy.device())?;
    policy.model().vision_encoder.try_encode_frames(t)
}

fn node_error(i: usize, e: PolicyError) -> PolicyError {
    match e {
        PolicyError::Shape { expected, got, .. } => PolicyError::config(
            format!("topomap[{i}]"),
            format!("expected a model-sized image ({expected}), got {} bytes", got.first().copied().unwrap_or(0)),
        ),
        other => other,
    }
}

/// RGB8 HWC → CHW planes, checking the size against `[H, W]`.
fn hwc_to_chw(img: &[u8], [h, w]: [usize; 2]) -> Result<Vec<u8>> {
    let n = h * w;
    if img.len() != 3 * n {
        return Err(PolicyError::Shape {
            op: "TopoNavigator frame",
            expected: format!("{h}×{w}×3 = {} bytes (RGB8 HWC, model-sized)", 3 * n),
            got: vec![img.len()],
        });
    }
    let mut out = Vec::with_capacity(3 * n);
    for c in 0..3 {
        out.extend(img.iter().skip(c).step_by(3));
    }
    Ok(out)
}

fn read_f32(data: TensorData) -> Result<Vec<f32>> {
    data.try_into_vec::<f32>().map_err(|e| PolicyError::Unsupported(format!("cannot read tensor: {e:?}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::PolicyConfig;
    use burn::tensor::Device;
    use rand::SeedableRng;
    use rand::rngs::StdRng;
    use std::f64::consts::PI;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn defaults_are_the_reference_and_validate() {
        let c = NavigatorConfig::reference();
        c.validate().unwrap();
        assert_eq!((c.radius, c.waypoint_index, c.num_samples, c.steps), (4, 2, 8, 10));
        assert_eq!(c.goal_stop_distance, None);
        // The product default differs from the reference only in the goal latch's confirmation.
        assert_eq!(NavigatorConfig { goal_stop_distance: None, ..NavigatorConfig::default() }, c);
        assert_eq!(NavigatorConfig::default().goal_stop_distance, Some(1.0));
        assert!(close(c.close_threshold, 3.0) && close(c.max_v, 0.3) && close(c.max_w, 0.4));
        assert!(close(c.metric_scale(), 0.075), "{}", c.metric_scale());
        let demo = NavigatorConfig { metric_scale_multiplier: 3.0, ..c.clone() };
        assert!(close(demo.metric_scale(), 0.225));
        for bad in [
            NavigatorConfig { num_samples: 0, ..c.clone() },
            NavigatorConfig { rate_hz: 0.0, ..c.clone() },
            NavigatorConfig { max_w: f64::NAN, ..c.clone() },
            NavigatorConfig { close_threshold: f64::INFINITY, ..c.clone() },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        let parsed: NavigatorConfig = serde_json::from_str(r#"{"radius": 2, "prior": "rule"}"#).unwrap();
        assert_eq!((parsed.radius, parsed.prior, parsed.steps), (2, Some(PriorKind::Rule), 10));
        assert!(serde_json::from_str::<NavigatorConfig>(r#"{"radius_m": 2}"#).is_err());
    }

    #[test]
    fn pd_controller_matches_hand_values() {
        // DT = 0.25 s at 4 Hz; limits 0.3 m/s and 0.4 rad/s.
        let pd = PdController::new(4.0, 0.3, 0.4).unwrap();
        // dx = 0.05, dy = 0.01: v = 0.2, w = atan(0.2)/0.25 = 0.78978… → clipped to 0.4.
        let c = pd.command([0.05, 0.01]);
        assert!(close(c.v, 0.2) && close(c.w, 0.4), "{c:?}");
        // Small angle, inside the limits: w = atan(0.02)/0.25 = 0.0799893…
        let c = pd.command([0.05, 0.001]);
        assert!(close(c.v, 0.2) && close(c.w, 0.02f64.atan() / 0.25), "{c:?}");
        assert!((c.w - 0.079_989_3).abs() < 1e-6);
        // Fast forward: v clipped to max_v.
        assert!(close(pd.command([1.0, 0.0]).v, 0.3));
        // Backwards: v = dx/DT < 0 → clipped to 0; w = atan(dy/dx)/DT, here atan(-0.1/-0.1) = π/4 → 0.4.
        let c = pd.command([-0.1, -0.1]);
        assert!(close(c.v, 0.0) && close(c.w, 0.4), "{c:?}");
        // |dx| < EPS: v = 0, w = sign(dy)·π/(2·DT) = ±2π → clipped to ±max_w; dy = 0 → w = 0.
        let c = pd.command([1e-9, -0.3]);
        assert!(close(c.v, 0.0) && close(c.w, -0.4), "{c:?}");
        assert_eq!(pd.command([0.0, 0.0]), VelocityCommand { v: 0.0, w: 0.0 });
        // Unclipped sideways turn: limits wide enough to see π/(2·DT) = 2π.
        let wide = PdController::new(4.0, 0.3, 10.0).unwrap();
        assert!(close(wide.command([0.0, 0.2]).w, 2.0 * PI));
        assert!(PdController::new(0.0, 0.3, 0.4).is_err());
    }

    #[test]
    fn candidate_window_follows_navigate_py() {
        // start = max(c - r, 0), end = min(c + r + 1, goal), inclusive.
        assert_eq!(candidate_window(0, 20, 4), (0, 5));
        assert_eq!(candidate_window(3, 20, 4), (0, 8));
        assert_eq!(candidate_window(10, 20, 4), (6, 15));
        assert_eq!(candidate_window(18, 20, 4), (14, 20));
        assert_eq!(candidate_window(20, 20, 4), (16, 20));
        assert_eq!(candidate_window(0, 0, 4), (0, 0));
        assert_eq!(candidate_window(2, 3, 0), (2, 3));
    }

    #[test]
    fn localisation_follows_navigate_py() {
        // argmin at row 2 with d = 5 ≥ threshold: closest = subgoal = start + 2.
        let l = localize(6, &[9.0, 7.0, 5.0, 6.0, 8.0], 3.0).unwrap();
        assert_eq!(l, Localization { closest: 8, subgoal: 8, subgoal_row: 2 });
        // d_min < threshold: advance one node.
        let l = localize(6, &[9.0, 7.0, 2.5, 6.0, 8.0], 3.0).unwrap();
        assert_eq!(l, Localization { closest: 8, subgoal: 9, subgoal_row: 3 });
        // Exactly at the threshold does not advance (strict <).
        assert_eq!(localize(0, &[3.0, 4.0], 3.0).unwrap().subgoal, 0);
        // min(min_idx + 1, len - 1): the last row cannot advance past the window.
        let l = localize(16, &[9.0, 7.0, 6.0, 5.0, 0.5], 3.0).unwrap();
        assert_eq!(l, Localization { closest: 20, subgoal: 20, subgoal_row: 4 });
        // Ties take the first minimum, as np.argmin.
        assert_eq!(localize(0, &[4.0, 1.0, 1.0], 0.5).unwrap().closest, 1);
        assert!(localize(0, &[], 3.0).is_err());
        assert!(localize(0, &[1.0, f32::NAN], 3.0).is_err());
    }

    /// The loop of navigate.py over a stub distance function: d(node) = |node − true position|
    /// scaled, so the robot is localised where the stub says and the sub-goal leads by one.
    #[test]
    fn localisation_loop_with_a_stub_distance() {
        let goal = 12;
        let mut closest = 0;
        let mut trace = Vec::new();
        for true_pos in [0usize, 1, 2, 3, 5, 8, 9, 12] {
            let (start, end) = candidate_window(closest, goal, 4);
            let dists: Vec<f32> = (start..=end).map(|n| 2.0 * (n as f32 - true_pos as f32).abs() + 0.5).collect();
            let l = localize(start, &dists, 3.0).unwrap();
            closest = l.closest;
            trace.push((start, end, l.closest, l.subgoal));
        }
        assert_eq!(
            trace,
            vec![
                (0, 5, 0, 1),
                (0, 5, 1, 2),
                (0, 6, 2, 3),
                (0, 7, 3, 4),
                (0, 8, 5, 6),
                // True position 8 is beyond the window of closest 5 (1..=10 holds it).
                (1, 10, 8, 9),
                (4, 12, 9, 10),
                // At the goal the window ends at the goal and the sub-goal cannot pass it.
                (5, 12, 12, 12),
            ]
        );
    }

    fn small_policy() -> Policy {
        let cfg = PolicyConfig::small();
        let model = cfg.init_model(&Device::flex()).unwrap();
        Policy::new(cfg, model, None).unwrap()
    }

    fn image(seed: u8, hw: [usize; 2]) -> Vec<u8> {
        (0..3 * hw[0] * hw[1]).map(|i| (i as u32 * 31 + u32::from(seed) * 97) as u8).collect()
    }

    #[test]
    fn steps_run_and_are_deterministic() {
        let policy = small_policy();
        let [w, h] = policy.config().image_size;
        // 20 nodes: the goal (19) lies beyond every window three steps can reach (the closest
        // node advances at most radius + 1 = 5 per step), so random weights can never end the
        // run early and every step infers.
        let map: Vec<Vec<u8>> = (0..20).map(|i| image(i, [h, w])).collect();
        let refs: Vec<&[u8]> = map.iter().map(Vec::as_slice).collect();
        let cfg = NavigatorConfig { num_samples: 3, steps: 2, ..NavigatorConfig::default() };
        let run = |seed: u64| {
            let mut nav = TopoNavigator::new(policy.clone(), &refs, cfg.clone()).unwrap();
            let mut rng = StdRng::seed_from_u64(seed);
            (0..3).map(|i| nav.step(&image(50 + i, [h, w]), &mut rng).unwrap()).collect::<Vec<_>>()
        };
        let a = run(7);
        for s in &a {
            assert!(s.inferred);
            assert_eq!(s.samples.len(), 3);
            assert!(s.samples.iter().all(|c| c.len() == 8 && c.iter().flatten().all(|v| v.is_finite())));
            assert_eq!(s.samples[0][2], [s.waypoint[0] as f32, s.waypoint[1] as f32]);
            assert!(s.closest_node <= 15 && s.subgoal_node <= 16 && s.subgoal_node >= s.closest_node);
            assert!((0.0..=0.3).contains(&s.command.v) && s.command.w.abs() <= 0.4);
            assert!(!s.reached_goal);
            assert!(s.inference_time > Duration::ZERO);
        }
        let strip =
            |v: &[NavStep]| v.iter().map(|s| (s.command, s.closest_node, s.samples.clone())).collect::<Vec<_>>();
        assert_eq!(strip(&a), strip(&run(7)));
        assert_ne!(strip(&a), strip(&run(8)));
    }

    /// The cached-token path gives the context vectors the whole-stack `Policy::encode` gives:
    /// while the context fills (front padding), once it slides, and after a policy swap (whose
    /// encoder re-encodes the cached frames).
    #[test]
    fn cached_frame_tokens_equal_encoding_the_whole_stack() {
        let policy = small_policy();
        let [w, h] = policy.config().image_size;
        let map: Vec<Vec<u8>> = (0..12).map(|i| image(i, [h, w])).collect();
        let refs: Vec<&[u8]> = map.iter().map(Vec::as_slice).collect();
        let cfg = NavigatorConfig { context_fill: ContextFill::RepeatFirst, ..NavigatorConfig::default() };
        let mut nav = TopoNavigator::new(policy, &refs, cfg).unwrap();
        let device = nav.policy.device();
        let frames = nav.policy.config().num_frames();
        let compare = |nav: &mut TopoNavigator, tick: u8| {
            nav.push_frame(&image(100 + tick, [h, w])).unwrap();
            let k = 5;
            let cand_px: Vec<u8> = nav.nodes[2..2 + k].concat();
            let candidates = images_to_tensor(&cand_px, k, 1, nav.hw, &device).unwrap();
            let cached = nav.context_vectors(candidates.clone()).unwrap();
            let obs = nav.context_tensor().unwrap().expand([k, 3 * frames, h, w]);
            let whole = nav.policy.encode(obs, candidates, Tensor::<1>::zeros([k], &device)).unwrap().c;
            let (a, b) = (read_f32(cached.into_data()).unwrap(), read_f32(whole.into_data()).unwrap());
            assert_eq!(a.len(), b.len());
            let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            assert!(worst < 1e-4, "tick {tick}: max |cached - whole| = {worst}");
        };
        for tick in 0..(frames as u8 + 3) {
            compare(&mut nav, tick);
        }
        nav.replace_policy(small_policy()).unwrap();
        compare(&mut nav, 50);
    }

    #[test]
    fn replacing_the_policy_keeps_context_and_localisation() {
        let policy = small_policy();
        let [w, h] = policy.config().image_size;
        let map: Vec<Vec<u8>> = (0..20).map(|i| image(i, [h, w])).collect();
        let refs: Vec<&[u8]> = map.iter().map(Vec::as_slice).collect();
        let cfg = NavigatorConfig { num_samples: 1, steps: 1, ..NavigatorConfig::default() };
        let mut rng = StdRng::seed_from_u64(3);
        let mut nav = TopoNavigator::new(policy.clone(), &refs, cfg.clone()).unwrap();
        for i in 0..2 {
            nav.step(&image(60 + i, [h, w]), &mut rng).unwrap();
        }
        let (closest, frames) = (nav.closest_node(), nav.context.clone());
        // Another network of the same shape (fresh random weights) takes over mid-route.
        let other = small_policy();
        nav.replace_policy(other.clone()).unwrap();
        assert_eq!((nav.closest_node(), &nav.context), (closest, &frames));
        assert!(nav.step(&image(62, [h, w]), &mut rng).unwrap().inferred);
        // A policy with other inputs is refused and the running one stays.
        let mut wide = PolicyConfig::small();
        wide.context_size += 1;
        let model = wide.init_model(&Device::flex()).unwrap();
        let bigger = Policy::new(wide, model, None).unwrap();
        let e = nav.replace_policy(bigger).unwrap_err().to_string();
        assert!(e.contains("frames"), "{e}");
        assert_eq!(nav.policy.config().context_size, other.config().context_size);
    }

    #[test]
    fn the_goal_latch_can_require_the_distance_head_to_agree() {
        let policy = small_policy();
        let [w, h] = policy.config().image_size;
        let img = image(1, [h, w]);
        let mut rng = StdRng::seed_from_u64(0);
        // A one-node map: the goal node is always the closest one. What the random head predicts
        // for it decides the latch once a confirmation distance is set.
        let base = NavigatorConfig { num_samples: 1, steps: 0, ..NavigatorConfig::reference() };
        let mut probe = TopoNavigator::new(policy.clone(), &[&img], base.clone()).unwrap();
        assert!(probe.step(&img, &mut rng).unwrap().reached_goal, "the reference latches on the node alone");
        let d = f64::from(probe.goal_distance.unwrap());
        let strict = NavigatorConfig { goal_stop_distance: Some(d - 1.0), ..base.clone() };
        let mut nav = TopoNavigator::new(policy.clone(), &[&img], strict).unwrap();
        for _ in 0..3 {
            let s = nav.step(&img, &mut rng).unwrap();
            assert!(s.inferred && !s.reached_goal, "predicted {d} is beyond the confirmation distance");
        }
        let lenient = NavigatorConfig { goal_stop_distance: Some(d + 1.0), ..base.clone() };
        let mut nav = TopoNavigator::new(policy.clone(), &[&img], lenient).unwrap();
        assert!(nav.step(&img, &mut rng).unwrap().reached_goal);
        let bad = NavigatorConfig { goal_stop_distance: Some(f64::NAN), ..base };
        assert!(TopoNavigator::new(policy, &[&img], bad).is_err());
    }

    #[test]
    fn waiting_goal_latch_and_bad_input() {
        let policy = small_policy();
        let [w, h] = policy.config().image_size;
        let img = image(1, [h, w]);
        let mut rng = StdRng::seed_from_u64(0);
        // A one-node map: the robot is at the goal on its first inference and stays stopped.
        let cfg = NavigatorConfig {
            num_samples: 1,
            steps: 0,
            context_fill: ContextFill::Wait,
            ..NavigatorConfig::reference()
        };
        let mut nav = TopoNavigator::new(policy.clone(), &[&img], cfg.clone()).unwrap();
        for _ in 0..3 {
            let s = nav.step(&img, &mut rng).unwrap();
            assert!(!s.inferred && !s.reached_goal && s.command == VelocityCommand::default());
        }
        let s = nav.step(&img, &mut rng).unwrap();
        assert!(s.inferred && s.reached_goal && s.command == VelocityCommand::default());
        let s = nav.step(&img, &mut rng).unwrap();
        assert!(!s.inferred && s.reached_goal);
        // Padding acts from the first frame.
        let mut nav = TopoNavigator::new(
            policy.clone(),
            &[&img, &img],
            NavigatorConfig { context_fill: ContextFill::RepeatFirst, ..cfg.clone() },
        )
        .unwrap();
        assert!(nav.step(&img, &mut rng).unwrap().inferred);
        // Wrong sizes are typed errors, not panics.
        assert!(matches!(nav.step(&img[1..], &mut rng), Err(PolicyError::Shape { .. })));
        assert!(TopoNavigator::new(policy.clone(), &[&img[..10]], cfg.clone()).is_err());
        assert!(TopoNavigator::new(policy.clone(), &[], cfg.clone()).is_err());
        let cvae = NavigatorConfig { prior: Some(PriorKind::Cvae), ..cfg.clone() };
        assert!(TopoNavigator::new(policy.clone(), &[&img], cvae).unwrap_err().to_string().contains("no CVAE"));
        let far = NavigatorConfig { waypoint_index: 8, ..cfg };
        assert!(TopoNavigator::new(policy, &[&img], far).is_err());
    }

    /// The oracle hooks: `localize_step` localises exactly as `step` does (same frames, same
    /// closest and sub-goal nodes) without generating; `step_at_node` takes the node it is given,
    /// heads for the next one and latches the goal there.
    #[test]
    fn oracle_hooks_localise_like_step_or_take_the_given_node() {
        let policy = small_policy();
        let [w, h] = policy.config().image_size;
        let map: Vec<Vec<u8>> = (0..20).map(|i| image(i, [h, w])).collect();
        let refs: Vec<&[u8]> = map.iter().map(Vec::as_slice).collect();
        let cfg = NavigatorConfig { num_samples: 2, steps: 1, ..NavigatorConfig::default() };
        let mut full = TopoNavigator::new(policy.clone(), &refs, cfg.clone()).unwrap();
        let mut loc_only = TopoNavigator::new(policy.clone(), &refs, cfg.clone()).unwrap();
        let mut rng = StdRng::seed_from_u64(1);
        for i in 0..3 {
            let frame = image(70 + i, [h, w]);
            let a = full.step(&frame, &mut rng).unwrap();
            let b = loc_only.localize_step(&frame).unwrap();
            assert_eq!(
                (a.closest_node, a.subgoal_node, a.reached_goal),
                (b.closest_node, b.subgoal_node, b.reached_goal)
            );
            assert!(b.inferred && b.samples.is_empty() && b.command == VelocityCommand::default());
            assert_eq!(loc_only.closest_node(), a.closest_node);
        }

        let mut oracle = TopoNavigator::new(policy.clone(), &refs, cfg.clone()).unwrap();
        let run = |nav: &mut TopoNavigator, node: usize, seed: u64| {
            nav.step_at_node(&image(80, [h, w]), node, &mut StdRng::seed_from_u64(seed)).unwrap()
        };
        let s = run(&mut oracle, 7, 2);
        assert!(s.inferred && !s.reached_goal);
        assert_eq!((s.closest_node, s.subgoal_node, oracle.closest_node()), (7, 8, 7));
        assert_eq!(s.samples.len(), 2);
        assert!((0.0..=0.3).contains(&s.command.v) && s.command.w.abs() <= 0.4);
        // Deterministic in the rng, like `step`.
        let again = run(&mut TopoNavigator::new(policy.clone(), &refs, cfg.clone()).unwrap(), 7, 2);
        assert_eq!((again.command, again.samples), (s.command, s.samples.clone()));
        // Any node may be given (the truth can jump past the window); past the goal is the goal,
        // where the navigator stops for good.
        let s = run(&mut oracle, 18, 3);
        assert_eq!((s.closest_node, s.subgoal_node), (18, 19));
        let s = run(&mut oracle, 40, 3);
        assert!(s.reached_goal && s.command == VelocityCommand::default());
        assert_eq!((s.closest_node, s.subgoal_node), (19, 19));
        assert!(!run(&mut oracle, 3, 3).inferred, "the goal latch holds");
        // Wrong frame sizes are typed errors here too.
        let mut fresh = TopoNavigator::new(policy, &refs, cfg).unwrap();
        assert!(matches!(fresh.step_at_node(&[0; 3], 0, &mut rng), Err(PolicyError::Shape { .. })));
        assert!(matches!(fresh.localize_step(&[0; 3]), Err(PolicyError::Shape { .. })));
    }

    #[test]
    fn hwc_to_chw_splits_planes() {
        assert_eq!(hwc_to_chw(&[1, 2, 3, 4, 5, 6], [1, 2]).unwrap(), vec![1, 4, 2, 5, 3, 6]);
        assert!(hwc_to_chw(&[1, 2, 3], [1, 2]).is_err());
    }
}
