//! Import of ROS 2 bags (MCAP storage) with a camera and an odometry topic.
//!
//! Pass 1 scans the bag once, decoding odometry and commands and remembering where each image
//! is; the streams are then resampled to the control rate ([`super::resample`]); pass 2
//! fetches only the images the ticks use, converts raw images to JPEG, and writes one
//! episode per gap-free segment.

use std::collections::HashMap;
use std::path::Path;

use serde::Deserialize;

use super::ImportedEpisode;
use super::gnm::id_part;
use super::resample::{self, Tick};
use crate::episode::schemas::same_type;
use crate::episode::{Cmd, EpisodeMeta, EpisodeStep, EpisodeWriter, Odom, Source, WriterConfig, episode_file_name};
use crate::error::{Error, Result};
use crate::image_io::{self, DEFAULT_JPEG_QUALITY, PixelLayout};
use crate::limits::ReadLimits;
use crate::mcapio::{self, Fetcher, Item, MsgLoc};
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

#[derive(Default)]
struct Pass1 {
    schemas: HashMap<u16, String>,
    /// channel id -> (topic, schema name)
    channels: HashMap<u16, (String, String)>,
    images: HashMap<u16, Vec<(u64, MsgLoc)>>,
    odom: HashMap<u16, Vec<(u64, Odom)>>,
    cmds: HashMap<u16, Vec<(u64, Cmd)>>,
    messages: u64,
}

fn stamp(h: &Header, log_time: u64, use_header: bool) -> u64 {
    match (use_header, h.stamp.to_ns()) {
        (true, Some(t)) if t > 0 => t,
        _ => log_time,
    }
}

/// Imports `bag` into episodes in `out_dir`, one per gap-free segment.
pub fn import_rosbag(bag: &Path, out_dir: &Path, config: &RosbagImportConfig) -> Result<Vec<ImportedEpisode>> {
    config.validate()?;
    let bad = |reason: String| Error::Import { path: bag.to_path_buf(), reason };
    let mut p = Pass1::default();
    let end = mcapio::scan(bag, &config.limits, |item| {
        match item {
            Item::Schema(s) => {
                p.schemas.insert(s.id, s.name.clone());
            }
            Item::Channel(c) => {
                if p.channels.len() >= config.limits.max_channels {
                    return Err(bad("too many channels".into()));
                }
                let schema = p.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                if c.message_encoding == "cdr" {
                    p.channels.insert(c.id, (c.topic.clone(), schema));
                }
            }
            Item::Message { loc, head, data } => {
                p.messages += 1;
                if p.messages > config.limits.max_messages {
                    return Err(bad(format!("more than {} messages", config.limits.max_messages)));
                }
                let Some((topic, schema)) = p.channels.get(&head.channel_id) else { return Ok(()) };
                let msg_err = |e: navifleet_ros2::Error| bad(format!("{topic}: {e}"));
                if same_type(schema, COMPRESSED) || same_type(schema, RAW) {
                    let h: HeaderOnly = cdr::decode(data, "std_msgs/Header").map_err(msg_err)?;
                    let t = stamp(&h.header, head.log_time, config.use_header_stamps);
                    p.images.entry(head.channel_id).or_default().push((t, loc));
                } else if same_type(schema, ODOMETRY) {
                    let o: Odometry = cdr::decode(data, "nav_msgs/msg/Odometry").map_err(msg_err)?;
                    let t = stamp(&o.header, head.log_time, config.use_header_stamps);
                    let pose = &o.pose.pose;
                    let odom = Odom {
                        x: pose.position.x,
                        y: pose.position.y,
                        yaw: pose.orientation.yaw(),
                        linear_x: o.twist.twist.linear.x,
                        angular_z: o.twist.twist.angular.z,
                    };
                    if [odom.x, odom.y, odom.yaw].iter().all(|v| v.is_finite()) {
                        p.odom.entry(head.channel_id).or_default().push((t, odom));
                    }
                } else if same_type(schema, TWIST) {
                    let tw: Twist = cdr::decode(data, "geometry_msgs/msg/Twist").map_err(msg_err)?;
                    p.cmds
                        .entry(head.channel_id)
                        .or_default()
                        .push((head.log_time, Cmd { linear_x: tw.linear.x, angular_z: tw.angular.z }));
                }
            }
            _ => {}
        }
        Ok(())
    })?;
    // A bag cut off mid-recording is still worth importing up to its last complete chunk;
    // corruption elsewhere is not silently skipped.
    if let Some(stop) = &end.stop
        && !matches!(stop.kind, mcapio::scan::StopKind::Truncated)
    {
        end.require_complete(bag)?;
    }
    let pick = |map_keys: Vec<u16>,
                wanted: &Option<String>,
                what: &str,
                default: Option<&str>|
     -> Result<Option<u16>> {
        let named = |name: &str| map_keys.iter().copied().find(|id| p.channels.get(id).is_some_and(|(t, _)| t == name));
        match (wanted, default) {
            (Some(name), _) => named(name).map(Some).ok_or_else(|| bad(format!("no {what} messages on topic {name}"))),
            (None, Some(d)) => Ok(named(d)),
            (None, None) => match map_keys.as_slice() {
                [one] => Ok(Some(*one)),
                [] => Err(bad(format!("no {what} topic in the bag"))),
                many => {
                    let mut topics: Vec<&str> =
                        many.iter().filter_map(|id| p.channels.get(id).map(|c| c.0.as_str())).collect();
                    topics.sort();
                    Err(bad(format!("several {what} topics {topics:?}: choose one in the config")))
                }
            },
        }
    };
    let cam = pick(p.images.keys().copied().collect(), &config.camera_topic, "image", None)?
        .ok_or_else(|| bad("no image topic".into()))?;
    let odo = pick(p.odom.keys().copied().collect(), &config.odom_topic, "odometry", None)?
        .ok_or_else(|| bad("no odometry topic".into()))?;
    let cmd = pick(p.cmds.keys().copied().collect(), &config.cmd_topic, "command", Some("/cmd_vel"))?;
    let cam_schema = p.channels.get(&cam).map(|c| c.1.clone()).unwrap_or_default();
    let mut images = p.images.remove(&cam).unwrap_or_default();
    let mut odom = p.odom.remove(&odo).unwrap_or_default();
    let mut cmds = cmd.and_then(|c| p.cmds.remove(&c)).unwrap_or_default();
    images.sort_by_key(|(t, _)| *t);
    images.dedup_by_key(|(t, _)| *t);
    odom.sort_by_key(|(t, _)| *t);
    odom.dedup_by_key(|(t, _)| *t);
    cmds.sort_by_key(|(t, _)| *t);
    let times: Vec<u64> = images.iter().map(|(t, _)| *t).collect();
    let max_gap = (config.max_gap_s * 1e9) as u64;
    let segments = resample::resample(&times, &odom, &cmds, config.control_rate_hz, max_gap, config.limits.max_frames);
    let stem = bag.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let prefix = config.episode_prefix.clone().unwrap_or_else(|| format!("rosbag/{}", id_part(&stem)));
    let mut fetch = Fetcher::new(bag, &config.limits);
    let mut out = Vec::new();
    let raw = same_type(&cam_schema, RAW);
    for (k, seg) in segments.iter().filter(|s| s.len() >= config.min_frames).enumerate() {
        let id = format!("{prefix}/seg{k:03}");
        let mut meta =
            EpisodeMeta::new(&id, Source::RosbagImport, config.metric_waypoint_spacing, config.control_rate_hz);
        meta.robot_id = config.robot_id.clone();
        meta.extra.insert("rosbag.file".into(), bag.display().to_string());
        meta.extra.insert("rosbag.camera_topic".into(), p.channels.get(&cam).map(|c| c.0.clone()).unwrap_or_default());
        meta.extra.insert("rosbag.odom_topic".into(), p.channels.get(&odo).map(|c| c.0.clone()).unwrap_or_default());
        let path = out_dir.join(episode_file_name(&id));
        let mut w = EpisodeWriter::create(&path, meta, config.writer.clone())?;
        let mut last: Option<(usize, Vec<u8>)> = None;
        for tick in seg {
            let jpeg = match &last {
                Some((i, j)) if *i == tick.image => j.clone(),
                _ => to_jpeg(fetch.fetch(images[tick.image].1)?, raw, config, bag, tick)?,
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
