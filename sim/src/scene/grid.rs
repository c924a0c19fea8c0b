//! The uniform grid over the scene's primitives (CSR: per-cell ranges into one item array), its
//! construction under a size budget, the DDA walk along a ray and ray–primitive intersection.

use super::{CIRCLE_BIT, Scene};
use crate::error::{Result, SimError};

/// Most primitive references (cells x primitives, bounding-box estimate) a grid may hold.
const MAX_GRID_REFS: u64 = 32 << 20;

/// One ray hit: depth, which primitive, which face, coordinate along the face (m).
#[derive(Clone, Copy, Debug)]
pub(crate) struct RayHit {
    pub t: f32,
    pub item: u32,
    pub side: u8,
    pub u: f32,
}

impl Scene {
    /// Cell range covering [lo, hi] (inclusive), clamped to the grid; `None` if disjoint.
    pub(super) fn cell_range(&self, lo: [f32; 2], hi: [f32; 2]) -> Option<(usize, usize, usize, usize)> {
        let gx0 = ((lo[0] - self.origin[0]) * self.inv_cell).floor();
        let gy0 = ((lo[1] - self.origin[1]) * self.inv_cell).floor();
        let gx1 = ((hi[0] - self.origin[0]) * self.inv_cell).floor();
        let gy1 = ((hi[1] - self.origin[1]) * self.inv_cell).floor();
        if gx1 < 0.0 || gy1 < 0.0 || gx0 >= self.nx as f32 || gy0 >= self.ny as f32 {
            return None;
        }
        let c = |v: f32, n: usize| (v.max(0.0) as usize).min(n - 1);
        Some((c(gx0, self.nx), c(gy0, self.ny), c(gx1, self.nx), c(gy1, self.ny)))
    }

    fn item_bbox(&self, item: u32) -> ([f32; 2], [f32; 2]) {
        let eps = 1e-3;
        if item & CIRCLE_BIT != 0 {
            let c = &self.circles[(item & !CIRCLE_BIT) as usize];
            ([c.c[0] - c.r - eps, c.c[1] - c.r - eps], [c.c[0] + c.r + eps, c.c[1] + c.r + eps])
        } else {
            let s = &self.segs[item as usize];
            let b = [s.a[0] + s.e[0], s.a[1] + s.e[1]];
            ([s.a[0].min(b[0]) - eps, s.a[1].min(b[1]) - eps], [s.a[0].max(b[0]) + eps, s.a[1].max(b[1]) + eps])
        }
    }

    /// Whether the primitive touches grid cell (ix, iy), with a small margin so that primitives
    /// lying exactly on a cell border are listed on both sides.
    fn item_touches_cell(&self, item: u32, ix: usize, iy: usize) -> bool {
        let eps = 1e-3;
        let x0 = self.origin[0] + ix as f32 * self.cell - eps;
        let y0 = self.origin[1] + iy as f32 * self.cell - eps;
        let (x1, y1) = (x0 + self.cell + 2.0 * eps, y0 + self.cell + 2.0 * eps);
        if item & CIRCLE_BIT != 0 {
            let c = &self.circles[(item & !CIRCLE_BIT) as usize];
            let dx = c.c[0] - c.c[0].clamp(x0, x1);
            let dy = c.c[1] - c.c[1].clamp(y0, y1);
            dx * dx + dy * dy <= c.r * c.r
        } else {
            // Slab test of the segment against the cell rectangle.
            let s = &self.segs[item as usize];
            let (mut t0, mut t1) = (0.0f32, 1.0f32);
            for k in 0..2 {
                let (lo, hi) = if k == 0 { (x0, x1) } else { (y0, y1) };
                if s.e[k].abs() < 1e-12 {
                    if s.a[k] < lo || s.a[k] > hi {
                        return false;
                    }
                } else {
                    let ta = (lo - s.a[k]) / s.e[k];
                    let tb = (hi - s.a[k]) / s.e[k];
                    t0 = t0.max(ta.min(tb));
                    t1 = t1.min(ta.max(tb));
                }
            }
            t0 <= t1
        }
    }

    pub(super) fn build_grid(&mut self) -> Result<()> {
        let all: Vec<u32> =
            (0..self.segs.len() as u32).chain((0..self.circles.len() as u32).map(|i| i | CIRCLE_BIT)).collect();
        let mut bbox_refs = 0u64;
        for &it in &all {
            let (lo, hi) = self.item_bbox(it);
            if let Some((x0, y0, x1, y1)) = self.cell_range(lo, hi) {
                bbox_refs += ((x1 - x0 + 1) * (y1 - y0 + 1)) as u64;
            }
        }
        if bbox_refs > MAX_GRID_REFS {
            return Err(SimError::GridTooLarge { what: "scene spatial index", cells: bbox_refs, limit: MAX_GRID_REFS });
        }
        let ncell = self.nx * self.ny;
        let mut counts = vec![0u32; ncell + 1];
        let mut pairs: Vec<(u32, u32)> = Vec::new();
        for &it in &all {
            let (lo, hi) = self.item_bbox(it);
            if let Some((x0, y0, x1, y1)) = self.cell_range(lo, hi) {
                for iy in y0..=y1 {
                    for ix in x0..=x1 {
                        if self.item_touches_cell(it, ix, iy) {
                            let c = (iy * self.nx + ix) as u32;
                            counts[c as usize] += 1;
                            pairs.push((c, it));
                        }
                    }
                }
            }
        }
        let mut starts = vec![0u32; ncell + 1];
        for c in 0..ncell {
            starts[c + 1] = starts[c] + counts[c];
        }
        let mut fill = starts.clone();
        let mut items = vec![0u32; pairs.len()];
        for (c, it) in pairs {
            items[fill[c as usize] as usize] = it;
            fill[c as usize] += 1;
        }
        self.starts = starts;
        self.items = items;
        Ok(())
    }

    /// Walks the grid cells along the ray `p + t·d` (t ≥ 0, up to `t_max`) in order, calling
    /// `visit(items, t_enter, t_exit)` for every non-empty cell until it returns `true`.
    /// `t` is in units of `d`, so with `d = forward + k·right` it is the camera-plane depth.
    #[inline(always)]
    pub(crate) fn traverse(
        &self,
        p: [f32; 2],
        d: [f32; 2],
        t_max: f32,
        mut visit: impl FnMut(&[u32], f32, f32) -> bool,
    ) {
        let (gw, gh) = (self.nx as f32 * self.cell, self.ny as f32 * self.cell);
        let (mut rx, mut ry) = (p[0] - self.origin[0], p[1] - self.origin[1]);
        let mut t0 = 0.0f32;
        if rx < 0.0 || ry < 0.0 || rx >= gw || ry >= gh {
            // Camera outside the grid: advance to where the ray enters it, if it does.
            let (mut lo, mut hi) = (0.0f32, t_max);
            for (o, dd, size) in [(rx, d[0], gw), (ry, d[1], gh)] {
                if dd.abs() < 1e-12 {
                    if o < 0.0 || o >= size {
                        return;
                    }
                } else {
                    let (ta, tb) = ((0.0 - o) / dd, (size - o) / dd);
                    lo = lo.max(ta.min(tb));
                    hi = hi.min(ta.max(tb));
                }
            }
            if lo > hi {
                return;
            }
            t0 = lo;
            rx = (rx + d[0] * lo).clamp(0.0, gw - 1e-3);
            ry = (ry + d[1] * lo).clamp(0.0, gh - 1e-3);
        }
        let mut ix = ((rx * self.inv_cell) as isize).clamp(0, self.nx as isize - 1);
        let mut iy = ((ry * self.inv_cell) as isize).clamp(0, self.ny as isize - 1);
        let (ox, oy) = (p[0] - self.origin[0], p[1] - self.origin[1]);
        let step_x: isize = if d[0] > 0.0 { 1 } else { -1 };
        let step_y: isize = if d[1] > 0.0 { 1 } else { -1 };
        let next_x = |ix: isize| {
            if d[0].abs() < 1e-12 {
                f32::INFINITY
            } else {
                let edge = (ix + (d[0] > 0.0) as isize) as f32 * self.cell;
                (edge - ox) / d[0]
            }
        };
        let next_y = |iy: isize| {
            if d[1].abs() < 1e-12 {
                f32::INFINITY
            } else {
                let edge = (iy + (d[1] > 0.0) as isize) as f32 * self.cell;
                (edge - oy) / d[1]
            }
        };
        let (mut tx, mut ty) = (next_x(ix), next_y(iy));
        let dtx = if d[0].abs() < 1e-12 { f32::INFINITY } else { self.cell / d[0].abs() };
        let dty = if d[1].abs() < 1e-12 { f32::INFINITY } else { self.cell / d[1].abs() };
        let mut t_enter = t0;
        loop {
            let t_exit = tx.min(ty);
            let c = iy as usize * self.nx + ix as usize;
            let (s, e) = (self.starts[c] as usize, self.starts[c + 1] as usize);
            if s < e && visit(&self.items[s..e], t_enter, t_exit) {
                return;
            }
            if t_exit >= t_max {
                return;
            }
            if tx < ty {
                ix += step_x;
                if ix < 0 || ix >= self.nx as isize {
                    return;
                }
                t_enter = tx;
                tx += dtx;
            } else {
                iy += step_y;
                if iy < 0 || iy >= self.ny as isize {
                    return;
                }
                t_enter = ty;
                ty += dty;
            }
        }
    }

    /// Ray–primitive intersection; `t` in units of `d`.
    #[inline(always)]
    pub(crate) fn intersect(&self, it: u32, p: [f32; 2], d: [f32; 2]) -> Option<RayHit> {
        const T_NEAR: f32 = 1e-3;
        if it & CIRCLE_BIT != 0 {
            let c = &self.circles[(it & !CIRCLE_BIT) as usize];
            let (ox, oy) = (p[0] - c.c[0], p[1] - c.c[1]);
            let a = d[0] * d[0] + d[1] * d[1];
            let b = ox * d[0] + oy * d[1];
            let cc = ox * ox + oy * oy - c.r * c.r;
            let disc = b * b - a * cc;
            if cc < 0.0 || disc < 0.0 {
                return None;
            }
            let t = (-b - disc.sqrt()) / a;
            (t > T_NEAR).then_some(RayHit { t, item: it, side: 0, u: 0.0 })
        } else {
            let s = &self.segs[it as usize];
            let denom = d[0] * s.e[1] - d[1] * s.e[0];
            if denom.abs() < 1e-9 {
                return None;
            }
            let (wx, wy) = (s.a[0] - p[0], s.a[1] - p[1]);
            let t = (wx * s.e[1] - wy * s.e[0]) / denom;
            let sp = (wx * d[1] - wy * d[0]) / denom;
            if t <= T_NEAR || !(0.0..=1.0).contains(&sp) {
                return None;
            }
            // The camera is on the left of a → b when cross(e, p - a) > 0.
            let left = s.e[0] * (-wy) - s.e[1] * (-wx) > 0.0;
            Some(RayHit { t, item: it, side: if left { 0 } else { 1 }, u: sp * s.len })
        }
    }
}
