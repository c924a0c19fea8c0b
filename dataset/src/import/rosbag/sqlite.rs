//! sqlite3 storage (`storage_identifier: sqlite3`, `.db3` files, the ROS 2 Humble default).
//!
//! rosbag2 keeps topics in `topics(id, name, type, serialization_format, …)` and messages in
//! `messages(id, topic_id, timestamp, data)`, `timestamp` being the log time in nanoseconds
//! and `data` the CDR payload. The file is opened read-only, so a bag is never modified, and
//! nothing a file declares is trusted: the header's page count is checked against the file's
//! size (a cut-off copy is refused by name), and every text or blob's size is asked of SQL
//! (`octet_length`, which does not load the value) before the value is read.

use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use rusqlite::types::ValueRef;
use rusqlite::{Connection, OpenFlags, Statement, limits::Limit};

use super::source::{At, Loc, Message, MessageCount, StorageFile, Wanted};
use crate::error::{Error, Result};
use crate::limits::ReadLimits;

/// The first 16 bytes of every SQLite 3 database file.
pub(super) const MAGIC: &[u8; 16] = b"SQLite format 3\0";

/// One payload by rowid (rosbag2's `id INTEGER PRIMARY KEY` is the rowid; going by rowid keeps
/// each lookup a b-tree search even in a file whose `id` is not the key), its size checked
/// before it is loaded.
const FETCH: &str = "SELECT octet_length(data), CASE WHEN octet_length(data) <= ?2 THEN data END \
                     FROM messages WHERE rowid = ?1";

/// One `.db3` file, open read-only.
pub(super) struct Db3File {
    path: PathBuf,
    conn: Connection,
    limits: ReadLimits,
    buf: Vec<u8>,
}

impl Db3File {
    /// Checks the header, opens the database read-only and checks that it has rosbag2's tables.
    pub fn open(path: &Path, limits: &ReadLimits) -> Result<Self> {
        check_header(path)?;
        let sql = |e: rusqlite::Error| sql_error(path, e);
        let flags = OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let conn = Connection::open_with_flags(path, flags).map_err(sql)?;
        // A second guard behind the octet_length checks: SQLite itself refuses any much longer
        // value (the slack is for a row's few other columns).
        let longest = limits.max_message_bytes.max(limits.max_small_record_bytes).saturating_add(1 << 16);
        conn.set_limit(Limit::SQLITE_LIMIT_LENGTH, i32::try_from(longest).unwrap_or(i32::MAX)).map_err(sql)?;
        // More checks of each b-tree page read, and no functions with side effects from the schema.
        conn.execute_batch("PRAGMA cell_size_check = ON; PRAGMA trusted_schema = OFF;").map_err(sql)?;
        // Tables, not views: `SELECT … FROM messages` reads what the file stores, nothing it computes.
        for table in ["topics", "messages"] {
            let n: i64 = conn
                .query_row("SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = ?1", [table], |r| {
                    r.get(0)
                })
                .map_err(sql)?;
            if n == 0 {
                return Err(bad(path, format!("no `{table}` table: not a rosbag2 sqlite3 bag")));
            }
        }
        Ok(Db3File { path: path.to_path_buf(), conn, limits: limits.clone(), buf: Vec::new() })
    }

    /// The wanted `cdr` topics: id -> (name, type).
    fn topics(&self, wanted: Wanted<'_>) -> Result<HashMap<i64, (String, String)>> {
        let sql = |e: rusqlite::Error| sql_error(&self.path, e);
        let (n, longest): (i64, Option<i64>) = self
            .conn
            .query_row(
                "SELECT count(*), max(max(octet_length(name), octet_length(type), \
                 octet_length(serialization_format))) FROM topics",
                [],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .map_err(sql)?;
        if n as u64 > self.limits.max_channels as u64 {
            return Err(bad(&self.path, format!("{n} topics, more than the limit of {}", self.limits.max_channels)));
        }
        let longest = longest.unwrap_or(0).max(0) as u64;
        if longest > self.limits.max_small_record_bytes {
            let limit = self.limits.max_small_record_bytes;
            return Err(Error::TooLarge { path: self.path.clone(), what: "topic name or type", size: longest, limit });
        }
        let mut stmt = self.conn.prepare("SELECT id, name, type, serialization_format FROM topics").map_err(sql)?;
        let mut rows = stmt.query([]).map_err(sql)?;
        let mut topics = HashMap::new();
        while let Some(row) = rows.next().map_err(sql)? {
            let (id, name, type_name, format): (i64, String, String, String) = (
                row.get(0).map_err(sql)?,
                row.get(1).map_err(sql)?,
                row.get(2).map_err(sql)?,
                row.get(3).map_err(sql)?,
            );
            if format == "cdr" && wanted(&type_name) {
                topics.insert(id, (name, type_name));
            }
        }
        Ok(topics)
    }
}

impl StorageFile for Db3File {
    fn scan(
        &mut self,
        file: u32,
        wanted: Wanted<'_>,
        count: &mut MessageCount,
        on: &mut dyn FnMut(Message<'_>) -> Result<()>,
    ) -> Result<()> {
        let topics = self.topics(wanted)?;
        let path = &self.path;
        let sql = |e: rusqlite::Error| sql_error(path, e);
        // No ORDER BY: the import sorts by time, and SQLite need not build a sort of its own.
        let mut all = self.conn.prepare("SELECT rowid, topic_id, timestamp FROM messages").map_err(sql)?;
        let mut one = self.conn.prepare(FETCH).map_err(sql)?;
        let mut rows = all.query([]).map_err(sql)?;
        while let Some(row) = rows.next().map_err(sql)? {
            count.add()?;
            let topic_id: i64 = row.get(1).map_err(sql)?;
            let Some((topic, type_name)) = topics.get(&topic_id) else { continue };
            let (id, timestamp): (i64, i64) = (row.get(0).map_err(sql)?, row.get(2).map_err(sql)?);
            let log_time = u64::try_from(timestamp)
                .map_err(|_| bad(path, format!("messages row {id}: timestamp {timestamp} is negative")))?;
            load(&mut one, path, id, self.limits.max_message_bytes, &mut self.buf)?;
            let loc = Loc { file, at: At::Row(id) };
            on(Message { topic, type_name, log_time, data: &self.buf, loc })?;
        }
        Ok(())
    }

    fn fetch(&mut self, at: At) -> Result<&[u8]> {
        let At::Row(id) = at else {
            return Err(bad(&self.path, "an MCAP location in a sqlite3 file".into()));
        };
        let mut one = self.conn.prepare(FETCH).map_err(|e| sql_error(&self.path, e))?;
        load(&mut one, &self.path, id, self.limits.max_message_bytes, &mut self.buf)?;
        Ok(&self.buf)
    }
}

/// Row `id`'s payload into `buf`, refusing one over `limit` bytes before SQLite loads it.
fn load(stmt: &mut Statement<'_>, path: &Path, id: i64, limit: u64, buf: &mut Vec<u8>) -> Result<()> {
    let sql = |e: rusqlite::Error| sql_error(path, e);
    let mut rows = stmt.query(rusqlite::params![id, i64::try_from(limit).unwrap_or(i64::MAX)]).map_err(sql)?;
    let Some(row) = rows.next().map_err(sql)? else {
        return Err(bad(path, format!("messages row {id} is gone (file changed since it was scanned?)")));
    };
    let size: Option<i64> = row.get(0).map_err(sql)?;
    let Some(size) = size else { return Err(bad(path, format!("messages row {id} has no data"))) };
    let size = size.max(0) as u64;
    if size > limit {
        return Err(Error::TooLarge { path: path.to_path_buf(), what: "message", size, limit });
    }
    match row.get_ref(1).map_err(sql)? {
        ValueRef::Blob(b) | ValueRef::Text(b) => {
            buf.clear();
            buf.extend_from_slice(b);
            Ok(())
        }
        other => Err(bad(path, format!("messages row {id}: data is {:?}, not a blob", other.data_type()))),
    }
}

/// Refuses a file that is not SQLite or is shorter than its header says (a cut-off copy):
/// SQLite would read the missing pages as zeros and fail somewhere later, less clearly.
fn check_header(path: &Path) -> Result<()> {
    let mut file = File::open(path).map_err(|e| Error::io("open", path, e))?;
    let len = file.metadata().map_err(|e| Error::io("stat", path, e))?.len();
    let mut h = [0u8; 100];
    if len < h.len() as u64 {
        return Err(bad(path, format!("not an SQLite database ({len} bytes, shorter than its header)")));
    }
    file.read_exact(&mut h).map_err(|e| Error::io("read", path, e))?;
    if &h[..16] != MAGIC {
        return Err(bad(path, "not an SQLite database (bad magic bytes)".into()));
    }
    let page = match u16::from_be_bytes([h[16], h[17]]) {
        1 => 65_536,
        p => u64::from(p),
    };
    if !(512..=65_536).contains(&page) || !page.is_power_of_two() {
        return Err(bad(path, format!("corrupt SQLite header: page size {page}")));
    }
    let pages = u64::from(u32::from_be_bytes([h[28], h[29], h[30], h[31]]));
    // The header's page count is only valid when its "version valid for" matches the change counter.
    if h[24..28] == h[92..96] && pages * page > len {
        return Err(bad(
            path,
            format!(
                "truncated: the header declares {pages} pages of {page} bytes ({} bytes), the file has {len}",
                pages * page
            ),
        ));
    }
    if len % page != 0 {
        return Err(bad(path, format!("truncated: {len} bytes is not a whole number of {page}-byte pages")));
    }
    Ok(())
}

fn bad(path: &Path, reason: String) -> Error {
    Error::Import { path: path.to_path_buf(), reason: format!("sqlite3 storage: {reason}") }
}

fn sql_error(path: &Path, e: rusqlite::Error) -> Error {
    bad(path, e.to_string())
}
