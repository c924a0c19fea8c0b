//! Held-out diagnostics during training ([`crate::config::DiagnosticsConfig`]): every N steps the
//! weights as they would be published are measured with [`crate::offline::evaluate_offline`] on
//! held-out episodes, one JSON line per measurement in `diagnostics.jsonl`, the same as a table in
//! `diagnostics.csv`, and three plots under `plots/`: the action error per k, the distance head
//! against the predict-the-mean baseline, and the denoising error per noise level over steps.
//! These are what a user reads when a run is bad: which k, which σ, or the localisation.

use std::fmt::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use burn::tensor::Device;
use navifleet_policy::{Method, Policy, PolicyConfig, PriorKind};
use serde::{Deserialize, Serialize};

use crate::config::TrainerConfig;
use crate::loader::LocalLoader;
use crate::offline::{OfflineOptions, evaluate_offline};
use crate::report::chart::{LineChart, Series};

/// File names under the run folder.
pub const DIAGNOSTICS_JSONL: &str = "diagnostics.jsonl";
/// The same records as CSV, one row per (step, kind, key).
pub const DIAGNOSTICS_CSV: &str = "diagnostics.csv";

/// One measurement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticsRecord {
    /// Global step of the weights.
    pub step: u64,
    /// Held-out samples with an expert action.
    pub samples: usize,
    /// (k, single-sample action MSE, minimum-over-N MSE, spread ratio) per k.
    pub actions: Vec<(usize, f64, f64, f64)>,
    /// (noise level, x̂_0 MSE): σ for the bridge, the timestep for DDPM.
    pub denoise: Vec<(f64, f64)>,
    /// Distance head MSE on held-out samples with the goal visible.
    pub distance_mse: f64,
    /// MSE of always answering the held-out label mean.
    pub distance_baseline_mse: f64,
}

/// The held-out data, the options and the records of one run.
pub struct HeldOutDiagnostics {
    loader: LocalLoader,
    opts: OfflineOptions,
    every_steps: u64,
    prior: PriorKind,
    method: Method,
    run_dir: PathBuf,
    records: Vec<DiagnosticsRecord>,
}

impl HeldOutDiagnostics {
    /// Opens the held-out episodes of `cfg.diagnostics` (None when it lists none). Records of an
    /// earlier part of this run (up to `resume_step`) are kept; later ones were not reached again.
    pub fn open(
        cfg: &TrainerConfig,
        policy: &PolicyConfig,
        run_dir: &Path,
        resume_step: Option<u64>,
    ) -> Result<Option<Self>> {
        let d = &cfg.diagnostics;
        if d.data.is_empty() {
            return Ok(None);
        }
        let dataset =
            navifleet_dataset::DatasetConfig { sample: cfg.data.sample.clone(), seed: 0, ..Default::default() };
        let loader_cfg = crate::loader::LoaderConfig { batch_size: 32, seed: 0, ..cfg.loader.clone() };
        let loader = LocalLoader::open(&d.data, dataset, loader_cfg, cfg.data.threads)
            .context("opening the held-out episodes of [diagnostics]")?;
        let mut records = read_records(&run_dir.join(DIAGNOSTICS_JSONL))?;
        records.retain(|r| resume_step.is_some_and(|s| r.step <= s));
        Ok(Some(Self {
            loader,
            opts: OfflineOptions {
                ks: d.k.clone(),
                samplers: Vec::new(),
                num_samples: d.num_samples,
                max_samples: d.max_samples,
                seed: 0,
            },
            every_steps: d.every_steps,
            prior: policy.prior.kind,
            method: policy.method,
            run_dir: run_dir.to_path_buf(),
            records,
        }))
    }

    /// Whether the weights after `step` are measured: every `every_steps`, and the last step.
    pub fn wants(&self, step: u64, last: bool) -> bool {
        let done = self.records.last().is_some_and(|r| r.step >= step);
        !done && (last || (self.every_steps > 0 && step.is_multiple_of(self.every_steps)))
    }

    /// Measures `policy`, appends the record and redraws the files. Returns the record.
    pub fn measure(&mut self, step: u64, policy: &Policy, device: &Device) -> Result<&DiagnosticsRecord> {
        let report = evaluate_offline(policy, self.prior, &mut self.loader, &self.opts, device)?;
        let record = DiagnosticsRecord {
            step,
            samples: report.actions.first().map(|a| a.samples).unwrap_or(0),
            actions: report.actions.iter().map(|a| (a.k, a.mse, a.min_mse, a.spread_ratio)).collect(),
            denoise: report.denoise.iter().map(|e| (e.level, e.x0_mse())).collect(),
            distance_mse: report.distance.mse,
            distance_baseline_mse: report.distance.mean_baseline_mse,
        };
        tracing::info!(
            step,
            distance_mse = record.distance_mse,
            distance_baseline = record.distance_baseline_mse,
            action_mse = ?record.actions.iter().map(|a| (a.0, a.1)).collect::<Vec<_>>(),
            "held-out diagnostics"
        );
        self.records.push(record);
        self.write()?;
        self.records.last().context("no record")
    }

    /// Every record so far.
    pub fn records(&self) -> &[DiagnosticsRecord] {
        &self.records
    }

    fn write(&self) -> Result<()> {
        let mut jsonl = String::new();
        let mut csv = String::from("step,kind,key,value,extra\n");
        for r in &self.records {
            jsonl.push_str(&serde_json::to_string(r)?);
            jsonl.push('\n');
            for (k, mse, min, spread) in &r.actions {
                let _ = writeln!(csv, "{},action_mse,{k},{mse},{min}", r.step);
                let _ = writeln!(csv, "{},spread_ratio,{k},{spread},", r.step);
            }
            for (level, mse) in &r.denoise {
                let _ = writeln!(csv, "{},denoise_x0_mse,{level},{mse},", r.step);
            }
            let _ = writeln!(csv, "{},distance_mse,,{},{}", r.step, r.distance_mse, r.distance_baseline_mse);
        }
        navifleet_dataset::write_atomic(&self.run_dir.join(DIAGNOSTICS_JSONL), jsonl.as_bytes())?;
        navifleet_dataset::write_atomic(&self.run_dir.join(DIAGNOSTICS_CSV), csv.as_bytes())?;
        let plots = self.run_dir.join("plots");
        std::fs::create_dir_all(&plots).with_context(|| format!("creating {}", plots.display()))?;
        for (name, chart) in charts(&self.records, self.method) {
            chart.save_png(&plots.join(name))?;
        }
        Ok(())
    }
}

/// The three diagnostics charts of `records`.
pub fn charts(records: &[DiagnosticsRecord], method: Method) -> Vec<(&'static str, LineChart)> {
    let mut action = LineChart::new("held-out action MSE", "step", "MSE (normalised waypoints)");
    action.log_y = true;
    let ks: Vec<usize> = records.first().map(|r| r.actions.iter().map(|a| a.0).collect()).unwrap_or_default();
    for (i, k) in ks.iter().enumerate() {
        let single =
            records.iter().filter_map(|r| r.actions.iter().find(|a| a.0 == *k).map(|a| [r.step as f64, a.1])).collect();
        action.series.push(Series::new(format!("k={k} one sample"), i, single));
    }
    let mut distance = LineChart::new("held-out distance head", "step", "MSE (steps^2)");
    distance.series.push(Series::new(
        "distance head",
        0,
        records.iter().map(|r| [r.step as f64, r.distance_mse]).collect(),
    ));
    distance.series.push(Series::new(
        "predict the mean",
        1,
        records.iter().map(|r| [r.step as f64, r.distance_baseline_mse]).collect(),
    ));
    let unit = if method == Method::Bridge { "sigma" } else { "t" };
    let mut denoise =
        LineChart::new(format!("held-out denoising error per {unit}"), "step", "x0 MSE (normalised deltas)");
    denoise.log_y = true;
    let levels: Vec<f64> = records.first().map(|r| r.denoise.iter().map(|d| d.0).collect()).unwrap_or_default();
    for (i, level) in levels.iter().enumerate() {
        let pts = records
            .iter()
            .filter_map(|r| r.denoise.iter().find(|d| (d.0 - level).abs() < 1e-9).map(|d| [r.step as f64, d.1]))
            .collect();
        denoise.series.push(Series::new(format!("{unit}={level:.3}"), i, pts));
    }
    vec![
        ("diagnostics-action.png", action),
        ("diagnostics-distance.png", distance),
        ("diagnostics-denoise.png", denoise),
    ]
}

fn read_records(path: &Path) -> Result<Vec<DiagnosticsRecord>> {
    match std::fs::read_to_string(path) {
        Ok(text) => text
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(|l| serde_json::from_str(l).with_context(|| format!("a bad line in {}", path.display())))
            .collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(step: u64) -> DiagnosticsRecord {
        DiagnosticsRecord {
            step,
            samples: 10,
            actions: vec![(4, 1.0 / step as f64, 0.5, 1.1), (2, 2.0, 1.0, 0.9)],
            denoise: vec![(9.9999, 0.3), (0.1, 0.01)],
            distance_mse: 20.0 - step as f64 / 100.0,
            distance_baseline_mse: 36.0,
        }
    }

    #[test]
    fn charts_have_a_line_per_k_and_level_and_render() {
        let records: Vec<_> = [100, 200, 300].into_iter().map(record).collect();
        let charts = charts(&records, Method::Bridge);
        assert_eq!(charts.len(), 3);
        assert_eq!(charts[0].1.series.len(), 2);
        assert_eq!(charts[0].1.series[0].points.len(), 3);
        assert_eq!(charts[1].1.series.len(), 2);
        assert_eq!(charts[2].1.series.len(), 2);
        let dir = std::env::temp_dir().join(format!("navifleet-diag-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for (name, c) in charts {
            c.save_png(&dir.join(name)).unwrap();
            assert!(std::fs::metadata(dir.join(name)).unwrap().len() > 1000);
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn records_round_trip_and_bad_lines_are_named() {
        let dir = std::env::temp_dir().join(format!("navifleet-diag-rt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(DIAGNOSTICS_JSONL);
        let text =
            format!("{}\n{}\n", serde_json::to_string(&record(1)).unwrap(), serde_json::to_string(&record(2)).unwrap());
        std::fs::write(&p, text).unwrap();
        assert_eq!(read_records(&p).unwrap(), vec![record(1), record(2)]);
        std::fs::write(&p, "{not json\n").unwrap();
        assert!(format!("{:#}", read_records(&p).unwrap_err()).contains("bad line"));
        assert!(read_records(&dir.join("none.jsonl")).unwrap().is_empty());
        std::fs::remove_dir_all(&dir).ok();
    }
}
