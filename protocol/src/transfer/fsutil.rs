//! Small filesystem helpers shared by the key files, the store and the fetcher: every write that
//! must survive a crash goes through one of these.

use std::fs::{self, File, OpenOptions};
use std::io::{Read, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use super::error::{Result, TransferError};

static NEXT_TMP: AtomicU64 = AtomicU64::new(0);

/// A process-unique suffix `<pid>-<n>` for temporary names, so two writers (threads or
/// processes) never share a temporary file and a cleaner can tell whose it is.
pub(crate) fn tmp_suffix() -> String {
    format!("{}-{}", std::process::id(), NEXT_TMP.fetch_add(1, Ordering::Relaxed))
}

/// The pid in a temporary name ending in `-<pid>-<n>`.
pub(crate) fn tmp_owner(name: &str) -> Option<u32> {
    let mut parts = name.rsplitn(3, '-');
    let _n: u64 = parts.next()?.parse().ok()?;
    parts.next()?.parse().ok()
}

/// Whether a temporary file of process `pid` may still be in use. Linux: `/proc/<pid>` exists.
/// Elsewhere (no `/proc`), only our own pid counts as alive.
pub(crate) fn owner_alive(pid: u32) -> bool {
    if pid == std::process::id() {
        return true;
    }
    Path::new("/proc/self").exists() && Path::new("/proc").join(pid.to_string()).exists()
}

/// fsyncs a directory, making renames and creations inside it durable.
pub(crate) fn fsync_dir(dir: &Path) -> Result<()> {
    File::open(dir).and_then(|d| d.sync_all()).map_err(|e| TransferError::io("fsync directory", dir, e))
}

/// The directory holding `path` (`.` for a bare file name).
pub(crate) fn parent_of(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Creates `path` (which must not exist) with `mode`, writes `bytes` and fsyncs the file.
pub(crate) fn write_new(path: &Path, bytes: &[u8], mode: u32) -> Result<()> {
    let mut f = OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(mode)
        .open(path)
        .map_err(|e| TransferError::io("create", path, e))?;
    f.write_all(bytes).map_err(|e| TransferError::io("write", path, e))?;
    f.sync_all().map_err(|e| TransferError::io("fsync", path, e))
}

/// Writes `bytes` to `path` atomically and durably, refusing to replace an existing file: the
/// bytes go to a temporary file in the same directory, which is then hard-linked to `path`
/// (`link` fails if `path` exists, unlike `rename`), and the directory is fsynced. A crash
/// leaves either no `path` or the complete file.
pub(crate) fn write_no_overwrite(path: &Path, bytes: &[u8], mode: u32) -> Result<()> {
    if path.symlink_metadata().is_ok() {
        return Err(TransferError::KeyFileExists { path: path.to_path_buf() });
    }
    let dir = parent_of(path);
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp-{}", tmp_suffix()));
    write_new(&tmp, bytes, mode)?;
    let linked = fs::hard_link(&tmp, path);
    let _ = fs::remove_file(&tmp);
    match linked {
        Ok(()) => fsync_dir(&dir),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
            Err(TransferError::KeyFileExists { path: path.to_path_buf() })
        }
        Err(e) => Err(TransferError::io("link", path, e)),
    }
}

/// Replaces `path` atomically and durably (temporary file + rename + fsync of the directory).
pub(crate) fn replace(path: &Path, bytes: &[u8], mode: u32) -> Result<()> {
    let dir = parent_of(path);
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!("{name}.tmp-{}", tmp_suffix()));
    write_new(&tmp, bytes, mode)?;
    if let Err(e) = fs::rename(&tmp, path) {
        let _ = fs::remove_file(&tmp);
        return Err(TransferError::io("rename", path, e));
    }
    fsync_dir(&dir)
}

/// Reads `path` whole, refusing files longer than `limit` bytes (checked before reading, and
/// again while reading in case the file grows).
pub(crate) fn read_bounded(path: &Path, limit: usize) -> Result<Vec<u8>> {
    let f = File::open(path).map_err(|e| TransferError::io("open", path, e))?;
    let len = f.metadata().map_err(|e| TransferError::io("stat", path, e))?.len();
    let too_large =
        |len: u64| crate::Error::TooLarge { kind: "file", len: usize::try_from(len).unwrap_or(usize::MAX), limit };
    if len > limit as u64 {
        return Err(too_large(len).into());
    }
    let mut out = Vec::with_capacity(len as usize);
    f.take(limit as u64 + 1).read_to_end(&mut out).map_err(|e| TransferError::io("read", path, e))?;
    if out.len() > limit {
        return Err(too_large(out.len() as u64).into());
    }
    Ok(out)
}
