//! The durable ingest index: which episode (robot, id, sha256) is stored where, with what the
//! agent reported about it.
//!
//! ```text
//! <dir>/.lock                          held (flock) while an ingest runs on the folder
//! <dir>/<robot>/<episode>.mcap         an ingested episode, byte-identical to the robot's file
//! <dir>/<robot>/<episode>.mcap.json    its index record (written atomically, *before* the rename)
//! <dir>/<robot>/<episode>.mcap.partial a transfer in progress
//! ```
//!
//! The index is the set of records; one file per episode makes each update one atomic write,
//! and nothing ever rewrites the whole index. The ingest writes the record first and then
//! renames the verified partial to its final name, so after any crash [`IngestIndex::open`]
//! finds one of: both (ingested), a record alone (crash before the rename: the record is
//! dropped, the episode is fetched again on its next offer), an episode file alone (copied in by
//! hand, or a record lost: re-hashed and its record rebuilt from the file's metadata), or a
//! partial (removed: the transfer restarts on the next offer).
//!
//! Fine-tuning reads the index with [`IngestIndex::load`] (read-only, safe while an ingest runs).

use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

use navifleet_dataset::episode::episode_file_name;
use navifleet_dataset::{EpisodeReader, Frame, PARTIAL_SUFFIX, RecordingState};
use navifleet_protocol::{CheckpointId, EpisodeId, RobotId, ShardId};
use serde::{Deserialize, Serialize};

use super::error::{IngestError, Result};

/// Version of the record format this build writes and reads.
pub const RECORD_VERSION: u32 = 1;
/// Suffix of a record next to its episode file.
pub const RECORD_SUFFIX: &str = ".json";
/// Name of the lock file in the ingest folder.
pub const LOCK_FILE: &str = ".lock";
/// Suffix given to files the ingest cannot use.
pub const QUARANTINE_SUFFIX: &str = ".quarantine";
/// Largest record read (a real one is a few hundred bytes).
const MAX_RECORD_BYTES: u64 = 16 << 10;
/// Most entries looked at per folder: bounds what a wrong `dir` would list.
const MAX_ENTRIES: usize = 1 << 22;

/// One ingested episode: what fine-tuning selects on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IngestedEpisode {
    /// The robot that recorded it.
    pub robot: RobotId,
    /// The episode id (unique per robot).
    pub episode: EpisodeId,
    /// sha256 of the file: verified against the offer, and the content hash a worker serving
    /// this file announces its shard by ([`IngestedEpisode::shard`]).
    pub sha256: [u8; 32],
    /// Where it is stored: `<dir>/<robot>/<episode>.mcap`.
    pub path: PathBuf,
    /// File size in bytes.
    pub size: u64,
    /// The robot reached the goal.
    pub success: bool,
    /// Operator or expert interventions.
    pub interventions: u32,
    /// The checkpoint that drove.
    pub checkpoint: Option<CheckpointId>,
    /// When it was ingested, ms since the Unix epoch.
    pub ingested_at_ms: u64,
}

impl IngestedEpisode {
    /// The shard id a data worker serving this file announces (content-derived).
    pub fn shard(&self) -> ShardId {
        ShardId::from_content_hash(&self.sha256)
    }
}

/// A record's JSON form.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RecordFile {
    version: u32,
    robot: RobotId,
    episode: EpisodeId,
    sha256: String,
    size: u64,
    success: bool,
    interventions: u32,
    checkpoint: Option<CheckpointId>,
    ingested_at_ms: u64,
}

/// The index of an ingest folder, opened (and repaired) for writing.
#[derive(Debug)]
pub struct IngestIndex {
    dir: PathBuf,
    entries: HashMap<(RobotId, EpisodeId), IngestedEpisode>,
    _lock: File,
}

impl IngestIndex {
    /// Every ingested episode under `dir`, oldest first, without modifying anything: records
    /// whose episode file is missing or disagrees in size are skipped with a warning.
    pub fn load(dir: &Path) -> Result<Vec<IngestedEpisode>> {
        let mut out = Vec::new();
        for (robot, rdir) in robot_dirs(dir)? {
            let listing = list(&rdir)?;
            for (episode, record) in &listing.records {
                let Some(mcap) = listing.mcaps.get(episode) else {
                    tracing::debug!(%robot, %episode, "record without its episode file (transfer finishing?)");
                    continue;
                };
                match read_record(record).and_then(|e| check(e, &robot, episode, mcap)) {
                    Ok(e) => out.push(e),
                    Err(error) => tracing::warn!(%robot, %episode, %error, "skipping an unusable index record"),
                }
            }
        }
        out.sort_by(|a, b| (a.ingested_at_ms, &a.robot, &a.episode).cmp(&(b.ingested_at_ms, &b.robot, &b.episode)));
        Ok(out)
    }

    /// Opens `dir` for an ingest: creates it, takes its lock, removes interrupted transfers and
    /// repairs the records (see the module docs).
    pub fn open(dir: &Path) -> Result<IngestIndex> {
        std::fs::create_dir_all(dir).map_err(|e| IngestError::io("create dir", dir, e))?;
        let lock_path = dir.join(LOCK_FILE);
        let lock = navifleet_dataset::try_lock_file(&lock_path)
            .map_err(|e| IngestError::io("lock", &lock_path, e))?
            .ok_or_else(|| IngestError::Locked { dir: dir.to_path_buf() })?;
        let mut entries = HashMap::new();
        for (robot, rdir) in robot_dirs(dir)? {
            let listing = list(&rdir)?;
            for p in listing.stale.iter().chain(&listing.partials) {
                tracing::info!(file = %p.display(), "removing an interrupted transfer or temporary");
                remove(p)?;
            }
            for (episode, record) in &listing.records {
                if !listing.mcaps.contains_key(episode) {
                    tracing::warn!(%robot, %episode, "index record without its episode file (crash before the rename); dropped");
                    remove(record)?;
                }
            }
            for (episode, mcap) in &listing.mcaps {
                let checked = match listing.records.get(episode) {
                    Some(r) => read_record(r).and_then(|e| check(e, &robot, episode, mcap)),
                    None => Err(IngestError::BadRecord { path: record_path(mcap), reason: "missing".into() }),
                };
                let entry = match checked {
                    Ok(e) => e,
                    Err(error) => {
                        tracing::warn!(%robot, %episode, %error, "rebuilding the index record from the episode file");
                        match rebuild(&robot, episode, mcap) {
                            Ok(e) => e,
                            Err(error) => {
                                tracing::error!(%robot, %episode, %error, "episode file unreadable; quarantined");
                                quarantine(mcap)?;
                                if let Some(r) = listing.records.get(episode) {
                                    remove(r)?;
                                }
                                continue;
                            }
                        }
                    }
                };
                entries.insert((robot.clone(), episode.clone()), entry);
            }
            sync_dir(&rdir)?;
        }
        tracing::info!(dir = %dir.display(), episodes = entries.len(), "ingest index open");
        Ok(IngestIndex { dir: dir.to_path_buf(), entries, _lock: lock })
    }

    /// The ingest folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The stored episode `(robot, episode)`, if any.
    pub fn get(&self, robot: &RobotId, episode: &EpisodeId) -> Option<&IngestedEpisode> {
        self.entries.get(&(robot.clone(), episode.clone()))
    }

    /// Episodes in the index.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether the index is empty.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Every entry, oldest first.
    pub fn entries(&self) -> Vec<IngestedEpisode> {
        let mut v: Vec<_> = self.entries.values().cloned().collect();
        v.sort_by(|a, b| (a.ingested_at_ms, &a.robot, &a.episode).cmp(&(b.ingested_at_ms, &b.robot, &b.episode)));
        v
    }

    /// Adds an entry whose file and record are already durable.
    pub(crate) fn insert(&mut self, entry: IngestedEpisode) {
        self.entries.insert((entry.robot.clone(), entry.episode.clone()), entry);
    }
}

/// `<dir>/<robot>/<episode>.mcap`.
pub fn episode_path(dir: &Path, robot: &RobotId, episode: &EpisodeId) -> PathBuf {
    dir.join(robot.as_str()).join(episode_file_name(episode.as_str()))
}

/// The record next to the episode file `mcap`.
pub(crate) fn record_path(mcap: &Path) -> PathBuf {
    let mut s = mcap.as_os_str().to_owned();
    s.push(RECORD_SUFFIX);
    PathBuf::from(s)
}

/// Writes the record of `entry` atomically (temp, fsync, rename, fsync dir).
pub(crate) fn write_record(entry: &IngestedEpisode) -> Result<()> {
    let file = RecordFile {
        version: RECORD_VERSION,
        robot: entry.robot.clone(),
        episode: entry.episode.clone(),
        sha256: hex::encode(entry.sha256),
        size: entry.size,
        success: entry.success,
        interventions: entry.interventions,
        checkpoint: entry.checkpoint.clone(),
        ingested_at_ms: entry.ingested_at_ms,
    };
    let path = record_path(&entry.path);
    let bytes = serde_json::to_vec_pretty(&file)
        .map_err(|e| IngestError::BadRecord { path: path.clone(), reason: e.to_string() })?;
    navifleet_dataset::write_atomic(&path, &bytes)?;
    Ok(())
}

fn read_record(path: &Path) -> Result<RecordFile> {
    let bad = |reason: String| IngestError::BadRecord { path: path.to_path_buf(), reason };
    let f = File::open(path).map_err(|e| IngestError::io("open", path, e))?;
    let mut bytes = Vec::new();
    f.take(MAX_RECORD_BYTES + 1).read_to_end(&mut bytes).map_err(|e| IngestError::io("read", path, e))?;
    if bytes.len() as u64 > MAX_RECORD_BYTES {
        return Err(bad(format!("larger than {MAX_RECORD_BYTES} bytes")));
    }
    let r: RecordFile = serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))?;
    if r.version != RECORD_VERSION {
        return Err(bad(format!("version {} (this build reads {RECORD_VERSION})", r.version)));
    }
    Ok(r)
}

/// Checks a record against its place and file (robot, episode, size) and turns it into an entry.
fn check(r: RecordFile, robot: &RobotId, episode: &EpisodeId, mcap: &Path) -> Result<IngestedEpisode> {
    let bad = |reason: String| IngestError::BadRecord { path: record_path(mcap), reason };
    if &r.robot != robot || &r.episode != episode {
        return Err(bad(format!("names {}/{}, stored as {robot}/{episode}", r.robot, r.episode)));
    }
    let size = std::fs::metadata(mcap).map_err(|e| IngestError::io("stat", mcap, e))?.len();
    if size != r.size {
        return Err(bad(format!("says {} bytes, the file has {size}", r.size)));
    }
    let mut sha256 = [0u8; 32];
    hex::decode_to_slice(&r.sha256, &mut sha256).map_err(|e| bad(format!("sha256: {e}")))?;
    Ok(IngestedEpisode {
        robot: r.robot,
        episode: r.episode,
        sha256,
        path: mcap.to_path_buf(),
        size,
        success: r.success,
        interventions: r.interventions,
        checkpoint: r.checkpoint,
        ingested_at_ms: r.ingested_at_ms,
    })
}

/// A record rebuilt from the episode file alone (hash, metadata, intervention runs, mtime).
fn rebuild(robot: &RobotId, episode: &EpisodeId, mcap: &Path) -> Result<IngestedEpisode> {
    let reader = EpisodeReader::open(mcap).map_err(|e| IngestError::NotAnEpisode {
        robot: robot.clone(),
        episode: episode.clone(),
        source: Box::new(e),
    })?;
    let meta = reader.meta();
    let success = meta.state == RecordingState::Finished && meta.outcome.is_some_and(|o| o.success);
    let checkpoint = meta.checkpoint_id.as_deref().and_then(|c| CheckpointId::new(c).ok());
    let stat = std::fs::metadata(mcap).map_err(|e| IngestError::io("stat", mcap, e))?;
    let ingested_at_ms = stat
        .modified()
        .ok()
        .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
        .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX));
    let entry = IngestedEpisode {
        robot: robot.clone(),
        episode: episode.clone(),
        sha256: navifleet_dataset::file_sha256(mcap)?,
        path: mcap.to_path_buf(),
        size: stat.len(),
        success,
        interventions: count_interventions(reader.frames()),
        checkpoint,
        ingested_at_ms,
    };
    write_record(&entry)?;
    Ok(entry)
}

/// Runs of consecutive ticks flagged as interventions (one takeover counts once), the count the
/// agent reports for an episode.
pub(crate) fn count_interventions(frames: &[Frame]) -> u32 {
    let (mut runs, mut inside) = (0u32, false);
    for f in frames {
        let on = f.policy.as_ref().is_some_and(|p| p.intervention);
        if on && !inside {
            runs = runs.saturating_add(1);
        }
        inside = on;
    }
    runs
}

/// A robot folder's entries by role.
#[derive(Default)]
struct Listing {
    mcaps: HashMap<EpisodeId, PathBuf>,
    records: HashMap<EpisodeId, PathBuf>,
    partials: Vec<PathBuf>,
    stale: Vec<PathBuf>,
}

/// The robot folders under `dir` (names that are not robot ids are skipped).
fn robot_dirs(dir: &Path) -> Result<Vec<(RobotId, PathBuf)>> {
    let mut out = Vec::new();
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(IngestError::io("read dir", dir, e)),
    };
    for entry in entries {
        let entry = entry.map_err(|e| IngestError::io("read dir", dir, e))?;
        if out.len() >= MAX_ENTRIES {
            return Err(IngestError::Config {
                field: "dir",
                reason: format!("{} holds too many entries", dir.display()),
            });
        }
        let kind = entry.file_type().map_err(|e| IngestError::io("stat", entry.path(), e))?;
        if !kind.is_dir() {
            continue;
        }
        let name = entry.file_name().to_string_lossy().into_owned();
        match RobotId::new(name.as_str()) {
            Ok(robot) => out.push((robot, entry.path())),
            Err(_) => tracing::debug!(folder = %entry.path().display(), "ignoring a folder not named by a robot id"),
        }
    }
    out.sort();
    Ok(out)
}

fn list(dir: &Path) -> Result<Listing> {
    let mut l = Listing::default();
    let entries = std::fs::read_dir(dir).map_err(|e| IngestError::io("read dir", dir, e))?;
    let mut n = 0usize;
    let mcap_ext = format!(".{}", navifleet_dataset::EPISODE_EXTENSION);
    for entry in entries {
        let entry = entry.map_err(|e| IngestError::io("read dir", dir, e))?;
        n += 1;
        if n > MAX_ENTRIES {
            return Err(IngestError::Config {
                field: "dir",
                reason: format!("{} holds too many entries", dir.display()),
            });
        }
        let name = entry.file_name().to_string_lossy().into_owned();
        let path = entry.path();
        if name.ends_with(QUARANTINE_SUFFIX) {
            continue;
        }
        if name.starts_with('.') && name.contains(".tmp-") {
            l.stale.push(path);
        } else if name.ends_with(&format!("{mcap_ext}{PARTIAL_SUFFIX}")) {
            l.partials.push(path);
        } else if let Some(stem) = name.strip_suffix(&format!("{mcap_ext}{RECORD_SUFFIX}")) {
            if let Ok(id) = EpisodeId::new(stem) {
                l.records.insert(id, path);
            }
        } else if let Some(stem) = name.strip_suffix(&mcap_ext) {
            match EpisodeId::new(stem) {
                Ok(id) => {
                    l.mcaps.insert(id, path);
                }
                Err(_) => {
                    tracing::debug!(file = %path.display(), "ignoring an episode file not named by an episode id")
                }
            }
        }
    }
    Ok(l)
}

/// Removes `path`; a file already gone is fine.
pub(crate) fn remove(path: &Path) -> Result<()> {
    match std::fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(IngestError::io("remove", path, e)),
    }
}

fn quarantine(path: &Path) -> Result<()> {
    let mut to = path.as_os_str().to_owned();
    to.push(QUARANTINE_SUFFIX);
    std::fs::rename(path, &to).map_err(|e| IngestError::io("quarantine", path, e))
}

/// fsyncs a directory, making renames, creations and removals inside it durable.
pub(crate) fn sync_dir(dir: &Path) -> Result<()> {
    File::open(dir).and_then(|d| d.sync_all()).map_err(|e| IngestError::io("fsync dir", dir, e))
}

#[cfg(test)]
mod tests {
    use navifleet_dataset::PolicyOutput;

    use super::*;

    #[test]
    fn interventions_are_runs() {
        let f = |on: &[bool]| -> Vec<Frame> {
            on.iter()
                .map(|&i| Frame {
                    policy: Some(PolicyOutput { intervention: i, ..Default::default() }),
                    ..Default::default()
                })
                .collect()
        };
        assert_eq!(count_interventions(&f(&[false, true, true, false, true])), 2);
        assert_eq!(count_interventions(&f(&[])), 0);
    }

    #[test]
    fn a_record_round_trips_and_is_checked_against_its_file() {
        let dir = tempfile::tempdir().unwrap();
        let (robot, episode) = (RobotId::new("r1").unwrap(), EpisodeId::new("r1-1-0").unwrap());
        let path = episode_path(dir.path(), &robot, &episode);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, b"12345").unwrap();
        let entry = IngestedEpisode {
            robot: robot.clone(),
            episode: episode.clone(),
            sha256: [3; 32],
            path: path.clone(),
            size: 5,
            success: true,
            interventions: 1,
            checkpoint: Some(CheckpointId::from_sha256(&[9; 32])),
            ingested_at_ms: 42,
        };
        write_record(&entry).unwrap();
        let r = read_record(&record_path(&path)).unwrap();
        assert_eq!(check(r, &robot, &episode, &path).unwrap(), entry);
        assert_eq!(IngestIndex::load(dir.path()).unwrap(), vec![entry.clone()]);
        std::fs::write(&path, b"123456").unwrap();
        let r = read_record(&record_path(&path)).unwrap();
        assert!(check(r, &robot, &episode, &path).is_err(), "size mismatch must be noticed");
        assert!(IngestIndex::load(dir.path()).unwrap().is_empty());
        let other = RobotId::new("r2").unwrap();
        let r = read_record(&record_path(&path)).unwrap();
        assert!(check(r, &other, &episode, &path).is_err(), "robot mismatch must be noticed");
    }

    #[test]
    fn open_is_exclusive() {
        let dir = tempfile::tempdir().unwrap();
        let first = IngestIndex::open(dir.path()).unwrap();
        assert!(matches!(IngestIndex::open(dir.path()), Err(IngestError::Locked { .. })));
        drop(first);
        IngestIndex::open(dir.path()).unwrap();
    }
}
