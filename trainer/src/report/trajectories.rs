//! Pictures of evaluated episodes: each result's task is regenerated from its (scene,
//! world_seed, task, seed) with the simulator configuration the evaluation used, and its world
//! is drawn from above with the route, the topological-map nodes, start and goal, and the
//! driven trace the worker returned — green for a success, red for a failure. One panel per
//! episode in a grid, each captioned with the outcome, collisions and driven length.
//!
//! A trace that does not start at the regenerated task's start (more than
//! [`START_MISMATCH_M`] away) is flagged in its caption: the configuration given is probably not
//! the one the evaluation ran with.

use std::collections::HashMap;
use std::path::Path;

use navifleet_protocol::EvalResult;
use navifleet_sim::picture::{Canvas, task_map};
use navifleet_sim::{Point, SceneKind, SimConfig, Task, TaskKind, TaskSampler};

use super::eval_table::unique;
use super::{ReportError, Result, write_file};

/// Colour of a successful episode's trace and caption.
pub const SUCCESS_COLOR: [u8; 3] = [0, 190, 80];
/// Colour of a failed episode's trace and caption.
pub const FAILURE_COLOR: [u8; 3] = [230, 20, 20];
/// Metres shown around the route and trace in each panel (the rest of the world is cropped).
pub const AROUND_ROUTE_M: f64 = 6.0;
/// Distance between a trace's first point and the task start above which the caption warns.
pub const START_MISMATCH_M: f64 = 1.0;

const BG: [u8; 3] = [28, 30, 34];
const TEXT: [u8; 3] = [236, 236, 236];
const SUBTLE: [u8; 3] = [160, 164, 172];
const WARN: [u8; 3] = [255, 170, 0];
/// The simulator's route colour (its palette is private to it).
const ROUTE: [u8; 3] = [30, 110, 235];
const MARGIN: i64 = 16;
const GAP: i64 = 16;
const LINE_H: i64 = 20;

/// Layout of [`trajectory_picture`].
#[derive(Clone, Debug, PartialEq)]
pub struct TrajectoryPictureConfig {
    /// Most panels drawn (the first results given; default 6).
    pub max_panels: usize,
    /// Panels per row (default 3).
    pub columns: usize,
    /// Longest side of each map in pixels (default 420, clamped to 120..=2000).
    pub panel_px: u32,
}

impl Default for TrajectoryPictureConfig {
    fn default() -> Self {
        TrajectoryPictureConfig { max_panels: 6, columns: 3, panel_px: 420 }
    }
}

/// Up to `n` results worth looking at: one per (evaluation, episode), errored ones left out,
/// failures and successes alternating (failures first) so both kinds are shown, each kind in
/// (evaluation, episode) order.
pub fn pick_examples(results: &[EvalResult], n: usize) -> Vec<&EvalResult> {
    let (mut ok, _) = unique(results);
    ok.retain(|r| r.error.is_none());
    ok.sort_by_key(|r| (r.eval, r.episode));
    let (mut fail, mut succ) =
        (ok.iter().filter(|r| !r.success).peekable(), ok.iter().filter(|r| r.success).peekable());
    let mut picked = Vec::with_capacity(n.min(ok.len()));
    while picked.len() < n && (fail.peek().is_some() || succ.peek().is_some()) {
        if let Some(r) = fail.next() {
            picked.push(*r);
        }
        if picked.len() < n
            && let Some(r) = succ.next()
        {
            picked.push(*r);
        }
    }
    picked
}

struct Panel {
    map: Canvas,
    lines: Vec<(String, [u8; 3])>,
}

/// Regenerates tasks, sharing one sampler per world and one prepared task per task.
struct Tasks<'c> {
    cfg: &'c SimConfig,
    samplers: HashMap<(SceneKind, u64), TaskSampler>,
    tasks: HashMap<(SceneKind, u64, TaskKind, u64), Task>,
}

impl Tasks<'_> {
    fn get(&mut self, r: &EvalResult) -> Result<&Task> {
        let scene = SceneKind::ALL
            .into_iter()
            .find(|k| k.name() == r.scene)
            .ok_or_else(|| ReportError::Invalid(format!("episode {}: unknown scene {:?}", r.episode, r.scene)))?;
        let task = match r.task.as_str() {
            "basic" => TaskKind::Basic,
            "adaptation" => TaskKind::Adaptation,
            other => return Err(ReportError::Invalid(format!("episode {}: unknown task {other:?}", r.episode))),
        };
        let key = (scene, r.world_seed, task, r.seed);
        if !self.tasks.contains_key(&key) {
            let sampler = match self.samplers.entry((scene, r.world_seed)) {
                std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                std::collections::hash_map::Entry::Vacant(e) => {
                    e.insert(TaskSampler::new(scene, r.world_seed, self.cfg)?)
                }
            };
            let spec = sampler.sample(task, r.seed)?;
            self.tasks.insert(key, Task::prepare(&spec, self.cfg)?);
        }
        self.tasks.get(&key).ok_or_else(|| ReportError::Invalid("task cache".into()))
    }
}

/// Draws the first [`TrajectoryPictureConfig::max_panels`] non-errored `results` over their
/// regenerated tasks (`sim`: the simulator configuration of the evaluation, e.g. the job's
/// `sim_config`), in a grid with a title and a legend. Fails when a task cannot be regenerated
/// (unknown scene or task name, sampling or preparation error). No results: a small picture
/// saying so.
pub fn trajectory_picture<'a>(
    results: impl IntoIterator<Item = &'a EvalResult>,
    sim: &SimConfig,
    cfg: &TrajectoryPictureConfig,
) -> Result<Canvas> {
    let mut tasks = Tasks { cfg: sim, samplers: HashMap::new(), tasks: HashMap::new() };
    let panel_px = cfg.panel_px.clamp(120, 2000);
    let chosen: Vec<&EvalResult> = results.into_iter().filter(|r| r.error.is_none()).take(cfg.max_panels).collect();
    let mut panels = Vec::with_capacity(chosen.len());
    for r in &chosen {
        let task = tasks.get(r)?;
        let trace: Vec<Point> = r.trace.iter().map(|p| [f64::from(p[0]), f64::from(p[1])]).collect();
        let color = if r.success { SUCCESS_COLOR } else { FAILURE_COLOR };
        let map =
            task_map(task, (!trace.is_empty()).then_some(trace.as_slice()), color, panel_px, Some(AROUND_ROUTE_M));
        let outcome =
            if r.success { "SUCCESS".to_owned() } else { format!("FAILURE: {}", r.termination.replace('_', " ")) };
        let mut lines = vec![
            (format!("EP {}  {} {}", r.episode, r.scene, r.task), TEXT),
            (format!("WORLD {}  SEED {}  {:?} K={}", r.world_seed, r.seed, r.prior, r.k), SUBTLE),
            (format!("{outcome}  COLL {}  {:.1} M  {:.0} S", r.collisions, r.path_length_m, r.time_s), color),
        ];
        if let Some(p) = trace.first() {
            let d = navifleet_sim::geometry::dist(*p, task.spec.start.point());
            if d > START_MISMATCH_M {
                lines.push((format!("TRACE STARTS {d:.1} M FROM THE START"), WARN));
            }
        }
        panels.push(Panel { map, lines });
    }

    let title = match chosen.first() {
        Some(r) if chosen.iter().all(|o| o.checkpoint == r.checkpoint) => {
            let id = r.checkpoint.as_str();
            format!("EVALUATED TRAJECTORIES  CHECKPOINT {}", &id[..id.len().min(12)])
        }
        _ => "EVALUATED TRAJECTORIES".to_owned(),
    };
    if panels.is_empty() {
        let mut c = Canvas::new(520, 110, BG);
        c.text(MARGIN, MARGIN, &title, 2, TEXT);
        c.text(MARGIN, MARGIN + 40, "NO EPISODES TO DRAW", 2, SUBTLE);
        return Ok(c);
    }

    let cols = cfg.columns.clamp(1, panels.len()) as i64;
    let rows = (panels.len() as i64 + cols - 1) / cols;
    let max_lines = panels.iter().map(|p| p.lines.len()).max().unwrap_or(0) as i64;
    let cell_w = panels.iter().map(|p| p.map.width as i64).max().unwrap_or(0).max(400);
    let cell_h = panels.iter().map(|p| p.map.height as i64).max().unwrap_or(0) + 8 + max_lines * LINE_H;
    let head = 40 + 30;
    let width = 2 * MARGIN + cols * cell_w + (cols - 1) * GAP;
    let height = 2 * MARGIN + head + rows * cell_h + (rows - 1) * GAP;
    let mut c = Canvas::new(width as usize, height as usize, BG);
    c.text(MARGIN, MARGIN, &title, 2, TEXT);
    legend(&mut c, MARGIN, MARGIN + 36);
    let max_chars = (cell_w / Canvas::text_width("X", 2)) as usize;
    for (i, p) in panels.iter().enumerate() {
        let (col, row) = (i as i64 % cols, i as i64 / cols);
        let x = MARGIN + col * (cell_w + GAP);
        let y = MARGIN + head + row * (cell_h + GAP);
        c.blit(&p.map.data, p.map.width, p.map.height, x, y, 1);
        let mut ty = y + p.map.height as i64 + 8;
        for (text, color) in &p.lines {
            let text: String = text.chars().take(max_chars).collect();
            c.text(x, ty, &text, 2, *color);
            ty += LINE_H;
        }
    }
    Ok(c)
}

fn legend(c: &mut Canvas, x: i64, y: i64) {
    let mut at = x;
    let yc = y as f64 + 7.0;
    for (name, color) in [("SUCCESS", SUCCESS_COLOR), ("FAILURE", FAILURE_COLOR), ("ROUTE", ROUTE)] {
        c.line([at as f64, yc], [at as f64 + 20.0, yc], 4.0, color, 1.0);
        at += 28 + c.text(at + 28, y, name, 2, TEXT) + 20;
    }
    c.text(at, y, "S = START  G = GOAL  DOTS = MAP NODES", 2, SUBTLE);
}

/// [`trajectory_picture`] written as a PNG file (atomically); returns the picture's size in
/// pixels.
pub fn write_trajectory_picture<'a>(
    results: impl IntoIterator<Item = &'a EvalResult>,
    sim: &SimConfig,
    cfg: &TrajectoryPictureConfig,
    path: &Path,
) -> Result<(usize, usize)> {
    let canvas = trajectory_picture(results, sim, cfg)?;
    write_file(path, &canvas.to_png()?)?;
    Ok((canvas.width, canvas.height))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test fails

    use super::*;
    use crate::report::eval_table::tests::result;

    /// The cross-process tests' short routes: small tasks, quick to prepare.
    fn short_routes() -> SimConfig {
        let mut cfg = SimConfig::default();
        cfg.tasks.route_length_m = [4.0, 7.0];
        cfg
    }

    /// Near `c` (the trace is blended at 95 % over the floor).
    fn near(rgb: &[u8], c: [u8; 3]) -> usize {
        rgb.chunks_exact(3).filter(|p| p.iter().zip(c).all(|(a, b)| a.abs_diff(b) <= 14)).count()
    }

    #[test]
    fn two_episodes_are_drawn_over_their_regenerated_worlds() {
        let sim = short_routes();
        let sampler = TaskSampler::new(SceneKind::Indoor, 3, &sim).unwrap();
        let mut results = Vec::new();
        for (i, seed) in [11u64, 12].into_iter().enumerate() {
            let task = Task::prepare(&sampler.sample(TaskKind::Basic, seed).unwrap(), &sim).unwrap();
            let run = task.run(&mut task.expert(&sim).unwrap(), &sim).unwrap();
            let mut pts: Vec<[f32; 2]> = run.trajectory.points().iter().map(|p| [p[0] as f32, p[1] as f32]).collect();
            let success = i == 0;
            if !success {
                pts.truncate(pts.len() * 2 / 3); // stopped two thirds of the way
            }
            let mut r = result(1, i as u32, "basic", 10, success, i as u32, run.metrics.path_length_m as f32);
            r.world_seed = 3;
            r.seed = seed;
            r.trace = pts;
            results.push(r);
        }
        let mut errored = result(1, 9, "basic", 10, false, 0, 0.0);
        errored.error = Some("scene missing".into());
        results.insert(1, errored);

        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("traj.png");
        let cfg = TrajectoryPictureConfig::default();
        let size = write_trajectory_picture(&results, &sim, &cfg, &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let img = navifleet_dataset::image_io::decode_rgb(&bytes, &Default::default(), &|| "traj.png".into()).unwrap();
        assert_eq!((img.width() as usize, img.height() as usize), size);
        let canvas = trajectory_picture(&results, &sim, &cfg).unwrap();
        assert_eq!(img.as_raw(), &canvas.data, "the PNG holds the picture");
        assert!(
            size.0 > 2 * 400 && size.0 < 3 * 400 + 100,
            "two panels side by side (the errored one skipped): {size:?}"
        );

        // The traces are there, in the outcome's colour: compare with the same picture without them.
        let bare: Vec<EvalResult> = results.iter().cloned().map(|r| EvalResult { trace: vec![], ..r }).collect();
        let without = trajectory_picture(&bare, &sim, &cfg).unwrap();
        assert_eq!((without.width, without.height), size);
        for color in [SUCCESS_COLOR, FAILURE_COLOR] {
            let (with, bare) = (near(&canvas.data, color), near(&without.data, color));
            assert!(with > bare + 30, "{color:?}: {with} pixels with traces, {bare} without");
        }

        // A trace from another configuration is flagged; unknown scenes are errors.
        let mut moved = results[0].clone();
        moved.trace.iter_mut().for_each(|p| p[0] += 5.0);
        let flagged = trajectory_picture([&moved], &sim, &cfg).unwrap();
        assert!(near(&flagged.data, WARN) > 20, "the start-mismatch warning is drawn");
        let mut unknown = results[0].clone();
        unknown.scene = "moon".into();
        assert!(matches!(trajectory_picture([&unknown], &sim, &cfg), Err(ReportError::Invalid(_))));
        let empty = trajectory_picture(std::iter::empty(), &sim, &cfg).unwrap();
        assert_eq!((empty.width, empty.height), (520, 110));
    }

    #[test]
    fn examples_alternate_failures_and_successes() {
        let mut rs: Vec<EvalResult> = (0..6).map(|i| result(1, i, "basic", 10, i % 3 != 0, 0, 1.0)).collect();
        rs.push(rs[1].clone()); // duplicate
        let mut e = result(1, 7, "basic", 10, false, 0, 0.0);
        e.error = Some("x".into());
        rs.push(e);
        let picked: Vec<u32> = pick_examples(&rs, 4).iter().map(|r| r.episode).collect();
        assert_eq!(picked, [0, 1, 3, 2]);
        let all: Vec<u32> = pick_examples(&rs, 100).iter().map(|r| r.episode).collect();
        assert_eq!(all, [0, 1, 3, 2, 4, 5]);
        assert!(pick_examples(&rs, 0).is_empty());
    }
}
