//! Evaluation: closed-loop rollouts of a checkpoint in the simulator, scored per episode.
//!
//! | file | concept |
//! |---|---|
//! | `mod.rs` | `eval-local`: flags, the loop over seeds with a progress bar, JSONL output, the report |
//! | [`episode`] | [`run_episode`]: one [`EvalEpisodeSpec`] → one [`EvalResult`], no networking; the oracles |
//! | [`diagnosis`] | localisation error against the exact pose, the episode's failure class |
//! | [`remote`] | [`remote::run_remote_episode`]: the same episode against an environment server (`--eval-environment zenoh`) |
//! | [`net`] | the job loop inside `serve`: eval token, jobs, verified checkpoint fetch, results |
//!
//! `eval-local` is the offline twin of the distributed evaluation: the same `run_episode`, with
//! the checkpoint from a folder instead of the fetcher and results on stdout / in a file instead
//! of on the network.

pub mod diagnosis;
pub mod episode;
pub mod net;
pub mod remote;

use std::fmt;
use std::io::Write;
use std::ops::Range;
use std::path::PathBuf;
use std::str::FromStr;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use navifleet_policy::checkpoint::load_policy;
use navifleet_policy::config::PriorKind;
use navifleet_policy::device::DeviceSpec;
use navifleet_protocol::{CheckpointId, EvalEpisodeSpec, EvalOracle, EvalResult, OutcomeClass, WorkerId};
use navifleet_sim::SceneKind;

use crate::progress;
use crate::simargs::{ImageSize, SceneArg, SimArgs, TaskArg};
use episode::{EpisodeParams, NavigatorOverrides, run_episode, wire_prior};

/// Most episodes one `eval-local` run takes (the distributed job's limit).
const MAX_EPISODES: u64 = navifleet_protocol::MAX_JOB_EPISODES as u64;

/// Flags of `eval-local`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalLocalArgs {
    /// Policy folder written by `navifleet_policy::checkpoint::save_policy` (policy.json +
    /// weights), or a checkpoint blob from a store (`<store>/<id>/blob`).
    #[arg(long, value_name = "PATH", env = "NAVIFLEET_EVAL_POLICY")]
    pub policy: PathBuf,
    /// Map nodes the navigator looks at behind its closest node (default: the navigator's, 4).
    #[arg(long, value_parser = clap::value_parser!(u32).range(0..=1000), env = "NAVIFLEET_EVAL_RADIUS")]
    pub radius: Option<u32>,
    /// Latch the goal only when the distance head also puts the goal node within this many
    /// steps (default: the navigator's).
    #[arg(long, env = "NAVIFLEET_EVAL_GOAL_STOP_DISTANCE")]
    pub goal_stop_distance: Option<f64>,
    /// Scene family.
    #[arg(long, value_enum, default_value_t = SceneArg::Indoor, env = "NAVIFLEET_EVAL_SCENE")]
    pub scene: SceneArg,
    /// Seed of the world generator.
    #[arg(long, default_value_t = 0, env = "NAVIFLEET_EVAL_WORLD_SEED")]
    pub world_seed: u64,
    /// Task family.
    #[arg(long, value_enum, default_value_t = TaskArg::Basic, env = "NAVIFLEET_EVAL_TASK")]
    pub task: TaskArg,
    /// Task seeds, `A..B` (B excluded), `A..=B` or one number; one episode per seed.
    #[arg(long, default_value = "0..1", value_name = "RANGE", env = "NAVIFLEET_EVAL_SEEDS")]
    pub seeds: SeedRange,
    /// Bridge sampler steps k (0 follows the prior sample itself).
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(0..=1000), env = "NAVIFLEET_EVAL_K")]
    pub k: u32,
    /// Action chunks sampled per control step (the first is followed).
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=256), env = "NAVIFLEET_EVAL_NUM_SAMPLES")]
    pub num_samples: u32,
    /// Prior that starts the bridge (gaussian, rule, cvae). Default: the checkpoint's.
    #[arg(long, value_name = "PRIOR", env = "NAVIFLEET_EVAL_PRIOR")]
    pub prior: Option<PriorKind>,
    /// Control-step cap per episode on top of the task's time limit; 0 = none.
    #[arg(long, default_value_t = 0, env = "NAVIFLEET_EVAL_MAX_STEPS")]
    pub max_steps: u32,
    /// Camera size, applied over the sim config; 160x120 is what `synth` records, so the model
    /// sees frames cropped and resized exactly like its training frames.
    #[arg(long, default_value = "160x120", value_name = "WxH", env = "NAVIFLEET_EVAL_IMAGE_SIZE")]
    pub image_size: ImageSize,
    /// JPEG round trip of every frame at this quality (synth records 90). Default: lossless.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=100), env = "NAVIFLEET_EVAL_JPEG_QUALITY")]
    pub jpeg_quality: Option<u8>,
    /// Inference device: flex (CPU), or tch / tch-cuda:N / cuda:N where compiled in.
    #[arg(long, default_value = "flex", env = "NAVIFLEET_EVAL_DEVICE")]
    pub device: DeviceSpec,
    /// Replace one part of the policy with ground truth: `true-localisation` (the policy's
    /// actions from the map node nearest the exact pose) or `expert-actions` (the learned
    /// localisation, the expert driving to its sub-goal), to see which part fails.
    #[arg(long, value_enum, default_value_t = OracleArg::None, env = "NAVIFLEET_EVAL_ORACLE")]
    pub oracle: OracleArg,
    /// Write every result as one JSON line (the wire's `EvalResult`) to this file.
    #[arg(long, value_name = "FILE", env = "NAVIFLEET_EVAL_OUT")]
    pub out: Option<PathBuf>,
    /// Worker id reported in the results.
    #[arg(long, default_value = "local", value_name = "ID", env = "NAVIFLEET_WORKER_ID")]
    pub id: WorkerId,
    /// Checkpoint id reported in the results (the distributed evaluation uses the blob's sha256).
    #[arg(long, default_value = "local", value_name = "ID", env = "NAVIFLEET_EVAL_CHECKPOINT_ID")]
    pub checkpoint_id: CheckpointId,
    /// Simulator settings.
    #[command(flatten)]
    pub sim: SimArgs,
}

/// `--oracle` values (the wire's [`EvalOracle`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OracleArg {
    /// The policy alone.
    None,
    /// True localisation, the policy's actions.
    #[value(alias = "true-localization")]
    TrueLocalisation,
    /// The learned localisation, the expert's actions.
    ExpertActions,
}

impl From<OracleArg> for EvalOracle {
    fn from(o: OracleArg) -> Self {
        match o {
            OracleArg::None => EvalOracle::None,
            OracleArg::TrueLocalisation => EvalOracle::TrueLocalisation,
            OracleArg::ExpertActions => EvalOracle::ExpertActions,
        }
    }
}

/// Task seeds as a half-open range.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SeedRange(pub Range<u64>);

impl FromStr for SeedRange {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let num = |t: &str| t.trim().parse::<u64>().map_err(|_| format!("{s:?} is not A..B, A..=B or N"));
        let range = if let Some((a, b)) = s.split_once("..=") {
            num(a)?..num(b)?.checked_add(1).ok_or_else(|| format!("{s:?}: end too large"))?
        } else if let Some((a, b)) = s.split_once("..") {
            num(a)?..num(b)?
        } else {
            let n = num(s)?;
            n..n.checked_add(1).ok_or_else(|| format!("{s:?}: too large"))?
        };
        if range.is_empty() {
            return Err(format!("{s:?} holds no seed"));
        }
        if range.end - range.start > MAX_EPISODES {
            return Err(format!("{s:?}: at most {MAX_EPISODES} episodes per run"));
        }
        Ok(SeedRange(range))
    }
}

/// What `eval-local` did: every result, printed one line each, then a summary.
#[derive(Debug)]
pub struct EvalLocalReport {
    /// The results in seed order.
    pub results: Vec<EvalResult>,
    /// The JSONL file, if one was written.
    pub out: Option<PathBuf>,
    /// Wall time of the run.
    pub seconds: f64,
}

impl fmt::Display for EvalLocalReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for r in &self.results {
            writeln!(f, "{}", episode_line(r))?;
        }
        let ok: Vec<&EvalResult> = self.results.iter().filter(|r| r.error.is_none()).collect();
        let n = ok.len().max(1) as f64;
        let mean = |g: &dyn Fn(&EvalResult) -> f64| ok.iter().map(|r| g(r)).sum::<f64>() / n;
        let len = mean(&|r| f64::from(r.path_length_m));
        let std = mean(&|r| (f64::from(r.path_length_m) - len).powi(2)).sqrt();
        write!(
            f,
            "eval-local: {} episodes, {} failed to run; success {:.1}%, {:.2} collisions/trial, path {:.1} ± {:.1} m, \
             {:.1} ms inference/step, {:.1} s",
            self.results.len(),
            self.results.len() - ok.len(),
            100.0 * ok.iter().filter(|r| r.success).count() as f64 / n,
            mean(&|r| f64::from(r.collisions)),
            len,
            std,
            mean(&|r| f64::from(r.inference_ms)),
            self.seconds
        )?;
        let count = |c: OutcomeClass| self.results.iter().filter(|r| r.outcome == c).count();
        write!(
            f,
            "; failures: {} lost, {} collision, {} timeout",
            count(OutcomeClass::Lost),
            count(OutcomeClass::Collision),
            count(OutcomeClass::Timeout)
        )?;
        if let Some(p) = &self.out {
            write!(f, " -> {}", p.display())?;
        }
        Ok(())
    }
}

/// One result as a line of text.
fn episode_line(r: &EvalResult) -> String {
    let head = format!("episode {} ({} {} world {} seed {})", r.episode, r.scene, r.task, r.world_seed, r.seed);
    match &r.error {
        Some(e) => format!("{head}: error: {e}"),
        None => format!(
            "{head}: {} ({}, {}), {:.1} m, {} collisions, {} steps, {:.1} m to goal, {:.1} ms/step, \
             localisation off by {:.2} nodes on average ({:.0}% of ticks > {})",
            if r.success { "success" } else { "failure" },
            r.outcome.name(),
            r.termination,
            r.path_length_m,
            r.collisions,
            r.steps,
            r.final_goal_distance_m,
            r.inference_ms,
            r.localization.mean_abs_nodes,
            100.0 * r.localization.off_fraction,
            navifleet_protocol::LOST_ERROR_NODES
        ),
    }
}

/// Runs `eval-local`: load the policy, run one episode per seed, write and report the results.
pub fn run(args: &EvalLocalArgs) -> Result<EvalLocalReport> {
    let started = Instant::now();
    let mut sim = args.sim.load()?;
    sim.camera.width = args.image_size.width;
    sim.camera.height = args.image_size.height;
    sim.validate().context("invalid simulator settings (check --image-size and --sim-config)")?;
    let device = args.device.device()?;
    let (sidecar, policy) = if args.policy.is_file() {
        let blob = std::fs::read(&args.policy).with_context(|| format!("reading {}", args.policy.display()))?;
        navifleet_policy::checkpoint::decode_policy_blob(&blob, &device)
    } else {
        load_policy(&args.policy, &device)
    }
    .with_context(|| format!("loading the policy {}", args.policy.display()))?;
    let params = EpisodeParams {
        eval: 0,
        job: 0,
        checkpoint: args.checkpoint_id.clone(),
        worker: args.id.clone(),
        prior: wire_prior(args.prior.unwrap_or(sidecar.prior)),
        k: args.k,
        num_samples: args.num_samples,
        max_steps: args.max_steps,
        jpeg_quality: args.jpeg_quality,
        oracle: args.oracle.into(),
        navigator: NavigatorOverrides {
            radius: args.radius.map(|r| r as usize),
            goal_stop_distance: args.goal_stop_distance,
        },
    };
    let mut out = match &args.out {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => None,
    };
    let seeds = args.seeds.0.clone();
    tracing::info!(
        episodes = seeds.end - seeds.start,
        prior = ?params.prior,
        k = params.k,
        num_samples = params.num_samples,
        oracle = params.oracle.name(),
        "eval-local of {} in {} world {}",
        args.policy.display(),
        SceneKind::from(args.scene).name(),
        args.world_seed
    );
    let bar = progress::counter(seeds.end - seeds.start, "episodes");
    let mut results = Vec::new();
    for (index, seed) in seeds.enumerate() {
        let spec = EvalEpisodeSpec {
            index: u32::try_from(index).context("episode index")?,
            scene: SceneKind::from(args.scene).name().to_string(),
            world_seed: args.world_seed,
            task: args.task.name().to_string(),
            seed,
        };
        let r = run_episode(&policy, &sim, &spec, &params);
        tracing::info!("{}", episode_line(&r));
        if let (Some(w), Some(p)) = (out.as_mut(), &args.out) {
            let line = serde_json::to_string(&r).context("serialising a result")?;
            writeln!(w, "{line}").and_then(|()| w.flush()).with_context(|| format!("writing {}", p.display()))?;
        }
        results.push(r);
        bar.inc(1);
    }
    bar.finish_and_clear();
    if results.iter().all(|r| r.error.is_some()) {
        let first = results.first().and_then(|r| r.error.clone()).unwrap_or_default();
        bail!("no episode could be run (first: {first})");
    }
    Ok(EvalLocalReport { results, out: args.out.clone(), seconds: started.elapsed().as_secs_f64() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_ranges_parse_and_reject() {
        assert_eq!("0..4".parse::<SeedRange>(), Ok(SeedRange(0..4)));
        assert_eq!("2..=3".parse::<SeedRange>(), Ok(SeedRange(2..4)));
        assert_eq!(" 7 ".parse::<SeedRange>(), Ok(SeedRange(7..8)));
        for bad in ["4..4", "5..2", "a..3", "", "1..2..3", "0..5000", "18446744073709551615"] {
            assert!(bad.parse::<SeedRange>().is_err(), "{bad}");
        }
    }
}
