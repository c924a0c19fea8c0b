//! Flags shared by the commands that run the simulator (`synth`, `picture`): the sim config file,
//! scene and task kinds, and the recording image size — parsed once here so every command spells
//! and validates them the same way.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use anyhow::{Context, Result};
use clap::ValueEnum;
use navifleet_sim::{SceneKind, SimConfig, TaskKind};
use serde::{Serialize, Serializer};

/// Where the simulator settings come from.
#[derive(Debug, Clone, clap::Args)]
pub struct SimArgs {
    /// Simulator config (TOML, or JSON by extension; see sim/config/default.toml). Default: the
    /// built-in defaults.
    #[arg(long, env = "NAVIFLEET_SIM_CONFIG", value_name = "FILE")]
    pub sim_config: Option<PathBuf>,
}

impl SimArgs {
    /// The config file's settings, or the defaults when no file was given.
    pub fn load(&self) -> Result<SimConfig> {
        match &self.sim_config {
            Some(p) => SimConfig::load(p).with_context(|| format!("loading sim config {}", p.display())),
            None => Ok(SimConfig::default()),
        }
    }
}

/// One scene family (the CLI spelling of [`SceneKind`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SceneArg {
    /// Office floors.
    Indoor,
    /// City districts.
    Outdoor,
}

impl From<SceneArg> for SceneKind {
    fn from(s: SceneArg) -> SceneKind {
        match s {
            SceneArg::Indoor => SceneKind::Indoor,
            SceneArg::Outdoor => SceneKind::Outdoor,
        }
    }
}

/// The paper's task families (the CLI spelling of [`TaskKind`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskArg {
    /// The world is as the topological map recorded it.
    Basic,
    /// Extra obstacles stand on the route.
    Adaptation,
}

impl TaskArg {
    /// The name used in episode ids and file names.
    pub fn name(self) -> &'static str {
        match self {
            TaskArg::Basic => "basic",
            TaskArg::Adaptation => "adaptation",
        }
    }
}

impl From<TaskArg> for TaskKind {
    fn from(t: TaskArg) -> TaskKind {
        match t {
            TaskArg::Basic => TaskKind::Basic,
            TaskArg::Adaptation => TaskKind::Adaptation,
        }
    }
}

/// A camera image size written `WIDTHxHEIGHT`, e.g. `160x120`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageSize {
    /// Pixels across.
    pub width: u32,
    /// Pixels down.
    pub height: u32,
}

/// The renderer's accepted side lengths (sim `CameraConfig::validate`), checked at parse time so
/// a bad flag fails before any work starts.
const SIDE_RANGE: std::ops::RangeInclusive<u32> = 8..=4096;

impl FromStr for ImageSize {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("{s:?} is not WIDTHxHEIGHT (e.g. 160x120)");
        let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
        let (width, height) =
            (w.trim().parse::<u32>().map_err(|_| bad())?, h.trim().parse::<u32>().map_err(|_| bad())?);
        for v in [width, height] {
            if !SIDE_RANGE.contains(&v) {
                return Err(format!(
                    "{s:?}: each side must be in {}..={} pixels",
                    SIDE_RANGE.start(),
                    SIDE_RANGE.end()
                ));
            }
        }
        Ok(ImageSize { width, height })
    }
}

impl fmt::Display for ImageSize {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}", self.width, self.height)
    }
}

/// Serialised as written on the command line, so `synth.json` reads like the flags.
impl Serialize for ImageSize {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_sizes_parse_and_reject() {
        assert_eq!("160x120".parse::<ImageSize>(), Ok(ImageSize { width: 160, height: 120 }));
        assert_eq!("96X96".parse::<ImageSize>().map(|s| s.to_string()), Ok("96x96".into()));
        for bad in ["160", "160x", "x120", "160x120x3", "-1x5", "4x4", "5000x10", "axb"] {
            assert!(bad.parse::<ImageSize>().is_err(), "{bad}");
        }
    }
}
