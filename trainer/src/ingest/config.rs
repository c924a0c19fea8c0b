//! [`IngestConfig`]: where ingested episodes go and how hard the ingest pulls.

use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::error::{IngestError, Result};

/// Most chunks one offer may have: bounds the per-transfer bookkeeping (one flag per chunk).
pub const MAX_OFFER_CHUNKS: u64 = 1 << 20;

/// Settings of [`EpisodeIngest`](super::EpisodeIngest) (`[ingest]` in the trainer's config).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IngestConfig {
    /// Ingested episodes: `<dir>/<robot>/<episode>.mcap` (+ its index record). Default
    /// `fleet-episodes`.
    pub dir: PathBuf,
    /// Offers of larger episodes are refused (logged, never acked). Default 2 GiB.
    pub max_episode_bytes: u64,
    /// Chunk queries in flight per episode. Default 4.
    pub chunk_concurrency: usize,
    /// Timeout of one chunk query, ms. Default 10000.
    pub chunk_timeout_ms: u64,
    /// Further queries of a chunk after the first fails, before the transfer pauses (it
    /// resumes on the next offer). Default 2.
    pub chunk_retries: u32,
    /// Pause before a chunk retry, times the attempt number, ms. Default 200.
    pub retry_backoff_ms: u64,
    /// Episodes transferred at once (offers beyond are left for their re-offer). Default 4.
    pub max_concurrent_episodes: usize,
}

impl Default for IngestConfig {
    fn default() -> Self {
        Self {
            dir: PathBuf::from("fleet-episodes"),
            max_episode_bytes: 2 << 30,
            chunk_concurrency: 4,
            chunk_timeout_ms: 10_000,
            chunk_retries: 2,
            retry_backoff_ms: 200,
            max_concurrent_episodes: 4,
        }
    }
}

impl IngestConfig {
    /// Names the first out-of-range field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field, reason: &str| Err(IngestError::Config { field, reason: reason.into() });
        if self.dir.as_os_str().is_empty() {
            return bad("dir", "must not be empty");
        }
        if self.max_episode_bytes == 0 {
            return bad("max_episode_bytes", "must be > 0");
        }
        if self.chunk_concurrency == 0 || self.chunk_concurrency > 64 {
            return bad("chunk_concurrency", "must be 1..=64");
        }
        if self.chunk_timeout_ms == 0 {
            return bad("chunk_timeout_ms", "must be > 0");
        }
        if self.chunk_retries > 100 {
            return bad("chunk_retries", "must be <= 100");
        }
        if self.max_concurrent_episodes == 0 || self.max_concurrent_episodes > 256 {
            return bad("max_concurrent_episodes", "must be 1..=256");
        }
        Ok(())
    }

    /// [`IngestConfig::chunk_timeout_ms`] as a duration.
    pub fn chunk_timeout(&self) -> Duration {
        Duration::from_millis(self.chunk_timeout_ms)
    }

    /// [`IngestConfig::retry_backoff_ms`] as a duration.
    pub fn retry_backoff(&self) -> Duration {
        Duration::from_millis(self.retry_backoff_ms)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bad_fields_are_named() {
        IngestConfig::default().validate().unwrap();
        type Break = fn(&mut IngestConfig);
        let cases: [(&str, Break); 5] = [
            ("dir", |c| c.dir = PathBuf::new()),
            ("max_episode_bytes", |c| c.max_episode_bytes = 0),
            ("chunk_concurrency", |c| c.chunk_concurrency = 0),
            ("chunk_timeout_ms", |c| c.chunk_timeout_ms = 0),
            ("max_concurrent_episodes", |c| c.max_concurrent_episodes = 0),
        ];
        for (field, break_it) in cases {
            let mut c = IngestConfig::default();
            break_it(&mut c);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
    }

    #[test]
    fn toml_with_unknown_fields_is_refused() {
        let c: IngestConfig = toml::from_str("dir = \"x\"\nchunk_retries = 1").unwrap();
        assert_eq!(c.chunk_retries, 1);
        assert_eq!(c.max_concurrent_episodes, IngestConfig::default().max_concurrent_episodes);
        assert!(toml::from_str::<IngestConfig>("chunk_retry = 1").is_err());
    }
}
