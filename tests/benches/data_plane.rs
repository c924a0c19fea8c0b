//! Data-plane benchmark: samples/s and MB/s delivered to the trainer over Zenoh on loopback by 1,
//! 2 and 4 `navifleet-worker serve` processes (one builder thread each), side by side with the
//! in-process `LocalLoader` over the same files with as many threads; then the trainer's
//! data-wait fraction while it trains the `small` policy from one worker.
//!
//! `cargo bench -p navifleet-tests --bench data_plane -- [--quick] [--reps N] [--episodes N]
//! [--workers 1,2,4] [--train-steps N] [--out DIR]`. Medians over the warm repetitions
//! (each one epoch; epoch 0 is reported on its own as the cold one); results also go to `<out>/data_plane.md` and `.csv` (default
//! `target/navifleet-bench`). Worker processes share this machine's cores with the trainer: read
//! the per-core column against the core count printed in the header.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a benchmark binary: failing loudly is right

use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::Device;
use clap::Parser;
use navifleet_dataset::{DatasetConfig, SampleConfig};
use navifleet_policy::config::PolicyConfig;
use navifleet_policy::losses::training_loss;
use navifleet_protocol::testkit::Loopback;
use navifleet_protocol::{Deployment, Keys};
use navifleet_tests::{Proc, binary, deployment, spawn_worker};
use navifleet_trainer::loader::{DistributedLoader, LoaderConfig, LoaderState, LocalLoader};
use rand::SeedableRng;
use rand::rngs::StdRng;

#[derive(Parser)]
struct Args {
    /// One repetition, fewer episodes, fewer training steps.
    #[arg(long)]
    quick: bool,
    /// Repetitions (epochs) per configuration; medians are reported.
    #[arg(long, default_value_t = 3)]
    reps: usize,
    /// Episodes to synthesise (ignored with --data).
    #[arg(long, default_value_t = 24)]
    episodes: u32,
    /// Use these episode folders instead of synthesising.
    #[arg(long)]
    data: Vec<PathBuf>,
    /// Worker counts to measure.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
    workers: Vec<usize>,
    /// Training steps of the data-wait measurement (0 skips it).
    #[arg(long, default_value_t = 20)]
    train_steps: usize,
    /// Where the tables go. Default: `target/navifleet-bench` of the workspace.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Passed by `cargo bench`.
    #[arg(long, hide = true)]
    bench: bool,
}

fn loader_config(min_workers: usize) -> LoaderConfig {
    LoaderConfig { batch_size: 32, window: 512, catalogue_settle_ms: 1000, min_workers, ..LoaderConfig::default() }
}

#[derive(Clone, Copy)]
struct Rate {
    samples_per_s: f64,
    mb_per_s: f64,
}

fn median(mut v: Vec<Rate>) -> Rate {
    v.sort_by(|a, b| a.samples_per_s.total_cmp(&b.samples_per_s));
    v[v.len() / 2]
}

fn local_rate(l: &mut LocalLoader, epoch: u64) -> Rate {
    l.begin(&LoaderState::fresh(0, epoch)).unwrap();
    // Timed from the first batch on: the pipeline fill is reported by the data-wait figure.
    let _ = l.next_batch().unwrap();
    let start = Instant::now();
    let (mut n, mut bytes) = (0usize, 0usize);
    while let Some(b) = l.next_batch().unwrap() {
        n += b.len();
        bytes += b.image_bytes();
    }
    let s = start.elapsed().as_secs_f64();
    Rate { samples_per_s: n as f64 / s, mb_per_s: bytes as f64 / s / 1e6 }
}

struct Cluster {
    _net: Loopback,
    loader: DistributedLoader,
    _workers: Vec<Proc>,
    _logs: tempfile::TempDir,
}

async fn cluster(dirs: &[PathBuf], workers: usize) -> Cluster {
    let net = Loopback::start().await.unwrap();
    let d = deployment("bench");
    let logs = tempfile::tempdir().unwrap();
    let procs = (0..workers).map(|i| spawn_worker(&format!("b{i}"), &d, &net.endpoint, dirs, logs.path())).collect();
    let keys = Keys::new(Deployment::new(d.as_str()).unwrap());
    let loader =
        DistributedLoader::start(net.hub.clone(), keys, loader_config(workers), &SampleConfig::default()).unwrap();
    Cluster { _net: net, loader, _workers: procs, _logs: logs }
}

async fn zenoh_rate(c: &mut Cluster, epoch: u64) -> Rate {
    c.loader.begin(&LoaderState::fresh(0, epoch)).await.unwrap();
    let _ = c.loader.next_batch().await.unwrap();
    let start = Instant::now();
    let (mut n, mut bytes) = (0usize, 0usize);
    while let Some(b) = c.loader.next_batch().await.unwrap() {
        n += b.len();
        bytes += b.image_bytes();
    }
    let s = start.elapsed().as_secs_f64();
    Rate { samples_per_s: n as f64 / s, mb_per_s: bytes as f64 / s / 1e6 }
}

/// Trains the small policy from one worker for `steps` batches; (data-wait fraction, excluding
/// the first batch's pipeline fill, step time median).
async fn data_wait(dirs: &[PathBuf], steps: usize) -> (f64, f64, Duration) {
    let mut c = cluster(dirs, 1).await;
    c.loader.begin(&LoaderState::fresh(0, 0)).await.unwrap();
    let cfg = PolicyConfig::small();
    let device = Device::flex().autodiff();
    let mut model = cfg.init_model(&device).unwrap();
    let mut opt = AdamWConfig::new().init();
    let mut rng = StdRng::seed_from_u64(0);
    let (mut waited, mut total) = (Duration::ZERO, Duration::ZERO);
    let mut step_times = Vec::new();
    let mut first_wait = Duration::ZERO;
    for step in 0..steps {
        let t0 = Instant::now();
        let Some(batch) = c.loader.next_batch().await.unwrap() else { break };
        let wait = t0.elapsed();
        let t1 = Instant::now();
        model = tokio::task::block_in_place(|| {
            let b = batch.to_host_batch().unwrap().to_device(&device).unwrap();
            let terms = training_loss(&model, None, &cfg, &b, 0.5, &mut rng).unwrap();
            let grads = GradientsParams::from_grads(terms.total.backward(), &model);
            opt.step(1e-4, model, grads)
        });
        let step_time = t1.elapsed();
        if step == 0 {
            first_wait = wait;
        } else {
            waited += wait;
            total += wait + step_time;
            step_times.push(step_time);
        }
    }
    let overall = c.loader.stats().data_wait_fraction();
    step_times.sort();
    let steady = if total.is_zero() { 0.0 } else { waited.as_secs_f64() / total.as_secs_f64() };
    println!("  first batch waited {first_wait:?} (catalogue settled before; pipeline fill)");
    (steady, overall, step_times.get(step_times.len() / 2).copied().unwrap_or_default())
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let mut args = Args::parse();
    if args.quick {
        args.reps = 1;
        args.episodes = args.episodes.min(12);
        args.train_steps = args.train_steps.min(8);
    }
    let _root;
    let dirs = if args.data.is_empty() {
        let root = tempfile::tempdir().unwrap();
        let dir = root.path().join("episodes");
        let status = std::process::Command::new(binary("navifleet-worker"))
            .args(["synth", "--out", &dir.display().to_string(), "--episodes", &args.episodes.to_string()])
            .env("NAVIFLEET_LOG_LEVEL", "warn")
            .stdout(std::process::Stdio::null())
            .status()
            .unwrap();
        assert!(status.success());
        _root = root;
        vec![dir]
    } else {
        args.data.clone()
    };
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let probe = LocalLoader::open(&dirs, DatasetConfig::default(), loader_config(1), 1).unwrap();
    let samples = probe.catalogue().samples();
    drop(probe);
    let mut md = String::new();
    writeln!(md, "# Data plane: Zenoh loopback vs in-process\n").unwrap();
    writeln!(
        md,
        "{samples} samples per epoch (96×96, 4 frames + goal), {} shards; {cores} cores; warm figures are \
         medians of {} epoch(s), each timed from its first batch on; each worker process builds with one \
         thread.\n",
        LocalLoader::open(&dirs, DatasetConfig::default(), loader_config(1), 1).unwrap().catalogue().entries().len(),
        args.reps
    )
    .unwrap();
    writeln!(
        md,
        "Epoch 0 is *cold* (every frame decoded from JPEG); later epochs are *warm* (decoded frames in \
         the builders' caches, as in a long run whose data fits the cache). Both paths use the same \
         builder code, files, order and cache size per builder.\n"
    )
    .unwrap();
    writeln!(
        md,
        "| builders | cold in-process samples/s | cold Zenoh samples/s | cold ratio | warm in-process samples/s \
         (MB/s) | warm Zenoh samples/s (MB/s) | warm ratio |"
    )
    .unwrap();
    writeln!(md, "|---:|---:|---:|---:|---:|---:|---:|").unwrap();
    let mut csv = String::from(
        "builders,cold_local_samples_per_s,cold_zenoh_samples_per_s,warm_local_samples_per_s,warm_local_mb_per_s,\
         warm_zenoh_samples_per_s,warm_zenoh_mb_per_s\n",
    );
    for &k in &args.workers {
        let mut l = LocalLoader::open(&dirs, DatasetConfig::default(), loader_config(1), k).unwrap();
        let local_cold = local_rate(&mut l, 0);
        let local = median((1..=args.reps).map(|r| local_rate(&mut l, r as u64)).collect());
        drop(l);
        let mut c = cluster(&dirs, k).await;
        let zenoh_cold = zenoh_rate(&mut c, 0).await;
        let mut rates = Vec::new();
        for r in 1..=args.reps {
            rates.push(zenoh_rate(&mut c, r as u64).await);
        }
        drop(c);
        let zenoh = median(rates);
        let line = format!(
            "| {k} | {:.0} | {:.0} | {:.2} | {:.0} ({:.0}) | {:.0} ({:.0}) | {:.2} |",
            local_cold.samples_per_s,
            zenoh_cold.samples_per_s,
            zenoh_cold.samples_per_s / local_cold.samples_per_s,
            local.samples_per_s,
            local.mb_per_s,
            zenoh.samples_per_s,
            zenoh.mb_per_s,
            zenoh.samples_per_s / local.samples_per_s
        );
        println!("{line}");
        writeln!(md, "{line}").unwrap();
        writeln!(
            csv,
            "{k},{:.1},{:.1},{:.1},{:.2},{:.1},{:.2}",
            local_cold.samples_per_s,
            zenoh_cold.samples_per_s,
            local.samples_per_s,
            local.mb_per_s,
            zenoh.samples_per_s,
            zenoh.mb_per_s
        )
        .unwrap();
    }
    if args.train_steps > 1 {
        let (steady, overall, step) = data_wait(&dirs, args.train_steps).await;
        let line = format!(
            "\nTraining the `small` policy (B=32, flex backend) from 1 worker, {} steps: data-wait fraction \
             {:.2} % after the first batch ({:.2} % including it); median step {step:?}.",
            args.train_steps,
            steady * 100.0,
            overall * 100.0
        );
        println!("{line}");
        writeln!(md, "{line}").unwrap();
    }
    let out =
        args.out.clone().unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/navifleet-bench"));
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("data_plane.md"), &md).unwrap();
    std::fs::write(out.join("data_plane.csv"), &csv).unwrap();
    println!("\nwritten: {}", out.join("data_plane.md").display());
}
