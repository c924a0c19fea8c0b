//! Random access to messages found by an earlier scan.
//!
//! Reading one frame means reading and decompressing its chunk; the last chunk stays
//! decompressed because consecutive frames (a sample's context window) share it.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use super::chunk::{self, ChunkError, Inner};
use super::records::{self, op};
use super::scan::MsgLoc;
use crate::error::{Error, Result};
use crate::limits::ReadLimits;

/// Reads message payloads by [`MsgLoc`], keeping the most recent chunk decompressed.
pub(crate) struct Fetcher {
    path: PathBuf,
    file: Option<File>,
    limits: ReadLimits,
    /// File offset of the record whose payloads are in `buf`.
    cached: Option<u64>,
    buf: Vec<u8>,
    /// Payload ranges in `buf`, by message index within the chunk.
    ranges: Vec<(usize, usize)>,
}

impl Fetcher {
    /// The file is opened lazily so thousands of episodes can be indexed without holding
    /// thousands of descriptors.
    pub fn new(path: &Path, limits: &ReadLimits) -> Self {
        Fetcher {
            path: path.to_path_buf(),
            file: None,
            limits: limits.clone(),
            cached: None,
            buf: Vec::new(),
            ranges: Vec::new(),
        }
    }

    /// Drops the open file and the cached chunk.
    pub fn release(&mut self) {
        self.file = None;
        self.cached = None;
        self.buf = Vec::new();
        self.ranges = Vec::new();
    }

    /// The payload of the message at `loc`.
    pub fn fetch(&mut self, loc: MsgLoc) -> Result<&[u8]> {
        let (offset, index) = match loc {
            MsgLoc::Chunk { offset, index } => (offset, index as usize),
            MsgLoc::Record { offset } => (offset, 0),
        };
        if self.cached != Some(offset) {
            self.cached = None;
            self.load(offset)?;
            self.cached = Some(offset);
        }
        let &(a, b) =
            self.ranges.get(index).ok_or_else(|| self.malformed(offset, format!("no message #{index} here")))?;
        Ok(&self.buf[a..b])
    }

    fn malformed(&self, offset: u64, reason: String) -> Error {
        Error::Malformed {
            path: self.path.clone(),
            offset,
            reason: format!("{reason} (file changed since it was indexed?)"),
        }
    }

    fn load(&mut self, offset: u64) -> Result<()> {
        if self.file.is_none() {
            self.file = Some(File::open(&self.path).map_err(|e| Error::io("open", &self.path, e))?);
        }
        let path = self.path.clone();
        let Some(file) = self.file.as_mut() else {
            return Err(Error::io("open", path, std::io::ErrorKind::NotFound.into()));
        };
        let len = file.metadata().map_err(|e| Error::io("stat", &path, e))?.len();
        let mut rh = [0u8; 9];
        if offset.saturating_add(9) > len {
            return Err(self.malformed(offset, "record offset past end of file".into()));
        }
        file.seek(SeekFrom::Start(offset)).map_err(|e| Error::io("seek", &path, e))?;
        file.read_exact(&mut rh).map_err(|e| Error::io("read", &path, e))?;
        let mut l8 = [0u8; 8];
        l8.copy_from_slice(&rh[1..]);
        let rec_len = u64::from_le_bytes(l8);
        let cap = match rh[0] {
            op::CHUNK => self.limits.max_record_bytes,
            op::MESSAGE => self.limits.max_message_bytes + records::MESSAGE_HEADER_LEN,
            other => return Err(self.malformed(offset, format!("record 0x{other:02x} is not a chunk or message"))),
        };
        if rec_len > len - offset - 9 || rec_len > cap {
            return Err(self.malformed(offset, format!("record length {rec_len} out of bounds")));
        }
        let mut body = vec![0u8; rec_len as usize];
        file.read_exact(&mut body).map_err(|e| Error::io("read", &path, e))?;
        self.ranges.clear();
        if rh[0] == op::MESSAGE {
            let (_, data) = records::message(&body).map_err(|e| self.malformed(offset, e))?;
            let start = body.len() - data.len();
            self.ranges.push((start, body.len()));
            self.buf = body;
            return Ok(());
        }
        let rec = records::chunk(&body).map_err(|e| self.malformed(offset, e))?;
        let buf = chunk::decompress(&rec, &self.limits).map_err(|e| self.chunk_error(offset, e))?;
        let mut ranges = Vec::new();
        for item in chunk::records(&buf, &self.limits).map_err(|e| self.chunk_error(offset, e))? {
            if let Inner::Message { at, data, .. } = item {
                ranges.push((at, at + data.len()));
            }
        }
        self.ranges = ranges;
        self.buf = buf;
        Ok(())
    }

    fn chunk_error(&self, offset: u64, e: ChunkError) -> Error {
        match e {
            ChunkError::TooLarge { what, size, limit } => {
                Error::TooLarge { path: self.path.clone(), what, size, limit }
            }
            ChunkError::Corrupt(reason) => self.malformed(offset, reason),
        }
    }
}
