//! Chunk decompression and the records inside a chunk.
//!
//! Decompression streams into a buffer that grows only as real output appears, so a chunk
//! that lies about its size costs at most what it really expands to (and never more than
//! [`ReadLimits::max_chunk_bytes`]).

use std::io::Read;

use super::records::{self, ChannelRec, ChunkRec, MessageHead, SchemaRec, op};
use crate::limits::ReadLimits;

/// A record found inside a decompressed chunk; messages borrow the chunk buffer.
pub(crate) enum Inner<'a> {
    Schema(SchemaRec),
    Channel(ChannelRec),
    /// `index` counts messages within the chunk, starting at 0; `at` is where `data`
    /// starts in the chunk buffer.
    Message {
        index: u32,
        at: usize,
        head: MessageHead,
        data: &'a [u8],
    },
}

/// Why a chunk could not be used; `TooLarge` is kept apart so callers can report the limit.
#[derive(Debug)]
pub(crate) enum ChunkError {
    TooLarge { what: &'static str, size: u64, limit: u64 },
    Corrupt(String),
}

/// Decompresses a chunk and checks its length and CRC.
pub(crate) fn decompress(rec: &ChunkRec<'_>, limits: &ReadLimits) -> Result<Vec<u8>, ChunkError> {
    let n = rec.uncompressed_size;
    if n > limits.max_chunk_bytes {
        return Err(ChunkError::TooLarge { what: "decompressed chunk", size: n, limit: limits.max_chunk_bytes });
    }
    let corrupt = |e: String| ChunkError::Corrupt(e);
    let out = match rec.compression.as_str() {
        "" => rec.data.to_vec(),
        "zstd" => {
            let mut d =
                zstd::stream::read::Decoder::with_buffer(rec.data).map_err(|e| corrupt(format!("zstd: {e}")))?;
            // A window larger than the declared output is never needed; capping it stops a
            // hostile frame header from making the decoder allocate 2 GiB.
            let bits = (64 - n.leading_zeros()).clamp(22, 27);
            d.window_log_max(bits).map_err(|e| corrupt(format!("zstd: {e}")))?;
            read_bounded(d, n).map_err(|e| corrupt(format!("zstd: {e}")))?
        }
        "lz4" => {
            let d = lz4::Decoder::new(rec.data).map_err(|e| corrupt(format!("lz4: {e}")))?;
            read_bounded(d, n).map_err(|e| corrupt(format!("lz4: {e}")))?
        }
        other => return Err(corrupt(format!("unsupported chunk compression {other:?}"))),
    };
    if out.len() as u64 != n {
        return Err(corrupt(format!("chunk expands to {} bytes, header says {n}", out.len())));
    }
    if rec.uncompressed_crc != 0 {
        let crc = crc32fast::hash(&out);
        if crc != rec.uncompressed_crc {
            return Err(corrupt(format!(
                "chunk CRC mismatch (stored {:08x}, computed {crc:08x})",
                rec.uncompressed_crc
            )));
        }
    }
    Ok(out)
}

fn read_bounded(r: impl Read, n: u64) -> std::io::Result<Vec<u8>> {
    let mut out = Vec::with_capacity(usize::try_from(n.min(1 << 20)).unwrap_or(1 << 20));
    // One byte more than declared so an over-long stream is detected, not silently cut.
    r.take(n.saturating_add(1)).read_to_end(&mut out)?;
    Ok(out)
}

/// Parses every record of a decompressed chunk; all-or-nothing so a damaged chunk yields no
/// half-delivered messages.
pub(crate) fn records<'a>(buf: &'a [u8], limits: &ReadLimits) -> Result<Vec<Inner<'a>>, ChunkError> {
    let mut out = Vec::new();
    let mut pos = 0usize;
    let mut index = 0u32;
    while pos < buf.len() {
        if buf.len() - pos < 9 {
            return Err(ChunkError::Corrupt(format!("truncated record header at chunk byte {pos}")));
        }
        let opcode = buf[pos];
        let mut len8 = [0u8; 8];
        len8.copy_from_slice(&buf[pos + 1..pos + 9]);
        let len = u64::from_le_bytes(len8);
        let start = pos + 9;
        if len > (buf.len() - start) as u64 {
            return Err(ChunkError::Corrupt(format!(
                "record at chunk byte {pos} declares {len} bytes, chunk has {}",
                buf.len() - start
            )));
        }
        let body = &buf[start..start + len as usize];
        let bad = |e: String| ChunkError::Corrupt(format!("chunk byte {pos}: {e}"));
        match opcode {
            op::SCHEMA => out.push(Inner::Schema(records::schema(body).map_err(bad)?)),
            op::CHANNEL => out.push(Inner::Channel(records::channel(body).map_err(bad)?)),
            op::MESSAGE => {
                let (head, data) = records::message(body).map_err(bad)?;
                if data.len() as u64 > limits.max_message_bytes {
                    return Err(ChunkError::TooLarge {
                        what: "message",
                        size: data.len() as u64,
                        limit: limits.max_message_bytes,
                    });
                }
                out.push(Inner::Message { index, at: start + records::MESSAGE_HEADER_LEN as usize, head, data });
                index = index
                    .checked_add(1)
                    .ok_or_else(|| ChunkError::Corrupt("more than 2^32 messages in one chunk".into()))?;
            }
            // Other record kinds are not allowed in chunks; skipping them is what readers do.
            _ => {}
        }
        pos = start + len as usize;
    }
    Ok(out)
}
