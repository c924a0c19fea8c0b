//! First-person RGB renderer: a 2.5-D column raycaster over the [`Scene`] grid.
//!
//! Per image column one ray is walked through the uniform grid (DDA); hits are processed front
//! to back, each wall drawing the rows it covers that nearer walls left open, so short obstacles
//! in front of tall walls come out right. Floor and ceiling are cast per pixel (their depth only
//! depends on the row, so depth and fog are per-row tables). Depth cues: exponential fog,
//! orientation shading of wall faces, patterned floors and a sky gradient.
//!
//! Output is RGB8, row-major HWC (`y * width * 3 + x * 3`), row 0 at the top — the layout the
//! dataset and policy crates expect. [`Renderer::render_into`] does not allocate.

use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError, check_range};
use crate::geometry::Pose2;
use crate::scene::{CIRCLE_BIT, RayHit, Scene};
use crate::shade::{palette, pattern_index, shade};
use crate::world::Pattern;

/// Camera intrinsics and placement. Defaults give the model's 96 × 96 input directly.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// Image width in pixels (default 96; 160 matches recorded datasets).
    pub width: u32,
    /// Image height in pixels (default 96; 120 for recorded datasets).
    pub height: u32,
    /// Horizontal field of view in degrees (default 90).
    pub hfov_deg: f64,
    /// Vertical field of view in degrees; `None` (default) means square pixels. Set it to 73.7
    /// with a 96 × 96 image to mimic a 4:3 frame squashed to 1:1 as the training pipeline does.
    pub vfov_deg: Option<f64>,
    /// Camera height above the floor in metres (default 0.5, a Jackal-class robot).
    pub height_m: f64,
    /// Farthest surface drawn in metres (default 250); beyond it is fog.
    pub max_distance_m: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig { width: 96, height: 96, hfov_deg: 90.0, vfov_deg: None, height_m: 0.5, max_distance_m: 250.0 }
    }
}

impl CameraConfig {
    /// Checks ranges; `prefix` is prepended to field names (e.g. `camera`).
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let f = |n: &str| format!("{prefix}.{n}");
        for (n, v) in [("width", self.width), ("height", self.height)] {
            if !(8..=4096).contains(&v) {
                return Err(SimError::config(f(n), format!("{v} px is outside 8..=4096")));
            }
        }
        check_range(&f("hfov_deg"), self.hfov_deg, 20.0, 170.0)?;
        if let Some(v) = self.vfov_deg {
            check_range(&f("vfov_deg"), v, 10.0, 170.0)?;
        }
        check_range(&f("height_m"), self.height_m, 0.05, 3.0)?;
        check_range(&f("max_distance_m"), self.max_distance_m, 1.0, 5000.0)
    }

    /// Bytes of one RGB8 frame.
    pub fn frame_len(&self) -> usize {
        self.width as usize * self.height as usize * 3
    }
}

/// Per-world tables that depend on fog and ceiling height; rebuilt when those change.
#[derive(Clone, Copy, Debug, PartialEq)]
struct TableKey {
    fog: [f32; 3],
    fog_distance: f32,
    ceiling_h: Option<f32>,
    sky: [[f32; 3]; 2],
}

/// Most hits kept per grid cell; more (pathological stacks of coincident walls) drops the farthest.
const MAX_CELL_HITS: usize = 16;

/// Per-row shading of a flat surface (floor or ceiling): depth, and fog in 8-bit fixed point so
/// that a pixel is `(colour * vis + fog_term) >> 8` — no float conversions in the inner loop.
#[derive(Clone, Debug, Default)]
struct FlatRows {
    depth: Vec<f32>,
    /// Extent of one pixel row on the surface in metres (grows with depth squared at grazing
    /// view); a pattern whose period is smaller than this would alias, so its mean is drawn.
    footprint: Vec<f32>,
    vis: Vec<u32>,
    fog_term: Vec<[u32; 3]>,
}

impl FlatRows {
    fn fill(
        &mut self,
        depth: impl Iterator<Item = f32>,
        height: f32,
        fy: f32,
        inv_fog: f32,
        max_d: f32,
        fog: [f32; 3],
    ) {
        self.depth.clear();
        self.footprint.clear();
        self.vis.clear();
        self.fog_term.clear();
        for d in depth {
            let v = if d > max_d { 0.0 } else { (-d * inv_fog).exp() };
            let q = (v * 256.0).round().clamp(0.0, 256.0) as u32;
            self.depth.push(d);
            self.footprint.push(d * d / (fy * height.max(1e-3)));
            self.vis.push(q);
            self.fog_term.push(fog.map(|f| (f.clamp(0.0, 255.0) as u32) * (256 - q) + 128));
        }
    }
}

/// A camera with its scratch tables. Create once, render many frames (of any scene).
#[derive(Clone, Debug)]
pub struct Renderer {
    cfg: CameraConfig,
    w: usize,
    h: usize,
    fy: f32,
    cy: f32,
    /// Row of the first pixel below the horizon.
    first_floor_row: usize,
    col_k: Vec<f32>,
    floor: FlatRows,
    ceiling: FlatRows,
    row_sky: Vec<[u8; 3]>,
    key: Option<TableKey>,
}

impl Renderer {
    /// Validates the camera and precomputes per-column and per-row tables.
    pub fn new(cfg: &CameraConfig) -> Result<Renderer> {
        cfg.validate("camera")?;
        let (w, h) = (cfg.width as usize, cfg.height as usize);
        let fx = (w as f64 / 2.0) / (cfg.hfov_deg.to_radians() / 2.0).tan();
        let fy = match cfg.vfov_deg {
            Some(v) => (h as f64 / 2.0) / (v.to_radians() / 2.0).tan(),
            None => fx,
        };
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let col_k = (0..w).map(|c| ((c as f64 + 0.5 - cx) / fx) as f32).collect();
        let first_floor_row = (0..h).find(|&r| r as f64 + 0.5 > cy).unwrap_or(h);
        Ok(Renderer {
            cfg: cfg.clone(),
            w,
            h,
            fy: fy as f32,
            cy: cy as f32,
            first_floor_row,
            col_k,
            floor: FlatRows::default(),
            ceiling: FlatRows::default(),
            row_sky: vec![[0; 3]; h],
            key: None,
        })
    }

    /// The camera this renderer was built for.
    pub fn camera(&self) -> &CameraConfig {
        &self.cfg
    }

    /// Renders a new frame (allocates the output; use [`Renderer::render_into`] in loops).
    pub fn render(&mut self, scene: &Scene, pose: Pose2) -> Vec<u8> {
        let mut out = vec![0u8; self.cfg.frame_len()];
        self.draw(scene, pose, &mut out);
        out
    }

    /// Renders into `out`, which must be exactly `width * height * 3` bytes. Never allocates
    /// (after the first frame of a new scene lighting setup, which fills small row tables in place).
    pub fn render_into(&mut self, scene: &Scene, pose: Pose2, out: &mut [u8]) -> Result<()> {
        if out.len() != self.cfg.frame_len() {
            return Err(SimError::BufferSize { got: out.len(), need: self.cfg.frame_len() });
        }
        self.draw(scene, pose, out);
        Ok(())
    }

    fn update_tables(&mut self, scene: &Scene) {
        let key =
            TableKey { fog: scene.fog, fog_distance: scene.fog_distance, ceiling_h: scene.ceiling_h, sky: scene.sky };
        if self.key == Some(key) {
            return;
        }
        let cam_h = self.cfg.height_m as f32;
        let (fy, cy) = (self.fy, self.cy);
        let inv_fog = 1.0 / scene.fog_distance;
        let max_d = self.cfg.max_distance_m as f32;
        let rows = 0..self.h;
        let below = |r: usize| r as f32 + 0.5 - cy;
        self.floor.fill(
            rows.clone().map(|r| if below(r) > 0.0 { fy * cam_h / below(r) } else { f32::INFINITY }),
            cam_h,
            fy,
            inv_fog,
            max_d,
            scene.fog,
        );
        // A camera at or above the ceiling would see nothing sensible; keep a sliver above it.
        let ceil_rel = scene.ceiling_h.map_or(0.0, |c| (c - cam_h).max(0.01));
        self.ceiling.fill(
            rows.clone().map(|r| if below(r) < 0.0 { -fy * ceil_rel / below(r) } else { f32::INFINITY }),
            ceil_rel,
            fy,
            inv_fog,
            max_d,
            scene.fog,
        );
        for r in rows {
            let elev = ((-below(r)).max(0.0) / fy).atan() / std::f32::consts::FRAC_PI_2;
            let k = elev.powf(0.6);
            let [z, hz] = scene.sky;
            let c = [hz[0] + (z[0] - hz[0]) * k, hz[1] + (z[1] - hz[1]) * k, hz[2] + (z[2] - hz[2]) * k];
            self.row_sky[r] = shade(c, 1.0, 1.0, c);
        }
        self.key = Some(key);
    }

    fn draw(&mut self, scene: &Scene, pose: Pose2, out: &mut [u8]) {
        self.update_tables(scene);
        let (w, h) = (self.w, self.h);
        let cam_h = self.cfg.height_m as f32;
        let (fy, cy) = (self.fy, self.cy);
        let max_d = self.cfg.max_distance_m as f32;
        let inv_fog = 1.0 / scene.fog_distance;
        let fog = scene.fog;
        let fog_px = shade(fog, 0.0, 0.0, fog);
        let ffr = self.first_floor_row;
        let (s, c) = (pose.yaw as f32).sin_cos();
        let p = [pose.x as f32, pose.y as f32];
        let stride = w * 3;
        let (floor, ceiling) = (&self.floor, &self.ceiling);
        let regions = &scene.regions;
        let mats = &scene.mats;
        let ceiling_h = scene.ceiling_h;
        let mut hits = [RayHit { t: 0.0, item: 0, side: 0, u: 0.0 }; MAX_CELL_HITS];

        for col in 0..w {
            let k = self.col_k[col];
            // forward = (c, s); right = (s, -c); depth t is measured along forward.
            let d = [c + s * k, s - c * k];
            let col3 = col * 3;
            let mut lo = h;
            let mut recent = [u32::MAX; 4];
            let mut n_recent = 0usize;
            let flat = |out: &mut [u8], rows: std::ops::Range<usize>, is_ceiling: bool| {
                let (tab, layer) = if is_ceiling { (ceiling, &regions.ceiling) } else { (floor, &regions.floor) };
                for r in rows {
                    let q = tab.vis[r];
                    let px = if q == 0 {
                        fog_px
                    } else {
                        let t = tab.depth[r];
                        let (x, y) = (p[0] + d[0] * t, p[1] + d[1] * t);
                        let m = &mats[layer[regions.index(x, y)] as usize];
                        let idx = if tab.footprint[r] * m.inv_scale > 1.0 {
                            3
                        } else {
                            pattern_index(m.pattern, x * m.inv_scale, y * m.inv_scale, 0.0)
                        };
                        let lit = if is_ceiling { &m.ceil_lit[idx] } else { &m.floor_lit[idx] };
                        let f = &tab.fog_term[r];
                        [
                            ((lit[0] * q + f[0]) >> 8) as u8,
                            ((lit[1] * q + f[1]) >> 8) as u8,
                            ((lit[2] * q + f[2]) >> 8) as u8,
                        ]
                    };
                    let i = r * stride + col3;
                    out[i..i + 3].copy_from_slice(&px);
                }
            };

            scene.traverse(p, d, max_d, |items, t0, t1| {
                let mut n = 0usize;
                for &it in items {
                    if let Some(hit) = scene.intersect(it, p, d) {
                        if hit.t < t0 - 1e-3 || hit.t > t1 + 1e-3 || hit.t > max_d {
                            continue;
                        }
                        // Insertion into the small sorted list, dropping the farthest if full.
                        let mut j = n.min(MAX_CELL_HITS - 1);
                        if n == MAX_CELL_HITS && hit.t >= hits[j].t {
                            continue;
                        }
                        while j > 0 && hits[j - 1].t > hit.t {
                            hits[j] = hits[j - 1];
                            j -= 1;
                        }
                        hits[j] = hit;
                        n = (n + 1).min(MAX_CELL_HITS);
                    }
                }
                for hit in &hits[..n] {
                    // A primitive spanning two cells can be hit from both; draw it once.
                    if recent.contains(&hit.item) {
                        continue;
                    }
                    recent[n_recent % 4] = hit.item;
                    n_recent += 1;

                    let t = hit.t;
                    let (height, mat, light, u) = if hit.item & CIRCLE_BIT != 0 {
                        let cc = &scene.circles[(hit.item & !CIRCLE_BIT) as usize];
                        let (nx, ny) = ((p[0] + d[0] * t - cc.c[0]) / cc.r, (p[1] + d[1] * t - cc.c[1]) / cc.r);
                        let l = scene.ambient
                            + (1.0 - scene.ambient) * (0.5 + 0.5 * (nx * scene.light[0] + ny * scene.light[1]));
                        (cc.height, cc.mat, l, ny.atan2(nx) * cc.r)
                    } else {
                        let sg = &scene.segs[hit.item as usize];
                        (sg.height, sg.mat[hit.side as usize], sg.shade[hit.side as usize], hit.u)
                    };
                    let inv_t = 1.0 / t;
                    let r_b = row_of(cy + fy * cam_h * inv_t, h);
                    let r_t = row_of(cy - fy * (height - cam_h) * inv_t, h);
                    if r_b < lo {
                        flat(out, r_b..lo, false);
                        lo = r_b;
                    }
                    if r_t < lo {
                        let m = &mats[mat as usize];
                        let vis = (-t * inv_fog).exp();
                        let pal = palette(m.base, m.accent, light, vis, fog);
                        let us = u * m.inv_scale;
                        let dv = t / fy;
                        let pattern = if dv * m.inv_scale > m.lod { Pattern::Plain } else { m.pattern };
                        let pal = if pattern == m.pattern { pal } else { [shade(m.mean, light, vis, fog); 3] };
                        match pattern {
                            // Patterns that do not change with height: one colour per column.
                            Pattern::Plain | Pattern::Stripes => {
                                let px = pal[pattern_index(pattern, us, 0.0, 0.0)];
                                for r in r_t..lo {
                                    let i = r * stride + col3;
                                    out[i..i + 3].copy_from_slice(&px);
                                }
                            }
                            _ => {
                                // Height above the floor of row r: v = cam_h + (cy - r - 0.5) * t / fy.
                                let v0 = cam_h + (cy - 0.5) * dv;
                                for r in r_t..lo {
                                    let v_m = v0 - r as f32 * dv;
                                    let px = pal[pattern_index(pattern, us, v_m * m.inv_scale, v_m)];
                                    let i = r * stride + col3;
                                    out[i..i + 3].copy_from_slice(&px);
                                }
                            }
                        }
                        lo = r_t;
                    }
                    let full_height = ceiling_h.is_some_and(|ch| height >= ch - 1e-3);
                    if lo == 0 || full_height {
                        return true;
                    }
                }
                false
            });

            if lo > ffr {
                flat(out, ffr..lo, false);
                lo = ffr;
            }
            if ceiling_h.is_some() {
                flat(out, 0..lo, true);
            } else {
                for r in 0..lo {
                    let i = r * stride + col3;
                    out[i..i + 3].copy_from_slice(&self.row_sky[r]);
                }
            }
        }
    }
}

/// First pixel row whose centre lies below screen coordinate `y`, clamped to `[0, h]`.
#[inline(always)]
fn row_of(y: f32, h: usize) -> usize {
    let r = y - 0.5;
    if r <= 0.0 {
        0
    } else if r >= h as f32 {
        h
    } else {
        let i = r as usize;
        if (i as f32) < r { i + 1 } else { i }
    }
}
