//! `demo`: the whole navifleet loop on one machine, with one command and no setup.
//!
//! 1. expert episodes are synthesised in simulator worlds (`navifleet-worker synth`);
//! 2. data workers start as separate processes and serve them as shards;
//! 3. the `small` policy trains on the workers' shards (this process, with its progress bar) and
//!    its checkpoint is evaluated on the workers — the "before" row;
//! 4. the control-plane daemon (`navifleet-trainer serve`) and simulated robots
//!    (`navifleet-agent`) start as separate processes;
//! 5. the checkpoint is rolled out canary → all, gated by its evaluation and the robots' health;
//! 6. the robots drive with it, record every episode and upload it; the daemon ingests them;
//! 7. the checkpoint is fine-tuned on the fleet's episodes mixed with the expert data, through
//!    the workers (which pick the ingested episodes up without a restart), and evaluated on the
//!    same routes — the "after" row;
//! 8. the report: before/after table, rollout timeline, fleet table, plots and the MCAP episodes.
//!
//! Every process talks over Zenoh on loopback (one free port, a deployment name of its own), as
//! on a cluster. Each step's files are ordinary configs and run folders under `--out`, so any
//! step can be re-run by hand; every process's log is in `<out>/logs/`.

mod procs;
mod report;
mod setup;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Parser;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use navifleet_protocol::{CheckpointId, RobotView, RolloutCommand, RolloutOutcome, RolloutPhase, RolloutView};
use navifleet_trainer::config::FleetSelect;
use navifleet_trainer::finetune::scan_fleet;
use navifleet_trainer::ingest::IngestIndex;

use crate::commands;
use procs::{Binaries, ChildProc};
use report::{DemoReport, Phase};
use setup::{DemoPlan, Layout};

/// Flags of `demo`. The defaults finish in about fifteen minutes on a 2-core machine; the flags
/// scale it up (more data, steps, robots, evaluation routes).
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Folder for everything the demo makes: data, runs, fleet episodes, plots, logs, report.
    #[arg(long, default_value = "navifleet-demo", env = "NAVIFLEET_DEMO_OUT")]
    pub out: PathBuf,
    /// Replace `--out` if it already holds something.
    #[arg(long)]
    pub force: bool,
    /// Expert episodes to synthesise (a few seconds: more routes teach the distance head more
    /// views of each world than more steps on the same ones).
    #[arg(long, default_value_t = 96, value_parser = clap::value_parser!(u32).range(2..=100_000))]
    pub episodes: u32,
    /// Data workers (separate processes; each serves every episode and runs evaluations).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub workers: u32,
    /// Simulated robots (separate processes); the first one is the canary.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub robots: u32,
    /// Policy steps of the base training run (about 0.2 s each at 16 samples on 2 cores: the
    /// step runs as one data-parallel shard per core).
    #[arg(long, default_value_t = 1800, value_parser = clap::value_parser!(u64).range(1..))]
    pub steps: u64,
    /// Policy steps of the fine-tune.
    #[arg(long, default_value_t = 600, value_parser = clap::value_parser!(u64).range(1..))]
    pub finetune_steps: u64,
    /// Samples per batch.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u64).range(1..=4096))]
    pub batch_size: u64,
    /// Evaluation routes per world (two worlds), the same before and after fine-tuning.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    pub eval_episodes: u64,
    /// Fleet episodes to collect after the rollout, before fine-tuning.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    pub fleet_episodes: u64,
    /// Control-step cap of an episode, in evaluation and on the robots (4 Hz: 120 = 30 s).
    #[arg(long, default_value_t = 120, value_parser = clap::value_parser!(u32).range(10..=100_000))]
    pub max_steps: u32,
    /// Sampler steps k of the bridge, in evaluation and on the robots (the `small` preset's
    /// ancestral sampler is right from k = 4 on; the reference's Heun sampler needs k ≥ 7).
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=1000))]
    pub k: u32,
    /// The rollout's gate on the evaluation and the robots' health (`rollout start --gate`): a
    /// checkpoint that reaches fewer than a quarter of the evaluation routes, or collides more
    /// than once a route, is rolled back (an untrained one reaches none).
    #[arg(long, default_value = "success>=0.25,collisions<=1")]
    pub gate: String,
    /// Compute device of training and evaluation: flex, tch, tch-cuda:N, cuda:N.
    #[arg(long, default_value = "flex", env = "NAVIFLEET_DEVICE")]
    pub device: String,
    /// Where navifleet-worker and navifleet-agent are (default: beside this binary; through
    /// `cargo run` they are built first).
    #[arg(long, value_name = "DIR")]
    pub bin_dir: Option<PathBuf>,
    /// Loopback port of the demo's Zenoh hub (0: a free one).
    #[arg(long, default_value_t = 0)]
    pub port: u16,
    /// How long any one wait (robots online, a rollout stage, fleet episodes) may take, seconds.
    #[arg(long, default_value_t = 900)]
    pub wait_limit_s: u64,
}

/// A command line for one of the trainer's own commands, parsed exactly as the CLI parses it.
#[derive(Debug, Parser)]
#[command(no_binary_name = true)]
struct Argv<T: clap::Args> {
    #[command(flatten)]
    inner: T,
}

fn parse<T: clap::Args>(argv: &[String]) -> Result<T> {
    Ok(Argv::<T>::try_parse_from(argv).context("building a command line")?.inner)
}

fn strings(parts: &[&str]) -> Vec<String> {
    parts.iter().map(|s| (*s).to_owned()).collect()
}

/// The demo's Zenoh network: one hub endpoint on loopback, one deployment name.
struct DemoNet {
    deployment: String,
    hub: String,
}

impl DemoNet {
    fn new(port: u16) -> Result<DemoNet> {
        let port = if port == 0 {
            let probe = std::net::TcpListener::bind("127.0.0.1:0").context("finding a free loopback port")?;
            probe.local_addr()?.port()
        } else {
            port
        };
        Ok(DemoNet { deployment: format!("demo-{}", std::process::id()), hub: format!("tcp/127.0.0.1:{port}") })
    }

    /// Flags of the process that is the hub (training, the daemon, the fine-tune, in turn).
    fn hub_flags(&self) -> Vec<String> {
        strings(&["--deployment", &self.deployment, "--listen", &self.hub, "--no-connect"])
    }

    /// Flags of every other process: connect to the hub, listen on a free loopback port.
    fn member_flags(&self) -> Vec<String> {
        strings(&["--deployment", &self.deployment, "--connect", &self.hub, "--listen", "tcp/127.0.0.1:0"])
    }

    /// The rollout daemon's admin client.
    fn client(&self) -> Result<commands::rollout::ClientArgs> {
        parse(&self.member_flags())
    }
}

/// Prints the demo's steps and times them.
struct Narrator {
    started: Instant,
    total: usize,
    current: Option<(usize, String, Instant)>,
    phases: Vec<Phase>,
}

impl Narrator {
    fn new(total: usize) -> Narrator {
        Narrator { started: Instant::now(), total, current: None, phases: vec![] }
    }

    fn step(&mut self, text: &str) {
        self.finish();
        let n = self.phases.len() + 1;
        eprintln!("\n[{n}/{}] {text}", self.total);
        tracing::info!(step = n, "{text}");
        self.current = Some((n, text.to_owned(), Instant::now()));
    }

    fn finish(&mut self) {
        if let Some((_, text, at)) = self.current.take() {
            let phase = Phase {
                name: text,
                start_s: at.duration_since(self.started).as_secs_f64(),
                seconds: at.elapsed().as_secs_f64(),
            };
            eprintln!("      done in {:.0} s", phase.seconds);
            self.phases.push(phase);
        }
    }

    fn note(&self, text: &str) {
        eprintln!("      {text}");
        tracing::info!("{text}");
    }
}

/// A spinner while waiting (hidden when stderr is not a terminal).
fn spinner(message: &str) -> ProgressBar {
    let bar = ProgressBar::new_spinner();
    if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("      {spinner} [{elapsed_precise}] {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_spinner()),
    );
    bar.set_message(message.to_owned());
    bar.enable_steady_tick(Duration::from_millis(200));
    bar
}

/// The processes that run for the whole demo (workers) or its fleet part (daemon, robots).
#[derive(Default)]
struct Running {
    workers: Vec<ChildProc>,
    daemon: Option<ChildProc>,
    robots: Vec<ChildProc>,
}

impl Running {
    /// An error naming the first process that died.
    fn check(&mut self) -> Result<()> {
        for p in self.workers.iter_mut().chain(self.daemon.iter_mut()).chain(self.robots.iter_mut()) {
            p.check_running()?;
        }
        Ok(())
    }
}

/// Polls `probe` every `every` until it yields a value, checking that every process is alive and
/// showing `probe`'s progress text; an error after `limit`.
fn wait_until<T>(
    what: &str,
    running: &mut Running,
    limit: Duration,
    every: Duration,
    mut probe: impl FnMut() -> Result<(Option<T>, String)>,
) -> Result<T> {
    let bar = spinner(what);
    let start = Instant::now();
    loop {
        running.check()?;
        let (done, progress) = probe()?;
        bar.set_message(format!("{what}: {progress}"));
        if let Some(v) = done {
            bar.finish_and_clear();
            return Ok(v);
        }
        if start.elapsed() > limit {
            bar.finish_and_clear();
            bail!("gave up waiting for {what} after {} s ({progress})", limit.as_secs());
        }
        std::thread::sleep(every);
    }
}

/// Runs the demo; returns the final report.
pub fn run(args: &DemoArgs, log_level: Option<&str>) -> Result<String> {
    let plan = DemoPlan {
        episodes: args.episodes,
        steps: args.steps,
        finetune_steps: args.finetune_steps,
        batch_size: usize::try_from(args.batch_size)?,
        eval_episodes: args.eval_episodes,
        max_steps: args.max_steps,
        k: args.k,
        device: args.device.clone(),
        gate: args.gate.clone(),
    };
    // Bad flags fail before anything is built or written.
    navifleet_trainer::rollout::parse_gate(&plan.gate).with_context(|| format!("--gate {:?}", plan.gate))?;
    plan.device
        .parse::<navifleet_policy::device::DeviceSpec>()
        .with_context(|| format!("--device {:?}", plan.device))?;
    let layout = Layout::new(&args.out)?;
    layout.check_free(args.force)?;
    // Building the other binaries comes next: a failed build leaves no half-made folder.
    let bins = Binaries::locate(args.bin_dir.as_deref())?;
    layout.create(args.force)?;
    init_logging(&layout.logs().join("demo.log"), log_level)?;
    layout.write_configs(&plan)?;
    let net = DemoNet::new(args.port)?;
    let limit = Duration::from_secs(args.wait_limit_s);
    let mut say = Narrator::new(7);
    let mut running = Running::default();
    eprintln!(
        "navifleet demo in {} (deployment {}, hub {}); logs in {}",
        layout.root.display(),
        net.deployment,
        net.hub,
        layout.logs().display()
    );

    // 1. Keys and expert data.
    say.step(&format!("synthesising {} expert episodes in simulator worlds 101-102", plan.episodes));
    commands::keygen::run(&commands::keygen::KeygenArgs { out: layout.key() })?;
    // Expert data in worlds 101-102 (noisy steering, so recoveries are in it), and held-out
    // episodes in world 103, which no training episode uses, for the training diagnostics.
    let synth = |name: &str, out: PathBuf, episodes: u32, per_world: u32, seed: &str, steering: Option<&str>| {
        let mut a = strings(&["synth", "--out", &out.display().to_string(), "--scene", "indoor"]);
        a.extend(strings(&["--episodes", &episodes.to_string(), "--episodes-per-world", &per_world.to_string()]));
        a.extend(strings(&["--seed", seed, "--sim-config", &layout.sim_config().display().to_string()]));
        a.extend(strings(&["--threads", "2"]));
        if let Some(noise) = steering {
            a.extend(strings(&["--steering-noise", noise]));
        }
        ChildProc::run(name, &bins.worker, &a, &layout.logs(), limit)
    };
    synth("synth", layout.expert(), plan.episodes, plan.episodes.div_ceil(2), "101", Some("0.3"))?;
    synth("synth-heldout", layout.heldout(), 8, 8, "103", None)?;
    say.note(&format!(
        "MCAP episodes in {}; 8 held-out episodes (world 103) for the training diagnostics in {}",
        layout.expert().display(),
        layout.heldout().display()
    ));

    // 2. Workers: shards of the expert data and of the fleet folder (rescanned), evaluations.
    say.step(&format!("starting {} data worker(s) and training the small policy on their shards", args.workers));
    for w in 1..=args.workers {
        let id = format!("worker-{w}");
        let mut a = strings(&[
            "serve",
            "--id",
            &id,
            "--data",
            &layout.expert().display().to_string(),
            "--data",
            &layout.fleet().display().to_string(),
            "--rescan-ms",
            "1000",
            // One worker serves every episode as a shard: let it hold a lease per shard, or the
            // loader's grants beyond the default 64 are refused (and retried) at each epoch start.
            "--max-leases",
            "256",
            "--trusted-key",
            &layout.public_key().display().to_string(),
            "--checkpoint-cache",
            &layout.worker_cache(&id).display().to_string(),
            "--exit-with-parent",
        ]);
        a.extend(net.member_flags());
        running.workers.push(ChildProc::spawn(&id, &bins.worker, &a, &layout.logs())?);
    }

    // 3. The base run (this process is the hub), evaluated on the workers at its end.
    let config = layout.trainer_config().display().to_string();
    let mut a = strings(&["--config", &config, "--name", "base"]);
    a.extend(net.hub_flags());
    let train_args: commands::train::TrainArgs = parse(&a)?;
    let base = commands::train::execute(commands::train::resolve(&train_args)?, &train_args, None)
        .context("training the base policy")?;
    if !base.finished {
        bail!("the base run was stopped before its end (it can be continued: `train --config {config} --resume`)");
    }
    running.check()?;
    let base_id = base.last_checkpoint.clone().context("the base run published no checkpoint")?;
    say.note(&format!(
        "checkpoint {base_id} (signed), evaluated on the workers: {}",
        eval_line(&base.run_dir, &base_id)
    ));

    // 4. The fleet: the control-plane daemon (now the hub) and the robots.
    say.step(&format!("starting the control-plane daemon and {} simulated robots", args.robots));
    let mut a = strings(&["serve", "--config", &config]);
    a.extend(net.hub_flags());
    running.daemon = Some(ChildProc::spawn("serve", &bins.trainer, &a, &layout.logs())?);
    let client = net.client()?;
    let robots: Vec<String> = (1..=args.robots).map(|r| format!("robot-{r}")).collect();
    for robot in &robots {
        let dir = layout.robot(robot);
        let mut a = strings(&[
            "run",
            "--config",
            &layout.agent_config().display().to_string(),
            "--robot",
            robot,
            "--group",
            "demo",
            "--trusted-key",
            &layout.public_key().display().to_string(),
            "--cache-dir",
            &dir.join("checkpoints").display().to_string(),
            "--state-file",
            &dir.join("state.json").display().to_string(),
            "--spool-dir",
            &dir.join("spool").display().to_string(),
            "--exit-with-parent",
        ]);
        a.extend(net.member_flags());
        running.robots.push(ChildProc::spawn(robot, &bins.agent, &a, &layout.logs())?);
    }
    let want = robots.len();
    wait_until("robots online", &mut running, limit, Duration::from_secs(1), || {
        let online = fleet(&client).map(|f| f.iter().filter(|r| r.online).count()).unwrap_or(0);
        Ok(((online >= want).then_some(()), format!("{online}/{want}")))
    })?;
    say.note(&format!("{} robots online in group `demo`", want));

    // 5. The staged rollout.
    say.step("rolling the checkpoint out: canary (1 robot), then every robot");
    let start = parse::<commands::rollout::RolloutArgs>(&{
        let mut a = strings(&["start", base_id.as_str(), "--group", "demo"]);
        a.extend(net.member_flags());
        a
    })?;
    say.note(commands::rollout::run(&start)?.lines().next().unwrap_or(""));
    let view = wait_until("the rollout", &mut running, limit, Duration::from_secs(2), || {
        let Ok(view) = rollout_view(&client, &base_id) else { return Ok((None, "asking the daemon".into())) };
        let progress =
            format!("{:?}, stage {}", view.phase, view.current.map(|s| format!("{s:?}")).unwrap_or_else(|| "-".into()));
        Ok((matches!(view.phase, RolloutPhase::Completed | RolloutPhase::RolledBack).then_some(view), progress))
    })?;
    if view.phase == RolloutPhase::RolledBack {
        let why: Vec<String> = view.timeline.iter().map(|e| e.text.clone()).collect();
        bail!("the rollout was rolled back (gate {}): {}", plan.gate, why.join("; "));
    }
    say.note("every robot runs the checkpoint");

    // 6. Fleet episodes: recorded, uploaded, ingested.
    say.step(&format!("collecting at least {} fleet episodes", args.fleet_episodes));
    let fleet_dir = layout.fleet();
    let wanted = usize::try_from(args.fleet_episodes)?;
    wait_until("fleet episodes ingested", &mut running, limit, Duration::from_secs(1), || {
        let n = IngestIndex::load(&fleet_dir).map(|i| i.len()).unwrap_or(0);
        Ok(((n >= wanted).then_some(()), format!("{n}/{wanted}")))
    })?;
    // Stopping a robot records its current episode as interrupted and drains its spool.
    for p in &mut running.robots {
        let status = p.stop(Duration::from_secs(60))?;
        if !status.success() {
            tracing::warn!(robot = p.name(), %status, "robot exited with an error");
        }
    }
    let fleet_view = fleet(&client).unwrap_or_default();
    let final_view = rollout_view(&client, &base_id).ok().unwrap_or(view);
    let robot_logs: Vec<String> = running.robots.iter().map(|p| p.name().to_owned()).collect();
    running.robots.clear();
    if let Some(mut d) = running.daemon.take() {
        d.stop(Duration::from_secs(30))?;
    }
    let ingested = IngestIndex::load(&fleet_dir)?.len();
    say.note(&format!("{ingested} episodes ingested into {}", fleet_dir.display()));

    // 7. Fine-tune on the fleet's episodes + the expert data (through the workers).
    say.step("fine-tuning on the fleet's episodes mixed with the expert data, then evaluating");
    // The workers rescan their folders every second; give them time to announce the new shards.
    std::thread::sleep(Duration::from_secs(3));
    running.check()?;
    // The fine-tune trains on the episodes that reached their goal or that the operator corrected
    // (the config's fleet.select); if none did, on every fleet episode, and the demo says so.
    let useful = scan_fleet(&fleet_dir, &[FleetSelect::Success, FleetSelect::Intervention])?
        .iter()
        .filter(|e| e.selected)
        .count();
    let select = if useful > 0 {
        "success,intervention"
    } else {
        say.note("no fleet episode reached its goal or had an operator takeover: fine-tuning on all of them");
        "all"
    };
    let mut a = strings(&[
        "--config",
        &config,
        "--name",
        "finetune",
        "--from",
        base_id.as_str(),
        "--select",
        select,
        "--max-steps",
        &plan.finetune_steps.to_string(),
    ]);
    a.extend(net.hub_flags());
    let ft_args: commands::finetune::FinetuneArgs = parse(&a)?;
    let tuned = commands::finetune::execute(&ft_args).context("fine-tuning")?;
    if !tuned.finished {
        bail!("the fine-tune was stopped before its end");
    }
    let tuned_id = tuned.last_checkpoint.clone().context("the fine-tune published no checkpoint")?;
    say.note(tuned.report.lines().next().unwrap_or(""));
    say.note(&format!("checkpoint {tuned_id} (parent {base_id}), evaluated: {}", eval_line(&tuned.run_dir, &tuned_id)));

    // 8. Stop the workers, write the report.
    say.step("writing the report");
    for p in &mut running.workers {
        p.stop(Duration::from_secs(20))?;
    }
    say.finish();
    let report = DemoReport {
        layout: layout.clone(),
        base: (base_id, base.run_dir),
        tuned: (tuned_id, tuned.run_dir),
        rollout: final_view,
        robots: fleet_view,
        robot_logs,
        phases: say.phases.clone(),
        wall_s: say.started.elapsed().as_secs_f64(),
    };
    report.write()
}

/// One checkpoint's evaluation summary, from its manifest in the demo's store.
fn eval_line(run_dir: &std::path::Path, id: &CheckpointId) -> String {
    let store = run_dir.parent().and_then(|runs| runs.parent()).map(|root| root.join("checkpoints"));
    let summary = store
        .and_then(|s| navifleet_protocol::transfer::CheckpointStore::open(s).ok())
        .and_then(|s| s.manifest(id).ok())
        .and_then(|m| m.content.eval);
    match summary {
        Some(e) => format!(
            "success {:.0}% over {} routes, {:.2} collisions per route",
            100.0 * e.success_rate,
            e.episodes,
            e.collisions_per_episode
        ),
        None => "no summary recorded".into(),
    }
}

/// The fleet as the daemon sees it.
fn fleet(client: &commands::rollout::ClientArgs) -> Result<Vec<RobotView>> {
    match commands::rollout::ask(client, RolloutCommand::Fleet)? {
        RolloutOutcome::Fleet { robots, .. } => Ok(robots),
        other => bail!("unexpected reply to a fleet request: {other:?}"),
    }
}

/// The daemon's view of the (newest) rollout of `checkpoint`.
fn rollout_view(client: &commands::rollout::ClientArgs, checkpoint: &CheckpointId) -> Result<RolloutView> {
    match commands::rollout::ask(client, RolloutCommand::Status { rollout: None })? {
        RolloutOutcome::Rollouts(views) => views
            .into_iter()
            .filter(|v| &v.checkpoint == checkpoint)
            .max_by_key(|v| v.started_at_ms)
            .context("the daemon knows no rollout of the checkpoint"),
        other => bail!("unexpected reply to a status request: {other:?}"),
    }
}

/// Everything at `level` (default `info`) into the demo's log file; warnings also on stderr, so
/// the terminal shows the steps and the progress bars.
fn init_logging(file: &std::path::Path, level: Option<&str>) -> Result<()> {
    use tracing_subscriber::EnvFilter;
    use tracing_subscriber::filter::LevelFilter;
    use tracing_subscriber::prelude::*;
    let log = std::fs::File::create(file).with_context(|| format!("creating {}", file.display()))?;
    let filter =
        EnvFilter::try_new(level.unwrap_or("info")).with_context(|| format!("invalid --log-level {level:?}"))?;
    tracing_subscriber::registry()
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(std::sync::Mutex::new(log))
                .with_ansi(false)
                .with_filter(filter),
        )
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(std::io::stderr)
                .with_target(false)
                // Zenoh's own notices (scouting delays of the short admin sessions, peers that
                // went away) are for the log file, not the terminal.
                .with_filter(tracing_subscriber::filter::filter_fn(|m| !m.target().starts_with("zenoh")))
                .with_filter(LevelFilter::WARN),
        )
        .try_init()
        .map_err(|e| anyhow::anyhow!("setting up logging: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use navifleet_protocol::EvalSummary;
    use navifleet_trainer::rollout::gate::{NOT_IN_EVAL, Verdict, eval_value, judge};

    fn verdict(gate: &str, success_rate: f32, collisions_per_episode: f32) -> Verdict {
        let gate = navifleet_trainer::rollout::parse_gate(gate).unwrap();
        let s = EvalSummary {
            episodes: 16,
            success_rate,
            collisions_per_episode,
            mean_path_length_m: 3.0,
            mean_time_s: 20.0,
        };
        judge(&gate, |m| eval_value(&s, m), &NOT_IN_EVAL)
    }

    /// The demo's default gate rolls back what an untrained or colliding checkpoint evaluates to,
    /// and passes what the default training reaches (31 % in docs/demo-report.md).
    #[test]
    fn the_default_gate_fails_a_bad_checkpoint() {
        let args = parse::<DemoArgs>(&[]).unwrap();
        assert!(matches!(verdict(&args.gate, 0.0, 0.2), Verdict::Fail(_)), "an untrained policy reaches nothing");
        assert!(matches!(verdict(&args.gate, 0.5, 2.0), Verdict::Fail(_)), "a colliding one");
        assert!(matches!(verdict(&args.gate, 0.31, 0.56), Verdict::Pass));
    }
}
