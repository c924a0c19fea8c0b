//! Furnishing pass of the office generator: open door leaves, furniture against room walls and
//! pillars in halls. Furniture breaks up the long flat walls (more visual identity per room) and
//! gives the expert something to plan around, while keep-out zones in front of every door keep
//! rooms reachable.

use rand_chacha::ChaCha8Rng;

use super::indoor_plan::{Door, N, PlanView, RES, S, W};
use super::palette::{hsv, pick};
use super::{Builder, IndoorGenConfig};
use crate::rng::{index, uniform};

type Rect = [f64; 4];

fn overlaps(a: &Rect, b: &Rect) -> bool {
    a[0] < b[2] && b[0] < a[2] && a[1] < b[3] && b[1] < a[3]
}

/// The door gap in metres: (wall coordinate, gap start, gap end, inward direction sign, axis).
/// For S/N doors the wall is horizontal (constant y); for W/E vertical (constant x).
fn gap(rect: &Rect, d: &Door) -> (f64, f64, f64, f64, bool) {
    let (s, e) = (d.start as f64 * RES, (d.start + d.len) as f64 * RES);
    match d.side {
        S => (rect[1], rect[0] + s, rect[0] + e, 1.0, true),
        N => (rect[3], rect[0] + s, rect[0] + e, -1.0, true),
        W => (rect[0], rect[1] + s, rect[1] + e, 1.0, false),
        _ => (rect[2], rect[1] + s, rect[1] + e, -1.0, false),
    }
}

pub(super) fn furnish(
    rng: &mut ChaCha8Rng,
    view: &PlanView,
    doors: &[Door],
    b: &mut Builder,
    cfg: &IndoorGenConfig,
    wood: u32,
    wall_h: f64,
) {
    // Keep-out zones reach 2.2 m into both sides of every opening.
    let mut keep_out: Vec<Rect> = Vec::new();
    for d in doors {
        let (w, g0, g1, inward, horizontal) = gap(&view.rects[d.space as usize], d);
        let (lo, hi) = (w - 2.2, w + 2.2);
        keep_out.push(if horizontal { [g0 - 0.7, lo, g1 + 0.7, hi] } else { [lo, g0 - 0.7, hi, g1 + 0.7] });
        if view.is_room[d.space as usize] {
            // An open door leaf hinged at the gap start, swung 90 degrees into the room.
            let leaf = (g1 - g0).min(1.6) * 0.55;
            let (a, c) =
                if horizontal { ([g0, w], [g0, w + inward * leaf]) } else { ([w, g0], [w + inward * leaf, g0]) };
            b.wall(a, c, (wall_h - 0.5).max(1.0), wood, wood);
        }
    }

    let greys = [[200, 200, 196], [170, 172, 176], [225, 222, 214], [120, 124, 130]];
    let cabinet = b.material(pick(rng, &greys), [90, 90, 90], crate::world::Pattern::Bands, 0.6);
    let plant = b.material(hsv(0.3, 0.6, 0.45), hsv(0.28, 0.7, 0.3), crate::world::Pattern::Stripes, 0.15);
    let concrete = b.material([176, 172, 166], [150, 146, 140], crate::world::Pattern::Plain, 1.0);

    for (id, rect) in view.rects.iter().enumerate() {
        if view.is_hall[id] {
            let sp = uniform(rng, 5.0, 7.0);
            let mut y = rect[1] + sp / 2.0 + 0.5;
            while y < rect[3] - 1.5 {
                let mut x = rect[0] + sp / 2.0 + 0.5;
                while x < rect[2] - 1.5 {
                    let fp = [x - 0.8, y - 0.8, x + 0.8, y + 0.8];
                    if !keep_out.iter().any(|k| overlaps(k, &fp)) {
                        b.cylinder([x, y], 0.3, wall_h, concrete);
                    }
                    x += sp;
                }
                y += sp;
            }
            continue;
        }
        if !view.is_room[id] {
            continue;
        }
        let shelf = b.material(hsv(uniform(rng, 0.0, 1.0), 0.35, 0.6), [70, 60, 50], crate::world::Pattern::Bands, 0.4);
        let n = index(rng, cfg.max_furniture_per_room as usize + 1);
        let mut placed: Vec<Rect> = Vec::new();
        for _ in 0..n {
            for _attempt in 0..12 {
                let kind = index(rng, 4);
                if kind == 3 {
                    // A plant in a corner.
                    let cx = if index(rng, 2) == 0 { rect[0] + 0.4 } else { rect[2] - 0.4 };
                    let cy = if index(rng, 2) == 0 { rect[1] + 0.4 } else { rect[3] - 0.4 };
                    let fp = [cx - 0.35, cy - 0.35, cx + 0.35, cy + 0.35];
                    if keep_out.iter().chain(&placed).any(|k| overlaps(k, &fp)) {
                        continue;
                    }
                    b.cylinder([cx, cy], 0.3, 1.2, plant);
                    placed.push(fp);
                    break;
                }
                let (len, dep, h, mat) = match kind {
                    0 => (1.6, 0.8, 0.75, wood),
                    1 => (1.0, 0.5, 1.9, cabinet),
                    _ => (1.8, 0.4, 2.0, shelf),
                };
                let side = index(rng, 4);
                let horizontal = side == S || side == N;
                let span = if horizontal { (rect[0], rect[2]) } else { (rect[1], rect[3]) };
                if span.1 - span.0 < len + 0.4 {
                    continue;
                }
                let along = uniform(rng, span.0 + 0.1 + len / 2.0, span.1 - 0.1 - len / 2.0);
                let (center, half) = match side {
                    S => ([along, rect[1] + 0.05 + dep / 2.0], [len / 2.0, dep / 2.0]),
                    N => ([along, rect[3] - 0.05 - dep / 2.0], [len / 2.0, dep / 2.0]),
                    W => ([rect[0] + 0.05 + dep / 2.0, along], [dep / 2.0, len / 2.0]),
                    _ => ([rect[2] - 0.05 - dep / 2.0, along], [dep / 2.0, len / 2.0]),
                };
                let fp = [center[0] - half[0], center[1] - half[1], center[0] + half[0], center[1] + half[1]];
                if keep_out.iter().chain(&placed).any(|k| overlaps(k, &fp)) {
                    continue;
                }
                b.cuboid(center, half, 0.0, h, mat);
                placed.push(fp);
                break;
            }
        }
    }
}
