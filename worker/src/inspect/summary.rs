//! The facts `inspect` reports about an episode, computed from its index (odometry and stamps)
//! and its first image; serialisable for `--json`, displayed as aligned text for people.

use std::collections::BTreeMap;
use std::fmt;
use std::path::PathBuf;

use anyhow::{Context, Result};
use navifleet_dataset::episode::{TOPIC_CAMERA, TOPIC_CMD_VEL, TOPIC_ODOM, TOPIC_POLICY};
use navifleet_dataset::image_io::dimensions;
use navifleet_dataset::{EpisodeReader, FORMAT_VERSION, ReadLimits, RecordingState};
use serde::Serialize;

/// Task result as recorded in the metadata.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct OutcomeView {
    /// The goal was reached.
    pub success: bool,
    /// Collision events.
    pub collisions: u32,
    /// Distance driven as the recorder measured it, metres.
    pub path_length_m: f64,
}

/// Messages on one topic.
#[derive(Debug, Clone, Serialize)]
pub struct TopicCount {
    /// Topic name.
    pub topic: &'static str,
    /// Messages on it (one per tick where present).
    pub messages: usize,
}

/// Everything `inspect` prints.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// The file.
    pub file: PathBuf,
    /// Its size in bytes.
    pub bytes: u64,
    /// Episode format version (this build reads only its own).
    pub format_version: u32,
    /// Episode id.
    pub episode_id: String,
    /// `sim_expert`, `gnm_import`, `rosbag_import` or `fleet`.
    pub source: &'static str,
    /// `recording`, `finished` or `recovered`.
    pub state: &'static str,
    /// Recording robot, where known.
    pub robot_id: Option<String>,
    /// Checkpoint that drove, where known.
    pub checkpoint_id: Option<String>,
    /// Simulator world or map, where known.
    pub world_id: Option<String>,
    /// Ticks.
    pub frames: usize,
    /// First to last tick plus one control period, seconds.
    pub duration_s: f64,
    /// Ticks per second.
    pub control_rate_hz: f64,
    /// Metres per step at nominal speed.
    pub metric_waypoint_spacing_m: f64,
    /// Length of the odometry polyline, metres.
    pub path_length_m: f64,
    /// Odometry bounding box, `[min_x, min_y, max_x, max_y]` metres.
    pub bbox_m: [f64; 4],
    /// Camera image size of the first frame, `[width, height]`.
    pub image_size: Option<[u32; 2]>,
    /// Mean JPEG size, bytes.
    pub jpeg_mean_bytes: f64,
    /// Task result, when recorded.
    pub outcome: Option<OutcomeView>,
    /// Topics with messages.
    pub topics: Vec<TopicCount>,
    /// Source-specific provenance.
    pub extra: BTreeMap<String, String>,
}

/// The metadata spelling of a state (the dataset crate keeps its own private).
fn state_name(s: RecordingState) -> &'static str {
    match s {
        RecordingState::Recording => "recording",
        RecordingState::Finished => "finished",
        RecordingState::Recovered => "recovered",
    }
}

impl Summary {
    /// Summarises `reader`'s episode (reads only the first image).
    pub fn of(reader: &mut EpisodeReader) -> Result<Summary> {
        let file = reader.path().to_path_buf();
        let bytes = std::fs::metadata(&file).with_context(|| format!("reading {}", file.display()))?.len();
        let meta = reader.meta().clone();
        let frames = reader.frames();
        let pts = reader.positions();
        let path_length_m = pts.windows(2).map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1])).sum();
        let bbox_m = pts.iter().fold([f64::MAX, f64::MAX, f64::MIN, f64::MIN], |b, p| {
            [b[0].min(p[0]), b[1].min(p[1]), b[2].max(p[0]), b[3].max(p[1])]
        });
        let bbox_m = if pts.is_empty() { [0.0; 4] } else { bbox_m };
        let span_s = match (frames.first(), frames.last()) {
            (Some(a), Some(b)) => (b.stamp_ns - a.stamp_ns) as f64 / 1e9 + 1.0 / meta.control_rate_hz,
            _ => 0.0,
        };
        let count = |f: &dyn Fn(&navifleet_dataset::Frame) -> bool| frames.iter().filter(|x| f(x)).count();
        let topics = [
            (TOPIC_CAMERA, frames.len()),
            (TOPIC_ODOM, frames.len()),
            (TOPIC_CMD_VEL, count(&|f| f.cmd.is_some())),
            (TOPIC_POLICY, count(&|f| f.policy.is_some())),
        ]
        .into_iter()
        .filter(|(_, n)| *n > 0)
        .map(|(topic, messages)| TopicCount { topic, messages })
        .collect();
        let jpeg_mean_bytes = frames.iter().map(|f| f.jpeg_len as f64).sum::<f64>() / frames.len().max(1) as f64;
        let image_size = if reader.is_empty() {
            None
        } else {
            let jpeg = reader.jpeg(0).context("reading the first frame")?;
            let (w, h) = dimensions(&jpeg, &ReadLimits::default(), &|| format!("{} frame 0", file.display()))?;
            Some([w, h])
        };
        Ok(Summary {
            bytes,
            format_version: FORMAT_VERSION,
            episode_id: meta.episode_id,
            source: meta.source.as_str(),
            state: state_name(meta.state),
            robot_id: meta.robot_id,
            checkpoint_id: meta.checkpoint_id,
            world_id: meta.world_id,
            frames: reader.len(),
            duration_s: span_s,
            control_rate_hz: meta.control_rate_hz,
            metric_waypoint_spacing_m: meta.metric_waypoint_spacing,
            path_length_m,
            bbox_m,
            image_size,
            jpeg_mean_bytes,
            outcome: meta.outcome.map(|o| OutcomeView {
                success: o.success,
                collisions: o.collisions,
                path_length_m: o.path_length_m,
            }),
            topics,
            extra: meta.extra,
            file,
        })
    }
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let opt = |v: &Option<String>| v.clone().unwrap_or_else(|| "-".into());
        let b = self.bbox_m;
        writeln!(f, "episode        {}", self.episode_id)?;
        writeln!(f, "file           {} ({:.2} MB)", self.file.display(), self.bytes as f64 / 1e6)?;
        writeln!(f, "source         {}   state {}   format v{}", self.source, self.state, self.format_version)?;
        writeln!(
            f,
            "robot          {}   checkpoint {}   world {}",
            opt(&self.robot_id),
            opt(&self.checkpoint_id),
            opt(&self.world_id)
        )?;
        writeln!(f, "frames         {} over {:.2} s at {} Hz", self.frames, self.duration_s, self.control_rate_hz)?;
        if let Some([w, h]) = self.image_size {
            writeln!(f, "images         {w}x{h} JPEG, {:.1} kB on average", self.jpeg_mean_bytes / 1e3)?;
        }
        writeln!(f, "spacing        {} m per step", self.metric_waypoint_spacing_m)?;
        writeln!(f, "path (odom)    {:.2} m", self.path_length_m)?;
        writeln!(
            f,
            "bounding box   x {:.2} .. {:.2}, y {:.2} .. {:.2} ({:.1} x {:.1} m)",
            b[0],
            b[2],
            b[1],
            b[3],
            b[2] - b[0],
            b[3] - b[1]
        )?;
        match &self.outcome {
            Some(o) => writeln!(
                f,
                "outcome        {}, {} collisions, {:.2} m driven",
                if o.success { "success" } else { "failure" },
                o.collisions,
                o.path_length_m
            )?,
            None => writeln!(f, "outcome        not recorded")?,
        }
        let topics: Vec<String> = self.topics.iter().map(|t| format!("{} ({})", t.topic, t.messages)).collect();
        write!(f, "topics         {}", topics.join(", "))?;
        if !self.extra.is_empty() {
            write!(f, "\nextra")?;
            for (k, v) in &self.extra {
                write!(f, "\n  {k:<26} {v}")?;
            }
        }
        Ok(())
    }
}
