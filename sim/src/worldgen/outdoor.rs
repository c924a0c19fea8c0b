//! City-district generator (CitySim-like): a grid of blocks separated by streets. Blocks hold
//! buildings (tall walls with facade patterns, one colour scheme per building), paved plazas
//! with fountains and benches, or parks. Streets get sidewalks, dashed centre lines, zebra
//! crossings at the junctions, lamp posts and parked cars. The district is closed by a tall
//! skyline wall so every ray ends on something.

use rand_chacha::ChaCha8Rng;

use super::palette::{HueWheel, hsv, pick, scale};
use super::{Builder, OutdoorGenConfig, snap};
use crate::rng::{chance, index, uniform};
use crate::world::{Lighting, Overhead, Pattern, SceneKind, World};

type Rect = [f64; 4];
/// A [start, end) interval in metres.
type Span = (f64, f64);

/// Alternating street / block extents along one axis: (street starts, block ranges, total).
fn axis(rng: &mut ChaCha8Rng, n: usize, cfg: &OutdoorGenConfig) -> (Vec<Span>, Vec<Span>, f64) {
    let mut streets = Vec::new();
    let mut blocks = Vec::new();
    let mut at = 0.0;
    for k in 0..=n {
        let sw = snap(uniform(rng, cfg.street_width_m[0], cfg.street_width_m[1]));
        streets.push((at, at + sw));
        at += sw;
        if k < n {
            let bw = snap(uniform(rng, cfg.block_size_m[0], cfg.block_size_m[1]));
            blocks.push((at, at + bw));
            at += bw;
        }
    }
    (streets, blocks, at)
}

/// One facade material in a randomly chosen style.
fn facade(b: &mut Builder, rng: &mut ChaCha8Rng, hue: f64) -> u32 {
    match index(rng, 5) {
        0 | 1 => {
            let base = hsv(hue, uniform(rng, 0.05, 0.35), uniform(rng, 0.6, 0.92));
            let glass = pick(rng, &[[40, 55, 75], [70, 95, 125], [55, 70, 70], [95, 120, 150]]);
            b.material(base, glass, Pattern::Windows, snap(uniform(rng, 2.5, 3.5)))
        }
        2 => {
            let brick = hsv(uniform(rng, 0.0, 0.08), uniform(rng, 0.45, 0.7), uniform(rng, 0.45, 0.7));
            b.material(brick, [196, 190, 180], Pattern::Bricks, 1.0)
        }
        3 => {
            let glass = hsv(uniform(rng, 0.5, 0.62), uniform(rng, 0.3, 0.5), uniform(rng, 0.45, 0.7));
            b.material(glass, [170, 176, 184], Pattern::Stripes, snap(uniform(rng, 1.0, 2.0)))
        }
        _ => {
            let base = hsv(hue, uniform(rng, 0.3, 0.55), uniform(rng, 0.65, 0.9));
            b.material(base, scale(base, 0.45), Pattern::Windows, snap(uniform(rng, 3.5, 4.5)))
        }
    }
}

/// Four walls around a footprint, counter-clockwise so the facade faces outwards (right side).
fn footprint(b: &mut Builder, r: Rect, h: f64, mat: u32) {
    let c = [[r[0], r[1]], [r[2], r[1]], [r[2], r[3]], [r[0], r[3]]];
    for k in 0..4 {
        b.wall(c[k], c[(k + 1) % 4], h, mat, mat);
    }
}

/// Splits [lo, hi) into `n` pieces with random proportions and optional alleys between them.
fn split(rng: &mut ChaCha8Rng, lo: f64, hi: f64, n: usize) -> Vec<(f64, f64)> {
    let mut cuts = vec![lo];
    for k in 1..n {
        let base = lo + (hi - lo) * k as f64 / n as f64;
        cuts.push(snap(base + uniform(rng, -2.0, 2.0)));
    }
    cuts.push(hi);
    let mut out = Vec::new();
    for k in 0..n {
        let (mut a, mut z) = (cuts[k], cuts[k + 1]);
        if k > 0 && chance(rng, 0.35) {
            a += 2.0; // half of a 4 m alley
        }
        if k + 1 < n && chance(rng, 0.35) {
            z -= 2.0;
        }
        if z - a >= 6.0 {
            out.push((a, z));
        }
    }
    out
}

pub(super) fn generate(rng: &mut ChaCha8Rng, seed: u64, cfg: &OutdoorGenConfig) -> World {
    let (nbx, nby) = (cfg.blocks[0] as usize, cfg.blocks[1] as usize);
    let (xstreets, xblocks, width) = axis(rng, nbx, cfg);
    let (ystreets, yblocks, depth) = axis(rng, nby, cfg);
    let horizon = [190, 206, 224];
    let mut b = Builder::new(
        SceneKind::Outdoor,
        seed,
        [width, depth],
        Overhead::Sky {
            zenith: [
                (60.0 + uniform(rng, 0.0, 30.0)) as u8,
                (110.0 + uniform(rng, 0.0, 30.0)) as u8,
                (190.0 + uniform(rng, 0.0, 30.0)) as u8,
            ],
            horizon,
        },
        Lighting {
            light_dir_deg: uniform(rng, 0.0, 360.0),
            ambient: 0.5,
            fog_color: [186, 198, 212],
            fog_distance_m: uniform(rng, 90.0, 130.0),
        },
    );
    let mut hues = HueWheel::new(rng);
    b.world.default_floor = b.material([80, 82, 86], [72, 74, 78], Pattern::Checker, 3.0);
    let asphalt = [80, 82, 86];
    let sidewalk = b.material([170, 168, 162], [134, 132, 128], Pattern::Tiles, 1.0);
    let dash_x = b.material([226, 226, 214], asphalt, Pattern::Stripes, 6.0);
    let dash_y = b.material([226, 226, 214], asphalt, Pattern::Bands, 6.0);
    let zebra_x = b.material([230, 230, 224], asphalt, Pattern::Bands, 1.0);
    let zebra_y = b.material([230, 230, 224], asphalt, Pattern::Stripes, 1.0);
    let lamp = b.material([52, 56, 60], [30, 30, 30], Pattern::Plain, 1.0);
    let skyline = b.material([120, 130, 146], [70, 82, 100], Pattern::Windows, 3.0);
    let wood = b.material([130, 92, 56], [100, 70, 40], Pattern::Stripes, 0.15);
    let green = b.material(hsv(0.29, 0.55, 0.42), hsv(0.27, 0.65, 0.3), Pattern::Checker, 0.4);
    let trunk = b.material([96, 70, 46], [80, 58, 38], Pattern::Bands, 0.5);

    let blocks: Vec<Rect> =
        yblocks.iter().flat_map(|&(y0, y1)| xblocks.iter().map(move |&(x0, x1)| [x0, y0, x1, y1])).collect();
    let forced_plaza = index(rng, blocks.len());
    let sw = cfg.sidewalk_m;
    for (k, r) in blocks.iter().enumerate() {
        b.region([r[0], r[1]], [r[2], r[3]], sidewalk, None);
        let inner = [r[0] + sw, r[1] + sw, r[2] - sw, r[3] - sw];
        if k == forced_plaza || chance(rng, cfg.plaza_probability) {
            plaza(&mut b, rng, inner, &mut hues, wood, green, lamp);
        } else if chance(rng, cfg.park_probability) {
            park(&mut b, rng, inner, green, trunk);
        } else {
            let (nx, ny) = (1 + index(rng, 3), 1 + index(rng, 2));
            for (x0, x1) in split(rng, inner[0], inner[2], nx) {
                for &(y0, y1) in &split(rng, inner[1], inner[3], ny) {
                    let h = snap(uniform(rng, cfg.building_height_m[0], cfg.building_height_m[1]));
                    let mat = facade(&mut b, rng, hues.next());
                    footprint(&mut b, [x0, y0, x1, y1], h, mat);
                }
            }
        }
        // Lamp posts along the kerb.
        for (ax, ay, bx, by) in [(r[0], r[1], r[2], r[1]), (r[0], r[3], r[2], r[3])] {
            let mut x = ax + 4.0;
            while x < bx - 3.0 {
                let y = if ay == r[1] { ay + 0.6 } else { by - 0.6 };
                b.cylinder([x, y], 0.12, 5.0, lamp);
                x += 18.0;
            }
        }
    }

    // Street markings and parked cars on every street segment between two junctions.
    let car_colours =
        [[180, 30, 30], [30, 60, 150], [230, 230, 230], [40, 40, 44], [200, 170, 40], [60, 120, 70], [150, 150, 156]];
    for &(sy0, sy1) in &ystreets {
        for &(x0, x1) in &xblocks {
            let yc = (sy0 + sy1) / 2.0;
            b.region([x0 + 4.0, yc - 0.25], [x1 - 4.0, yc + 0.25], dash_x, None);
            b.region([x0, sy0], [x0 + 3.0, sy1], zebra_x, None);
            b.region([x1 - 3.0, sy0], [x1, sy1], zebra_x, None);
            for kerb in [sy0, sy1] {
                if chance(rng, cfg.parked_car_probability) && sy1 - sy0 >= 10.0 {
                    let yc = if kerb == sy0 { sy0 + 1.25 } else { sy1 - 1.25 };
                    let mut x = x0 + 5.0 + uniform(rng, 0.0, 4.0);
                    while x + 2.2 < x1 - 4.0 {
                        let mat = b.material(pick(rng, &car_colours), [78, 96, 116], Pattern::Bands, 1.6);
                        b.cuboid([x + 2.2, yc], [2.2, 0.95], 0.0, 1.5, mat);
                        x += 4.4 + uniform(rng, 1.0, 8.0);
                    }
                }
            }
        }
    }
    for &(sx0, sx1) in &xstreets {
        for &(y0, y1) in &yblocks {
            let xc = (sx0 + sx1) / 2.0;
            b.region([xc - 0.25, y0 + 4.0], [xc + 0.25, y1 - 4.0], dash_y, None);
            b.region([sx0, y0], [sx1, y0 + 3.0], zebra_y, None);
            b.region([sx0, y1 - 3.0], [sx1, y1], zebra_y, None);
            for kerb in [sx0, sx1] {
                if chance(rng, cfg.parked_car_probability) && sx1 - sx0 >= 10.0 {
                    let xc = if kerb == sx0 { sx0 + 1.25 } else { sx1 - 1.25 };
                    let mut y = y0 + 5.0 + uniform(rng, 0.0, 4.0);
                    while y + 2.2 < y1 - 4.0 {
                        let mat = b.material(pick(rng, &car_colours), [78, 96, 116], Pattern::Bands, 1.6);
                        b.cuboid([xc, y + 2.2], [2.2, 0.95], std::f64::consts::FRAC_PI_2, 1.5, mat);
                        y += 4.4 + uniform(rng, 1.0, 8.0);
                    }
                }
            }
        }
    }

    // The skyline closes the district.
    footprint(&mut b, [0.0, 0.0, width, depth], 40.0, skyline);
    b.world
}

fn plaza(b: &mut Builder, rng: &mut ChaCha8Rng, r: Rect, hues: &mut HueWheel, wood: u32, green: u32, lamp: u32) {
    let hue = hues.next();
    let paving = b.material(hsv(hue, 0.15, 0.75), hsv(hue, 0.2, 0.6), Pattern::Checker, snap(uniform(rng, 1.0, 2.5)));
    b.region([r[0], r[1]], [r[2], r[3]], paving, None);
    let c = [(r[0] + r[2]) / 2.0, (r[1] + r[3]) / 2.0];
    let fr = uniform(rng, 2.0, 3.5);
    let stone = b.material(hsv(hue + 0.5, 0.15, 0.7), [90, 130, 170], Pattern::Bands, 1.2);
    b.cylinder(c, fr, 0.9, stone);
    let ring = fr + 5.0;
    let n = 6 + index(rng, 3);
    for k in 0..n {
        let a = k as f64 / n as f64 * std::f64::consts::TAU + 0.3;
        let p = [c[0] + ring * a.cos(), c[1] + ring * a.sin()];
        if p[0] > r[0] + 1.5 && p[0] < r[2] - 1.5 && p[1] > r[1] + 1.5 && p[1] < r[3] - 1.5 {
            if k % 2 == 0 {
                b.cylinder(p, 0.8, 0.8, green);
            } else {
                b.cuboid(p, [1.0, 0.3], a + std::f64::consts::FRAC_PI_2, 0.5, wood);
            }
        }
    }
    for (x, y) in
        [(r[0] + 2.0, r[1] + 2.0), (r[2] - 2.0, r[1] + 2.0), (r[0] + 2.0, r[3] - 2.0), (r[2] - 2.0, r[3] - 2.0)]
    {
        b.cylinder([x, y], 0.15, 5.0, lamp);
    }
}

fn park(b: &mut Builder, rng: &mut ChaCha8Rng, r: Rect, green: u32, trunk: u32) {
    let grass = b.material(hsv(0.27, 0.5, 0.5), hsv(0.25, 0.55, 0.44), Pattern::Checker, 2.0);
    b.region([r[0], r[1]], [r[2], r[3]], grass, None);
    let mut placed: Vec<[f64; 2]> = Vec::new();
    for _ in 0..40 {
        let p = [uniform(rng, r[0] + 2.0, r[2] - 2.0), uniform(rng, r[1] + 2.0, r[3] - 2.0)];
        if placed.iter().any(|q| crate::geometry::dist(*q, p) < 5.0) {
            continue;
        }
        placed.push(p);
        if chance(rng, 0.6) {
            b.cylinder(p, 0.3, 4.0, trunk);
        } else {
            b.cylinder(p, uniform(rng, 0.7, 1.2), 1.2, green);
        }
    }
}
