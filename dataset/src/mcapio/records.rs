//! Parsing of the MCAP records navifleet reads, with every length checked against the bytes
//! actually present.
//!
//! mcap's own parser reserves a declared string length before reading it, so a 40-byte record
//! claiming a 4 GiB topic name would allocate 4 GiB. These parsers only ever slice the body
//! they were given, which the caller has already bounded.

use std::collections::BTreeMap;

/// MCAP opcodes used here (from the MCAP specification).
pub(crate) mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const METADATA: u8 = 0x0C;
    pub const DATA_END: u8 = 0x0F;
}

/// Bytes of a message record before its payload: channel id, sequence, log and publish time.
pub(crate) const MESSAGE_HEADER_LEN: u64 = 2 + 4 + 8 + 8;

/// A little-endian cursor over one record body that fails instead of reading past the end.
pub(crate) struct Body<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Body<'a> {
    pub fn new(buf: &'a [u8]) -> Self {
        Body { buf, pos: 0 }
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        let left = self.buf.len() - self.pos;
        if n > left {
            return Err(format!("{what}: needs {n} bytes, record has {left} left"));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N], String> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N, what)?);
        Ok(out)
    }

    pub fn u16(&mut self, what: &str) -> Result<u16, String> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }

    pub fn u32(&mut self, what: &str) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }

    pub fn u64(&mut self, what: &str) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }

    /// A `uint32` length-prefixed byte string.
    pub fn bytes32(&mut self, what: &str) -> Result<&'a [u8], String> {
        let n = self.u32(what)? as usize;
        self.take(n, what)
    }

    /// A `uint32` length-prefixed UTF-8 string.
    pub fn string(&mut self, what: &str) -> Result<String, String> {
        let b = self.bytes32(what)?;
        String::from_utf8(b.to_vec()).map_err(|_| format!("{what}: not UTF-8"))
    }

    /// A `Map<string, string>`: a `uint32` byte length, then key/value strings.
    pub fn string_map(&mut self, what: &str) -> Result<BTreeMap<String, String>, String> {
        let raw = self.bytes32(what)?;
        let mut inner = Body::new(raw);
        let mut map = BTreeMap::new();
        while inner.pos < raw.len() {
            let k = inner.string(what)?;
            let v = inner.string(what)?;
            if map.insert(k, v).is_some() {
                return Err(format!("{what}: duplicate key"));
            }
        }
        Ok(map)
    }

    /// The rest of the body.
    pub fn rest(&mut self) -> &'a [u8] {
        let s = &self.buf[self.pos..];
        self.pos = self.buf.len();
        s
    }
}

/// MCAP Header record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct HeaderRec {
    pub profile: String,
}

/// MCAP Schema record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct SchemaRec {
    pub id: u16,
    pub name: String,
    pub encoding: String,
    pub data: Vec<u8>,
}

/// MCAP Channel record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct ChannelRec {
    pub id: u16,
    pub schema_id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub metadata: BTreeMap<String, String>,
}

/// The fixed part of an MCAP Message record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct MessageHead {
    pub channel_id: u16,
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
}

/// MCAP Chunk record, borrowing its compressed payload.
#[derive(Debug)]
pub(crate) struct ChunkRec<'a> {
    pub uncompressed_size: u64,
    pub uncompressed_crc: u32,
    pub compression: String,
    pub data: &'a [u8],
}

/// MCAP Metadata record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct MetadataRec {
    pub name: String,
    pub metadata: BTreeMap<String, String>,
}

pub(crate) fn header(body: &[u8]) -> Result<HeaderRec, String> {
    let mut b = Body::new(body);
    let profile = b.string("header.profile")?;
    let _library = b.bytes32("header.library")?;
    Ok(HeaderRec { profile })
}

pub(crate) fn schema(body: &[u8]) -> Result<SchemaRec, String> {
    let mut b = Body::new(body);
    Ok(SchemaRec {
        id: b.u16("schema.id")?,
        name: b.string("schema.name")?,
        encoding: b.string("schema.encoding")?,
        data: b.bytes32("schema.data")?.to_vec(),
    })
}

pub(crate) fn channel(body: &[u8]) -> Result<ChannelRec, String> {
    let mut b = Body::new(body);
    Ok(ChannelRec {
        id: b.u16("channel.id")?,
        schema_id: b.u16("channel.schema_id")?,
        topic: b.string("channel.topic")?,
        message_encoding: b.string("channel.message_encoding")?,
        metadata: b.string_map("channel.metadata")?,
    })
}

/// Splits a Message record into its fixed head and payload.
pub(crate) fn message(body: &[u8]) -> Result<(MessageHead, &[u8]), String> {
    let mut b = Body::new(body);
    let head = MessageHead {
        channel_id: b.u16("message.channel_id")?,
        sequence: b.u32("message.sequence")?,
        log_time: b.u64("message.log_time")?,
        publish_time: b.u64("message.publish_time")?,
    };
    Ok((head, b.rest()))
}

pub(crate) fn chunk(body: &[u8]) -> Result<ChunkRec<'_>, String> {
    let mut b = Body::new(body);
    let _start = b.u64("chunk.message_start_time")?;
    let _end = b.u64("chunk.message_end_time")?;
    let uncompressed_size = b.u64("chunk.uncompressed_size")?;
    let uncompressed_crc = b.u32("chunk.uncompressed_crc")?;
    let compression = b.string("chunk.compression")?;
    let n = b.u64("chunk.compressed_size")?;
    let left = b.rest();
    let n = usize::try_from(n).map_err(|_| "chunk.compressed_size overflows".to_string())?;
    if n > left.len() {
        return Err(format!("chunk.records: declares {n} bytes, record has {}", left.len()));
    }
    Ok(ChunkRec { uncompressed_size, uncompressed_crc, compression, data: &left[..n] })
}

pub(crate) fn metadata(body: &[u8]) -> Result<MetadataRec, String> {
    let mut b = Body::new(body);
    Ok(MetadataRec { name: b.string("metadata.name")?, metadata: b.string_map("metadata.metadata")? })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn huge_declared_string_is_an_error_without_allocating() {
        let mut body = vec![1, 0, 2, 0];
        body.extend_from_slice(&u32::MAX.to_le_bytes());
        body.extend_from_slice(b"/odom");
        let e = channel(&body).unwrap_err();
        assert!(e.contains("channel.topic"), "{e}");
    }

    #[test]
    fn string_map_round_trip_and_duplicates() {
        let mut raw = Vec::new();
        for s in ["k", "v", "k", "w"] {
            raw.extend_from_slice(&(s.len() as u32).to_le_bytes());
            raw.extend_from_slice(s.as_bytes());
        }
        let mut body = Vec::new();
        body.extend_from_slice(&(raw.len() as u32).to_le_bytes());
        body.extend_from_slice(&raw);
        assert!(Body::new(&body).string_map("m").unwrap_err().contains("duplicate"));
        body[0] = 10;
        let m = Body::new(&body).string_map("m").unwrap();
        assert_eq!(m.get("k").map(String::as_str), Some("v"));
    }
}
