//! Crash-safe file writes and bounded reads.
//!
//! A certificate, a private key or a config that is half-written when the machine loses power
//! must never be what a router loads: [`write_atomic`] writes a temporary file next to the target
//! (created with the final mode, so a key is never readable by others even for an instant),
//! fsyncs it, renames it over the target and fsyncs the folder. [`read_bounded`] refuses files
//! larger than a limit before reading them, so a wrong path (a disk image, `/dev/zero`) is an
//! error rather than an out-of-memory.

use std::fs::{self, File, OpenOptions};
use std::io::{Read, Write};
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

use crate::error::{OpsError, Result};

/// Mode of private keys: owner read/write only.
pub const SECRET_MODE: u32 = 0o600;
/// Mode of certificates and configs: world-readable, owner-writable.
pub const PUBLIC_MODE: u32 = 0o644;

/// Reads `path` if it is at most `limit` bytes; `what` names the file kind in the error.
pub fn read_bounded(path: &Path, limit: u64, what: &'static str) -> Result<Vec<u8>> {
    let file = File::open(path).map_err(|e| OpsError::io("open", path, e))?;
    let size = file.metadata().map_err(|e| OpsError::io("stat", path, e))?.len();
    if size > limit {
        return Err(OpsError::TooLarge { path: path.to_owned(), what, size, limit });
    }
    let mut bytes = Vec::with_capacity(size as usize);
    // `take` also bounds a file that grows between the stat and the read.
    file.take(limit + 1).read_to_end(&mut bytes).map_err(|e| OpsError::io("read", path, e))?;
    if bytes.len() as u64 > limit {
        return Err(OpsError::TooLarge { path: path.to_owned(), what, size: bytes.len() as u64, limit });
    }
    Ok(bytes)
}

/// Like [`read_bounded`], as UTF-8 text.
pub fn read_text(path: &Path, limit: u64, what: &'static str) -> Result<String> {
    let bytes = read_bounded(path, limit, what)?;
    String::from_utf8(bytes).map_err(|_| OpsError::pki(path, format!("{what} is not UTF-8 text")))
}

/// Creates `dir` (and its parents) if missing, with mode `mode` for the folders it creates.
pub fn create_dir(dir: &Path, mode: u32) -> Result<()> {
    if dir.is_dir() {
        return Ok(());
    }
    fs::DirBuilder::new().recursive(true).mode(mode).create(dir).map_err(|e| OpsError::io("create folder", dir, e))
}

fn temp_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Writes `bytes` to `path` atomically with permissions `mode` (see the module docs).
pub fn write_atomic(path: &Path, bytes: &[u8], mode: u32) -> Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let tmp = temp_path(path);
    let result = (|| {
        // A stale temporary from a crashed run is replaced, never appended to.
        let _ = fs::remove_file(&tmp);
        let mut file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(mode)
            .open(&tmp)
            .map_err(|e| OpsError::io("create", &tmp, e))?;
        // The umask may have cleared bits of `mode`; set exactly what was asked.
        file.set_permissions(fs::Permissions::from_mode(mode)).map_err(|e| OpsError::io("chmod", &tmp, e))?;
        file.write_all(bytes).map_err(|e| OpsError::io("write", &tmp, e))?;
        file.sync_all().map_err(|e| OpsError::io("fsync", &tmp, e))?;
        fs::rename(&tmp, path).map_err(|e| OpsError::io("rename into place", path, e))?;
        File::open(dir).and_then(|d| d.sync_all()).map_err(|e| OpsError::io("fsync folder", dir, e))
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// The permission bits of `path` (`0o600`, ...).
pub fn mode_of(path: &Path) -> Result<u32> {
    Ok(fs::metadata(path).map_err(|e| OpsError::io("stat", path, e))?.permissions().mode() & 0o777)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    #[test]
    fn atomic_write_sets_the_mode_and_replaces() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("k.pem");
        write_atomic(&path, b"one", SECRET_MODE).unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"one");
        assert_eq!(mode_of(&path).unwrap(), 0o600);
        write_atomic(&path, b"two", PUBLIC_MODE).unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"two");
        assert_eq!(mode_of(&path).unwrap(), 0o644);
        let left: Vec<_> = fs::read_dir(dir.path()).unwrap().flatten().map(|e| e.file_name()).collect();
        assert_eq!(left.len(), 1, "no temporary left behind: {left:?}");
    }

    #[test]
    fn bounded_read_refuses_large_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big");
        fs::write(&path, vec![b'x'; 100]).unwrap();
        assert_eq!(read_bounded(&path, 100, "test").unwrap().len(), 100);
        assert!(matches!(read_bounded(&path, 99, "test"), Err(OpsError::TooLarge { size: 100, .. })));
        assert!(matches!(read_bounded(&dir.path().join("none"), 10, "test"), Err(OpsError::Io { .. })));
    }
}
