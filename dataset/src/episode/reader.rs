//! Reading navifleet episode files.
//!
//! `open` makes one bounded pass: it checks the version, the profile and the channel layout,
//! decodes odometry, commands and policy records, and remembers where each JPEG lives. JPEGs
//! are fetched (and decoded) only when asked for, so indexing a dataset never decodes images.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::RgbImage;

use super::frame::{Cmd, ControlSource, Frame, Odom, PolicyOutput};
use super::meta::{EpisodeMeta, META_RECORD};
use super::schemas::same_type;
use super::{TOPIC_CAMERA, TOPIC_CMD_VEL, TOPIC_ODOM, TOPIC_POLICY};
use crate::error::{Error, Result};
use crate::image_io;
use crate::limits::ReadLimits;
use crate::mcapio::{self, Fetcher, Item, MsgLoc};
use navifleet_ros2::msgs::{self as cdr, CompressedImage, Odometry, PolicyStepMsg, Twist};

#[derive(Clone, Copy, PartialEq, Eq)]
enum Kind {
    Camera,
    Odom,
    Cmd,
    Policy,
}

/// What `open` learned; shared by clones of a reader.
struct Shared {
    path: PathBuf,
    meta: EpisodeMeta,
    frames: Vec<Frame>,
    images: Vec<MsgLoc>,
    limits: ReadLimits,
}

/// An opened episode: metadata and per-frame odometry in memory, JPEGs on demand.
///
/// Cloning is cheap (the index is shared) and gives the clone its own file handle and chunk
/// cache, so each thread can have one.
pub struct EpisodeReader {
    shared: Arc<Shared>,
    fetcher: Fetcher,
}

impl Clone for EpisodeReader {
    fn clone(&self) -> Self {
        EpisodeReader { shared: self.shared.clone(), fetcher: Fetcher::new(&self.shared.path, &self.shared.limits) }
    }
}

impl std::fmt::Debug for EpisodeReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeReader")
            .field("path", &self.shared.path)
            .field("episode_id", &self.shared.meta.episode_id)
            .field("frames", &self.shared.frames.len())
            .finish()
    }
}

struct Builder<'p> {
    path: &'p Path,
    limits: &'p ReadLimits,
    meta: Option<EpisodeMeta>,
    profile_ok: bool,
    schemas: HashMap<u16, String>,
    channels: HashMap<u16, Option<Kind>>,
    frames: Vec<Frame>,
    images: Vec<MsgLoc>,
    has_odom: Vec<bool>,
    by_stamp: HashMap<u64, usize>,
}

impl Builder<'_> {
    fn bad(&self, topic: &str, reason: String) -> Error {
        Error::BadMessage { path: self.path.to_path_buf(), topic: topic.to_string(), reason }
    }

    fn item(&mut self, item: Item<'_>) -> Result<()> {
        match item {
            Item::Header(h) => self.profile_ok = h.profile == "ros2",
            Item::Metadata(m) if m.name == META_RECORD => {
                self.meta = Some(EpisodeMeta::from_map(self.path, &m.metadata)?);
            }
            Item::Schema(s) => {
                if self.schemas.len() >= self.limits.max_channels {
                    return Err(self.bad("(schemas)", "too many schemas".into()));
                }
                self.schemas.insert(s.id, s.name.clone());
            }
            Item::Channel(c) => {
                if self.channels.len() >= self.limits.max_channels {
                    return Err(self.bad(&c.topic, "too many channels".into()));
                }
                let kind = match c.topic.as_str() {
                    TOPIC_CAMERA => Some((Kind::Camera, "sensor_msgs/msg/CompressedImage")),
                    TOPIC_ODOM => Some((Kind::Odom, "nav_msgs/msg/Odometry")),
                    TOPIC_CMD_VEL => Some((Kind::Cmd, "geometry_msgs/msg/Twist")),
                    TOPIC_POLICY => Some((Kind::Policy, "navifleet_msgs/msg/PolicyStep")),
                    // Topics added by later minor changes or by hand are ignored, not errors.
                    _ => None,
                };
                if let Some((_, wanted)) = kind {
                    let found = self.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                    if c.message_encoding != "cdr" || !same_type(&found, wanted) {
                        return Err(self.bad(
                            &c.topic,
                            format!("expected {wanted} as cdr, found {found:?} as {:?}", c.message_encoding),
                        ));
                    }
                }
                self.channels.insert(c.id, kind.map(|k| k.0));
            }
            Item::Message { loc, head, data } => {
                let kind = match self.channels.get(&head.channel_id) {
                    Some(k) => *k,
                    None => {
                        return Err(self.bad("(unknown)", format!("message on undeclared channel {}", head.channel_id)));
                    }
                };
                match kind {
                    Some(Kind::Camera) => self.camera(loc, head.log_time, data)?,
                    Some(k) => self.attach(k, head.log_time, data)?,
                    None => {}
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn camera(&mut self, loc: MsgLoc, stamp: u64, data: &[u8]) -> Result<()> {
        let img: CompressedImage =
            cdr::decode(data, "sensor_msgs/msg/CompressedImage").map_err(|e| self.bad(TOPIC_CAMERA, e.to_string()))?;
        if !img.format.to_ascii_lowercase().contains("jp") || !image_io::is_jpeg(&img.data) {
            return Err(
                self.bad(TOPIC_CAMERA, format!("frame {} is not a JPEG (format {:?})", self.frames.len(), img.format))
            );
        }
        if let Some(last) = self.frames.last()
            && stamp <= last.stamp_ns
        {
            return Err(self.bad(TOPIC_CAMERA, format!("stamp {stamp} not after {}", last.stamp_ns)));
        }
        if self.frames.len() >= self.limits.max_frames {
            return Err(Error::TooLarge {
                path: self.path.to_path_buf(),
                what: "frame count",
                size: self.frames.len() as u64 + 1,
                limit: self.limits.max_frames as u64,
            });
        }
        self.by_stamp.insert(stamp, self.frames.len());
        self.frames.push(Frame { stamp_ns: stamp, jpeg_len: img.data.len(), ..Frame::default() });
        self.images.push(loc);
        self.has_odom.push(false);
        Ok(())
    }

    fn attach(&mut self, kind: Kind, stamp: u64, data: &[u8]) -> Result<()> {
        let topic = match kind {
            Kind::Odom => TOPIC_ODOM,
            Kind::Cmd => TOPIC_CMD_VEL,
            _ => TOPIC_POLICY,
        };
        let Some(&i) = self.by_stamp.get(&stamp) else {
            return Err(self.bad(topic, format!("message at {stamp} ns has no camera frame")));
        };
        match kind {
            Kind::Odom => {
                let o: Odometry =
                    cdr::decode(data, "nav_msgs/msg/Odometry").map_err(|e| self.bad(topic, e.to_string()))?;
                let p = &o.pose.pose;
                self.frames[i].odom = Odom {
                    x: p.position.x,
                    y: p.position.y,
                    yaw: p.orientation.yaw(),
                    linear_x: o.twist.twist.linear.x,
                    angular_z: o.twist.twist.angular.z,
                };
                self.has_odom[i] = true;
            }
            Kind::Cmd => {
                let t: Twist =
                    cdr::decode(data, "geometry_msgs/msg/Twist").map_err(|e| self.bad(topic, e.to_string()))?;
                self.frames[i].cmd = Some(Cmd { linear_x: t.linear.x, angular_z: t.angular.z });
            }
            _ => {
                let p: PolicyStepMsg =
                    cdr::decode(data, "navifleet_msgs/msg/PolicyStep").map_err(|e| self.bad(topic, e.to_string()))?;
                if !p.waypoints.len().is_multiple_of(2) {
                    return Err(self.bad(topic, "odd number of waypoint values".into()));
                }
                let source = ControlSource::from_u8(p.source)
                    .ok_or_else(|| self.bad(topic, format!("unknown source {}", p.source)))?;
                self.frames[i].policy = Some(PolicyOutput {
                    checkpoint_id: p.checkpoint_id,
                    waypoints: p.waypoints.chunks_exact(2).map(|c| [c[0], c[1]]).collect(),
                    latency_ms: p.latency_ms,
                    intervention: p.intervention,
                    source,
                });
            }
        }
        Ok(())
    }
}

impl EpisodeReader {
    /// Opens an episode with the default [`ReadLimits`].
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        Self::open_with(path, &ReadLimits::default())
    }

    /// Opens an episode; a cut-off file gives [`Error::Incomplete`] (see [`crate::recover`]).
    pub fn open_with(path: impl AsRef<Path>, limits: &ReadLimits) -> Result<Self> {
        limits.validate()?;
        let path = path.as_ref();
        let mut b = Builder {
            path,
            limits,
            meta: None,
            profile_ok: false,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            frames: Vec::new(),
            images: Vec::new(),
            has_odom: Vec::new(),
            by_stamp: HashMap::new(),
        };
        let end = mcapio::scan(path, limits, |item| b.item(item))?;
        end.require_complete(path)?;
        let meta = b.meta.take().ok_or_else(|| Error::BadMeta {
            path: path.to_path_buf(),
            key: META_RECORD.into(),
            reason: "metadata record missing: not a navifleet episode".into(),
        })?;
        if !b.profile_ok {
            return Err(b.bad("(header)", "MCAP profile is not ros2".into()));
        }
        if let Some(i) = b.has_odom.iter().position(|h| !h) {
            return Err(b.bad(TOPIC_ODOM, format!("frame {i} has no odometry")));
        }
        Ok(EpisodeReader {
            shared: Arc::new(Shared {
                path: path.to_path_buf(),
                meta,
                frames: b.frames,
                images: b.images,
                limits: limits.clone(),
            }),
            fetcher: Fetcher::new(path, limits),
        })
    }

    /// The file this reader reads.
    pub fn path(&self) -> &Path {
        &self.shared.path
    }

    /// Provenance and constants of the episode.
    pub fn meta(&self) -> &EpisodeMeta {
        &self.shared.meta
    }

    /// Number of frames (ticks).
    pub fn len(&self) -> usize {
        self.shared.frames.len()
    }

    /// True for an episode without frames.
    pub fn is_empty(&self) -> bool {
        self.shared.frames.is_empty()
    }

    /// All frames, oldest first (no images).
    pub fn frames(&self) -> &[Frame] {
        &self.shared.frames
    }

    /// Odometry positions (x, y) in metres, one per frame; what sample construction needs.
    pub fn positions(&self) -> Vec<[f64; 2]> {
        self.shared.frames.iter().map(|f| [f.odom.x, f.odom.y]).collect()
    }

    /// Headings in radians, one per frame.
    pub fn yaws(&self) -> Vec<f64> {
        self.shared.frames.iter().map(|f| f.odom.yaw).collect()
    }

    /// The JPEG of frame `i`.
    pub fn jpeg(&mut self, i: usize) -> Result<Vec<u8>> {
        let loc = *self.shared.images.get(i).ok_or(Error::OutOfRange {
            what: "frame",
            index: i,
            len: self.shared.images.len(),
        })?;
        let data = self.fetcher.fetch(loc)?;
        let img: CompressedImage = cdr::decode(data, "sensor_msgs/msg/CompressedImage").map_err(|e| {
            Error::BadMessage { path: self.shared.path.clone(), topic: TOPIC_CAMERA.into(), reason: e.to_string() }
        })?;
        Ok(img.data)
    }

    /// Frame `i` decoded to RGB8.
    pub fn rgb(&mut self, i: usize) -> Result<RgbImage> {
        let jpeg = self.jpeg(i)?;
        let path = &self.shared.path;
        image_io::decode_rgb(&jpeg, &self.shared.limits, &|| format!("{} frame {i}", path.display()))
    }

    /// Closes the file and drops the cached chunk (the index stays), so a dataset of
    /// thousands of episodes holds only a few descriptors.
    pub fn release(&mut self) {
        self.fetcher.release();
    }
}
