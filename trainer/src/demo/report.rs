//! The demo's report: the before/after evaluation table, the rollout timeline, the fleet table
//! and the demo's own step timings, as `report.md` + `eval.csv` in the demo folder, plus the
//! plots (`plots/loss.png`: both runs' loss curves on one global step axis; the evaluated
//! trajectories over their maps before and after fine-tuning).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use navifleet_protocol::{CheckpointId, EvalResult, OutcomeClass, RobotView, RolloutView};
use navifleet_trainer::config::FleetSelect;
use navifleet_trainer::finetune::scan_fleet;
use navifleet_trainer::report::{LineChart, Series, eval_summary, wilson_interval};

use super::setup::Layout;
use crate::evaluate::report_dir;

/// One step of the demo and how long it took.
#[derive(Debug, Clone)]
pub struct Phase {
    /// What the step did.
    pub name: String,
    /// When it started, seconds after the demo started.
    pub start_s: f64,
    /// How long it took.
    pub seconds: f64,
}

/// What the report is made of.
pub struct DemoReport {
    /// The demo folder.
    pub layout: Layout,
    /// The base checkpoint and its run folder.
    pub base: (CheckpointId, PathBuf),
    /// The fine-tuned checkpoint and its run folder.
    pub tuned: (CheckpointId, PathBuf),
    /// The rollout as the daemon last reported it.
    pub rollout: RolloutView,
    /// The robots as the daemon last saw them.
    pub robots: Vec<RobotView>,
    /// The robots' names (their logs are `logs/<name>.log`).
    pub robot_logs: Vec<String>,
    /// The demo's steps.
    pub phases: Vec<Phase>,
    /// The demo's wall time, seconds.
    pub wall_s: f64,
}

/// One evaluated checkpoint's row.
struct EvalRow {
    label: &'static str,
    id: CheckpointId,
    episodes: u32,
    successes: u32,
    collisions: f64,
    path_m: f64,
    time_s: f64,
    /// Failed episodes by the part that failed: (lost localisation, collision, timeout).
    failures: (u32, u32, u32),
    /// Mean absolute localisation error over every localised tick, map nodes.
    localization_mae: f64,
}

impl DemoReport {
    /// Writes `report.md`, `eval.csv` and the plots; returns the text to print.
    pub fn write(&self) -> Result<String> {
        let rows = [self.eval_row("before (base)", &self.base)?, self.eval_row("after (fine-tuned)", &self.tuned)?];
        let plots = self.plots()?;
        let mut md = String::from("# navifleet demo\n\n");
        let _ = writeln!(md, "Wall time: {:.1} min ({:.0} s).\n", self.wall_s / 60.0, self.wall_s);
        md.push_str("## Evaluation on unseen routes, before and after fine-tuning on the fleet's episodes\n\n");
        md.push_str(&eval_table(&rows));
        md.push_str("\n## Rollout timeline\n\n");
        md.push_str(&self.timeline());
        md.push_str("\n## Fleet\n\n");
        md.push_str(&self.fleet_table()?);
        md.push_str("\n## Demo steps\n\n| step | started (s) | took (s) |\n|---|---:|---:|\n");
        for p in &self.phases {
            let _ = writeln!(md, "| {} | {:.0} | {:.0} |", p.name, p.start_s, p.seconds);
        }
        md.push_str("\n## Files\n\n");
        let root = &self.layout.root;
        let files = [
            ("plots", plots.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")),
            ("expert episodes (MCAP)", self.layout.expert().display().to_string()),
            ("fleet episodes (MCAP, per robot)", self.layout.fleet().display().to_string()),
            ("base run", self.base.1.display().to_string()),
            ("fine-tune run", self.tuned.1.display().to_string()),
            (
                "evaluation reports",
                format!("{}, {}", self.eval_dir(&self.base).display(), self.eval_dir(&self.tuned).display()),
            ),
            ("checkpoints (signed)", self.layout.store().display().to_string()),
            ("logs", self.layout.logs().display().to_string()),
        ];
        for (what, path) in &files {
            let _ = writeln!(md, "- {what}: {path}");
        }
        navifleet_dataset::write_atomic(&root.join("report.md"), md.as_bytes())?;
        navifleet_dataset::write_atomic(&root.join("eval.csv"), eval_csv(&rows).as_bytes())?;
        Ok(format!("{md}\nreport: {}", root.join("report.md").display()))
    }

    fn eval_dir(&self, (id, run): &(CheckpointId, PathBuf)) -> PathBuf {
        report_dir(run, id)
    }

    /// The bridge rows (k > 0) of a checkpoint's evaluation, aggregated.
    fn eval_row(&self, label: &'static str, which: &(CheckpointId, PathBuf)) -> Result<EvalRow> {
        let path = self.eval_dir(which).join("results.jsonl");
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let results: Vec<EvalResult> = text
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(serde_json::from_str)
            .collect::<std::result::Result<_, _>>()
            .with_context(|| format!("parsing {}", path.display()))?;
        let bridge: Vec<EvalResult> = results
            .into_iter()
            .filter(|r| r.k > 0 && r.error.is_none() && r.oracle == navifleet_protocol::EvalOracle::None)
            .collect();
        let s = eval_summary(&bridge);
        let successes = (f64::from(s.success_rate) * f64::from(s.episodes)).round() as u32;
        let count = |c: OutcomeClass| bridge.iter().filter(|r| r.outcome == c).count() as u32;
        let failures = (count(OutcomeClass::Lost), count(OutcomeClass::Collision), count(OutcomeClass::Timeout));
        let ticks: f64 = bridge.iter().map(|r| f64::from(r.localization.ticks)).sum();
        let localization_mae = if ticks > 0.0 {
            bridge
                .iter()
                .map(|r| f64::from(r.localization.mean_abs_nodes) * f64::from(r.localization.ticks))
                .sum::<f64>()
                / ticks
        } else {
            0.0
        };
        Ok(EvalRow {
            label,
            id: which.0.clone(),
            episodes: s.episodes,
            successes,
            collisions: f64::from(s.collisions_per_episode),
            path_m: f64::from(s.mean_path_length_m),
            time_s: f64::from(s.mean_time_s),
            failures,
            localization_mae,
        })
    }

    fn timeline(&self) -> String {
        let r = &self.rollout;
        let mut out = format!(
            "Rollout `{}` of `{}` to group `{}`, gate `{}`: {:?}.\n\n| t (s) | event |\n|---:|---|\n",
            r.id,
            &r.checkpoint.as_str()[..12],
            r.group,
            r.gate,
            r.phase
        );
        for e in &r.timeline {
            let t = e.at_ms.saturating_sub(r.started_at_ms) as f64 / 1000.0;
            let _ = writeln!(out, "| {t:.1} | {} |", e.text.replace('|', "\\|"));
        }
        out
    }

    fn fleet_table(&self) -> Result<String> {
        let episodes = scan_fleet(&self.layout.fleet(), &[FleetSelect::All])?;
        let mut out = String::from(
            "| robot | episodes ingested | reached the goal | with operator takeovers | inference p50 / p99 (ms) |\n\
             |---|---:|---:|---:|---|\n",
        );
        for robot in &self.robot_logs {
            let mine: Vec<_> = episodes.iter().filter(|e| e.robot.as_deref() == Some(robot.as_str())).collect();
            let latency = self
                .robots
                .iter()
                .find(|v| v.robot.as_str() == robot)
                .map(|v| format!("{:.0} / {:.0}", f64::from(v.latency_p50_us) / 1e3, f64::from(v.latency_p99_us) / 1e3))
                .unwrap_or_else(|| "n/a".into());
            let _ = writeln!(
                out,
                "| {robot} | {} | {} | {} | {latency} |",
                mine.len(),
                mine.iter().filter(|e| e.success).count(),
                mine.iter().filter(|e| e.interventions > 0).count()
            );
        }
        Ok(out)
    }

    /// `plots/loss.png` (both runs, fine-tune steps after the base's) and the two trajectory
    /// pictures; returns their paths.
    fn plots(&self) -> Result<Vec<PathBuf>> {
        let dir = self.layout.plots();
        let base = navifleet_trainer::report::metrics_log::read_records(&self.base.1.join("metrics.jsonl"))?;
        let tuned = navifleet_trainer::report::metrics_log::read_records(&self.tuned.1.join("metrics.jsonl"))?;
        let offset = base.last().map(|r| r.step as f64).unwrap_or(0.0);
        let mut chart = LineChart::new("TRAINING LOSS: BASE, THEN FINE-TUNE ON FLEET EPISODES", "STEP", "LOSS (LOG)");
        chart.log_y = true;
        chart.series.push(Series::new("BASE", 0, base.iter().map(|r| [r.step as f64, r.loss_total]).collect()));
        chart.series.push(Series::new(
            "FINE-TUNE",
            1,
            tuned.iter().map(|r| [offset + r.step as f64, r.loss_total]).collect(),
        ));
        chart.markers.push((offset, "FINE-TUNE".into()));
        let loss = dir.join("loss.png");
        chart.save_png(&loss)?;
        let mut out = vec![loss];
        for (name, which) in [("trajectories-before.png", &self.base), ("trajectories-after.png", &self.tuned)] {
            let from = self.eval_dir(which).join("trajectories.png");
            if from.exists() {
                let to = dir.join(name);
                copy(&from, &to)?;
                out.push(to);
            }
        }
        Ok(out)
    }
}

fn copy(from: &Path, to: &Path) -> Result<()> {
    let bytes = std::fs::read(from).with_context(|| format!("reading {}", from.display()))?;
    navifleet_dataset::write_atomic(to, &bytes)?;
    Ok(())
}

fn pct(successes: u32, n: u32) -> String {
    match wilson_interval(successes, n) {
        Some([lo, hi]) => format!(
            "{:.0}% [{:.0}, {:.0}] ({successes}/{n})",
            100.0 * f64::from(successes) / f64::from(n),
            100.0 * lo,
            100.0 * hi
        ),
        None => "n/a".into(),
    }
}

fn eval_table(rows: &[EvalRow]) -> String {
    let mut out = String::from(
        "| | checkpoint | episodes | success [95% CI] | failures: lost / collision / timeout | localisation error (nodes) | collisions / episode | path length (m), successful | time (s) |\n\
         |---|---|---:|---|---|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let path = if r.successes > 0 { format!("{:.2}", r.path_m) } else { "n/a".into() };
        let _ = writeln!(
            out,
            "| {} | `{}` | {} | {} | {} / {} / {} | {:.2} | {:.2} | {path} | {:.1} |",
            r.label,
            &r.id.as_str()[..12],
            r.episodes,
            pct(r.successes, r.episodes),
            r.failures.0,
            r.failures.1,
            r.failures.2,
            r.localization_mae,
            r.collisions,
            r.time_s
        );
    }
    out
}

fn eval_csv(rows: &[EvalRow]) -> String {
    let mut out = String::from(
        "row,checkpoint,episodes,successes,success_rate,collisions_per_episode,path_length_m,time_s,lost,collision,timeout,localization_mae_nodes\n",
    );
    for r in rows {
        let rate = if r.episodes > 0 { f64::from(r.successes) / f64::from(r.episodes) } else { 0.0 };
        let _ = writeln!(
            out,
            "{},{},{},{},{rate:.4},{:.4},{:.4},{:.3},{},{},{},{:.3}",
            r.label,
            r.id,
            r.episodes,
            r.successes,
            r.collisions,
            r.path_m,
            r.time_s,
            r.failures.0,
            r.failures.1,
            r.failures.2,
            r.localization_mae
        );
    }
    out
}
