//! Adaptation obstacles: after the topological map has been recorded, extra obstacles are put on
//! or near the route — cardboard boxes and crates indoors, vehicles (or, on routes too short for
//! one, street furniture) outdoors — so a policy that merely replays the map collides. Placement
//! is seeded by the task seed and retried until the goal is still reachable.

use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError, check_range};
use crate::geometry::{Point, point_at_arc};
use crate::planner::{Path, Planner, PlannerConfig};
use crate::rng::{Stream, index, stream_rng, uniform};
use crate::scene::Scene;
use crate::world::{Material, Obstacle, Pattern, SceneKind, World};

/// Where and how many obstacles an adaptation task adds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptationConfig {
    /// Obstacle count range (default [2, 4]).
    pub obstacles: [u32; 2],
    /// Part of the route (as fractions of its length) where obstacles go (default [0.15, 0.85]).
    pub route_span: [f64; 2],
    /// Largest sideways offset of an obstacle centre from the route, metres (default 0.5).
    pub lateral_offset_m: f64,
    /// Smallest spacing between obstacles along the route, metres (default 4).
    pub min_spacing_m: f64,
    /// Obstacles keep at least this far from start and goal, metres (default 2.5)...
    pub keep_clear_m: f64,
    /// ...or this fraction of the route's length when that is less (default 0.2), so that a
    /// short route (the claims experiment's are 3–8 m) still has room for an obstacle between
    /// its ends; with 2.5 m from both ends, no route under about 6.5 m had any.
    pub keep_clear_route_fraction: f64,
    /// The obstacles must be passable without leaving this distance from the mapped route, in
    /// metres (default 4: a local swerve, not another way round the block).
    pub max_route_deviation_m: f64,
    /// Placement rounds before giving up (default 30).
    pub max_attempts: u32,
}

impl Default for AdaptationConfig {
    fn default() -> Self {
        AdaptationConfig {
            obstacles: [2, 4],
            route_span: [0.15, 0.85],
            lateral_offset_m: 0.5,
            min_spacing_m: 4.0,
            keep_clear_m: 2.5,
            keep_clear_route_fraction: 0.2,
            max_route_deviation_m: 4.0,
            max_attempts: 30,
        }
    }
}

impl AdaptationConfig {
    /// Checks ranges; `prefix` is prepended to field names.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let f = |n: &str| format!("{prefix}.{n}");
        if self.obstacles[0] < 1 || self.obstacles[0] > self.obstacles[1] || self.obstacles[1] > 64 {
            return Err(SimError::config(f("obstacles"), "need 1 <= min <= max <= 64"));
        }
        check_range(&f("route_span[0]"), self.route_span[0], 0.0, 1.0)?;
        check_range(&f("route_span[1]"), self.route_span[1], self.route_span[0], 1.0)?;
        check_range(&f("lateral_offset_m"), self.lateral_offset_m, 0.0, 5.0)?;
        check_range(&f("min_spacing_m"), self.min_spacing_m, 0.0, 100.0)?;
        check_range(&f("keep_clear_m"), self.keep_clear_m, 0.0, 100.0)?;
        check_range(&f("keep_clear_route_fraction"), self.keep_clear_route_fraction, 0.0, 0.5)?;
        check_range(&f("max_route_deviation_m"), self.max_route_deviation_m, 0.5, 100.0)?;
        if !(1..=1000).contains(&self.max_attempts) {
            return Err(SimError::config(f("max_attempts"), "must be in 1..=1000"));
        }
        Ok(())
    }
}

/// Half length and half width ranges of a parked vehicle, metres.
const VEHICLE_HALF_LENGTH_M: [f64; 2] = [2.0, 2.4];
const VEHICLE_HALF_WIDTH_M: [f64; 2] = [0.85, 1.0];

/// One candidate obstacle: a box with its material. `room_m` is how far its footprint may reach
/// from `center` before it would crowd the route's start or goal: outdoors a parked vehicle where
/// there is room for one, street furniture (bins, barriers, planters) on a route too short for it.
fn candidate(rng: &mut ChaCha8Rng, kind: SceneKind, center: Point, heading: f64, room_m: f64) -> (Obstacle, Material) {
    match kind {
        // The largest vehicle's half-diagonal must fit the room.
        SceneKind::Outdoor if room_m < VEHICLE_HALF_LENGTH_M[1].hypot(VEHICLE_HALF_WIDTH_M[1]) => {
            let colours = [[40, 110, 60], [90, 90, 96], [230, 120, 30], [200, 40, 40], [30, 70, 160]];
            let base = colours[index(rng, colours.len())];
            let mat = Material { base, accent: [235, 235, 235], pattern: Pattern::Bands, scale_m: 0.4 };
            let ob = Obstacle::Box {
                center,
                half_extents: [uniform(rng, 0.3, 0.6), uniform(rng, 0.25, 0.45)],
                yaw: heading + uniform(rng, -0.6, 0.6),
                height_m: uniform(rng, 0.8, 1.2),
                material: 0,
                added: true,
            };
            (ob, mat)
        }
        SceneKind::Indoor => {
            let colours = [[176, 132, 84], [196, 160, 110], [60, 110, 170], [200, 60, 50], [230, 190, 40]];
            let base = colours[index(rng, colours.len())];
            let mat =
                Material { base, accent: base.map(|c| (c as f64 * 0.6) as u8), pattern: Pattern::Bands, scale_m: 0.5 };
            let ob = Obstacle::Box {
                center,
                half_extents: [uniform(rng, 0.22, 0.45), uniform(rng, 0.22, 0.45)],
                yaw: uniform(rng, 0.0, std::f64::consts::PI),
                height_m: uniform(rng, 0.5, 1.1),
                material: 0,
                added: true,
            };
            (ob, mat)
        }
        SceneKind::Outdoor => {
            let colours = [[200, 40, 40], [240, 240, 240], [30, 70, 160], [250, 180, 30], [30, 30, 34]];
            let mat = Material {
                base: colours[index(rng, colours.len())],
                accent: [78, 96, 116],
                pattern: Pattern::Bands,
                scale_m: 1.6,
            };
            let ob = Obstacle::Box {
                center,
                half_extents: [
                    uniform(rng, VEHICLE_HALF_LENGTH_M[0], VEHICLE_HALF_LENGTH_M[1]),
                    uniform(rng, VEHICLE_HALF_WIDTH_M[0], VEHICLE_HALF_WIDTH_M[1]),
                ],
                yaw: heading + uniform(rng, -0.3, 0.3),
                height_m: uniform(rng, 1.4, 1.9),
                material: 0,
                added: true,
            };
            (ob, mat)
        }
    }
}

/// Whether a box lies in free space of `scene` (no overlap with existing surfaces).
fn fits(scene: &Scene, ob: &Obstacle) -> bool {
    let Some(c) = ob.box_corners() else { return false };
    // Sample the footprint on a 0.2 m lattice (edges and interior).
    let (u, v) = ([c[1][0] - c[0][0], c[1][1] - c[0][1]], [c[3][0] - c[0][0], c[3][1] - c[0][1]]);
    let nu = ((u[0].hypot(u[1]) / 0.2).ceil() as usize).max(1);
    let nv = ((v[0].hypot(v[1]) / 0.2).ceil() as usize).max(1);
    (0..=nu).all(|a| {
        (0..=nv).all(|b| {
            let (s, t) = (a as f64 / nu as f64, b as f64 / nv as f64);
            let p = [c[0][0] + s * u[0] + t * v[0], c[0][1] + s * u[1] + t * v[1]];
            scene.clearance(p, 0.1) > 0.05
        })
    })
}

/// Returns `world` with adaptation obstacles on `route`, such that a path from the route's start
/// to its goal still exists for the robot. Deterministic in `task_seed`.
pub fn add_obstacles(
    world: &World,
    scene: &Scene,
    route: &Path,
    robot_radius_m: f64,
    planner: &PlannerConfig,
    cfg: &AdaptationConfig,
    task_seed: u64,
) -> Result<World> {
    cfg.validate("adaptation")?;
    let mut rng = stream_rng(task_seed, Stream::Adaptation, world.seed);
    let len = route.length();
    let (Some(&start), Some(&goal)) = (route.points.first(), route.points.last()) else {
        return Err(SimError::config("route", "empty route"));
    };
    let keep_clear = cfg.keep_clear_m.min(cfg.keep_clear_route_fraction * len);
    let mut reason = format!(
        "no placement fitted on the {len:.1} m route (obstacles keep {keep_clear:.2} m plus their size from start and goal)"
    );
    for _ in 0..cfg.max_attempts {
        let n = cfg.obstacles[0] + index(&mut rng, (cfg.obstacles[1] - cfg.obstacles[0] + 1) as usize) as u32;
        let mut out = world.clone();
        let mut placed_at: Vec<f64> = Vec::new();
        for _ in 0..n * 8 {
            if placed_at.len() as u32 >= n {
                break;
            }
            let s = len * uniform(&mut rng, cfg.route_span[0], cfg.route_span[1]);
            // Vehicles are 4-5 m long: keep them from overlapping one another.
            let spacing = match world.kind {
                SceneKind::Indoor => cfg.min_spacing_m,
                SceneKind::Outdoor => cfg.min_spacing_m.max(6.0),
            };
            if placed_at.iter().any(|&q| (q - s).abs() < spacing) {
                continue;
            }
            let (p, seg) = point_at_arc(&route.points, s);
            let (a, b) = (route.points[seg], route.points[(seg + 1).min(route.points.len() - 1)]);
            let heading = (b[1] - a[1]).atan2(b[0] - a[0]);
            let off = uniform(&mut rng, -cfg.lateral_offset_m, cfg.lateral_offset_m);
            let center = [p[0] - heading.sin() * off, p[1] + heading.cos() * off];
            let room = crate::geometry::dist(center, start).min(crate::geometry::dist(center, goal))
                - robot_radius_m
                - keep_clear;
            let (mut ob, mat) = candidate(&mut rng, world.kind, center, heading, room);
            let reach = match &ob {
                Obstacle::Box { half_extents, .. } => half_extents[0].hypot(half_extents[1]),
                Obstacle::Cylinder { radius_m, .. } => *radius_m,
            } + robot_radius_m
                + keep_clear;
            if crate::geometry::dist(center, start) < reach || crate::geometry::dist(center, goal) < reach {
                continue;
            }
            if !fits(scene, &ob) {
                continue;
            }
            if let Obstacle::Box { material, .. } = &mut ob {
                *material = out.materials.len() as u32;
            }
            out.materials.push(mat);
            out.obstacles.push(ob);
            placed_at.push(s);
        }
        if placed_at.is_empty() {
            continue;
        }
        out.validate()?;
        let adapted = Scene::compile(&out)?;
        let p = Planner::new(&adapted, robot_radius_m, planner)?;
        // The obstacles must be avoidable near the route: a policy following the map knows no
        // other way round, so a task that forces another route would test something else.
        match p.plan_near(start, goal, route, cfg.max_route_deviation_m) {
            Ok(_) => return Ok(out),
            Err(e) => reason = format!("no way past within {} m of the route: {e}", cfg.max_route_deviation_m),
        }
    }
    Err(SimError::SamplingFailed { what: "adaptation obstacles", attempts: cfg.max_attempts, reason })
}
