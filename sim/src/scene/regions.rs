//! The floor-region raster: which floor (and ceiling) material covers each small cell, so the
//! renderer's per-pixel floor lookup is one multiply-and-index.

use crate::error::{Result, SimError};
use crate::world::{Overhead, World};

/// Most region cells painted in total (keeps a hostile file from burning CPU).
const MAX_REGION_PAINT: u64 = 64 << 20;

/// Floor / ceiling material per cell.
#[derive(Clone, Debug)]
pub(crate) struct RegionMap {
    pub origin: [f32; 2],
    pub inv_cell: f32,
    pub nx: usize,
    pub ny: usize,
    pub floor: Vec<u16>,
    pub ceiling: Vec<u16>,
}

impl RegionMap {
    /// Index of the cell containing (x, y), clamped to the map.
    #[inline(always)]
    pub fn index(&self, x: f32, y: f32) -> usize {
        let ix = (((x - self.origin[0]) * self.inv_cell) as isize).clamp(0, self.nx as isize - 1);
        let iy = (((y - self.origin[1]) * self.inv_cell) as isize).clamp(0, self.ny as isize - 1);
        iy as usize * self.nx + ix as usize
    }
}

pub(super) fn build_regions(world: &World) -> Result<RegionMap> {
    let [w, h] = world.extent();
    let cell = (w.max(h) / 1024.0).max(0.25);
    let nx = ((w / cell).ceil() as usize).max(1);
    let ny = ((h / cell).ceil() as usize).max(1);
    let default_ceiling = match world.overhead {
        Overhead::Ceiling { material, .. } => material as u16,
        Overhead::Sky { .. } => 0,
    };
    let mut map = RegionMap {
        origin: [world.bounds_min[0] as f32, world.bounds_min[1] as f32],
        inv_cell: (1.0 / cell) as f32,
        nx,
        ny,
        floor: vec![world.default_floor as u16; nx * ny],
        ceiling: vec![default_ceiling; nx * ny],
    };
    let mut painted = 0u64;
    for r in &world.regions {
        // Paint the cells whose centres lie inside the region.
        let to_cell = |v: f64, o: f64, n: usize| (((v - o) / cell - 0.5).ceil().max(0.0) as usize).min(n);
        let (x0, x1) = (to_cell(r.min[0], world.bounds_min[0], nx), to_cell(r.max[0], world.bounds_min[0], nx));
        let (y0, y1) = (to_cell(r.min[1], world.bounds_min[1], ny), to_cell(r.max[1], world.bounds_min[1], ny));
        painted += ((x1 - x0) * (y1 - y0)) as u64;
        if painted > MAX_REGION_PAINT {
            return Err(SimError::GridTooLarge {
                what: "floor region map (painted cells)",
                cells: painted,
                limit: MAX_REGION_PAINT,
            });
        }
        for iy in y0..y1 {
            for ix in x0..x1 {
                map.floor[iy * nx + ix] = r.floor as u16;
                if let Some(c) = r.ceiling {
                    map.ceiling[iy * nx + ix] = c as u16;
                }
            }
        }
    }
    Ok(map)
}
