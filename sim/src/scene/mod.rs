//! A [`World`] compiled for fast queries: flat primitive arrays in `f32`, a uniform grid over
//! them (cells list the primitives that touch them, CSR layout), a rasterised floor-region map
//! and pre-shaded materials. The renderer walks the grid with a DDA per image column, the robot
//! asks for clearance around its disc, and the planner rasterises the primitives — all from the
//! same structure, so what is drawn is exactly what is hit.

mod grid;
mod regions;

pub(crate) use grid::RayHit;
pub(crate) use regions::RegionMap;
use regions::build_regions;

use crate::error::Result;
use crate::geometry::Point;
use crate::world::{Obstacle, Overhead, Pattern, SceneKind, World};

/// Marks a grid item as a cylinder (the low bits index `circles`); otherwise it indexes `segs`.
pub(crate) const CIRCLE_BIT: u32 = 1 << 31;

/// A wall face (also used for box sides).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Seg {
    pub a: [f32; 2],
    /// b - a.
    pub e: [f32; 2],
    pub len: f32,
    pub height: f32,
    /// Material seen from the left / right of a → b.
    pub mat: [u16; 2],
    /// Orientation shading of the left / right face.
    pub shade: [f32; 2],
}

/// A cylinder.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Circle {
    pub c: [f32; 2],
    pub r: f32,
    pub height: f32,
    pub mat: u16,
}

/// Light on floors and ceilings relative to a wall face that faces the light.
const FLOOR_LIGHT: f32 = 0.92;
const CEILING_LIGHT: f32 = 0.85;

/// A material ready for shading: float colours for walls (shaded per column) and pre-lit
/// integer colours (base, accent, dark) for floors and ceilings (shaded per pixel).
#[derive(Clone, Copy, Debug)]
pub(crate) struct ShadeMat {
    pub base: [f32; 3],
    pub accent: [f32; 3],
    pub pattern: Pattern,
    pub inv_scale: f32,
    /// Base, accent, dark base and the pattern's mean colour, lit for floors / ceilings.
    pub floor_lit: [[u32; 3]; 4],
    pub ceil_lit: [[u32; 3]; 4],
    /// Mean colour of the pattern, drawn where its features would be smaller than a pixel.
    pub mean: [f32; 3],
    /// Pixel footprint (in pattern periods) above which the pattern would alias on walls.
    pub lod: f32,
}

fn lit(c: [f32; 3], k: f32) -> [u32; 3] {
    c.map(|v| (v * k + 0.5).min(255.0) as u32)
}

/// The compiled world. Build once per world with [`Scene::compile`]; it is immutable and can be
/// shared by reference between renderers, robots and planners.
#[derive(Clone, Debug)]
pub struct Scene {
    pub(crate) kind: SceneKind,
    pub(crate) bounds_min: Point,
    pub(crate) bounds_max: Point,
    pub(crate) segs: Vec<Seg>,
    pub(crate) circles: Vec<Circle>,
    origin: [f32; 2],
    cell: f32,
    inv_cell: f32,
    nx: usize,
    ny: usize,
    starts: Vec<u32>,
    items: Vec<u32>,
    pub(crate) regions: RegionMap,
    pub(crate) mats: Vec<ShadeMat>,
    /// Ceiling height (indoor) or `None` (sky).
    pub(crate) ceiling_h: Option<f32>,
    pub(crate) sky: [[f32; 3]; 2],
    pub(crate) fog: [f32; 3],
    pub(crate) fog_distance: f32,
    pub(crate) ambient: f32,
    /// Unit vector towards the light (horizontal).
    pub(crate) light: [f32; 2],
    /// Box obstacle corners (counter-clockwise), for inside tests.
    boxes: Vec<[Point; 4]>,
}

fn rgb(c: [u8; 3]) -> [f32; 3] {
    [c[0] as f32, c[1] as f32, c[2] as f32]
}

impl Scene {
    /// Validates and compiles a world. Fails with [`crate::SimError::GridTooLarge`] when the geometry
    /// would need an unreasonable index (e.g. a hostile file with thousands of world-spanning walls).
    pub fn compile(world: &World) -> Result<Scene> {
        world.validate()?;
        let light_rad = world.lighting.light_dir_deg.to_radians();
        let light = [light_rad.cos() as f32, light_rad.sin() as f32];
        let ambient = world.lighting.ambient as f32;
        let shade_of = |nx: f32, ny: f32| ambient + (1.0 - ambient) * (0.5 + 0.5 * (nx * light[0] + ny * light[1]));
        let ceiling_h = match world.overhead {
            Overhead::Ceiling { height_m, .. } => Some(height_m as f32),
            Overhead::Sky { .. } => None,
        };
        let clip_h = |h: f64| ceiling_h.map_or(h as f32, |c| (h as f32).min(c));

        let mut segs = Vec::with_capacity(world.walls.len() + 4 * world.obstacles.len());
        let mut push_seg = |a: Point, b: Point, height: f32, left: u32, right: u32| {
            let e = [(b[0] - a[0]) as f32, (b[1] - a[1]) as f32];
            let len = (e[0] * e[0] + e[1] * e[1]).sqrt();
            // Left normal of a → b is (-e.y, e.x).
            let (nx, ny) = (-e[1] / len, e[0] / len);
            segs.push(Seg {
                a: [a[0] as f32, a[1] as f32],
                e,
                len,
                height,
                mat: [left as u16, right as u16],
                shade: [shade_of(nx, ny), shade_of(-nx, -ny)],
            });
        };
        for w in &world.walls {
            push_seg(w.a, w.b, clip_h(w.height_m), w.left, w.right);
        }
        let mut circles = Vec::new();
        let boxes: Vec<[Point; 4]> = world.obstacles.iter().filter_map(|o| o.box_corners()).collect();
        for o in &world.obstacles {
            match o {
                Obstacle::Box { height_m, material, .. } => {
                    if let Some(c) = o.box_corners() {
                        // Corners are counter-clockwise, so the outside is on the right of each edge.
                        for k in 0..4 {
                            push_seg(c[k], c[(k + 1) % 4], clip_h(*height_m), *material, *material);
                        }
                    }
                }
                Obstacle::Cylinder { center, radius_m, height_m, material, .. } => circles.push(Circle {
                    c: [center[0] as f32, center[1] as f32],
                    r: *radius_m as f32,
                    height: clip_h(*height_m),
                    mat: *material as u16,
                }),
            }
        }

        let [w, h] = world.extent();
        // 2 m cells: fewer DDA steps down long streets, still only a few primitives per cell
        // (measured: 0.5 / 1 / 2 / 4 m give 5.8k / 7.2k / 8.3k / 8.4k outdoor frames/s).
        let cell = (w.max(h) / 512.0).max(2.0);
        let nx = ((w / cell).ceil() as usize).max(1);
        let ny = ((h / cell).ceil() as usize).max(1);
        let origin = [world.bounds_min[0] as f32, world.bounds_min[1] as f32];
        let mut scene = Scene {
            kind: world.kind,
            bounds_min: world.bounds_min,
            bounds_max: world.bounds_max,
            segs,
            circles,
            origin,
            cell: cell as f32,
            inv_cell: (1.0 / cell) as f32,
            nx,
            ny,
            starts: Vec::new(),
            items: Vec::new(),
            regions: build_regions(world)?,
            mats: world
                .materials
                .iter()
                .map(|m| {
                    let (b, a) = (rgb(m.base), rgb(m.accent));
                    let (coverage, lod) = crate::shade::pattern_lod(m.pattern);
                    let mean = [0, 1, 2].map(|k| b[k] * (1.0 - coverage) + a[k] * coverage);
                    ShadeMat {
                        base: b,
                        accent: a,
                        pattern: m.pattern,
                        inv_scale: (1.0 / m.scale_m) as f32,
                        floor_lit: [
                            lit(b, FLOOR_LIGHT),
                            lit(a, FLOOR_LIGHT),
                            lit(b, FLOOR_LIGHT * 0.55),
                            lit(mean, FLOOR_LIGHT),
                        ],
                        ceil_lit: [
                            lit(b, CEILING_LIGHT),
                            lit(a, CEILING_LIGHT),
                            lit(b, CEILING_LIGHT * 0.55),
                            lit(mean, CEILING_LIGHT),
                        ],
                        mean,
                        lod,
                    }
                })
                .collect(),
            ceiling_h,
            sky: match world.overhead {
                Overhead::Sky { zenith, horizon } => [rgb(zenith), rgb(horizon)],
                Overhead::Ceiling { .. } => [[0.0; 3]; 2],
            },
            fog: rgb(world.lighting.fog_color),
            fog_distance: world.lighting.fog_distance_m as f32,
            ambient,
            light,
            boxes,
        };
        scene.build_grid()?;
        Ok(scene)
    }

    /// Scene family of the world this was compiled from.
    pub fn kind(&self) -> SceneKind {
        self.kind
    }

    /// World bounds (min, max) in metres.
    pub fn bounds(&self) -> (Point, Point) {
        (self.bounds_min, self.bounds_max)
    }

    /// Whether `p` lies inside a box or cylinder obstacle (where `clearance` alone, which measures
    /// distance to surfaces, could look free).
    pub fn inside_obstacle(&self, p: Point) -> bool {
        let in_box = |c: &[Point; 4]| {
            (0..4).all(|k| {
                let (a, b) = (c[k], c[(k + 1) % 4]);
                (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]) >= 0.0
            })
        };
        self.boxes.iter().any(in_box)
            || self
                .circles
                .iter()
                .any(|c| ((p[0] as f32 - c.c[0]).powi(2) + (p[1] as f32 - c.c[1]).powi(2)) <= c.r * c.r)
    }

    /// Distance from `p` to the nearest surface, capped at `max` (negative inside a cylinder).
    /// This is what the robot's collision check and the expert's safety checks use.
    pub fn clearance(&self, p: Point, max: f64) -> f64 {
        let (px, py) = (p[0] as f32, p[1] as f32);
        let m = max as f32;
        let mut best = m;
        if let Some((x0, y0, x1, y1)) = self.cell_range([px - m, py - m], [px + m, py + m]) {
            for iy in y0..=y1 {
                for ix in x0..=x1 {
                    let c = iy * self.nx + ix;
                    for &it in &self.items[self.starts[c] as usize..self.starts[c + 1] as usize] {
                        best = best.min(self.item_distance(it, px, py));
                    }
                }
            }
        }
        best as f64
    }

    #[inline]
    fn item_distance(&self, it: u32, px: f32, py: f32) -> f32 {
        if it & CIRCLE_BIT != 0 {
            let c = &self.circles[(it & !CIRCLE_BIT) as usize];
            ((px - c.c[0]).powi(2) + (py - c.c[1]).powi(2)).sqrt() - c.r
        } else {
            let s = &self.segs[it as usize];
            let (wx, wy) = (px - s.a[0], py - s.a[1]);
            let t = ((wx * s.e[0] + wy * s.e[1]) / (s.len * s.len)).clamp(0.0, 1.0);
            ((wx - t * s.e[0]).powi(2) + (wy - t * s.e[1]).powi(2)).sqrt()
        }
    }

    /// Distance along a unit direction `angle` from `p` to the first surface (any height), up
    /// to `max`. A cheap range sensor for tests, diagnostics and simple controllers.
    pub fn raycast(&self, p: Point, angle: f64, max: f64) -> Option<f64> {
        let o = [p[0] as f32, p[1] as f32];
        let d = [angle.cos() as f32, angle.sin() as f32];
        let mut best = f32::INFINITY;
        self.traverse(o, d, max as f32, |items, _t0, t1| {
            for &it in items {
                if let Some(h) = self.intersect(it, o, d) {
                    best = best.min(h.t);
                }
            }
            best <= t1
        });
        (best <= max as f32).then_some(best as f64)
    }
}
