//! Finding episode files under data directories and hashing them: what a data worker serves as
//! shards and what an in-process loader reads must be the same list with the same content
//! hashes, so both get it from here.

use std::io::Read;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
use crate::fsutil::PARTIAL_SUFFIX;

/// Extension of a finished episode file.
pub const EPISODE_EXTENSION: &str = "mcap";
/// Most files one scan accepts: bounds the listing a mistaken `--data /` would build.
pub const MAX_EPISODE_FILES: usize = 1 << 20;
/// Deepest folder nesting a scan follows.
const MAX_DEPTH: usize = 32;

/// What a scan of data directories found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct EpisodeFiles {
    /// Finished episodes (`*.mcap`), sorted by path.
    pub episodes: Vec<PathBuf>,
    /// Cut-off recordings (`*.mcap.partial`) left out: run `recover` on them to use them.
    pub partial: Vec<PathBuf>,
}

/// Every episode file under `dirs` (recursively; symlinked folders are not followed, so a link
/// loop cannot make the scan run forever). A `dir` that is itself a file is taken as is.
pub fn find_episodes(dirs: &[PathBuf]) -> Result<EpisodeFiles> {
    let mut found = EpisodeFiles::default();
    for dir in dirs {
        let meta = std::fs::metadata(dir).map_err(|e| Error::io("stat", dir, e))?;
        if meta.is_file() {
            found.episodes.push(dir.clone());
        } else {
            walk(dir, 0, &mut found)?;
        }
    }
    found.episodes.sort();
    found.episodes.dedup();
    found.partial.sort();
    Ok(found)
}

fn walk(dir: &Path, depth: usize, found: &mut EpisodeFiles) -> Result<()> {
    if depth > MAX_DEPTH {
        return Err(Error::config("find_episodes", "dirs", format!("{} is nested too deep", dir.display())));
    }
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io("read dir", dir, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| Error::io("read dir", dir, e))?;
        let path = entry.path();
        let kind = entry.file_type().map_err(|e| Error::io("stat", &path, e))?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if kind.is_dir() {
            walk(&path, depth + 1, found)?;
        } else if name.ends_with(&format!(".{EPISODE_EXTENSION}{PARTIAL_SUFFIX}")) {
            found.partial.push(path);
        } else if path.extension().is_some_and(|x| x == EPISODE_EXTENSION)
            && (kind.is_file() || kind.is_symlink() && path.is_file())
        {
            if found.episodes.len() >= MAX_EPISODE_FILES {
                return Err(Error::config(
                    "find_episodes",
                    "dirs",
                    format!("more than {MAX_EPISODE_FILES} episode files; point at a smaller folder"),
                ));
            }
            found.episodes.push(path);
        }
    }
    Ok(())
}

/// sha256 of a file's bytes, streamed (episode files can be large).
pub fn file_sha256(path: &Path) -> Result<[u8; 32]> {
    let mut file = std::fs::File::open(path).map_err(|e| Error::io("open", path, e))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = file.read(&mut buf).map_err(|e| Error::io("read", path, e))?;
        if n == 0 {
            return Ok(hasher.finalize().into());
        }
        hasher.update(&buf[..n]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_episodes_recursively_and_sets_partials_aside() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("a/b");
        std::fs::create_dir_all(&sub).unwrap();
        for p in ["x.mcap", "a/y.mcap", "a/b/z.mcap", "a/b/cut.mcap.partial", "notes.txt"] {
            std::fs::write(dir.path().join(p), p).unwrap();
        }
        let found = find_episodes(&[dir.path().to_path_buf()]).unwrap();
        let rel: Vec<_> = found.episodes.iter().map(|p| p.strip_prefix(dir.path()).unwrap().to_owned()).collect();
        assert_eq!(rel, [PathBuf::from("a/b/z.mcap"), "a/y.mcap".into(), "x.mcap".into()]);
        assert_eq!(found.partial, [dir.path().join("a/b/cut.mcap.partial")]);
        assert!(find_episodes(&[dir.path().join("missing")]).is_err());
    }

    #[test]
    fn hashes_match_sha256() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("e.mcap");
        std::fs::write(&p, b"abc").unwrap();
        let h = file_sha256(&p).unwrap();
        assert_eq!(h[..4], [0xba, 0x78, 0x16, 0xbf]);
    }
}
