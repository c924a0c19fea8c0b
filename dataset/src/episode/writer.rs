//! Streaming episode writer.
//!
//! Records into `<path>.partial`, closing a chunk every few ticks so a crash loses little;
//! `finish` writes the outcome and the summary, fsyncs and renames to `<path>`. A `.partial`
//! left behind by a crash is turned into a valid episode by [`crate::recover`].

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use mcap::records::{MessageHeader, Metadata};

use super::frame::{EpisodeStep, Odom, PolicyOutput};
use super::meta::{EpisodeMeta, META_RECORD, Outcome, RecordingState};
use super::schemas;
use super::{FRAME_BASE, FRAME_CAMERA, FRAME_ODOM};
use crate::error::{Error, Result};
use crate::limits::ReadLimits;
use crate::{fsutil, image_io};
use navifleet_ros2::msgs::{
    self as cdr, CameraInfo, Cov36, Header, Pose, PoseStamped, PoseWithCovariance, Quaternion, RegionOfInterest,
    TfMessage, Time, Transform, TransformStamped, Twist, TwistWithCovariance, Vector3,
};

/// How the writer trades durability against overhead.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WriterConfig {
    /// Close the current chunk once it holds this many uncompressed bytes. Bounds what a crash
    /// loses. Default 256 KiB (about 40 ticks of 160×120 JPEG).
    pub chunk_bytes: u64,
    /// Close the current chunk after this many ticks even if it is small. Default 20 (5 s at
    /// 4 Hz), so a crash loses at most 5 s.
    pub chunk_ticks: u32,
    /// fsync after every closed chunk, so power loss (not only a crash) keeps it. Default true.
    pub fsync_chunks: bool,
    /// zstd level for chunks; 0 means zstd's default (3). JPEGs barely compress, so higher
    /// levels only cost CPU on the robot. Default 0.
    pub zstd_level: u32,
    /// JPEG payloads larger than this are rejected (bytes). Default 16 MiB.
    pub max_jpeg_bytes: usize,
}

impl Default for WriterConfig {
    fn default() -> Self {
        WriterConfig {
            chunk_bytes: 256 << 10,
            chunk_ticks: 20,
            fsync_chunks: true,
            zstd_level: 0,
            max_jpeg_bytes: 16 << 20,
        }
    }
}

impl WriterConfig {
    /// Names the first out-of-range field.
    pub fn validate(&self) -> Result<()> {
        if self.chunk_bytes == 0 || self.chunk_bytes > (64 << 20) {
            return Err(Error::config("WriterConfig", "chunk_bytes", "must be in 1..=64 MiB"));
        }
        if self.chunk_ticks == 0 {
            return Err(Error::config("WriterConfig", "chunk_ticks", "must be >= 1"));
        }
        if self.zstd_level > 22 {
            return Err(Error::config("WriterConfig", "zstd_level", "must be 0..=22"));
        }
        if self.max_jpeg_bytes == 0 {
            return Err(Error::config("WriterConfig", "max_jpeg_bytes", "must be > 0"));
        }
        Ok(())
    }
}

/// What [`EpisodeWriter::finish`] produced.
#[derive(Debug, Clone, PartialEq)]
pub struct FinishedEpisode {
    /// The final episode file.
    pub path: PathBuf,
    /// Number of ticks written.
    pub frames: u64,
    /// File size in bytes.
    pub bytes: u64,
}

/// The file under the mcap writer: `flush` (called by mcap when a chunk closes) also fsyncs.
struct DurableFile {
    file: File,
    sync_on_flush: bool,
}

impl Write for DurableFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.file.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()?;
        if self.sync_on_flush {
            self.file.sync_data()?;
        }
        Ok(())
    }
}

impl Seek for DurableFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.file.seek(pos)
    }
}

/// A channel of the file: its index in [`schemas::CHANNELS`].
#[derive(Clone, Copy)]
enum Topic {
    Camera,
    Odom,
    Cmd,
    Policy,
    Tf,
    CameraInfo,
    Waypoints,
}

/// How many [`Topic`]s there are (one per [`schemas::CHANNELS`] entry, in its order).
const TOPICS: usize = schemas::CHANNELS.len();

/// Writes one episode tick by tick.
pub struct EpisodeWriter {
    mcap: mcap::Writer<BufWriter<DurableFile>>,
    meta: EpisodeMeta,
    partial: PathBuf,
    target: PathBuf,
    config: WriterConfig,
    channels: [Option<u16>; TOPICS],
    sequence: u32,
    last_stamp: Option<u64>,
    frames: u64,
    chunk_bytes: u64,
    chunk_ticks: u32,
}

impl EpisodeWriter {
    /// Starts recording the episode that will end up at `path` (written as `path.partial`
    /// until [`finish`](Self::finish)). Refuses to overwrite a finished or partial episode.
    pub fn create(path: impl AsRef<Path>, meta: EpisodeMeta, config: WriterConfig) -> Result<Self> {
        config.validate()?;
        meta.validate()?;
        let target = path.as_ref().to_path_buf();
        if target.exists() {
            return Err(Error::Episode {
                episode: meta.episode_id,
                reason: format!("{} already exists", target.display()),
            });
        }
        let partial = fsutil::partial_path(&target);
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&partial)
            .map_err(|e| Error::io("create (recover or remove a stale .partial first)", &partial, e))?;
        if config.fsync_chunks {
            // fsync of the file alone does not make a new directory entry durable.
            fsutil::sync_dir(partial.parent().unwrap_or(Path::new(".")))?;
        }
        let durable = DurableFile { file, sync_on_flush: config.fsync_chunks };
        match Self::start(durable, meta, &partial, target, config) {
            Ok(w) => Ok(w),
            Err(e) => {
                // Nothing was recorded yet: leave no stale partial behind.
                let _ = std::fs::remove_file(&partial);
                Err(e)
            }
        }
    }

    fn start(
        durable: DurableFile,
        mut meta: EpisodeMeta,
        partial: &Path,
        target: PathBuf,
        config: WriterConfig,
    ) -> Result<Self> {
        let opts = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(config.zstd_level)
            .compression_threads(0)
            .profile("ros2")
            .library(format!("navifleet-dataset/{}", env!("CARGO_PKG_VERSION")))
            // Chunks are closed here, between ticks, never in the middle of one.
            .chunk_size(None)
            // Buffer each chunk and write it whole: a crash then leaves either a complete
            // chunk or a short tail, never a chunk header with placeholder lengths.
            .disable_seeking(true);
        let mcap = opts.create(BufWriter::with_capacity(1 << 16, durable)).map_err(|e| mcap_error(partial, e))?;
        meta.state = RecordingState::Recording;
        meta.outcome = None;
        let mut w = EpisodeWriter {
            mcap,
            meta,
            partial: partial.to_path_buf(),
            target,
            config,
            channels: [None; TOPICS],
            sequence: 0,
            last_stamp: None,
            frames: 0,
            chunk_bytes: 0,
            chunk_ticks: 0,
        };
        w.write_meta()?;
        w.mcap.flush().map_err(|e| mcap_error(&w.partial, e))?;
        Ok(w)
    }

    /// The file being written (useful to upload or recover after a crash).
    pub fn partial_path(&self) -> &Path {
        &self.partial
    }

    /// Ticks written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// The metadata as it will be stored.
    pub fn meta(&self) -> &EpisodeMeta {
        &self.meta
    }

    /// Appends one tick. Stamps must strictly increase; the JPEG must be a JPEG.
    pub fn add_step(&mut self, step: &EpisodeStep) -> Result<()> {
        self.check_step(step)?;
        let stamp =
            Time::from_ns(step.stamp_ns).ok_or_else(|| self.bad("stamp_ns beyond ROS time (year 2038)".into()))?;
        let image = cdr::CompressedImage {
            header: Header { stamp, frame_id: FRAME_CAMERA.into() },
            format: "jpeg".into(),
            data: step.jpeg.clone(),
        };
        let image = cdr::encode(&image, "sensor_msgs/msg/CompressedImage")?;
        self.put(Topic::Camera, step.stamp_ns, &image)?;
        let (width, height) = image_io::dimensions(&step.jpeg, &ReadLimits::default(), &|| {
            format!("episode {} frame {}", self.meta.episode_id, self.frames)
        })?;
        let info = camera_info(stamp, width, height);
        self.put(Topic::CameraInfo, step.stamp_ns, &cdr::encode(&info, "sensor_msgs/msg/CameraInfo")?)?;
        let odom = cdr::encode(&odometry(stamp, &step.odom), "nav_msgs/msg/Odometry")?;
        self.put(Topic::Odom, step.stamp_ns, &odom)?;
        self.put(Topic::Tf, step.stamp_ns, &cdr::encode(&tf(stamp, &step.odom), "tf2_msgs/msg/TFMessage")?)?;
        if let Some(cmd) = &step.cmd {
            let t = Twist {
                linear: Vector3 { x: cmd.linear_x, y: 0.0, z: 0.0 },
                angular: Vector3 { x: 0.0, y: 0.0, z: cmd.angular_z },
            };
            self.put(Topic::Cmd, step.stamp_ns, &cdr::encode(&t, "geometry_msgs/msg/Twist")?)?;
        }
        if let Some(p) = &step.policy {
            let msg = policy_msg(stamp, p);
            self.put(Topic::Policy, step.stamp_ns, &cdr::encode(&msg, "navifleet_msgs/msg/PolicyStep")?)?;
            self.put(Topic::Waypoints, step.stamp_ns, &cdr::encode(&path(stamp, p), "nav_msgs/msg/Path")?)?;
        }
        self.last_stamp = Some(step.stamp_ns);
        self.frames += 1;
        self.chunk_ticks += 1;
        if self.chunk_bytes >= self.config.chunk_bytes || self.chunk_ticks >= self.config.chunk_ticks {
            self.mcap.flush().map_err(|e| mcap_error(&self.partial, e))?;
            self.chunk_bytes = 0;
            self.chunk_ticks = 0;
        }
        Ok(())
    }

    /// Adds `key = value` to the metadata's `extra` map for what is known only at the end of an
    /// episode (why it ended, the environment's final state). It lands in the final metadata
    /// record that [`EpisodeWriter::finish`] writes; a crashed file keeps the first record.
    pub fn annotate(&mut self, key: impl Into<String>, value: impl Into<String>) {
        self.meta.extra.insert(key.into(), value.into());
    }

    /// Writes the outcome and the summary, fsyncs, and moves the file to its final name.
    pub fn finish(mut self, outcome: Option<Outcome>) -> Result<FinishedEpisode> {
        self.meta.outcome = outcome;
        self.meta.state = RecordingState::Finished;
        self.meta.validate()?;
        self.write_meta()?;
        self.mcap.finish().map_err(|e| mcap_error(&self.partial, e))?;
        let buffered = self.mcap.into_inner();
        let durable = buffered.into_inner().map_err(|e| Error::io("flush", &self.partial, e.into_error()))?;
        fsutil::sync_file(&durable.file, &self.partial)?;
        let bytes = durable.file.metadata().map_err(|e| Error::io("stat", &self.partial, e))?.len();
        drop(durable);
        fsutil::persist(&self.partial, &self.target)?;
        Ok(FinishedEpisode { path: self.target, frames: self.frames, bytes })
    }

    fn write_meta(&mut self) -> Result<()> {
        let record = Metadata { name: META_RECORD.into(), metadata: self.meta.to_map() };
        self.mcap.write_metadata(&record).map_err(|e| mcap_error(&self.partial, e))
    }

    fn bad(&self, reason: String) -> Error {
        Error::Episode { episode: self.meta.episode_id.clone(), reason }
    }

    fn check_step(&self, step: &EpisodeStep) -> Result<()> {
        if let Some(last) = self.last_stamp
            && step.stamp_ns <= last
        {
            return Err(self.bad(format!("stamp {} not after previous stamp {last}", step.stamp_ns)));
        }
        if step.jpeg.len() < 4 || step.jpeg[..2] != [0xFF, 0xD8] {
            return Err(self.bad(format!("frame {}: payload is not a JPEG (no SOI marker)", self.frames)));
        }
        if step.jpeg.len() > self.config.max_jpeg_bytes {
            return Err(self.bad(format!("frame {}: JPEG of {} bytes > max_jpeg_bytes", self.frames, step.jpeg.len())));
        }
        let o = &step.odom;
        let mut finite = [o.x, o.y, o.yaw, o.linear_x, o.angular_z].iter().all(|v| v.is_finite());
        if let Some(c) = &step.cmd {
            finite &= c.linear_x.is_finite() && c.angular_z.is_finite();
        }
        if let Some(p) = &step.policy {
            finite &= p.latency_ms.is_finite() && p.waypoints.iter().flatten().all(|v| v.is_finite());
            if p.checkpoint_id.len() > 256 {
                return Err(self.bad("policy.checkpoint_id longer than 256 bytes".into()));
            }
        }
        if !finite {
            return Err(self.bad(format!("frame {}: non-finite odometry, command or waypoint", self.frames)));
        }
        Ok(())
    }

    fn put(&mut self, topic: Topic, stamp_ns: u64, data: &[u8]) -> Result<()> {
        let channel_id = self.channel(topic)?;
        let header = MessageHeader { channel_id, sequence: self.sequence, log_time: stamp_ns, publish_time: stamp_ns };
        self.sequence = self.sequence.wrapping_add(1);
        self.mcap.write_to_known_channel(&header, data).map_err(|e| mcap_error(&self.partial, e))?;
        self.chunk_bytes += data.len() as u64 + 31;
        Ok(())
    }

    /// Declares channels on first use, so a file has only the topics it really carries.
    fn channel(&mut self, topic: Topic) -> Result<u16> {
        if let Some(id) = self.channels[topic as usize] {
            return Ok(id);
        }
        let (name, type_name) = schemas::CHANNELS[topic as usize];
        let schema = schemas::schema(type_name)?;
        let sid = self
            .mcap
            .add_schema(&schema.name, "ros2msg", schema.text.as_bytes())
            .map_err(|e| mcap_error(&self.partial, e))?;
        let mut md = BTreeMap::new();
        md.insert(schemas::QOS_KEY.to_string(), schemas::offered_qos_profiles().to_string());
        let id = self.mcap.add_channel(sid, name, "cdr", &md).map_err(|e| mcap_error(&self.partial, e))?;
        self.channels[topic as usize] = Some(id);
        Ok(id)
    }
}

fn odometry(stamp: Time, o: &Odom) -> cdr::Odometry {
    cdr::Odometry {
        header: Header { stamp, frame_id: FRAME_ODOM.into() },
        child_frame_id: FRAME_BASE.into(),
        pose: PoseWithCovariance {
            pose: Pose { position: Vector3 { x: o.x, y: o.y, z: 0.0 }, orientation: Quaternion::from_yaw(o.yaw) },
            covariance: Cov36([0.0; 36]),
        },
        twist: TwistWithCovariance {
            twist: Twist {
                linear: Vector3 { x: o.linear_x, y: 0.0, z: 0.0 },
                angular: Vector3 { x: 0.0, y: 0.0, z: o.angular_z },
            },
            covariance: Cov36([0.0; 36]),
        },
    }
}

/// The robot's pose as `/tf`'s odom → base_link transform.
fn tf(stamp: Time, o: &Odom) -> TfMessage {
    TfMessage {
        transforms: vec![TransformStamped {
            header: Header { stamp, frame_id: FRAME_ODOM.into() },
            child_frame_id: FRAME_BASE.into(),
            transform: Transform {
                translation: Vector3 { x: o.x, y: o.y, z: 0.0 },
                rotation: Quaternion::from_yaw(o.yaw),
            },
        }],
    }
}

/// The frame size, uncalibrated (ROS's convention: all-zero intrinsics), identity rectification.
fn camera_info(stamp: Time, width: u32, height: u32) -> CameraInfo {
    let identity = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    CameraInfo {
        header: Header { stamp, frame_id: FRAME_CAMERA.into() },
        height,
        width,
        distortion_model: String::new(),
        d: Vec::new(),
        k: [0.0; 9],
        r: identity,
        p: [0.0; 12],
        binning_x: 0,
        binning_y: 0,
        roi: RegionOfInterest::default(),
    }
}

/// The policy's waypoints as a path in the robot frame.
fn path(stamp: Time, p: &PolicyOutput) -> cdr::Path {
    let header = Header { stamp, frame_id: FRAME_BASE.into() };
    let poses = p
        .waypoints
        .iter()
        .map(|w| PoseStamped {
            header: header.clone(),
            pose: Pose {
                position: Vector3 { x: f64::from(w[0]), y: f64::from(w[1]), z: 0.0 },
                orientation: Quaternion::from_yaw(0.0),
            },
        })
        .collect();
    cdr::Path { header, poses }
}

fn policy_msg(stamp: Time, p: &PolicyOutput) -> cdr::PolicyStepMsg {
    cdr::PolicyStepMsg {
        // Waypoints are in the robot frame.
        header: Header { stamp, frame_id: FRAME_BASE.into() },
        checkpoint_id: p.checkpoint_id.clone(),
        waypoints: p.waypoints.iter().flatten().copied().collect(),
        latency_ms: p.latency_ms,
        intervention: p.intervention,
        source: p.source.as_u8(),
    }
}

fn mcap_error(path: &Path, e: mcap::McapError) -> Error {
    match e {
        mcap::McapError::Io(io) => Error::io("write", path, io),
        other => Error::io("write", path, std::io::Error::other(other.to_string())),
    }
}
