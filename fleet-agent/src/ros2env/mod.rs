//! [`Ros2Environment`]: a robot that runs ROS 2, driven over rmw_zenoh's own wire format. The
//! agent joins the robot's ROS 2 graph as node `navifleet_agent` through a second Zenoh
//! session to the robot's router (`rmw_zenohd`, default `tcp/127.0.0.1:7447`), separate from
//! the deployment's session to the trainer, with no ROS installation on the agent's side:
//! `ros2 node list` and `ros2 topic echo` on the robot see it like any node.
//!
//! | topic (default, relative to `namespace`) | type | direction |
//! |---|---|---|
//! | `camera/image/compressed` (or a raw `Image` topic) | `sensor_msgs/msg/CompressedImage` / `Image` | in |
//! | `odom` | `nav_msgs/msg/Odometry` | in |
//! | `estop` | `std_msgs/msg/Bool` | in |
//! | `teleop/cmd_vel` | `geometry_msgs/msg/Twist` | in (takes over; recorded as interventions) |
//! | `cmd_vel` | `geometry_msgs/msg/Twist` | out, every control tick |
//!
//! Safety ([`safety`]): every twist goes through one gate — e-stop, a stale camera (no frame
//! within two control periods), teleop takeover, speed and acceleration limits — and a
//! watchdog thread publishes zero when the control loop itself goes quiet with the robot
//! moving. `end`, and dropping the environment (the agent stopping), publish zero.
//!
//! Episodes: each `begin` starts one to the goal of the configured topological map
//! ([`topomap`], NoMaD's `0.png … N.png`) once a fresh frame and odometry have arrived and
//! the e-stop is released. The episode is recorded like a simulated one (camera, odometry,
//! cmd_vel, policy output), so ingest and fine-tuning take it as they are.

pub mod record;
pub mod safety;
pub mod sensors;
pub mod topomap;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use navifleet_policy::navigate::VelocityCommand;
use navifleet_ros2::definitions::{BOOL, ODOMETRY, TWIST};
use navifleet_ros2::msgs::{self, Twist, Vector3};
use navifleet_ros2::node::{Node, Publisher, Subscription, open_session};
use navifleet_ros2::rmw_zenoh::Qos;
use serde::{Deserialize, Serialize};

use crate::environment::{
    Applied, EndReason, EnvInfo, Environment, EpisodeOutcome, EpisodeStart, Observation, Odometry,
};
use crate::error::{AgentError, Result};
use safety::{SafetyGate, SafetyLimits};
use sensors::{CameraMessage, Frame, decode_camera, decode_odometry};
use topomap::Topomap;

/// `[environment.ros2]`: the robot's ROS 2 graph and how to drive it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Ros2EnvConfig {
    /// The robot's rmw_zenoh router.
    pub router: String,
    /// `ROS_DOMAIN_ID`.
    pub domain_id: u32,
    /// The node's namespace (absolute); relative topics resolve in it.
    pub namespace: String,
    /// The node's name.
    pub node_name: String,
    /// Camera topic.
    pub camera_topic: String,
    /// `compressed` (`sensor_msgs/msg/CompressedImage`, JPEG/PNG) or `raw` (`sensor_msgs/msg/Image`).
    pub camera_message: CameraMessage,
    /// Odometry topic (`nav_msgs/msg/Odometry`).
    pub odom_topic: String,
    /// Velocity command topic (`geometry_msgs/msg/Twist`).
    pub cmd_vel_topic: String,
    /// E-stop topic (`std_msgs/msg/Bool`, true = stop).
    pub estop_topic: String,
    /// Teleop topic (`geometry_msgs/msg/Twist`); its commands take over while they keep coming.
    pub teleop_topic: String,
    /// A teleop command holds for this long, ms.
    pub teleop_timeout_ms: u64,
    /// The topological map folder (`0.png … N.png`).
    pub topomap: PathBuf,
    /// The goal node (default: the last).
    pub goal_node: Option<usize>,
    /// The site, recorded as the episode's world.
    pub site: String,
    /// The base's speed limits, m/s and rad/s.
    pub max_v: f64,
    /// See `max_v`.
    pub max_w: f64,
    /// The base's acceleration limits, m/s² and rad/s².
    pub max_accel_v: f64,
    /// See `max_accel_v`.
    pub max_accel_w: f64,
    /// Metres between recorded waypoints at the robot's nominal speed: what the model's actions
    /// are normalised by (its training data's `metric_waypoint_spacing`).
    pub metric_waypoint_spacing_m: f64,
    /// Largest camera or map image accepted, in pixels (bounds what a message can allocate).
    pub max_image_pixels: u64,
    /// How long `begin` waits, at most, per call for fresh sensors (it is asked again).
    pub begin_wait_ms: u64,
}

impl Default for Ros2EnvConfig {
    fn default() -> Self {
        Self {
            router: "tcp/127.0.0.1:7447".into(),
            domain_id: 0,
            namespace: "/".into(),
            node_name: "navifleet_agent".into(),
            camera_topic: "camera/image/compressed".into(),
            camera_message: CameraMessage::Compressed,
            odom_topic: "odom".into(),
            cmd_vel_topic: "cmd_vel".into(),
            estop_topic: "estop".into(),
            teleop_topic: "teleop/cmd_vel".into(),
            teleop_timeout_ms: 500,
            topomap: PathBuf::from("topomap"),
            goal_node: None,
            site: "site".into(),
            max_v: 0.5,
            max_w: 1.0,
            max_accel_v: 1.0,
            max_accel_w: 3.0,
            metric_waypoint_spacing_m: 0.25,
            max_image_pixels: 4096 * 4096,
            begin_wait_ms: 250,
        }
    }
}

impl Ros2EnvConfig {
    /// Checks every field a robot would be hurt by getting wrong.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, reason: String| Err(AgentError::config(format!("environment.ros2.{field}"), reason));
        let ros = |field: &str, r: navifleet_ros2::Result<()>| match r {
            Ok(()) => Ok(()),
            Err(e) => bad(field, e.to_string()),
        };
        ros("namespace", navifleet_ros2::names::validate_namespace(&self.namespace))?;
        ros("node_name", navifleet_ros2::names::validate_node_name(&self.node_name))?;
        for (field, topic) in self.topics() {
            ros(field, navifleet_ros2::names::resolve_topic(topic, &self.namespace, &self.node_name).map(|_| ()))?;
        }
        if self.router.trim().is_empty() {
            return bad("router", "empty".into());
        }
        if self.domain_id > 232 {
            return bad("domain_id", format!("{} is above ROS's 232", self.domain_id));
        }
        for (field, v) in [
            ("max_v", self.max_v),
            ("max_w", self.max_w),
            ("max_accel_v", self.max_accel_v),
            ("max_accel_w", self.max_accel_w),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 20.0) {
                return bad(field, format!("{v} is not in (0, 20]"));
            }
        }
        if !(self.metric_waypoint_spacing_m.is_finite() && self.metric_waypoint_spacing_m > 0.0) {
            return bad("metric_waypoint_spacing_m", "must be > 0".into());
        }
        if !(1..=10_000).contains(&self.teleop_timeout_ms) {
            return bad("teleop_timeout_ms", "must be 1..=10000".into());
        }
        if !(1..=1 << 28).contains(&self.max_image_pixels) {
            return bad("max_image_pixels", "must be 1..=268435456".into());
        }
        if self.begin_wait_ms > 10_000 {
            return bad("begin_wait_ms", "must be at most 10000".into());
        }
        Ok(())
    }

    fn topics(&self) -> [(&'static str, &str); 5] {
        [
            ("camera_topic", self.camera_topic.as_str()),
            ("odom_topic", &self.odom_topic),
            ("cmd_vel_topic", &self.cmd_vel_topic),
            ("estop_topic", &self.estop_topic),
            ("teleop_topic", &self.teleop_topic),
        ]
    }
}

/// The newest sensor data, written by Zenoh's callbacks, read by the control thread.
#[derive(Default)]
struct Latest {
    camera: Option<(Instant, Vec<u8>)>,
    odom: Option<(Instant, Odometry)>,
    dropped: u64,
}

/// What the callbacks and the watchdog share with the control thread.
struct Shared {
    latest: Mutex<Latest>,
    gate: Mutex<SafetyGate>,
    cmd_vel: Publisher,
    stop: AtomicBool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl Shared {
    fn publish(&self, command: VelocityCommand) {
        let twist = Twist {
            linear: Vector3 { x: command.v, y: 0.0, z: 0.0 },
            angular: Vector3 { x: 0.0, y: 0.0, z: command.w },
        };
        if let Err(e) = self.cmd_vel.publish(&twist) {
            tracing::warn!(error = %e, "publishing cmd_vel failed");
        }
    }
}

/// The running episode.
struct Episode {
    started: Instant,
    last_odom: Option<Odometry>,
    path_length_m: f64,
    ticks: u64,
    teleop_ticks: u64,
    stopped_ticks: u64,
}

/// A ROS 2 robot as an [`Environment`] (see the module docs).
pub struct Ros2Environment {
    cfg: Ros2EnvConfig,
    control_rate_hz: f64,
    map: Topomap,
    shared: Arc<Shared>,
    frame: Frame,
    episode: Option<Episode>,
    watchdog: Option<JoinHandle<()>>,
    // Dropped after the watchdog stops: the subscriptions, then the node's token.
    _subscriptions: Vec<Subscription>,
    _node: Node,
}

impl Ros2Environment {
    /// Loads the map, joins the robot's graph and starts the watchdog.
    pub fn new(cfg: &Ros2EnvConfig, control_rate_hz: f64) -> Result<Self> {
        cfg.validate()?;
        let map = topomap::load(&cfg.topomap, cfg.max_image_pixels)?;
        if let Some(g) = cfg.goal_node
            && g >= map.nodes.len()
        {
            return Err(AgentError::config(
                "environment.ros2.goal_node",
                format!("{g} is past the map's last node {}", map.nodes.len() - 1),
            ));
        }
        let env_err = |e: navifleet_ros2::Error| AgentError::Environment { reason: e.to_string() };
        let session = open_session(&cfg.router).map_err(env_err)?;
        let node = Node::new(session, cfg.domain_id, &cfg.namespace, &cfg.node_name).map_err(env_err)?;
        let period = Duration::from_secs_f64(1.0 / control_rate_hz);
        let limits = SafetyLimits {
            stale_after: period * 2,
            teleop_timeout: Duration::from_millis(cfg.teleop_timeout_ms),
            max_v: cfg.max_v,
            max_w: cfg.max_w,
            max_accel_v: cfg.max_accel_v,
            max_accel_w: cfg.max_accel_w,
        };
        let cmd_vel = node.publisher(&cfg.cmd_vel_topic, TWIST, Qos::DEFAULT).map_err(env_err)?;
        let shared = Arc::new(Shared {
            latest: Mutex::new(Latest::default()),
            gate: Mutex::new(SafetyGate::new(limits)),
            cmd_vel,
            stop: AtomicBool::new(false),
        });
        let max_bytes =
            usize::try_from(cfg.max_image_pixels.saturating_mul(4).saturating_add(1 << 16)).unwrap_or(usize::MAX);
        let mut subscriptions = Vec::new();
        let s = shared.clone();
        subscriptions.push(
            node.subscribe(&cfg.camera_topic, cfg.camera_message.type_name(), Qos::SENSOR_DATA, move |r| {
                let now = Instant::now();
                if r.payload.len() > max_bytes {
                    lock(&s.latest).dropped += 1;
                    return;
                }
                lock(&s.latest).camera = Some((now, r.payload.to_vec()));
                lock(&s.gate).on_frame(now);
            })
            .map_err(env_err)?,
        );
        let s = shared.clone();
        subscriptions.push(
            node.subscribe(&cfg.odom_topic, ODOMETRY, Qos::DEFAULT, move |r| match decode_odometry(r.payload) {
                Ok(o) => lock(&s.latest).odom = Some((Instant::now(), o)),
                Err(e) => {
                    lock(&s.latest).dropped += 1;
                    tracing::debug!(error = %e, "odometry dropped");
                }
            })
            .map_err(env_err)?,
        );
        let s = shared.clone();
        subscriptions.push(
            node.subscribe(&cfg.estop_topic, BOOL, Qos::DEFAULT, move |r| {
                match msgs::decode::<msgs::Bool>(r.payload, BOOL) {
                    Ok(b) => {
                        let mut gate = lock(&s.gate);
                        if gate.estopped() != b.data {
                            tracing::warn!(engaged = b.data, "e-stop");
                        }
                        gate.on_estop(b.data);
                        if b.data {
                            // Stop now, not at the next tick.
                            let zero = gate.stop(Instant::now());
                            drop(gate);
                            s.publish(zero);
                        }
                    }
                    Err(e) => tracing::warn!(error = %e, "e-stop message dropped"),
                }
            })
            .map_err(env_err)?,
        );
        let s = shared.clone();
        subscriptions.push(
            node.subscribe(&cfg.teleop_topic, TWIST, Qos::DEFAULT, move |r| {
                match msgs::decode::<Twist>(r.payload, TWIST) {
                    Ok(t) => lock(&s.gate).on_teleop(Instant::now(), VelocityCommand { v: t.linear.x, w: t.angular.z }),
                    Err(e) => tracing::warn!(error = %e, "teleop message dropped"),
                }
            })
            .map_err(env_err)?,
        );
        let s = shared.clone();
        let check = period / 4;
        let watchdog = std::thread::Builder::new()
            .name("ros2-watchdog".into())
            .spawn(move || {
                while !s.stop.load(Ordering::Relaxed) {
                    std::thread::sleep(check);
                    let decision = lock(&s.gate).watchdog(Instant::now());
                    if let Some(d) = decision {
                        tracing::debug!(verdict = ?d.verdict, "watchdog: zero velocity");
                        s.publish(d.command);
                    }
                }
            })
            .map_err(|e| AgentError::Task { reason: format!("spawning the watchdog: {e}") })?;
        tracing::info!(
            router = %cfg.router,
            node = %node.identity().keyexpr(),
            cmd_vel = shared.cmd_vel.topic(),
            nodes = map.nodes.len(),
            "joined the robot's ROS 2 graph"
        );
        Ok(Self {
            cfg: cfg.clone(),
            control_rate_hz,
            map,
            shared,
            frame: Frame { rgb: Vec::new(), width: 0, height: 0 },
            episode: None,
            watchdog: Some(watchdog),
            _subscriptions: subscriptions,
            _node: node,
        })
    }

    /// The fresh camera frame and odometry at `now`, decoded, or why not.
    fn fresh_sensors(&mut self, now: Instant) -> std::result::Result<Odometry, String> {
        let stale = Duration::from_secs_f64(2.0 / self.control_rate_hz);
        let (camera, odom) = {
            let latest = lock(&self.shared.latest);
            (latest.camera.clone(), latest.odom)
        };
        let Some((t_cam, payload)) = camera else { return Err("no camera frame yet".into()) };
        let Some((t_odom, odom)) = odom else { return Err("no odometry yet".into()) };
        if now.saturating_duration_since(t_cam) >= stale {
            return Err("camera is stale".into());
        }
        if now.saturating_duration_since(t_odom) >= stale {
            return Err("odometry is stale".into());
        }
        self.frame =
            decode_camera(self.cfg.camera_message, &payload, self.cfg.max_image_pixels).map_err(|e| e.to_string())?;
        Ok(odom)
    }
}

impl Environment for Ros2Environment {
    fn info(&self) -> EnvInfo {
        EnvInfo {
            name: format!("navifleet-ros2 {} (rmw_zenoh)", env!("CARGO_PKG_VERSION")),
            metric_waypoint_spacing_m: self.cfg.metric_waypoint_spacing_m,
            control_rate_hz: self.control_rate_hz,
            realtime: true,
        }
    }

    fn begin(&mut self) -> Result<Option<EpisodeStart>> {
        let until = Instant::now() + Duration::from_millis(self.cfg.begin_wait_ms);
        let odom = loop {
            let now = Instant::now();
            let blocked = if lock(&self.shared.gate).estopped() { Err("e-stop engaged".to_string()) } else { Ok(()) };
            match blocked.and_then(|()| self.fresh_sensors(now)) {
                Ok(odom) => break odom,
                Err(why) if now >= until => {
                    tracing::debug!(%why, "waiting to start an episode");
                    return Ok(None);
                }
                Err(_) => std::thread::sleep(Duration::from_millis(20)),
            }
        };
        self.episode = Some(Episode {
            started: Instant::now(),
            last_odom: Some(odom),
            path_length_m: 0.0,
            ticks: 0,
            teleop_ticks: 0,
            stopped_ticks: 0,
        });
        let name = self.cfg.topomap.file_name().map_or_else(|| "topomap".into(), |n| n.to_string_lossy().into_owned());
        let goal = self.cfg.goal_node.unwrap_or(self.map.nodes.len() - 1);
        let extra = BTreeMap::from([
            ("environment".to_string(), "ros2".to_string()),
            ("ros_namespace".to_string(), self.cfg.namespace.clone()),
            ("ros_domain_id".to_string(), self.cfg.domain_id.to_string()),
            ("camera_topic".to_string(), self.cfg.camera_topic.clone()),
            ("topomap".to_string(), self.cfg.topomap.display().to_string()),
        ]);
        Ok(Some(EpisodeStart {
            map_id: name,
            world_id: self.cfg.site.clone(),
            nodes: self.map.nodes.clone(),
            width: self.map.width,
            height: self.map.height,
            goal_node: goal,
            goal_position: None,
            extra,
        }))
    }

    fn observe(&mut self) -> Result<Observation<'_>> {
        let now = Instant::now();
        let Some(ep) = self.episode.as_mut() else {
            return Err(AgentError::Environment { reason: "observe outside an episode".into() });
        };
        let time_s = now.saturating_duration_since(ep.started).as_secs_f64();
        let (camera, odom) = {
            let latest = lock(&self.shared.latest);
            (latest.camera.clone(), latest.odom)
        };
        let odometry = odom.map_or(ep.last_odom.unwrap_or_default(), |(_, o)| o);
        if let Some(prev) = ep.last_odom {
            ep.path_length_m += (odometry.x - prev.x).hypot(odometry.y - prev.y);
        }
        ep.last_odom = Some(odometry);
        // The newest frame, even a stale one: the gate stops the robot on a stale camera, and
        // the control loop keeps its context. A frame that does not decode keeps the last one.
        if let Some((_, payload)) = camera {
            match decode_camera(self.cfg.camera_message, &payload, self.cfg.max_image_pixels) {
                Ok(f) => self.frame = f,
                Err(e) => tracing::warn!(error = %e, "camera frame dropped"),
            }
        }
        Ok(Observation {
            frame: &self.frame.rgb,
            width: self.frame.width,
            height: self.frame.height,
            odometry,
            time_s,
            done: None,
        })
    }

    fn apply(&mut self, command: VelocityCommand) -> Result<Applied> {
        let decision = lock(&self.shared.gate).decide(Instant::now(), command);
        self.shared.publish(decision.command);
        if let Some(ep) = self.episode.as_mut() {
            ep.ticks += 1;
            match decision.verdict {
                safety::Verdict::Teleop => ep.teleop_ticks += 1,
                safety::Verdict::Policy => {}
                _ => ep.stopped_ticks += 1,
            }
        }
        Ok(Applied { command: decision.command, source: decision.source(), collided: false })
    }

    fn end(&mut self, reason: &EndReason) -> Result<EpisodeOutcome> {
        let zero = lock(&self.shared.gate).stop(Instant::now());
        self.shared.publish(zero);
        let ep = self.episode.take();
        let (path_length_m, ticks, teleop, stopped) =
            ep.map_or((0.0, 0, 0, 0), |e| (e.path_length_m, e.ticks, e.teleop_ticks, e.stopped_ticks));
        let extra = BTreeMap::from([
            ("teleop_ticks".to_string(), teleop.to_string()),
            ("safety_stop_ticks".to_string(), stopped.to_string()),
            ("ticks".to_string(), ticks.to_string()),
        ]);
        Ok(EpisodeOutcome {
            // The robot has no ground truth of the goal: the navigator localising at it is the
            // success criterion, as in NoMaD's deployment.
            success: matches!(reason, EndReason::PolicyAtGoal),
            collisions: 0,
            path_length_m,
            termination: reason.name().to_string(),
            extra,
        })
    }
}

impl Drop for Ros2Environment {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(w) = self.watchdog.take() {
            let _ = w.join();
        }
        let zero = lock(&self.shared.gate).stop(Instant::now());
        self.shared.publish(zero);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_names_and_limits_are_refused_with_the_field() {
        Ros2EnvConfig::default().validate().unwrap();
        type Change = fn(&mut Ros2EnvConfig);
        let cases: [(Change, &str); 8] = [
            (|c| c.namespace = "robot1".into(), "namespace"),
            (|c| c.node_name = "navifleet-agent".into(), "node_name"),
            (|c| c.camera_topic = "camera//image".into(), "camera_topic"),
            (|c| c.cmd_vel_topic = "1cmd".into(), "cmd_vel_topic"),
            (|c| c.teleop_topic = "{node}/teleop".into(), "teleop_topic"),
            (|c| c.max_v = f64::NAN, "max_v"),
            (|c| c.max_accel_w = 0.0, "max_accel_w"),
            (|c| c.domain_id = 300, "domain_id"),
        ];
        for (change, field) in cases {
            let mut c = Ros2EnvConfig::default();
            change(&mut c);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(&format!("environment.ros2.{field}")), "{field}: {e}");
        }
    }

    #[test]
    fn a_missing_map_is_a_config_error_before_any_network() {
        let dir = tempfile::tempdir().unwrap();
        let cfg =
            Ros2EnvConfig { topomap: dir.path().join("nope"), router: "tcp/127.0.0.1:1".into(), ..Default::default() };
        let e = Ros2Environment::new(&cfg, 4.0).err().unwrap().to_string();
        assert!(e.contains("nope"), "{e}");
    }
}
