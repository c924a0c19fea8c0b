//! The episode spool: the robot's durable outbox of recorded episodes.
//!
//! ```text
//! <dir>/.lock                     held (flock) while a Spool has the folder open
//! <dir>/<id>.mcap.partial         an episode being recorded (EpisodeWriter)
//! <dir>/<id>.mcap                 a finished episode ...
//! <dir>/<id>.mcap.json            ... and its sidecar: sha256, size, outcome (written last, atomically)
//! ```
//!
//! An episode is *pending* from the moment its sidecar is durable until the trainer acknowledges
//! exactly its sha256 ([`Spool::ack`]); nothing else ever deletes it. Every point a crash can
//! interrupt is repaired by [`Spool::open`] (see [`scan`]), so a crash loses no recorded tick that
//! reached a closed chunk, and an episode is never offered with a hash its file does not have.
//!
//! Space is accounted as pending bytes plus recordings (each charged at least
//! [`SpoolConfig::reserve_bytes`]); [`Spool::begin`] refuses with [`SpoolError::Full`] when
//! another episode would not fit, and [`Recording::add_step`] when a long episode outgrows the
//! room left.
//!
//! The spool is synchronous (file I/O under a mutex held only for bookkeeping): the control
//! loop calls it directly; the [`crate::upload`] service calls it from tokio's blocking pool.
//!
//! | module | what |
//! |---|---|
//! | [`recording`] | [`Recording`]: begin → add_step → finish; salvage on drop |
//! | [`scan`] | open-time repair, [`OpenReport`] |
//! | `sidecar` | the sidecar file format |
//! | [`error`] | [`SpoolError`] |

pub mod error;
pub mod recording;
pub mod scan;
mod sidecar;

use std::collections::HashMap;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{SystemTime, UNIX_EPOCH};

use navifleet_dataset::{EpisodeMeta, EpisodeWriter, WriterConfig};
use navifleet_protocol::{CheckpointId, EpisodeId, MAX_EPISODE_CHUNK};
use serde::{Deserialize, Serialize};
use tokio::sync::Notify;

pub use error::{Result, SpoolError};
pub use recording::Recording;
pub use scan::OpenReport;

/// Name of the lock file inside the spool folder.
pub const LOCK_FILE: &str = ".lock";
/// Suffix of episode files (`<id>.mcap`).
pub const EPISODE_SUFFIX: &str = ".mcap";

/// How much disk the spool may use.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SpoolConfig {
    /// Most bytes of episodes (pending + recording) kept on the robot. Default 4 GiB.
    pub limit_bytes: u64,
    /// Bytes an episode is assumed to need when it begins (a recording is charged the larger of
    /// this and what it has written). Default 64 MiB (~20 min of 160×120 JPEG at 4 Hz).
    pub reserve_bytes: u64,
}

impl Default for SpoolConfig {
    fn default() -> Self {
        Self { limit_bytes: 4 << 30, reserve_bytes: 64 << 20 }
    }
}

impl SpoolConfig {
    /// Names the first out-of-range field.
    pub fn validate(&self) -> Result<()> {
        if self.limit_bytes == 0 {
            return Err(SpoolError::Config { field: "limit_bytes", reason: "must be > 0".into() });
        }
        if self.reserve_bytes > self.limit_bytes {
            return Err(SpoolError::Config {
                field: "reserve_bytes",
                reason: format!("{} is above limit_bytes {}", self.reserve_bytes, self.limit_bytes),
            });
        }
        Ok(())
    }
}

/// Disk pressure, for the agent's status (`FleetStatus::spool_bytes` / `spool_episodes`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SpoolUsage {
    /// Bytes accounted: pending episodes + recordings (at least their reserve each) + files of
    /// unfinished recordings left for the next open.
    pub bytes: u64,
    /// Episodes not yet acknowledged: pending + recording.
    pub episodes: u32,
}

/// A finished episode waiting for the trainer's acknowledgement (what the uploader offers).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpooledEpisode {
    /// The episode.
    pub episode: EpisodeId,
    /// Its file, `<dir>/<id>.mcap`.
    pub path: PathBuf,
    /// sha256 of the file.
    pub sha256: [u8; 32],
    /// File size in bytes.
    pub size: u64,
    /// The robot reached the goal (false when unknown: recovered episodes).
    pub success: bool,
    /// Operator or expert interventions.
    pub interventions: u32,
    /// The checkpoint that drove.
    pub checkpoint: Option<CheckpointId>,
    /// Salvaged from a cut-off recording (outcome unknown).
    pub recovered: bool,
    /// When it became pending, ms since the Unix epoch (the offer order).
    pub finished_at_ms: u64,
}

/// Bookkeeping behind the mutex.
#[derive(Default)]
struct State {
    /// Oldest first.
    pending: Vec<SpooledEpisode>,
    /// Recording episodes → bytes charged (≥ reserve).
    recording: HashMap<EpisodeId, u64>,
    /// Bytes of unfinished recordings that could not be salvaged in this process.
    orphaned: u64,
}

impl State {
    fn used(&self) -> u64 {
        let pending: u64 = self.pending.iter().map(|p| p.size).sum();
        let recording: u64 = self.recording.values().sum();
        pending.saturating_add(recording).saturating_add(self.orphaned)
    }
}

/// What a [`Spool`] and its [`Recording`]s share.
pub(crate) struct Shared {
    dir: PathBuf,
    config: SpoolConfig,
    state: Mutex<State>,
    /// Woken when an episode becomes pending, so the uploader offers it at once.
    changed: Notify,
    /// Holds the folder's flock for the spool's lifetime.
    _lock: File,
}

impl Shared {
    fn state(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock cannot leave the bookkeeping half-updated (every
        // update is a single insert/remove), so a poisoned lock is still usable.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Charges `episode` (recording) `written` bytes, at least the reserve; refuses growth
    /// that does not fit.
    fn charge(&self, episode: &EpisodeId, written: u64) -> Result<()> {
        let mut s = self.state();
        let old = s.recording.get(episode).copied().unwrap_or(self.config.reserve_bytes);
        let new = written.max(self.config.reserve_bytes);
        if new > old {
            let used = s.used() - old.min(s.used()) + new;
            if used > self.config.limit_bytes {
                return Err(SpoolError::Full { used, limit: self.config.limit_bytes });
            }
        }
        s.recording.insert(episode.clone(), new);
        Ok(())
    }

    /// Ends `episode`'s recording; `spooled` (if any) becomes pending.
    fn promote(&self, episode: &EpisodeId, spooled: Option<SpooledEpisode>) {
        let mut s = self.state();
        s.recording.remove(episode);
        if let Some(spooled) = spooled {
            s.pending.push(spooled);
            drop(s);
            self.changed.notify_one();
        }
    }

    /// Ends `episode`'s recording whose file stays on disk unrepaired until the next open.
    fn orphan(&self, episode: &EpisodeId) {
        let mut s = self.state();
        let charged = s.recording.remove(episode).unwrap_or(0);
        s.orphaned = s.orphaned.saturating_add(charged);
    }
}

/// The episode spool (see the module docs); shared as `Arc<Spool>` by the control loop and the
/// uploader.
pub struct Spool {
    shared: Arc<Shared>,
    report: OpenReport,
}

impl std::fmt::Debug for Spool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Spool").field("dir", &self.shared.dir).field("usage", &self.usage()).finish_non_exhaustive()
    }
}

impl Spool {
    /// Opens (creates) the spool folder, takes its lock, and repairs whatever a crash left
    /// ([`scan`]): cut-off `.partial` recordings are recovered into pending episodes (outcome
    /// unknown → `success = false`, `recovered = true`) so they are uploaded, never lost.
    pub fn open(dir: &Path, config: SpoolConfig) -> Result<Arc<Spool>> {
        config.validate()?;
        std::fs::create_dir_all(dir).map_err(|e| SpoolError::io("create dir", dir, e))?;
        let lock_path = dir.join(LOCK_FILE);
        let lock = navifleet_dataset::try_lock_file(&lock_path)
            .map_err(|e| SpoolError::io("lock", &lock_path, e))?
            .ok_or_else(|| SpoolError::Locked { dir: dir.to_path_buf() })?;
        let (pending, report) = scan::scan(dir)?;
        let state = State { pending, ..State::default() };
        let shared = Arc::new(Shared {
            dir: dir.to_path_buf(),
            config,
            state: Mutex::new(state),
            changed: Notify::new(),
            _lock: lock,
        });
        let spool = Spool { shared, report };
        let usage = spool.usage();
        tracing::info!(dir = %dir.display(), pending = usage.episodes, bytes = usage.bytes, ?report, "episode spool open");
        Ok(Arc::new(spool))
    }

    /// The spool folder.
    pub fn dir(&self) -> &Path {
        &self.shared.dir
    }

    /// The limits in force.
    pub fn config(&self) -> &SpoolConfig {
        &self.shared.config
    }

    /// What [`Spool::open`] found and repaired.
    pub fn open_report(&self) -> OpenReport {
        self.report
    }

    /// Starts recording `meta` (an [`EpisodeWriter`] at `<dir>/<id>.mcap.partial`).
    /// [`SpoolError::Full`] when used + reserve > limit: the caller applies its policy (the
    /// agent keeps driving without recording, counts the skipped episode and reports it).
    /// `meta.episode_id` must be a protocol [`EpisodeId`] (`[A-Za-z0-9_-]{1,64}`, unique:
    /// `<robot>-<unix_ms at start>-<n>`), and `meta.checkpoint_id`, if set, a [`CheckpointId`].
    pub fn begin(&self, meta: EpisodeMeta) -> Result<Recording> {
        let invalid =
            |field, reason: String| SpoolError::InvalidMeta { episode: meta.episode_id.clone(), field, reason };
        let episode = EpisodeId::new(meta.episode_id.as_str()).map_err(|e| invalid("episode_id", e.to_string()))?;
        let checkpoint = match meta.checkpoint_id.as_deref() {
            Some(c) => Some(CheckpointId::new(c).map_err(|e| invalid("checkpoint_id", e.to_string()))?),
            None => None,
        };
        let path = self.shared.dir.join(navifleet_dataset::episode::episode_file_name(episode.as_str()));
        let reserve = self.shared.config.reserve_bytes;
        {
            let mut s = self.shared.state();
            if s.recording.contains_key(&episode) || s.pending.iter().any(|p| p.episode == episode) {
                return Err(SpoolError::Duplicate { episode });
            }
            let used = s.used().saturating_add(reserve);
            if used > self.shared.config.limit_bytes {
                return Err(SpoolError::Full { used, limit: self.shared.config.limit_bytes });
            }
            s.recording.insert(episode.clone(), reserve);
        }
        let writer = match EpisodeWriter::create(&path, meta, WriterConfig::default()) {
            Ok(w) => w,
            Err(e) => {
                self.shared.state().recording.remove(&episode);
                return Err(SpoolError::episode(episode.as_str(), e));
            }
        };
        tracing::debug!(%episode, "recording started");
        Ok(Recording { shared: self.shared.clone(), writer: Some(writer), episode, path, checkpoint, written: 0 })
    }

    /// Bytes and episodes not yet acknowledged (see [`SpoolUsage`]).
    pub fn usage(&self) -> SpoolUsage {
        let s = self.shared.state();
        let episodes = s.pending.len().saturating_add(s.recording.len());
        SpoolUsage { bytes: s.used(), episodes: u32::try_from(episodes).unwrap_or(u32::MAX) }
    }

    /// Finished episodes not yet acknowledged, oldest first (what the uploader offers).
    pub fn pending(&self) -> Vec<SpooledEpisode> {
        self.shared.state().pending.clone()
    }

    /// The pending episode `episode`, if it is one.
    pub fn get(&self, episode: &EpisodeId) -> Option<SpooledEpisode> {
        self.shared.state().pending.iter().find(|p| &p.episode == episode).cloned()
    }

    /// Reads bytes `[offset, offset + len)` of a pending episode's file, cut at its end, for
    /// chunk serving. `len` is at most [`MAX_EPISODE_CHUNK`]; an offset at or past the end (of a
    /// non-empty file) is [`SpoolError::OutOfRange`].
    pub fn read_chunk(&self, episode: &EpisodeId, offset: u64, len: u32) -> Result<Vec<u8>> {
        let p = self.get(episode).ok_or_else(|| SpoolError::NotPending { episode: episode.clone() })?;
        let out_of_range = || SpoolError::OutOfRange { episode: episode.clone(), offset, len, size: p.size };
        if len == 0 || len > MAX_EPISODE_CHUNK || offset >= p.size {
            return Err(out_of_range());
        }
        let n = (p.size - offset).min(u64::from(len));
        // n <= len <= MAX_EPISODE_CHUNK (16 MiB) fits usize.
        let mut buf = vec![0u8; n as usize];
        let file = File::open(&p.path).map_err(|e| SpoolError::io("open", &p.path, e))?;
        file.read_exact_at(&mut buf, offset).map_err(|e| SpoolError::io("read", &p.path, e))?;
        Ok(buf)
    }

    /// The trainer acknowledged `(episode, sha256)`: deletes the file and then its sidecar iff
    /// `episode` is pending with exactly this sha256. `Ok(true)` if deleted; `Ok(false)` (with a
    /// log line) for an unknown episode or another hash, which delete nothing.
    pub fn ack(&self, episode: &EpisodeId, sha256: &[u8; 32]) -> Result<bool> {
        let mut s = self.shared.state();
        let Some(i) = s.pending.iter().position(|p| &p.episode == episode) else {
            tracing::debug!(%episode, "ack for an episode that is not pending (already deleted?)");
            return Ok(false);
        };
        if &s.pending[i].sha256 != sha256 {
            tracing::warn!(
                %episode, acked = %hex::encode(sha256), ours = %hex::encode(s.pending[i].sha256),
                "ack names other content; keeping the episode"
            );
            return Ok(false);
        }
        let p = s.pending.remove(i);
        // The episode file goes first: a crash in between leaves a sidecar alone, which the
        // next open drops; the other order would re-offer an acknowledged episode.
        if let Err(e) = scan::remove(&p.path) {
            s.pending.insert(i, p);
            return Err(e);
        }
        scan::remove(&sidecar::sidecar_path(&p.path))?;
        drop(s);
        sync_dir(&self.shared.dir)?;
        tracing::info!(%episode, bytes = p.size, "episode acknowledged by the trainer; deleted from the spool");
        Ok(true)
    }

    /// Resolves when an episode has become pending since the last call (used by the uploader
    /// to offer new episodes without waiting for its next round).
    pub async fn changed(&self) {
        self.shared.changed.notified().await;
    }
}

/// fsyncs a directory, making renames and removals inside it durable.
pub(crate) fn sync_dir(dir: &Path) -> Result<()> {
    File::open(dir).and_then(|d| d.sync_all()).map_err(|e| SpoolError::io("fsync dir", dir, e))
}

/// Milliseconds since the Unix epoch (0 if the clock is before it).
pub(crate) fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}
