//! The sidecar of a finished spooled episode: `<id>.mcap.json` next to `<id>.mcap`, written
//! atomically once the episode file is final. It holds what the uploader offers (hash, size,
//! outcome) so an agent restart does not re-hash every file; the file's presence is what makes
//! an episode "finished" (an `.mcap` without one is re-hashed and gets a rebuilt sidecar).

use std::io::Read;
use std::path::{Path, PathBuf};

use navifleet_protocol::{CheckpointId, EpisodeId};
use serde::{Deserialize, Serialize};

use super::SpooledEpisode;
use super::error::{Result, SpoolError};

/// Version of the sidecar format this build writes and reads.
pub const SIDECAR_VERSION: u32 = 1;
/// Suffix appended to the episode file name.
pub const SIDECAR_SUFFIX: &str = ".json";
/// Largest sidecar read: a real one is a few hundred bytes.
const MAX_SIDECAR_BYTES: u64 = 16 << 10;

/// The sidecar's JSON form.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SidecarFile {
    version: u32,
    episode: EpisodeId,
    sha256: String,
    size: u64,
    success: bool,
    interventions: u32,
    checkpoint: Option<CheckpointId>,
    recovered: bool,
    finished_at_ms: u64,
}

/// A sidecar's content: a spooled episode minus its path.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Sidecar {
    pub episode: EpisodeId,
    pub sha256: [u8; 32],
    pub size: u64,
    pub success: bool,
    pub interventions: u32,
    pub checkpoint: Option<CheckpointId>,
    pub recovered: bool,
    /// When the episode became pending (ms since the Unix epoch): the offer order.
    pub finished_at_ms: u64,
}

impl Sidecar {
    /// The spooled episode this sidecar describes, stored at `path`.
    pub(crate) fn to_spooled(&self, path: PathBuf) -> SpooledEpisode {
        SpooledEpisode {
            episode: self.episode.clone(),
            path,
            sha256: self.sha256,
            size: self.size,
            success: self.success,
            interventions: self.interventions,
            checkpoint: self.checkpoint.clone(),
            recovered: self.recovered,
            finished_at_ms: self.finished_at_ms,
        }
    }
}

/// Where the sidecar of the episode file `mcap` lives.
pub(crate) fn sidecar_path(mcap: &Path) -> PathBuf {
    let mut s = mcap.as_os_str().to_owned();
    s.push(SIDECAR_SUFFIX);
    PathBuf::from(s)
}

/// Writes `sidecar` for the episode file `mcap` atomically (temp, fsync, rename, fsync dir).
pub(crate) fn write(mcap: &Path, sidecar: &Sidecar) -> Result<()> {
    let file = SidecarFile {
        version: SIDECAR_VERSION,
        episode: sidecar.episode.clone(),
        sha256: hex::encode(sidecar.sha256),
        size: sidecar.size,
        success: sidecar.success,
        interventions: sidecar.interventions,
        checkpoint: sidecar.checkpoint.clone(),
        recovered: sidecar.recovered,
        finished_at_ms: sidecar.finished_at_ms,
    };
    let path = sidecar_path(mcap);
    let bytes = serde_json::to_vec_pretty(&file)
        .map_err(|e| SpoolError::io("encode sidecar", &path, std::io::Error::other(e)))?;
    navifleet_dataset::write_atomic(&path, &bytes).map_err(|e| SpoolError::episode(sidecar.episode.as_str(), e))
}

/// Reads the sidecar at `path`; every malformed field is an error naming it (the caller then
/// rebuilds the sidecar from the episode file).
pub(crate) fn read(path: &Path) -> Result<Sidecar> {
    let bad = |reason: String| SpoolError::io("parse sidecar", path, std::io::Error::other(reason));
    let f = std::fs::File::open(path).map_err(|e| SpoolError::io("open", path, e))?;
    let mut bytes = Vec::new();
    f.take(MAX_SIDECAR_BYTES + 1).read_to_end(&mut bytes).map_err(|e| SpoolError::io("read", path, e))?;
    if bytes.len() as u64 > MAX_SIDECAR_BYTES {
        return Err(bad(format!("larger than {MAX_SIDECAR_BYTES} bytes")));
    }
    let file: SidecarFile = serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))?;
    if file.version != SIDECAR_VERSION {
        return Err(bad(format!("version {} (this build reads {SIDECAR_VERSION})", file.version)));
    }
    let mut sha256 = [0u8; 32];
    hex::decode_to_slice(&file.sha256, &mut sha256).map_err(|e| bad(format!("sha256: {e}")))?;
    Ok(Sidecar {
        episode: file.episode,
        sha256,
        size: file.size,
        success: file.success,
        interventions: file.interventions,
        checkpoint: file.checkpoint,
        recovered: file.recovered,
        finished_at_ms: file.finished_at_ms,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Sidecar {
        Sidecar {
            episode: EpisodeId::new("r1-1700000000000-0").unwrap(),
            sha256: [0xab; 32],
            size: 1234,
            success: true,
            interventions: 2,
            checkpoint: Some(CheckpointId::from_sha256(&[1; 32])),
            recovered: false,
            finished_at_ms: 1_700_000_000_123,
        }
    }

    #[test]
    fn round_trips_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let mcap = dir.path().join("r1-1700000000000-0.mcap");
        write(&mcap, &sample()).unwrap();
        assert_eq!(read(&sidecar_path(&mcap)).unwrap(), sample());
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, ["r1-1700000000000-0.mcap.json"]);
    }

    #[test]
    fn malformed_sidecars_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.mcap.json");
        for bad in [
            "not json".to_string(),
            r#"{"version":1}"#.to_string(),
            serde_json::to_string(&serde_json::json!({"version": 2, "episode": "e", "sha256": "00".repeat(32),
                "size": 1, "success": false, "interventions": 0, "checkpoint": null, "recovered": false,
                "finished_at_ms": 0}))
            .unwrap(),
            serde_json::to_string(&serde_json::json!({"version": 1, "episode": "e", "sha256": "zz",
                "size": 1, "success": false, "interventions": 0, "checkpoint": null, "recovered": false,
                "finished_at_ms": 0}))
            .unwrap(),
            serde_json::to_string(&serde_json::json!({"version": 1, "episode": "a/b", "sha256": "00".repeat(32),
                "size": 1, "success": false, "interventions": 0, "checkpoint": null, "recovered": false,
                "finished_at_ms": 0}))
            .unwrap(),
            " ".repeat(MAX_SIDECAR_BYTES as usize + 1),
        ] {
            std::fs::write(&p, &bad).unwrap();
            assert!(read(&p).is_err(), "{bad:.80}");
        }
    }
}
