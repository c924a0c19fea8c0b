//! MCAP storage (`storage_identifier: mcap`, or a bare `.mcap` bag): the crate's bounded MCAP
//! scan and [`Fetcher`] behind [`StorageFile`].

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::source::{At, Loc, Message, MessageCount, StorageFile, Wanted};
use crate::error::{Error, Result};
use crate::limits::ReadLimits;
use crate::mcapio::{self, Fetcher, Item};

/// One MCAP storage file; opened by the scan and, lazily, by the fetcher.
pub(super) struct McapFile {
    path: PathBuf,
    limits: ReadLimits,
    fetcher: Fetcher,
}

impl McapFile {
    /// Nothing is read until [`StorageFile::scan`] or [`StorageFile::fetch`].
    pub fn new(path: &Path, limits: &ReadLimits) -> Self {
        McapFile { path: path.to_path_buf(), limits: limits.clone(), fetcher: Fetcher::new(path, limits) }
    }
}

impl StorageFile for McapFile {
    fn scan(
        &mut self,
        file: u32,
        wanted: Wanted<'_>,
        count: &mut MessageCount,
        on: &mut dyn FnMut(Message<'_>) -> Result<()>,
    ) -> Result<()> {
        let path = &self.path;
        let max = self.limits.max_channels;
        let too_many = |what: &str| Error::Import { path: path.clone(), reason: format!("more than {max} {what}") };
        let mut schemas: HashMap<u16, String> = HashMap::new();
        // Every channel id seen (for the cap), and the wanted cdr ones: id -> (topic, type).
        let mut seen: HashMap<u16, Option<(String, String)>> = HashMap::new();
        let end = mcapio::scan(path, &self.limits, |item| {
            match item {
                Item::Schema(s) => {
                    if schemas.len() >= max && !schemas.contains_key(&s.id) {
                        return Err(too_many("schemas"));
                    }
                    schemas.insert(s.id, s.name.clone());
                }
                Item::Channel(c) => {
                    if seen.len() >= max && !seen.contains_key(&c.id) {
                        return Err(too_many("channels"));
                    }
                    let schema = schemas.get(&c.schema_id).cloned().unwrap_or_default();
                    let use_it = c.message_encoding == "cdr" && wanted(&schema);
                    seen.insert(c.id, use_it.then(|| (c.topic.clone(), schema)));
                }
                Item::Message { loc, head, data } => {
                    count.add()?;
                    if let Some(Some((topic, type_name))) = seen.get(&head.channel_id) {
                        let loc = Loc { file, at: At::Mcap(loc) };
                        on(Message { topic, type_name, log_time: head.log_time, data, loc })?;
                    }
                }
                _ => {}
            }
            Ok(())
        })?;
        // A bag cut off mid-recording is still worth importing up to its last complete chunk;
        // corruption elsewhere is not silently skipped.
        if let Some(stop) = &end.stop
            && !matches!(stop.kind, mcapio::scan::StopKind::Truncated)
        {
            end.require_complete(path)?;
        }
        Ok(())
    }

    fn fetch(&mut self, at: At) -> Result<&[u8]> {
        match at {
            At::Mcap(loc) => self.fetcher.fetch(loc),
            At::Row(_) => {
                Err(Error::Import { path: self.path.clone(), reason: "a sqlite3 row in an MCAP file".into() })
            }
        }
    }
}
