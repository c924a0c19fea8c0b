//! [`LoaderConfig`]: every knob of the distributed loader, with defaults that work on one machine.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::error::{LoaderError, Result};

/// Loader settings (`[loader]` in the trainer config). Unknown fields are refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoaderConfig {
    /// Seed of the epoch order and of every sample's random choices. Default 0.
    pub seed: u64,
    /// Samples per batch. Default 32.
    pub batch_size: usize,
    /// Emit the epoch's last, smaller batch. Default true (every sample is used).
    pub keep_last: bool,
    /// Samples per shuffle block (see [`super::order`]). Default 4096.
    pub shuffle_block: usize,
    /// Positions of the order that may be leased or buffered at once: bounds the reorder
    /// buffer, and with it the trainer's memory. Default 512; at least `batch_size`.
    pub window: usize,
    /// Most samples a worker may have leased and not yet delivered. Default 128.
    pub worker_outstanding: usize,
    /// Flow-control credit: how many samples beyond those received a worker may send.
    /// Default 64.
    pub worker_credit: usize,
    /// Most samples per `SampleBatch` message. Default 16.
    pub max_batch_samples: u32,
    /// Batches assembled ahead of the training loop. Default 4.
    pub prefetch_batches: usize,
    /// A lease that delivers nothing for this long is revoked and leased again. Default 10000.
    pub lease_timeout_ms: u64,
    /// A worker that sends no heartbeat for this long is treated as stalled: its leases go
    /// elsewhere until it beats again. Default 1500 (heartbeats come every 250 ms).
    pub stall_timeout_ms: u64,
    /// How long a needed shard may have no live worker before the epoch fails with
    /// [`LoaderError::ShardsUnreachable`]. Default 30000.
    pub unreachable_timeout_ms: u64,
    /// An epoch starts once the catalogue has not changed for this long. Default 1500.
    pub catalogue_settle_ms: u64,
    /// ... and at least this many workers are live. Default 1.
    pub min_workers: usize,
    /// Longest wait for the catalogue to settle before the epoch start fails. Default 60000.
    pub catalogue_timeout_ms: u64,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            batch_size: 32,
            keep_last: true,
            shuffle_block: 4096,
            window: 512,
            worker_outstanding: 128,
            worker_credit: 64,
            max_batch_samples: 16,
            prefetch_batches: 4,
            lease_timeout_ms: 10_000,
            stall_timeout_ms: 1500,
            unreachable_timeout_ms: 30_000,
            catalogue_settle_ms: 1500,
            min_workers: 1,
            catalogue_timeout_ms: 60_000,
        }
    }
}

impl LoaderConfig {
    /// Names the first bad field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: String| Err(LoaderError::Config { field, reason });
        if self.batch_size == 0 || self.batch_size > 1 << 16 {
            return bad("batch_size", format!("is {}, must be 1..=65536", self.batch_size));
        }
        if self.window < self.batch_size || self.window > 1 << 20 {
            return bad("window", format!("is {}, must be batch_size..=1048576", self.window));
        }
        for (field, v) in [
            ("shuffle_block", self.shuffle_block),
            ("worker_outstanding", self.worker_outstanding),
            ("worker_credit", self.worker_credit),
            ("prefetch_batches", self.prefetch_batches),
        ] {
            if v == 0 {
                return bad(field, "must be >= 1".into());
            }
        }
        if self.max_batch_samples == 0 {
            return bad("max_batch_samples", "must be >= 1".into());
        }
        for (field, v) in [
            ("lease_timeout_ms", self.lease_timeout_ms),
            ("stall_timeout_ms", self.stall_timeout_ms),
            ("unreachable_timeout_ms", self.unreachable_timeout_ms),
            ("catalogue_timeout_ms", self.catalogue_timeout_ms),
        ] {
            if v < 100 {
                return bad(field, format!("is {v}, must be >= 100"));
            }
        }
        Ok(())
    }

    pub(crate) fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bad_fields_are_named() {
        LoaderConfig::default().validate().unwrap();
        let field = |c: LoaderConfig| match c.validate().unwrap_err() {
            LoaderError::Config { field, .. } => field,
            other => panic!("{other}"),
        };
        let d = LoaderConfig::default;
        assert_eq!(field(LoaderConfig { batch_size: 0, ..d() }), "batch_size");
        assert_eq!(field(LoaderConfig { window: 8, ..d() }), "window");
        assert_eq!(field(LoaderConfig { worker_credit: 0, ..d() }), "worker_credit");
        assert_eq!(field(LoaderConfig { stall_timeout_ms: 5, ..d() }), "stall_timeout_ms");
        let from_toml: LoaderConfig = serde_json::from_str(r#"{"batch_size": 8, "window": 64}"#).unwrap();
        assert_eq!(from_toml.batch_size, 8);
        assert!(serde_json::from_str::<LoaderConfig>(r#"{"batchsize": 8}"#).is_err());
    }
}
