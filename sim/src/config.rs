//! One configuration for the whole simulator, so a worker, the trainer's eval and a fleet agent
//! agree on robot limits, camera and task rules by sharing one file. Every section has
//! documented defaults (see `sim/config/default.toml`, which a test keeps in sync).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::adaptation::AdaptationConfig;
use crate::error::Result;
use crate::expert::ExpertConfig;
use crate::files::{self, FileFormat};
use crate::planner::PlannerConfig;
use crate::render::CameraConfig;
use crate::robot::RobotConfig;
use crate::runner::RunnerConfig;
use crate::task::TaskSamplingConfig;
use crate::topomap::TopoMapConfig;
use crate::worldgen::WorldGenConfig;

/// All simulator settings. Missing sections or fields take their defaults; unknown ones are errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Body and drive limits.
    pub robot: RobotConfig,
    /// The policy's camera (also used for topological-map images).
    pub camera: CameraConfig,
    /// Expert planner.
    pub planner: PlannerConfig,
    /// Expert path follower.
    pub expert: ExpertConfig,
    /// Episode termination and recording.
    pub runner: RunnerConfig,
    /// Topological maps.
    pub topomap: TopoMapConfig,
    /// Task sampling.
    pub tasks: TaskSamplingConfig,
    /// Adaptation obstacles.
    pub adaptation: AdaptationConfig,
    /// World generators.
    pub worldgen: WorldGenConfig,
}

impl SimConfig {
    /// Validates every section; errors name the field as `section.field`.
    pub fn validate(&self) -> Result<()> {
        self.robot.validate("robot")?;
        self.camera.validate("camera")?;
        self.planner.validate("planner")?;
        self.expert.validate("expert")?;
        self.runner.validate("runner")?;
        self.topomap.validate("topomap")?;
        self.tasks.validate("tasks")?;
        self.adaptation.validate("adaptation")?;
        self.worldgen.validate("worldgen")
    }

    /// Parses and validates a config (TOML or JSON).
    pub fn from_text(text: &str, format: FileFormat) -> Result<SimConfig> {
        let c: SimConfig = files::from_text(text, format, "sim config")?;
        c.validate()?;
        Ok(c)
    }

    /// Reads and validates a config file (`.toml` or JSON by extension).
    pub fn load(path: &Path) -> Result<SimConfig> {
        let c: SimConfig = files::load(path, "sim config")?;
        c.validate()?;
        Ok(c)
    }
}
