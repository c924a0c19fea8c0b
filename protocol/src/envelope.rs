//! The envelope around every navifleet payload.
//!
//! ```text
//! offset  size  field
//!      0     2  magic  b"NF"
//!      2     2  protocol version, u16 little-endian (PROTOCOL_VERSION)
//!      4     2  message kind, u16 little-endian (crate::Kind)
//!      6     4  body length in bytes, u32 little-endian
//!     10     n  body: the message, bincode 2 `config::standard()` (varint, little-endian) via serde
//! ```
//!
//! Decoding checks, in order: magic, version, kind (known, and the one asked for), the declared
//! body length against the kind's limit, that the whole body is present, then decodes the body
//! with a bincode allocation limit of 16× to 64× the body length (two tiers above it; see
//! [`decode_body`]), refuses trailing bytes, and finally runs the kind's
//! [`Validate`](crate::Validate) checks. Each check that can run on a short prefix does, before
//! [`Error::Truncated`] is reported.

use bincode::config::{self, Config};
use serde::de::DeserializeOwned;

use crate::error::{Error, Result};
use crate::kind::{Kind, Message};

/// First two bytes of every envelope.
pub const MAGIC: [u8; 2] = *b"NF";
/// The protocol version this build speaks (and the only one it reads).
pub const PROTOCOL_VERSION: u16 = 1;
/// Length of the fixed header.
pub const HEADER_LEN: usize = 10;
/// No kind's limit exceeds this (the bulk limit, 64 MiB).
pub const MAX_BODY_LEN: usize = 64 << 20;

/// A checked envelope header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// Protocol version (always [`PROTOCOL_VERSION`] once checked).
    pub version: u16,
    /// Message kind.
    pub kind: Kind,
    /// Declared body length, already checked against the kind's limit.
    pub body_len: usize,
}

impl Header {
    /// Length of the whole envelope: header plus body.
    pub fn total_len(&self) -> usize {
        HEADER_LEN + self.body_len
    }
}

fn u16_at(bytes: &[u8], at: usize) -> Option<u16> {
    bytes.get(at..at + 2).map(|b| u16::from_le_bytes([b[0], b[1]]))
}

/// Reads and checks the header: magic, version, kind and the body-length limit. Needs only the
/// header bytes, not the body; checks whatever a shorter prefix allows before reporting
/// [`Error::Truncated`].
pub fn peek_header(bytes: &[u8]) -> Result<Header> {
    let truncated = || Error::Truncated { need: HEADER_LEN, have: bytes.len() };
    if let Some(magic) = bytes.get(..2)
        && magic != MAGIC
    {
        return Err(Error::BadMagic { got: [magic[0], magic[1]] });
    }
    if let Some(version) = u16_at(bytes, 2)
        && version != PROTOCOL_VERSION
    {
        return Err(Error::UnsupportedVersion { got: version, supported: PROTOCOL_VERSION });
    }
    let code = u16_at(bytes, 4).ok_or_else(truncated)?;
    let kind = Kind::from_code(code).ok_or(Error::UnknownKind { code })?;
    let len = bytes.get(6..10).ok_or_else(truncated)?;
    let body_len = u32::from_le_bytes([len[0], len[1], len[2], len[3]]) as usize;
    let limit = kind.size_class().limit();
    if body_len > limit {
        return Err(Error::TooLarge { kind: kind.name(), len: body_len, limit });
    }
    Ok(Header { version: PROTOCOL_VERSION, kind, body_len })
}

/// The kind named by an envelope's header (for keys that carry several kinds).
pub fn peek_kind(bytes: &[u8]) -> Result<Kind> {
    peek_header(bytes).map(|h| h.kind)
}

/// Encodes `msg` in an envelope. Refuses a message that breaks its kind's invariants or limit:
/// the sender learns at the source instead of the receiver dropping it silently.
pub fn encode<T: Message>(msg: &T) -> Result<Vec<u8>> {
    let kind = T::KIND;
    msg.validate()?;
    let mut out = Vec::with_capacity(HEADER_LEN + 64);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    out.extend_from_slice(&(kind as u16).to_le_bytes());
    out.extend_from_slice(&[0; 4]);
    bincode::serde::encode_into_std_write(msg, &mut out, config::standard())
        .map_err(|e| Error::Encode { kind: kind.name(), reason: e.to_string() })?;
    let body_len = out.len() - HEADER_LEN;
    let limit = kind.size_class().limit();
    if body_len > limit {
        return Err(Error::TooLarge { kind: kind.name(), len: body_len, limit });
    }
    // body_len <= limit <= MAX_BODY_LEN < u32::MAX.
    out[6..10].copy_from_slice(&(body_len as u32).to_le_bytes());
    Ok(out)
}

/// Decodes an envelope holding a `T`. Never panics; every failure is a typed [`Error`].
pub fn decode<T: Message>(bytes: &[u8]) -> Result<T> {
    let header = peek_header(bytes)?;
    if header.kind != T::KIND {
        return Err(Error::KindMismatch { expected: T::KIND.name(), got: header.kind.name() });
    }
    let need = header.total_len();
    if bytes.len() < need {
        return Err(Error::Truncated { need, have: bytes.len() });
    }
    let name = T::KIND.name();
    let malformed = |reason: String| Error::Malformed { kind: name, reason };
    if bytes.len() > need {
        return Err(malformed(format!("{} trailing bytes after the body", bytes.len() - need)));
    }
    let body = &bytes[HEADER_LEN..need];
    let (msg, used): (T, usize) = decode_body(body).map_err(|e| malformed(e.to_string()))?;
    if used != body.len() {
        return Err(malformed(format!("body declares {} bytes but the message ends after {used}", body.len())));
    }
    msg.validate()?;
    Ok(msg)
}

/// The largest allocation a body may make while it is decoded: bodies above 4 MiB (bulk
/// payloads, which are mostly bytes) may claim this much.
pub const MAX_DECODE_ALLOCATION: usize = 256 << 20;

/// bincode with an allocation limit two tiers (powers of 4) above the smallest tier that holds
/// the body: between 16× and 64× its length, at least 64 KiB, at most [`MAX_DECODE_ALLOCATION`].
/// bincode counts what the decoded value occupies in memory, which is larger than its encoding
/// (a 1-byte varint becomes a `u64`, a 1-byte length a 24-byte `String`): with the limit at the
/// body's own tier, a valid 36-shard announcement of 4 KiB was refused. A length prefix inside
/// the body still cannot make the decoder allocate more than that bound. bincode's limit is a
/// const generic, so the tiers are spelled out.
fn decode_body<T: DeserializeOwned>(body: &[u8]) -> Result<(T, usize), bincode::error::DecodeError> {
    fn with<T: DeserializeOwned, C: Config>(body: &[u8], c: C) -> Result<(T, usize), bincode::error::DecodeError> {
        bincode::serde::decode_from_slice(body, c)
    }
    let c = config::standard();
    match body.len() {
        n if n <= 1 << 12 => with(body, c.with_limit::<{ 1 << 16 }>()),
        n if n <= 1 << 14 => with(body, c.with_limit::<{ 1 << 18 }>()),
        n if n <= 1 << 16 => with(body, c.with_limit::<{ 1 << 20 }>()),
        n if n <= 1 << 18 => with(body, c.with_limit::<{ 1 << 22 }>()),
        n if n <= 1 << 20 => with(body, c.with_limit::<{ 1 << 24 }>()),
        n if n <= 1 << 22 => with(body, c.with_limit::<{ 1 << 26 }>()),
        _ => with(body, c.with_limit::<MAX_DECODE_ALLOCATION>()),
    }
}
