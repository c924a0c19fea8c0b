//! Bringing outside data in as navifleet episodes: GNM-layout folders and ROS 2 bags.

mod gnm;
mod numpy;
mod pickle;
mod resample;
mod rosbag;

use std::path::PathBuf;

pub use gnm::{GnmImportConfig, TrajData, import_gnm_dataset, import_gnm_trajectory, read_traj_data, read_traj_names};
pub use rosbag::{RosbagImportConfig, import_rosbag};

/// One episode written by an import.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImportedEpisode {
    /// Its episode id.
    pub episode_id: String,
    /// The episode file.
    pub path: PathBuf,
    /// Frames written.
    pub frames: usize,
    /// The trajectory folder or bag it came from.
    pub source: PathBuf,
}
