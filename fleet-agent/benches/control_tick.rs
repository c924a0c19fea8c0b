//! Control-tick latency of the agent: what `control.latency_budget_ms` is checked against.
//!
//! A tick is exactly what the control loop times (`control::tick::run_tick`): the 160×120
//! camera frame through the training transform (JPEG q90 round trip, 4:3 crop, bicubic resize
//! to the model input) plus one `TopoNavigator` step (distance-head localisation over the
//! candidate window, k-step bridge sampling of the candidates, PD controller) and the budget and
//! limit checks. Frames come from the built-in simulator along a real task (indoor, world 1),
//! with a randomly initialised policy of each preset on the flex backend; the simulator's own
//! rendering is not timed.
//!
//! `cargo bench -p navifleet-agent --bench control_tick [-- --preset small|reference|both]
//! [--ticks N] [--k K] [--candidates C] [--kernels fused|composed|both] [--blocks B]`. Prints a
//! Markdown table: p50 / p99 / mean / max over the timed ticks (after warm-up ticks) and how
//! many would overrun the default 250 ms budget (one period at 4 Hz). `--kernels both` times the
//! policy's fused CPU kernels against the composed Burn forms (`navifleet_policy::set_fused_kernels`)
//! side by side, in `B` interleaved blocks so that a drift in the machine's speed hits both.

use std::sync::Arc;
use std::time::{Duration, Instant};

use burn::tensor::Device;
use navifleet_agent::config::AgentConfig;
use navifleet_agent::control::tick::{TickLimits, run_tick};
use navifleet_agent::environment::{EndReason, Environment};
use navifleet_agent::pilot::{Pilot, PolicyPilot};
use navifleet_agent::simenv::SimEnvironment;
use navifleet_dataset::camera::FrameTransform;
use navifleet_dataset::image_io::DEFAULT_JPEG_QUALITY;
use navifleet_policy::navigate::NavigatorConfig;
use navifleet_policy::{Policy, PolicyConfig, PriorKind, set_fused_kernels};
use navifleet_protocol::CheckpointId;
use rand::SeedableRng;
use rand::rngs::StdRng;

struct Options {
    presets: Vec<&'static str>,
    ticks: usize,
    warmup: usize,
    k: u32,
    candidates: u32,
    /// Which activation kernels to time: `[true]` fused, `[false]` composed, or both.
    kernels: Vec<bool>,
    blocks: usize,
}

fn options() -> Result<Options, String> {
    let mut o = Options {
        presets: vec!["small", "reference"],
        ticks: 40,
        warmup: 3,
        k: 10,
        candidates: 8,
        kernels: vec![true],
        blocks: 1,
    };
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = |name: &str| args.next().ok_or_else(|| format!("{name} needs a value"));
        match a.as_str() {
            "--preset" => {
                o.presets = match value("--preset")?.as_str() {
                    "small" => vec!["small"],
                    "reference" => vec!["reference"],
                    "both" => vec!["small", "reference"],
                    other => return Err(format!("unknown preset {other}")),
                }
            }
            "--ticks" => o.ticks = value("--ticks")?.parse().map_err(|e| format!("--ticks: {e}"))?,
            "--k" => o.k = value("--k")?.parse().map_err(|e| format!("--k: {e}"))?,
            "--candidates" => {
                o.candidates = value("--candidates")?.parse().map_err(|e| format!("--candidates: {e}"))?
            }
            "--kernels" => {
                o.kernels = match value("--kernels")?.as_str() {
                    "fused" => vec![true],
                    "composed" => vec![false],
                    "both" => vec![false, true],
                    other => return Err(format!("unknown --kernels {other} (fused, composed or both)")),
                }
            }
            "--blocks" => o.blocks = value("--blocks")?.parse().map_err(|e| format!("--blocks: {e}"))?,
            "--bench" => {}
            other => return Err(format!("unknown argument {other}")),
        }
    }
    if o.ticks == 0 || o.blocks == 0 {
        return Err("--ticks and --blocks must be at least 1".into());
    }
    Ok(o)
}

struct Row {
    preset: &'static str,
    ticks: usize,
    p50: Duration,
    p99: Duration,
    mean: Duration,
    max: Duration,
    over_budget: usize,
}

fn percentile(sorted: &[Duration], p: usize) -> Duration {
    let rank = (p * sorted.len()).div_ceil(100).max(1);
    sorted[rank - 1]
}

fn bench(preset: &'static str, o: &Options) -> Result<Row, String> {
    let mut cfg = AgentConfig::default();
    cfg.sampler.k = o.k;
    cfg.sampler.candidates = o.candidates;
    cfg.environment.sim.realtime = false;
    cfg.environment.sim.seeds = 1000;
    let policy_cfg = PolicyConfig::preset(preset).map_err(|e| e.to_string())?;
    let model = policy_cfg.init_model(&Device::flex()).map_err(|e| e.to_string())?;
    let policy = Policy::new(policy_cfg, model, None).map_err(|e| e.to_string())?;
    let nav = NavigatorConfig { prior: Some(PriorKind::Gaussian), ..cfg.navigator() };
    let pilot: Arc<dyn Pilot> = Arc::new(
        PolicyPilot::new(CheckpointId::new("bench").map_err(|e| e.to_string())?, policy, nav)
            .map_err(|e| e.to_string())?,
    );
    let mut env = SimEnvironment::new(&cfg.environment.sim, cfg.control.rate_hz).map_err(|e| e.to_string())?;
    let transform = FrameTransform { size: pilot.input_size(), jpeg_quality: Some(DEFAULT_JPEG_QUALITY) };
    let limits = TickLimits { budget: cfg.latency_budget(), max_v: cfg.control.max_v, max_w: cfg.control.max_w };
    let mut rng = StdRng::seed_from_u64(0);
    let mut times = Vec::with_capacity(o.ticks);
    let mut over_budget = 0;
    'episodes: while times.len() < o.ticks {
        let start = env.begin().map_err(|e| e.to_string())?.ok_or("no episode")?;
        let map = start
            .nodes
            .iter()
            .map(|n| transform.apply(&n.image, start.width, start.height))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| e.to_string())?;
        let mut nav = pilot.navigator(&map).map_err(|e| e.to_string())?;
        let mut warm = 0;
        loop {
            let obs = env.observe().map_err(|e| e.to_string())?;
            if obs.done.is_some() {
                break;
            }
            let frame = (obs.frame, obs.width, obs.height);
            let t0 = Instant::now();
            let (decision, _) =
                run_tick(nav.as_mut(), &transform, frame, Some(DEFAULT_JPEG_QUALITY), &mut rng, &limits, t0)
                    .map_err(|e| e.to_string())?;
            let latency = decision.latency;
            env.apply(decision.command).map_err(|e| e.to_string())?;
            if times.is_empty() && warm < o.warmup {
                warm += 1;
                continue;
            }
            if !decision.inferred() {
                // At the goal: the policy no longer runs; start another episode.
                break;
            }
            over_budget += usize::from(decision.overrun);
            times.push(latency);
            if times.len() >= o.ticks {
                env.end(&EndReason::StepCap).map_err(|e| e.to_string())?;
                break 'episodes;
            }
        }
        env.end(&EndReason::StepCap).map_err(|e| e.to_string())?;
    }
    let mut sorted = times.clone();
    sorted.sort();
    let total: Duration = times.iter().sum();
    Ok(Row {
        preset,
        ticks: times.len(),
        p50: percentile(&sorted, 50),
        p99: percentile(&sorted, 99),
        mean: total / u32::try_from(times.len()).unwrap_or(u32::MAX),
        max: sorted[sorted.len() - 1],
        over_budget,
    })
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn main() {
    let o = match options() {
        Ok(o) => o,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    println!(
        "control tick (frame transform + navigator step), flex backend, k = {}, {} candidates, {cores} cores\n",
        o.k, o.candidates
    );
    println!("| preset | kernels | block | ticks | p50 ms | p99 ms | mean ms | max ms | over 250 ms |");
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|");
    let mut runs = Vec::new();
    for block in 0..o.blocks {
        for &preset in &o.presets {
            runs.extend(o.kernels.iter().map(|&fused| (block, preset, fused)));
        }
    }
    for (block, preset, fused) in runs {
        set_fused_kernels(fused);
        match bench(preset, &o) {
            Ok(r) => println!(
                "| {} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {} |",
                r.preset,
                if fused { "fused" } else { "composed" },
                block + 1,
                r.ticks,
                ms(r.p50),
                ms(r.p99),
                ms(r.mean),
                ms(r.max),
                r.over_budget
            ),
            Err(e) => {
                eprintln!("error: {preset}: {e}");
                std::process::exit(1);
            }
        }
    }
}
