//! Episode provenance, stored as the MCAP metadata record [`META_RECORD`].
//!
//! Flat string keys (not one JSON blob) so `mcap info`, Foxglove and Python readers show
//! them as they are. The writer stores the record once at the start (state `recording`, no
//! outcome) so a crashed file still says where it came from, and again at `finish` with the
//! outcome; readers take the last one.

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::{Error, Result};

/// The episode format version this build writes and reads.
///
/// Bump it when the topic layout or the meaning of a field changes; readers refuse other
/// versions with [`Error::UnsupportedVersion`].
pub const FORMAT_VERSION: u32 = 1;

/// Name of the MCAP metadata record holding [`EpisodeMeta`].
pub const META_RECORD: &str = "navifleet.episode";

/// Where the demonstration came from; training mixes and fine-tuning select on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Source {
    /// The simulator's expert planner.
    SimExpert,
    /// A GNM-layout dataset folder (`traj/N.jpg` + `traj_data.pkl`).
    GnmImport,
    /// A ROS 2 bag.
    RosbagImport,
    /// A robot of the fleet running a navifleet checkpoint.
    Fleet,
}

impl Source {
    /// The metadata spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Source::SimExpert => "sim_expert",
            Source::GnmImport => "gnm_import",
            Source::RosbagImport => "rosbag_import",
            Source::Fleet => "fleet",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        [Source::SimExpert, Source::GnmImport, Source::RosbagImport, Source::Fleet]
            .into_iter()
            .find(|v| v.as_str() == s)
    }
}

/// Life-cycle state of the file, so a consumer can tell a salvaged episode from a clean one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RecordingState {
    /// Written at the start of recording; a file still in this state was not finished.
    Recording,
    /// `EpisodeWriter::finish` completed.
    Finished,
    /// Rebuilt by [`crate::recover`] from the complete chunks of a cut-off file.
    Recovered,
}

impl RecordingState {
    fn as_str(self) -> &'static str {
        match self {
            RecordingState::Recording => "recording",
            RecordingState::Finished => "finished",
            RecordingState::Recovered => "recovered",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        [RecordingState::Recording, RecordingState::Finished, RecordingState::Recovered]
            .into_iter()
            .find(|v| v.as_str() == s)
    }
}

/// Task result of the episode, known only once it ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outcome {
    /// The goal was reached.
    pub success: bool,
    /// Number of collisions.
    pub collisions: u32,
    /// Distance driven in metres.
    pub path_length_m: f64,
}

/// Provenance and constants of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeMeta {
    /// Unique id; also the prefix of every sample id drawn from it. Allowed characters:
    /// ASCII letters, digits and `._-:/@+`, 1–200 of them.
    pub episode_id: String,
    /// Where it came from.
    pub source: Source,
    /// The robot that recorded it (fleet, bags).
    pub robot_id: Option<String>,
    /// The checkpoint that drove (fleet episodes).
    pub checkpoint_id: Option<String>,
    /// Simulator world or topological-map id.
    pub world_id: Option<String>,
    /// Task result, when known.
    pub outcome: Option<Outcome>,
    /// Metres per step at the dataset's nominal speed (`metric_waypoint_spacing`); actions
    /// are divided by it when normalised.
    pub metric_waypoint_spacing: f64,
    /// Steps per second the episode was recorded or resampled at.
    pub control_rate_hz: f64,
    /// Life-cycle state; the writer and recovery set it.
    pub state: RecordingState,
    /// Source-specific provenance (original bag path, GNM dataset name, ...).
    pub extra: BTreeMap<String, String>,
}

impl EpisodeMeta {
    /// A meta with the required fields and everything optional empty.
    pub fn new(
        episode_id: impl Into<String>,
        source: Source,
        metric_waypoint_spacing: f64,
        control_rate_hz: f64,
    ) -> Self {
        EpisodeMeta {
            episode_id: episode_id.into(),
            source,
            robot_id: None,
            checkpoint_id: None,
            world_id: None,
            outcome: None,
            metric_waypoint_spacing,
            control_rate_hz,
            state: RecordingState::Recording,
            extra: BTreeMap::new(),
        }
    }

    /// Checks the id charset and that spacing and rate are positive and finite.
    pub fn validate(&self) -> Result<()> {
        let bad = |field, reason: &str| Error::config("EpisodeMeta", field, reason);
        let id_ok = !self.episode_id.is_empty()
            && self.episode_id.len() <= 200
            && self.episode_id.bytes().all(|b| b.is_ascii_alphanumeric() || b"._-:/@+".contains(&b));
        if !id_ok {
            return Err(bad("episode_id", "1-200 chars of [A-Za-z0-9._-:/@+]"));
        }
        if !(self.metric_waypoint_spacing.is_finite() && self.metric_waypoint_spacing > 0.0) {
            return Err(bad("metric_waypoint_spacing", "must be finite and > 0 (metres per step)"));
        }
        if !(self.control_rate_hz.is_finite() && self.control_rate_hz > 0.0) {
            return Err(bad("control_rate_hz", "must be finite and > 0 (Hz)"));
        }
        if let Some(o) = &self.outcome
            && !(o.path_length_m.is_finite() && o.path_length_m >= 0.0)
        {
            return Err(bad("outcome", "path_length_m must be finite and >= 0"));
        }
        if self.extra.keys().any(|k| k.is_empty()) {
            return Err(bad("extra", "keys must be non-empty"));
        }
        Ok(())
    }

    /// The exact key/value pairs stored in the MCAP metadata record (what `mcap info`,
    /// Foxglove and Python readers show).
    pub fn to_map(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_string(), v);
        };
        put("format_version", FORMAT_VERSION.to_string());
        put("episode_id", self.episode_id.clone());
        put("source", self.source.as_str().into());
        put("state", self.state.as_str().into());
        put("metric_waypoint_spacing_m", self.metric_waypoint_spacing.to_string());
        put("control_rate_hz", self.control_rate_hz.to_string());
        for (k, v) in
            [("robot_id", &self.robot_id), ("checkpoint_id", &self.checkpoint_id), ("world_id", &self.world_id)]
        {
            if let Some(v) = v {
                put(k, v.clone());
            }
        }
        if let Some(o) = &self.outcome {
            put("outcome.success", o.success.to_string());
            put("outcome.collisions", o.collisions.to_string());
            put("outcome.path_length_m", o.path_length_m.to_string());
        }
        for (k, v) in &self.extra {
            put(&format!("extra.{k}"), v.clone());
        }
        m
    }

    /// Parses a metadata map; the version is checked first so an old file gets the version
    /// error, not a confusing missing-field one.
    pub(crate) fn from_map(path: &Path, m: &BTreeMap<String, String>) -> Result<Self> {
        let bad = |key: &str, reason: String| Error::BadMeta { path: path.to_path_buf(), key: key.to_string(), reason };
        let get = |key: &str| m.get(key).ok_or_else(|| bad(key, "missing".into()));
        let version = get("format_version")?;
        if version.parse::<u32>().ok() != Some(FORMAT_VERSION) {
            let newer = version.parse::<u32>().is_ok_and(|v| v > FORMAT_VERSION);
            return Err(Error::UnsupportedVersion {
                path: path.to_path_buf(),
                found: version.clone(),
                supported: FORMAT_VERSION,
                hint: if newer {
                    "upgrade navifleet to a release that reads this version"
                } else {
                    "re-import the episode from its source (import_gnm_dataset / import_rosbag) \
                     with this release, or read it with the release that wrote it"
                },
            });
        }
        let float = |key: &str| -> Result<f64> { get(key)?.parse::<f64>().map_err(|e| bad(key, e.to_string())) };
        let source = get("source")?;
        let state = get("state")?;
        let outcome = match m.get("outcome.success") {
            None => None,
            Some(s) => Some(Outcome {
                success: s.parse().map_err(|e: std::str::ParseBoolError| bad("outcome.success", e.to_string()))?,
                collisions: get("outcome.collisions")?
                    .parse()
                    .map_err(|e: std::num::ParseIntError| bad("outcome.collisions", e.to_string()))?,
                path_length_m: float("outcome.path_length_m")?,
            }),
        };
        let meta = EpisodeMeta {
            episode_id: get("episode_id")?.clone(),
            source: Source::parse(source).ok_or_else(|| bad("source", format!("unknown source {source:?}")))?,
            robot_id: m.get("robot_id").cloned(),
            checkpoint_id: m.get("checkpoint_id").cloned(),
            world_id: m.get("world_id").cloned(),
            outcome,
            metric_waypoint_spacing: float("metric_waypoint_spacing_m")?,
            control_rate_hz: float("control_rate_hz")?,
            state: RecordingState::parse(state).ok_or_else(|| bad("state", format!("unknown state {state:?}")))?,
            extra: m.iter().filter_map(|(k, v)| k.strip_prefix("extra.").map(|k| (k.to_string(), v.clone()))).collect(),
        };
        meta.validate().map_err(|e| bad("(validate)", e.to_string()))?;
        Ok(meta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_round_trip_with_everything() {
        let mut m = EpisodeMeta::new("fleet/r1/0007", Source::Fleet, 0.25, 4.0);
        m.robot_id = Some("r1".into());
        m.checkpoint_id = Some("sha256:ab".into());
        m.outcome = Some(Outcome { success: true, collisions: 2, path_length_m: 12.5 });
        m.state = RecordingState::Finished;
        m.extra.insert("note".into(), "x y".into());
        let back = EpisodeMeta::from_map(Path::new("f"), &m.to_map()).unwrap();
        assert_eq!(back, m);
    }

    #[test]
    fn wrong_versions_name_what_to_do() {
        let mut map = EpisodeMeta::new("e", Source::Fleet, 0.25, 4.0).to_map();
        map.insert("format_version".into(), "0".into());
        let e = EpisodeMeta::from_map(Path::new("f"), &map).unwrap_err().to_string();
        assert!(e.contains("re-import"), "{e}");
        map.insert("format_version".into(), "9".into());
        let e = EpisodeMeta::from_map(Path::new("f"), &map).unwrap_err().to_string();
        assert!(e.contains("upgrade navifleet"), "{e}");
    }

    #[test]
    fn bad_ids_and_spacing_are_rejected() {
        assert!(EpisodeMeta::new("a b", Source::Fleet, 0.25, 4.0).validate().is_err());
        assert!(EpisodeMeta::new("", Source::Fleet, 0.25, 4.0).validate().is_err());
        assert!(EpisodeMeta::new("a", Source::Fleet, 0.0, 4.0).validate().is_err());
        assert!(EpisodeMeta::new("a", Source::Fleet, 0.25, f64::NAN).validate().is_err());
    }
}
