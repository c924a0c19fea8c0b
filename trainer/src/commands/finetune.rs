//! `finetune`: a new run that starts from a published checkpoint and trains on a weighted mix of
//! the fleet's episodes and the base data (`--mix fleet=0.3,base=0.7`).
//!
//! Fleet episodes are those ingest stored under `fleet.episodes_dir`; `fleet.select` picks which
//! of them train (successful runs, runs with operator/expert interventions, or all). The
//! selection is frozen in `<run>/finetune.json` when the fine-tune starts, so `--resume` trains on
//! the same episodes. Every checkpoint the run publishes names the starting checkpoint (then its
//! own predecessor) as its parent, so lineage is on the manifest.
//!
//! Data: with `--local-data`, the base folders and the fleet folder are read directly; with
//! workers, a worker must serve the fleet folder (`navifleet-worker serve --data <fleet dir>
//! --rescan-ms 1000` on the trainer's host picks up new episodes without a restart).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use navifleet_policy::checkpoint::{PolicySidecar, SIDECAR_FILE, blob_sections};
use navifleet_trainer::config::FleetSelect;
use navifleet_trainer::finetune::{FinetuneRecord, find_checkpoint, scan_fleet};
use navifleet_trainer::train::state::StateDir;

use super::train::{FinetunePlan, RunOutcome, TrainArgs};

/// Flags of `finetune`; besides these, every `train` flag applies.
#[derive(Debug, clap::Args)]
pub struct FinetuneArgs {
    /// The checkpoint to start from: its id or a unique prefix (`navifleet-trainer checkpoints`).
    #[arg(long, required_unless_present = "resume")]
    pub from: Option<String>,
    /// The store holding it (default: `checkpoint.store` if set, else the stores of every run
    /// under `run.out_dir`).
    #[arg(long, value_name = "DIR")]
    pub from_store: Option<PathBuf>,
    /// Share of each group per epoch (`fleet.mix`), e.g. `fleet=0.3,base=0.7`.
    #[arg(long)]
    pub mix: Option<String>,
    /// The fleet episodes folder (`fleet.episodes_dir`).
    #[arg(long, value_name = "DIR", env = "NAVIFLEET_FLEET_EPISODES")]
    pub fleet_dir: Option<PathBuf>,
    /// Which fleet episodes train (`fleet.select`): success, intervention, all; comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub select: Vec<String>,
    /// Everything `train` takes.
    #[command(flatten)]
    pub train: TrainArgs,
}

fn parse_select(s: &str) -> Result<FleetSelect> {
    match s.trim() {
        "success" => Ok(FleetSelect::Success),
        "intervention" => Ok(FleetSelect::Intervention),
        "all" => Ok(FleetSelect::All),
        other => bail!("--select `{other}`: expected success, intervention or all"),
    }
}

/// Starts (or resumes) the fine-tune.
pub fn run(args: &FinetuneArgs) -> Result<String> {
    Ok(execute(args)?.report)
}

/// Starts (or resumes) the fine-tune; the outcome's report starts with what it trained on.
pub fn execute(args: &FinetuneArgs) -> Result<RunOutcome> {
    let mut cfg = super::train::resolve(&args.train)?;
    if let Some(m) = &args.mix {
        cfg.fleet.mix = m.clone();
    }
    if let Some(d) = &args.fleet_dir {
        cfg.fleet.episodes_dir = d.clone();
    }
    if !args.select.is_empty() {
        cfg.fleet.select = args.select.iter().map(|s| parse_select(s)).collect::<Result<_>>()?;
    }
    cfg.validate()?;
    let run_dir = cfg.run_dir();
    let existing = FinetuneRecord::load(&run_dir)?;
    let has_state = StateDir::open(&run_dir)?.load_latest()?.is_some();
    let (record, blob) = match (existing, args.train.resume) {
        (Some(r), true) => (r, None),
        (Some(_), false) => bail!("{} already holds a fine-tune; pass --resume to continue it", run_dir.display()),
        (None, _) if has_state => bail!("{} holds a training run that is not a fine-tune", run_dir.display()),
        (None, true) => bail!("--resume: {} holds no fine-tune to continue", run_dir.display()),
        (None, false) => {
            let spec = args.from.as_deref().context("--from is required")?;
            // A shared store (`checkpoint.store`) holds every run's checkpoints; otherwise each run
            // under out_dir has its own.
            let store_dir = args.from_store.clone().or_else(|| cfg.checkpoint.store.clone());
            let (store, id) = find_checkpoint(spec, store_dir.as_deref(), &cfg.run.out_dir)?;
            let blob = std::fs::read(store.blob_path(&id)?).with_context(|| format!("reading checkpoint {id}"))?;
            let fleet = scan_fleet(&cfg.fleet.episodes_dir, &cfg.fleet.select)?;
            let record = FinetuneRecord {
                parent: id.to_string(),
                mix: cfg.fleet.mix.clone(),
                select: cfg.fleet.select.clone(),
                fleet_dir: cfg.fleet.episodes_dir.clone(),
                fleet,
                started_at_ms: navifleet_trainer::publish::now_ms(),
            };
            (record, Some(blob))
        }
    };
    let mix = record.data_mix()?;
    let fleet_weight = mix.weight("fleet").unwrap_or(0.0);
    let selected = record.selected().count();
    if fleet_weight > 0.0 && selected == 0 {
        bail!(
            "no fleet episode under {} matches fleet.select {:?} ({} found): nothing to fine-tune on",
            record.fleet_dir.display(),
            record.select,
            record.fleet.len()
        );
    }

    // The run's model is the checkpoint's, exactly.
    let model_file = run_dir.join("model.json");
    if let Some(blob) = &blob {
        let sections = blob_sections(blob)?;
        let bytes = sections.iter().find(|(n, _)| n == SIDECAR_FILE).map(|(_, b)| *b).context("no sidecar")?;
        let sidecar = PolicySidecar::from_json(bytes, std::path::Path::new(SIDECAR_FILE))?;
        std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
        navifleet_dataset::write_atomic(&model_file, &serde_json::to_vec_pretty(&sidecar.config)?)?;
        record.save(&run_dir)?;
    }
    let model: navifleet_policy::PolicyConfig = serde_json::from_slice(
        &std::fs::read(&model_file).with_context(|| format!("reading {}", model_file.display()))?,
    )
    .with_context(|| format!("parsing {}", model_file.display()))?;
    cfg.model.config_file = Some(model_file);
    cfg.model.method = model.method;
    cfg.model.prior = model.prior.kind;
    cfg.validate().context("the checkpoint's model does not fit this configuration")?;
    tracing::info!(
        parent = %record.parent,
        fleet_selected = selected,
        fleet_found = record.fleet.len(),
        mix = %record.mix,
        "fine-tune"
    );
    let parent = navifleet_protocol::CheckpointId::new(record.parent.as_str())?;
    let plan = FinetunePlan { blob, parent: parent.clone(), mix, fleet_dir: record.fleet_dir.clone() };
    let mut outcome = super::train::execute(cfg, &args.train, Some(plan))?;
    outcome.report = format!(
        "fine-tune of {parent} on {selected} of {} fleet episodes ({})\n{}",
        record.fleet.len(),
        record.mix,
        outcome.report
    );
    Ok(outcome)
}
