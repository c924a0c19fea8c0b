//! [`FleetStatus`]: what the rollout controller sees of this robot, built from the slots, the
//! control loop's metrics and the spool ([`build_status`]), published on `keys.status(robot)`
//! every `status.interval_ms` and at once on every change ([`StatusPublisher`]).
//!
//! **State.** `Failed` when the control loop stopped on an error; `Degraded` when the robot
//! drives but something needs attention (spool full, no checkpoint left after a rejection,
//! fetch retries); `Fetching` / `Verifying` while the desired checkpoint is being downloaded /
//! loaded and probed; `Running` with an active checkpoint; `Idle` otherwise.
//!
//! **Change.** A status is new when anything but `seq`, `uptime_ms` and the latency percentiles
//! differs from the last one published (those move every tick; the periodic status carries
//! them). `seq` increases with every status sent.

use std::time::Instant;

use navifleet_protocol::{AgentState, FleetStatus, Keys, MAX_TEXT_LEN, RobotId, TrafficClass};
use zenoh::pubsub::Publisher;

use crate::control::{ControlMetrics, SharedPilot};
use crate::error::{Result, truncate};
use crate::slots::{Job, Slots};
use crate::spool::SpoolUsage;

/// Everything a status is built from.
#[derive(Debug, Clone, Copy)]
pub struct StatusInputs<'a> {
    /// The robot.
    pub robot: &'a RobotId,
    /// Its groups.
    pub groups: &'a [String],
    /// The slot machine.
    pub slots: &'a Slots<SharedPilot>,
    /// The control loop's metrics.
    pub metrics: &'a ControlMetrics,
    /// The spool, when recording.
    pub spool: Option<SpoolUsage>,
    /// Milliseconds since the agent started.
    pub uptime_ms: u64,
}

/// The status for `inputs`, with `seq` 0 (the publisher numbers it).
pub fn build_status(i: &StatusInputs<'_>) -> FleetStatus {
    let slots = i.slots;
    let m = i.metrics;
    let (p50, p99) = if m.latency_generation == slots.generation() { m.latency.percentiles() } else { (0, 0) };
    let counters = slots.counters();
    let spool = i.spool.unwrap_or_default();
    let mut notes: Vec<String> = Vec::new();
    if let Some(f) = &m.failed {
        notes.push(format!("control loop stopped: {f}"));
    }
    if !slots.message().is_empty() {
        notes.push(slots.message().to_string());
    }
    if m.spool_full {
        notes.push(format!(
            "spool full ({} bytes, {} episodes waiting): driving without recording, {} episodes not recorded",
            spool.bytes, spool.episodes, m.skipped_full
        ));
    }
    if m.recording_errors > 0 {
        notes.push(format!("{} episodes could not be recorded (see the agent's log)", m.recording_errors));
    }
    let retrying = matches!(slots.job(), Some(Job::Waiting { .. }));
    // A rejection in this run that left nothing to drive (a rejection remembered from before a
    // restart, with no message, is history, not a present problem).
    let stranded = slots.active().is_none() && slots.rejected().is_some() && !slots.message().is_empty();
    let state = if m.failed.is_some() {
        AgentState::Failed
    } else if m.spool_full || retrying || stranded {
        AgentState::Degraded
    } else {
        match slots.job() {
            Some(Job::Fetching { .. }) => AgentState::Fetching,
            Some(Job::Loading { .. }) => AgentState::Verifying,
            _ if slots.active().is_some() => AgentState::Running,
            _ => AgentState::Idle,
        }
    };
    FleetStatus {
        robot: i.robot.clone(),
        groups: i.groups.to_vec(),
        seq: 0,
        active: slots.active().map(|a| a.checkpoint.clone()),
        standby: slots.standby().map(|(s, _)| s.checkpoint.clone()),
        desired_seq: slots.acted_seq(),
        rollout: slots.active().and_then(|a| a.rollout.clone()),
        state,
        latency_p50_us: p50,
        latency_p99_us: p99,
        overruns: counters.overruns,
        episodes: counters.episodes,
        successes: counters.successes,
        collisions: counters.collisions,
        interventions: counters.interventions,
        spool_bytes: spool.bytes,
        spool_episodes: spool.episodes,
        rejected: slots.rejected().map(|r| r.checkpoint.clone()),
        uptime_ms: i.uptime_ms,
        message: truncate(notes.join("; "), MAX_TEXT_LEN),
    }
}

/// Whether `a` and `b` differ in more than the fields that move every tick.
pub fn differs(a: &FleetStatus, b: &FleetStatus) -> bool {
    let strip =
        |s: &FleetStatus| FleetStatus { seq: 0, uptime_ms: 0, latency_p50_us: 0, latency_p99_us: 0, ..s.clone() };
    strip(a) != strip(b)
}

/// Publishes a robot's statuses with increasing `seq`.
pub struct StatusPublisher {
    publisher: Publisher<'static>,
    seq: u64,
    last: Option<FleetStatus>,
    started: Instant,
}

impl std::fmt::Debug for StatusPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StatusPublisher").field("seq", &self.seq).finish_non_exhaustive()
    }
}

impl StatusPublisher {
    /// Declares the publisher on `keys.status(robot)` (control traffic).
    pub async fn declare(session: &zenoh::Session, keys: &Keys, robot: &RobotId) -> Result<Self> {
        let publisher = TrafficClass::Control
            .apply(session.declare_publisher(keys.status(robot)))
            .await
            .map_err(|e| navifleet_protocol::Error::zenoh("declare fleet/status publisher", e))?;
        Ok(Self { publisher, seq: 0, last: None, started: Instant::now() })
    }

    /// Milliseconds since the publisher was declared (the agent's uptime).
    pub fn uptime_ms(&self) -> u64 {
        u64::try_from(self.started.elapsed().as_millis()).unwrap_or(u64::MAX)
    }

    /// Statuses sent.
    pub fn sent(&self) -> u64 {
        self.seq
    }

    /// Publishes `status` if `force` or it [`differs`] from the last one; returns whether it did.
    /// A failed put is logged and retried with the next status.
    pub async fn publish(&mut self, mut status: FleetStatus, force: bool) -> bool {
        if !force && self.last.as_ref().is_some_and(|l| !differs(l, &status)) {
            return false;
        }
        status.seq = self.seq + 1;
        let payload = match navifleet_protocol::encode(&status) {
            Ok(p) => p,
            Err(error) => {
                tracing::error!(%error, "cannot encode the status");
                return false;
            }
        };
        if let Err(error) = self.publisher.put(payload).await {
            tracing::warn!(%error, "publishing the status failed");
            return false;
        }
        self.seq = status.seq;
        tracing::debug!(seq = status.seq, state = ?status.state, active = ?status.active, "status");
        self.last = Some(status);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slots::{Backoff, Event};
    use navifleet_protocol::{CheckpointId, FleetDesired, RolloutId, RolloutStage, SwapPolicy, Validate};
    use std::time::Duration;

    fn inputs<'a>(slots: &'a Slots<SharedPilot>, m: &'a ControlMetrics, robot: &'a RobotId) -> StatusInputs<'a> {
        StatusInputs { robot, groups: &[], slots, metrics: m, spool: None, uptime_ms: 5 }
    }

    #[test]
    fn states_follow_the_slots_and_the_loop() {
        let robot = RobotId::new("r1").unwrap();
        let mut slots: Slots<SharedPilot> =
            Slots::new(Backoff { initial: Duration::from_secs(1), max: Duration::from_secs(1) });
        let mut m = ControlMetrics::new(8);
        let s = build_status(&inputs(&slots, &m, &robot));
        s.validate().unwrap();
        assert_eq!((s.state, s.active.clone(), s.message.as_str()), (AgentState::Idle, None, ""));
        let d = FleetDesired {
            robot: robot.clone(),
            seq: 1,
            checkpoint: CheckpointId::from_sha256(&[1; 32]),
            rollout: RolloutId::new("ro").unwrap(),
            stage: RolloutStage::Canary,
            swap: SwapPolicy::NextTick,
        };
        let now = std::time::Instant::now();
        slots.handle(Event::Desired(d), now);
        assert_eq!(build_status(&inputs(&slots, &m, &robot)).state, AgentState::Fetching);
        slots.handle(Event::Fetched { seq: 1 }, now);
        assert_eq!(build_status(&inputs(&slots, &m, &robot)).state, AgentState::Verifying);
        slots.handle(Event::FetchFailed { seq: 1, reason: "no holder".into() }, now);
        let s = build_status(&inputs(&slots, &m, &robot));
        assert_eq!(s.state, AgentState::Degraded);
        assert!(s.message.contains("no holder"), "{}", s.message);
        m.spool_full = true;
        m.failed = Some("camera unplugged".into());
        let s = build_status(&inputs(&slots, &m, &robot));
        assert_eq!(s.state, AgentState::Failed);
        assert!(s.message.contains("camera unplugged") && s.message.contains("spool full"), "{}", s.message);
        s.validate().unwrap();
    }

    #[test]
    fn ticking_fields_are_not_a_change() {
        let robot = RobotId::new("r1").unwrap();
        let slots: Slots<SharedPilot> =
            Slots::new(Backoff { initial: Duration::from_secs(1), max: Duration::from_secs(1) });
        let m = ControlMetrics::new(8);
        let a = build_status(&inputs(&slots, &m, &robot));
        let b = FleetStatus { seq: 9, uptime_ms: 99, latency_p50_us: 7, latency_p99_us: 8, ..a.clone() };
        assert!(!differs(&a, &b));
        assert!(differs(&a, &FleetStatus { episodes: 1, ..a.clone() }));
        assert!(differs(&a, &FleetStatus { state: AgentState::Running, ..a.clone() }));
    }
}
