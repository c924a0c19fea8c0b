//! Caps applied to everything read from disk.
//!
//! Episode files arrive from robots, other labs and old bags; any declared length may be a
//! lie. Readers compare each declared size with these caps (and with the bytes actually left
//! in the file) before allocating, so a hostile file costs a typed error, not memory.

use crate::error::{Error, Result};

/// Upper bounds for sizes and counts met while reading MCAP files, images and pickles.
///
/// The defaults are far above what navifleet writes (160×120 JPEGs, 256 KiB chunks) and
/// what GNM-style datasets hold, and far below what would hurt a 24 GiB machine.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReadLimits {
    /// Largest top-level MCAP record in bytes (a chunk is one record). Default 256 MiB.
    pub max_record_bytes: u64,
    /// Largest decompressed chunk in bytes. Default 256 MiB.
    pub max_chunk_bytes: u64,
    /// Largest single message payload in bytes (a raw 4K RGB image is 25 MB). Default 64 MiB.
    pub max_message_bytes: u64,
    /// Largest metadata or schema record in bytes. Default 1 MiB.
    pub max_small_record_bytes: u64,
    /// Most frames in one episode (about 70 h at 4 Hz). Default 1,000,000.
    pub max_frames: usize,
    /// Most messages read from one bag during import. Default 50,000,000.
    pub max_messages: u64,
    /// Most channels or schemas in one file. Default 4096.
    pub max_channels: usize,
    /// Largest image width or height in pixels. Default 8192.
    pub max_image_side: u32,
    /// Largest `traj_data.pkl` in bytes. Default 512 MiB.
    pub max_pickle_bytes: u64,
}

impl Default for ReadLimits {
    fn default() -> Self {
        ReadLimits {
            max_record_bytes: 256 << 20,
            max_chunk_bytes: 256 << 20,
            max_message_bytes: 64 << 20,
            max_small_record_bytes: 1 << 20,
            max_frames: 1_000_000,
            max_messages: 50_000_000,
            max_channels: 4096,
            max_image_side: 8192,
            max_pickle_bytes: 512 << 20,
        }
    }
}

impl ReadLimits {
    /// Rejects zero caps, which would make every file unreadable and hide the real problem.
    pub fn validate(&self) -> Result<()> {
        let nonzero: [(&'static str, u64); 9] = [
            ("max_record_bytes", self.max_record_bytes),
            ("max_chunk_bytes", self.max_chunk_bytes),
            ("max_message_bytes", self.max_message_bytes),
            ("max_small_record_bytes", self.max_small_record_bytes),
            ("max_frames", self.max_frames as u64),
            ("max_messages", self.max_messages),
            ("max_channels", self.max_channels as u64),
            ("max_image_side", u64::from(self.max_image_side)),
            ("max_pickle_bytes", self.max_pickle_bytes),
        ];
        for (field, value) in nonzero {
            if value == 0 {
                return Err(Error::config("ReadLimits", field, "must be > 0"));
            }
        }
        if self.max_image_side > u32::from(u16::MAX) {
            return Err(Error::config("ReadLimits", "max_image_side", "must be <= 65535 (JPEG cannot hold more)"));
        }
        Ok(())
    }

    /// Bytes the image decoder may allocate: one RGBA frame of the largest allowed size.
    pub(crate) fn max_image_alloc(&self) -> u64 {
        let side = u64::from(self.max_image_side);
        side * side * 4
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_zero_is_rejected() {
        assert!(ReadLimits::default().validate().is_ok());
        let bad = ReadLimits { max_frames: 0, ..ReadLimits::default() };
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("max_frames"), "{err}");
    }
}
