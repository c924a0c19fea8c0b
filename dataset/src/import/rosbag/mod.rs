//! Import of ROS 2 bags with a camera and an odometry topic: a single MCAP file, a single
//! sqlite3 `.db3` file, or a rosbag2 bag folder (`metadata.yaml` + `mcap` or `sqlite3` storage
//! files, possibly split into several).
//!
//! Pass 1 scans the bag once, decoding odometry and commands and remembering where each image
//! is; the streams are then resampled to the control rate ([`super::resample`]); pass 2
//! fetches only the images the ticks use, converts raw images to JPEG, and writes one
//! episode per gap-free segment. The storages are behind one message stream ([`source`]):
//!
//! ```text
//! mod.rs      config, the two passes, image conversion (storage-independent)
//! source.rs   Bag (file, .db3 or folder) -> messages (topic, type, log time, data, Loc); fetch by Loc
//! mcap.rs     MCAP storage: crate::mcapio's bounded scan and Fetcher
//! sqlite.rs   sqlite3 storage: read-only rusqlite, sizes checked in SQL before blobs are read
//! bagdir.rs   metadata.yaml: storage identifier, storage files (kept inside the folder)
//! ```

mod bagdir;
mod mcap;
mod source;
mod sqlite;

use std::collections::HashMap;
use std::path::Path;

use serde::Deserialize;

use self::source::{Bag, Loc};
use super::ImportedEpisode;
use super::gnm::id_part;
use super::resample::{self, Tick};
use crate::episode::schemas::same_type;
use crate::episode::{Cmd, EpisodeMeta, EpisodeStep, EpisodeWriter, Odom, Source, WriterConfig, episode_file_name};
use crate::error::{Error, Result};
use crate::image_io::{self, DEFAULT_JPEG_QUALITY, PixelLayout};
use crate::limits::ReadLimits;
use navifleet_ros2::msgs::{self as cdr, CompressedImage, Header, Image as RawImage, Odometry, Twist};

const COMPRESSED: &str = "sensor_msgs/msg/CompressedImage";
const RAW: &str = "sensor_msgs/msg/Image";
const ODOMETRY: &str = "nav_msgs/msg/Odometry";
const TWIST: &str = "geometry_msgs/msg/Twist";

/// Settings for a bag import.
#[derive(Debug, Clone, PartialEq)]
pub struct RosbagImportConfig {
    /// Camera topic (`CompressedImage` or raw `Image` rgb8/bgr8/mono8). `None`: the bag's
    /// only image topic.
    pub camera_topic: Option<String>,
    /// Odometry topic (`nav_msgs/msg/Odometry`). `None`: the bag's only odometry topic.
    pub odom_topic: Option<String>,
    /// Command topic (`geometry_msgs/msg/Twist`). `None`: `/cmd_vel` when present.
    pub cmd_topic: Option<String>,
    /// Output rate in Hz. Default 4.0 (the GNM processing default).
    pub control_rate_hz: f64,
    /// Metres per step at this robot's nominal speed and `control_rate_hz`. No default.
    pub metric_waypoint_spacing: f64,
    /// Use `header.stamp` for image and odometry times (log time when the stamp is zero).
    /// Default true; commands have no header and always use log time.
    pub use_header_stamps: bool,
    /// Image staleness or odometry hole (seconds) that ends an episode. Default 1.0.
    pub max_gap_s: f64,
    /// Segments with fewer ticks are dropped. Default 12 (4 context frames + 8 waypoints).
    pub min_frames: usize,
    /// Quality for raw images encoded to JPEG (1–100). Default 90.
    pub jpeg_quality: u8,
    /// Episode id prefix; `None`: `rosbag/<bag file stem>`. Ids are `<prefix>/seg<k>`.
    pub episode_prefix: Option<String>,
    /// Robot id written to the metadata.
    pub robot_id: Option<String>,
    /// How episodes are written.
    pub writer: WriterConfig,
    /// Caps on what is read.
    pub limits: ReadLimits,
}

impl RosbagImportConfig {
    /// Defaults as documented on the fields, for `metric_waypoint_spacing` metres per step.
    pub fn new(metric_waypoint_spacing: f64) -> Self {
        RosbagImportConfig {
            camera_topic: None,
            odom_topic: None,
            cmd_topic: None,
            control_rate_hz: 4.0,
            metric_waypoint_spacing,
            use_header_stamps: true,
            max_gap_s: 1.0,
            min_frames: 12,
            jpeg_quality: DEFAULT_JPEG_QUALITY,
            episode_prefix: None,
            robot_id: None,
            writer: WriterConfig::default(),
            limits: ReadLimits::default(),
        }
    }

    /// Names the first bad field.
    pub fn validate(&self) -> Result<()> {
        let bad = |f, r: &str| Err(Error::config("RosbagImportConfig", f, r));
        if !(self.control_rate_hz.is_finite() && self.control_rate_hz > 0.0 && self.control_rate_hz <= 1000.0) {
            return bad("control_rate_hz", "must be in (0, 1000] Hz");
        }
        if !(self.metric_waypoint_spacing.is_finite() && self.metric_waypoint_spacing > 0.0) {
            return bad("metric_waypoint_spacing", "must be > 0 metres");
        }
        if !(self.max_gap_s.is_finite() && self.max_gap_s > 0.0) {
            return bad("max_gap_s", "must be > 0 seconds");
        }
        if self.min_frames == 0 {
            return bad("min_frames", "must be >= 1");
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            return bad("jpeg_quality", "must be 1..=100");
        }
        self.writer.validate()?;
        self.limits.validate()
    }
}

#[derive(Deserialize)]
struct HeaderOnly {
    header: Header,
}

/// An image found by pass 1: its time, where it is, and whether it is a raw `Image`.
struct Img {
    t: u64,
    loc: Loc,
    raw: bool,
}

/// Pass 1's streams, by topic.
#[derive(Default)]
struct Pass1 {
    images: HashMap<String, Vec<Img>>,
    odom: HashMap<String, Vec<(u64, Odom)>>,
    cmds: HashMap<String, Vec<(u64, Cmd)>>,
}

/// Appends to `topic`'s stream (allocating the topic's name only for its first message).
fn push<T>(map: &mut HashMap<String, Vec<T>>, topic: &str, value: T) {
    match map.get_mut(topic) {
        Some(v) => v.push(value),
        None => {
            map.insert(topic.to_owned(), vec![value]);
        }
    }
}

fn stamp(h: &Header, log_time: u64, use_header: bool) -> u64 {
    match (use_header, h.stamp.to_ns()) {
        (true, Some(t)) if t > 0 => t,
        _ => log_time,
    }
}

/// The types pass 1 reads; other topics are skipped by the storages.
fn wanted(type_name: &str) -> bool {
    [COMPRESSED, RAW, ODOMETRY, TWIST].iter().any(|w| same_type(type_name, w))
}

/// The topic to use among `streams`: the one asked for, else `default` when present, else the
/// only one.
fn pick<T>(
    streams: &HashMap<String, Vec<T>>,
    asked: &Option<String>,
    what: &str,
    default: Option<&str>,
) -> std::result::Result<Option<String>, String> {
    match (asked, default) {
        (Some(name), _) if streams.contains_key(name) => Ok(Some(name.clone())),
        (Some(name), _) => Err(format!("no {what} messages on topic {name}")),
        (None, Some(d)) => Ok(streams.contains_key(d).then(|| d.to_string())),
        (None, None) => {
            let mut topics: Vec<&String> = streams.keys().collect();
            topics.sort();
            match topics.as_slice() {
                [one] => Ok(Some((*one).clone())),
                [] => Err(format!("no {what} topic in the bag")),
                many => Err(format!("several {what} topics {many:?}: choose one in the config")),
            }
        }
    }
}

/// Imports `bag` into episodes in `out_dir`, one per gap-free segment.
///
/// `bag` is a ROS 2 MCAP file, a sqlite3 `.db3` file, or a rosbag2 bag folder
/// (`metadata.yaml` and the `mcap` or `sqlite3` storage files it lists; several files are one
/// bag).
pub fn import_rosbag(bag: &Path, out_dir: &Path, config: &RosbagImportConfig) -> Result<Vec<ImportedEpisode>> {
    config.validate()?;
    let bad = |reason: String| Error::Import { path: bag.to_path_buf(), reason };
    let source = Bag::open(bag, &config.limits)?;
    let mut p = Pass1::default();
    source.scan(&wanted, |m| {
        let msg_err = |e: navifleet_ros2::Error| bad(format!("{}: {e}", m.topic));
        let raw = same_type(m.type_name, RAW);
        if raw || same_type(m.type_name, COMPRESSED) {
            let h: HeaderOnly = cdr::decode(m.data, "std_msgs/Header").map_err(msg_err)?;
            let t = stamp(&h.header, m.log_time, config.use_header_stamps);
            push(&mut p.images, m.topic, Img { t, loc: m.loc, raw });
        } else if same_type(m.type_name, ODOMETRY) {
            let o: Odometry = cdr::decode(m.data, "nav_msgs/msg/Odometry").map_err(msg_err)?;
            let t = stamp(&o.header, m.log_time, config.use_header_stamps);
            let pose = &o.pose.pose;
            let odom = Odom {
                x: pose.position.x,
                y: pose.position.y,
                yaw: pose.orientation.yaw(),
                linear_x: o.twist.twist.linear.x,
                angular_z: o.twist.twist.angular.z,
            };
            if [odom.x, odom.y, odom.yaw].iter().all(|v| v.is_finite()) {
                push(&mut p.odom, m.topic, (t, odom));
            }
        } else if same_type(m.type_name, TWIST) {
            let tw: Twist = cdr::decode(m.data, "geometry_msgs/msg/Twist").map_err(msg_err)?;
            push(&mut p.cmds, m.topic, (m.log_time, Cmd { linear_x: tw.linear.x, angular_z: tw.angular.z }));
        }
        Ok(())
    })?;
    let cam = pick(&p.images, &config.camera_topic, "image", None)
        .map_err(bad)?
        .ok_or_else(|| bad("no image topic".into()))?;
    let odo = pick(&p.odom, &config.odom_topic, "odometry", None)
        .map_err(bad)?
        .ok_or_else(|| bad("no odometry topic".into()))?;
    let cmd = pick(&p.cmds, &config.cmd_topic, "command", Some("/cmd_vel")).map_err(bad)?;
    let mut images = p.images.remove(&cam).unwrap_or_default();
    let mut odom = p.odom.remove(&odo).unwrap_or_default();
    let mut cmds = cmd.and_then(|c| p.cmds.remove(&c)).unwrap_or_default();
    images.sort_by_key(|i| i.t);
    images.dedup_by_key(|i| i.t);
    odom.sort_by_key(|(t, _)| *t);
    odom.dedup_by_key(|(t, _)| *t);
    cmds.sort_by_key(|(t, _)| *t);
    let times: Vec<u64> = images.iter().map(|i| i.t).collect();
    let max_gap = (config.max_gap_s * 1e9) as u64;
    let segments = resample::resample(&times, &odom, &cmds, config.control_rate_hz, max_gap, config.limits.max_frames);
    let prefix = config.episode_prefix.clone().unwrap_or_else(|| format!("rosbag/{}", id_part(&source.name())));
    let mut fetch = source.fetcher();
    let mut out = Vec::new();
    for (k, seg) in segments.iter().filter(|s| s.len() >= config.min_frames).enumerate() {
        let id = format!("{prefix}/seg{k:03}");
        let mut meta =
            EpisodeMeta::new(&id, Source::RosbagImport, config.metric_waypoint_spacing, config.control_rate_hz);
        meta.robot_id = config.robot_id.clone();
        meta.extra.insert("rosbag.file".into(), bag.display().to_string());
        meta.extra.insert("rosbag.camera_topic".into(), cam.clone());
        meta.extra.insert("rosbag.odom_topic".into(), odo.clone());
        let path = out_dir.join(episode_file_name(&id));
        let mut w = EpisodeWriter::create(&path, meta, config.writer.clone())?;
        let mut last: Option<(usize, Vec<u8>)> = None;
        for tick in seg {
            let jpeg = match &last {
                Some((i, j)) if *i == tick.image => j.clone(),
                _ => {
                    let img = &images[tick.image];
                    to_jpeg(fetch.fetch(img.loc)?, img.raw, config, bag, tick)?
                }
            };
            last = Some((tick.image, jpeg.clone()));
            w.add_step(&EpisodeStep { stamp_ns: tick.t, jpeg, odom: tick.odom, cmd: tick.cmd, policy: None })?;
        }
        let done = w.finish(None)?;
        out.push(ImportedEpisode {
            episode_id: id,
            path: done.path,
            frames: done.frames as usize,
            source: bag.to_path_buf(),
        });
    }
    Ok(out)
}

/// The tick's image as JPEG: compressed JPEGs pass through, anything else is re-encoded.
fn to_jpeg(data: &[u8], raw: bool, config: &RosbagImportConfig, bag: &Path, tick: &Tick) -> Result<Vec<u8>> {
    let ctx = || format!("{} image at {} ns", bag.display(), tick.t);
    let err = |reason: String| Error::Image { context: ctx(), reason };
    let limits = &config.limits;
    if !raw {
        let img: CompressedImage = cdr::decode(data, COMPRESSED)?;
        if image_io::is_jpeg(&img.data) {
            image_io::dimensions(&img.data, limits, &ctx)?;
            return Ok(img.data);
        }
        let rgb = image_io::decode_rgb(&img.data, limits, &ctx)?;
        return image_io::encode_jpeg(rgb.as_raw(), rgb.width(), rgb.height(), PixelLayout::Rgb8, config.jpeg_quality);
    }
    let img: RawImage = cdr::decode(data, RAW)?;
    let layout = match img.encoding.as_str() {
        "rgb8" => PixelLayout::Rgb8,
        "bgr8" => PixelLayout::Bgr8,
        "mono8" | "8UC1" => PixelLayout::Mono8,
        other => return Err(err(format!("raw encoding {other:?} not supported (rgb8, bgr8, mono8)"))),
    };
    let (w, h) = (img.width, img.height);
    if w == 0 || h == 0 || w > limits.max_image_side || h > limits.max_image_side {
        return Err(err(format!("{w}x{h} outside 1..={} per side", limits.max_image_side)));
    }
    let row = w as usize * layout.bytes_per_pixel();
    let step = img.step as usize;
    if step < row || img.data.len() < step * (h as usize - 1) + row {
        return Err(err(format!("step {step} / {} data bytes too small for {w}x{h} {}", img.data.len(), img.encoding)));
    }
    let packed: Vec<u8> = if step == row {
        img.data[..row * h as usize].to_vec()
    } else {
        (0..h as usize).flat_map(|y| img.data[y * step..y * step + row].iter().copied()).collect()
    };
    image_io::encode_jpeg(&packed, w, h, layout, config.jpeg_quality)
}
