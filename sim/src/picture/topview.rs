//! The top view: floor regions (lightened), solid areas (building interiors, sealed spaces) in
//! grey, walls, obstacles (adaptation obstacles highlighted), a 10 m grid and scale bar, the route,
//! topological-map nodes, the driven trajectory, collisions and start / goal markers.

use std::collections::VecDeque;

use super::Canvas;
use super::style::*;
use crate::geometry::{Point, dist_point_segment};
use crate::scene::Scene;
use crate::world::{Obstacle, World};

/// Maps world metres to canvas pixels (north up).
#[derive(Clone, Copy, Debug)]
pub(crate) struct View {
    pub origin: [f64; 2],
    pub min: Point,
    pub max: Point,
    pub scale: f64,
}

impl View {
    pub fn px(&self, p: Point) -> [f64; 2] {
        [self.origin[0] + (p[0] - self.min[0]) * self.scale, self.origin[1] + (self.max[1] - p[1]) * self.scale]
    }

    pub fn size_px(&self) -> (usize, usize) {
        (
            ((self.max[0] - self.min[0]) * self.scale).ceil() as usize,
            ((self.max[1] - self.min[1]) * self.scale).ceil() as usize,
        )
    }
}

/// What to overlay on the map.
pub(crate) struct Overlay<'a> {
    pub route: Option<&'a [Point]>,
    pub nodes: &'a [Point],
    pub labelled_nodes: &'a [(usize, Point)],
    pub trajectory: Option<&'a [Point]>,
    /// Colour of `trajectory` (`DRIVEN` in the task picture; reports colour by outcome).
    pub trajectory_color: [u8; 3],
    pub collisions: &'a [Point],
    pub start: Option<Point>,
    pub goal: Option<(Point, f64)>,
}

fn lighten(c: [u8; 3], k: f64) -> [u8; 3] {
    c.map(|v| (v as f64 * (1.0 - k) + 255.0 * k).round() as u8)
}

/// Draws the world and the overlay into `canvas` inside `view`.
pub(crate) fn draw(canvas: &mut Canvas, world: &World, scene: &Scene, view: &View, ov: &Overlay<'_>) {
    let (w, h) = view.size_px();
    let (ox, oy) = (view.origin[0] as usize, view.origin[1] as usize);
    let wall_px = (0.12 * view.scale).clamp(1.5, 4.0);

    // Walls as a barrier raster, then flood from the start: what it cannot reach is solid.
    let mut barrier = vec![false; w * h];
    for wall in &world.walls {
        let (a, b) = (view.px(wall.a), view.px(wall.b));
        let (a, b) = ([a[0] - ox as f64, a[1] - oy as f64], [b[0] - ox as f64, b[1] - oy as f64]);
        let r = wall_px / 2.0 + 0.75;
        let (x0, x1) = ((a[0].min(b[0]) - r).floor().max(0.0) as usize, ((a[0].max(b[0]) + r).ceil() as usize).min(w));
        let (y0, y1) = ((a[1].min(b[1]) - r).floor().max(0.0) as usize, ((a[1].max(b[1]) + r).ceil() as usize).min(h));
        for y in y0..y1 {
            for x in x0..x1 {
                if dist_point_segment([x as f64 + 0.5, y as f64 + 0.5], a, b) <= r {
                    barrier[y * w + x] = true;
                }
            }
        }
    }
    let mut reached = vec![ov.start.is_none(); w * h];
    if let Some(s) = ov.start {
        let p = view.px(s);
        let (sx, sy) = ((p[0] - ox as f64) as usize, (p[1] - oy as f64) as usize);
        let mut q = VecDeque::new();
        if sx < w && sy < h {
            reached[sy * w + sx] = true;
            q.push_back(sy * w + sx);
        }
        while let Some(k) = q.pop_front() {
            let (x, y) = (k % w, k / w);
            for (nx, ny) in [(x.wrapping_sub(1), y), (x + 1, y), (x, y.wrapping_sub(1)), (x, y + 1)] {
                if nx < w && ny < h && !barrier[ny * w + nx] && !reached[ny * w + nx] {
                    reached[ny * w + nx] = true;
                    q.push_back(ny * w + nx);
                }
            }
        }
    }
    for y in 0..h {
        for x in 0..w {
            let wx = view.min[0] + (x as f64 + 0.5) / view.scale;
            let wy = view.max[1] - (y as f64 + 0.5) / view.scale;
            let c = if reached[y * w + x] || barrier[y * w + x] {
                let m = &scene.mats[scene.regions.floor[scene.regions.index(wx as f32, wy as f32)] as usize];
                lighten([m.base[0] as u8, m.base[1] as u8, m.base[2] as u8], 0.55)
            } else {
                SOLID
            };
            let i = ((oy + y) * canvas.width + ox + x) * 3;
            if i + 3 <= canvas.data.len() {
                canvas.data[i..i + 3].copy_from_slice(&c);
            }
        }
    }

    // 10 m grid.
    let step = 10.0;
    let mut gx = (view.min[0] / step).ceil() * step;
    while gx <= view.max[0] {
        canvas.line(view.px([gx, view.min[1]]), view.px([gx, view.max[1]]), 1.0, GRID, 0.35);
        gx += step;
    }
    let mut gy = (view.min[1] / step).ceil() * step;
    while gy <= view.max[1] {
        canvas.line(view.px([view.min[0], gy]), view.px([view.max[0], gy]), 1.0, GRID, 0.35);
        gy += step;
    }

    for wall in &world.walls {
        canvas.line(view.px(wall.a), view.px(wall.b), wall_px, WALL, 1.0);
    }
    for o in &world.obstacles {
        let (fill, edge) = if o.is_added() {
            (ADDED, [90, 20, 0])
        } else {
            let m = match o {
                Obstacle::Box { material, .. } | Obstacle::Cylinder { material, .. } => {
                    &world.materials[*material as usize]
                }
            };
            (m.base.map(|c| (c as f64 * 0.8) as u8), WALL)
        };
        match o {
            Obstacle::Box { .. } => {
                if let Some(c) = o.box_corners() {
                    let pts: Vec<[f64; 2]> = c.iter().map(|p| view.px(*p)).collect();
                    canvas.convex(&pts, fill, 1.0);
                    for k in 0..4 {
                        canvas.line(pts[k], pts[(k + 1) % 4], 1.2, edge, 1.0);
                    }
                }
            }
            Obstacle::Cylinder { center, radius_m, .. } => {
                let r = (radius_m * view.scale).max(1.5);
                canvas.disc(view.px(*center), r, fill, 1.0);
                canvas.ring(view.px(*center), r, 1.0, edge, 0.8);
            }
        }
    }

    let line_px = (0.25 * view.scale).clamp(2.0, 4.0);
    if let Some(route) = ov.route {
        polyline(canvas, view, route, line_px + 1.5, ROUTE, 0.55);
    }
    for &n in ov.nodes {
        canvas.disc(view.px(n), line_px * 0.8, [255, 255, 255], 1.0);
        canvas.ring(view.px(n), line_px * 0.8, 1.0, ROUTE, 1.0);
    }
    if let Some(t) = ov.trajectory {
        polyline(canvas, view, t, line_px * 0.7, ov.trajectory_color, 0.95);
    }
    for &c in ov.collisions {
        let p = view.px(c);
        let r = 5.0;
        canvas.line([p[0] - r, p[1] - r], [p[0] + r, p[1] + r], 2.5, COLLISION, 1.0);
        canvas.line([p[0] - r, p[1] + r], [p[0] + r, p[1] - r], 2.5, COLLISION, 1.0);
    }
    for (k, &(idx, p)) in ov.labelled_nodes.iter().enumerate() {
        let q = view.px(p);
        let text = format!("{}", k + 1);
        let _ = idx;
        let tw = Canvas::text_width(&text, 2) as f64;
        canvas.disc(q, 9.0 + tw / 4.0, LABEL_BG, 0.95);
        canvas.ring(q, 9.0 + tw / 4.0, 1.5, [255, 255, 255], 1.0);
        canvas.text((q[0] - tw / 2.0 + 1.0) as i64, (q[1] - 7.0) as i64, &text, 2, [255, 255, 255]);
    }
    if let Some((g, radius)) = ov.goal {
        let p = view.px(g);
        canvas.ring(p, (radius * view.scale).max(6.0), 2.0, GOAL, 0.9);
        marker(canvas, p, "G", GOAL);
    }
    if let Some(s) = ov.start {
        marker(canvas, view.px(s), "S", START);
    }
}

fn polyline(canvas: &mut Canvas, view: &View, pts: &[Point], width: f64, c: [u8; 3], a: f64) {
    for w in pts.windows(2) {
        canvas.line(view.px(w[0]), view.px(w[1]), width, c, a);
    }
}

fn marker(canvas: &mut Canvas, p: [f64; 2], text: &str, c: [u8; 3]) {
    canvas.disc(p, 11.0, c, 1.0);
    canvas.ring(p, 11.0, 2.0, [255, 255, 255], 1.0);
    canvas.text((p[0] - 5.0) as i64, (p[1] - 7.0) as i64, text, 2, [255, 255, 255]);
}

/// A scale bar of `len_m` metres with its label, bottom-left at (x, y).
pub(crate) fn scale_bar(canvas: &mut Canvas, x: f64, y: f64, view: &View, len_m: f64) {
    let l = len_m * view.scale;
    canvas.fill_rect(x as i64 - 4, y as i64 - 26, (x + l) as i64 + 56, y as i64 + 6, [255, 255, 255], 0.85);
    canvas.line([x, y], [x + l, y], 3.0, [20, 20, 20], 1.0);
    for t in [x, x + l / 2.0, x + l] {
        canvas.line([t, y - 6.0], [t, y], 2.0, [20, 20, 20], 1.0);
    }
    canvas.text((x + l + 8.0) as i64, (y - 12.0) as i64, &format!("{} M", len_m), 2, [20, 20, 20]);
    canvas.text(x as i64, (y - 22.0) as i64, "GRID 10 M", 1, [60, 60, 60]);
}
