//! Pictures for people: a top view of a task's world with the route, the topological-map nodes
//! and a driven trajectory, above a strip of first-person frames along the route. For adaptation
//! tasks the strip has two rows — what the map recorded and what the robot sees now — so the
//! added obstacles are easy to spot. The worker binary exposes this as a CLI command.

mod canvas;
mod font;
mod style;
mod topview;

use std::path::Path as FsPath;

use serde::{Deserialize, Serialize};

pub use canvas::{Canvas, encode_png};

use crate::error::{Result, SimError};
use crate::geometry::{Point, dist, polyline_length};
use crate::prepared::Task;
use crate::render::{CameraConfig, Renderer};
use crate::task::TaskKind;
use crate::trajectory::Trajectory;
use style::*;
use topview::{Overlay, View};

/// Picture layout settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PictureConfig {
    /// Longest side of the map in pixels (default 1200).
    pub map_max_px: u32,
    /// First-person frames in the strip (default 6).
    pub strip_frames: u32,
    /// Strip frame width in pixels (default 160).
    pub frame_width: u32,
    /// Strip frame height in pixels (default 120).
    pub frame_height: u32,
}

impl Default for PictureConfig {
    fn default() -> Self {
        PictureConfig { map_max_px: 1200, strip_frames: 6, frame_width: 160, frame_height: 120 }
    }
}

impl PictureConfig {
    /// Checks ranges; `prefix` is prepended to field names.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let f = |n: &str| format!("{prefix}.{n}");
        if !(200..=4000).contains(&self.map_max_px) {
            return Err(SimError::config(f("map_max_px"), "must be in 200..=4000"));
        }
        if self.strip_frames > 24 {
            return Err(SimError::config(f("strip_frames"), "at most 24"));
        }
        Ok(())
    }
}

const MARGIN: i64 = 16;
const GAP: i64 = 10;

/// Picks strip nodes: evenly spaced along the map; for adaptation tasks the inner picks move to
/// the nodes about 4 m before each added obstacle, so the obstacles show up in the frames.
fn strip_nodes(task: &Task, k: usize) -> Vec<usize> {
    let n = task.topomap.len();
    if n == 0 || k == 0 {
        return Vec::new();
    }
    let mut picks: Vec<usize> =
        (0..k).map(|i| if k == 1 { 0 } else { (i * (n - 1) + (k - 1) / 2) / (k - 1) }).collect();
    if task.spec.task == TaskKind::Adaptation && k >= 3 {
        let node = |i: usize| task.topomap.nodes[i].pose.point();
        let mut movable: Vec<usize> = (1..k - 1).collect();
        for o in task.world.obstacles.iter().filter(|o| o.is_added()) {
            let c = match o {
                crate::world::Obstacle::Box { center, .. } | crate::world::Obstacle::Cylinder { center, .. } => *center,
            };
            let Some(near) = (0..n).min_by(|&a, &b| dist(node(a), c).total_cmp(&dist(node(b), c))) else { continue };
            let Some(before) =
                (0..=near).min_by(|&a, &b| (dist(node(a), c) - 4.0).abs().total_cmp(&(dist(node(b), c) - 4.0).abs()))
            else {
                continue;
            };
            let Some(slot) = (0..movable.len()).min_by_key(|&s| picks[movable[s]].abs_diff(before)) else { break };
            picks[movable.remove(slot)] = before;
        }
    }
    picks.sort_unstable();
    picks.dedup();
    picks
}

/// Renders the picture of `task` with an optional driven `trajectory`.
pub fn task_picture(task: &Task, trajectory: Option<&Trajectory>, cfg: &PictureConfig) -> Result<Canvas> {
    cfg.validate("picture")?;
    let world = &task.world;
    let [ew, eh] = world.extent();
    let scale = (cfg.map_max_px as f64 / ew.max(eh)).min(16.0);
    let title_h = 64;
    let view = View {
        origin: [MARGIN as f64, (MARGIN + title_h) as f64],
        min: world.bounds_min,
        max: world.bounds_max,
        scale,
    };
    let (mw, mh) = view.size_px();
    let cam = CameraConfig { width: cfg.frame_width, height: cfg.frame_height, ..CameraConfig::default() };
    let mut renderer = Renderer::new(&cam)?;
    let picks = strip_nodes(task, cfg.strip_frames as usize);
    let rows = if task.spec.task == TaskKind::Adaptation { 2 } else { 1 };
    let (fw, fh) = (cfg.frame_width as i64, cfg.frame_height as i64);
    let strip_w = picks.len() as i64 * (fw + GAP) - GAP;
    let legend_h = 44;
    let row_h = fh + 24;
    let width = (mw as i64).max(strip_w).max(900) + 2 * MARGIN;
    let strip_top = MARGIN + title_h + mh as i64 + legend_h;
    let height = strip_top + 30 + rows * row_h + MARGIN;
    let mut canvas = Canvas::new(width as usize, height as usize, BG);

    // Title and result line.
    let spec = &task.spec;
    let kind = match spec.task {
        TaskKind::Basic => "BASIC",
        TaskKind::Adaptation => "ADAPTATION",
    };
    let title = format!(
        "{} {} TASK   WORLD SEED {}   TASK SEED {}   ROUTE {:.1} M   {} MAP NODES",
        spec.scene.name(),
        kind,
        spec.world_seed,
        spec.task_seed,
        task.route.length(),
        task.topomap.len()
    );
    canvas.text(MARGIN, MARGIN, &title, 2, TEXT);
    let result = match trajectory {
        Some(t) => {
            let pts = t.points();
            let reached = dist(t.final_pose.point(), spec.goal) <= spec.goal_radius_m;
            format!(
                "DRIVEN {:.1} M IN {:.0} S   COLLISIONS {}   {}",
                polyline_length(&pts),
                duration_s(t),
                t.collision_points().len(),
                if reached { "GOAL REACHED" } else { "GOAL NOT REACHED" }
            )
        }
        None => "NO TRAJECTORY".to_string(),
    };
    canvas.text(MARGIN, MARGIN + 24, &result, 2, SUBTLE);

    // The map.
    let nodes: Vec<Point> = task.topomap.nodes.iter().map(|n| n.pose.point()).collect();
    let labelled: Vec<(usize, Point)> = picks.iter().map(|&i| (i, nodes[i])).collect();
    let traj_pts = trajectory.map(|t| t.points());
    let collisions = trajectory.map(|t| t.collision_points()).unwrap_or_default();
    let overlay = Overlay {
        route: Some(&task.route.points),
        nodes: &nodes,
        labelled_nodes: &labelled,
        trajectory: traj_pts.as_deref(),
        trajectory_color: DRIVEN,
        collisions: &collisions,
        start: Some(spec.start.point()),
        goal: Some((spec.goal, spec.goal_radius_m)),
    };
    topview::draw(&mut canvas, world, &task.scene, &view, &overlay);
    let bar = if ew.max(eh) > 120.0 { 20.0 } else { 10.0 };
    topview::scale_bar(&mut canvas, view.origin[0] + 14.0, view.origin[1] + mh as f64 - 14.0, &view, bar);
    legend(&mut canvas, MARGIN, MARGIN + title_h + mh as i64 + 12);

    // The strip.
    let label = if rows == 2 {
        "FIRST-PERSON FRAMES AT THE NUMBERED NODES: TOP = MAP IMAGES, BOTTOM = EPISODE WORLD WITH ADDED OBSTACLES"
    } else {
        "FIRST-PERSON FRAMES AT THE NUMBERED MAP NODES"
    };
    canvas.text(MARGIN, strip_top + 6, label, 1, SUBTLE);
    for (k, &i) in picks.iter().enumerate() {
        let x = MARGIN + k as i64 * (fw + GAP);
        let pose = task.topomap.nodes[i].pose;
        for row in 0..rows {
            let y = strip_top + 30 + row * row_h;
            let scene = if row == 0 { &task.map_scene } else { &task.scene };
            let img = renderer.render(scene, pose);
            canvas.text(x, y, &format!("{}  NODE {}", k + 1, i), 2, TEXT);
            canvas.blit(&img, fw as usize, fh as usize, x, y + 20, 1);
        }
    }
    Ok(canvas)
}

/// The top view of `task`'s episode world alone: floor, walls, obstacles, the route, the
/// topological-map nodes, start, goal, a scale bar and optionally a driven `trace` (world metres)
/// drawn in `trace_color` — without the title, legend and frame strip of [`task_picture`].
///
/// It exists for reports that tile several evaluated episodes side by side: evaluation results
/// carry only a subsampled (x, y) trace, not a [`Trajectory`], and colour it by outcome.
/// `around_route_m`: `None` shows the whole world; `Some(m)` crops to the bounding box of the
/// route, start, goal and trace grown by `m` metres (within the world), so short routes stay
/// legible. The longest side is about `max_px` pixels (at most 16 px per metre) plus a 4 px border.
pub fn task_map(
    task: &Task,
    trace: Option<&[Point]>,
    trace_color: [u8; 3],
    max_px: u32,
    around_route_m: Option<f64>,
) -> Canvas {
    let world = &task.world;
    let spec = &task.spec;
    let (mut min, mut max) = (world.bounds_min, world.bounds_max);
    if let Some(m) = around_route_m.filter(|m| m.is_finite() && *m >= 0.0) {
        let mut lo = spec.start.point();
        let mut hi = lo;
        let points = task.route.points.iter().chain(trace.unwrap_or(&[])).chain(std::iter::once(&spec.goal));
        for p in points.filter(|p| p[0].is_finite() && p[1].is_finite()) {
            lo = [lo[0].min(p[0]), lo[1].min(p[1])];
            hi = [hi[0].max(p[0]), hi[1].max(p[1])];
        }
        min = [(lo[0] - m).max(min[0]), (lo[1] - m).max(min[1])];
        max = [(hi[0] + m).min(max[0]), (hi[1] + m).min(max[1])];
    }
    let (ew, eh) = ((max[0] - min[0]).max(1e-3), (max[1] - min[1]).max(1e-3));
    let scale = (f64::from(max_px.max(16)) / ew.max(eh)).min(16.0);
    let pad = 4;
    let view = View { origin: [pad as f64, pad as f64], min, max, scale };
    let (mw, mh) = view.size_px();
    let mut canvas = Canvas::new(mw + 2 * pad, mh + 2 * pad, BG);
    let nodes: Vec<Point> = task.topomap.nodes.iter().map(|n| n.pose.point()).collect();
    let overlay = Overlay {
        route: Some(&task.route.points),
        nodes: &nodes,
        labelled_nodes: &[],
        trajectory: trace,
        trajectory_color: trace_color,
        collisions: &[],
        start: Some(spec.start.point()),
        goal: Some((spec.goal, spec.goal_radius_m)),
    };
    topview::draw(&mut canvas, world, &task.scene, &view, &overlay);
    let bar = if ew.max(eh) > 120.0 {
        20.0
    } else if ew.max(eh) > 25.0 {
        10.0
    } else {
        2.0
    };
    topview::scale_bar(&mut canvas, view.origin[0] + 14.0, view.origin[1] + mh as f64 - 14.0, &view, bar);
    canvas
}

/// Episode duration from the step timestamps (each step lasts one control period).
fn duration_s(t: &Trajectory) -> f64 {
    let dt = match t.steps.as_slice() {
        [a, b, ..] => b.time_s - a.time_s,
        _ => 0.0,
    };
    t.steps.last().map_or(0.0, |s| s.time_s + dt)
}

fn legend(canvas: &mut Canvas, x: i64, y: i64) {
    let mut at = x as f64;
    let yc = y as f64 + 8.0;
    let mut item = |canvas: &mut Canvas, draw: &dyn Fn(&mut Canvas, f64), text: &str| {
        draw(canvas, at);
        let w = canvas.text((at + 26.0) as i64, y + 2, text, 2, TEXT);
        at += 26.0 + w as f64 + 22.0;
    };
    item(canvas, &|c, a| c.line([a, yc], [a + 20.0, yc], 4.5, ROUTE, 0.8), "ROUTE");
    item(
        canvas,
        &|c, a| {
            c.disc([a + 10.0, yc], 4.0, [255, 255, 255], 1.0);
            c.ring([a + 10.0, yc], 4.0, 1.0, ROUTE, 1.0);
        },
        "MAP NODE",
    );
    item(canvas, &|c, a| c.line([a, yc], [a + 20.0, yc], 3.0, DRIVEN, 1.0), "DRIVEN");
    item(canvas, &|c, a| c.disc([a + 10.0, yc], 8.0, START, 1.0), "START");
    item(canvas, &|c, a| c.disc([a + 10.0, yc], 8.0, GOAL, 1.0), "GOAL");
    item(canvas, &|c, a| c.fill_rect(a as i64 + 2, y, a as i64 + 18, y + 16, ADDED, 1.0), "ADDED OBSTACLE");
    item(
        canvas,
        &|c, a| {
            c.line([a + 4.0, yc - 6.0], [a + 16.0, yc + 6.0], 2.5, COLLISION, 1.0);
            c.line([a + 4.0, yc + 6.0], [a + 16.0, yc - 6.0], 2.5, COLLISION, 1.0);
        },
        "COLLISION",
    );
    item(canvas, &|c, a| c.fill_rect(a as i64 + 2, y, a as i64 + 18, y + 16, SOLID, 1.0), "SOLID");
}

/// Writes [`task_picture`] as a PNG file.
pub fn write_task_picture(
    path: &FsPath,
    task: &Task,
    trajectory: Option<&Trajectory>,
    cfg: &PictureConfig,
) -> Result<()> {
    task_picture(task, trajectory, cfg)?.save_png(path)
}
