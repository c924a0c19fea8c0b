//! Durable file replacement: write a temporary sibling, fsync it, rename it over the target,
//! fsync the folder.
//!
//! A finished episode either exists complete under its final name or not at all, even across
//! power loss; uploaders and the ingest side rely on that.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::{Error, Result};

/// Suffix of an episode that is still being recorded (or was cut off while recording).
pub const PARTIAL_SUFFIX: &str = ".partial";

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// A hidden, unique sibling of `path` to write into before renaming.
pub(crate) fn temp_sibling(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    path.with_file_name(format!(".{name}.tmp-{}-{n}", std::process::id()))
}

/// `path` with [`PARTIAL_SUFFIX`] appended.
pub(crate) fn partial_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(PARTIAL_SUFFIX);
    PathBuf::from(s)
}

/// The final name of a `.partial` file, or `None` if it has no such suffix.
pub(crate) fn strip_partial(path: &Path) -> Option<PathBuf> {
    let s = path.to_str()?;
    s.strip_suffix(PARTIAL_SUFFIX).filter(|s| !s.is_empty()).map(PathBuf::from)
}

/// Flushes file contents and metadata to the device.
pub(crate) fn sync_file(file: &File, path: &Path) -> Result<()> {
    file.sync_all().map_err(|e| Error::io("fsync", path, e))
}

/// Makes a rename or create in `dir` durable.
pub(crate) fn sync_dir(dir: &Path) -> Result<()> {
    let dir = if dir.as_os_str().is_empty() { Path::new(".") } else { dir };
    let f = File::open(dir).map_err(|e| Error::io("open dir", dir, e))?;
    f.sync_all().map_err(|e| Error::io("fsync dir", dir, e))
}

/// Renames a synced temporary file over `target` and syncs the folder.
pub(crate) fn persist(temp: &Path, target: &Path) -> Result<()> {
    std::fs::rename(temp, target).map_err(|e| Error::io("rename", target, e))?;
    sync_dir(target.parent().unwrap_or(Path::new(".")))
}

/// Writes `bytes` to `target` atomically (temp, fsync, rename, fsync dir).
pub fn write_atomic(target: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let temp = temp_sibling(target);
    let result = (|| {
        let mut f = File::create(&temp).map_err(|e| Error::io("create", &temp, e))?;
        f.write_all(bytes).map_err(|e| Error::io("write", &temp, e))?;
        sync_file(&f, &temp)?;
        persist(&temp, target)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&temp);
    }
    result
}

/// Takes an exclusive advisory lock on the file at `path` (created if missing), so one process
/// (and one handle within it) owns a folder at a time: a robot's episode spool, a trainer's
/// ingest folder. `Ok(None)` when someone else holds it; the lock lasts as long as the returned
/// handle.
pub fn try_lock_file(path: &Path) -> std::io::Result<Option<File>> {
    let file = std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(false).open(path)?;
    match file.try_lock() {
        Ok(()) => Ok(Some(file)),
        Err(std::fs::TryLockError::WouldBlock) => Ok(None),
        Err(std::fs::TryLockError::Error(e)) => Err(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partial_names_round_trip() {
        let p = Path::new("/x/ep.mcap");
        let part = partial_path(p);
        assert_eq!(part, Path::new("/x/ep.mcap.partial"));
        assert_eq!(strip_partial(&part).as_deref(), Some(p));
        assert_eq!(strip_partial(p), None);
    }

    #[test]
    fn atomic_write_replaces_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let t = dir.path().join("a.json");
        write_atomic(&t, b"one").unwrap();
        write_atomic(&t, b"two").unwrap();
        assert_eq!(std::fs::read(&t).unwrap(), b"two");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
