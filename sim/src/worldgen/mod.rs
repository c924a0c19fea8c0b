//! Procedural worlds from a seed. [`generate`] is a pure function of `(kind, seed, config)`, so
//! a task spec only needs to store the seed; the resulting [`World`] can still be saved to a
//! file for inspection or for runs with hand-edited worlds.

mod indoor;
mod indoor_furnish;
mod indoor_plan;
mod outdoor;
mod palette;

use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError, check_range};
use crate::geometry::Point;
use crate::rng::{Stream, stream_rng};
use crate::world::{
    Lighting, Material, Obstacle, Overhead, Pattern, Region, SceneKind, WORLD_FORMAT_VERSION, Wall, World,
};

/// Knobs for the office-floor generator. Ranges are `[min, max]`, sampled uniformly per world.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IndoorGenConfig {
    /// Floor width in metres (default [80, 100]).
    pub width_m: [f64; 2],
    /// Floor depth in metres (default [50, 66]).
    pub depth_m: [f64; 2],
    /// Corridor width in metres (default [2.0, 3.0]).
    pub corridor_width_m: [f64; 2],
    /// Room width along its corridor in metres (default [4.0, 8.0]).
    pub room_width_m: [f64; 2],
    /// Wall and ceiling height in metres (default 2.7).
    pub wall_height_m: f64,
    /// Door opening width in metres (default 1.5: double doors, room for a 0.4 m robot and its
    /// planner clearance).
    pub door_width_m: f64,
    /// Chance that a block is an open hall with pillars instead of offices (default 0.15).
    pub hall_probability: f64,
    /// Most furniture items per room (default 3).
    pub max_furniture_per_room: u32,
}

impl Default for IndoorGenConfig {
    fn default() -> Self {
        IndoorGenConfig {
            width_m: [80.0, 100.0],
            depth_m: [50.0, 66.0],
            corridor_width_m: [2.0, 3.0],
            room_width_m: [4.0, 8.0],
            wall_height_m: 2.7,
            door_width_m: 1.5,
            hall_probability: 0.15,
            max_furniture_per_room: 3,
        }
    }
}

/// Knobs for the city-district generator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OutdoorGenConfig {
    /// Blocks along x and y (default [4, 4]).
    pub blocks: [u32; 2],
    /// Block side length in metres (default [26, 40]).
    pub block_size_m: [f64; 2],
    /// Street width, kerb to kerb, in metres (default [12, 16]).
    pub street_width_m: [f64; 2],
    /// Sidewalk width around each block in metres (default 3).
    pub sidewalk_m: f64,
    /// Building height in metres (default [8, 30]).
    pub building_height_m: [f64; 2],
    /// Chance that a block is a paved plaza (default 0.2; at least one per world).
    pub plaza_probability: f64,
    /// Chance that a block is a park (default 0.1).
    pub park_probability: f64,
    /// Chance that a street side has parked cars (default 0.4).
    pub parked_car_probability: f64,
}

impl Default for OutdoorGenConfig {
    fn default() -> Self {
        OutdoorGenConfig {
            blocks: [4, 4],
            block_size_m: [26.0, 40.0],
            street_width_m: [12.0, 16.0],
            sidewalk_m: 3.0,
            building_height_m: [8.0, 30.0],
            plaza_probability: 0.2,
            park_probability: 0.1,
            parked_car_probability: 0.4,
        }
    }
}

/// Generator settings for both scene kinds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct WorldGenConfig {
    /// Office floors.
    pub indoor: IndoorGenConfig,
    /// City districts.
    pub outdoor: OutdoorGenConfig,
}

fn check_pair(field: &str, r: [f64; 2], lo: f64, hi: f64) -> Result<()> {
    check_range(&format!("{field}[0]"), r[0], lo, hi)?;
    check_range(&format!("{field}[1]"), r[1], lo, hi)?;
    if r[0] > r[1] {
        return Err(SimError::config(field, "min is above max"));
    }
    Ok(())
}

impl WorldGenConfig {
    /// Checks ranges; `prefix` is prepended to field names.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let i = &self.indoor;
        let f = |n: &str| format!("{prefix}.indoor.{n}");
        check_pair(&f("width_m"), i.width_m, 20.0, 400.0)?;
        check_pair(&f("depth_m"), i.depth_m, 20.0, 400.0)?;
        check_pair(&f("corridor_width_m"), i.corridor_width_m, 1.5, 8.0)?;
        check_pair(&f("room_width_m"), i.room_width_m, 3.0, 20.0)?;
        check_range(&f("wall_height_m"), i.wall_height_m, 1.0, 10.0)?;
        check_range(&f("door_width_m"), i.door_width_m, 0.8, 4.0)?;
        check_range(&f("hall_probability"), i.hall_probability, 0.0, 1.0)?;
        if i.max_furniture_per_room > 8 {
            return Err(SimError::config(f("max_furniture_per_room"), "at most 8"));
        }
        let o = &self.outdoor;
        let f = |n: &str| format!("{prefix}.outdoor.{n}");
        if !(1..=12).contains(&o.blocks[0]) || !(1..=12).contains(&o.blocks[1]) {
            return Err(SimError::config(f("blocks"), "each count must be in 1..=12"));
        }
        check_pair(&f("block_size_m"), o.block_size_m, 12.0, 120.0)?;
        check_pair(&f("street_width_m"), o.street_width_m, 6.0, 40.0)?;
        check_range(&f("sidewalk_m"), o.sidewalk_m, 1.0, 6.0)?;
        check_pair(&f("building_height_m"), o.building_height_m, 3.0, 200.0)?;
        check_range(&f("plaza_probability"), o.plaza_probability, 0.0, 1.0)?;
        check_range(&f("park_probability"), o.park_probability, 0.0, 1.0)?;
        check_range(&f("parked_car_probability"), o.parked_car_probability, 0.0, 1.0)
    }
}

/// Generates the world of `kind` for `seed`. Deterministic on every platform.
pub fn generate(kind: SceneKind, seed: u64, config: &WorldGenConfig) -> Result<World> {
    config.validate("worldgen")?;
    let mut rng = stream_rng(seed, Stream::WorldGen, kind as u64);
    let world = match kind {
        SceneKind::Indoor => indoor::generate(&mut rng, seed, &config.indoor),
        SceneKind::Outdoor => outdoor::generate(&mut rng, seed, &config.outdoor),
    };
    world.validate()?;
    Ok(world)
}

/// Accumulates a world; keeps the generators free of index bookkeeping.
pub(crate) struct Builder {
    pub world: World,
}

impl Builder {
    pub(crate) fn new(kind: SceneKind, seed: u64, size: [f64; 2], overhead: Overhead, lighting: Lighting) -> Self {
        Builder {
            world: World {
                version: WORLD_FORMAT_VERSION,
                kind,
                seed,
                bounds_min: [0.0, 0.0],
                bounds_max: size,
                materials: Vec::new(),
                default_floor: 0,
                overhead,
                lighting,
                regions: Vec::new(),
                walls: Vec::new(),
                obstacles: Vec::new(),
            },
        }
    }

    pub(crate) fn material(&mut self, base: [u8; 3], accent: [u8; 3], pattern: Pattern, scale_m: f64) -> u32 {
        self.world.materials.push(Material { base, accent, pattern, scale_m });
        (self.world.materials.len() - 1) as u32
    }

    pub(crate) fn wall(&mut self, a: Point, b: Point, height_m: f64, left: u32, right: u32) {
        self.world.walls.push(Wall { a, b, height_m, left, right });
    }

    pub(crate) fn region(&mut self, min: Point, max: Point, floor: u32, ceiling: Option<u32>) {
        self.world.regions.push(Region { min, max, floor, ceiling });
    }

    pub(crate) fn cuboid(&mut self, center: Point, half: [f64; 2], yaw: f64, height_m: f64, material: u32) {
        self.world.obstacles.push(Obstacle::Box { center, half_extents: half, yaw, height_m, material, added: false });
    }

    pub(crate) fn cylinder(&mut self, center: Point, radius_m: f64, height_m: f64, material: u32) {
        self.world.obstacles.push(Obstacle::Cylinder { center, radius_m, height_m, material, added: false });
    }
}

/// Rounds to the generators' 0.5 m layout grid, which the floor-region raster resolves exactly.
pub(crate) fn snap(v: f64) -> f64 {
    (v * 2.0).round() / 2.0
}
