//! Import of GNM-layout datasets (`<traj>/0.jpg … (T-1).jpg` + `<traj>/traj_data.pkl`),
//! the layout the visualnav-transformer processing scripts write (spec §1.1).

use std::path::{Path, PathBuf};

use super::{ImportedEpisode, numpy, pickle};
use crate::episode::{EpisodeMeta, EpisodeStep, EpisodeWriter, Odom, Source, WriterConfig, episode_file_name};
use crate::error::{Error, Result};
use crate::image_io::{self, DEFAULT_JPEG_QUALITY, PixelLayout};
use crate::limits::ReadLimits;

/// Positions and headings of one GNM trajectory, row i matching `i.jpg`.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajData {
    /// Odometry (x, y) in metres.
    pub positions: Vec<[f64; 2]>,
    /// Heading in radians (counter-clockwise).
    pub yaws: Vec<f64>,
}

/// Reads `traj_data.pkl`: a pickled dict with `position` (T, 2) and `yaw` (T,) or (T, 1),
/// as numpy float32/float64 arrays (or plain lists), pickle protocols 2–5.
pub fn read_traj_data(path: &Path, limits: &ReadLimits) -> Result<TrajData> {
    let bad = |offset: usize, reason: String| Error::Pickle { path: path.to_path_buf(), offset: offset as u64, reason };
    let len = std::fs::metadata(path).map_err(|e| Error::io("stat", path, e))?.len();
    if len > limits.max_pickle_bytes {
        return Err(Error::TooLarge {
            path: path.to_path_buf(),
            what: "pickle",
            size: len,
            limit: limits.max_pickle_bytes,
        });
    }
    let bytes = std::fs::read(path).map_err(|e| Error::io("read", path, e))?;
    let root = pickle::parse(&bytes).map_err(|(at, e)| bad(at, e))?;
    let pickle::Value::Dict(d) = root else { return Err(bad(0, "top-level object is not a dict".into())) };
    let d = d.try_borrow().map_err(|_| bad(0, "dict is borrowed".into()))?;
    let field = |name: &str| {
        d.iter()
            .find(|(k, _)| matches!(k, pickle::Value::Str(s) if &**s == name))
            .map(|(_, v)| v.clone())
            .ok_or_else(|| bad(0, format!("no {name:?} key")))
    };
    let (pshape, pdata) = numpy::as_matrix(&field("position")?).map_err(|e| bad(0, format!("position: {e}")))?;
    let (yshape, ydata) = numpy::as_matrix(&field("yaw")?).map_err(|e| bad(0, format!("yaw: {e}")))?;
    let t = match pshape.as_slice() {
        [t, 2] | [t, 3] => *t,
        s => return Err(bad(0, format!("position has shape {s:?}, expected (T, 2)"))),
    };
    let cols = pshape[1];
    if !matches!(yshape.as_slice(), [n] | [n, 1] if *n == t) {
        return Err(bad(0, format!("yaw has shape {yshape:?}, expected ({t},) or ({t}, 1)")));
    }
    if t == 0 || t > limits.max_frames {
        return Err(bad(0, format!("{t} frames (allowed 1..={})", limits.max_frames)));
    }
    if !pdata.iter().chain(&ydata).all(|v| v.is_finite()) {
        return Err(bad(0, "non-finite position or yaw".into()));
    }
    Ok(TrajData { positions: pdata.chunks_exact(cols).map(|r| [r[0], r[1]]).collect(), yaws: ydata })
}

/// Settings for a GNM import.
#[derive(Debug, Clone, PartialEq)]
pub struct GnmImportConfig {
    /// Dataset name used in episode ids (`gnm/<name>/<traj>`), e.g. "recon".
    pub dataset_name: String,
    /// Metres per step of this dataset (data_config.yaml: recon 0.25, scand 0.38,
    /// go_stanford 0.12, sacson 0.255, tartan_drive 0.72). No default: it differs per dataset.
    pub metric_waypoint_spacing: f64,
    /// Rate the frames were sampled at in Hz, used for the synthetic timestamps. Default 4.0
    /// (the GNM processing scripts' `--sample-rate`).
    pub control_rate_hz: f64,
    /// How episodes are written.
    pub writer: WriterConfig,
    /// Caps on what is read.
    pub limits: ReadLimits,
}

impl GnmImportConfig {
    /// A config with the defaults above for `dataset_name` at `metric_waypoint_spacing`.
    pub fn new(dataset_name: impl Into<String>, metric_waypoint_spacing: f64) -> Self {
        GnmImportConfig {
            dataset_name: dataset_name.into(),
            metric_waypoint_spacing,
            control_rate_hz: 4.0,
            writer: WriterConfig::default(),
            limits: ReadLimits::default(),
        }
    }

    /// Names the first bad field.
    pub fn validate(&self) -> Result<()> {
        if self.dataset_name.is_empty() {
            return Err(Error::config("GnmImportConfig", "dataset_name", "must not be empty"));
        }
        if !(self.metric_waypoint_spacing.is_finite() && self.metric_waypoint_spacing > 0.0) {
            return Err(Error::config("GnmImportConfig", "metric_waypoint_spacing", "must be > 0 metres"));
        }
        if !(self.control_rate_hz.is_finite() && self.control_rate_hz > 0.0) {
            return Err(Error::config("GnmImportConfig", "control_rate_hz", "must be > 0 Hz"));
        }
        self.writer.validate()?;
        self.limits.validate()
    }
}

/// Replaces characters episode ids do not allow.
pub(crate) fn id_part(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || "._-:@+".contains(c) { c } else { '_' }).collect()
}

/// Imports one trajectory folder into `out_dir`; the episode id is `gnm/<dataset>/<folder>`.
pub fn import_gnm_trajectory(traj_dir: &Path, out_dir: &Path, config: &GnmImportConfig) -> Result<ImportedEpisode> {
    config.validate()?;
    let name = traj_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let traj = read_traj_data(&traj_dir.join("traj_data.pkl"), &config.limits)?;
    let episode_id = format!("gnm/{}/{}", id_part(&config.dataset_name), id_part(&name));
    let mut meta =
        EpisodeMeta::new(&episode_id, Source::GnmImport, config.metric_waypoint_spacing, config.control_rate_hz);
    meta.extra.insert("gnm.dataset".into(), config.dataset_name.clone());
    meta.extra.insert("gnm.trajectory".into(), name);
    let path = out_dir.join(episode_file_name(&episode_id));
    let mut w = EpisodeWriter::create(&path, meta, config.writer.clone())?;
    let period_ns = 1e9 / config.control_rate_hz;
    for (i, (p, &yaw)) in traj.positions.iter().zip(&traj.yaws).enumerate() {
        let img = traj_dir.join(format!("{i}.jpg"));
        let jpeg = read_frame(&img, &config.limits)?;
        let step = EpisodeStep {
            stamp_ns: (i as f64 * period_ns).round() as u64,
            jpeg,
            odom: Odom { x: p[0], y: p[1], yaw, ..Odom::default() },
            cmd: None,
            policy: None,
        };
        w.add_step(&step)?;
    }
    let done = w.finish(None)?;
    Ok(ImportedEpisode { episode_id, path: done.path, frames: done.frames as usize, source: traj_dir.to_path_buf() })
}

/// Reads one frame file; JPEGs are kept byte for byte, PNGs are re-encoded.
fn read_frame(path: &Path, limits: &ReadLimits) -> Result<Vec<u8>> {
    let len = std::fs::metadata(path).map_err(|e| Error::io("stat (GNM frame)", path, e))?.len();
    if len > limits.max_message_bytes {
        return Err(Error::TooLarge {
            path: path.to_path_buf(),
            what: "image file",
            size: len,
            limit: limits.max_message_bytes,
        });
    }
    let bytes = std::fs::read(path).map_err(|e| Error::io("read", path, e))?;
    let ctx = || path.display().to_string();
    if image_io::is_jpeg(&bytes) {
        image_io::dimensions(&bytes, limits, &ctx)?;
        return Ok(bytes);
    }
    let rgb = image_io::decode_rgb(&bytes, limits, &ctx)?;
    image_io::encode_jpeg(rgb.as_raw(), rgb.width(), rgb.height(), PixelLayout::Rgb8, DEFAULT_JPEG_QUALITY)
}

/// Reads a GNM split file (`traj_names.txt`: one folder name per line).
pub fn read_traj_names(path: &Path) -> Result<Vec<String>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io("read", path, e))?;
    Ok(text.lines().map(str::trim).filter(|l| !l.is_empty()).map(String::from).collect())
}

/// Imports the trajectories `names` of `data_folder` (every sub-folder holding a
/// `traj_data.pkl` when `None`), sorted by name, into `out_dir`.
pub fn import_gnm_dataset(
    data_folder: &Path,
    out_dir: &Path,
    config: &GnmImportConfig,
    names: Option<&[String]>,
) -> Result<Vec<ImportedEpisode>> {
    config.validate()?;
    let mut dirs: Vec<PathBuf> = match names {
        Some(n) => n.iter().map(|n| data_folder.join(n)).collect(),
        None => {
            let rd = std::fs::read_dir(data_folder).map_err(|e| Error::io("read dir", data_folder, e))?;
            let mut v = Vec::new();
            for entry in rd {
                let p = entry.map_err(|e| Error::io("read dir", data_folder, e))?.path();
                if p.join("traj_data.pkl").is_file() {
                    v.push(p);
                }
            }
            v
        }
    };
    dirs.sort();
    dirs.iter().map(|d| import_gnm_trajectory(d, out_dir, config)).collect()
}
