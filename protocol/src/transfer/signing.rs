//! Trainer keys and manifest signatures (ed25519).
//!
//! The trainer holds a [`TrainerKey`] and signs every [`CheckpointManifest`]; fetchers hold a
//! [`TrustedKeys`] set and accept a manifest only if its signer is in the set and the signature
//! verifies over [`CheckpointManifest::signing_bytes`]. Since the manifest carries the blob's
//! sha256 (the id) and every chunk's sha256, one signature authenticates every byte of the
//! checkpoint, whoever served it.
//!
//! # Key files
//!
//! ```text
//! navifleet-trainer-secret-key v1      (mode 0600; a warning is logged if group/world can read it)
//! <64 hex digits: the ed25519 secret seed>
//!
//! navifleet-trainer-public-key v1      (the header line is optional when loading)
//! <64 hex digits: the ed25519 public key>
//! ```
//!
//! Both are written atomically and never overwrite an existing file: losing a trainer key by
//! accident means every robot must be re-provisioned.

use std::collections::HashMap;
use std::fmt;
use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::str::FromStr;

use ed25519_dalek::{Signature, Signer, SigningKey, VerifyingKey};

use super::error::{Result, TransferError};
use super::fsutil;
use crate::kind::Validate;
use crate::messages::{CheckpointManifest, ManifestContent};

/// First line of a secret key file.
pub const SECRET_KEY_HEADER: &str = "navifleet-trainer-secret-key v1";
/// First line of a public key file.
pub const PUBLIC_KEY_HEADER: &str = "navifleet-trainer-public-key v1";
/// Key files are tiny; anything bigger is not one.
const MAX_KEY_FILE: usize = 4096;

/// The trainer's ed25519 secret key. `Debug` shows only the public half.
pub struct TrainerKey {
    signing: SigningKey,
}

impl fmt::Debug for TrainerKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TrainerKey").field("public", &self.public().to_string()).finish_non_exhaustive()
    }
}

impl TrainerKey {
    /// A new key from 32 bytes of the OS CSPRNG.
    pub fn generate() -> Result<Self> {
        let mut seed = [0u8; 32];
        getrandom::fill(&mut seed).map_err(|e| TransferError::Random { reason: e.to_string() })?;
        Ok(Self { signing: SigningKey::from_bytes(&seed) })
    }

    /// The key for a 32-byte secret seed (tests, HSM export).
    pub fn from_seed(seed: &[u8; 32]) -> Self {
        Self { signing: SigningKey::from_bytes(seed) }
    }

    /// Writes the key to a new file `path` with mode 0600, atomically; refuses to overwrite an
    /// existing file ([`TransferError::KeyFileExists`]).
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = format!("{SECRET_KEY_HEADER}\n{}\n", hex::encode(self.signing.to_bytes()));
        fsutil::write_no_overwrite(path, text.as_bytes(), 0o600)
    }

    /// Reads a key written by [`TrainerKey::save`]. Logs a warning if the file is readable by
    /// group or others.
    pub fn load(path: &Path) -> Result<Self> {
        let meta = std::fs::metadata(path).map_err(|e| TransferError::io("stat", path, e))?;
        let mode = meta.permissions().mode();
        if mode & 0o077 != 0 {
            tracing::warn!(
                path = %path.display(),
                mode = format!("{:o}", mode & 0o777),
                "trainer secret key file is accessible by group or others; chmod 600 it"
            );
        }
        let seed = parse_key_file(path, SECRET_KEY_HEADER, true)?;
        Ok(Self::from_seed(&seed))
    }

    /// The public half, to give to fetchers.
    pub fn public(&self) -> PublicKey {
        PublicKey { key: self.signing.verifying_key() }
    }

    /// Signs `content` after setting its `signer` to this key: a manifest that
    /// [`TrustedKeys::verify`] accepts wherever this key is trusted.
    pub fn sign(&self, mut content: ManifestContent) -> Result<CheckpointManifest> {
        content.signer = self.public().to_bytes();
        let mut manifest = CheckpointManifest { content, signature: [0; 64] };
        let bytes = manifest.signing_bytes()?;
        manifest.signature = self.signing.sign(&bytes).to_bytes();
        Ok(manifest)
    }
}

/// Parses `<header>\n<64 hex>\n` (the header optional unless `header_required`).
fn parse_key_file(path: &Path, header: &str, header_required: bool) -> Result<[u8; 32]> {
    let bad = |reason: String| TransferError::KeyFile { path: path.to_path_buf(), reason };
    let bytes = fsutil::read_bounded(path, MAX_KEY_FILE).map_err(|e| match e {
        TransferError::Protocol(crate::Error::TooLarge { len, .. }) => bad(format!("{len} bytes is too large")),
        other => other,
    })?;
    let text = String::from_utf8(bytes).map_err(|_| bad("is not UTF-8 text".into()))?;
    let mut lines = text.lines().map(str::trim).filter(|l| !l.is_empty());
    let first = lines.next().ok_or_else(|| bad("is empty".into()))?;
    let hex_line = if first == header {
        lines.next().ok_or_else(|| bad("has a header but no key line".into()))?
    } else if header_required || first.starts_with("navifleet-") {
        return Err(bad(format!("first line is {first:?}, expected {header:?}")));
    } else {
        first
    };
    if let Some(extra) = lines.next() {
        return Err(bad(format!("unexpected line after the key: {extra:?}")));
    }
    decode_hex32(hex_line).map_err(bad)
}

fn decode_hex32(text: &str) -> std::result::Result<[u8; 32], String> {
    let mut out = [0u8; 32];
    if text.len() != 64 {
        return Err(format!("key is {} characters, expected 64 hex digits", text.len()));
    }
    hex::decode_to_slice(text, &mut out).map_err(|e| format!("key is not hex: {e}"))?;
    Ok(out)
}

/// An ed25519 public key; text form: 64 lowercase hex digits.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct PublicKey {
    key: VerifyingKey,
}

impl PublicKey {
    /// The key from its 32 bytes; fails unless they encode a curve point.
    pub fn from_bytes(bytes: &[u8; 32]) -> Result<Self> {
        VerifyingKey::from_bytes(bytes)
            .map(|key| Self { key })
            .map_err(|e| TransferError::InvalidPublicKey { reason: e.to_string() })
    }

    /// The 32 bytes (as in [`ManifestContent::signer`]).
    pub fn to_bytes(&self) -> [u8; 32] {
        self.key.to_bytes()
    }

    /// Writes `<PUBLIC_KEY_HEADER>\n<hex>\n` to a new file `path` (mode 0644), atomically;
    /// refuses to overwrite an existing file.
    pub fn save(&self, path: &Path) -> Result<()> {
        fsutil::write_no_overwrite(path, format!("{PUBLIC_KEY_HEADER}\n{self}\n").as_bytes(), 0o644)
    }

    /// Reads a public key file: the format of [`PublicKey::save`], or a bare hex line.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = parse_key_file(path, PUBLIC_KEY_HEADER, false)?;
        Self::from_bytes(&bytes).map_err(|e| TransferError::KeyFile { path: path.to_path_buf(), reason: e.to_string() })
    }
}

impl fmt::Display for PublicKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&hex::encode(self.key.to_bytes()))
    }
}

impl fmt::Debug for PublicKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "PublicKey({self})")
    }
}

impl FromStr for PublicKey {
    type Err = TransferError;
    fn from_str(s: &str) -> Result<Self> {
        let bytes = decode_hex32(s.trim()).map_err(|reason| TransferError::InvalidPublicKey { reason })?;
        Self::from_bytes(&bytes)
    }
}

/// The signers a fetcher accepts.
#[derive(Debug, Clone, Default)]
pub struct TrustedKeys {
    keys: HashMap<[u8; 32], PublicKey>,
}

impl TrustedKeys {
    /// An empty set (trusts nobody).
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds `key`.
    pub fn insert(&mut self, key: PublicKey) {
        self.keys.insert(key.to_bytes(), key);
    }

    /// Adds `key`, builder style.
    pub fn with(mut self, key: PublicKey) -> Self {
        self.insert(key);
        self
    }

    /// A set from public key files (see [`PublicKey::load`]) and hex strings.
    pub fn load<P: AsRef<Path>, S: AsRef<str>>(
        files: impl IntoIterator<Item = P>,
        hex_keys: impl IntoIterator<Item = S>,
    ) -> Result<Self> {
        let mut set = Self::new();
        for file in files {
            set.insert(PublicKey::load(file.as_ref())?);
        }
        for hex in hex_keys {
            set.insert(hex.as_ref().parse()?);
        }
        Ok(set)
    }

    /// Whether `key` is trusted.
    pub fn contains(&self, key: &PublicKey) -> bool {
        self.keys.contains_key(&key.to_bytes())
    }

    /// Number of trusted keys.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// True if no key is trusted (every manifest is refused).
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Accepts `manifest` iff it passes [`Validate`], its signer is trusted
    /// ([`TransferError::UnknownSigner`]) and its signature verifies
    /// ([`TransferError::BadSignature`]; strict verification: no malleable signatures).
    pub fn verify(&self, manifest: &CheckpointManifest) -> Result<()> {
        manifest.validate()?;
        let id = &manifest.content.id;
        let key = self.keys.get(&manifest.content.signer).ok_or_else(|| TransferError::UnknownSigner {
            id: id.clone(),
            signer: hex::encode(manifest.content.signer),
        })?;
        let signature = Signature::from_bytes(&manifest.signature);
        key.key
            .verify_strict(&manifest.signing_bytes()?, &signature)
            .map_err(|_| TransferError::BadSignature { id: id.clone() })
    }
}
