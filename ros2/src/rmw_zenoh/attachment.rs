//! The attachment every rmw_zenoh sample carries: the publisher's sequence number, the
//! source timestamp and the publisher's GID, which `ros2 topic echo --include-message-info`
//! prints and subscriptions use to detect lost samples.
//!
//! Encoded as zenoh-ext's serializer writes the tuple `(i64, i64, [u8; 16])`: two
//! little-endian i64, then the array's length as LEB128 (one byte, 16) and its bytes. The
//! format is fixed-size, so it is written here without depending on Zenoh, and the interop
//! test decodes it with Zenoh's own Python deserializer.

use crate::error::{Error, Result};

/// Encoded size: 8 + 8 + 1 + 16.
pub const ENCODED_LEN: usize = 33;

/// One sample's attachment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attachment {
    /// The publisher's count of samples, from 1, one more per sample.
    pub sequence_number: i64,
    /// When the sample was published, nanoseconds since the Unix epoch.
    pub source_timestamp: i64,
    /// The publisher's GID ([`super::Entity::gid`]).
    pub source_gid: [u8; 16],
}

impl Attachment {
    /// The bytes to attach.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(ENCODED_LEN);
        out.extend_from_slice(&self.sequence_number.to_le_bytes());
        out.extend_from_slice(&self.source_timestamp.to_le_bytes());
        out.push(16);
        out.extend_from_slice(&self.source_gid);
        out
    }

    /// Parses a received sample's attachment.
    pub fn decode(bytes: &[u8]) -> Result<Attachment> {
        if bytes.len() != ENCODED_LEN {
            return Err(Error::wire("attachment", format!("{} bytes, expected {ENCODED_LEN}", bytes.len())));
        }
        if bytes[16] != 16 {
            return Err(Error::wire("attachment", format!("GID length {}, expected 16", bytes[16])));
        }
        let i64_at = |at: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&bytes[at..at + 8]);
            i64::from_le_bytes(b)
        };
        let mut source_gid = [0u8; 16];
        source_gid.copy_from_slice(&bytes[17..]);
        Ok(Attachment { sequence_number: i64_at(0), source_timestamp: i64_at(8), source_gid })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_refusals() {
        let a = Attachment { sequence_number: 7, source_timestamp: 1_766_400_000_123_456_789, source_gid: [9; 16] };
        let bytes = a.encode();
        assert_eq!(bytes.len(), ENCODED_LEN);
        assert_eq!(&bytes[..8], &7i64.to_le_bytes());
        assert_eq!(Attachment::decode(&bytes).unwrap(), a);
        assert!(Attachment::decode(&bytes[..32]).is_err());
        let mut wrong = bytes.clone();
        wrong[16] = 15;
        assert!(Attachment::decode(&wrong).is_err());
    }
}
