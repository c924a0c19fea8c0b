//! File I/O shared by worlds, task specs and configs: bounded reads (a hostile or mistaken file
//! cannot make us allocate more than a fixed limit), format choice by extension, and atomic
//! writes (a crash never leaves a half-written file where a run expects a complete one).

use std::io::Read;
use std::path::{Path, PathBuf};

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::error::{Result, SimError};

/// Largest world / task / config file we read (64 MiB; generated worlds are well under 2 MiB).
pub const MAX_FILE_BYTES: u64 = 64 << 20;

/// Text formats the simulator reads and writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileFormat {
    /// JSON (`.json`), compact and fast for large worlds.
    Json,
    /// TOML (`.toml`), pleasant for hand-edited task specs and configs. TOML integers are
    /// signed 64-bit, so seeds above `i64::MAX` only round-trip through JSON.
    Toml,
}

impl FileFormat {
    /// Picks the format from the file extension; anything but `.toml` is JSON.
    pub fn from_path(path: &Path) -> Self {
        match path.extension().and_then(|e| e.to_str()) {
            Some(e) if e.eq_ignore_ascii_case("toml") => FileFormat::Toml,
            _ => FileFormat::Json,
        }
    }
}

/// Serialises `value` in `format`; `what` names it in errors.
pub(crate) fn to_text<T: Serialize>(value: &T, format: FileFormat, what: &'static str) -> Result<String> {
    match format {
        FileFormat::Json => serde_json::to_string_pretty(value).map_err(|e| SimError::Format {
            format: "json",
            what,
            message: e.to_string(),
        }),
        FileFormat::Toml => {
            toml::to_string(value).map_err(|e| SimError::Format { format: "toml", what, message: e.to_string() })
        }
    }
}

/// Parses `text` in `format` after checking its length against [`MAX_FILE_BYTES`].
pub(crate) fn from_text<T: DeserializeOwned>(text: &str, format: FileFormat, what: &'static str) -> Result<T> {
    if text.len() as u64 > MAX_FILE_BYTES {
        return Err(SimError::FileTooLarge {
            path: PathBuf::from(format!("<{what} text>")),
            size: text.len() as u64,
            limit: MAX_FILE_BYTES,
        });
    }
    match format {
        // serde_json limits nesting depth (128), so deep hostile input cannot overflow the stack.
        FileFormat::Json => {
            serde_json::from_str(text).map_err(|e| SimError::Format { format: "json", what, message: e.to_string() })
        }
        FileFormat::Toml => {
            toml::from_str(text).map_err(|e| SimError::Format { format: "toml", what, message: e.to_string() })
        }
    }
}

/// Reads a UTF-8 file of at most `limit` bytes, without trusting the size the file system reports.
pub(crate) fn read_bounded(path: &Path, limit: u64) -> Result<String> {
    let io = |source| SimError::Io { op: "reading", path: path.to_path_buf(), source };
    let file = std::fs::File::open(path).map_err(io)?;
    let mut buf = Vec::new();
    file.take(limit + 1).read_to_end(&mut buf).map_err(io)?;
    if buf.len() as u64 > limit {
        return Err(SimError::FileTooLarge { path: path.to_path_buf(), size: buf.len() as u64, limit });
    }
    String::from_utf8(buf).map_err(|e| SimError::Format { format: "utf-8", what: "file", message: e.to_string() })
}

/// Writes bytes to `path` through a temporary sibling and a rename.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let io = |op, source| SimError::Io { op, path: path.to_path_buf(), source };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| io("creating directory", e))?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, bytes).map_err(|e| io("writing", e))?;
    std::fs::rename(&tmp, path).map_err(|e| io("renaming", e))
}

/// Loads a typed file, choosing the format by extension.
pub(crate) fn load<T: DeserializeOwned>(path: &Path, what: &'static str) -> Result<T> {
    let text = read_bounded(path, MAX_FILE_BYTES)?;
    from_text(&text, FileFormat::from_path(path), what)
}

/// Saves a typed file atomically, choosing the format by extension.
pub(crate) fn save<T: Serialize>(value: &T, path: &Path, what: &'static str) -> Result<()> {
    let text = to_text(value, FileFormat::from_path(path), what)?;
    write_atomic(path, text.as_bytes())
}
