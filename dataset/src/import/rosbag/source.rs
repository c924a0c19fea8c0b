//! The bag source: one message stream over a bag's storage files, whatever the storage.
//!
//! A bag is a single `.mcap` file, a single sqlite3 `.db3` file, or a rosbag2 folder
//! (`metadata.yaml` and the storage files it lists, all of one storage). The import sees
//! messages (topic, ROS type name, log time, CDR payload) and, for each, a [`Loc`] to fetch it
//! again later; a folder of several files is one stream, file after file. Each storage is one
//! [`StorageFile`] implementation: [`super::mcap`] and [`super::sqlite`].

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use super::bagdir;
use super::mcap::McapFile;
use super::sqlite::{self, Db3File};
use crate::error::{Error, Result};
use crate::limits::ReadLimits;
use crate::mcapio::MsgLoc;

/// The storage formats a bag can be in (rosbag2's `storage_identifier`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Storage {
    /// `mcap`: rosbag2_storage_mcap, the default from Iron on.
    Mcap,
    /// `sqlite3`: rosbag2_storage_default_plugins, the Humble default (`.db3`).
    Sqlite3,
}

impl Storage {
    /// Opens one storage file of this kind.
    fn open(self, path: &Path, limits: &ReadLimits) -> Result<Box<dyn StorageFile>> {
        Ok(match self {
            Storage::Mcap => Box::new(McapFile::new(path, limits)),
            Storage::Sqlite3 => Box::new(Db3File::open(path, limits)?),
        })
    }
}

/// Where a message is inside its storage file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum At {
    /// An MCAP message (chunk and index, or record offset).
    Mcap(MsgLoc),
    /// A sqlite3 `messages` row id.
    Row(i64),
}

/// Where a message is in the bag: the storage file (index into its file list) and the spot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Loc {
    /// Index of the storage file.
    pub file: u32,
    /// The spot inside it.
    pub at: At,
}

/// One message, as the scan hands it out.
pub(super) struct Message<'a> {
    /// Topic name.
    pub topic: &'a str,
    /// ROS type name as the bag spells it (`sensor_msgs/msg/Image`).
    pub type_name: &'a str,
    /// Log (receive) time in nanoseconds.
    pub log_time: u64,
    /// The CDR payload.
    pub data: &'a [u8],
    /// Where to fetch it again.
    pub loc: Loc,
}

/// Counts every message of the bag (all files, all topics) against `max_messages`.
pub(super) struct MessageCount {
    bag: PathBuf,
    seen: u64,
    max: u64,
}

impl MessageCount {
    /// One more message; an error once there are more than the limit.
    pub fn add(&mut self) -> Result<()> {
        self.seen += 1;
        if self.seen > self.max {
            return Err(Error::Import { path: self.bag.clone(), reason: format!("more than {} messages", self.max) });
        }
        Ok(())
    }
}

/// What is asked of a storage: which message types are wanted.
pub(super) type Wanted<'a> = &'a dyn Fn(&str) -> bool;

/// One storage file of a bag.
pub(super) trait StorageFile {
    /// Calls `on`, in storage order, for each `cdr` message whose type `wanted` accepts; every
    /// message of the file, wanted or not, counts against `count`. `file` goes into the [`Loc`]s.
    fn scan(
        &mut self,
        file: u32,
        wanted: Wanted<'_>,
        count: &mut MessageCount,
        on: &mut dyn FnMut(Message<'_>) -> Result<()>,
    ) -> Result<()>;

    /// The payload of the message at `at` (found by [`StorageFile::scan`]).
    fn fetch(&mut self, at: At) -> Result<&[u8]>;
}

/// A bag: its storage and its files, in order.
pub(super) struct Bag {
    path: PathBuf,
    storage: Storage,
    files: Vec<PathBuf>,
    limits: ReadLimits,
}

impl Bag {
    /// A bag folder (or its `metadata.yaml`), a `.db3` file or an MCAP file. A single file is
    /// sqlite3 storage when it is named `.db3` or starts with SQLite's magic bytes, else MCAP
    /// (whose reader refuses a file that is not one).
    pub fn open(path: &Path, limits: &ReadLimits) -> Result<Bag> {
        // `run1/metadata.yaml` names the folder `run1`.
        let path = match path.parent() {
            Some(dir) if path.file_name().is_some_and(|n| n == bagdir::METADATA) && path.is_file() => {
                if dir.as_os_str().is_empty() { Path::new(".") } else { dir }
            }
            _ => path,
        };
        let meta = std::fs::metadata(path).map_err(|e| Error::io("stat", path, e))?;
        let (storage, files) = if meta.is_dir() {
            let dir = bagdir::read(path, limits)?;
            (dir.storage, dir.files)
        } else {
            let mut head = Vec::with_capacity(sqlite::MAGIC.len());
            File::open(path)
                .and_then(|f| f.take(sqlite::MAGIC.len() as u64).read_to_end(&mut head))
                .map_err(|e| Error::io("read", path, e))?;
            let db3 = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("db3"));
            let storage = if db3 || head == sqlite::MAGIC { Storage::Sqlite3 } else { Storage::Mcap };
            (storage, vec![path.to_path_buf()])
        };
        Ok(Bag { path: path.to_path_buf(), storage, files, limits: limits.clone() })
    }

    /// The bag's name: the folder's name, or the file name without extension.
    pub fn name(&self) -> String {
        let name = if self.path.is_dir() {
            std::fs::canonicalize(&self.path).ok().and_then(|p| p.file_name().map(|n| n.to_os_string()))
        } else {
            self.path.file_stem().map(|n| n.to_os_string())
        };
        name.map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
    }

    /// Every wanted message of every file, file after file (see [`StorageFile::scan`]).
    pub fn scan(&self, wanted: Wanted<'_>, mut on: impl FnMut(Message<'_>) -> Result<()>) -> Result<()> {
        let mut count = MessageCount { bag: self.path.clone(), seen: 0, max: self.limits.max_messages };
        for (k, path) in self.files.iter().enumerate() {
            let mut file = self.storage.open(path, &self.limits)?;
            file.scan(k as u32, wanted, &mut count, &mut on)?;
        }
        Ok(())
    }

    /// Random access to the messages found by [`Bag::scan`].
    pub fn fetcher(&self) -> BagFetcher<'_> {
        BagFetcher { bag: self, open: None }
    }
}

/// Fetches messages by [`Loc`], keeping one storage file open (the import asks in time order,
/// so files are visited one after the other).
pub(super) struct BagFetcher<'a> {
    bag: &'a Bag,
    open: Option<(u32, Box<dyn StorageFile>)>,
}

impl BagFetcher<'_> {
    /// The payload of the message at `loc`.
    pub fn fetch(&mut self, loc: Loc) -> Result<&[u8]> {
        if self.open.as_ref().is_none_or(|(k, _)| *k != loc.file) {
            self.open = None;
            let path = self.bag.files.get(loc.file as usize).ok_or_else(|| Error::Import {
                path: self.bag.path.clone(),
                reason: format!("no storage file #{}", loc.file),
            })?;
            self.open = Some((loc.file, self.bag.storage.open(path, &self.bag.limits)?));
        }
        match self.open.as_mut() {
            Some((_, file)) => file.fetch(loc.at),
            None => Err(Error::Import { path: self.bag.path.clone(), reason: "storage file not open".into() }),
        }
    }
}
