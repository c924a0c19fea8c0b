//! Phase two of `synth`: per episode, prepare the task, drive the expert with frames recorded,
//! and write the demonstration as an MCAP episode — or note why there is none.
//!
//! Simulation problems (a task that cannot be prepared, an expert that times out or gets stuck)
//! skip the episode with a log line; I/O and encoding problems stop the run, since every later
//! episode would hit them too.

use std::path::Path;
use std::time::Instant;

use anyhow::{Context as _, Result, bail};
use navifleet_dataset::image_io::{PixelLayout, encode_jpeg};
use navifleet_dataset::{
    Cmd, EpisodeMeta, EpisodeReader, EpisodeStep, EpisodeWriter, Odom, Outcome, PARTIAL_SUFFIX, Source, WriterConfig,
    episode::episode_file_name,
};
use navifleet_sim::{EpisodeResult, SimConfig, Task, Termination};
use serde::Serialize;

use super::plan::{Job, SpecResult};
use crate::simargs::TaskArg;
use crate::{pool, progress};

/// Metadata key (under `extra.`) holding why the demonstration ended, so a resumed run can
/// rebuild its manifest entry from the file alone.
const TERMINATION_KEY: &str = "sim.termination";

/// Everything an episode needs besides its job and spec.
pub struct Context<'a> {
    /// Output folder.
    pub out: &'a Path,
    /// The run's simulator config (camera = recording size).
    pub cfg: &'a SimConfig,
    /// Task family (for the metadata).
    pub task: TaskArg,
    /// JPEG quality of the frames.
    pub jpeg_quality: u8,
    /// The folder holds an earlier run with the same parameters: its finished episodes are kept.
    pub resuming: bool,
}

/// Whether an attempt produced an episode file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// The episode file exists.
    Written,
    /// The task could not be sampled (or its world generated).
    SamplingFailed,
    /// The task could not be prepared (route, topological map, adaptation obstacles) or its
    /// expert not started.
    PrepareFailed,
    /// The expert did not reach the goal.
    ExpertFailed,
}

/// One line of `synth.json`'s episode list. Only values that follow from the parameters are
/// serialised, so the manifest is identical for any thread count and for resumed runs.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeEntry {
    /// Episode id.
    pub episode_id: String,
    /// Episode file name in the output folder, when written.
    pub file: Option<String>,
    /// `indoor` or `outdoor`.
    pub scene: &'static str,
    /// World generator seed.
    pub world_seed: u64,
    /// Task seed.
    pub task_seed: u64,
    /// Outcome of the attempt.
    pub status: Status,
    /// Why there is no episode (skipped attempts).
    pub skip_reason: Option<String>,
    /// Frames recorded.
    pub frames: u64,
    /// Episode file size in bytes.
    pub bytes: u64,
    /// How the drive ended (`goal_reached`, `timeout`, `stuck`), when it ran.
    pub termination: Option<String>,
    /// Distance driven, metres.
    pub path_length_m: Option<f64>,
    /// Collision events.
    pub collisions: Option<u32>,
    /// Kept from an earlier, interrupted run (reported, not serialised).
    #[serde(skip)]
    pub resumed: bool,
}

impl EpisodeEntry {
    /// An entry for `job` with nothing recorded yet.
    fn new(job: &Job, status: Status) -> EpisodeEntry {
        EpisodeEntry {
            episode_id: job.id.clone(),
            file: None,
            scene: job.scene.name(),
            world_seed: job.world_seed,
            task_seed: job.task_seed,
            status,
            skip_reason: None,
            frames: 0,
            bytes: 0,
            termination: None,
            path_length_m: None,
            collisions: None,
            resumed: false,
        }
    }

    /// A skipped attempt, logged.
    fn skipped(job: &Job, status: Status, reason: String) -> EpisodeEntry {
        tracing::warn!("skipping {}: {reason}", job.id);
        EpisodeEntry { skip_reason: Some(reason), ..EpisodeEntry::new(job, status) }
    }
}

/// The snake_case name of a termination, as the sim serialises it.
fn termination_name(t: Termination) -> String {
    serde_json::to_value(t).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_else(|| format!("{t:?}"))
}

/// Records every job on the pool; entries come back in job order.
pub fn record_all(jobs: &[Job], specs: &[SpecResult], ctx: &Context, threads: usize) -> Result<Vec<EpisodeEntry>> {
    let bar = progress::counter(jobs.len() as u64, "episodes");
    let entries = pool::map_ordered(jobs.len(), threads, |i| {
        let entry = record_one(&jobs[i], &specs[i], ctx);
        bar.inc(1);
        entry
    })?;
    bar.finish_and_clear();
    Ok(entries)
}

/// Where `job`'s episode file goes in `out`.
pub fn episode_path(out: &Path, job: &Job) -> std::path::PathBuf {
    out.join(episode_file_name(&job.id))
}

/// One attempt: keep a finished file from an earlier run, or simulate and write it.
fn record_one(job: &Job, spec: &SpecResult, ctx: &Context) -> Result<EpisodeEntry> {
    let file = episode_file_name(&job.id);
    let path = episode_path(ctx.out, job);
    let partial = ctx.out.join(format!("{file}{PARTIAL_SUFFIX}"));
    // Files of this episode in a folder without a manifest were not made by these parameters.
    for p in [&path, &partial] {
        if !ctx.resuming && p.exists() {
            bail!("{} already exists but is not from a synth run in this folder; use another --out", p.display());
        }
    }
    if path.exists() {
        return existing_entry(job, &path, file);
    }
    if partial.exists() {
        // Left by an interrupted run of these same parameters: regenerating it is exact.
        tracing::info!("removing the unfinished {} of an earlier run", partial.display());
        std::fs::remove_file(&partial).with_context(|| format!("removing {}", partial.display()))?;
    }
    let spec = match spec {
        Ok(s) => s,
        Err(reason) => return Ok(EpisodeEntry::skipped(job, Status::SamplingFailed, reason.clone())),
    };
    let started = Instant::now();
    let task = match Task::prepare(spec, ctx.cfg) {
        Ok(t) => t,
        Err(e) => return Ok(EpisodeEntry::skipped(job, Status::PrepareFailed, format!("preparing the task: {e}"))),
    };
    let demo = match task.demonstration(ctx.cfg) {
        Ok(d) => d,
        Err(e) => return Ok(EpisodeEntry::skipped(job, Status::PrepareFailed, format!("running the expert: {e}"))),
    };
    let m = &demo.metrics;
    if !m.success || demo.trajectory.steps.is_empty() {
        let reason = format!(
            "expert failed ({}, {:.1} m from the goal after {:.0} s)",
            termination_name(m.termination),
            m.final_goal_distance_m,
            m.time_s
        );
        let mut entry = EpisodeEntry::skipped(job, Status::ExpertFailed, reason);
        entry.termination = Some(termination_name(m.termination));
        return Ok(entry);
    }
    let finished = write_episode(&path, meta(job, ctx, &demo), &demo, ctx.jpeg_quality)
        .with_context(|| format!("writing episode {}", path.display()))?;
    tracing::info!(
        "wrote {} ({} frames, {:.1} m, {:.2} s)",
        job.id,
        finished.frames,
        m.path_length_m,
        started.elapsed().as_secs_f64()
    );
    Ok(EpisodeEntry {
        file: Some(file),
        frames: finished.frames,
        bytes: finished.bytes,
        termination: Some(termination_name(m.termination)),
        path_length_m: Some(m.path_length_m),
        collisions: Some(m.collisions),
        ..EpisodeEntry::new(job, Status::Written)
    })
}

/// The entry of an episode a previous run finished, read back from the file.
fn existing_entry(job: &Job, path: &Path, file: String) -> Result<EpisodeEntry> {
    let reader = EpisodeReader::open(path).with_context(|| format!("reading the existing {}", path.display()))?;
    let meta = reader.meta();
    if meta.episode_id != job.id || meta.source != Source::SimExpert {
        bail!("{} exists but is not episode {} of this run; use another --out", path.display(), job.id);
    }
    let bytes = std::fs::metadata(path).with_context(|| format!("reading {}", path.display()))?.len();
    tracing::info!("keeping {} from an earlier run", job.id);
    Ok(EpisodeEntry {
        file: Some(file),
        frames: reader.len() as u64,
        bytes,
        termination: meta.extra.get(TERMINATION_KEY).cloned(),
        path_length_m: meta.outcome.map(|o| o.path_length_m),
        collisions: meta.outcome.map(|o| o.collisions),
        resumed: true,
        ..EpisodeEntry::new(job, Status::Written)
    })
}

/// Provenance of a demonstration: the expert's nominal per-step distance as waypoint spacing,
/// the sim control rate, the world id and the seeds that regenerate it.
fn meta(job: &Job, ctx: &Context, demo: &EpisodeResult) -> EpisodeMeta {
    let robot = &ctx.cfg.robot;
    let mut meta = EpisodeMeta::new(&job.id, Source::SimExpert, robot.max_v / robot.control_hz, robot.control_hz);
    meta.world_id = Some(format!("sim-{}-w{}", job.scene.name(), job.world_seed));
    let cam = &ctx.cfg.camera;
    for (k, v) in [
        ("generator", format!("navifleet-worker {} synth", env!("CARGO_PKG_VERSION"))),
        ("sim.scene", job.scene.name().to_string()),
        ("sim.world_seed", job.world_seed.to_string()),
        ("sim.task", ctx.task.name().to_string()),
        ("sim.task_seed", job.task_seed.to_string()),
        ("sim.steering_noise_rad_s", ctx.cfg.expert.noise_std_rad_s.to_string()),
        ("sim.image_size", format!("{}x{}", cam.width, cam.height)),
        (TERMINATION_KEY, termination_name(demo.metrics.termination)),
    ] {
        meta.extra.insert(k.to_string(), v);
    }
    meta
}

/// Writes the steps of `demo` (JPEG frame, odometry with the commanded velocities, the command)
/// and its outcome. On failure the unfinished `.partial` is removed.
fn write_episode(
    path: &Path,
    meta: EpisodeMeta,
    demo: &EpisodeResult,
    quality: u8,
) -> Result<navifleet_dataset::FinishedEpisode> {
    let frames = demo.trajectory.frames.as_ref().context("the demonstration recorded no frames")?;
    // No fsync per chunk: an interrupted run regenerates unfinished episodes exactly; `finish`
    // still fsyncs and renames, so a finished file is durable.
    let config = WriterConfig { fsync_chunks: false, ..WriterConfig::default() };
    let mut writer = EpisodeWriter::create(path, meta, config)?;
    let partial = writer.partial_path().to_path_buf();
    let result = (|| {
        for (i, s) in demo.trajectory.steps.iter().enumerate() {
            let rgb = frames.get(i).with_context(|| format!("frame {i} is missing"))?;
            let step = EpisodeStep {
                stamp_ns: (s.time_s * 1e9).round() as u64,
                jpeg: encode_jpeg(rgb, frames.width, frames.height, PixelLayout::Rgb8, quality)?,
                odom: Odom { x: s.pose.x, y: s.pose.y, yaw: s.pose.yaw, linear_x: s.command.v, angular_z: s.command.w },
                cmd: Some(Cmd { linear_x: s.command.v, angular_z: s.command.w }),
                policy: None,
            };
            writer.add_step(&step)?;
        }
        let m = &demo.metrics;
        Ok(writer.finish(Some(Outcome {
            success: m.success,
            collisions: m.collisions,
            path_length_m: m.path_length_m,
        }))?)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&partial);
    }
    result
}
