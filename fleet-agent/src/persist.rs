//! The agent's durable memory across restarts: which checkpoint was active (and which previous),
//! the desired seq already acted on, and the last rejection. With it a robot that reboots without
//! network reloads its last active checkpoint from the cache and drives, and a rejected
//! checkpoint is not retried when the desired state's history replays the same seq.
//!
//! One small JSON file (`checkpoints.state_file`), replaced atomically (temp file, fsync, rename,
//! fsync dir): a crash leaves the old or the new state, never a torn one. A file that does not
//! parse is reported and ignored (the agent starts without a checkpoint and waits for the
//! desired state) rather than stopping the robot's agent.

use std::io::Read;
use std::path::Path;

use navifleet_protocol::{CheckpointId, RolloutId};
use serde::{Deserialize, Serialize};

use crate::error::{AgentError, Result};
use crate::slots::{Rejection, Slots};

/// Version of the state file layout.
pub const STATE_VERSION: u32 = 1;
/// Largest state file read (it is a few hundred bytes).
pub const MAX_STATE_BYTES: u64 = 64 << 10;

/// A checkpoint in a slot, as remembered.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PersistedSlot {
    /// The checkpoint.
    pub checkpoint: CheckpointId,
    /// The rollout it came from.
    pub rollout: Option<RolloutId>,
}

/// What survives a restart.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PersistedState {
    /// [`STATE_VERSION`].
    pub version: u32,
    /// The active checkpoint.
    pub active: Option<PersistedSlot>,
    /// The one kept for revert.
    pub previous: Option<PersistedSlot>,
    /// The desired seq acted on.
    pub acted_seq: u64,
    /// The last rejection.
    pub rejected: Option<Rejection>,
}

impl Default for PersistedState {
    fn default() -> Self {
        Self { version: STATE_VERSION, active: None, previous: None, acted_seq: 0, rejected: None }
    }
}

impl PersistedState {
    /// The state of `slots` worth remembering.
    pub fn of<M>(slots: &Slots<M>) -> Self {
        let slot =
            |s: &crate::slots::Slot<M>| PersistedSlot { checkpoint: s.checkpoint.clone(), rollout: s.rollout.clone() };
        Self {
            version: STATE_VERSION,
            active: slots.active().map(slot),
            previous: slots.previous().map(slot),
            acted_seq: slots.acted_seq(),
            rejected: slots.rejected().cloned(),
        }
    }

    /// Reads `path`; `Ok(None)` if it does not exist.
    pub fn load(path: &Path) -> Result<Option<Self>> {
        let file = match std::fs::File::open(path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(AgentError::io("open", path, e)),
        };
        let mut bytes = Vec::new();
        file.take(MAX_STATE_BYTES + 1).read_to_end(&mut bytes).map_err(|e| AgentError::io("read", path, e))?;
        if bytes.len() as u64 > MAX_STATE_BYTES {
            return Err(AgentError::config(
                path.display().to_string(),
                format!("state file is larger than {MAX_STATE_BYTES} bytes"),
            ));
        }
        let state: Self = serde_json::from_slice(&bytes)
            .map_err(|e| AgentError::config(path.display().to_string(), format!("state file does not parse: {e}")))?;
        if state.version != STATE_VERSION {
            return Err(AgentError::config(
                path.display().to_string(),
                format!("state file version {} (this build reads {STATE_VERSION})", state.version),
            ));
        }
        Ok(Some(state))
    }

    /// Replaces `path` atomically (creating its folder).
    pub fn save(&self, path: &Path) -> Result<()> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| AgentError::io("create directory", dir, e))?;
        }
        let json = serde_json::to_vec_pretty(self)
            .map_err(|e| AgentError::config("state", format!("cannot serialise the agent state: {e}")))?;
        navifleet_dataset::write_atomic(path, &json)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slots::{Backoff, Event};
    use navifleet_protocol::{FleetDesired, RobotId, RolloutStage, SwapPolicy};
    use std::time::{Duration, Instant};

    #[test]
    fn round_trips_atomically_and_refuses_garbage() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/state.json");
        assert_eq!(PersistedState::load(&path).unwrap(), None);
        let mut slots = Slots::new(Backoff { initial: Duration::from_secs(1), max: Duration::from_secs(1) });
        let ck = CheckpointId::from_sha256(&[3; 32]);
        let d = FleetDesired {
            robot: RobotId::new("r").unwrap(),
            seq: 9,
            checkpoint: ck.clone(),
            rollout: RolloutId::new("ro").unwrap(),
            stage: RolloutStage::Full,
            swap: SwapPolicy::NextTick,
        };
        let now = Instant::now();
        slots.handle(Event::Desired(d), now);
        slots.handle(Event::Ready { seq: 9, model: () }, now);
        let state = PersistedState::of(&slots);
        assert_eq!(state.active.as_ref().unwrap().checkpoint, ck);
        assert_eq!(state.acted_seq, 9);
        state.save(&path).unwrap();
        assert_eq!(PersistedState::load(&path).unwrap(), Some(state.clone()));
        // No temp file is left beside it.
        let names: Vec<_> =
            std::fs::read_dir(path.parent().unwrap()).unwrap().flatten().map(|e| e.file_name()).collect();
        assert_eq!(names.len(), 1, "{names:?}");
        std::fs::write(&path, b"{\"version\": 1, \"active\": 5}").unwrap();
        assert!(PersistedState::load(&path).unwrap_err().to_string().contains("does not parse"));
        let v2 = serde_json::to_vec(&PersistedState { version: 2, ..state }).unwrap();
        std::fs::write(&path, v2).unwrap();
        assert!(PersistedState::load(&path).unwrap_err().to_string().contains("version 2"));
        std::fs::write(&path, vec![b' '; MAX_STATE_BYTES as usize + 1]).unwrap();
        assert!(PersistedState::load(&path).unwrap_err().to_string().contains("larger"));
    }
}
