//! One bounded pass over an MCAP file's data section.
//!
//! The same walk serves the episode reader (which then demands a complete file), crash
//! recovery (which keeps everything before the first unusable record) and bag import. A
//! chunk's records are delivered only after the whole chunk decompressed and parsed, so what
//! a caller sees is always a prefix of whole chunks.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use super::chunk::{self, ChunkError, Inner};
use super::records::{self, ChannelRec, HeaderRec, MessageHead, MetadataRec, SchemaRec, op};
use crate::error::{Error, Result};
use crate::limits::ReadLimits;

/// Where a message lives, so it can be fetched again without another full pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) enum MsgLoc {
    /// The `index`-th message of the chunk record starting at byte `offset`.
    Chunk { offset: u64, index: u32 },
    /// A message record outside any chunk, starting at byte `offset`.
    Record { offset: u64 },
}

/// What the scan hands to its caller, in file order.
pub(crate) enum Item<'a> {
    Header(&'a HeaderRec),
    Schema(&'a SchemaRec),
    Channel(&'a ChannelRec),
    Message {
        loc: MsgLoc,
        head: MessageHead,
        data: &'a [u8],
    },
    Metadata(&'a MetadataRec),
    /// Every record of a chunk has been delivered.
    ChunkEnd,
}

/// Why the scan ended before a complete footer.
#[derive(Debug, Clone)]
pub(crate) enum StopKind {
    /// The file ends early (a cut-off write).
    Truncated,
    /// A record is damaged.
    Corrupt,
    /// A record is above a limit.
    TooLarge { what: &'static str, size: u64, limit: u64 },
}

/// The first unusable spot in the file.
#[derive(Debug, Clone)]
pub(crate) struct Stop {
    pub offset: u64,
    pub kind: StopKind,
    pub reason: String,
}

/// How the scan ended.
#[derive(Debug, Clone)]
pub(crate) struct ScanEnd {
    /// Data end, summary, footer and closing magic were all found.
    pub complete: bool,
    /// End of the last data-section record that was used.
    pub valid_up_to: u64,
    /// Set when `complete` is false.
    pub stop: Option<Stop>,
}

impl ScanEnd {
    /// Turns an incomplete scan into the matching typed error.
    pub fn require_complete(&self, path: &Path) -> Result<()> {
        let Some(stop) = &self.stop else { return Ok(()) };
        let path = path.to_path_buf();
        Err(match &stop.kind {
            StopKind::Truncated => {
                Error::Incomplete { path, valid_up_to: self.valid_up_to, reason: stop.reason.clone() }
            }
            StopKind::Corrupt => Error::Malformed { path, offset: stop.offset, reason: stop.reason.clone() },
            StopKind::TooLarge { what, size, limit } => Error::TooLarge { path, what, size: *size, limit: *limit },
        })
    }
}

struct Walker {
    path: PathBuf,
    r: BufReader<File>,
    len: u64,
    pos: u64,
}

impl Walker {
    fn read(&mut self, buf: &mut [u8]) -> Result<()> {
        self.r.read_exact(buf).map_err(|e| Error::io("read", &self.path, e))?;
        self.pos += buf.len() as u64;
        Ok(())
    }

    fn skip(&mut self, n: u64) -> Result<()> {
        // n <= len - pos was checked, and file lengths fit in i64.
        let delta =
            i64::try_from(n).map_err(|_| Error::io("seek", &self.path, std::io::ErrorKind::InvalidInput.into()))?;
        self.r.seek_relative(delta).map_err(|e| Error::io("seek", &self.path, e))?;
        self.pos += n;
        Ok(())
    }
}

/// Walks `path`, calling `on` for each item; errors from `on` abort the scan.
pub(crate) fn scan(path: &Path, limits: &ReadLimits, mut on: impl FnMut(Item<'_>) -> Result<()>) -> Result<ScanEnd> {
    let file = File::open(path).map_err(|e| Error::io("open", path, e))?;
    let len = file.metadata().map_err(|e| Error::io("stat", path, e))?.len();
    let mut w = Walker { path: path.to_path_buf(), r: BufReader::with_capacity(1 << 16, file), len, pos: 0 };
    let magic = mcap::MAGIC;
    if len < magic.len() as u64 {
        let mut head = vec![0u8; len as usize];
        w.read(&mut head)?;
        if !magic.starts_with(&head) {
            return Err(Error::NotMcap { path: path.to_path_buf() });
        }
        return Ok(stopped(len, len, StopKind::Truncated, "file ends inside the magic bytes"));
    }
    let mut head = [0u8; 8];
    w.read(&mut head)?;
    if head != magic {
        return Err(Error::NotMcap { path: path.to_path_buf() });
    }
    let mut valid_up_to = w.pos;
    let mut in_summary = false;
    let mut seen_header = false;
    let mut body = Vec::new();
    loop {
        let at = w.pos;
        if w.len - at < 9 {
            let what = if in_summary { "file ends before the footer" } else { "file ends before the data end record" };
            return Ok(stopped(at, valid_up_to, StopKind::Truncated, what));
        }
        let mut rh = [0u8; 9];
        w.read(&mut rh)?;
        let opcode = rh[0];
        let mut l8 = [0u8; 8];
        l8.copy_from_slice(&rh[1..]);
        let rec_len = u64::from_le_bytes(l8);
        if rec_len > w.len - w.pos {
            let reason = format!("record 0x{opcode:02x} declares {rec_len} bytes, {} left in file", w.len - w.pos);
            return Ok(stopped(at, valid_up_to, StopKind::Truncated, &reason));
        }
        let cap = match opcode {
            op::CHUNK => limits.max_record_bytes,
            op::MESSAGE => limits.max_message_bytes + records::MESSAGE_HEADER_LEN,
            op::HEADER | op::SCHEMA | op::CHANNEL | op::METADATA | op::FOOTER | op::DATA_END => {
                limits.max_small_record_bytes
            }
            _ => u64::MAX,
        };
        let wanted = !in_summary || opcode == op::FOOTER;
        if !wanted || cap == u64::MAX {
            w.skip(rec_len)?;
            if !in_summary {
                valid_up_to = w.pos;
            }
            continue;
        }
        if rec_len > cap {
            let what = if opcode == op::CHUNK { "chunk record" } else { "record" };
            return Ok(stopped(at, valid_up_to, StopKind::TooLarge { what, size: rec_len, limit: cap }, what));
        }
        body.resize(rec_len as usize, 0);
        w.read(&mut body)?;
        let corrupt = |e: String| stopped(at, valid_up_to, StopKind::Corrupt, &e);
        if !seen_header && opcode != op::HEADER {
            return Ok(corrupt(format!("first record is 0x{opcode:02x}, not a header")));
        }
        match opcode {
            op::HEADER => {
                if seen_header {
                    return Ok(corrupt("second header record".into()));
                }
                seen_header = true;
                match records::header(&body) {
                    Ok(h) => on(Item::Header(&h))?,
                    Err(e) => return Ok(corrupt(e)),
                }
            }
            op::SCHEMA => match records::schema(&body) {
                Ok(s) => on(Item::Schema(&s))?,
                Err(e) => return Ok(corrupt(e)),
            },
            op::CHANNEL => match records::channel(&body) {
                Ok(c) => on(Item::Channel(&c))?,
                Err(e) => return Ok(corrupt(e)),
            },
            op::METADATA => match records::metadata(&body) {
                Ok(m) => on(Item::Metadata(&m))?,
                Err(e) => return Ok(corrupt(e)),
            },
            op::MESSAGE => match records::message(&body) {
                Ok((head, data)) => on(Item::Message { loc: MsgLoc::Record { offset: at }, head, data })?,
                Err(e) => return Ok(corrupt(e)),
            },
            op::CHUNK => {
                let rec = match records::chunk(&body) {
                    Ok(r) => r,
                    Err(e) => return Ok(corrupt(e)),
                };
                let buf = match chunk::decompress(&rec, limits) {
                    Ok(b) => b,
                    Err(e) => return Ok(chunk_stop(at, valid_up_to, e)),
                };
                let inner = match chunk::records(&buf, limits) {
                    Ok(i) => i,
                    Err(e) => return Ok(chunk_stop(at, valid_up_to, e)),
                };
                for item in &inner {
                    match item {
                        Inner::Schema(s) => on(Item::Schema(s))?,
                        Inner::Channel(c) => on(Item::Channel(c))?,
                        Inner::Message { index, head, data, .. } => {
                            on(Item::Message { loc: MsgLoc::Chunk { offset: at, index: *index }, head: *head, data })?
                        }
                    }
                }
                on(Item::ChunkEnd)?;
            }
            op::DATA_END => in_summary = true,
            op::FOOTER => {
                if rec_len != 20 {
                    return Ok(corrupt(format!("footer of {rec_len} bytes, expected 20")));
                }
                if !in_summary {
                    valid_up_to = w.pos;
                }
                let mut tail = [0u8; 8];
                if w.len - w.pos < 8 {
                    return Ok(stopped(w.pos, valid_up_to, StopKind::Truncated, "file ends inside the closing magic"));
                }
                w.read(&mut tail)?;
                if tail != magic {
                    return Ok(stopped(w.pos - 8, valid_up_to, StopKind::Corrupt, "bad closing magic"));
                }
                return Ok(ScanEnd { complete: true, valid_up_to, stop: None });
            }
            _ => {}
        }
        if !in_summary || opcode == op::DATA_END {
            valid_up_to = w.pos;
        }
    }
}

fn stopped(offset: u64, valid_up_to: u64, kind: StopKind, reason: &str) -> ScanEnd {
    ScanEnd { complete: false, valid_up_to, stop: Some(Stop { offset, kind, reason: reason.to_string() }) }
}

fn chunk_stop(at: u64, valid_up_to: u64, e: ChunkError) -> ScanEnd {
    match e {
        ChunkError::TooLarge { what, size, limit } => {
            stopped(at, valid_up_to, StopKind::TooLarge { what, size, limit }, what)
        }
        ChunkError::Corrupt(reason) => stopped(at, valid_up_to, StopKind::Corrupt, &reason),
    }
}
