//! Admitting a world from outside: the invariants every consumer relies on, size limits that
//! bound memory and work, and the file format. Every load path validates, so code holding a
//! `World` read from a file can rely on [`World::validate`] having passed.

use std::path::Path;

use super::{Obstacle, Overhead, WORLD_FORMAT_VERSION, World};
use crate::error::{Result, SimError};
use crate::files::{self, FileFormat};
use crate::geometry::Point;

/// Upper bounds that keep a loaded world's memory and compile time bounded.
pub mod limits {
    /// Most materials a world may define.
    pub const MAX_MATERIALS: usize = 4096;
    /// Most wall segments.
    pub const MAX_WALLS: usize = 262_144;
    /// Most obstacles.
    pub const MAX_OBSTACLES: usize = 65_536;
    /// Most floor regions.
    pub const MAX_REGIONS: usize = 65_536;
    /// Largest side of the world bounds in metres.
    pub const MAX_EXTENT_M: f64 = 2_000.0;
    /// Tallest surface in metres.
    pub const MAX_HEIGHT_M: f64 = 500.0;
}

impl World {
    /// Checks every invariant the renderer, collision and planner rely on. Errors name the field.
    pub fn validate(&self) -> Result<()> {
        use limits::*;
        if self.version != WORLD_FORMAT_VERSION {
            return Err(SimError::UnsupportedVersion {
                what: "world",
                found: self.version,
                supported: WORLD_FORMAT_VERSION,
            });
        }
        for (name, v) in [("bounds_min", self.bounds_min), ("bounds_max", self.bounds_max)] {
            if !v.iter().all(|c| c.is_finite() && c.abs() <= 1.0e6) {
                return Err(SimError::world(name, "coordinates must be finite and |c| <= 1e6"));
            }
        }
        let [w, h] = self.extent();
        if !(w > 0.0 && h > 0.0 && w <= MAX_EXTENT_M && h <= MAX_EXTENT_M) {
            return Err(SimError::world(
                "bounds_max",
                format!("extent {w} x {h} m must be positive and at most {MAX_EXTENT_M} m"),
            ));
        }
        count("materials", self.materials.len(), MAX_MATERIALS)?;
        count("walls", self.walls.len(), MAX_WALLS)?;
        count("obstacles", self.obstacles.len(), MAX_OBSTACLES)?;
        count("regions", self.regions.len(), MAX_REGIONS)?;
        if self.materials.is_empty() {
            return Err(SimError::world("materials", "at least one material is needed"));
        }
        for (i, m) in self.materials.iter().enumerate() {
            if !(m.scale_m.is_finite() && (0.05..=100.0).contains(&m.scale_m)) {
                return Err(SimError::world(format!("materials[{i}].scale_m"), "must be in 0.05..=100"));
            }
        }
        let n_mat = self.materials.len();
        self.material_ref("default_floor", self.default_floor, n_mat)?;
        match &self.overhead {
            Overhead::Ceiling { height_m, material } => {
                height("overhead.height_m", *height_m)?;
                self.material_ref("overhead.material", *material, n_mat)?;
            }
            Overhead::Sky { .. } => {}
        }
        let l = &self.lighting;
        if !(l.ambient.is_finite() && (0.0..=1.0).contains(&l.ambient)) {
            return Err(SimError::world("lighting.ambient", "must be in 0..=1"));
        }
        if !(l.fog_distance_m.is_finite() && (0.5..=1.0e5).contains(&l.fog_distance_m)) {
            return Err(SimError::world("lighting.fog_distance_m", "must be in 0.5..=1e5"));
        }
        if !l.light_dir_deg.is_finite() {
            return Err(SimError::world("lighting.light_dir_deg", "must be finite"));
        }
        for (i, r) in self.regions.iter().enumerate() {
            self.inside(&format!("regions[{i}].min"), r.min)?;
            self.inside(&format!("regions[{i}].max"), r.max)?;
            if !(r.min[0] < r.max[0] && r.min[1] < r.max[1]) {
                return Err(SimError::world(format!("regions[{i}]"), "min must be below max"));
            }
            self.material_ref(&format!("regions[{i}].floor"), r.floor, n_mat)?;
            if let Some(c) = r.ceiling {
                self.material_ref(&format!("regions[{i}].ceiling"), c, n_mat)?;
            }
        }
        for (i, wall) in self.walls.iter().enumerate() {
            self.inside(&format!("walls[{i}].a"), wall.a)?;
            self.inside(&format!("walls[{i}].b"), wall.b)?;
            if crate::geometry::dist(wall.a, wall.b) < 1e-3 {
                return Err(SimError::world(format!("walls[{i}]"), "shorter than 1 mm"));
            }
            height(&format!("walls[{i}].height_m"), wall.height_m)?;
            self.material_ref(&format!("walls[{i}].left"), wall.left, n_mat)?;
            self.material_ref(&format!("walls[{i}].right"), wall.right, n_mat)?;
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            let f = |s: &str| format!("obstacles[{i}].{s}");
            match o {
                Obstacle::Box { center, half_extents, yaw, height_m, material, .. } => {
                    self.inside(&f("center"), *center)?;
                    if !half_extents.iter().all(|e| e.is_finite() && *e > 1e-3 && *e <= 100.0) {
                        return Err(SimError::world(f("half_extents"), "must be in (0.001, 100] m"));
                    }
                    if !yaw.is_finite() {
                        return Err(SimError::world(f("yaw"), "must be finite"));
                    }
                    height(&f("height_m"), *height_m)?;
                    self.material_ref(&f("material"), *material, n_mat)?;
                    for c in o.box_corners().into_iter().flatten() {
                        self.inside(&f("half_extents"), c)?;
                    }
                }
                Obstacle::Cylinder { center, radius_m, height_m, material, .. } => {
                    self.inside(&f("center"), *center)?;
                    if !(radius_m.is_finite() && *radius_m > 1e-3 && *radius_m <= 100.0) {
                        return Err(SimError::world(f("radius_m"), "must be in (0.001, 100] m"));
                    }
                    height(&f("height_m"), *height_m)?;
                    self.material_ref(&f("material"), *material, n_mat)?;
                }
            }
        }
        Ok(())
    }

    fn material_ref(&self, field: &str, index: u32, n: usize) -> Result<()> {
        if (index as usize) < n {
            Ok(())
        } else {
            Err(SimError::world(field, format!("material index {index} out of range (have {n})")))
        }
    }

    fn inside(&self, field: &str, p: Point) -> Result<()> {
        let eps = 1e-6;
        let ok = p.iter().all(|c| c.is_finite())
            && p[0] >= self.bounds_min[0] - eps
            && p[0] <= self.bounds_max[0] + eps
            && p[1] >= self.bounds_min[1] - eps
            && p[1] <= self.bounds_max[1] + eps;
        if ok {
            Ok(())
        } else {
            Err(SimError::world(field, format!("point ({}, {}) is outside the world bounds", p[0], p[1])))
        }
    }
}

fn count(field: &str, n: usize, max: usize) -> Result<()> {
    if n <= max { Ok(()) } else { Err(SimError::world(field, format!("{n} entries, the limit is {max}"))) }
}

fn height(field: &str, h: f64) -> Result<()> {
    if h.is_finite() && h > 0.0 && h <= limits::MAX_HEIGHT_M {
        Ok(())
    } else {
        Err(SimError::world(field, format!("height {h} must be in (0, {}] m", limits::MAX_HEIGHT_M)))
    }
}

impl World {
    /// Serialises the world as text (JSON or TOML).
    pub fn to_text(&self, format: FileFormat) -> Result<String> {
        files::to_text(self, format, "world")
    }

    /// Parses and validates a world from text. Input longer than
    /// [`crate::files::MAX_FILE_BYTES`] is refused before parsing.
    pub fn from_text(text: &str, format: FileFormat) -> Result<World> {
        let world: World = files::from_text(text, format, "world")?;
        world.validate()?;
        Ok(world)
    }

    /// Writes the world to `path` (`.toml` for TOML, anything else JSON), atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        files::save(self, path, "world")
    }

    /// Reads and validates a world file written by [`World::save`] (or by hand).
    pub fn load(path: &Path) -> Result<World> {
        let world: World = files::load(path, "world")?;
        world.validate()?;
        Ok(world)
    }
}
