//! `action-mse`: the offline diagnostics of one checkpoint on held-out episodes
//! ([`navifleet_trainer::offline`]) — the paper's Table 2 (action MSE against the expert for
//! several k, per sampler, single-sample and minimum over N), the denoising error at the σ values
//! the sampler queries, and the distance head against the predict-the-mean baseline — as Markdown
//! on stdout; `--csv` writes the action table, `--out` every table as CSV plus a PNG of the
//! denoising error per noise level.

use std::fmt::Write;
use std::path::PathBuf;

use anyhow::{Context, Result};
use burn::tensor::Device;
use navifleet_policy::SamplerKind;
use navifleet_policy::checkpoint::decode_policy_blob;
use navifleet_protocol::transfer::CheckpointStore;
use navifleet_trainer::loader::{LoaderConfig, LocalLoader};
use navifleet_trainer::offline::{OfflineOptions, OfflineReport, evaluate_offline};
use navifleet_trainer::report::chart::{LineChart, Series};

/// Flags of `action-mse`.
#[derive(Debug, clap::Args)]
pub struct ActionMseArgs {
    /// The checkpoint store.
    #[arg(long)]
    pub store: PathBuf,
    /// Checkpoint id or `latest`.
    #[arg(long, default_value = "latest")]
    pub checkpoint: String,
    /// Held-out episode folders.
    #[arg(long = "data", value_name = "DIR", required = true)]
    pub data: Vec<PathBuf>,
    /// Sampler steps, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "10,7,4,2,1")]
    pub k: Vec<usize>,
    /// Bridge samplers to compare (heun, euler, ancestral, dbim), comma-separated; empty: the
    /// checkpoint's own.
    #[arg(long, value_delimiter = ',')]
    pub samplers: Vec<SamplerKind>,
    /// Action chunks per observation: N of the minimum-over-N error (the paper's Table 2).
    #[arg(long, default_value_t = 8)]
    pub num_samples: usize,
    /// Most samples compared.
    #[arg(long, default_value_t = 512)]
    pub max_samples: usize,
    /// Seed of the sample order and the sampler noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write the action table as CSV here.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Write every table as CSV (`actions.csv`, `denoise.csv`, `distance.csv`), the Markdown
    /// (`diagnostics.md`) and `denoise.png` into this folder.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Computes and prints the table.
pub fn run(args: &ActionMseArgs) -> Result<String> {
    let (manifest, blob) = CheckpointStore::open(&args.store)?.read_verified(&args.checkpoint)?;
    let id = manifest.content.id.clone();
    let device = Device::flex();
    let (sidecar, policy) = decode_policy_blob(&blob, &device)?;
    let cfg = policy.config().clone();
    let sample = navifleet_dataset::SampleConfig {
        context_size: cfg.context_size,
        len_traj_pred: cfg.len_traj_pred,
        image_size: navifleet_dataset::ImageSize { width: cfg.image_size[0] as u32, height: cfg.image_size[1] as u32 },
        ..navifleet_dataset::SampleConfig::default()
    };
    let dataset = navifleet_dataset::DatasetConfig { sample, seed: args.seed, ..Default::default() };
    let loader_cfg = LoaderConfig { batch_size: 32, seed: args.seed, ..LoaderConfig::default() };
    let mut loader = LocalLoader::open(&args.data, dataset, loader_cfg, 2)?;
    let opts = OfflineOptions {
        ks: args.k.clone(),
        samplers: args.samplers.clone(),
        num_samples: args.num_samples,
        max_samples: args.max_samples,
        seed: args.seed,
    };
    let report = evaluate_offline(&policy, sidecar.prior, &mut loader, &opts, &device)?;
    let method = format!("{:?}", cfg.method).to_lowercase();
    let title = format!("checkpoint {} ({method}, prior {})", &id.as_str()[..12], sidecar.prior);
    let tables = Tables::new(&report, id.as_str(), &method, &sidecar.prior.to_string());
    let md = tables.markdown(&title, &report, args.num_samples);
    if let Some(p) = &args.csv {
        navifleet_dataset::write_atomic(p, tables.actions.as_bytes())?;
    }
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        navifleet_dataset::write_atomic(&dir.join("actions.csv"), tables.actions.as_bytes())?;
        navifleet_dataset::write_atomic(&dir.join("denoise.csv"), tables.denoise.as_bytes())?;
        navifleet_dataset::write_atomic(&dir.join("distance.csv"), tables.distance.as_bytes())?;
        navifleet_dataset::write_atomic(&dir.join("diagnostics.md"), md.as_bytes())?;
        let mut chart = LineChart::new(
            format!("held-out denoising error, {title}"),
            if method == "bridge" { "ln sigma" } else { "timestep" },
            "x0 MSE (normalised deltas)",
        );
        chart.log_y = true;
        let x = |l: f64| if method == "bridge" { l.ln() } else { l };
        let pts = report.denoise.iter().map(|e| [x(e.level), e.x0_mse()]).collect();
        chart.series.push(Series::new("x0 error", 0, pts));
        chart.save_png(&dir.join("denoise.png"))?;
    }
    Ok(md)
}

/// The report as CSV tables.
struct Tables {
    actions: String,
    denoise: String,
    distance: String,
}

impl Tables {
    fn new(r: &OfflineReport, id: &str, method: &str, prior: &str) -> Self {
        let mut actions =
            String::from("checkpoint,method,prior,sampler,k,nfe,mse,min_mse,spread_ratio,sample_sd,samples\n");
        for a in &r.actions {
            let _ = writeln!(
                actions,
                "{id},{method},{prior},{},{},{},{},{},{},{},{}",
                a.sampler, a.k, a.nfe, a.mse, a.min_mse, a.spread_ratio, a.sample_sd, a.samples
            );
        }
        let mut denoise = String::from("checkpoint,method,level,x0_mse,objective_mse,samples\n");
        for e in &r.denoise {
            let _ = writeln!(denoise, "{id},{method},{},{},{},{}", e.level, e.x0_mse(), e.objective_mse(), e.count);
        }
        let d = &r.distance;
        let distance = format!(
            "checkpoint,method,mse,mean_baseline_mse,samples\n{id},{method},{},{},{}\n",
            d.mse, d.mean_baseline_mse, d.samples
        );
        Self { actions, denoise, distance }
    }

    fn markdown(&self, title: &str, r: &OfflineReport, n: usize) -> String {
        let samples = r.actions.first().map(|a| a.samples).unwrap_or(0);
        let mut md = format!(
            "Offline diagnostics, {title}, {samples} held-out samples\n\n\
             Action MSE vs expert (normalised waypoint units): one sample per observation, and the \
             minimum over N = {n} (the paper's Table 2). Spread: the generated last waypoint's \
             standard deviation over the data ÷ the expert's; within: mean standard deviation \
             between the N samples of one observation.\n\n\
             | sampler | k | NFE | MSE | min-of-{n} MSE | spread | within |\n|---|---:|---:|---:|---:|---:|---:|\n"
        );
        for a in &r.actions {
            let _ = writeln!(
                md,
                "| {} | {} | {} | {:.4} | {:.4} | {} | {:.3} |",
                a.sampler,
                a.k,
                a.nfe,
                a.mse,
                a.min_mse,
                if a.spread_ratio.is_finite() { format!("{:.2}", a.spread_ratio) } else { "n/a".into() },
                a.sample_sd
            );
        }
        let _ = write!(
            md,
            "\nDenoising error at the noise levels the sampler queries (x̂_0 MSE in normalised deltas; objective: the training loss's own term)\n\n| level | x̂_0 MSE | objective |\n|---:|---:|---:|\n"
        );
        for e in &r.denoise {
            let _ = writeln!(md, "| {:.4} | {:.4} | {:.4} |", e.level, e.x0_mse(), e.objective_mse());
        }
        let d = &r.distance;
        let _ = write!(
            md,
            "\nDistance head ({} samples, goal visible, negatives included): MSE {:.2} against {:.2} for always answering the mean ({:.0} % of the baseline)\n",
            d.samples,
            d.mse,
            d.mean_baseline_mse,
            100.0 * d.mse / d.mean_baseline_mse.max(1e-12)
        );
        md
    }
}
