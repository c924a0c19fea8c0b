//! `agent.toml`: every setting of a robot's agent, with defaults that run on one machine (a
//! simulated robot against a trainer on `tcp/127.0.0.1:7447`). Layers: built-in defaults < the
//! TOML file (`--config`) < flags / `NAVIFLEET_*` environment variables (applied in `main.rs`).
//! Unknown keys are errors, so a typo is never silently ignored; [`AgentConfig::validate`] names
//! the first bad field. `fleet-agent/config/agent.toml` lists every default (a test keeps it
//! equal to [`AgentConfig::default`]).
//!
//! The deployment name comes from `--deployment` / `NAVIFLEET_DEPLOYMENT` (the network flags
//! every binary shares), not from this file.

use std::path::{Path, PathBuf};
use std::time::Duration;

use navifleet_dataset::image_io::DEFAULT_JPEG_QUALITY;
use navifleet_policy::PriorKind;
use navifleet_policy::device::DeviceSpec;
use navifleet_policy::navigate::{ContextFill, NavigatorConfig};
use navifleet_protocol::transfer::{FetchConfig, TrustedKeys};
use navifleet_protocol::{MAX_GROUP_LEN, MAX_ROBOT_GROUPS, NetworkConfig, RobotId, valid_group_name};
use serde::{Deserialize, Serialize};

use crate::error::{AgentError, Result};
use crate::ros2env::Ros2EnvConfig;
use crate::simenv::SimEnvConfig;
use crate::slots::Backoff;
use crate::spool::SpoolConfig;
use crate::upload::UploadConfig;
use crate::zenohenv::ZenohEnvConfig;

/// Longest robot id: `<robot>-<unix ms>-<n>` episode ids must stay within 64 characters.
pub const MAX_ROBOT_ID_LEN: usize = 40;

/// The whole agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct AgentConfig {
    /// Who this robot is.
    pub agent: IdentityConfig,
    /// Trust, cache and fetching of checkpoints.
    pub checkpoints: CheckpointsConfig,
    /// The durable episode outbox.
    pub spool: SpoolSection,
    /// The control loop.
    pub control: ControlConfig,
    /// How the policy samples.
    pub sampler: SamplerConfig,
    /// What is recorded.
    pub recording: RecordingConfig,
    /// Status reports.
    pub status: StatusConfig,
    /// Episode upload to the trainer.
    pub upload: UploadConfig,
    /// The robot (or simulator) adapter.
    pub environment: EnvironmentConfig,
    /// The Zenoh session (default: a member connecting to the hub on tcp/127.0.0.1:7447).
    pub network: Option<NetworkConfig>,
}

/// `[agent]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IdentityConfig {
    /// Robot id: `[A-Za-z0-9_-]`, at most 40 characters, unique in the deployment.
    pub robot: String,
    /// Groups (tags) rollouts and pins address this robot by, e.g. `canary`, `site-a`.
    pub groups: Vec<String>,
    /// Inference device: `flex` (CPU), `tch`, `tch-cuda:N`, `cuda:N` (cargo features).
    pub device: String,
    /// On shutdown, wait up to this long (ms) for the trainer to take the spooled episodes
    /// before exiting; what it has not acknowledged is uploaded after the next start.
    pub shutdown_upload_grace_ms: u64,
}

impl Default for IdentityConfig {
    fn default() -> Self {
        Self { robot: "robot-1".into(), groups: Vec::new(), device: "flex".into(), shutdown_upload_grace_ms: 5000 }
    }
}

/// `[checkpoints]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CheckpointsConfig {
    /// Public key files of trusted trainers (`navifleet-trainer keygen` writes `trainer.pub`):
    /// only checkpoints signed by one of them are ever loaded.
    pub trusted_keys: Vec<PathBuf>,
    /// More trusted keys as hex strings.
    pub trusted_keys_hex: Vec<String>,
    /// The checkpoint cache (a content-addressed store, also served to peers).
    pub cache_dir: PathBuf,
    /// Which checkpoints are active / previous and the desired seq acted on, so a reboot drives
    /// again without the network. Written atomically.
    pub state_file: PathBuf,
    /// Checkpoints kept in the cache besides those in a slot.
    pub keep_last: usize,
    /// Serve the cache to other robots (any holder can feed a peer).
    pub serve_peers: bool,
    /// Largest checkpoint blob accepted, bytes.
    pub max_bytes: u64,
    /// Timeout of one manifest or chunk query, ms.
    pub query_timeout_ms: u64,
    /// Queries per chunk before a fetch attempt gives up.
    pub attempts: u32,
    /// Chunk queries in flight.
    pub in_flight: usize,
    /// Bound on one fetch attempt, seconds.
    pub deadline_s: u64,
    /// Wait after the first failed fetch attempt, ms (doubles per failure).
    pub retry_initial_ms: u64,
    /// Longest wait between fetch attempts, ms.
    pub retry_max_ms: u64,
}

impl Default for CheckpointsConfig {
    fn default() -> Self {
        Self {
            trusted_keys: vec![PathBuf::from("trainer.pub")],
            trusted_keys_hex: Vec::new(),
            cache_dir: PathBuf::from("agent-data/checkpoints"),
            state_file: PathBuf::from("agent-data/agent-state.json"),
            keep_last: 3,
            serve_peers: true,
            max_bytes: 4 << 30,
            query_timeout_ms: 10_000,
            attempts: 3,
            in_flight: 4,
            deadline_s: 1800,
            retry_initial_ms: 1000,
            retry_max_ms: 60_000,
        }
    }
}

/// `[spool]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SpoolSection {
    /// The spool folder (recorded episodes until the trainer acknowledges them).
    pub dir: PathBuf,
    /// Most bytes of episodes kept on the robot.
    pub limit_bytes: u64,
    /// Bytes an episode is assumed to need when it begins.
    pub reserve_bytes: u64,
}

impl Default for SpoolSection {
    fn default() -> Self {
        let d = SpoolConfig::default();
        Self { dir: PathBuf::from("agent-data/spool"), limit_bytes: d.limit_bytes, reserve_bytes: d.reserve_bytes }
    }
}

/// `[control]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControlConfig {
    /// Control rate, Hz (NaviBridger's robot.yaml: 4).
    pub rate_hz: f64,
    /// Largest forward speed, m/s: every command is clamped to `[0, max_v]`; also the waypoint
    /// scale `max_v / rate_hz` and the PD controller's limit, as in the reference's robot.yaml.
    pub max_v: f64,
    /// Largest turn rate magnitude, rad/s.
    pub max_w: f64,
    /// Inference budget per tick, ms; an overrun stops the robot for that tick. Default: one
    /// control period.
    pub latency_budget_ms: Option<u64>,
    /// An episode in which more than this fraction of inferences overran rejects the checkpoint.
    pub max_overrun_fraction: f64,
    /// Inferences an episode needs before the overrun fraction is judged.
    pub health_min_ticks: u32,
    /// Ticks per episode before the agent ends it (0: the environment decides).
    pub max_steps: u32,
    /// Seed of the sampler RNG (episode n uses `seed + n`).
    pub seed: u64,
    /// JPEG round trip of model inputs at this quality, like the training recordings (synth
    /// records 90); 0 feeds the camera frame losslessly.
    pub model_jpeg_quality: u8,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            rate_hz: 4.0,
            max_v: 0.3,
            max_w: 0.4,
            latency_budget_ms: None,
            max_overrun_fraction: 0.2,
            health_min_ticks: 8,
            max_steps: 0,
            seed: 0,
            model_jpeg_quality: DEFAULT_JPEG_QUALITY,
        }
    }
}

/// `[sampler]`: the navigation loop's settings (NoMaD's `navigate.py` defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SamplerConfig {
    /// Bridge sampler steps k (0 follows the prior sample itself).
    pub k: u32,
    /// Candidate chunks sampled per step (the first is followed).
    pub candidates: u32,
    /// Prior override (`gaussian`, `rule`, `cvae`); default: the checkpoint manifest's.
    pub prior: Option<PriorKind>,
    /// Map nodes looked at behind the closest one.
    pub radius: usize,
    /// Predicted distance below which the sub-goal advances.
    pub close_threshold: f64,
    /// The followed waypoint of the chunk.
    pub waypoint_index: usize,
    /// While the context queue is short: `repeat_first` (act at once) or `wait` (reference).
    pub context_fill: ContextFill,
    /// Latch the goal only when the distance head also puts the goal node within this many
    /// steps; unset: the reference (the goal node being closest is enough).
    pub goal_stop_distance: Option<f64>,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        let n = NavigatorConfig::default();
        Self {
            k: 10,
            candidates: 8,
            prior: None,
            radius: n.radius,
            close_threshold: n.close_threshold,
            waypoint_index: n.waypoint_index,
            context_fill: n.context_fill,
            goal_stop_distance: n.goal_stop_distance,
        }
    }
}

/// `[recording]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecordingConfig {
    /// Record every episode into the spool.
    pub enabled: bool,
    /// JPEG quality of recorded frames (synth records 90).
    pub jpeg_quality: u8,
}

impl Default for RecordingConfig {
    fn default() -> Self {
        Self { enabled: true, jpeg_quality: DEFAULT_JPEG_QUALITY }
    }
}

/// `[status]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StatusConfig {
    /// Publish a status at least this often, ms (and on every change).
    pub interval_ms: u64,
    /// Inferences the latency percentiles are taken over.
    pub latency_window: usize,
}

impl Default for StatusConfig {
    fn default() -> Self {
        Self { interval_ms: 1000, latency_window: 256 }
    }
}

/// Which environment adapter the binary drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnvironmentKind {
    /// The built-in simulator (`[environment.sim]`).
    #[default]
    Sim,
    /// A ROS 2 robot over rmw_zenoh (`[environment.ros2]`). Other robots link the library and
    /// pass their own `Environment` to `agent::run`.
    Ros2,
    /// An outside simulator serving the environment protocol on the deployment's Zenoh network
    /// (`[environment.zenoh]`; `python -m navifleet_env` serves any Gymnasium environment).
    Zenoh,
}

impl EnvironmentKind {
    /// The name in configs and `--environment`.
    pub fn name(self) -> &'static str {
        match self {
            EnvironmentKind::Sim => "sim",
            EnvironmentKind::Ros2 => "ros2",
            EnvironmentKind::Zenoh => "zenoh",
        }
    }
}

/// `[environment]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct EnvironmentConfig {
    /// The adapter.
    pub kind: EnvironmentKind,
    /// The simulator's episodes.
    pub sim: SimEnvConfig,
    /// The ROS 2 robot.
    pub ros2: Ros2EnvConfig,
    /// The outside simulator.
    pub zenoh: ZenohEnvConfig,
}

impl AgentConfig {
    /// Reads a TOML file; relative paths in it are taken relative to its folder.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| AgentError::io("read", path, e))?;
        let mut cfg: Self = toml::from_str(&text)
            .map_err(|e| AgentError::config(path.display().to_string(), e.to_string().trim_end().replace('\n', " ")))?;
        let base = path.parent().unwrap_or(Path::new(".")).to_path_buf();
        cfg.rebase(&base);
        Ok(cfg)
    }

    /// Makes every relative path relative to `base`.
    pub fn rebase(&mut self, base: &Path) {
        let rebase = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        self.checkpoints.trusted_keys.iter_mut().for_each(rebase);
        rebase(&mut self.checkpoints.cache_dir);
        rebase(&mut self.checkpoints.state_file);
        rebase(&mut self.spool.dir);
        self.environment.sim.config_file.iter_mut().for_each(rebase);
        rebase(&mut self.environment.ros2.topomap);
    }

    /// The robot id.
    pub fn robot_id(&self) -> Result<RobotId> {
        RobotId::new(self.agent.robot.as_str()).map_err(|e| AgentError::config("agent.robot", e.to_string()))
    }

    /// One control period.
    pub fn control_period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.control.rate_hz)
    }

    /// The inference budget per tick.
    pub fn latency_budget(&self) -> Duration {
        self.control.latency_budget_ms.map_or_else(|| self.control_period(), Duration::from_millis)
    }

    /// The navigation loop's settings (prior: the override, else left to the checkpoint).
    pub fn navigator(&self) -> NavigatorConfig {
        let s = &self.sampler;
        NavigatorConfig {
            radius: s.radius,
            close_threshold: s.close_threshold,
            waypoint_index: s.waypoint_index,
            num_samples: s.candidates as usize,
            steps: s.k as usize,
            prior: s.prior,
            rate_hz: self.control.rate_hz,
            max_v: self.control.max_v,
            max_w: self.control.max_w,
            metric_scale_multiplier: 1.0,
            context_fill: s.context_fill,
            goal_stop_distance: s.goal_stop_distance,
        }
    }

    /// How one fetch attempt paces itself.
    pub fn fetch(&self) -> FetchConfig {
        let c = &self.checkpoints;
        FetchConfig {
            query_timeout: Duration::from_millis(c.query_timeout_ms),
            attempts: c.attempts,
            in_flight: c.in_flight,
            deadline: Duration::from_secs(c.deadline_s),
            retry_backoff: FetchConfig::default().retry_backoff,
        }
    }

    /// Retry pacing between fetch attempts.
    pub fn backoff(&self) -> Backoff {
        let c = &self.checkpoints;
        Backoff { initial: Duration::from_millis(c.retry_initial_ms), max: Duration::from_millis(c.retry_max_ms) }
    }

    /// The spool's limits.
    pub fn spool_config(&self) -> SpoolConfig {
        SpoolConfig { limit_bytes: self.spool.limit_bytes, reserve_bytes: self.spool.reserve_bytes }
    }

    /// Loads the trusted keys (files and hex).
    pub fn trusted_keys(&self) -> Result<TrustedKeys> {
        let c = &self.checkpoints;
        let keys = TrustedKeys::load(&c.trusted_keys, &c.trusted_keys_hex)?;
        if keys.is_empty() {
            return Err(AgentError::config(
                "checkpoints.trusted_keys",
                "no trusted key: every checkpoint would be refused",
            ));
        }
        Ok(keys)
    }

    /// The device checkpoints are loaded onto.
    pub fn device(&self) -> Result<burn::tensor::Device> {
        let spec: DeviceSpec = self
            .agent
            .device
            .parse()
            .map_err(|e: navifleet_policy::PolicyError| AgentError::config("agent.device", e.to_string()))?;
        spec.device().map_err(|e| AgentError::config("agent.device", e.to_string()))
    }

    /// Names the first bad setting.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, reason: String| Err(AgentError::config(field, reason));
        let robot = self.robot_id()?;
        if robot.as_str().len() > MAX_ROBOT_ID_LEN {
            return bad("agent.robot", format!("is {} characters, at most {MAX_ROBOT_ID_LEN}", robot.as_str().len()));
        }
        if self.agent.groups.len() > MAX_ROBOT_GROUPS {
            return bad("agent.groups", format!("{} groups, at most {MAX_ROBOT_GROUPS}", self.agent.groups.len()));
        }
        if let Some(g) = self.agent.groups.iter().find(|g| !valid_group_name(g)) {
            return bad("agent.groups", format!("{g:?} is not 1-{MAX_GROUP_LEN} of [A-Za-z0-9_.-]"));
        }
        self.agent.device.parse::<DeviceSpec>().map_err(|e| AgentError::config("agent.device", e.to_string()))?;
        let c = &self.checkpoints;
        if c.trusted_keys.is_empty() && c.trusted_keys_hex.is_empty() {
            return bad("checkpoints.trusted_keys", "lists no key: every checkpoint would be refused".into());
        }
        if c.max_bytes == 0 {
            return bad("checkpoints.max_bytes", "must be > 0".into());
        }
        if c.query_timeout_ms == 0 || c.attempts == 0 || c.in_flight == 0 || c.in_flight > 64 || c.deadline_s == 0 {
            return bad(
                "checkpoints",
                "query_timeout_ms, attempts, deadline_s must be > 0 and in_flight 1..=64".into(),
            );
        }
        if c.retry_initial_ms == 0 || c.retry_max_ms < c.retry_initial_ms {
            return bad("checkpoints.retry_initial_ms", "must be > 0 and at most retry_max_ms".into());
        }
        self.spool_config().validate().map_err(|e| AgentError::config("spool", e.to_string()))?;
        let k = &self.control;
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !(positive(k.rate_hz) && k.rate_hz <= 100.0) {
            return bad("control.rate_hz", format!("{} is not in (0, 100]", k.rate_hz));
        }
        if !(positive(k.max_v) && k.max_v <= 20.0) {
            return bad("control.max_v", format!("{} is not in (0, 20]", k.max_v));
        }
        if !(positive(k.max_w) && k.max_w <= 10.0) {
            return bad("control.max_w", format!("{} is not in (0, 10]", k.max_w));
        }
        if k.latency_budget_ms == Some(0) {
            return bad("control.latency_budget_ms", "must be > 0 (leave it out for one control period)".into());
        }
        if !(0.0..=1.0).contains(&k.max_overrun_fraction) {
            return bad("control.max_overrun_fraction", format!("{} is not in [0, 1]", k.max_overrun_fraction));
        }
        if k.model_jpeg_quality > 100 {
            return bad("control.model_jpeg_quality", "must be 0 (lossless) or 1..=100".into());
        }
        let s = &self.sampler;
        if s.k > 1000 {
            return bad("sampler.k", format!("{} is above 1000", s.k));
        }
        if !(1..=256).contains(&s.candidates) {
            return bad("sampler.candidates", format!("{} is not in 1..=256", s.candidates));
        }
        self.navigator().validate().map_err(|e| AgentError::config("sampler", e.to_string()))?;
        if !(1..=100).contains(&self.recording.jpeg_quality) {
            return bad("recording.jpeg_quality", "must be 1..=100".into());
        }
        if self.status.interval_ms < 50 || self.status.interval_ms > 3_600_000 {
            return bad("status.interval_ms", "must be 50..=3600000".into());
        }
        if !(1..=65_536).contains(&self.status.latency_window) {
            return bad("status.latency_window", "must be 1..=65536".into());
        }
        self.upload.validate().map_err(|e| AgentError::config("upload", e.to_string()))?;
        if self.agent.shutdown_upload_grace_ms > 600_000 {
            return bad("agent.shutdown_upload_grace_ms", "must be at most 600000".into());
        }
        if let Some(net) = &self.network {
            net.validate().map_err(|e| AgentError::config("network", e.to_string()))?;
        }
        match self.environment.kind {
            EnvironmentKind::Sim => self.environment.sim.validate(),
            EnvironmentKind::Ros2 => self.environment.ros2.validate(),
            EnvironmentKind::Zenoh => self.environment.zenoh.validate(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_round_trip_through_toml() {
        let cfg = AgentConfig::default();
        cfg.validate().unwrap();
        let text = toml::to_string(&cfg).unwrap();
        let back: AgentConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, cfg);
        assert_eq!(cfg.latency_budget(), Duration::from_millis(250));
        assert_eq!(cfg.navigator().metric_scale(), 0.075);
    }

    /// `config/agent.toml` is the documented default configuration: it must parse and equal the
    /// built-in defaults, so the two never drift apart.
    #[test]
    fn the_shipped_agent_toml_is_the_defaults() {
        let text = include_str!("../config/agent.toml");
        let cfg: AgentConfig = toml::from_str(text).unwrap();
        assert_eq!(cfg, AgentConfig::default());
    }

    #[test]
    fn unknown_keys_and_bad_values_are_named() {
        let e = toml::from_str::<AgentConfig>("[control]\nrate = 4.0\n").unwrap_err().to_string();
        assert!(e.contains("rate"), "{e}");
        let e = toml::from_str::<AgentConfig>("[environment.sim.operator]\nenable = true\n").unwrap_err().to_string();
        assert!(e.contains("enable"), "{e}");
        type Change = fn(&mut AgentConfig);
        let cases: [(&str, Change); 10] = [
            ("agent.robot", |c| c.agent.robot = "a/b".into()),
            ("agent.robot", |c| c.agent.robot = "r".repeat(41)),
            ("agent.groups", |c| c.agent.groups = vec!["wave 1".into()]),
            ("agent.device", |c| c.agent.device = "gpu".into()),
            ("checkpoints.trusted_keys", |c| c.checkpoints.trusted_keys.clear()),
            ("control.rate_hz", |c| c.control.rate_hz = 0.0),
            ("control.latency_budget_ms", |c| c.control.latency_budget_ms = Some(0)),
            ("sampler.candidates", |c| c.sampler.candidates = 0),
            ("status.interval_ms", |c| c.status.interval_ms = 1),
            ("environment.sim.scenes", |c| c.environment.sim.scenes = vec!["mars".into()]),
        ];
        for (field, change) in cases {
            let mut cfg = AgentConfig::default();
            change(&mut cfg);
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
    }

    #[test]
    fn relative_paths_follow_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("agent.toml");
        std::fs::write(
            &path,
            "[spool]\ndir = \"spool\"\n[checkpoints]\ntrusted_keys = [\"/etc/nf/trainer.pub\", \"k.pub\"]\n",
        )
        .unwrap();
        let cfg = AgentConfig::load(&path).unwrap();
        assert_eq!(cfg.spool.dir, dir.path().join("spool"));
        assert_eq!(cfg.checkpoints.trusted_keys, [PathBuf::from("/etc/nf/trainer.pub"), dir.path().join("k.pub")]);
        assert_eq!(cfg.checkpoints.cache_dir, dir.path().join("agent-data/checkpoints"));
        std::fs::write(&path, "[control]\nrate_hz = \"fast\"\n").unwrap();
        let e = AgentConfig::load(&path).unwrap_err().to_string();
        assert!(e.contains("agent.toml") && e.contains("rate_hz"), "{e}");
        assert!(AgentConfig::load(&dir.path().join("missing.toml")).is_err());
    }
}
