//! [`Recording`]: one episode being recorded into the spool, from [`Spool::begin`] to
//! [`Recording::finish`].
//!
//! The MCAP file is written by the dataset crate's [`EpisodeWriter`] at `<id>.mcap.partial`
//! (chunks closed and fsynced every few ticks). `finish` renames it to `<id>.mcap`, hashes it,
//! writes the sidecar atomically and only then makes the episode pending. A Recording dropped
//! without `finish` (an error path in the control loop) salvages what was recorded at once, as
//! a recovered episode; a crash leaves the `.partial` for the next [`Spool::open`].

use std::path::PathBuf;
use std::sync::Arc;

use navifleet_dataset::{EpisodeStep, EpisodeWriter, Outcome};
use navifleet_protocol::{CheckpointId, EpisodeId};

use super::error::{Result, SpoolError};
use super::scan::{rebuild_sidecar, remove};
use super::sidecar::{self, Sidecar};
use super::{Shared, SpooledEpisode, now_ms};

/// Bytes a tick is assumed to add on top of its JPEG (odometry, command and policy records,
/// MCAP framing): the accounting estimate between begin and finish.
pub const STEP_OVERHEAD_BYTES: u64 = 1024;

/// An episode being recorded (see the module docs). Not `Clone`: one control loop owns it.
pub struct Recording {
    pub(super) shared: Arc<Shared>,
    /// `None` once finished (or salvaged).
    pub(super) writer: Option<EpisodeWriter>,
    pub(super) episode: EpisodeId,
    /// The final file, `<dir>/<id>.mcap`.
    pub(super) path: PathBuf,
    pub(super) checkpoint: Option<CheckpointId>,
    /// Estimated bytes written so far (JPEGs + [`STEP_OVERHEAD_BYTES`] per tick).
    pub(super) written: u64,
}

impl std::fmt::Debug for Recording {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recording")
            .field("episode", &self.episode)
            .field("path", &self.path)
            .field("written", &self.written)
            .finish_non_exhaustive()
    }
}

impl Recording {
    /// The episode being recorded.
    pub fn episode(&self) -> &EpisodeId {
        &self.episode
    }

    /// Ticks recorded so far.
    pub fn frames(&self) -> u64 {
        self.writer.as_ref().map_or(0, EpisodeWriter::frames)
    }

    /// Appends one tick. [`SpoolError::Full`] (the tick is not written) when the episode has
    /// outgrown its reserve and the spool has no room for it: the caller should finish the
    /// episode (it keeps what was recorded) and go on without recording.
    pub fn add_step(&mut self, step: &EpisodeStep) -> Result<()> {
        let grown = self.written.saturating_add(step.jpeg.len() as u64 + STEP_OVERHEAD_BYTES);
        self.shared.charge(&self.episode, grown)?;
        self.written = grown;
        let writer = self.writer.as_mut().ok_or_else(|| SpoolError::NotPending { episode: self.episode.clone() })?;
        writer.add_step(step).map_err(|e| SpoolError::episode(self.episode.as_str(), e))
    }

    /// Adds end-of-episode provenance (`extra.<key>` in the file's metadata; see
    /// [`EpisodeWriter::annotate`]). Ignored once the recording was salvaged.
    pub fn annotate(&mut self, key: impl Into<String>, value: impl Into<String>) {
        if let Some(w) = self.writer.as_mut() {
            w.annotate(key, value);
        }
    }

    /// Finishes the MCAP with `outcome` ([`EpisodeWriter::finish`]), hashes it, writes the
    /// sidecar atomically and makes the episode pending. On failure what was recorded is
    /// salvaged as a recovered episode where possible (and otherwise on the next open).
    pub fn finish(mut self, outcome: Outcome, interventions: u32) -> Result<SpooledEpisode> {
        let Some(writer) = self.writer.take() else {
            return Err(SpoolError::NotPending { episode: self.episode.clone() });
        };
        let result = self.complete(writer, outcome, interventions);
        if let Err(error) = &result {
            tracing::error!(episode = %self.episode, %error, "finishing the episode failed; salvaging it");
            self.salvage(Some((outcome.success, interventions)));
        }
        result
    }

    fn complete(&self, writer: EpisodeWriter, outcome: Outcome, interventions: u32) -> Result<SpooledEpisode> {
        let episode = self.episode.as_str();
        let finished = writer.finish(Some(outcome)).map_err(|e| SpoolError::episode(episode, e))?;
        let sha256 = navifleet_dataset::file_sha256(&finished.path).map_err(|e| SpoolError::episode(episode, e))?;
        let side = Sidecar {
            episode: self.episode.clone(),
            sha256,
            size: finished.bytes,
            success: outcome.success,
            interventions,
            checkpoint: self.checkpoint.clone(),
            recovered: false,
            finished_at_ms: now_ms(),
        };
        sidecar::write(&finished.path, &side)?;
        let spooled = side.to_spooled(finished.path);
        self.shared.promote(&self.episode, Some(spooled.clone()));
        tracing::info!(
            episode = %self.episode, frames = finished.frames, bytes = finished.bytes,
            success = outcome.success, interventions, "episode spooled"
        );
        Ok(spooled)
    }

    /// Turns whatever is on disk into a pending episode (outcome unknown unless `known`), or
    /// leaves it for the next open if that fails too. Always ends the accounting as recording.
    fn salvage(&mut self, known: Option<(bool, u32)>) {
        let partial = navifleet_dataset_partial(&self.path);
        let result = (|| -> Result<Option<SpooledEpisode>> {
            if !self.path.exists() {
                if !partial.exists() {
                    return Ok(None);
                }
                let report =
                    navifleet_dataset::recover(&partial).map_err(|e| SpoolError::episode(self.episode.as_str(), e))?;
                if report.frames == 0 {
                    remove(&report.output)?;
                    return Ok(None);
                }
            }
            let side = rebuild_sidecar(&self.episode, &self.path, known)?;
            Ok(Some(side.to_spooled(self.path.clone())))
        })();
        match result {
            Ok(Some(spooled)) => {
                tracing::warn!(episode = %self.episode, bytes = spooled.size, "salvaged an unfinished episode");
                self.shared.promote(&self.episode, Some(spooled));
            }
            Ok(None) => {
                tracing::info!(episode = %self.episode, "unfinished episode held no complete tick; nothing to keep");
                self.shared.promote(&self.episode, None);
            }
            Err(error) => {
                tracing::error!(
                    episode = %self.episode, %error,
                    "cannot salvage the unfinished episode now; the next Spool::open recovers it"
                );
                self.shared.orphan(&self.episode);
            }
        }
    }
}

impl Drop for Recording {
    fn drop(&mut self) {
        if let Some(writer) = self.writer.take() {
            tracing::warn!(episode = %self.episode, "recording dropped without finish; salvaging what was recorded");
            // Closing the writer lets the mcap library write its footer; recovery then copies
            // every complete tick and marks the file recovered.
            drop(writer);
            self.salvage(None);
        }
    }
}

/// `<path>.partial`, where [`EpisodeWriter`] records `path`.
fn navifleet_dataset_partial(path: &std::path::Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(navifleet_dataset::PARTIAL_SUFFIX);
    PathBuf::from(s)
}
