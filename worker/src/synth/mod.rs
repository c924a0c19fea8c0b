//! `synth`: expert demonstrations in seeded simulator worlds, one MCAP episode per successful
//! demonstration, plus `synth.json` (the exact parameters and every episode, written or skipped)
//! and `sim-config.json` (the effective simulator config) so a run can be reproduced or resumed.
//!
//! Episode `i` is task `i % K` of world `i / K` (`K` = `--episodes-per-world`); world `w` has seed
//! `--seed + w` and, with `--scene both`, is indoor for even `w` and outdoor for odd `w`. Work runs
//! in two parallel phases — sample task specs per world, then prepare, drive and record per
//! episode — and everything written is a function of the parameters alone, not of `--threads`.
//! Rerunning with the same parameters into the same folder resumes: finished episodes are kept.

mod manifest;
mod plan;
mod record;

use std::fmt;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::ValueEnum;
use navifleet_dataset::image_io::DEFAULT_JPEG_QUALITY;
use navifleet_sim::SimConfig;
use serde::Serialize;

use crate::pool;
use crate::simargs::{ImageSize, SimArgs, TaskArg};
use manifest::Params;
use record::Status;

/// Flags of `synth`; also its configuration.
#[derive(Debug, Clone, clap::Args)]
pub struct SynthArgs {
    /// Output folder (created if missing): `<episode id>.mcap` files, `synth.json`, `sim-config.json`.
    #[arg(long, value_name = "DIR", env = "NAVIFLEET_SYNTH_OUT")]
    pub out: PathBuf,
    /// Scene family of the worlds; `both` alternates indoor and outdoor worlds.
    #[arg(long, value_enum, default_value_t = SceneChoice::Both, env = "NAVIFLEET_SYNTH_SCENE")]
    pub scene: SceneChoice,
    /// Number of demonstrations to attempt (failed ones are skipped, not retried).
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..), env = "NAVIFLEET_SYNTH_EPISODES")]
    pub episodes: u32,
    /// Demonstrations per world (task seeds 0..K); more worlds give more visual variety.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..), env = "NAVIFLEET_SYNTH_EPISODES_PER_WORLD")]
    pub episodes_per_world: u32,
    /// Seed of the first world; world `w` uses `seed + w`.
    #[arg(long, default_value_t = 0, env = "NAVIFLEET_SYNTH_SEED")]
    pub seed: u64,
    /// Task family: `adaptation` adds obstacles the expert drives around.
    #[arg(long, value_enum, default_value_t = TaskArg::Basic, env = "NAVIFLEET_SYNTH_TASK")]
    pub task: TaskArg,
    /// Expert steering noise in rad/s for more diverse, recovering demonstrations. Default: the
    /// sim config's `expert.noise_std_rad_s` (0 built in).
    #[arg(long, allow_negative_numbers = true, value_name = "RAD_S", env = "NAVIFLEET_SYNTH_STEERING_NOISE")]
    pub steering_noise: Option<f64>,
    /// Recorded camera size; 160x120 matches the reference's processed bags (the policy later
    /// crops 4:3 and resizes to 96x96).
    #[arg(long, default_value = "160x120", value_name = "WxH", env = "NAVIFLEET_SYNTH_IMAGE_SIZE")]
    pub image_size: ImageSize,
    /// JPEG quality of the recorded frames (1-100).
    #[arg(long, default_value_t = DEFAULT_JPEG_QUALITY, value_parser = clap::value_parser!(u8).range(1..=100), env = "NAVIFLEET_SYNTH_JPEG_QUALITY")]
    pub jpeg_quality: u8,
    /// Simulator settings.
    #[command(flatten)]
    pub sim: SimArgs,
    /// Worker threads. Default: all available cores. Output does not depend on it.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096), env = "NAVIFLEET_THREADS")]
    pub threads: Option<u32>,
}

/// `--scene`: one family, or both alternating by world.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SceneChoice {
    /// Office floors only.
    Indoor,
    /// City districts only.
    Outdoor,
    /// Even worlds indoor, odd worlds outdoor.
    Both,
}

/// What `synth` did, printed as its summary line.
#[derive(Debug)]
pub struct SynthReport {
    /// Output folder.
    pub out: PathBuf,
    /// Episodes now on disk (recorded this run or kept from an earlier one).
    pub written: usize,
    /// Of `written`, those already present from an interrupted earlier run.
    pub resumed: usize,
    /// Attempts that produced no episode, by reason.
    pub skipped: manifest::SkipCounts,
    /// Frames in the episodes on disk.
    pub frames: u64,
    /// Bytes of the episodes on disk.
    pub bytes: u64,
    /// Wall time of the run.
    pub seconds: f64,
    /// Threads used.
    pub threads: usize,
}

impl fmt::Display for SynthReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "synth: {} episodes written", self.written)?;
        if self.resumed > 0 {
            write!(f, " ({} kept from an earlier run)", self.resumed)?;
        }
        write!(f, ", {} skipped", self.skipped.total())?;
        if self.skipped.total() > 0 {
            write!(f, " ({})", self.skipped)?;
        }
        write!(
            f,
            "; {} frames, {:.1} MB, {:.1} s on {} threads -> {}",
            self.frames,
            self.bytes as f64 / 1e6,
            self.seconds,
            self.threads,
            self.out.join(manifest::MANIFEST).display()
        )
    }
}

/// The simulator config of the run: the file's (or default) settings with the recording camera
/// size and steering noise from the flags, validated before any work starts.
fn sim_config(args: &SynthArgs) -> Result<SimConfig> {
    let mut cfg = args.sim.load()?;
    cfg.camera.width = args.image_size.width;
    cfg.camera.height = args.image_size.height;
    if let Some(noise) = args.steering_noise {
        cfg.expert.noise_std_rad_s = noise;
    }
    cfg.validate().context("invalid simulator settings (check --steering-noise and --sim-config)")?;
    Ok(cfg)
}

/// Runs `synth`: plan, sample, record, write the manifest.
pub fn run(args: &SynthArgs) -> Result<SynthReport> {
    let started = Instant::now();
    let cfg = sim_config(args)?;
    let params = Params::new(args, &cfg);
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating output folder {}", args.out.display()))?;
    let resuming = manifest::check_existing(&args.out, &params)?;
    // Claim the folder for these parameters before the first episode, so an interrupted run is
    // recognised (and resumed, or refused for other parameters) the next time.
    manifest::write(&args.out, &params, &cfg, &[], false)?;
    let threads = args.threads.map_or_else(pool::default_threads, |t| t as usize);
    let jobs = plan::jobs(args)?;
    tracing::info!(
        episodes = jobs.len(),
        worlds = jobs.last().map_or(0, |j| j.world + 1),
        threads,
        resuming,
        "synth into {}",
        args.out.display()
    );
    let specs = plan::sample_specs(&jobs, args.task.into(), &cfg, threads, |j| {
        resuming && record::episode_path(&args.out, j).exists()
    })?;
    let ctx = record::Context { out: &args.out, cfg: &cfg, task: args.task, jpeg_quality: args.jpeg_quality, resuming };
    let entries = record::record_all(&jobs, &specs, &ctx, threads)?;
    manifest::write(&args.out, &params, &cfg, &entries, true)?;

    let written: Vec<_> = entries.iter().filter(|e| e.status == Status::Written).collect();
    let report = SynthReport {
        out: args.out.clone(),
        written: written.len(),
        resumed: written.iter().filter(|e| e.resumed).count(),
        skipped: manifest::SkipCounts::of(&entries),
        frames: written.iter().map(|e| e.frames).sum(),
        bytes: written.iter().map(|e| e.bytes).sum(),
        seconds: started.elapsed().as_secs_f64(),
        threads,
    };
    if report.written == 0 {
        let first = entries.iter().find_map(|e| e.skip_reason.as_deref().map(|r| format!("{}: {r}", e.episode_id)));
        bail!("no episode was written ({} skipped; first: {})", report.skipped.total(), first.unwrap_or_default());
    }
    Ok(report)
}
