//! `import gnm` and `import rosbag`: thin wrappers over the dataset crate's importers that add
//! flag parsing, an output folder, progress and a summary line. The importers decide ids, layout
//! and validation; a failure names the trajectory or bag it came from.

use std::collections::BTreeSet;
use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use navifleet_dataset::PARTIAL_SUFFIX;
use navifleet_dataset::import::{
    GnmImportConfig, ImportedEpisode, RosbagImportConfig, import_gnm_trajectory, import_rosbag, read_traj_names,
};

use crate::progress;

/// The importers.
#[derive(Debug, Clone, Subcommand)]
pub enum ImportCommand {
    /// A GNM-layout dataset folder (`<traj>/N.jpg` + `<traj>/traj_data.pkl`).
    Gnm(GnmArgs),
    /// A ROS 2 bag (an MCAP file, a sqlite3 `.db3` file or a rosbag2 bag folder) with a camera
    /// and an odometry topic; one episode per gap-free segment.
    Rosbag(RosbagArgs),
}

/// Flags of `import gnm`.
#[derive(Debug, Clone, clap::Args)]
pub struct GnmArgs {
    /// The dataset folder: one sub-folder per trajectory.
    #[arg(long, value_name = "DIR", env = "NAVIFLEET_GNM_DATA_FOLDER")]
    pub data_folder: PathBuf,
    /// Output folder for the episodes (created if missing).
    #[arg(long, value_name = "DIR", env = "NAVIFLEET_GNM_OUT")]
    pub out: PathBuf,
    /// Metres per step of this dataset (data_config.yaml: recon 0.25, scand 0.38, go_stanford
    /// 0.12, sacson 0.255, tartan_drive 0.72).
    #[arg(long, allow_negative_numbers = true, value_name = "M", env = "NAVIFLEET_GNM_SPACING")]
    pub spacing: f64,
    /// Name in the episode ids (`gnm/<name>/<traj>`). Default: the data folder's name.
    #[arg(long, value_name = "NAME", env = "NAVIFLEET_GNM_DATASET_NAME")]
    pub dataset_name: Option<String>,
    /// Split file (`traj_names.txt`, one folder per line). Default: every sub-folder with a
    /// `traj_data.pkl`.
    #[arg(long, value_name = "FILE", env = "NAVIFLEET_GNM_TRAJ_NAMES")]
    pub traj_names: Option<PathBuf>,
    /// Rate the frames were sampled at, Hz (for the timestamps).
    #[arg(long, allow_negative_numbers = true, value_name = "HZ", default_value_t = 4.0, env = "NAVIFLEET_GNM_RATE")]
    pub rate: f64,
}

/// Flags of `import rosbag`.
#[derive(Debug, Clone, clap::Args)]
pub struct RosbagArgs {
    /// The bag: a ROS 2 MCAP file, a sqlite3 `.db3` file (the Humble default storage), or a
    /// rosbag2 bag folder (`metadata.yaml` and the `mcap` or `sqlite3` files it lists; a bag
    /// split into several files is imported as one).
    #[arg(long, value_name = "BAG", env = "NAVIFLEET_ROSBAG_BAG")]
    pub bag: PathBuf,
    /// Output folder for the episodes (created if missing).
    #[arg(long, value_name = "DIR", env = "NAVIFLEET_ROSBAG_OUT")]
    pub out: PathBuf,
    /// Metres per step at this robot's nominal speed and `--rate`.
    #[arg(long, allow_negative_numbers = true, value_name = "M", env = "NAVIFLEET_ROSBAG_SPACING")]
    pub spacing: f64,
    /// Camera topic. Default: the bag's only image topic.
    #[arg(long, value_name = "TOPIC", env = "NAVIFLEET_ROSBAG_CAMERA_TOPIC")]
    pub camera_topic: Option<String>,
    /// Odometry topic. Default: the bag's only odometry topic.
    #[arg(long, value_name = "TOPIC", env = "NAVIFLEET_ROSBAG_ODOM_TOPIC")]
    pub odom_topic: Option<String>,
    /// Velocity command topic. Default: `/cmd_vel` when present.
    #[arg(long, value_name = "TOPIC", env = "NAVIFLEET_ROSBAG_CMD_TOPIC")]
    pub cmd_topic: Option<String>,
    /// Output rate, Hz (the bag is resampled to it).
    #[arg(
        long,
        allow_negative_numbers = true,
        value_name = "HZ",
        default_value_t = 4.0,
        env = "NAVIFLEET_ROSBAG_RATE"
    )]
    pub rate: f64,
    /// Robot id written to the episodes' metadata.
    #[arg(long, value_name = "ID", env = "NAVIFLEET_ROSBAG_ROBOT_ID")]
    pub robot_id: Option<String>,
}

/// What an import wrote.
#[derive(Debug)]
pub struct ImportReport {
    /// `gnm` or `rosbag`.
    pub kind: &'static str,
    /// Output folder.
    pub out: PathBuf,
    /// The episodes written.
    pub episodes: Vec<ImportedEpisode>,
    /// Their total size in bytes.
    pub bytes: u64,
    /// Wall time.
    pub seconds: f64,
}

impl fmt::Display for ImportReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let frames: usize = self.episodes.iter().map(|e| e.frames).sum();
        write!(
            f,
            "import {}: {} episodes, {frames} frames, {:.1} MB, {:.1} s -> {}",
            self.kind,
            self.episodes.len(),
            self.bytes as f64 / 1e6,
            self.seconds,
            self.out.display()
        )
    }
}

/// Runs the chosen importer.
pub fn run(cmd: &ImportCommand) -> Result<ImportReport> {
    let started = Instant::now();
    let (kind, out, episodes) = match cmd {
        ImportCommand::Gnm(a) => ("gnm", &a.out, gnm(a)?),
        ImportCommand::Rosbag(a) => ("rosbag", &a.out, rosbag(a)?),
    };
    let bytes = episodes.iter().filter_map(|e| std::fs::metadata(&e.path).ok()).map(|m| m.len()).sum();
    Ok(ImportReport { kind, out: out.clone(), episodes, bytes, seconds: started.elapsed().as_secs_f64() })
}

/// Creates the output folder, so a typo shows up as a missing input rather than a write error.
fn create_out(out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating output folder {}", out.display()))
}

/// The `.partial` files in `dir` (unfinished episodes).
fn partials(dir: &Path) -> BTreeSet<PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir) else { return BTreeSet::new() };
    rd.filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_str().is_some_and(|s| s.ends_with(PARTIAL_SUFFIX)))
        .collect()
}

/// Runs one importer call; if it fails, removes the `.partial` files it left in `out` (the
/// importers do not clean up after a failed frame), so that a retry is not refused because of
/// them. Partials that were there before are left alone.
fn cleaning_up<T>(out: &Path, import: impl FnOnce() -> Result<T>) -> Result<T> {
    let before = partials(out);
    let result = import();
    if result.is_err() {
        for stale in partials(out).difference(&before) {
            tracing::debug!("removing the unfinished {}", stale.display());
            let _ = std::fs::remove_file(stale);
        }
    }
    result
}

/// The trajectory folders to import, sorted (as `import_gnm_dataset` does), one progress step each.
fn gnm_trajectories(a: &GnmArgs) -> Result<Vec<PathBuf>> {
    let mut dirs: Vec<PathBuf> = match &a.traj_names {
        Some(file) => read_traj_names(file)
            .with_context(|| format!("reading trajectory names {}", file.display()))?
            .iter()
            .map(|n| a.data_folder.join(n))
            .collect(),
        None => std::fs::read_dir(&a.data_folder)
            .with_context(|| format!("reading data folder {}", a.data_folder.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join("traj_data.pkl").is_file())
            .collect(),
    };
    dirs.sort();
    if dirs.is_empty() {
        bail!("no trajectory folders (with a traj_data.pkl) in {}", a.data_folder.display());
    }
    Ok(dirs)
}

/// `import gnm`: one trajectory after the other with a progress bar.
fn gnm(a: &GnmArgs) -> Result<Vec<ImportedEpisode>> {
    let dirs = gnm_trajectories(a)?;
    // The folder's own name, also for `.` or `data/` (hence canonicalised).
    let name = a.dataset_name.clone().unwrap_or_else(|| {
        std::fs::canonicalize(&a.data_folder)
            .ok()
            .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_default()
    });
    let config = GnmImportConfig { control_rate_hz: a.rate, ..GnmImportConfig::new(name, a.spacing) };
    config.validate().context("invalid import settings (check --spacing, --rate, --dataset-name)")?;
    create_out(&a.out)?;
    let bar = progress::counter(dirs.len() as u64, "trajectories");
    let mut episodes = Vec::with_capacity(dirs.len());
    for dir in &dirs {
        let e = cleaning_up(&a.out, || {
            import_gnm_trajectory(dir, &a.out, &config)
                .with_context(|| format!("importing trajectory {}", dir.display()))
        })?;
        tracing::debug!("imported {} ({} frames)", e.episode_id, e.frames);
        episodes.push(e);
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(episodes)
}

/// `import rosbag`: one importer call under a spinner.
fn rosbag(a: &RosbagArgs) -> Result<Vec<ImportedEpisode>> {
    let config = RosbagImportConfig {
        camera_topic: a.camera_topic.clone(),
        odom_topic: a.odom_topic.clone(),
        cmd_topic: a.cmd_topic.clone(),
        control_rate_hz: a.rate,
        robot_id: a.robot_id.clone(),
        ..RosbagImportConfig::new(a.spacing)
    };
    config.validate().context("invalid import settings (check --spacing and --rate)")?;
    if !(a.bag.is_file() || a.bag.is_dir()) {
        bail!("bag {} does not exist (give a .mcap or .db3 file or a rosbag2 bag folder)", a.bag.display());
    }
    create_out(&a.out)?;
    let spinner = progress::spinner(&format!("importing {}", a.bag.display()));
    let result = cleaning_up(&a.out, || {
        import_rosbag(&a.bag, &a.out, &config).with_context(|| format!("importing bag {}", a.bag.display()))
    });
    spinner.finish_and_clear();
    let episodes = result?;
    for e in &episodes {
        tracing::debug!("imported {} ({} frames)", e.episode_id, e.frames);
    }
    Ok(episodes)
}
