//! [`LoaderState`]: where an epoch stands, small enough to live in every checkpoint.
//!
//! Batches are emitted strictly in epoch order, so "which samples were used" is one number: the
//! cursor. Together with the seed, the epoch and the catalogue's digest it names the remaining
//! samples exactly; a resumed loader checks the digest before it trusts the cursor.

use serde::{Deserialize, Serialize};

use super::error::{LoaderError, Result};

/// Version of the serialised state; a newer one is refused.
pub const STATE_FORMAT: u32 = 1;

/// The loader's position: saved into checkpoints, given back to resume mid-epoch.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoaderState {
    /// [`STATE_FORMAT`] at save time.
    pub format: u32,
    /// The seed of the order.
    pub seed: u64,
    /// The epoch in progress.
    pub epoch: u64,
    /// Hex sha256 of the epoch's catalogue (empty before the first epoch starts).
    pub catalogue: String,
    /// Samples in the epoch.
    pub samples: u64,
    /// Samples of the epoch already handed to the training loop.
    pub cursor: u64,
}

impl LoaderState {
    /// The state before epoch `epoch` starts.
    pub fn fresh(seed: u64, epoch: u64) -> Self {
        Self { format: STATE_FORMAT, seed, epoch, catalogue: String::new(), samples: 0, cursor: 0 }
    }

    /// True when every sample of the epoch was handed out.
    pub fn epoch_done(&self) -> bool {
        !self.catalogue.is_empty() && self.cursor >= self.samples
    }

    /// Where to go on from: this state, or the start of the next epoch if this one is done.
    pub fn continuation(&self) -> Self {
        if self.epoch_done() { Self::fresh(self.seed, self.epoch + 1) } else { self.clone() }
    }

    /// Checks the fields agree with each other.
    pub fn validate(&self) -> Result<()> {
        if self.format != STATE_FORMAT {
            return Err(LoaderError::BadState(format!("format {} (this build reads {STATE_FORMAT})", self.format)));
        }
        if self.cursor > self.samples {
            return Err(LoaderError::BadState(format!("cursor {} beyond {} samples", self.cursor, self.samples)));
        }
        if !self.catalogue.is_empty() && (self.catalogue.len() != 64 || hex::decode(&self.catalogue).is_err()) {
            return Err(LoaderError::BadState("catalogue is not a hex sha256".into()));
        }
        if self.catalogue.is_empty() && self.cursor != 0 {
            return Err(LoaderError::BadState("a cursor without a catalogue".into()));
        }
        Ok(())
    }

    /// JSON, for the checkpoint directory.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Parses and validates saved JSON.
    pub fn from_json(text: &str) -> Result<Self> {
        let state: Self = serde_json::from_str(text).map_err(|e| LoaderError::BadState(e.to_string()))?;
        state.validate()?;
        Ok(state)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_refuses_nonsense() {
        let s = LoaderState { catalogue: "ab".repeat(32), samples: 10, cursor: 4, ..LoaderState::fresh(3, 2) };
        assert_eq!(LoaderState::from_json(&s.to_json()).unwrap(), s);
        assert_eq!(s.continuation(), s);
        let done = LoaderState { cursor: 10, ..s.clone() };
        assert_eq!(done.continuation(), LoaderState::fresh(3, 3));
        assert!(LoaderState::from_json(&LoaderState { cursor: 11, ..s.clone() }.to_json()).is_err());
        assert!(LoaderState::from_json(&LoaderState { format: 2, ..s.clone() }.to_json()).is_err());
        assert!(LoaderState::from_json(r#"{"format":1}"#).is_err());
    }
}
