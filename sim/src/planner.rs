//! Global path planning for the expert: A* over the inflated [`OccupancyGrid`] with a soft cost
//! for passing close to obstacles (so demonstrations keep to the middle of corridors instead of
//! hugging walls), then greedy shortcutting that never brings the path closer to obstacles than
//! the A* path already was.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError, check_range};
use crate::geometry::{Point, dist, polyline_length};
use crate::occupancy::OccupancyGrid;
use crate::scene::Scene;

/// Planner settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerConfig {
    /// Occupancy cell size in metres (default 0.1: a 1.5 m door is 15 cells wide).
    pub resolution_m: f64,
    /// Hard clearance beyond the robot radius in metres (default 0.1).
    pub clearance_m: f64,
    /// Extra clearance the planner prefers, in metres beyond the hard margin (default 0.6).
    pub preferred_clearance_m: f64,
    /// How strongly the planner avoids cells with less than the preferred clearance (default 4).
    pub clearance_weight: f64,
    /// Largest occupancy grid in cells (default 16 M; a 400 m × 400 m world at 0.1 m).
    pub max_cells: u64,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        PlannerConfig {
            resolution_m: 0.1,
            clearance_m: 0.1,
            preferred_clearance_m: 0.6,
            clearance_weight: 4.0,
            max_cells: 16_000_000,
        }
    }
}

impl PlannerConfig {
    /// Checks ranges; `prefix` is prepended to field names.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let f = |n: &str| format!("{prefix}.{n}");
        check_range(&f("resolution_m"), self.resolution_m, 0.02, 1.0)?;
        check_range(&f("clearance_m"), self.clearance_m, 0.0, 2.0)?;
        check_range(&f("preferred_clearance_m"), self.preferred_clearance_m, 0.0, 5.0)?;
        check_range(&f("clearance_weight"), self.clearance_weight, 0.0, 100.0)?;
        if !(1_000..=100_000_000).contains(&self.max_cells) {
            return Err(SimError::config(f("max_cells"), "must be in 1e3..=1e8"));
        }
        Ok(())
    }
}

/// A planned route: a polyline from start to goal in world metres.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Path {
    /// Vertices, start first, goal last.
    pub points: Vec<Point>,
}

impl Path {
    /// Length in metres.
    pub fn length(&self) -> f64 {
        polyline_length(&self.points)
    }
}

/// A planner bound to one world (owns its occupancy grid, reusable for many queries).
#[derive(Clone, Debug)]
pub struct Planner {
    grid: OccupancyGrid,
    cfg: PlannerConfig,
    /// Extra step cost per cell (tenths of a straight step) from the soft clearance term.
    extra: Vec<u16>,
}

const STRAIGHT: u32 = 10;
const DIAGONAL: u32 = 14;

impl Planner {
    /// Builds the occupancy grid of `scene` for a robot of `robot_radius_m`.
    pub fn new(scene: &Scene, robot_radius_m: f64, cfg: &PlannerConfig) -> Result<Planner> {
        cfg.validate("planner")?;
        let grid = OccupancyGrid::build(scene, robot_radius_m + cfg.clearance_m, cfg.resolution_m, cfg.max_cells)?;
        let (nx, ny) = grid.size();
        let pref = cfg.preferred_clearance_m as f32;
        let extra = (0..nx * ny)
            .map(|k| {
                if pref <= 0.0 {
                    return 0;
                }
                let short = ((pref - grid.clearance_of(k)) / pref).clamp(0.0, 1.0);
                (STRAIGHT as f64 * cfg.clearance_weight * (short * short) as f64).round().min(60_000.0) as u16
            })
            .collect();
        Ok(Planner { grid, cfg: cfg.clone(), extra })
    }

    /// The occupancy grid (for pictures, sampling and diagnostics).
    pub fn grid(&self) -> &OccupancyGrid {
        &self.grid
    }

    /// The free cell a start/goal maps to: its own cell, or the nearest free one within 1 m.
    pub fn snap(&self, p: Point, role: &'static str) -> Result<(usize, usize)> {
        let not_free = |reason| SimError::PointNotFree { role, x: p[0], y: p[1], reason };
        let (i, j) = self.grid.cell(p).ok_or(not_free("outside the world"))?;
        if !self.grid.is_blocked(i, j) {
            return Ok((i, j));
        }
        self.grid.nearest_free(p, 1.0).ok_or(not_free("no free space within 1 m"))
    }

    /// Plans a smoothed collision-free path from `start` to `goal`.
    pub fn plan(&self, start: Point, goal: Point) -> Result<Path> {
        self.plan_masked(start, goal, None)
    }

    /// Like [`Planner::plan`], but the path may not leave a band of `max_deviation_m` around
    /// `route`. Adaptation tasks use it: the expert swerves around obstacles near the mapped
    /// route instead of taking another way round.
    pub fn plan_near(&self, start: Point, goal: Point, route: &Path, max_deviation_m: f64) -> Result<Path> {
        let (nx, ny) = self.grid.size();
        let mut allowed = vec![false; nx * ny];
        let r = max_deviation_m;
        for w in route.points.windows(2) {
            let (a, b) = (w[0], w[1]);
            let lo = self.grid.cell_clamped([a[0].min(b[0]) - r, a[1].min(b[1]) - r]);
            let hi = self.grid.cell_clamped([a[0].max(b[0]) + r, a[1].max(b[1]) + r]);
            for j in lo.1..=hi.1 {
                for i in lo.0..=hi.0 {
                    if crate::geometry::dist_point_segment(self.grid.center(i, j), a, b) <= r {
                        allowed[j * nx + i] = true;
                    }
                }
            }
        }
        self.plan_masked(start, goal, Some(&allowed))
    }

    fn plan_masked(&self, start: Point, goal: Point, allowed: Option<&[bool]>) -> Result<Path> {
        let s = self.snap(start, "start")?;
        let g = self.snap(goal, "goal")?;
        let cells = self.astar(s, g, allowed).ok_or(SimError::NoPath {
            sx: start[0],
            sy: start[1],
            gx: goal[0],
            gy: goal[1],
        })?;
        let mut pts: Vec<Point> = Vec::with_capacity(cells.len() + 2);
        pts.push(start);
        pts.extend(cells.iter().map(|&(i, j)| self.grid.center(i, j)));
        pts.push(goal);
        Ok(Path { points: self.shortcut(&pts) })
    }

    /// A* from `s` to `g`; `allowed` (one flag per cell) restricts the search further.
    fn astar(&self, s: (usize, usize), g: (usize, usize), allowed: Option<&[bool]>) -> Option<Vec<(usize, usize)>> {
        let (nx, ny) = self.grid.size();
        let idx = |i: usize, j: usize| j * nx + i;
        let h = |i: usize, j: usize| {
            let (dx, dy) = (i.abs_diff(g.0) as u32, j.abs_diff(g.1) as u32);
            STRAIGHT * dx.max(dy) + (DIAGONAL - STRAIGHT) * dx.min(dy)
        };
        let mut cost = vec![u32::MAX; nx * ny];
        let mut came = vec![u32::MAX; nx * ny];
        let mut heap = BinaryHeap::new();
        cost[idx(s.0, s.1)] = 0;
        heap.push(Reverse((h(s.0, s.1), idx(s.0, s.1) as u32)));
        const NB: [(isize, isize, u32); 8] = [
            (1, 0, STRAIGHT),
            (-1, 0, STRAIGHT),
            (0, 1, STRAIGHT),
            (0, -1, STRAIGHT),
            (1, 1, DIAGONAL),
            (1, -1, DIAGONAL),
            (-1, 1, DIAGONAL),
            (-1, -1, DIAGONAL),
        ];
        while let Some(Reverse((f, k))) = heap.pop() {
            let k = k as usize;
            let (i, j) = (k % nx, k / nx);
            if f > cost[k].saturating_add(h(i, j)) {
                continue; // stale heap entry
            }
            if (i, j) == g {
                let mut out = vec![(i, j)];
                let mut at = k;
                while came[at] != u32::MAX {
                    at = came[at] as usize;
                    out.push((at % nx, at / nx));
                }
                out.reverse();
                return Some(out);
            }
            for (di, dj, base) in NB {
                let (ni, nj) = (i as isize + di, j as isize + dj);
                if ni < 0 || nj < 0 || ni as usize >= nx || nj as usize >= ny {
                    continue;
                }
                let (ni, nj) = (ni as usize, nj as usize);
                if self.grid.is_blocked(ni, nj) || allowed.is_some_and(|m| !m[nj * nx + ni]) {
                    continue;
                }
                // No corner cutting: a diagonal move needs both orthogonal neighbours free.
                if di != 0 && dj != 0 && (self.grid.is_blocked(ni, j) || self.grid.is_blocked(i, nj)) {
                    continue;
                }
                let nk = idx(ni, nj);
                let step = base + (self.extra[nk] as u32 * base) / STRAIGHT;
                let c = cost[k] + step;
                if c < cost[nk] {
                    cost[nk] = c;
                    came[nk] = k as u32;
                    heap.push(Reverse((c + h(ni, nj), nk as u32)));
                }
            }
        }
        None
    }

    /// Whether the straight segment a–b stays on free cells with at least `min_clear` metres of
    /// room beyond the hard margin.
    fn visible(&self, a: Point, b: Point, min_clear: f64) -> bool {
        let n = (dist(a, b) / (self.grid.resolution() * 0.5)).ceil().max(1.0) as usize;
        (0..=n).all(|k| {
            let p = crate::geometry::lerp(a, b, k as f64 / n as f64);
            match self.grid.cell(p) {
                Some((i, j)) => !self.grid.is_blocked(i, j) && self.grid.clearance_at(p) + 1e-6 >= min_clear,
                None => false,
            }
        })
    }

    /// Greedy shortcutting: from each anchor jump to the farthest later vertex that is visible
    /// without losing clearance relative to the original sub-path.
    fn shortcut(&self, pts: &[Point]) -> Vec<Point> {
        let n = pts.len();
        if n <= 2 {
            return pts.to_vec();
        }
        let pref = self.cfg.preferred_clearance_m;
        let clear: Vec<f64> = pts.iter().map(|&p| self.grid.clearance_at(p)).collect();
        let mut out = vec![pts[0]];
        let mut anchor = 0;
        while anchor < n - 1 {
            let mut best = anchor + 1;
            let mut min_c = clear[anchor].min(clear[anchor + 1]);
            for j in anchor + 2..n {
                min_c = min_c.min(clear[j]);
                // The two end points were snapped onto the grid; only the interior defines the bar.
                let bar = if j == n - 1 { min_c.min(clear[n - 1]) } else { min_c }.min(pref) - self.grid.resolution();
                if self.visible(pts[anchor], pts[j], bar.max(0.0)) {
                    best = j;
                } else if j - best > 40 {
                    break;
                }
            }
            out.push(pts[best]);
            anchor = best;
        }
        out
    }

    /// Approximate route distances in metres from `start` to everywhere, on a grid coarsened to
    /// about 0.3 m (a coarse cell is free only if all its fine cells are), so sampling a goal at a
    /// given route length costs milliseconds instead of a full-resolution Dijkstra. Unreachable
    /// cells hold `f32::INFINITY`.
    pub fn distance_field(&self, start: Point) -> DistanceField {
        let stride = ((0.3 / self.grid.resolution()).round() as usize).max(1);
        let (fx, fy) = self.grid.size();
        let (nx, ny) = (fx.div_ceil(stride), fy.div_ceil(stride));
        let mut free = vec![true; nx * ny];
        for j in 0..fy {
            for i in 0..fx {
                if self.grid.is_blocked(i, j) {
                    free[(j / stride) * nx + i / stride] = false;
                }
            }
        }
        let mut field = DistanceField {
            stride,
            nx,
            ny,
            res: self.grid.resolution(),
            origin: self.grid.center(0, 0),
            d: vec![f32::INFINITY; nx * ny],
        };
        let Some((si, sj)) = self.grid.cell(start) else { return field };
        let s = (sj / stride) * nx + si / stride;
        if !free[s] {
            return field;
        }
        let mut cost = vec![u32::MAX; nx * ny];
        let mut heap = BinaryHeap::new();
        cost[s] = 0;
        heap.push(Reverse((0u32, s as u32)));
        while let Some(Reverse((c, k))) = heap.pop() {
            let k = k as usize;
            if c > cost[k] {
                continue;
            }
            let (i, j) = (k % nx, k / nx);
            for (di, dj, base) in
                [(1, 0, 10), (-1, 0, 10), (0, 1, 10), (0, -1, 10), (1, 1, 14), (1, -1, 14), (-1, 1, 14), (-1, -1, 14)]
            {
                let (ni, nj) = (i as isize + di, j as isize + dj);
                if ni < 0 || nj < 0 || ni as usize >= nx || nj as usize >= ny {
                    continue;
                }
                let (ni, nj) = (ni as usize, nj as usize);
                let nk = nj * nx + ni;
                if !free[nk] || (di != 0 && dj != 0 && (!free[j * nx + ni] || !free[nj * nx + i])) {
                    continue;
                }
                if c + base < cost[nk] {
                    cost[nk] = c + base;
                    heap.push(Reverse((c + base, nk as u32)));
                }
            }
        }
        let cell_m = (self.grid.resolution() * stride as f64) as f32;
        for (d, c) in field.d.iter_mut().zip(&cost) {
            if *c != u32::MAX {
                *d = *c as f32 * cell_m / 10.0;
            }
        }
        field
    }
}

/// Approximate route distances from one start (see [`Planner::distance_field`]).
#[derive(Clone, Debug)]
pub struct DistanceField {
    stride: usize,
    nx: usize,
    ny: usize,
    res: f64,
    origin: Point,
    d: Vec<f32>,
}

impl DistanceField {
    /// Route distance in metres to `p` (`f32::INFINITY` if unreachable or outside).
    pub fn at(&self, p: Point) -> f32 {
        let fi = ((p[0] - self.origin[0]) / self.res + 0.5).floor();
        let fj = ((p[1] - self.origin[1]) / self.res + 0.5).floor();
        if fi < 0.0 || fj < 0.0 {
            return f32::INFINITY;
        }
        let (i, j) = (fi as usize / self.stride, fj as usize / self.stride);
        if i >= self.nx || j >= self.ny {
            return f32::INFINITY;
        }
        self.d[j * self.nx + i]
    }
}
