//! The planner's view of a world: a fine occupancy grid in which every cell whose centre is
//! closer than the inflation radius (robot radius + hard clearance) to a surface is blocked, plus
//! a distance transform (how much room beyond that margin each free cell has) and connected
//! components (which free cells can reach which). Start/goal sampling uses the components so that
//! a task never asks to drive into a sealed building.

use std::collections::VecDeque;

use crate::error::{Result, SimError};
use crate::geometry::Point;
use crate::scene::Scene;

/// A 2-D occupancy grid over the world bounds.
#[derive(Clone, Debug)]
pub struct OccupancyGrid {
    origin: Point,
    res: f64,
    nx: usize,
    ny: usize,
    blocked: Vec<bool>,
    /// Distance in metres from each cell centre to the nearest blocked cell (0 if blocked).
    clearance: Vec<f32>,
}

impl OccupancyGrid {
    /// Rasterises `scene` at `res_m` with every surface grown by `inflate_m`. Fails if the grid
    /// would exceed `max_cells`.
    pub fn build(scene: &Scene, inflate_m: f64, res_m: f64, max_cells: u64) -> Result<OccupancyGrid> {
        let (lo, hi) = scene.bounds();
        let nx = ((hi[0] - lo[0]) / res_m).ceil().max(1.0) as usize;
        let ny = ((hi[1] - lo[1]) / res_m).ceil().max(1.0) as usize;
        let cells = nx as u64 * ny as u64;
        if cells > max_cells {
            return Err(SimError::GridTooLarge { what: "planner occupancy grid", cells, limit: max_cells });
        }
        let mut g =
            OccupancyGrid { origin: lo, res: res_m, nx, ny, blocked: vec![false; nx * ny], clearance: Vec::new() };
        let r = inflate_m as f32;
        let mark = |g: &mut OccupancyGrid, bb: [f32; 4], near: &dyn Fn(f32, f32) -> bool| {
            let c0 = g.cell_clamped([(bb[0] - r) as f64, (bb[1] - r) as f64]);
            let c1 = g.cell_clamped([(bb[2] + r) as f64, (bb[3] + r) as f64]);
            for j in c0.1..=c1.1 {
                for i in c0.0..=c1.0 {
                    let c = g.center(i, j);
                    if near(c[0] as f32, c[1] as f32) {
                        g.blocked[j * g.nx + i] = true;
                    }
                }
            }
        };
        for s in &scene.segs {
            let b = [s.a[0] + s.e[0], s.a[1] + s.e[1]];
            let bb = [s.a[0].min(b[0]), s.a[1].min(b[1]), s.a[0].max(b[0]), s.a[1].max(b[1])];
            let near = |x: f32, y: f32| {
                let (wx, wy) = (x - s.a[0], y - s.a[1]);
                let t = ((wx * s.e[0] + wy * s.e[1]) / (s.len * s.len)).clamp(0.0, 1.0);
                (wx - t * s.e[0]).powi(2) + (wy - t * s.e[1]).powi(2) <= r * r
            };
            mark(&mut g, bb, &near);
        }
        for c in &scene.circles {
            let bb = [c.c[0] - c.r, c.c[1] - c.r, c.c[0] + c.r, c.c[1] + c.r];
            let rr = c.r + r;
            let near = |x: f32, y: f32| (x - c.c[0]).powi(2) + (y - c.c[1]).powi(2) <= rr * rr;
            mark(&mut g, bb, &near);
        }
        // Keep plans inside the world even where a (hand-made) world has no boundary walls.
        for j in 0..ny {
            for i in 0..nx {
                let c = g.center(i, j);
                let edge = (c[0] - lo[0]).min(hi[0] - c[0]).min(c[1] - lo[1]).min(hi[1] - c[1]);
                if edge < inflate_m {
                    g.blocked[j * nx + i] = true;
                }
            }
        }
        g.clearance = g.distance_transform();
        Ok(g)
    }

    /// Two-pass chamfer distance (weights 1 and sqrt 2), in metres.
    fn distance_transform(&self) -> Vec<f32> {
        let (nx, ny) = (self.nx, self.ny);
        let mut d: Vec<f32> = self.blocked.iter().map(|&b| if b { 0.0 } else { f32::INFINITY }).collect();
        let diag = std::f32::consts::SQRT_2;
        for j in 0..ny {
            for i in 0..nx {
                let k = j * nx + i;
                let mut v = d[k];
                if i > 0 {
                    v = v.min(d[k - 1] + 1.0);
                }
                if j > 0 {
                    v = v.min(d[k - nx] + 1.0);
                    if i > 0 {
                        v = v.min(d[k - nx - 1] + diag);
                    }
                    if i + 1 < nx {
                        v = v.min(d[k - nx + 1] + diag);
                    }
                }
                d[k] = v;
            }
        }
        for j in (0..ny).rev() {
            for i in (0..nx).rev() {
                let k = j * nx + i;
                let mut v = d[k];
                if i + 1 < nx {
                    v = v.min(d[k + 1] + 1.0);
                }
                if j + 1 < ny {
                    v = v.min(d[k + nx] + 1.0);
                    if i + 1 < nx {
                        v = v.min(d[k + nx + 1] + diag);
                    }
                    if i > 0 {
                        v = v.min(d[k + nx - 1] + diag);
                    }
                }
                d[k] = v;
            }
        }
        let res = self.res as f32;
        d.iter().map(|v| if v.is_finite() { v * res } else { 1e6 }).collect()
    }

    /// Grid size in cells (x, y).
    pub fn size(&self) -> (usize, usize) {
        (self.nx, self.ny)
    }

    /// Cell size in metres.
    pub fn resolution(&self) -> f64 {
        self.res
    }

    /// Cell containing `p`, if inside the grid.
    pub fn cell(&self, p: Point) -> Option<(usize, usize)> {
        let fx = (p[0] - self.origin[0]) / self.res;
        let fy = (p[1] - self.origin[1]) / self.res;
        (fx >= 0.0 && fy >= 0.0 && (fx as usize) < self.nx && (fy as usize) < self.ny)
            .then_some((fx as usize, fy as usize))
    }

    /// Cell containing `p`, clamped to the grid.
    pub(crate) fn cell_clamped(&self, p: Point) -> (usize, usize) {
        let fx = ((p[0] - self.origin[0]) / self.res).floor().max(0.0) as usize;
        let fy = ((p[1] - self.origin[1]) / self.res).floor().max(0.0) as usize;
        (fx.min(self.nx - 1), fy.min(self.ny - 1))
    }

    /// World position of a cell centre.
    pub fn center(&self, i: usize, j: usize) -> Point {
        [self.origin[0] + (i as f64 + 0.5) * self.res, self.origin[1] + (j as f64 + 0.5) * self.res]
    }

    /// Whether cell (i, j) is blocked (out-of-range cells are).
    pub fn is_blocked(&self, i: usize, j: usize) -> bool {
        i >= self.nx || j >= self.ny || self.blocked[j * self.nx + i]
    }

    /// Room beyond the inflation margin at a point, in metres (0 when blocked or outside).
    pub fn clearance_at(&self, p: Point) -> f64 {
        self.cell(p).map_or(0.0, |(i, j)| self.clearance[j * self.nx + i] as f64)
    }

    pub(crate) fn clearance_of(&self, k: usize) -> f32 {
        self.clearance[k]
    }

    /// Labels 4-connected free regions (`u32::MAX` for blocked cells); returns labels and sizes.
    /// 4-connectivity equals the reachability of the planner's 8-connected moves, which never cut
    /// corners.
    pub fn components(&self) -> (Vec<u32>, Vec<usize>) {
        let mut label = vec![u32::MAX; self.nx * self.ny];
        let mut sizes = Vec::new();
        let mut queue = VecDeque::new();
        for start in 0..label.len() {
            if self.blocked[start] || label[start] != u32::MAX {
                continue;
            }
            let id = sizes.len() as u32;
            let mut n = 0usize;
            label[start] = id;
            queue.push_back(start);
            while let Some(k) = queue.pop_front() {
                n += 1;
                let (i, j) = (k % self.nx, k / self.nx);
                let mut visit = |q: usize| {
                    if !self.blocked[q] && label[q] == u32::MAX {
                        label[q] = id;
                        queue.push_back(q);
                    }
                };
                if i > 0 {
                    visit(k - 1);
                }
                if i + 1 < self.nx {
                    visit(k + 1);
                }
                if j > 0 {
                    visit(k - self.nx);
                }
                if j + 1 < self.ny {
                    visit(k + self.nx);
                }
            }
            sizes.push(n);
        }
        (label, sizes)
    }

    /// Nearest free cell to `p` within `max_m` (breadth-first over cells), for snapping a start or
    /// goal that sits inside the inflation margin but is still reachable.
    pub fn nearest_free(&self, p: Point, max_m: f64) -> Option<(usize, usize)> {
        let (ci, cj) = self.cell(p)?;
        let reach = (max_m / self.res).ceil() as isize;
        let mut best: Option<((usize, usize), f64)> = None;
        for dj in -reach..=reach {
            for di in -reach..=reach {
                let (i, j) = (ci as isize + di, cj as isize + dj);
                if i < 0 || j < 0 || self.is_blocked(i as usize, j as usize) {
                    continue;
                }
                let d = crate::geometry::dist(self.center(i as usize, j as usize), p);
                if d <= max_m && best.is_none_or(|(_, bd)| d < bd) {
                    best = Some(((i as usize, j as usize), d));
                }
            }
        }
        best.map(|(c, _)| c)
    }
}
