//! Evaluation tables in the paper's shapes, from per-episode [`EvalResult`]s.
//!
//! Results are first made exact: a rescheduled episode can report twice, so results are keyed
//! by (evaluation, episode) and counted once (a result without an error wins over an errored
//! copy, otherwise the first one received); errored episodes (`error` set: their metrics are
//! void) are counted and listed separately and never averaged in. The rest is grouped by
//! (checkpoint, scene, task, prior, k, oracle) into [`EvalRow`]s:
//!
//! * success rate with its 95 % Wilson score interval ([`wilson_interval`]), which stays inside
//!   [0, 1] and is honest for the small episode counts of an evaluation (0/5 is not "0 ± 0");
//! * collisions per trial, mean ± std over all episodes;
//! * path length, mean ± std **of successful runs only** (the paper's Table 1; n/a when none);
//! * mean episode time and mean inference time per control step;
//! * the failure breakdown ([`FailureCounts`]: lost / collision / timeout / error, as the worker
//!   classified each episode) and the localisation error against the exact pose (tick-weighted
//!   mean absolute error in nodes, share of ticks more than 2 nodes off).
//!
//! Oracle rows ([`EvalOracle`]: the same routes with true localisation, or with the expert's
//! actions) are their own groups, labelled in the method column, and never go into Table 3 or
//! the manifest summary ([`eval_summary`]): they diagnose the checkpoint, they do not score it.
//!
//! Standard deviations are population ones (divided by n), as in the simulator's
//! [`MetricsSummary`](navifleet_sim::MetricsSummary).
//!
//! [`EvalTable::to_markdown`] renders Table 1 (one column group per task), Table 3 (the prior
//! alone, k = 0, "source", against the bridge) and the full per-group table;
//! [`EvalTable::to_csv`] writes one row per group for scripts.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;

use navifleet_protocol::{CheckpointId, EvalOracle, EvalResult, EvalSummary, OutcomeClass, WirePrior, WorkerId};

use super::{ReportError, Result, csv_field, md_cell, write_file};

/// z for a two-sided 95 % interval (the 0.975 quantile of the standard normal).
pub const Z95: f64 = 1.959_963_984_540_054;

/// The 95 % Wilson score interval `[low, high]` of a success rate of `successes` out of `n`
/// trials; `None` when `n` is 0. Exactly 0 (1) at the low (high) end when none (all) succeeded.
pub fn wilson_interval(successes: u32, n: u32) -> Option<[f64; 2]> {
    if n == 0 {
        return None;
    }
    let (s, n) = (f64::from(successes.min(n)), f64::from(n));
    let z2 = Z95 * Z95;
    let p = s / n;
    let denom = 1.0 + z2 / n;
    let center = (p + z2 / (2.0 * n)) / denom;
    let half = Z95 / denom * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    let low = if s == 0.0 { 0.0 } else { (center - half).clamp(0.0, 1.0) };
    let high = if s == n { 1.0 } else { (center + half).clamp(0.0, 1.0) };
    Some([low, high])
}

/// Mean and population standard deviation of a sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MeanStd {
    /// Values aggregated.
    pub n: u32,
    /// Mean.
    pub mean: f64,
    /// Population standard deviation (divided by n).
    pub std: f64,
}

impl MeanStd {
    /// The statistics of `values`; `None` when empty.
    pub fn of(values: &[f64]) -> Option<MeanStd> {
        if values.is_empty() {
            return None;
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        Some(MeanStd { n: values.len() as u32, mean, std: var.sqrt() })
    }
}

/// What one table row aggregates over: a checkpoint evaluated on one scene and task with one
/// prior and number of sampler steps.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct EvalGroup {
    /// The checkpoint.
    pub checkpoint: CheckpointId,
    /// Scene family.
    pub scene: String,
    /// Task kind.
    pub task: String,
    /// Prior the bridge starts from.
    pub prior: WirePrior,
    /// Sampler steps; 0 is the prior alone ("source").
    pub k: u32,
    /// The checkpoint is the DDPM baseline (its prior is always Gaussian noise), not a bridge.
    pub ddpm: bool,
    /// What the evaluation replaced with ground truth (none: the policy alone).
    pub oracle: EvalOracle,
}

impl EvalGroup {
    fn of(r: &EvalResult) -> EvalGroup {
        EvalGroup {
            checkpoint: r.checkpoint.clone(),
            scene: r.scene.clone(),
            task: r.task.clone(),
            prior: r.prior,
            k: r.k,
            ddpm: false,
            oracle: r.oracle,
        }
    }

    /// The method as the paper names it: `Gaussian prior, k=10`, or `Gaussian prior alone
    /// (source)` for k = 0; oracle rows say what was replaced (`… + true localisation (oracle)`,
    /// `Expert actions + learned localisation (oracle)`: no action was generated, so neither the
    /// prior nor k is named).
    pub fn method(&self) -> String {
        let policy = if self.ddpm {
            format!("DDPM baseline, k={}", self.k)
        } else {
            let prior = prior_label(self.prior);
            if self.k == 0 { format!("{prior} alone (source)") } else { format!("{prior}, k={}", self.k) }
        };
        match self.oracle {
            EvalOracle::None => policy,
            EvalOracle::TrueLocalisation => format!("{policy} + true localisation (oracle)"),
            EvalOracle::ExpertActions => "Expert actions + learned localisation (oracle)".into(),
        }
    }

    /// Table order: checkpoint, scene, task (basic, adaptation, others by name), prior (as in
    /// the paper: Gaussian, rule-based, learning-based), k, then the oracle rows after the
    /// normal one of their k.
    fn sort_key(&self) -> (&str, &str, (u8, &str), u8, u32, EvalOracle) {
        (self.checkpoint.as_str(), &self.scene, task_order(&self.task), prior_order(self.prior), self.k, self.oracle)
    }
}

/// The paper's name of a prior.
pub fn prior_label(p: WirePrior) -> &'static str {
    match p {
        WirePrior::Gaussian => "Gaussian prior",
        WirePrior::Rule => "Rule-based prior",
        WirePrior::Cvae => "Learning-based prior",
    }
}

/// The short name of a prior in CSV (`gaussian`, `rule`, `cvae`).
pub fn prior_name(p: WirePrior) -> &'static str {
    match p {
        WirePrior::Gaussian => "gaussian",
        WirePrior::Rule => "rule",
        WirePrior::Cvae => "cvae",
    }
}

fn prior_order(p: WirePrior) -> u8 {
    match p {
        WirePrior::Gaussian => 0,
        WirePrior::Rule => 1,
        WirePrior::Cvae => 2,
    }
}

fn task_order(t: &str) -> (u8, &str) {
    match t {
        "basic" => (0, t),
        "adaptation" => (1, t),
        _ => (2, t),
    }
}

/// How the episodes of a row ended, by the worker's class ([`OutcomeClass`]): successes are
/// [`EvalRow::successes`], the rest is broken down here so a reader sees which part failed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FailureCounts {
    /// Failed while the localisation was off (the distance head got lost).
    pub lost: u32,
    /// Failed, not lost, with a collision (the action generator drove into something).
    pub collision: u32,
    /// Failed otherwise: out of time, step cap, stuck in free space.
    pub timeout: u32,
    /// Could not run (excluded from every other number).
    pub error: u32,
}

impl FailureCounts {
    /// `lost / collision / timeout / error`.
    pub fn cell(&self) -> String {
        format!("{} / {} / {} / {}", self.lost, self.collision, self.timeout, self.error)
    }
}

/// The aggregate of one [`EvalGroup`].
#[derive(Clone, Debug, PartialEq)]
pub struct EvalRow {
    /// What is aggregated.
    pub group: EvalGroup,
    /// Episodes aggregated (errored ones excluded).
    pub episodes: u32,
    /// Errored episodes of this group (excluded from every number below).
    pub errored: u32,
    /// Episodes that reached the goal.
    pub successes: u32,
    /// `successes / episodes`; `None` without episodes.
    pub success_rate: Option<f64>,
    /// 95 % Wilson score interval of the success rate.
    pub success_ci95: Option<[f64; 2]>,
    /// Collisions per trial.
    pub collisions: Option<MeanStd>,
    /// Path length of the successful runs, metres; `None` when none succeeded.
    pub path_length_m: Option<MeanStd>,
    /// Mean episode time, seconds.
    pub time_mean_s: Option<f64>,
    /// Mean policy inference time per control step, milliseconds.
    pub inference_mean_ms: Option<f64>,
    /// The failed and errored episodes by class.
    pub failures: FailureCounts,
    /// Localised control ticks over the row's episodes.
    pub localization_ticks: u64,
    /// Mean |localised node − true node| over those ticks, nodes; `None` without ticks.
    pub localization_mae_nodes: Option<f64>,
    /// Share of those ticks more than 2 nodes off; `None` without ticks.
    pub localization_off_fraction: Option<f64>,
}

/// An episode that could not be run, listed in the report instead of averaged in.
#[derive(Clone, Debug, PartialEq)]
pub struct ErroredEpisode {
    /// The evaluation.
    pub eval: u64,
    /// Episode index in the evaluation.
    pub episode: u32,
    /// The worker that reported it.
    pub worker: WorkerId,
    /// Its group.
    pub group: EvalGroup,
    /// World seed.
    pub world_seed: u64,
    /// Task seed.
    pub seed: u64,
    /// The worker's error message.
    pub error: String,
}

/// Evaluation results aggregated for reporting.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalTable {
    /// Results given, duplicates included.
    pub results: usize,
    /// Results dropped as duplicates of an (evaluation, episode) already counted.
    pub duplicates: usize,
    /// One row per group, in table order.
    pub rows: Vec<EvalRow>,
    /// Errored episodes by (evaluation, episode).
    pub errored: Vec<ErroredEpisode>,
}

/// One result per (evaluation, episode): the first without an error, else the first received.
/// Also returns how many were dropped.
pub(crate) fn unique(results: &[EvalResult]) -> (Vec<&EvalResult>, usize) {
    let mut kept: Vec<&EvalResult> = Vec::with_capacity(results.len());
    let mut at: HashMap<(u64, u32), usize> = HashMap::with_capacity(results.len());
    for r in results {
        match at.get(&(r.eval, r.episode)) {
            None => {
                at.insert((r.eval, r.episode), kept.len());
                kept.push(r);
            }
            Some(&i) if kept[i].error.is_some() && r.error.is_none() => kept[i] = r,
            Some(_) => {}
        }
    }
    let dropped = results.len() - kept.len();
    (kept, dropped)
}

impl EvalTable {
    /// Deduplicates, separates errored episodes and aggregates the rest per group.
    pub fn from_results(results: &[EvalResult]) -> EvalTable {
        let (unique, duplicates) = unique(results);
        let mut groups: Vec<(EvalGroup, Vec<&EvalResult>, u32)> = Vec::new();
        let mut index: HashMap<EvalGroup, usize> = HashMap::new();
        let mut errored = Vec::new();
        for r in unique {
            let g = EvalGroup::of(r);
            let i = *index.entry(g.clone()).or_insert_with(|| {
                groups.push((g.clone(), Vec::new(), 0));
                groups.len() - 1
            });
            match &r.error {
                Some(e) => {
                    groups[i].2 += 1;
                    errored.push(ErroredEpisode {
                        eval: r.eval,
                        episode: r.episode,
                        worker: r.worker.clone(),
                        group: g,
                        world_seed: r.world_seed,
                        seed: r.seed,
                        error: e.clone(),
                    });
                }
                None => groups[i].1.push(r),
            }
        }
        let mut rows: Vec<EvalRow> = groups.into_iter().map(|(g, rs, errored)| row(g, &rs, errored)).collect();
        rows.sort_by(|a, b| a.group.sort_key().cmp(&b.group.sort_key()));
        errored.sort_by_key(|e| (e.eval, e.episode));
        EvalTable { results: results.len(), duplicates, rows, errored }
    }

    /// Names the rows of these checkpoints as the DDPM baseline (the results themselves do not
    /// say which method a checkpoint was trained with; its manifest does).
    pub fn label_ddpm(mut self, ddpm: &std::collections::HashSet<CheckpointId>) -> EvalTable {
        for g in self.rows.iter_mut().map(|r| &mut r.group).chain(self.errored.iter_mut().map(|e| &mut e.group)) {
            g.ddpm = ddpm.contains(&g.checkpoint);
        }
        self
    }

    /// Episodes aggregated over all rows (errored ones excluded).
    pub fn episodes(&self) -> u32 {
        self.rows.iter().map(|r| r.episodes).sum()
    }

    /// The report as Markdown: a summary line, then per checkpoint Table 1 (a column group per
    /// task: length of successful runs, collisions per trial, success rate with 95 % interval),
    /// Table 3 (prior alone vs bridge, where both were evaluated) and every group in full, then
    /// the errored episodes.
    pub fn to_markdown(&self, name: &str) -> String {
        let mut md = String::new();
        let _ = writeln!(md, "# Evaluation report: {}\n", md_cell(name));
        let _ = writeln!(
            md,
            "{} results: {} episodes counted, {} duplicates dropped, {} errored episodes excluded from every metric.\n",
            self.results,
            self.episodes(),
            self.duplicates,
            self.errored.len()
        );
        let _ = writeln!(
            md,
            "Success rate with its 95 % Wilson score interval in brackets; path length over successful runs only \
             (n/a when none); ± is the population standard deviation.\n"
        );
        if self.rows.is_empty() {
            md.push_str("No episodes.\n");
        }
        let mut start = 0;
        while start < self.rows.len() {
            let ckpt = &self.rows[start].group.checkpoint;
            let end = start + self.rows[start..].iter().take_while(|r| &r.group.checkpoint == ckpt).count();
            checkpoint_section(&mut md, ckpt, &self.rows[start..end]);
            start = end;
        }
        if !self.errored.is_empty() {
            md.push_str("## Errored episodes (excluded)\n\n");
            md.push_str(
                "| eval | episode | checkpoint | scene | task | method | world seed | seed | worker | error |\n",
            );
            md.push_str("|---|---|---|---|---|---|---|---|---|---|\n");
            for e in &self.errored {
                let g = &e.group;
                let _ = writeln!(
                    md,
                    "| {} | {} | `{}` | {} | {} | {} | {} | {} | {} | {} |",
                    e.eval,
                    e.episode,
                    g.checkpoint.as_str(),
                    md_cell(&g.scene),
                    md_cell(&g.task),
                    g.method(),
                    e.world_seed,
                    e.seed,
                    e.worker.as_str(),
                    md_cell(&e.error)
                );
            }
        }
        md
    }

    /// One CSV row per group (header first; see [`CSV_HEADER`]); numbers with 6 decimals,
    /// undefined values (no episodes, no successful run) as empty fields.
    pub fn to_csv(&self) -> String {
        let mut csv = String::from(CSV_HEADER);
        csv.push('\n');
        let f = |v: Option<f64>| v.map(|v| format!("{v:.6}")).unwrap_or_default();
        for r in &self.rows {
            let g = &r.group;
            let fields = [
                csv_field(g.checkpoint.as_str()),
                csv_field(&g.scene),
                csv_field(&g.task),
                prior_name(g.prior).to_owned(),
                g.k.to_string(),
                csv_field(&g.method()),
                r.episodes.to_string(),
                r.errored.to_string(),
                r.successes.to_string(),
                f(r.success_rate),
                f(r.success_ci95.map(|c| c[0])),
                f(r.success_ci95.map(|c| c[1])),
                f(r.collisions.map(|c| c.mean)),
                f(r.collisions.map(|c| c.std)),
                r.path_length_m.map_or(0, |p| p.n).to_string(),
                f(r.path_length_m.map(|p| p.mean)),
                f(r.path_length_m.map(|p| p.std)),
                f(r.time_mean_s),
                f(r.inference_mean_ms),
                g.oracle.name().to_owned(),
                r.failures.lost.to_string(),
                r.failures.collision.to_string(),
                r.failures.timeout.to_string(),
                r.localization_ticks.to_string(),
                f(r.localization_mae_nodes),
                f(r.localization_off_fraction),
            ];
            csv.push_str(&fields.join(","));
            csv.push('\n');
        }
        csv
    }
}

/// Columns of [`EvalTable::to_csv`]. The diagnosis columns come last so scripts that read the
/// first ones by position keep working; `errored` is the breakdown's error count.
pub const CSV_HEADER: &str = "checkpoint,scene,task,prior,k,method,episodes,errored,successes,success_rate,\
success_ci95_low,success_ci95_high,collisions_mean,collisions_std,successful_paths,path_length_mean_m,\
path_length_std_m,time_mean_s,inference_mean_ms,oracle,lost,collision,timeout,localization_ticks,\
localization_mae_nodes,localization_off_fraction";

fn row(group: EvalGroup, rs: &[&EvalResult], errored: u32) -> EvalRow {
    let n = rs.len() as u32;
    let successes = rs.iter().filter(|r| r.success).count() as u32;
    let mean =
        |f: &dyn Fn(&EvalResult) -> f64| MeanStd::of(&rs.iter().map(|r| f(r)).collect::<Vec<_>>()).map(|m| m.mean);
    let lengths: Vec<f64> = rs.iter().filter(|r| r.success).map(|r| f64::from(r.path_length_m)).collect();
    let class = |c: OutcomeClass| rs.iter().filter(|r| r.outcome == c).count() as u32;
    let failures = FailureCounts {
        lost: class(OutcomeClass::Lost),
        collision: class(OutcomeClass::Collision),
        timeout: class(OutcomeClass::Timeout),
        error: errored,
    };
    // Tick-weighted, so a long episode's localisation counts for its length.
    let ticks: u64 = rs.iter().map(|r| u64::from(r.localization.ticks)).sum();
    let per_tick = |f: &dyn Fn(&EvalResult) -> f32| {
        (ticks > 0)
            .then(|| rs.iter().map(|r| f64::from(f(r)) * f64::from(r.localization.ticks)).sum::<f64>() / ticks as f64)
    };
    EvalRow {
        group,
        episodes: n,
        errored,
        successes,
        success_rate: (n > 0).then(|| f64::from(successes) / f64::from(n)),
        success_ci95: wilson_interval(successes, n),
        collisions: MeanStd::of(&rs.iter().map(|r| f64::from(r.collisions)).collect::<Vec<_>>()),
        path_length_m: MeanStd::of(&lengths),
        time_mean_s: mean(&|r| f64::from(r.time_s)),
        inference_mean_ms: mean(&|r| f64::from(r.inference_ms)),
        failures,
        localization_ticks: ticks,
        localization_mae_nodes: per_tick(&|r| r.localization.mean_abs_nodes),
        localization_off_fraction: per_tick(&|r| r.localization.off_fraction),
    }
}

fn pct(v: f64, decimals: usize) -> String {
    format!("{:.*}", decimals, v * 100.0)
}

/// `80% [49, 94]`.
fn succ_short(r: &EvalRow) -> String {
    match (r.success_rate, r.success_ci95) {
        (Some(p), Some([lo, hi])) => format!("{}% [{}, {}]", pct(p, 0), pct(lo, 0), pct(hi, 0)),
        _ => "n/a".into(),
    }
}

/// `19.30 ± 0.34` or `n/a`.
fn length_cell(r: &EvalRow) -> String {
    r.path_length_m.map_or_else(|| "n/a".into(), |p| format!("{:.2} ± {:.2}", p.mean, p.std))
}

fn coll_mean(r: &EvalRow) -> String {
    r.collisions.map_or_else(|| "n/a".into(), |c| format!("{:.2}", c.mean))
}

/// `length / coll. / succ.` as in the paper's Table 3.
fn triple(r: &EvalRow) -> String {
    format!("{} / {} / {}", length_cell(r), coll_mean(r), succ_short(r))
}

fn capitalised(s: &str) -> String {
    let mut c = s.chars();
    c.next().map(|f| f.to_uppercase().chain(c).collect()).unwrap_or_default()
}

fn checkpoint_section(md: &mut String, ckpt: &CheckpointId, rows: &[EvalRow]) {
    let _ = writeln!(md, "## Checkpoint `{}`\n", ckpt.as_str());

    // Table 1: rows (scene, method), a column group per task.
    let mut tasks: Vec<&str> = rows.iter().map(|r| r.group.task.as_str()).collect();
    tasks.sort_by_key(|t| task_order(t));
    tasks.dedup();
    let mut methods: Vec<(&str, WirePrior, u32, EvalOracle)> =
        rows.iter().map(|r| (r.group.scene.as_str(), r.group.prior, r.group.k, r.group.oracle)).collect();
    methods.sort_by_key(|&(s, p, k, o)| (s, prior_order(p), k, o));
    methods.dedup();
    md.push_str(
        "### Table 1: path length of successful runs, collisions per trial, success rate\n\n| scene | method |",
    );
    for t in &tasks {
        let t = md_cell(t);
        let _ = write!(md, " {t}: length (m) | {t}: coll. | {t}: succ. |");
    }
    md.push_str("\n|---|---|");
    md.push_str(&"---|---|---|".repeat(tasks.len()));
    md.push('\n');
    // One checkpoint per section: it is the DDPM baseline or it is not.
    let ddpm = rows.iter().any(|r| r.group.ddpm);
    let mut last_scene = None;
    for &(scene, prior, k, oracle) in &methods {
        let label = if last_scene == Some(scene) { String::new() } else { md_cell(&capitalised(scene)) };
        last_scene = Some(scene);
        let g =
            EvalGroup { checkpoint: ckpt.clone(), scene: scene.into(), task: String::new(), prior, k, ddpm, oracle };
        let _ = write!(md, "| {label} | {} |", g.method());
        for t in &tasks {
            match rows.iter().find(|r| {
                r.group.scene == scene
                    && r.group.prior == prior
                    && r.group.k == k
                    && r.group.oracle == oracle
                    && r.group.task == *t
            }) {
                Some(r) => {
                    let _ = write!(md, " {} | {} | {} |", length_cell(r), coll_mean(r), succ_short(r));
                }
                None => md.push_str("  |  |  |"),
            }
        }
        md.push('\n');
    }

    // Table 3: the prior alone against the bridge, per scene, task and prior.
    let pairs: Vec<(&EvalRow, &EvalRow)> = rows
        .iter()
        .filter(|t| t.group.k > 0 && t.group.oracle == EvalOracle::None)
        .filter_map(|t| {
            rows.iter()
                .find(|s| {
                    s.group.k == 0
                        && s.group.oracle == EvalOracle::None
                        && s.group.scene == t.group.scene
                        && s.group.task == t.group.task
                        && s.group.prior == t.group.prior
                })
                .map(|s| (s, t))
        })
        .collect();
    if !pairs.is_empty() {
        md.push_str("\n### Table 3: prior alone (source) vs bridge (target)\n\n");
        md.push_str("| scene | task | prior | source: length / coll. / succ. | k | target: length / coll. / succ. |\n");
        md.push_str("|---|---|---|---|---|---|\n");
        for (s, t) in pairs {
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} |",
                md_cell(&capitalised(&t.group.scene)),
                md_cell(&t.group.task),
                prior_label(t.group.prior),
                triple(s),
                t.group.k,
                triple(t)
            );
        }
    }

    // Everything.
    md.push_str("\n### All groups\n\n");
    md.push_str(
        "| scene | task | method | episodes | errored | successes | success rate [95% CI] | collisions / trial | \
         path length (m), successful | time (s) | inference (ms) | failures: lost / collision / timeout / error | \
         localisation error (nodes), > 2 off |\n",
    );
    md.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let g = &r.group;
        let rate = match (r.success_rate, r.success_ci95) {
            (Some(p), Some([lo, hi])) => format!("{}% [{}, {}]", pct(p, 1), pct(lo, 1), pct(hi, 1)),
            _ => "n/a".into(),
        };
        let coll = r.collisions.map_or_else(|| "n/a".into(), |c| format!("{:.2} ± {:.2}", c.mean, c.std));
        let len = r.path_length_m.map_or_else(|| "n/a".into(), |p| format!("{:.2} ± {:.2} (n={})", p.mean, p.std, p.n));
        let num = |v: Option<f64>, d: usize| v.map_or_else(|| "n/a".into(), |v| format!("{v:.d$}"));
        let loc = match (r.localization_mae_nodes, r.localization_off_fraction) {
            (Some(mae), Some(off)) => format!("{mae:.2}, {}%", pct(off, 0)),
            _ => "n/a".into(),
        };
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            md_cell(&capitalised(&g.scene)),
            md_cell(&g.task),
            g.method(),
            r.episodes,
            r.errored,
            r.successes,
            rate,
            coll,
            len,
            num(r.time_mean_s, 1),
            num(r.inference_mean_ms, 2),
            r.failures.cell(),
            loc
        );
    }
    md.push('\n');
}

/// The [`EvalSummary`] of a set of results (one checkpoint's evaluation, for its manifest):
/// duplicates counted once, errored episodes and oracle runs excluded (an oracle replaces part of
/// the policy, so its success is not the checkpoint's). `mean_path_length_m` is over successful
/// runs, as in Table 1 (0 when none succeeded; `success_rate` is then 0 too).
pub fn eval_summary(results: &[EvalResult]) -> EvalSummary {
    let (unique, _) = unique(results);
    let ok: Vec<&EvalResult> =
        unique.into_iter().filter(|r| r.error.is_none() && r.oracle == EvalOracle::None).collect();
    let n = ok.len();
    let mean = |v: Vec<f64>| if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 };
    EvalSummary {
        episodes: n as u32,
        success_rate: mean(ok.iter().map(|r| f64::from(u8::from(r.success))).collect()) as f32,
        collisions_per_episode: mean(ok.iter().map(|r| f64::from(r.collisions)).collect()) as f32,
        mean_path_length_m: mean(ok.iter().filter(|r| r.success).map(|r| f64::from(r.path_length_m)).collect()) as f32,
        mean_time_s: mean(ok.iter().map(|r| f64::from(r.time_s)).collect()) as f32,
    }
}

/// Aggregates `results` and writes `<name>.md` and `<name>.csv` into `out_dir` (atomically);
/// returns the table. Rows of the checkpoints in `ddpm` are named as the DDPM baseline. `name`
/// must be a plain file name stem (`[A-Za-z0-9_.-]`, not starting with `.`).
pub fn write_eval_report(
    results: &[EvalResult],
    ddpm: &std::collections::HashSet<CheckpointId>,
    out_dir: &Path,
    name: &str,
) -> Result<EvalTable> {
    let plain = !name.is_empty()
        && name.len() <= 128
        && !name.starts_with('.')
        && name.bytes().all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'));
    if !plain {
        return Err(ReportError::Invalid(format!("report name {name:?} is not a plain file name ([A-Za-z0-9_.-])")));
    }
    let table = EvalTable::from_results(results).label_ddpm(ddpm);
    write_file(&out_dir.join(format!("{name}.md")), table.to_markdown(name).as_bytes())?;
    write_file(&out_dir.join(format!("{name}.csv")), table.to_csv().as_bytes())?;
    Ok(table)
}

#[cfg(test)]
pub(crate) mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test fails

    use super::*;

    fn close(a: [f64; 2], b: [f64; 2]) -> bool {
        (a[0] - b[0]).abs() < 5e-4 && (a[1] - b[1]).abs() < 5e-4
    }

    #[test]
    fn wilson_matches_hand_computed_values() {
        assert!(close(wilson_interval(8, 10).unwrap(), [0.490, 0.943]), "{:?}", wilson_interval(8, 10));
        assert_eq!(wilson_interval(0, 5).unwrap()[0], 0.0);
        assert!((wilson_interval(0, 5).unwrap()[1] - 0.4345).abs() < 5e-5);
        assert!((wilson_interval(5, 5).unwrap()[0] - 0.5655).abs() < 5e-5);
        assert_eq!(wilson_interval(5, 5).unwrap()[1], 1.0);
        assert!(close(wilson_interval(1, 2).unwrap(), [0.0945, 0.9055]));
        // z²/(n+z²) is the 0/n upper bound in closed form.
        let z2 = Z95 * Z95;
        assert!((wilson_interval(0, 40).unwrap()[1] - z2 / (40.0 + z2)).abs() < 1e-12);
        assert_eq!(wilson_interval(0, 0), None);
    }

    pub(crate) fn result(
        eval: u64,
        episode: u32,
        task: &str,
        k: u32,
        success: bool,
        coll: u32,
        len: f32,
    ) -> EvalResult {
        EvalResult {
            eval,
            job: 1,
            episode,
            worker: WorkerId::new("w1").unwrap(),
            checkpoint: CheckpointId::new("ckpt-a").unwrap(),
            scene: "indoor".into(),
            world_seed: 7,
            task: task.into(),
            seed: u64::from(episode),
            prior: WirePrior::Gaussian,
            k,
            success,
            termination: if success { "goal_reached" } else { "timeout" }.into(),
            collisions: coll,
            path_length_m: len,
            final_goal_distance_m: if success { 0.5 } else { 3.0 },
            time_s: 20.0,
            steps: 50,
            inference_ms: 4.0,
            trace: vec![],
            error: None,
            oracle: EvalOracle::None,
            outcome: match (success, coll) {
                (true, _) => OutcomeClass::Success,
                (false, 0) => OutcomeClass::Timeout,
                (false, _) => OutcomeClass::Collision,
            },
            localization: navifleet_protocol::LocalizationStats {
                ticks: 50,
                mean_abs_nodes: 0.5,
                max_abs_nodes: 3,
                off_fraction: 0.1,
                late_off_fraction: 0.0,
            },
        }
    }

    /// basic k=10: 4 episodes (3 succeed); basic k=0: 2 (none succeeds); adaptation k=10: 1 +
    /// 1 errored. Plus duplicates and a retried errored episode.
    fn fixture() -> Vec<EvalResult> {
        let mut v = vec![
            result(1, 0, "basic", 10, true, 0, 10.0),
            result(1, 1, "basic", 10, true, 1, 12.0),
            result(1, 2, "basic", 10, false, 2, 3.0),
            result(1, 3, "basic", 10, true, 1, 14.0),
            result(2, 0, "basic", 0, false, 3, 5.0),
            result(2, 1, "basic", 0, false, 1, 6.0),
            result(1, 4, "adaptation", 10, true, 0, 8.0),
        ];
        // Reported twice (rescheduled): counted once, the first copy wins.
        v.push(result(1, 1, "basic", 10, false, 9, 99.0));
        // Errored on one worker, then run elsewhere: the clean result counts.
        let mut e = result(2, 1, "basic", 0, false, 0, 0.0);
        e.error = Some("scene missing".into());
        e.outcome = OutcomeClass::Error;
        v.insert(4, e);
        // Errored everywhere: excluded, listed.
        let mut e = result(1, 5, "adaptation", 10, false, 0, 0.0);
        e.error = Some("simulator | failed\nbadly".into());
        e.outcome = OutcomeClass::Error;
        e.worker = WorkerId::new("w2").unwrap();
        v.push(e.clone());
        v.push(e);
        v
    }

    #[test]
    fn duplicates_count_once_and_errors_are_excluded() {
        let t = EvalTable::from_results(&fixture());
        assert_eq!((t.results, t.duplicates, t.episodes()), (11, 3, 7));
        assert_eq!(t.errored.len(), 1);
        assert_eq!((t.errored[0].eval, t.errored[0].episode), (1, 5));
        let keys: Vec<(&str, u32)> = t.rows.iter().map(|r| (r.group.task.as_str(), r.group.k)).collect();
        assert_eq!(keys, [("basic", 0), ("basic", 10), ("adaptation", 10)]);
        let b10 = &t.rows[1];
        assert_eq!((b10.episodes, b10.successes, b10.errored), (4, 3, 0));
        assert_eq!(b10.collisions.unwrap().mean, 1.0);
        let p = b10.path_length_m.unwrap();
        assert_eq!((p.n, p.mean), (3, 12.0), "only successful runs, the duplicate's 99 m ignored");
        assert!((p.std - (8.0f64 / 3.0).sqrt()).abs() < 1e-12);
        let b0 = &t.rows[0];
        assert_eq!((b0.episodes, b0.successes, b0.path_length_m), (2, 0, None));
        let a10 = &t.rows[2];
        assert_eq!((a10.episodes, a10.errored), (1, 1));

        let s = eval_summary(&fixture());
        assert_eq!(s.episodes, 7);
        assert!((s.success_rate - 4.0 / 7.0).abs() < 1e-6);
        assert!((s.collisions_per_episode - 8.0 / 7.0).abs() < 1e-6);
        assert!((s.mean_path_length_m - 11.0).abs() < 1e-6, "mean of 10, 12, 14, 8");
        assert_eq!(s.mean_time_s, 20.0);
        assert_eq!(eval_summary(&[]).episodes, 0);
    }

    #[test]
    fn markdown_and_csv_have_the_exact_expected_content() {
        let t = EvalTable::from_results(&fixture());
        let md = t.to_markdown("smoke");
        let expected = "\
# Evaluation report: smoke

11 results: 7 episodes counted, 3 duplicates dropped, 1 errored episodes excluded from every metric.

Success rate with its 95 % Wilson score interval in brackets; path length over successful runs only (n/a when none); ± is the population standard deviation.

## Checkpoint `ckpt-a`

### Table 1: path length of successful runs, collisions per trial, success rate

| scene | method | basic: length (m) | basic: coll. | basic: succ. | adaptation: length (m) | adaptation: coll. | adaptation: succ. |
|---|---|---|---|---|---|---|---|
| Indoor | Gaussian prior alone (source) | n/a | 2.00 | 0% [0, 66] |  |  |  |
|  | Gaussian prior, k=10 | 12.00 ± 1.63 | 1.00 | 75% [30, 95] | 8.00 ± 0.00 | 0.00 | 100% [21, 100] |

### Table 3: prior alone (source) vs bridge (target)

| scene | task | prior | source: length / coll. / succ. | k | target: length / coll. / succ. |
|---|---|---|---|---|---|
| Indoor | basic | Gaussian prior | n/a / 2.00 / 0% [0, 66] | 10 | 12.00 ± 1.63 / 1.00 / 75% [30, 95] |

### All groups

| scene | task | method | episodes | errored | successes | success rate [95% CI] | collisions / trial | path length (m), successful | time (s) | inference (ms) | failures: lost / collision / timeout / error | localisation error (nodes), > 2 off |
|---|---|---|---|---|---|---|---|---|---|---|---|---|
| Indoor | basic | Gaussian prior alone (source) | 2 | 0 | 0 | 0.0% [0.0, 65.8] | 2.00 ± 1.00 | n/a | 20.0 | 4.00 | 0 / 2 / 0 / 0 | 0.50, 10% |
| Indoor | basic | Gaussian prior, k=10 | 4 | 0 | 3 | 75.0% [30.1, 95.4] | 1.00 ± 0.71 | 12.00 ± 1.63 (n=3) | 20.0 | 4.00 | 0 / 1 / 0 / 0 | 0.50, 10% |
| Indoor | adaptation | Gaussian prior, k=10 | 1 | 1 | 1 | 100.0% [20.7, 100.0] | 0.00 ± 0.00 | 8.00 ± 0.00 (n=1) | 20.0 | 4.00 | 0 / 0 / 0 / 1 | 0.50, 10% |

## Errored episodes (excluded)

| eval | episode | checkpoint | scene | task | method | world seed | seed | worker | error |
|---|---|---|---|---|---|---|---|---|---|
| 1 | 5 | `ckpt-a` | indoor | adaptation | Gaussian prior, k=10 | 7 | 5 | w2 | simulator \\| failed badly |
";
        assert_eq!(md, expected, "\n--- got ---\n{md}");

        let csv = t.to_csv();
        let expected = format!(
            "{CSV_HEADER}\n\
ckpt-a,indoor,basic,gaussian,0,Gaussian prior alone (source),2,0,0,0.000000,0.000000,0.657620,2.000000,1.000000,0,,,20.000000,4.000000,none,0,2,0,100,0.500000,0.100000\n\
ckpt-a,indoor,basic,gaussian,10,\"Gaussian prior, k=10\",4,0,3,0.750000,0.300642,0.954413,1.000000,0.707107,3,12.000000,1.632993,20.000000,4.000000,none,0,1,0,200,0.500000,0.100000\n\
ckpt-a,indoor,adaptation,gaussian,10,\"Gaussian prior, k=10\",1,1,1,1.000000,0.206549,1.000000,0.000000,0.000000,1,8.000000,0.000000,20.000000,4.000000,none,0,0,0,50,0.500000,0.100000\n"
        );
        assert_eq!(csv, expected, "\n--- got ---\n{csv}");
        assert_eq!(CSV_HEADER.split(',').count(), 26);
        assert!(csv.lines().all(|l| l.split(',').count() == 26 + l.matches("\"").count() / 2), "{csv}");
    }

    /// The same routes driven three ways (k = 10): the policy, the policy with the true
    /// localisation, the expert with the learned localisation.
    fn oracle_fixture() -> Vec<EvalResult> {
        let with = |eval: u64, episode: u32, oracle: EvalOracle, outcome: OutcomeClass, ticks: u32, mae: f32| {
            let mut r = result(eval, episode, "basic", 10, outcome == OutcomeClass::Success, 0, 10.0);
            r.oracle = oracle;
            r.outcome = outcome;
            r.collisions = u32::from(outcome == OutcomeClass::Collision);
            r.localization.ticks = ticks;
            r.localization.mean_abs_nodes = mae;
            r.localization.max_abs_nodes = 9;
            r.localization.off_fraction = if mae > 2.0 { 1.0 } else { 0.0 };
            r
        };
        use EvalOracle as O;
        use OutcomeClass as C;
        vec![
            with(1, 0, O::None, C::Success, 10, 0.0),
            with(1, 1, O::None, C::Lost, 30, 4.0),
            with(1, 2, O::None, C::Lost, 30, 4.0),
            with(1, 3, O::None, C::Timeout, 10, 0.0),
            with(2, 0, O::TrueLocalisation, C::Success, 10, 0.0),
            with(2, 1, O::TrueLocalisation, C::Success, 10, 0.0),
            with(2, 2, O::TrueLocalisation, C::Success, 10, 0.0),
            with(2, 3, O::TrueLocalisation, C::Collision, 10, 0.0),
            with(3, 0, O::ExpertActions, C::Success, 10, 0.0),
            with(3, 1, O::ExpertActions, C::Lost, 30, 4.0),
            with(3, 2, O::ExpertActions, C::Success, 10, 0.0),
            with(3, 3, O::ExpertActions, C::Lost, 30, 4.0),
        ]
    }

    #[test]
    fn oracle_rows_and_the_failure_breakdown_render() {
        let t = EvalTable::from_results(&oracle_fixture());
        let rows: Vec<(EvalOracle, String, u32, FailureCounts)> =
            t.rows.iter().map(|r| (r.group.oracle, r.group.method(), r.successes, r.failures)).collect();
        let counts = |lost, collision, timeout| FailureCounts { lost, collision, timeout, error: 0 };
        assert_eq!(
            rows,
            [
                (EvalOracle::None, "Gaussian prior, k=10".to_owned(), 1, counts(2, 0, 1)),
                (
                    EvalOracle::TrueLocalisation,
                    "Gaussian prior, k=10 + true localisation (oracle)".to_owned(),
                    3,
                    counts(0, 1, 0)
                ),
                (
                    EvalOracle::ExpertActions,
                    "Expert actions + learned localisation (oracle)".to_owned(),
                    2,
                    counts(2, 0, 0)
                ),
            ]
        );
        // Tick-weighted: (10·0 + 30·4 + 30·4 + 10·0) / 80 ticks.
        let policy = &t.rows[0];
        assert_eq!(policy.localization_ticks, 80);
        assert!((policy.localization_mae_nodes.unwrap() - 3.0).abs() < 1e-9);
        assert!((policy.localization_off_fraction.unwrap() - 0.75).abs() < 1e-9);

        let md = t.to_markdown("oracles");
        // Table 1 has a line per row, the oracle rows labelled.
        assert!(md.contains("| Indoor | Gaussian prior, k=10 | 10.00 ± 0.00 | 0.00 | 25% [5, 70] |"), "{md}");
        assert!(
            md.contains(
                "|  | Gaussian prior, k=10 + true localisation (oracle) | 10.00 ± 0.00 | 0.25 | 75% [30, 95] |"
            ),
            "{md}"
        );
        assert!(
            md.contains("|  | Expert actions + learned localisation (oracle) | 10.00 ± 0.00 | 0.00 | 50% [15, 85] |"),
            "{md}"
        );
        // The full table carries the breakdown and the localisation error.
        assert!(md.contains("| 2 / 0 / 1 / 0 | 3.00, 75% |"), "{md}");
        assert!(md.contains("| Expert actions + learned localisation (oracle) | 4 | 0 | 2 | "), "{md}");
        assert!(md.contains("| 0 / 1 / 0 / 0 | 0.00, 0% |"), "{md}");
        assert!(md.contains("| 2 / 0 / 0 / 0 | 3.00, 75% |"), "{md}");
        assert!(!md.contains("Table 3"), "no source row, no Table 3: {md}");
        let csv = t.to_csv();
        assert!(csv.contains(",none,2,0,1,80,3.000000,0.750000\n"), "{csv}");
        assert!(csv.contains(",true_localisation,0,1,0,40,0.000000,0.000000\n"), "{csv}");
        assert!(csv.contains(",expert_actions,2,0,0,80,3.000000,0.750000\n"), "{csv}");

        // Oracle runs diagnose the checkpoint; they never score it.
        let s = eval_summary(&oracle_fixture());
        assert_eq!(s.episodes, 4);
        assert!((s.success_rate - 0.25).abs() < 1e-6);
    }

    /// Oracle twins of the source and bridge rows: Table 3 pairs only the policy's own rows.
    #[test]
    fn table_3_ignores_oracle_rows() {
        let mut results = fixture();
        for (eval, k) in [(8, 0), (9, 10)] {
            let mut twin = result(eval, 0, "basic", k, true, 0, 4.0);
            twin.oracle = EvalOracle::TrueLocalisation;
            results.push(twin);
        }
        let md = EvalTable::from_results(&results).to_markdown("t");
        let table3: Vec<&str> = md
            .lines()
            .skip_while(|l| !l.starts_with("### Table 3"))
            .take_while(|l| !l.starts_with("### All groups"))
            .filter(|l| l.starts_with("| Indoor"))
            .collect();
        assert_eq!(
            table3,
            ["| Indoor | basic | Gaussian prior | n/a / 2.00 / 0% [0, 66] | 10 | 12.00 ± 1.63 / 1.00 / 75% [30, 95] |"]
        );
        assert!(md.contains("| Gaussian prior alone (source) + true localisation (oracle) |"), "{md}");
        assert!(md.contains("| Gaussian prior, k=10 + true localisation (oracle) |"), "{md}");
    }

    #[test]
    fn reports_are_written_under_plain_names_only() {
        let tmp = tempfile::tempdir().unwrap();
        let t = write_eval_report(&fixture(), &Default::default(), tmp.path(), "step-1000").unwrap();
        let md = std::fs::read_to_string(tmp.path().join("step-1000.md")).unwrap();
        let csv = std::fs::read_to_string(tmp.path().join("step-1000.csv")).unwrap();
        assert_eq!((md, csv), (t.to_markdown("step-1000"), t.to_csv()));
        for bad in ["", "../x", "a/b", ".hidden", "a b"] {
            assert!(
                matches!(write_eval_report(&[], &Default::default(), tmp.path(), bad), Err(ReportError::Invalid(_))),
                "{bad:?}"
            );
        }
        let empty = write_eval_report(&[], &Default::default(), tmp.path(), "empty").unwrap();
        assert!(empty.to_markdown("empty").contains("No episodes."));
        assert_eq!(empty.to_csv(), format!("{CSV_HEADER}\n"));
    }

    #[test]
    fn ddpm_checkpoints_are_named_as_the_baseline() {
        let results = fixture();
        let ids: std::collections::HashSet<CheckpointId> =
            results.iter().map(|r| r.checkpoint.clone()).take(1).collect();
        let md = EvalTable::from_results(&results).label_ddpm(&ids).to_markdown("t");
        assert!(md.contains("DDPM baseline, k="), "{md}");
        // Table 1 names it too, not only the per-group table.
        let ckpt = ids.iter().next().unwrap().as_str().to_string();
        let section = md.split("## Checkpoint").find(|s| s.contains(&ckpt)).unwrap();
        let table1 = section.split("### All groups").next().unwrap();
        assert!(table1.contains("DDPM baseline, k=") && !table1.contains("Gaussian prior, k="), "{table1}");
        let plain = EvalTable::from_results(&results).to_markdown("t");
        assert!(!plain.contains("DDPM"), "{plain}");
    }
}
