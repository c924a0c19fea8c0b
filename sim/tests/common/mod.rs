//! Shared helpers for the integration tests: small hand-made worlds with known geometry.
#![allow(dead_code)]

use navifleet_sim::world::{
    Lighting, Material, Obstacle, Overhead, Pattern, Region, SceneKind, WORLD_FORMAT_VERSION, Wall, World,
};

pub const RED: [u8; 3] = [200, 40, 40];
pub const BLUE: [u8; 3] = [40, 40, 200];
pub const GREY: [u8; 3] = [128, 128, 128];
pub const GREEN: [u8; 3] = [40, 200, 40];

fn plain(c: [u8; 3]) -> Material {
    Material { base: c, accent: c, pattern: Pattern::Plain, scale_m: 1.0 }
}

/// A 10 m x 10 m walled room: material 0 grey (floor/ceiling), 1 red walls, 2 blue, 3 green.
/// Light comes from +y so the +x wall (seen from inside, normal -x) gets a fixed shade.
pub fn box_room() -> World {
    let h = 2.5;
    let c = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]];
    let walls = (0..4).map(|k| Wall { a: c[k], b: c[(k + 1) % 4], height_m: h, left: 1, right: 1 }).collect();
    World {
        version: WORLD_FORMAT_VERSION,
        kind: SceneKind::Indoor,
        seed: 0,
        bounds_min: [0.0, 0.0],
        bounds_max: [10.0, 10.0],
        materials: vec![plain(GREY), plain(RED), plain(BLUE), plain(GREEN)],
        default_floor: 0,
        overhead: Overhead::Ceiling { height_m: h, material: 0 },
        lighting: Lighting { light_dir_deg: 90.0, ambient: 0.5, fog_color: [0, 0, 0], fog_distance_m: 1000.0 },
        regions: vec![Region { min: [0.0, 0.0], max: [5.0, 10.0], floor: 3, ceiling: None }],
        walls,
        obstacles: Vec::new(),
    }
}

/// `box_room` with a low blue box at (6, 5) (0.5 m half size, 0.4 m tall).
pub fn room_with_box() -> World {
    let mut w = box_room();
    w.obstacles.push(Obstacle::Box {
        center: [6.0, 5.0],
        half_extents: [0.5, 0.5],
        yaw: 0.0,
        height_m: 0.4,
        material: 2,
        added: false,
    });
    w
}
