//! rosbag2 bag folders: `metadata.yaml` says the storage and lists the storage files.
//!
//! Only what the import needs is read (`version`, `storage_identifier`,
//! `relative_file_paths`, `compression_mode`); other keys are ignored. Every listed file must
//! lie inside the folder: a path with `..`, an absolute path, or one that a symlink takes
//! elsewhere is refused, and so is a storage other than `mcap` or `sqlite3` and a compressed
//! bag. Errors name the field.

use std::collections::HashSet;
use std::io::Read;
use std::path::{Component, Path, PathBuf};

use serde::Deserialize;

use super::source::Storage;
use crate::error::{Error, Result};
use crate::limits::ReadLimits;

/// The metadata file of a bag folder.
pub(super) const METADATA: &str = "metadata.yaml";

/// Most storage files in one bag (a day split into 1-minute files is 1440).
pub(super) const MAX_FILES: usize = 65_536;

const FIELD: &str = "rosbag2_bagfile_information";

#[derive(Deserialize)]
struct MetadataFile {
    rosbag2_bagfile_information: Info,
}

#[derive(Deserialize)]
struct Info {
    version: u32,
    storage_identifier: String,
    relative_file_paths: Vec<String>,
    #[serde(default)]
    compression_mode: String,
    #[serde(default)]
    compression_format: String,
}

/// A bag folder's storage and its files, in the order listed.
#[derive(Debug)]
pub(super) struct BagDir {
    /// All files are of this storage.
    pub storage: Storage,
    /// The storage files, inside the folder, each an existing file.
    pub files: Vec<PathBuf>,
}

/// Reads and checks `dir/metadata.yaml` (at most `max_small_record_bytes` of it).
pub(super) fn read(dir: &Path, limits: &ReadLimits) -> Result<BagDir> {
    let meta_path = dir.join(METADATA);
    let bad = |reason: String| Error::Import { path: meta_path.clone(), reason };
    let file = match std::fs::File::open(&meta_path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(Error::Import {
                path: dir.to_path_buf(),
                reason: format!("no {METADATA}: not a rosbag2 bag folder (give the folder that holds {METADATA})"),
            });
        }
        Err(e) => return Err(Error::io("open", &meta_path, e)),
    };
    let limit = limits.max_small_record_bytes;
    let mut text = Vec::new();
    file.take(limit + 1).read_to_end(&mut text).map_err(|e| Error::io("read", &meta_path, e))?;
    if text.len() as u64 > limit {
        let size = std::fs::metadata(&meta_path).map(|m| m.len()).unwrap_or(limit + 1);
        return Err(Error::TooLarge { path: meta_path.clone(), what: "metadata.yaml", size, limit });
    }
    let parsed: MetadataFile = serde_yaml_ng::from_slice(&text).map_err(|e| bad(e.to_string()))?;
    let info = parsed.rosbag2_bagfile_information;
    let storage = match info.storage_identifier.as_str() {
        "mcap" => Storage::Mcap,
        "sqlite3" => Storage::Sqlite3,
        other => {
            return Err(bad(format!(
                "{FIELD}.storage_identifier {other:?} is not supported (mcap or sqlite3; convert the bag with \
                 `ros2 bag convert`)"
            )));
        }
    };
    let mode = info.compression_mode.to_ascii_lowercase();
    if !(mode.is_empty() || mode == "none") {
        return Err(bad(format!(
            "{FIELD}.compression_mode {:?} ({:?}) is not supported: decompress the bag first (`ros2 bag \
             convert`); MCAP storage compresses its chunks by itself, which is read",
            info.compression_mode, info.compression_format
        )));
    }
    let paths = &info.relative_file_paths;
    if paths.is_empty() {
        return Err(bad(format!("{FIELD}.relative_file_paths lists no storage file")));
    }
    if paths.len() > MAX_FILES {
        return Err(bad(format!("{FIELD}.relative_file_paths lists {} files, more than {MAX_FILES}", paths.len())));
    }
    let canon_dir = std::fs::canonicalize(dir).map_err(|e| Error::io("canonicalize", dir, e))?;
    let dir_name = canon_dir.file_name().map(|n| n.to_os_string());
    let mut files = Vec::with_capacity(paths.len());
    let mut seen = HashSet::new();
    for (i, rel) in paths.iter().enumerate() {
        let field = format!("{FIELD}.relative_file_paths[{i}] {rel:?}");
        let mut parts = Vec::new();
        for c in Path::new(rel).components() {
            match c {
                Component::Normal(p) => parts.push(p),
                Component::CurDir => {}
                Component::ParentDir => return Err(bad(format!("{field} leaves the bag folder (`..`)"))),
                Component::RootDir | Component::Prefix(_) => {
                    return Err(bad(format!("{field} is absolute: storage files are named relative to the folder")));
                }
            }
        }
        // Bags of format version 3 and older name the files with the folder in front.
        if info.version < 4 && parts.len() > 1 && dir_name.as_deref() == Some(parts[0]) {
            parts.remove(0);
        }
        if parts.is_empty() {
            return Err(bad(format!("{field} names no file")));
        }
        let path: PathBuf = parts.iter().fold(dir.to_path_buf(), |p, c| p.join(c));
        if !path.is_file() {
            return Err(bad(format!("{field}: {} does not exist or is not a file", path.display())));
        }
        let canon = std::fs::canonicalize(&path).map_err(|e| Error::io("canonicalize", &path, e))?;
        if !canon.starts_with(&canon_dir) {
            return Err(bad(format!("{field} leads outside the bag folder (to {})", canon.display())));
        }
        if !seen.insert(canon) {
            return Err(bad(format!("{field} is listed twice")));
        }
        files.push(path);
    }
    Ok(BagDir { storage, files })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bag(yaml: &str, files: &[&str]) -> (tempfile::TempDir, Result<BagDir>) {
        let dir = tempfile::tempdir().unwrap();
        for f in files {
            std::fs::write(dir.path().join(f), b"x").unwrap();
        }
        std::fs::write(dir.path().join(METADATA), yaml).unwrap();
        let r = read(dir.path(), &ReadLimits::default());
        (dir, r)
    }

    fn yaml(storage: &str, paths: &str) -> String {
        format!("{FIELD}:\n  version: 9\n  storage_identifier: {storage}\n  relative_file_paths: {paths}\n")
    }

    #[test]
    fn files_are_listed_in_order() {
        let (dir, r) = bag(&yaml("sqlite3", "[b_0.db3, ./b_1.db3]"), &["b_0.db3", "b_1.db3"]);
        let d = r.unwrap();
        assert_eq!(d.storage, Storage::Sqlite3);
        assert_eq!(d.files, vec![dir.path().join("b_0.db3"), dir.path().join("b_1.db3")]);
        let (_dir, r) = bag(&yaml("mcap", "[b.mcap]"), &["b.mcap"]);
        assert_eq!(r.unwrap().storage, Storage::Mcap);
    }

    #[test]
    fn old_versions_name_the_folder_first() {
        let dir = tempfile::tempdir().unwrap();
        let bagdir = dir.path().join("run7");
        std::fs::create_dir(&bagdir).unwrap();
        std::fs::write(bagdir.join("run7_0.db3"), b"x").unwrap();
        let text = format!(
            "{FIELD}:\n  version: 3\n  storage_identifier: sqlite3\n  relative_file_paths: [run7/run7_0.db3]\n"
        );
        std::fs::write(bagdir.join(METADATA), text).unwrap();
        assert_eq!(read(&bagdir, &ReadLimits::default()).unwrap().files, vec![bagdir.join("run7_0.db3")]);
    }

    #[test]
    fn bad_metadata_names_the_field() {
        let cases: [(String, &[&str], &str); 9] = [
            (yaml("sqlite3", "['../x.db3']"), &[], "relative_file_paths[0] \"../x.db3\" leaves the bag folder"),
            (yaml("sqlite3", "['/etc/x.db3']"), &[], "is absolute"),
            (yaml("sqlite3", "[a.db3, gone.db3]"), &["a.db3"], "relative_file_paths[1] \"gone.db3\""),
            (yaml("sqlite3", "[a.db3, ./a.db3]"), &["a.db3"], "listed twice"),
            (yaml("sqlite3", "[]"), &[], "lists no storage file"),
            (yaml("rosbag_v2", "[a.bag]"), &["a.bag"], "storage_identifier \"rosbag_v2\" is not supported"),
            (yaml("sqlite3", "5"), &[], "relative_file_paths"),
            (format!("{FIELD}:\n  version: 9\n  relative_file_paths: [a.db3]\n"), &["a.db3"], "storage_identifier"),
            (
                yaml("sqlite3", "[a.db3]\n  compression_mode: FILE\n  compression_format: zstd"),
                &["a.db3"],
                "compression_mode \"FILE\"",
            ),
        ];
        for (text, files, want) in cases {
            let (_dir, r) = bag(&text, files);
            let err = r.unwrap_err().to_string();
            assert!(err.contains(want), "{text}\n-> {err}");
        }
        let (_dir, r) = bag("just: [text", &[]);
        assert!(r.unwrap_err().to_string().contains(METADATA));
    }

    #[test]
    fn no_metadata_and_huge_metadata_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let err = read(dir.path(), &ReadLimits::default()).unwrap_err().to_string();
        assert!(err.contains("no metadata.yaml"), "{err}");
        std::fs::write(dir.path().join(METADATA), vec![b'#'; 2000]).unwrap();
        let small = ReadLimits { max_small_record_bytes: 1000, ..ReadLimits::default() };
        assert!(matches!(read(dir.path(), &small), Err(Error::TooLarge { what: "metadata.yaml", .. })));
    }

    #[cfg(unix)]
    #[test]
    fn symlinks_out_of_the_folder_are_refused() {
        let outside = tempfile::tempdir().unwrap();
        std::fs::write(outside.path().join("x.db3"), b"x").unwrap();
        let dir = tempfile::tempdir().unwrap();
        std::os::unix::fs::symlink(outside.path().join("x.db3"), dir.path().join("x.db3")).unwrap();
        std::fs::write(dir.path().join(METADATA), yaml("sqlite3", "[x.db3]")).unwrap();
        let err = read(dir.path(), &ReadLimits::default()).unwrap_err().to_string();
        assert!(err.contains("leads outside the bag folder"), "{err}");
    }
}
