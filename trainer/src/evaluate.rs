//! One evaluation end to end, as `train` (periodically) and `eval` (on demand) run it: plan the
//! evaluations of a checkpoint, run them on the workers, then write the report — the paper's
//! Table 1/3 as Markdown + CSV, the per-episode results as JSONL and a PNG of a few evaluated
//! trajectories — and record the summary in the checkpoint's signed manifest.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use navifleet_protocol::{CheckpointId, EvalOracle, EvalResult};
use navifleet_sim::SimConfig;
use navifleet_trainer::eval::{EvalOutcome, EvalRequest};
use navifleet_trainer::publish::Publisher;
use navifleet_trainer::report::{TrajectoryPictureConfig, eval_summary, write_eval_report, write_trajectory_picture};

/// Where a checkpoint's report goes: `<run>/eval/<first 12 hex digits of the id>/`.
pub fn report_dir(run_dir: &Path, id: &CheckpointId) -> PathBuf {
    run_dir.join("eval").join(&id.as_str()[..12])
}

/// Writes the report of `outcome` into `dir` and, with a publisher, records the summary (over
/// the bridge rows, k > 0, without an oracle) in the checkpoint's manifest. `ddpm`: the checkpoint is the DDPM
/// baseline (named so in the tables). Returns the Markdown table.
pub fn write_report(
    outcome: &EvalOutcome,
    requests: &[EvalRequest],
    ddpm: bool,
    dir: &Path,
    trajectories: usize,
    publisher: Option<&mut Publisher>,
) -> Result<String> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let ddpm_ids: std::collections::HashSet<CheckpointId> =
        requests.iter().filter(|_| ddpm).map(|r| r.checkpoint.clone()).collect();
    let table = write_eval_report(&outcome.results, &ddpm_ids, dir, "table")?;
    let mut jsonl = String::new();
    for r in &outcome.results {
        jsonl.push_str(&serde_json::to_string(r)?);
        jsonl.push('\n');
    }
    navifleet_dataset::write_atomic(&dir.join("results.jsonl"), jsonl.as_bytes())?;
    if let Some(req) = requests.first() {
        let sim: SimConfig = toml::from_str(&req.sim_config).context("the evaluation's sim config does not parse")?;
        let shown: Vec<&EvalResult> = outcome.results.iter().filter(|r| r.error.is_none()).take(trajectories).collect();
        let cfg = TrajectoryPictureConfig { max_panels: trajectories.max(1), ..TrajectoryPictureConfig::default() };
        if let Err(e) = write_trajectory_picture(shown, &sim, &cfg, &dir.join("trajectories.png")) {
            tracing::warn!("trajectory picture not written: {e}");
        }
    }
    if let (Some(p), Some(req)) = (publisher, requests.first()) {
        // The checkpoint's own score: bridge rows without an oracle (an oracle replaces part of
        // the policy, so its rows diagnose the checkpoint rather than score it).
        let bridge: Vec<EvalResult> =
            outcome.results.iter().filter(|r| r.k > 0 && r.oracle == EvalOracle::None).cloned().collect();
        if !bridge.is_empty() {
            p.record_eval(&req.checkpoint, eval_summary(&bridge))?;
            p.pin(req.checkpoint.clone());
        }
    }
    tracing::info!(
        dir = %dir.display(),
        episodes = outcome.results.len(),
        reassigned = outcome.reassigned,
        duplicates = outcome.duplicates,
        "evaluation report written"
    );
    Ok(table.to_markdown("evaluation"))
}

/// Whether a checkpoint's model (its manifest's config JSON) is the DDPM baseline.
pub fn is_ddpm(model_config_json: &str) -> bool {
    serde_json::from_str::<navifleet_policy::PolicyConfig>(model_config_json)
        .is_ok_and(|c| c.method == navifleet_policy::Method::Ddpm)
}
