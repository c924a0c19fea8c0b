//! Bringing a spool folder back to a consistent state when it is opened, whatever point a crash
//! (or power loss) interrupted:
//!
//! | found | meaning | action |
//! |---|---|---|
//! | `<id>.mcap.partial` alone | recording cut off | [`navifleet_dataset::recover`] → `<id>.mcap` (state `recovered`), then as below |
//! | `<id>.mcap.partial` + `<id>.mcap` | crash after recovery persisted, before the partial was removed | remove the partial |
//! | `<id>.mcap` + valid sidecar | finished, waiting for upload | pending |
//! | `<id>.mcap` alone (or a sidecar that disagrees) | crash between finish and sidecar | re-hash, rebuild the sidecar from the file's metadata |
//! | sidecar alone | crash while an ack deleted the episode | drop the sidecar (warning) |
//! | `.<name>.tmp-*` | a temporary of an atomic write that never got renamed | remove |
//!
//! A file that cannot be recovered or read is renamed to `<name>.quarantine` with an error log:
//! kept for a person to look at, never offered, never deleted silently.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

use navifleet_dataset::{EpisodeReader, Frame, PARTIAL_SUFFIX, RecordingState};
use navifleet_protocol::{CheckpointId, EpisodeId};

use super::error::{Result, SpoolError};
use super::sidecar::{self, SIDECAR_SUFFIX, Sidecar};
use super::{EPISODE_SUFFIX, LOCK_FILE, SpooledEpisode, sync_dir};

/// Suffix given to files the spool cannot use.
pub const QUARANTINE_SUFFIX: &str = ".quarantine";
/// Most directory entries one open looks at: bounds what a wrong `--spool /` would list.
const MAX_ENTRIES: usize = 1 << 20;

/// What [`Spool::open`](super::Spool::open) found and repaired.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OpenReport {
    /// Finished, acknowledged-not-yet episodes found with a valid sidecar.
    pub pending: u32,
    /// Cut-off recordings turned into (recovered) pending episodes.
    pub recovered: u32,
    /// Cut-off recordings that held no complete tick and were removed.
    pub empty_removed: u32,
    /// Episode files re-hashed because their sidecar was missing or wrong.
    pub sidecars_rebuilt: u32,
    /// Sidecars whose episode file was gone (removed).
    pub sidecars_dropped: u32,
    /// Files renamed to `*.quarantine` (unrecoverable, unreadable).
    pub quarantined: u32,
    /// Leftover temporaries removed.
    pub temps_removed: u32,
}

/// The folder's entries by role.
#[derive(Default)]
struct Listing {
    partials: BTreeMap<EpisodeId, PathBuf>,
    mcaps: BTreeMap<EpisodeId, PathBuf>,
    sidecars: BTreeMap<EpisodeId, PathBuf>,
}

/// Repairs `dir` (see the module docs) and returns its pending episodes, oldest first.
pub(crate) fn scan(dir: &Path) -> Result<(Vec<SpooledEpisode>, OpenReport)> {
    let mut report = OpenReport::default();
    let mut listing = list(dir, &mut report)?;

    for (episode, partial) in std::mem::take(&mut listing.partials) {
        if listing.mcaps.contains_key(&episode) {
            tracing::info!(%episode, "removing a partial recording whose recovered file already exists");
            remove(&partial)?;
            continue;
        }
        match navifleet_dataset::recover(&partial) {
            Ok(r) if r.frames == 0 => {
                tracing::warn!(%episode, "cut-off recording held no complete tick; removed");
                remove(&r.output)?;
                report.empty_removed += 1;
            }
            Ok(r) => {
                tracing::warn!(
                    %episode, frames = r.frames, dropped_bytes = r.dropped_bytes,
                    "recovered a cut-off recording; it will be uploaded as a recovered episode"
                );
                listing.mcaps.insert(episode, r.output);
                report.recovered += 1;
            }
            Err(error) => {
                tracing::error!(%episode, %error, "cannot recover a cut-off recording");
                quarantine(&partial)?;
                report.quarantined += 1;
            }
        }
    }

    let mut pending = Vec::with_capacity(listing.mcaps.len());
    for (episode, mcap) in std::mem::take(&mut listing.mcaps) {
        let side = listing.sidecars.remove(&episode);
        match side.as_deref().map(|p| check_sidecar(p, &episode, &mcap)) {
            Some(Ok(s)) => {
                pending.push(s.to_spooled(mcap));
                report.pending += 1;
                continue;
            }
            Some(Err(error)) => {
                tracing::warn!(%episode, %error, "sidecar unusable; rebuilding it from the episode file")
            }
            None => tracing::warn!(%episode, "episode file without a sidecar (crash after finish); rebuilding it"),
        }
        match rebuild_sidecar(&episode, &mcap, None) {
            Ok(s) => {
                pending.push(s.to_spooled(mcap));
                report.sidecars_rebuilt += 1;
            }
            Err(error) => {
                tracing::error!(%episode, %error, "episode file unreadable; quarantined");
                quarantine(&mcap)?;
                if let Some(side) = side {
                    remove(&side)?;
                }
                report.quarantined += 1;
            }
        }
    }
    for (episode, side) in listing.sidecars {
        tracing::warn!(%episode, "sidecar without its episode file (crash during an ack); dropped");
        remove(&side)?;
        report.sidecars_dropped += 1;
    }
    sync_dir(dir)?;
    pending.sort_by(|a, b| (a.finished_at_ms, &a.episode).cmp(&(b.finished_at_ms, &b.episode)));
    Ok((pending, report))
}

/// Sorts the folder's entries; removes stale temporaries on the way.
fn list(dir: &Path, report: &mut OpenReport) -> Result<Listing> {
    let mut listing = Listing::default();
    let entries = std::fs::read_dir(dir).map_err(|e| SpoolError::io("read dir", dir, e))?;
    let mut seen = BTreeSet::new();
    for entry in entries {
        let entry = entry.map_err(|e| SpoolError::io("read dir", dir, e))?;
        if seen.len() >= MAX_ENTRIES {
            return Err(SpoolError::Config {
                field: "dir",
                reason: format!("{} holds more than {MAX_ENTRIES} entries; not a spool folder", dir.display()),
            });
        }
        let name = entry.file_name().to_string_lossy().into_owned();
        seen.insert(name.clone());
        let path = entry.path();
        if name == LOCK_FILE || name.ends_with(QUARANTINE_SUFFIX) {
            continue;
        }
        if name.starts_with('.') && name.contains(".tmp-") {
            tracing::info!(file = %path.display(), "removing a leftover temporary file");
            remove(&path)?;
            report.temps_removed += 1;
            continue;
        }
        let (stem, bucket) = if let Some(s) = name.strip_suffix(&format!("{EPISODE_SUFFIX}{PARTIAL_SUFFIX}")) {
            (s, &mut listing.partials)
        } else if let Some(s) = name.strip_suffix(&format!("{EPISODE_SUFFIX}{SIDECAR_SUFFIX}")) {
            (s, &mut listing.sidecars)
        } else if let Some(s) = name.strip_suffix(EPISODE_SUFFIX) {
            (s, &mut listing.mcaps)
        } else {
            tracing::debug!(file = %path.display(), "ignoring a file that is not the spool's");
            continue;
        };
        match EpisodeId::new(stem) {
            Ok(id) => {
                bucket.insert(id, path);
            }
            Err(error) => tracing::warn!(file = %path.display(), %error, "ignoring a file not named by an episode id"),
        }
    }
    Ok(listing)
}

/// Reads the sidecar and checks it still describes `mcap` (id and size).
fn check_sidecar(path: &Path, episode: &EpisodeId, mcap: &Path) -> Result<Sidecar> {
    let s = sidecar::read(path)?;
    let size = std::fs::metadata(mcap).map_err(|e| SpoolError::io("stat", mcap, e))?.len();
    let mismatch = |what: String| SpoolError::io("check sidecar", path, std::io::Error::other(what));
    if &s.episode != episode {
        return Err(mismatch(format!("names episode {} not {episode}", s.episode)));
    }
    if s.size != size {
        return Err(mismatch(format!("says {} bytes, the file has {size}", s.size)));
    }
    Ok(s)
}

/// Builds (and durably writes) the sidecar of `mcap` from the file itself: sha256 and size of
/// the bytes, outcome and checkpoint from its metadata, interventions counted from its policy
/// records. `known` carries what the caller knows better than the file (the agent's outcome and
/// intervention count right after a finish).
pub(crate) fn rebuild_sidecar(episode: &EpisodeId, mcap: &Path, known: Option<(bool, u32)>) -> Result<Sidecar> {
    let reader = EpisodeReader::open(mcap).map_err(|e| SpoolError::episode(episode.as_str(), e))?;
    let meta = reader.meta();
    let recovered = meta.state != RecordingState::Finished;
    let (success, interventions) = known.unwrap_or_else(|| {
        let success = !recovered && meta.outcome.is_some_and(|o| o.success);
        (success, count_interventions(reader.frames()))
    });
    let checkpoint = meta.checkpoint_id.as_deref().and_then(|c| match CheckpointId::new(c) {
        Ok(id) => Some(id),
        Err(error) => {
            tracing::warn!(%episode, %error, "episode metadata names an invalid checkpoint id; offering it without one");
            None
        }
    });
    let sha256 = navifleet_dataset::file_sha256(mcap).map_err(|e| SpoolError::episode(episode.as_str(), e))?;
    let stat = std::fs::metadata(mcap).map_err(|e| SpoolError::io("stat", mcap, e))?;
    let finished_at_ms = stat
        .modified()
        .ok()
        .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
        .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX));
    let side = Sidecar {
        episode: episode.clone(),
        sha256,
        size: stat.len(),
        success,
        interventions,
        checkpoint,
        recovered,
        finished_at_ms,
    };
    sidecar::write(mcap, &side)?;
    Ok(side)
}

/// Operator or expert interventions in `frames`: the number of runs of consecutive ticks whose
/// policy record has `intervention` set (one takeover spanning many ticks counts once).
pub(crate) fn count_interventions(frames: &[Frame]) -> u32 {
    let mut runs = 0u32;
    let mut inside = false;
    for f in frames {
        let on = f.policy.as_ref().is_some_and(|p| p.intervention);
        if on && !inside {
            runs = runs.saturating_add(1);
        }
        inside = on;
    }
    runs
}

/// Renames `path` to `<path>.quarantine` (durably).
fn quarantine(path: &Path) -> Result<()> {
    let mut to = path.as_os_str().to_owned();
    to.push(QUARANTINE_SUFFIX);
    std::fs::rename(path, &to).map_err(|e| SpoolError::io("quarantine", path, e))
}

/// Removes `path`; a file already gone is fine.
pub(crate) fn remove(path: &Path) -> Result<()> {
    match std::fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(SpoolError::io("remove", path, e)),
    }
}

#[cfg(test)]
mod tests {
    use navifleet_dataset::PolicyOutput;

    use super::*;

    fn frame(intervention: Option<bool>) -> Frame {
        Frame {
            policy: intervention.map(|intervention| PolicyOutput { intervention, ..Default::default() }),
            ..Default::default()
        }
    }

    #[test]
    fn interventions_count_takeovers_not_ticks() {
        let f = |v: &[Option<bool>]| v.iter().map(|&i| frame(i)).collect::<Vec<_>>();
        assert_eq!(count_interventions(&f(&[])), 0);
        assert_eq!(count_interventions(&f(&[Some(false), None, Some(false)])), 0);
        assert_eq!(count_interventions(&f(&[Some(true), Some(true), Some(true)])), 1);
        assert_eq!(count_interventions(&f(&[Some(true), Some(false), Some(true), None, Some(true)])), 3);
    }
}
