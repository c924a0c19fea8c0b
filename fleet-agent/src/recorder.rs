//! Fleet episodes into the spool, with their provenance: what the control loop calls to record
//! one episode ([`Recorder::begin`] → [`EpisodeRecorder::record`] per tick →
//! [`EpisodeRecorder::finish`]).
//!
//! **Provenance** ([`EpisodeMeta`]): source `fleet`, the robot, the checkpoint that drove, the
//! topological map id as `world_id`, the outcome at the end, and `extra.*`: the environment's
//! keys (scene, world seed, task, seed for the simulator), the prior, k and candidates of the
//! sampler, the robot's groups, the agent and environment versions, and the world id. The
//! metric waypoint spacing and control rate are the environment's, which for the simulator are
//! exactly those of `navifleet-worker synth` (`max_v / control_hz`, the control rate), so fleet
//! episodes are normalised and sampled like expert demonstrations.
//!
//! **Per tick** ([`EpisodeStep`]): the camera frame as JPEG, odometry (with the executed
//! velocities, as synth records them), the executed command, and [`PolicyOutput`]: the followed
//! chunk's waypoints in metres, the frame-to-command latency, and who commanded the robot
//! (`intervention = true` when an operator or expert overrode the policy).
//!
//! **Disk full.** [`SpoolError::Full`] at begin or mid-episode does not stop the robot: the
//! episode drives on unrecorded (or with what was recorded so far), and the caller counts it
//! and reports the spool as full.
//!
//! Episode ids are `<robot>-<unix ms at start>-<n>` (`n` counts episodes of this process), so
//! they stay unique across restarts; robot ids are at most 40 characters, so ids fit the 64
//! characters of a protocol `EpisodeId`.

use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use navifleet_dataset::{Cmd, EpisodeMeta, EpisodeStep, Odom, Outcome, PolicyOutput, Source};
use navifleet_protocol::{CheckpointId, RobotId};

use crate::environment::{Applied, EnvInfo, EpisodeStart, Odometry};
use crate::pilot::PilotSettings;
use crate::spool::{Recording, Spool, SpoolError, SpooledEpisode};

/// Milliseconds since the Unix epoch (0 before it).
pub fn unix_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}

/// What the episode's provenance is built from.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeContext<'a> {
    /// The environment's episode.
    pub start: &'a EpisodeStart,
    /// The environment.
    pub env: &'a EnvInfo,
    /// The checkpoint driving at the start.
    pub checkpoint: &'a CheckpointId,
    /// Its sampling settings.
    pub settings: &'a PilotSettings,
    /// Wall time of the start.
    pub started_unix_ms: u64,
}

/// One tick as recorded.
#[derive(Debug, Clone, PartialEq)]
pub struct TickRecord {
    /// Seconds since the episode began (environment time).
    pub time_s: f64,
    /// The camera frame as JPEG.
    pub jpeg: Vec<u8>,
    /// Odometry at the frame.
    pub odometry: Odometry,
    /// What the base executed.
    pub applied: Applied,
    /// The followed chunk in metres (empty when the policy did not run).
    pub waypoints: Vec<[f32; 2]>,
    /// Frame-to-command latency, ms.
    pub latency_ms: f32,
    /// The checkpoint that ran.
    pub checkpoint: CheckpointId,
}

/// Why an episode is not (fully) recorded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NotRecorded {
    /// Recording is off in the config.
    Disabled,
    /// The spool had no room.
    Full {
        /// Bytes in use.
        used: u64,
        /// The limit.
        limit: u64,
    },
    /// Another spool failure (logged).
    Failed(String),
}

/// Builds and starts episode recordings.
#[derive(Debug)]
pub struct Recorder {
    spool: Option<Arc<Spool>>,
    robot: RobotId,
    groups: Vec<String>,
    jpeg_quality: u8,
    started: u64,
}

impl Recorder {
    /// A recorder into `spool` (`None`: recording disabled) for `robot` in `groups`, storing
    /// frames at `jpeg_quality`.
    pub fn new(spool: Option<Arc<Spool>>, robot: RobotId, groups: Vec<String>, jpeg_quality: u8) -> Self {
        Self { spool, robot, groups, jpeg_quality: jpeg_quality.clamp(1, 100), started: 0 }
    }

    /// The JPEG quality frames must be encoded at, or `None` when nothing is recorded.
    pub fn jpeg_quality(&self) -> Option<u8> {
        self.spool.as_ref().map(|_| self.jpeg_quality)
    }

    /// The spool, if recording.
    pub fn spool(&self) -> Option<&Arc<Spool>> {
        self.spool.as_ref()
    }

    /// `<robot>-<unix ms>-<n>` for the next episode.
    pub fn next_episode_id(&mut self, started_unix_ms: u64) -> String {
        let id = format!("{}-{started_unix_ms}-{}", self.robot, self.started);
        self.started += 1;
        id
    }

    /// The provenance of an episode (see the module docs).
    pub fn meta(&self, episode_id: &str, ctx: &EpisodeContext<'_>) -> EpisodeMeta {
        let mut meta =
            EpisodeMeta::new(episode_id, Source::Fleet, ctx.env.metric_waypoint_spacing_m, ctx.env.control_rate_hz);
        meta.robot_id = Some(self.robot.to_string());
        meta.checkpoint_id = Some(ctx.checkpoint.to_string());
        meta.world_id = Some(ctx.start.map_id.clone());
        meta.extra = ctx.start.extra.clone();
        for (k, v) in [
            ("generator", format!("navifleet-agent {}", env!("CARGO_PKG_VERSION"))),
            ("agent.version", env!("CARGO_PKG_VERSION").to_string()),
            ("agent.environment", ctx.env.name.clone()),
            ("agent.groups", self.groups.join(",")),
            ("agent.started_unix_ms", ctx.started_unix_ms.to_string()),
            ("policy.prior", ctx.settings.prior.clone()),
            ("policy.k", ctx.settings.k.to_string()),
            ("policy.candidates", ctx.settings.candidates.to_string()),
            ("map.world_id", ctx.start.world_id.clone()),
            ("map.nodes", (ctx.start.goal_node + 1).to_string()),
        ] {
            meta.extra.insert(k.to_string(), v);
        }
        meta
    }

    /// Starts recording an episode; `Err` says why it is not recorded (the robot drives anyway).
    pub fn begin(&mut self, ctx: &EpisodeContext<'_>) -> Result<EpisodeRecorder, NotRecorded> {
        let Some(spool) = self.spool.clone() else { return Err(NotRecorded::Disabled) };
        let id = self.next_episode_id(ctx.started_unix_ms);
        let meta = self.meta(&id, ctx);
        match spool.begin(meta) {
            Ok(recording) => Ok(EpisodeRecorder {
                recording,
                start_ns: ctx.started_unix_ms.saturating_mul(1_000_000),
                last_stamp: None,
                stopped: None,
            }),
            Err(SpoolError::Full { used, limit }) => {
                tracing::warn!(episode = id, used, limit, "spool full: driving this episode without recording it");
                Err(NotRecorded::Full { used, limit })
            }
            Err(error) => {
                tracing::error!(episode = id, %error, "cannot start recording; driving without it");
                Err(NotRecorded::Failed(error.to_string()))
            }
        }
    }
}

/// One episode being recorded.
#[derive(Debug)]
pub struct EpisodeRecorder {
    recording: Recording,
    start_ns: u64,
    last_stamp: Option<u64>,
    stopped: Option<NotRecorded>,
}

impl EpisodeRecorder {
    /// Why recording stopped mid-episode, if it did.
    pub fn stopped(&self) -> Option<&NotRecorded> {
        self.stopped.as_ref()
    }

    /// Records one tick. A full spool or a write failure stops recording (the episode keeps
    /// what was recorded) and is returned once, for the caller's counters.
    pub fn record(&mut self, tick: &TickRecord) -> Option<NotRecorded> {
        if self.stopped.is_some() {
            return None;
        }
        let offset = (tick.time_s.max(0.0) * 1e9) as u64;
        let mut stamp = self.start_ns.saturating_add(offset);
        if let Some(last) = self.last_stamp
            && stamp <= last
        {
            stamp = last + 1;
        }
        let c = tick.applied.command;
        let step = EpisodeStep {
            stamp_ns: stamp,
            jpeg: tick.jpeg.clone(),
            odom: Odom {
                x: tick.odometry.x,
                y: tick.odometry.y,
                yaw: tick.odometry.yaw,
                linear_x: c.v,
                angular_z: c.w,
            },
            cmd: Some(Cmd { linear_x: c.v, angular_z: c.w }),
            policy: Some(PolicyOutput {
                checkpoint_id: tick.checkpoint.to_string(),
                waypoints: tick.waypoints.clone(),
                latency_ms: tick.latency_ms,
                intervention: tick.applied.source != navifleet_dataset::ControlSource::Policy,
                source: tick.applied.source,
            }),
        };
        match self.recording.add_step(&step) {
            Ok(()) => {
                self.last_stamp = Some(stamp);
                None
            }
            Err(error) => {
                let why = match error {
                    SpoolError::Full { used, limit } => {
                        tracing::warn!(used, limit, "spool full mid-episode: the rest of it is not recorded");
                        NotRecorded::Full { used, limit }
                    }
                    other => {
                        tracing::error!(error = %other, "recording a tick failed; the rest of the episode is not recorded");
                        NotRecorded::Failed(other.to_string())
                    }
                };
                self.stopped = Some(why.clone());
                // Keep the recording to finish it with what it has.
                Some(why)
            }
        }
    }

    /// Whether ticks are still being recorded.
    pub fn is_recording(&self) -> bool {
        self.stopped.is_none()
    }

    /// The episode being recorded.
    pub fn episode(&self) -> &navifleet_protocol::EpisodeId {
        self.recording.episode()
    }

    /// Finishes the file with `outcome` and makes it pending for upload; `termination` (why the
    /// episode ended) and the environment's end-of-episode `extra` keys go into the file's
    /// metadata (`extra.termination`, `extra.<key>`).
    pub fn finish(
        mut self,
        outcome: Outcome,
        interventions: u32,
        termination: &str,
        extra: &std::collections::BTreeMap<String, String>,
    ) -> Result<SpooledEpisode, SpoolError> {
        self.recording.annotate("termination", termination);
        for (k, v) in extra {
            self.recording.annotate(k.clone(), v.clone());
        }
        self.recording.finish(outcome, interventions)
    }
}
