//! Salvaging an episode whose writer died.
//!
//! The writer closes chunks only between ticks and writes each chunk whole, so the complete
//! chunks at the front of a cut-off file are whole ticks. Recovery copies them into a fresh,
//! fully indexed file (temp, fsync, rename, fsync dir) and marks the metadata `recovered`.

use std::collections::HashMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::records::{MessageHeader, Metadata};

use super::meta::{EpisodeMeta, META_RECORD, RecordingState};
use super::reader::EpisodeReader;
use crate::error::{Error, Result};
use crate::fsutil;
use crate::limits::ReadLimits;
use crate::mcapio::{self, Item};

/// What [`recover`] kept and dropped.
#[derive(Debug, Clone, PartialEq)]
pub struct RecoveryReport {
    /// The damaged (or `.partial`) file that was read.
    pub input: PathBuf,
    /// The valid episode written.
    pub output: PathBuf,
    /// Frames in the recovered episode.
    pub frames: usize,
    /// Complete chunks copied.
    pub chunks: u64,
    /// True when the input already had its footer (the rewrite is then lossless).
    pub was_complete: bool,
    /// Size of the input in bytes.
    pub input_bytes: u64,
    /// Input bytes after the last usable record, which were dropped.
    pub dropped_bytes: u64,
    /// Why reading the input stopped, when it was incomplete.
    pub stop_reason: Option<String>,
}

/// Recovers `path` in place: a `x.mcap.partial` becomes `x.mcap` (the partial is removed once
/// the new file is durable); any other path is replaced atomically.
pub fn recover(path: impl AsRef<Path>) -> Result<RecoveryReport> {
    let path = path.as_ref();
    let output = fsutil::strip_partial(path).unwrap_or_else(|| path.to_path_buf());
    recover_to(path, &output)
}

/// Recovers `input` into `output` (which must not exist unless it is `input` itself).
pub fn recover_to(input: impl AsRef<Path>, output: impl AsRef<Path>) -> Result<RecoveryReport> {
    let (input, output) = (input.as_ref(), output.as_ref());
    if output != input && output.exists() {
        return Err(Error::io("recover into", output, std::io::ErrorKind::AlreadyExists.into()));
    }
    let input_bytes = std::fs::metadata(input).map_err(|e| Error::io("stat", input, e))?.len();
    let temp = fsutil::temp_sibling(output);
    let result = rewrite(input, &temp);
    let (chunks, end) = match result {
        Ok(v) => v,
        Err(e) => {
            let _ = std::fs::remove_file(&temp);
            return Err(e);
        }
    };
    // Refuse to publish anything the reader would not accept.
    let frames = match EpisodeReader::open(&temp) {
        Ok(r) => r.len(),
        Err(e) => {
            let _ = std::fs::remove_file(&temp);
            return Err(e);
        }
    };
    fsutil::persist(&temp, output)?;
    if fsutil::strip_partial(input).as_deref() == Some(output) {
        std::fs::remove_file(input).map_err(|e| Error::io("remove", input, e))?;
        fsutil::sync_dir(input.parent().unwrap_or(Path::new(".")))?;
    }
    Ok(RecoveryReport {
        input: input.to_path_buf(),
        output: output.to_path_buf(),
        frames,
        chunks,
        was_complete: end.complete,
        input_bytes,
        dropped_bytes: if end.complete { 0 } else { input_bytes - end.valid_up_to },
        stop_reason: end.stop.map(|s| format!("byte {}: {}", s.offset, s.reason)),
    })
}

struct Copier {
    w: mcap::Writer<BufWriter<std::fs::File>>,
    schema_ids: HashMap<u16, u16>,
    channel_ids: HashMap<u16, u16>,
    meta: Option<EpisodeMeta>,
    chunks: u64,
}

fn rewrite(input: &Path, temp: &Path) -> Result<(u64, mcapio::ScanEnd)> {
    let limits = ReadLimits::default();
    let file = std::fs::File::create(temp).map_err(|e| Error::io("create", temp, e))?;
    let w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_threads(0)
        .profile("ros2")
        .library(format!("navifleet-dataset/{} (recovered)", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::new(file))
        .map_err(|e| write_err(temp, e))?;
    let mut c = Copier { w, schema_ids: HashMap::new(), channel_ids: HashMap::new(), meta: None, chunks: 0 };
    let end = mcapio::scan(input, &limits, |item| {
        match item {
            Item::Schema(s) => {
                let id = c.w.add_schema(&s.name, &s.encoding, &s.data).map_err(|e| write_err(temp, e))?;
                c.schema_ids.insert(s.id, id);
            }
            Item::Channel(ch) => {
                let schema = if ch.schema_id == 0 { 0 } else { *c.schema_ids.get(&ch.schema_id).unwrap_or(&0) };
                let id =
                    c.w.add_channel(schema, &ch.topic, &ch.message_encoding, &ch.metadata)
                        .map_err(|e| write_err(temp, e))?;
                c.channel_ids.insert(ch.id, id);
            }
            Item::Message { head, data, .. } => {
                if let Some(&channel_id) = c.channel_ids.get(&head.channel_id) {
                    let h = MessageHeader {
                        channel_id,
                        sequence: head.sequence,
                        log_time: head.log_time,
                        publish_time: head.publish_time,
                    };
                    c.w.write_to_known_channel(&h, data).map_err(|e| write_err(temp, e))?;
                }
            }
            Item::Metadata(m) if m.name == META_RECORD => c.meta = Some(EpisodeMeta::from_map(input, &m.metadata)?),
            Item::ChunkEnd => c.chunks += 1,
            _ => {}
        }
        Ok(())
    })?;
    let mut meta = c.meta.take().ok_or_else(|| Error::BadMeta {
        path: input.to_path_buf(),
        key: META_RECORD.into(),
        reason: "no metadata record before the damage: nothing to recover".into(),
    })?;
    // A file still in `recording` state was never finished, even if it has a footer (the
    // mcap writer closes files it is dropped with).
    if !end.complete || meta.state == RecordingState::Recording {
        meta.state = RecordingState::Recovered;
        meta.extra.insert("recovered_from_bytes".into(), end.valid_up_to.to_string());
    }
    let record = Metadata { name: META_RECORD.into(), metadata: meta.to_map() };
    c.w.write_metadata(&record).map_err(|e| write_err(temp, e))?;
    c.w.finish().map_err(|e| write_err(temp, e))?;
    let file = c.w.into_inner().into_inner().map_err(|e| Error::io("flush", temp, e.into_error()))?;
    fsutil::sync_file(&file, temp)?;
    Ok((c.chunks, end))
}

fn write_err(path: &Path, e: mcap::McapError) -> Error {
    match e {
        mcap::McapError::Io(io) => Error::io("write", path, io),
        other => Error::io("write", path, std::io::Error::other(other.to_string())),
    }
}
