//! What the controller remembers across restarts, and how it is stored: one JSON document
//! (`<run>/rollout/state.json`), versioned, replaced atomically (temporary file, fsync, rename,
//! fsync of the folder) on every transition, so a crash leaves the previous or the next state,
//! never a torn one.
//!
//! The per-robot sequence numbers are the reason the file must survive: an agent ignores a
//! desired state whose `seq` is not newer than the one it has, so a controller that forgot them
//! could not change a robot's checkpoint any more. Liveliness (who is online) is not stored: it
//! is re-learned from the tokens' history when the daemon starts.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use navifleet_protocol::{
    CheckpointId, EvalStatus, FleetStatus, Gate, MAX_TIMELINE_EVENTS, PinView, RobotId, RolloutId, RolloutPhase,
    RolloutStage, StageState, TimelineEvent,
};
use serde::{Deserialize, Serialize};

use super::error::{Result, RolloutError};

/// Layout version of the state file this build writes and reads.
pub const STATE_VERSION: u32 = 1;
/// Largest state file read (10 000 robots with statuses and 64 rollouts stay far below it).
pub const MAX_STATE_FILE: u64 = 256 << 20;
/// The rollout id carried by desired states that a pin decides.
pub const PIN_ROLLOUT: &str = "pin";
/// The rollout id carried by a group's stable checkpoint when no rollout made it stable (it was
/// what the group's robots already ran).
pub const STABLE_ROLLOUT: &str = "stable";
/// Longest timeline line kept (the wire's text limit).
pub const MAX_EVENT_LEN: usize = 1024;

/// Everything the controller persists.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerState {
    /// [`STATE_VERSION`].
    pub version: u32,
    /// Number of the next rollout id (`r<n>`).
    pub next_rollout: u64,
    /// Every robot seen: its desired state and last status.
    pub robots: BTreeMap<RobotId, RobotRecord>,
    /// Per group: its stable checkpoint and the one before.
    pub groups: BTreeMap<String, GroupRecord>,
    /// Pins, sorted by target.
    pub pins: Vec<PinView>,
    /// Active rollouts and the most recent finished ones, in start order.
    pub rollouts: Vec<Rollout>,
}

impl Default for ControllerState {
    fn default() -> Self {
        Self {
            version: STATE_VERSION,
            next_rollout: 1,
            robots: BTreeMap::new(),
            groups: BTreeMap::new(),
            pins: Vec::new(),
            rollouts: Vec::new(),
        }
    }
}

/// One robot.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotRecord {
    /// The last `FleetDesired::seq` published to it (0: none yet).
    pub seq: u64,
    /// What it was last told to run.
    pub desired: Option<Desired>,
    /// Its last status.
    pub status: Option<FleetStatus>,
    /// When that status arrived, unix ms.
    pub last_seen_ms: Option<u64>,
    /// Whether its liveliness token is present (not persisted: re-learned on start).
    #[serde(skip)]
    pub online: bool,
}

/// A desired state without the per-publication fields (robot, seq, swap policy).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Desired {
    /// The checkpoint to run.
    pub checkpoint: CheckpointId,
    /// The rollout (or [`PIN_ROLLOUT`] / [`STABLE_ROLLOUT`]).
    pub rollout: RolloutId,
    /// The stage.
    pub stage: RolloutStage,
}

/// One group's stable checkpoint history.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroupRecord {
    /// What the group's robots run outside a rollout (None: nothing known).
    pub stable: Option<CheckpointId>,
    /// The rollout that made it stable (None: it was what the robots already ran).
    pub stable_rollout: Option<RolloutId>,
    /// The stable checkpoint before, for `rollback` after a completed rollout.
    pub previous: Option<CheckpointId>,
    /// The rollout that had made `previous` stable.
    pub previous_rollout: Option<RolloutId>,
    /// When `stable` was set, unix ms (orders the groups of a robot that is in several).
    pub stable_since_ms: u64,
}

/// One staged rollout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rollout {
    /// `r<n>`.
    pub id: RolloutId,
    /// The group.
    pub group: String,
    /// The checkpoint rolled out.
    pub checkpoint: CheckpointId,
    /// The group's stable checkpoint when the rollout started: what a rollback returns to.
    pub stable_before: Option<CheckpointId>,
    /// The health gate.
    pub gate: Gate,
    /// Episodes per stage before its gate is judged.
    pub min_episodes: u64,
    /// The stages, in order.
    pub stages: Vec<Stage>,
    /// The group's robots at the start, sorted by id (stage order).
    pub robots: Vec<RolloutRobot>,
    /// Index of the stage being judged.
    pub current: usize,
    /// Where it is.
    pub phase: RolloutPhase,
    /// Since when it is paused, unix ms.
    pub paused_at_ms: Option<u64>,
    /// The evaluation gate.
    pub eval: EvalStatus,
    /// What happened.
    pub timeline: Vec<TimelineEvent>,
    /// Start, unix ms.
    pub started_at_ms: u64,
    /// End, unix ms.
    pub ended_at_ms: Option<u64>,
}

/// One stage of a rollout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage {
    /// Canary, Wave(n) or Full.
    pub stage: RolloutStage,
    /// Robots covered once released (cumulative index into [`Rollout::robots`]).
    pub end: usize,
    /// `end` as a share of the group, percent.
    pub percent: u8,
    /// Where it is.
    pub state: StageState,
    /// When it was released (moved forward by pauses, so the timeout excludes them), unix ms.
    pub started_at_ms: Option<u64>,
}

/// One robot of a rollout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutRobot {
    /// The robot.
    pub robot: RobotId,
    /// Index of its stage.
    pub stage: usize,
    /// What it ran (or was told to run) when it was released: its own rollback target when the
    /// group has no stable checkpoint.
    pub previous: Option<CheckpointId>,
    /// The seq of the desired state that gave it the checkpoint (None: not released yet).
    pub assigned_seq: Option<u64>,
    /// Pinned after the start: no longer judged.
    pub excluded: bool,
    /// Its episodes with the checkpoint.
    pub health: Counters,
}

impl RolloutRobot {
    /// Whether it was sent the checkpoint.
    pub fn received(&self) -> bool {
        self.assigned_seq.is_some()
    }
}

/// Episode counters of one robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Tally {
    /// Episodes.
    pub episodes: u64,
    /// Of which successful.
    pub successes: u64,
    /// Collisions.
    pub collisions: u64,
    /// Operator interventions.
    pub interventions: u64,
}

impl Tally {
    /// The counters of a status.
    pub fn of(s: &FleetStatus) -> Self {
        Self { episodes: s.episodes, successes: s.successes, collisions: s.collisions, interventions: s.interventions }
    }

    /// Field-wise sum (saturating: counters come from robots).
    pub fn plus(self, o: Tally) -> Tally {
        Tally {
            episodes: self.episodes.saturating_add(o.episodes),
            successes: self.successes.saturating_add(o.successes),
            collisions: self.collisions.saturating_add(o.collisions),
            interventions: self.interventions.saturating_add(o.interventions),
        }
    }
}

/// A robot's counters for one checkpoint, robust to its agent restarting (counters that go
/// down start a new segment; earlier segments are kept in `base`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Counters {
    /// Closed segments.
    pub base: Tally,
    /// The current segment (the latest status).
    pub last: Tally,
}

impl Counters {
    /// Takes a status's counters.
    pub fn observe(&mut self, t: Tally) {
        let l = self.last;
        if t.episodes < l.episodes || t.successes < l.successes || t.collisions < l.collisions {
            self.base = self.base.plus(l);
        }
        self.last = t;
    }

    /// Everything counted.
    pub fn total(&self) -> Tally {
        self.base.plus(self.last)
    }
}

impl Rollout {
    /// Appends an event to the timeline, keeping the first ("started") when it is full.
    pub fn log(&mut self, at_ms: u64, text: impl Into<String>) {
        let mut text = text.into();
        if text.len() > MAX_EVENT_LEN {
            let mut cut = MAX_EVENT_LEN - 3;
            while !text.is_char_boundary(cut) {
                cut -= 1;
            }
            text.truncate(cut);
            text.push_str("...");
        }
        tracing::info!(rollout = %self.id, group = %self.group, "{text}");
        if self.timeline.len() >= MAX_TIMELINE_EVENTS {
            self.timeline.remove(1.min(self.timeline.len() - 1));
        }
        self.timeline.push(TimelineEvent { at_ms, text });
    }

    /// Robots of stage `i` (not cumulative).
    pub fn stage_robots(&self, i: usize) -> impl Iterator<Item = &RolloutRobot> {
        self.robots.iter().filter(move |r| r.stage == i)
    }

    /// The robot's entry, if it is part of this rollout.
    pub fn robot(&self, id: &RobotId) -> Option<&RolloutRobot> {
        self.robots.binary_search_by(|r| r.robot.cmp(id)).ok().map(|i| &self.robots[i])
    }

    /// Mutable [`Rollout::robot`].
    pub fn robot_mut(&mut self, id: &RobotId) -> Option<&mut RolloutRobot> {
        self.robots.binary_search_by(|r| r.robot.cmp(id)).ok().map(|i| &mut self.robots[i])
    }

    /// Whether stage `i` has been released (its robots get the checkpoint while active).
    pub fn released(&self, i: usize) -> bool {
        self.stages.get(i).is_some_and(|s| s.state != StageState::Pending)
    }
}

/// Reads the state file; `None` when there is none yet.
pub fn load(path: &Path) -> Result<Option<ControllerState>> {
    let file = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => return Err(RolloutError::Io { op: "open", path: path.to_owned(), source }),
    };
    let mut bytes = Vec::new();
    file.take(MAX_STATE_FILE + 1).read_to_end(&mut bytes).map_err(|source| RolloutError::Io {
        op: "read",
        path: path.to_owned(),
        source,
    })?;
    let bad = |reason: String| RolloutError::BadState { path: path.to_owned(), reason };
    if bytes.len() as u64 > MAX_STATE_FILE {
        return Err(bad(format!("larger than {MAX_STATE_FILE} bytes")));
    }
    #[derive(Deserialize)]
    struct Version {
        version: u32,
    }
    let v: Version = serde_json::from_slice(&bytes).map_err(|e| bad(format!("not a state file: {e}")))?;
    if v.version != STATE_VERSION {
        return Err(bad(format!("layout version {} is not {STATE_VERSION}, the one this build reads", v.version)));
    }
    let state: ControllerState = serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))?;
    Ok(Some(state))
}

/// Replaces the state file atomically (creating its folder).
pub fn save(path: &Path, state: &ControllerState) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| RolloutError::Io {
            op: "create",
            path: dir.to_owned(),
            source,
        })?;
    }
    let bytes = serde_json::to_vec(state)
        .map_err(|e| RolloutError::BadState { path: path.to_owned(), reason: e.to_string() })?;
    navifleet_dataset::write_atomic(path, &bytes)
        .map_err(|source| RolloutError::Write { path: path.to_owned(), source })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    #[test]
    fn counters_survive_an_agent_restart() {
        let mut c = Counters::default();
        let t = |episodes, successes| Tally { episodes, successes, collisions: 0, interventions: 0 };
        c.observe(t(5, 4));
        c.observe(t(7, 6));
        c.observe(t(2, 2)); // the agent restarted: a new segment
        assert_eq!(c.total(), t(9, 8));
    }

    #[test]
    fn missing_damaged_and_foreign_state_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/state.json");
        assert_eq!(load(&path).unwrap(), None);
        let mut state = ControllerState::default();
        state.robots.insert(RobotId::new("r1").unwrap(), RobotRecord { seq: 9, ..Default::default() });
        save(&path, &state).unwrap();
        assert_eq!(load(&path).unwrap(), Some(state));
        std::fs::write(&path, b"{\"version\": 1, \"robots\": 3").unwrap();
        assert!(matches!(load(&path), Err(RolloutError::BadState { .. })));
        std::fs::write(&path, b"{\"version\": 99}").unwrap();
        let e = load(&path).unwrap_err().to_string();
        assert!(e.contains("version 99"), "{e}");
    }

    #[test]
    fn the_timeline_is_bounded_and_keeps_its_start() {
        let mut r = Rollout {
            id: RolloutId::new("r1").unwrap(),
            group: "g".into(),
            checkpoint: CheckpointId::from_sha256(&[1; 32]),
            stable_before: None,
            gate: Gate::default(),
            min_episodes: 1,
            stages: vec![],
            robots: vec![],
            current: 0,
            phase: RolloutPhase::Running,
            paused_at_ms: None,
            eval: EvalStatus::Running,
            timeline: vec![],
            started_at_ms: 0,
            ended_at_ms: None,
        };
        for i in 0..MAX_TIMELINE_EVENTS + 10 {
            r.log(i as u64, format!("event {i}"));
        }
        assert_eq!(r.timeline.len(), MAX_TIMELINE_EVENTS);
        assert_eq!(r.timeline[0].text, "event 0");
        assert_eq!(r.timeline.last().unwrap().text, format!("event {}", MAX_TIMELINE_EVENTS + 9));
        r.log(0, "é".repeat(MAX_EVENT_LEN));
        assert!(r.timeline.last().unwrap().text.len() <= MAX_EVENT_LEN);
    }
}
