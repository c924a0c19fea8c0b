//! [`CheckpointStore`]: checkpoints on disk, content-addressed.
//!
//! ```text
//! <root>/<id>/manifest.bin           envelope-encoded, signed CheckpointManifest
//! <root>/<id>/blob                   the weight blob; sha256(blob) == id
//! <root>/.tmp-<id>-<pid>-<n>/        a checkpoint being written (invisible; removed by `open`
//!                                    once process <pid> is gone)
//! <root>/.tmp-del-<id>-<pid>-<n>/    a checkpoint being removed (same)
//! <root>/.partial/<id>/              a fetch in progress (see the fetcher): manifest.bin, blob.part
//! ```
//!
//! **Visibility.** A checkpoint exists iff `<root>/<id>/manifest.bin` exists, its id matches the
//! directory name and `blob` has the manifest's size. Both files are written and fsynced inside a
//! `.tmp-*` directory that is then renamed to `<root>/<id>` (and `<root>` fsynced), so a crash
//! at any point leaves either no checkpoint or a complete one. A manifest is updated (new eval
//! results) by writing a temporary file and renaming it over `manifest.bin`, so it always exists.
//!
//! **Bounded reads.** `manifest.bin` is refused beyond the Document size limit before it is read;
//! chunk indices are checked against the manifest; a chunk is read alone (positional read) and
//! checked against its sha256 before it is handed out, so a holder with bit rot refuses to
//! serve bad data instead of spreading it.

use std::collections::HashSet;
use std::fs::{self, File};
use std::io::ErrorKind;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::error::{Result, TransferError};
use super::fsutil;
use super::signing::TrainerKey;
use crate::envelope::HEADER_LEN;
use crate::ids::CheckpointId;
use crate::kind::{Kind, SizeClass, Validate};
use crate::messages::{
    CHECKPOINT_FORMAT_VERSION, CheckpointManifest, EvalSummary, MAX_CHUNK_SIZE, ManifestContent, WireActionStats,
    WirePrior,
};

/// Name of the manifest file in a checkpoint directory.
pub const MANIFEST_FILE: &str = "manifest.bin";
/// Name of the blob file in a checkpoint directory.
pub const BLOB_FILE: &str = "blob";
/// Directory under the store root holding fetches in progress.
pub const PARTIAL_DIR: &str = ".partial";
/// Prefix of temporary directories under the store root.
pub const TMP_PREFIX: &str = ".tmp-";
/// A reasonable chunk size: 4 MiB (a lost chunk costs little to refetch, and a 1 GiB blob needs
/// only 8 KiB of chunk hashes in its manifest).
pub const DEFAULT_CHUNK_SIZE: u32 = 4 << 20;

/// Largest `manifest.bin` the store reads: an envelope with a Document-class body.
pub(crate) const MAX_MANIFEST_FILE: usize = HEADER_LEN + SizeClass::Document.limit();

/// Everything of a [`ManifestContent`] that the publisher decides; the store derives the rest
/// (`id`, `chunk_size`, `total_size`, `chunk_sha256`, `signer`, `format_version`) from the blob
/// and the key.
#[derive(Debug, Clone, PartialEq)]
pub struct ManifestDraft {
    /// See [`ManifestContent::parent`].
    pub parent: Option<CheckpointId>,
    /// See [`ManifestContent::model_config_json`].
    pub model_config_json: String,
    /// See [`ManifestContent::action_stats`].
    pub action_stats: WireActionStats,
    /// See [`ManifestContent::prior`].
    pub prior: WirePrior,
    /// See [`ManifestContent::step`].
    pub step: u64,
    /// See [`ManifestContent::epoch`].
    pub epoch: u64,
    /// See [`ManifestContent::loader_cursor`].
    pub loader_cursor: Vec<u8>,
    /// See [`ManifestContent::eval`].
    pub eval: Option<EvalSummary>,
    /// See [`ManifestContent::created_at_ms`].
    pub created_at_ms: u64,
}

/// The sha256 of each `chunk_size` piece of `blob` (the last may be shorter).
pub fn chunk_hashes(blob: &[u8], chunk_size: u32) -> Vec<[u8; 32]> {
    blob.chunks(chunk_size.max(1) as usize).map(|c| Sha256::digest(c).into()).collect()
}

/// Byte offset and length of chunk `index` of `content`, or `None` beyond the last chunk.
pub fn chunk_range(content: &ManifestContent, index: u64) -> Option<(u64, usize)> {
    if index >= content.chunk_count() {
        return None;
    }
    let offset = index * u64::from(content.chunk_size);
    let len = (content.total_size - offset).min(u64::from(content.chunk_size));
    Some((offset, len as usize))
}

/// The result of hashing a blob file chunk by chunk.
pub(crate) struct BlobScan {
    /// Whether chunk `i` matches `chunk_sha256[i]`.
    pub chunk_ok: Vec<bool>,
    /// sha256 of the whole file, if asked for.
    pub sha256: Option<[u8; 32]>,
}

/// Hashes `file` chunk by chunk against `content` (one chunk-sized buffer; a short file reads
/// as mismatching chunks, not an error).
pub(crate) fn scan_blob(file: &File, path: &Path, content: &ManifestContent, whole: bool) -> Result<BlobScan> {
    let len = file.metadata().map_err(|e| TransferError::io("stat", path, e))?.len();
    let mut buf = vec![0u8; (content.chunk_size as usize).min(content.total_size as usize)];
    let mut total = whole.then(Sha256::new);
    let mut chunk_ok = Vec::with_capacity(content.chunk_sha256.len());
    for (index, expected) in content.chunk_sha256.iter().enumerate() {
        let Some((offset, n)) = chunk_range(content, index as u64) else { break };
        if offset + n as u64 > len {
            chunk_ok.push(false);
            total = None;
            continue;
        }
        let buf = &mut buf[..n];
        file.read_exact_at(buf, offset).map_err(|e| TransferError::io("read", path, e))?;
        if let Some(t) = total.as_mut() {
            t.update(&*buf);
        }
        chunk_ok.push(Sha256::digest(&*buf).as_slice() == expected);
    }
    Ok(BlobScan { chunk_ok, sha256: total.map(|t| t.finalize().into()) })
}

/// Checkpoints on disk; see the module docs for the layout. Cheap to clone (a path).
#[derive(Debug, Clone)]
pub struct CheckpointStore {
    root: PathBuf,
}

impl CheckpointStore {
    /// Opens (creating if needed) the store at `root`, and removes what crashed writers left:
    /// temporary directories and manifest files of processes that no longer run, and partial
    /// fetches of checkpoints that are complete.
    pub fn open(root: impl Into<PathBuf>) -> Result<Self> {
        let root = root.into();
        fs::create_dir_all(&root).map_err(|e| TransferError::io("create directory", &root, e))?;
        let store = Self { root };
        store.clean()?;
        Ok(store)
    }

    fn clean(&self) -> Result<()> {
        let entries = fs::read_dir(&self.root).map_err(|e| TransferError::io("list", &self.root, e))?;
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let path = entry.path();
            if name.starts_with(TMP_PREFIX) {
                if fsutil::tmp_owner(&name).is_some_and(fsutil::owner_alive) {
                    continue;
                }
                tracing::info!(path = %path.display(), "removing a checkpoint write left by a crashed process");
                remove_any(&path);
            } else if let Ok(id) = CheckpointId::new(name.as_str()) {
                // Manifest updates interrupted by a crash.
                for file in fs::read_dir(&path).into_iter().flatten().flatten() {
                    let f = file.file_name().to_string_lossy().into_owned();
                    if f.starts_with(&format!("{MANIFEST_FILE}.tmp-"))
                        && !fsutil::tmp_owner(&f).is_some_and(fsutil::owner_alive)
                    {
                        let _ = fs::remove_file(file.path());
                    }
                }
                let partial = self.partial_dir(&id);
                if partial.exists() && self.contains(&id) {
                    remove_any(&partial);
                }
            }
        }
        Ok(())
    }

    /// The store's root directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    fn dir(&self, id: &CheckpointId) -> PathBuf {
        self.root.join(id.as_str())
    }

    /// Where a fetch of `id` into this store keeps its partial state.
    pub fn partial_dir(&self, id: &CheckpointId) -> PathBuf {
        self.root.join(PARTIAL_DIR).join(id.as_str())
    }

    /// Reads and checks one entry: manifest decodes, names this id, blob has its size.
    fn load(&self, id: &CheckpointId) -> Result<CheckpointManifest> {
        let dir = self.dir(id);
        let path = dir.join(MANIFEST_FILE);
        let bytes = match fsutil::read_bounded(&path, MAX_MANIFEST_FILE) {
            Err(TransferError::Io { source, .. }) if source.kind() == ErrorKind::NotFound => {
                return Err(TransferError::NotFound { id: id.clone() });
            }
            other => other?,
        };
        let manifest: CheckpointManifest = crate::decode(&bytes)?;
        if &manifest.content.id != id {
            return Err(TransferError::IdMismatch { expected: id.clone(), got: manifest.content.id });
        }
        let blob = dir.join(BLOB_FILE);
        let len = fs::metadata(&blob).map_err(|e| TransferError::io("stat", &blob, e))?.len();
        if len != manifest.content.total_size {
            let reason = format!("blob is {len} bytes, manifest says {}", manifest.content.total_size);
            return Err(TransferError::BlobMismatch { id: id.clone(), reason });
        }
        Ok(manifest)
    }

    /// Whether `id` is (visibly, completely) in the store.
    pub fn contains(&self, id: &CheckpointId) -> bool {
        self.load(id).is_ok()
    }

    /// The manifest of `id` ([`TransferError::NotFound`] if absent; other errors if its entry
    /// is damaged).
    pub fn manifest(&self, id: &CheckpointId) -> Result<CheckpointManifest> {
        self.load(id)
    }

    /// Every checkpoint, oldest first (by step, then creation time, then id). Entries that do not
    /// load (undecodable manifest, wrong size blob, ...) are skipped with a warning.
    pub fn list(&self) -> Result<Vec<CheckpointManifest>> {
        let entries = fs::read_dir(&self.root).map_err(|e| TransferError::io("list", &self.root, e))?;
        let mut out = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|e| TransferError::io("list", &self.root, e))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') {
                continue;
            }
            let Ok(id) = CheckpointId::new(name.as_str()) else {
                tracing::warn!(name, root = %self.root.display(), "ignoring a foreign entry in the checkpoint store");
                continue;
            };
            match self.load(&id) {
                Ok(m) => out.push(m),
                Err(TransferError::NotFound { .. }) => {
                    tracing::warn!(%id, "skipping a checkpoint directory without a manifest")
                }
                Err(error) => tracing::warn!(%id, %error, "skipping a damaged checkpoint"),
            }
        }
        out.sort_by(|a, b| {
            let key = |m: &CheckpointManifest| (m.content.step, m.content.created_at_ms, m.content.id.clone());
            key(a).cmp(&key(b))
        });
        Ok(out)
    }

    /// Path of the blob of `id` (which is in the store).
    pub fn blob_path(&self, id: &CheckpointId) -> Result<PathBuf> {
        self.load(id)?;
        Ok(self.dir(id).join(BLOB_FILE))
    }

    /// Chunk `index` of `id`: reads only that range, and refuses
    /// ([`TransferError::BlobMismatch`]) a chunk whose sha256 is not the manifest's.
    pub fn read_chunk(&self, id: &CheckpointId, index: u32) -> Result<Vec<u8>> {
        let manifest = self.load(id)?;
        let content = &manifest.content;
        let (offset, len) = chunk_range(content, u64::from(index)).ok_or_else(|| TransferError::ChunkOutOfRange {
            id: id.clone(),
            index: u64::from(index),
            chunks: content.chunk_count(),
        })?;
        let path = self.dir(id).join(BLOB_FILE);
        let file = File::open(&path).map_err(|e| TransferError::io("open", &path, e))?;
        let mut buf = vec![0u8; len];
        file.read_exact_at(&mut buf, offset).map_err(|e| TransferError::io("read", &path, e))?;
        if Sha256::digest(&buf).as_slice() != content.chunk_sha256[index as usize] {
            let reason = format!("stored chunk {index} does not match its sha256 (disk corruption?)");
            return Err(TransferError::BlobMismatch { id: id.clone(), reason });
        }
        Ok(buf)
    }

    /// The checkpoint a command line names — `latest` (the last of [`list`](Self::list)) or a
    /// full id — with its blob re-hashed against the manifest and read: what a command loads is
    /// what was signed.
    pub fn read_verified(&self, spec: &str) -> Result<(CheckpointManifest, Vec<u8>)> {
        let id = if spec == "latest" {
            self.list()?
                .pop()
                .map(|m| m.content.id)
                .ok_or_else(|| TransferError::EmptyStore { root: self.root.clone() })?
        } else {
            CheckpointId::new(spec)?
        };
        let manifest = self.verify_blob(&id)?;
        let path = self.dir(&id).join(BLOB_FILE);
        let blob = fs::read(&path).map_err(|e| TransferError::io("read", &path, e))?;
        Ok((manifest, blob))
    }

    /// Re-hashes the whole blob of `id` against the manifest (every chunk and the id).
    pub fn verify_blob(&self, id: &CheckpointId) -> Result<CheckpointManifest> {
        let manifest = self.load(id)?;
        let path = self.dir(id).join(BLOB_FILE);
        let file = File::open(&path).map_err(|e| TransferError::io("open", &path, e))?;
        let scan = scan_blob(&file, &path, &manifest.content, true)?;
        if let Some(bad) = scan.chunk_ok.iter().position(|ok| !ok) {
            return Err(TransferError::BlobMismatch { id: id.clone(), reason: format!("chunk {bad} does not match") });
        }
        if scan.sha256.map(|h| CheckpointId::from_sha256(&h)).as_ref() != Some(id) {
            return Err(TransferError::BlobMismatch { id: id.clone(), reason: "blob sha256 is not the id".into() });
        }
        Ok(manifest)
    }

    /// Adds `blob` as a checkpoint: computes its id, chunk hashes and sizes, signs the manifest
    /// with `key` and writes both atomically. Idempotent: if the blob is already stored, returns
    /// the stored manifest unchanged (use [`CheckpointStore::update_manifest`] to change it).
    pub fn publish(
        &self,
        blob: &[u8],
        draft: ManifestDraft,
        chunk_size: u32,
        key: &TrainerKey,
    ) -> Result<CheckpointManifest> {
        if chunk_size == 0 || chunk_size > MAX_CHUNK_SIZE {
            let reason = format!("is {chunk_size}, must be 1..={MAX_CHUNK_SIZE}");
            return Err(crate::messages::invalid(Kind::CheckpointManifest, "content.chunk_size", reason).into());
        }
        let id = CheckpointId::from_sha256(&Sha256::digest(blob).into());
        if let Ok(existing) = self.load(&id) {
            return Ok(existing);
        }
        let content = ManifestContent {
            format_version: CHECKPOINT_FORMAT_VERSION,
            id: id.clone(),
            parent: draft.parent,
            model_config_json: draft.model_config_json,
            action_stats: draft.action_stats,
            prior: draft.prior,
            step: draft.step,
            epoch: draft.epoch,
            loader_cursor: draft.loader_cursor,
            eval: draft.eval,
            chunk_size,
            total_size: blob.len() as u64,
            chunk_sha256: chunk_hashes(blob, chunk_size),
            created_at_ms: draft.created_at_ms,
            signer: [0; 32],
        };
        check_chunk_count(&content)?;
        let manifest = key.sign(content)?;
        let bytes = crate::encode(&manifest)?;
        match self.install(&id, &bytes, |path| fsutil::write_new(path, blob, 0o644))? {
            true => Ok(manifest),
            false => self.load(&id),
        }
    }

    /// Moves an already verified blob file (sha256 == id, every chunk checked, as the fetcher
    /// does) into the store with `manifest`, atomically. Checks the manifest and the file size,
    /// not the hash. Does nothing if the checkpoint is already stored (the file is then left in
    /// place). `blob_file` should be on the store's filesystem (else it is copied).
    pub fn insert_verified(&self, manifest: &CheckpointManifest, blob_file: &Path) -> Result<()> {
        manifest.validate()?;
        let id = &manifest.content.id;
        if self.contains(id) {
            return Ok(());
        }
        let len = fs::metadata(blob_file).map_err(|e| TransferError::io("stat", blob_file, e))?.len();
        if len != manifest.content.total_size {
            let reason = format!("blob file is {len} bytes, manifest says {}", manifest.content.total_size);
            return Err(TransferError::BlobMismatch { id: id.clone(), reason });
        }
        let bytes = crate::encode(manifest)?;
        self.install(id, &bytes, |dest| match fs::rename(blob_file, dest) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == ErrorKind::CrossesDevices => {
                fs::copy(blob_file, dest).map_err(|e| TransferError::io("copy", dest, e))?;
                File::open(dest).and_then(|f| f.sync_all()).map_err(|e| TransferError::io("fsync", dest, e))
            }
            Err(e) => Err(TransferError::io("rename", dest, e)),
        })?;
        Ok(())
    }

    /// Writes a checkpoint directory in a temporary directory and renames it into place.
    /// Returns false if a complete entry for `id` appeared meanwhile (the new one is dropped).
    fn install(&self, id: &CheckpointId, manifest: &[u8], put_blob: impl FnOnce(&Path) -> Result<()>) -> Result<bool> {
        let tmp = self.root.join(format!("{TMP_PREFIX}{id}-{}", fsutil::tmp_suffix()));
        fs::create_dir(&tmp).map_err(|e| TransferError::io("create directory", &tmp, e))?;
        let written = put_blob(&tmp.join(BLOB_FILE))
            .and_then(|()| fsutil::write_new(&tmp.join(MANIFEST_FILE), manifest, 0o644))
            .and_then(|()| fsutil::fsync_dir(&tmp));
        if let Err(e) = written {
            remove_any(&tmp);
            return Err(e);
        }
        let dest = self.dir(id);
        if dest.symlink_metadata().is_ok() {
            if self.load(id).is_ok() {
                remove_any(&tmp);
                return Ok(false);
            }
            // A damaged or half-removed entry: replace it.
            tracing::warn!(%id, "replacing a damaged checkpoint directory");
            self.discard(id)?;
        }
        if let Err(e) = fs::rename(&tmp, &dest) {
            remove_any(&tmp);
            if self.load(id).is_ok() {
                return Ok(false); // a concurrent writer won
            }
            return Err(TransferError::io("rename", &dest, e));
        }
        fsutil::fsync_dir(&self.root)?;
        Ok(true)
    }

    /// Makes `<root>/<id>` disappear atomically (rename to a `.tmp-del-*` name), then deletes it.
    fn discard(&self, id: &CheckpointId) -> Result<bool> {
        let dir = self.dir(id);
        let trash = self.root.join(format!("{TMP_PREFIX}del-{id}-{}", fsutil::tmp_suffix()));
        match fs::rename(&dir, &trash) {
            Ok(()) => {}
            Err(e) if e.kind() == ErrorKind::NotFound => return Ok(false),
            Err(e) => return Err(TransferError::io("rename", &dir, e)),
        }
        fsutil::fsync_dir(&self.root)?;
        remove_any(&trash);
        Ok(true)
    }

    /// Removes `id`; returns whether it was there. Atomic: readers see it complete or gone.
    pub fn remove(&self, id: &CheckpointId) -> Result<bool> {
        self.discard(id)
    }

    /// Re-signs `id`'s manifest with `content` (typically with new eval results) and replaces
    /// it atomically. The fields fixed by the blob (`id`, `format_version`, `chunk_size`,
    /// `total_size`, `chunk_sha256`) must be unchanged ([`TransferError::ImmutableField`]).
    pub fn update_manifest(
        &self,
        id: &CheckpointId,
        content: ManifestContent,
        key: &TrainerKey,
    ) -> Result<CheckpointManifest> {
        let old = self.load(id)?.content;
        if &content.id != id {
            return Err(TransferError::IdMismatch { expected: id.clone(), got: content.id });
        }
        let fixed: [(&'static str, bool); 4] = [
            ("format_version", old.format_version == content.format_version),
            ("chunk_size", old.chunk_size == content.chunk_size),
            ("total_size", old.total_size == content.total_size),
            ("chunk_sha256", old.chunk_sha256 == content.chunk_sha256),
        ];
        if let Some((field, _)) = fixed.iter().find(|(_, same)| !same) {
            return Err(TransferError::ImmutableField { id: id.clone(), field });
        }
        let manifest = key.sign(content)?;
        let bytes = crate::encode(&manifest)?;
        fsutil::replace(&self.dir(id).join(MANIFEST_FILE), &bytes, 0o644)?;
        Ok(manifest)
    }

    /// Retention: keeps the newest `keep_last` checkpoints (by the order of
    /// [`CheckpointStore::list`]) and every one in `keep` (the deployed, the best, a parent
    /// being fine-tuned), removes the rest; returns the removed ids, oldest first.
    pub fn prune(&self, keep_last: usize, keep: &HashSet<CheckpointId>) -> Result<Vec<CheckpointId>> {
        let all = self.list()?;
        let old = all.len().saturating_sub(keep_last);
        let mut removed = Vec::new();
        for m in &all[..old] {
            let id = &m.content.id;
            if !keep.contains(id) && self.remove(id)? {
                removed.push(id.clone());
            }
        }
        Ok(removed)
    }
}

/// Chunk indices are `u32` on the wire.
pub(crate) fn check_chunk_count(content: &ManifestContent) -> Result<()> {
    if content.chunk_count() > u64::from(u32::MAX) + 1 {
        let reason = format!("{} chunks exceed the u32 chunk index", content.chunk_count());
        return Err(crate::messages::invalid(Kind::CheckpointManifest, "content.chunk_size", reason).into());
    }
    Ok(())
}

/// Best-effort removal of a file or directory tree (logged, never fatal).
pub(crate) fn remove_any(path: &Path) {
    let result = match path.symlink_metadata() {
        Ok(m) if m.is_dir() => fs::remove_dir_all(path),
        Ok(_) => fs::remove_file(path),
        Err(_) => return,
    };
    if let Err(error) = result {
        tracing::warn!(path = %path.display(), %error, "cannot remove");
    }
}
