//! Office-floor generator (Stanford 2D-3D-S-like). The floor is laid out on a 0.5 m raster:
//! corridors cross the floor, the blocks between them hold rows of offices (each with a door onto
//! a corridor) or open halls with pillars. Walls are then extracted from the raster as boundaries
//! between different spaces, so every wall exists exactly once and knows which space sees which
//! face: rooms show their own colour inside, corridors show a per-block-side colour, which is
//! what makes different stretches of corridor look different.

use rand_chacha::ChaCha8Rng;

use super::indoor_plan::{E, Kind, N, OUT, Plan, S, Space, W, cells, extract_walls, m, place_doors, plan_view};
use super::palette::{HueWheel, hsv, pick};
use super::{Builder, IndoorGenConfig, snap};
use crate::rng::{chance, uniform};
use crate::world::{Lighting, Overhead, Pattern, SceneKind, World};

/// Splits [0, total) into consecutive widths drawn from `range`, merging a short remainder.
fn partition(rng: &mut ChaCha8Rng, total: usize, range: [f64; 2]) -> Vec<usize> {
    let (lo, hi) = (cells(range[0]).max(2), cells(range[1]).max(2));
    let mut out = Vec::new();
    let mut left = total;
    while left > 0 {
        let w = cells(snap(uniform(rng, m(lo), m(hi)))).clamp(lo, hi.max(lo));
        if left < w + lo {
            out.push(left);
            break;
        }
        out.push(w);
        left -= w;
    }
    out
}

/// Corridor bands along one axis: (start, end) in cells.
fn corridor_bands(rng: &mut ChaCha8Rng, total_m: f64, spacing_m: f64, width: [f64; 2]) -> Vec<(usize, usize)> {
    let n = ((total_m / spacing_m).round() as usize).max(1);
    (0..n)
        .map(|k| {
            let centre = total_m * (k as f64 + 1.0) / (n as f64 + 1.0) + uniform(rng, -2.5, 2.5);
            let w = snap(uniform(rng, width[0], width[1]));
            let a = cells(snap(centre - w / 2.0));
            (a, a + cells(w))
        })
        .collect()
}

/// Intervals between bands (the block extents).
fn gaps(bands: &[(usize, usize)], total: usize) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut at = 0;
    for &(a, b) in bands {
        out.push((at, a));
        at = b;
    }
    out.push((at, total));
    out
}

pub(super) fn generate(rng: &mut ChaCha8Rng, seed: u64, cfg: &IndoorGenConfig) -> World {
    let width = snap(uniform(rng, cfg.width_m[0], cfg.width_m[1]));
    let depth = snap(uniform(rng, cfg.depth_m[0], cfg.depth_m[1]));
    let h = cfg.wall_height_m;
    let mut hues = HueWheel::new(rng);
    let mut b = Builder::new(
        SceneKind::Indoor,
        seed,
        [width, depth],
        Overhead::Ceiling { height_m: h, material: 0 },
        Lighting {
            light_dir_deg: uniform(rng, 0.0, 360.0),
            ambient: 0.5,
            fog_color: [34, 32, 30],
            fog_distance_m: uniform(rng, 16.0, 22.0),
        },
    );
    let ceiling = b.material([214, 214, 208], [244, 244, 232], Pattern::Checker, 1.2);
    let exterior = b.material([120, 120, 120], [90, 90, 90], Pattern::Plain, 1.0);
    let corridor_end = b.material([196, 190, 176], [150, 140, 120], Pattern::Panels, 1.5);
    let wood = b.material([128, 86, 50], [110, 72, 40], Pattern::Stripes, 0.08);
    b.world.default_floor = b.material([150, 150, 146], [120, 120, 116], Pattern::Tiles, 0.6);

    let (nx, ny) = (cells(width), cells(depth));
    let mut plan = Plan {
        nx,
        ny,
        labels: vec![OUT; nx * ny],
        open_h: vec![false; (ny + 1) * nx],
        open_v: vec![false; ny * (nx + 1)],
        spaces: Vec::new(),
        block_sides: Vec::new(),
        corridor_end,
        exterior,
    };

    // Corridors, each with its own floor tone.
    let vbands = corridor_bands(rng, width, 30.0, cfg.corridor_width_m);
    let hbands = corridor_bands(rng, depth, 24.0, cfg.corridor_width_m);
    let mut corridor_rects = Vec::new();
    for (k, &(a, c)) in vbands.iter().enumerate() {
        corridor_rects.push(([a, 0, c, ny], k));
    }
    for (k, &(a, c)) in hbands.iter().enumerate() {
        corridor_rects.push(([0, a, nx, c], vbands.len() + k));
    }
    for (rect, _) in &corridor_rects {
        let hue = hues.next();
        let floor = b.material(
            hsv(hue, 0.12, 0.62),
            hsv(hue, 0.15, 0.42),
            Pattern::Tiles,
            snap(uniform(rng, 0.5, 1.0)).max(0.5),
        );
        b.region([m(rect[0]), m(rect[1])], [m(rect[2]), m(rect[3])], floor, Some(ceiling));
        plan.spaces.push(Space {
            kind: Kind::Corridor,
            cells: *rect,
            block: 0,
            inner: corridor_end,
            door_side: S,
            connected: true,
        });
        let id = (plan.spaces.len() - 1) as u16;
        plan.fill(id);
    }

    // Blocks between the corridors.
    let xs = gaps(&vbands, nx);
    let ys = gaps(&hbands, ny);
    let room_ceiling = b.material([226, 224, 218], [186, 184, 178], Pattern::Tiles, 0.6);
    let mut halls = Vec::new();
    for (by, &(j0, j1)) in ys.iter().enumerate() {
        for (bx, &(i0, i1)) in xs.iter().enumerate() {
            if i1 <= i0 + 1 || j1 <= j0 + 1 {
                continue;
            }
            let block = plan.block_sides.len();
            let mut sides = [0u32; 4];
            for s in &mut sides {
                let hue = hues.next();
                let pattern =
                    pick(rng, &[Pattern::Panels, Pattern::Panels, Pattern::Stripes, Pattern::Bricks, Pattern::Bands]);
                let base = hsv(hue, uniform(rng, 0.2, 0.45), uniform(rng, 0.7, 0.9));
                let accent = hsv(hue + 0.05, uniform(rng, 0.35, 0.6), uniform(rng, 0.4, 0.6));
                *s = b.material(base, accent, pattern, snap(uniform(rng, 0.5, 2.5)).max(0.5));
            }
            plan.block_sides.push(sides);
            let has = [by > 0, by + 1 < ys.len(), bx > 0, bx + 1 < xs.len()];
            let (bw, bh) = (i1 - i0, j1 - j0);
            let min_room = cells(cfg.room_width_m[0]);
            if chance(rng, cfg.hall_probability) || bw.min(bh) < min_room {
                let inner = b.material(hsv(hues.next(), 0.1, 0.82), [90, 90, 96], Pattern::Bricks, 1.2);
                let floor = b.material([210, 208, 200], [60, 60, 64], Pattern::Checker, 1.0);
                b.region([m(i0), m(j0)], [m(i1), m(j1)], floor, None);
                plan.spaces.push(Space {
                    kind: Kind::Hall,
                    cells: [i0, j0, i1, j1],
                    block,
                    inner,
                    door_side: S,
                    connected: false,
                });
                let id = (plan.spaces.len() - 1) as u16;
                plan.fill(id);
                halls.push(id);
                continue;
            }
            let along_x = if has[S] || has[N] { bw >= bh || !(has[W] || has[E]) } else { false };
            let (door_lo, door_hi) = if along_x { (S, N) } else { (W, E) };
            let (len, dep) = if along_x { (bw, bh) } else { (bh, bw) };
            let avail = [has[door_lo], has[door_hi]];
            // Rows of rooms: two back to back when both long sides face corridors.
            let rows: Vec<(usize, usize, usize)> = if avail[0] && avail[1] && m(dep) >= 9.0 {
                let mid = cells(snap(m(dep) / 2.0 + uniform(rng, -1.0, 1.0)));
                vec![(0, mid, door_lo), (mid, dep, door_hi)]
            } else {
                let side = if avail[0] && (!avail[1] || chance(rng, 0.5)) { door_lo } else { door_hi };
                vec![(0, dep, side)]
            };
            for (d0, d1, door_side) in rows {
                let mut at = 0;
                for wdt in partition(rng, len, cfg.room_width_m) {
                    let rect = if along_x {
                        [i0 + at, j0 + d0, i0 + at + wdt, j0 + d1]
                    } else {
                        [i0 + d0, j0 + at, i0 + d1, j0 + at + wdt]
                    };
                    at += wdt;
                    let hue = hues.next();
                    let pattern = pick(rng, &[Pattern::Plain, Pattern::Panels, Pattern::Stripes, Pattern::Plain]);
                    let inner = b.material(
                        hsv(hue, uniform(rng, 0.15, 0.5), uniform(rng, 0.72, 0.92)),
                        hsv(hue, uniform(rng, 0.3, 0.6), uniform(rng, 0.45, 0.65)),
                        pattern,
                        snap(uniform(rng, 0.5, 2.0)).max(0.5),
                    );
                    let carpet_hue = hues.next();
                    let floor = b.material(
                        hsv(carpet_hue, uniform(rng, 0.25, 0.5), uniform(rng, 0.35, 0.6)),
                        hsv(carpet_hue, 0.4, 0.3),
                        pick(rng, &[Pattern::Plain, Pattern::Checker, Pattern::Tiles]),
                        0.5,
                    );
                    b.region([m(rect[0]), m(rect[1])], [m(rect[2]), m(rect[3])], floor, Some(room_ceiling));
                    plan.spaces.push(Space {
                        kind: Kind::Room,
                        cells: rect,
                        block,
                        inner,
                        door_side,
                        connected: false,
                    });
                    let id = (plan.spaces.len() - 1) as u16;
                    plan.fill(id);
                }
            }
        }
    }

    let doors = place_doors(rng, &mut plan, cells(cfg.door_width_m).max(2), &halls);
    extract_walls(&plan, &mut b, h);
    super::indoor_furnish::furnish(rng, &plan_view(&plan), &doors, &mut b, cfg, wood, h);
    b.world
}
