//! `action-mse`: the paper's Table 2 for one checkpoint — action MSE against the expert on
//! held-out episodes for several k — as Markdown on stdout and, with `--csv`, a CSV file.

use std::fmt::Write;
use std::path::PathBuf;

use anyhow::{Context, Result};
use burn::tensor::Device;
use navifleet_policy::checkpoint::decode_policy_blob;
use navifleet_protocol::CheckpointId;
use navifleet_protocol::transfer::CheckpointStore;
use navifleet_trainer::loader::{LoaderConfig, LocalLoader};
use navifleet_trainer::offline::action_mse;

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
    #[arg(long, value_delimiter = ',', default_value = "10,7,4,1")]
    pub k: Vec<usize>,
    /// Most samples compared.
    #[arg(long, default_value_t = 512)]
    pub max_samples: usize,
    /// Seed of the sample order and the sampler noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write the table as CSV here.
    #[arg(long)]
    pub csv: Option<PathBuf>,
}

/// Computes and prints the table.
pub fn run(args: &ActionMseArgs) -> Result<String> {
    let store = CheckpointStore::open(&args.store)?;
    let manifest = if args.checkpoint == "latest" {
        store.list()?.pop().context("the checkpoint store is empty")?
    } else {
        store.manifest(&CheckpointId::new(args.checkpoint.as_str())?)?
    };
    let id = manifest.content.id.clone();
    store.verify_blob(&id)?;
    let blob = std::fs::read(store.blob_path(&id)?).context("reading the checkpoint blob")?;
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
    let rows = action_mse(&policy, sidecar.prior, &mut loader, &args.k, args.max_samples, args.seed, &device)?;
    let method = format!("{:?}", cfg.method).to_lowercase();
    let mut md = format!(
        "action MSE vs expert (normalised waypoint units), checkpoint {} ({method}, prior {:?}), {} held-out samples\n\n| k | MSE |\n|---:|---:|\n",
        &id.as_str()[..12],
        sidecar.prior,
        rows.first().map(|r| r.samples).unwrap_or(0)
    );
    let mut csv = String::from("checkpoint,method,prior,k,mse,samples\n");
    for r in &rows {
        let _ = writeln!(md, "| {} | {:.4} |", r.k, r.mse);
        let _ = writeln!(csv, "{},{method},{:?},{},{},{}", id, sidecar.prior, r.k, r.mse, r.samples);
    }
    if let Some(p) = &args.csv {
        navifleet_dataset::write_atomic(p, csv.as_bytes())?;
    }
    Ok(md)
}
