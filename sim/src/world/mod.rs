//! The world description: what a scene is made of, independent of how it is rendered or
//! navigated. A [`World`] is plain data that serialises to a file (see `validate`) so any run
//! can be reproduced; [`World::validate`] enforces the invariants and size bounds every consumer
//! relies on, so a hand-edited or hostile file fails with a typed error instead of a panic or an
//! unbounded allocation.
//!
//! Geometry is 2.5-D: vertical walls (line segments with a height) and box / cylinder obstacles
//! standing on a flat floor, floor regions with their own material, and either a ceiling (indoor)
//! or a sky (outdoor) overhead.

use serde::{Deserialize, Serialize};

mod validate;

pub use validate::limits;

use crate::geometry::Point;

/// Version written into every world file; bumped on incompatible changes.
pub const WORLD_FORMAT_VERSION: u32 = 1;

/// Which family of scene a world belongs to; selects the generator and the task defaults.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SceneKind {
    /// An office floor (Stanford 2D-3D-S-like): rooms, corridors, doors, a ceiling.
    Indoor,
    /// A city district (CitySim-like): street grid, building blocks, plazas, sky.
    Outdoor,
}

impl SceneKind {
    /// Both kinds, for sweeps.
    pub const ALL: [SceneKind; 2] = [SceneKind::Indoor, SceneKind::Outdoor];

    /// Lower-case name used in file names and logs.
    pub fn name(self) -> &'static str {
        match self {
            SceneKind::Indoor => "indoor",
            SceneKind::Outdoor => "outdoor",
        }
    }
}

/// Procedural surface pattern. Patterns give surfaces visual identity so that images tell
/// places apart; coordinates are (along-surface, height) for walls and (x, y) for floors, divided
/// by the material's `scale_m`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pattern {
    /// Uniform base colour.
    Plain,
    /// Vertical stripes (walls) / stripes across x (floors), one period per `scale_m`.
    Stripes,
    /// Horizontal bands (walls) / stripes across y (floors).
    Bands,
    /// Checkerboard with `scale_m` squares.
    Checker,
    /// Running-bond bricks with accent-coloured mortar, `scale_m` per four courses.
    Bricks,
    /// A facade grid of accent-coloured windows, one window per `scale_m` cell.
    Windows,
    /// Square tiles with thin accent grout lines.
    Tiles,
    /// Office wall: accent wainscot below 1 m, dark skirting, panel seams every `scale_m`.
    Panels,
}

/// How a surface looks. Referenced by index from walls, obstacles and regions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Material {
    /// Main colour, sRGB.
    pub base: [u8; 3],
    /// Second colour used by the pattern (mortar, windows, grout, stripes).
    pub accent: [u8; 3],
    /// The pattern.
    pub pattern: Pattern,
    /// Pattern period in metres (0.05..=100).
    pub scale_m: f64,
}

/// A vertical wall: a line segment standing on the floor. Walls are two-sided; `left` is the
/// material seen from the left of `a → b`, `right` from the right, so a room and the corridor
/// outside can look different.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Wall {
    /// First end point (m).
    pub a: Point,
    /// Second end point (m).
    pub b: Point,
    /// Height in metres.
    pub height_m: f64,
    /// Material index seen from the left side of a → b.
    pub left: u32,
    /// Material index seen from the right side.
    pub right: u32,
}

/// A free-standing obstacle on the floor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "shape", rename_all = "snake_case", deny_unknown_fields)]
pub enum Obstacle {
    /// An (optionally rotated) box: furniture, benches, vehicles.
    Box {
        /// Centre (m).
        center: Point,
        /// Half sizes along the box's own x and y (m).
        half_extents: [f64; 2],
        /// Rotation in radians (counter-clockwise).
        #[serde(default)]
        yaw: f64,
        /// Height (m).
        height_m: f64,
        /// Material index.
        material: u32,
        /// True for obstacles added by an adaptation task after the map was recorded; only the
        /// top-view picture uses it (to highlight them).
        #[serde(default)]
        added: bool,
    },
    /// A vertical cylinder: pillars, planters, lamp posts, tree trunks.
    Cylinder {
        /// Centre (m).
        center: Point,
        /// Radius (m).
        radius_m: f64,
        /// Height (m).
        height_m: f64,
        /// Material index.
        material: u32,
        /// See `Box::added`.
        #[serde(default)]
        added: bool,
    },
}

impl Obstacle {
    /// Whether the obstacle was added by an adaptation task.
    pub fn is_added(&self) -> bool {
        match self {
            Obstacle::Box { added, .. } | Obstacle::Cylinder { added, .. } => *added,
        }
    }

    /// Corners of a box obstacle in counter-clockwise order (`None` for cylinders).
    pub fn box_corners(&self) -> Option<[Point; 4]> {
        match self {
            Obstacle::Box { center, half_extents, yaw, .. } => {
                let (s, c) = yaw.sin_cos();
                let local = [
                    [-half_extents[0], -half_extents[1]],
                    [half_extents[0], -half_extents[1]],
                    [half_extents[0], half_extents[1]],
                    [-half_extents[0], half_extents[1]],
                ];
                Some(local.map(|[lx, ly]| [center[0] + c * lx - s * ly, center[1] + s * lx + c * ly]))
            }
            Obstacle::Cylinder { .. } => None,
        }
    }
}

/// An axis-aligned floor area with its own floor (and ceiling) material: a room's carpet, a
/// corridor's tiles, a road's asphalt. Later regions paint over earlier ones.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Region {
    /// Minimum corner (m).
    pub min: Point,
    /// Maximum corner (m).
    pub max: Point,
    /// Floor material index.
    pub floor: u32,
    /// Ceiling material index (indoor); `None` keeps the world's default ceiling.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ceiling: Option<u32>,
}

/// What is above the camera where no wall is seen.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Overhead {
    /// A flat ceiling; walls are clipped to it.
    Ceiling {
        /// Ceiling height (m).
        height_m: f64,
        /// Default ceiling material index (regions may override).
        material: u32,
    },
    /// An open sky, shaded from `horizon` (at eye level) to `zenith`.
    Sky {
        /// Colour straight up.
        zenith: [u8; 3],
        /// Colour at the horizon.
        horizon: [u8; 3],
    },
}

/// Scene-wide lighting, chosen so that depth and orientation are visible in small images.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Lighting {
    /// Horizontal direction the light comes from, degrees counter-clockwise from +x.
    pub light_dir_deg: f64,
    /// Share of light that does not depend on orientation (0..=1).
    pub ambient: f64,
    /// Colour distant surfaces fade to.
    pub fog_color: [u8; 3],
    /// Distance (m) over which visibility drops to 1/e.
    pub fog_distance_m: f64,
}

/// A complete scene. See the module docs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct World {
    /// File format version, [`WORLD_FORMAT_VERSION`].
    pub version: u32,
    /// Scene family.
    pub kind: SceneKind,
    /// Seed the generator used (informational for hand-made worlds).
    pub seed: u64,
    /// Minimum corner of the world bounds (m); all geometry lies inside the bounds.
    pub bounds_min: Point,
    /// Maximum corner of the world bounds (m).
    pub bounds_max: Point,
    /// Material table.
    pub materials: Vec<Material>,
    /// Floor material where no region applies.
    pub default_floor: u32,
    /// Ceiling or sky.
    pub overhead: Overhead,
    /// Lighting and fog.
    pub lighting: Lighting,
    /// Floor regions, painted in order.
    pub regions: Vec<Region>,
    /// Walls.
    pub walls: Vec<Wall>,
    /// Obstacles.
    pub obstacles: Vec<Obstacle>,
}

impl World {
    /// Width and depth of the bounds in metres.
    pub fn extent(&self) -> [f64; 2] {
        [self.bounds_max[0] - self.bounds_min[0], self.bounds_max[1] - self.bounds_min[1]]
    }
}
