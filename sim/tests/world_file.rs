//! World files: exact round trips, and hostile input fails with typed errors, bounded work.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

mod common;

use navifleet_sim::world::{Obstacle, WORLD_FORMAT_VERSION, Wall, World, limits};
use navifleet_sim::worldgen::{WorldGenConfig, generate};
use navifleet_sim::{FileFormat, Scene, SceneKind, SimError};

fn tmp(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(name)
}

#[test]
fn generated_worlds_round_trip_through_json_and_toml() {
    for kind in SceneKind::ALL {
        let w = generate(kind, 3, &WorldGenConfig::default()).unwrap();
        for format in [FileFormat::Json, FileFormat::Toml] {
            let text = w.to_text(format).unwrap();
            assert_eq!(World::from_text(&text, format).unwrap(), w, "{kind:?} {format:?}");
        }
        let path = tmp(&format!("world_{}.json", kind.name()));
        w.save(&path).unwrap();
        assert_eq!(World::load(&path).unwrap(), w);
        let path = tmp(&format!("world_{}.toml", kind.name()));
        w.save(&path).unwrap();
        assert_eq!(World::load(&path).unwrap(), w);
    }
}

fn json(w: &World) -> String {
    w.to_text(FileFormat::Json).unwrap()
}

fn field_of(err: SimError) -> String {
    match err {
        SimError::InvalidWorld { field, .. } => field,
        other => panic!("expected InvalidWorld, got {other}"),
    }
}

#[test]
fn invalid_worlds_name_the_bad_field() {
    let mut w = common::box_room();
    w.walls[2].left = 99;
    assert_eq!(field_of(World::from_text(&json(&w), FileFormat::Json).unwrap_err()), "walls[2].left");

    let mut w = common::box_room();
    w.walls[1].b = [1e300, 0.0];
    assert_eq!(field_of(World::from_text(&json(&w), FileFormat::Json).unwrap_err()), "walls[1].b");

    let mut w = common::room_with_box();
    if let Obstacle::Box { height_m, .. } = &mut w.obstacles[0] {
        *height_m = -1.0;
    }
    assert_eq!(field_of(w.validate().unwrap_err()), "obstacles[0].height_m");

    let mut w = common::box_room();
    w.bounds_max = [5000.0, 10.0];
    assert_eq!(field_of(w.validate().unwrap_err()), "bounds_max");

    let mut w = common::box_room();
    w.walls = vec![w.walls[0].clone(); limits::MAX_WALLS + 1];
    assert_eq!(field_of(w.validate().unwrap_err()), "walls");

    let mut w = common::box_room();
    w.version = WORLD_FORMAT_VERSION + 1;
    assert!(matches!(w.validate(), Err(SimError::UnsupportedVersion { what: "world", .. })));
}

#[test]
fn malformed_text_is_a_format_error_not_a_panic() {
    let text = json(&common::box_room());
    for bad in [
        &text[..text.len() / 2],
        "",
        "null",
        "{\"version\": 1}",
        &text.replacen("\"seed\"", "\"seeed\"", 1),
        &text.replacen("\"walls\"", "\"walls\": [], \"extra\"", 1),
    ] {
        assert!(matches!(World::from_text(bad, FileFormat::Json), Err(SimError::Format { .. })), "{bad:.40}");
    }
    // Deep nesting hits the parser's recursion limit instead of the stack.
    let deep = format!("{}{}", "[".repeat(100_000), "]".repeat(100_000));
    assert!(World::from_text(&deep, FileFormat::Json).is_err());
    let deep_toml = format!("a = {}{}", "[".repeat(100_000), "]".repeat(100_000));
    assert!(World::from_text(&deep_toml, FileFormat::Toml).is_err());
    assert!(World::from_text("version = 1\nkind = \"indoor\"", FileFormat::Toml).is_err());
}

#[test]
fn oversized_files_are_refused_before_parsing() {
    let path = tmp("huge_world.json");
    let f = std::fs::File::create(&path).unwrap();
    f.set_len(navifleet_sim::files::MAX_FILE_BYTES + 1).unwrap();
    assert!(matches!(World::load(&path), Err(SimError::FileTooLarge { .. })));
    assert!(matches!(World::load(&tmp("missing.json")), Err(SimError::Io { .. })));
}

#[test]
fn pathological_geometry_is_refused_by_the_index_budget() {
    // Valid by itself, but 20k walls spanning a 2 km world would need billions of grid entries.
    let mut w = common::box_room();
    w.bounds_max = [2000.0, 2000.0];
    w.walls = (0..20_000)
        .map(|k| Wall {
            a: [0.0, (k % 2000) as f64],
            b: [2000.0, 2000.0 - (k % 2000) as f64],
            height_m: 2.0,
            left: 1,
            right: 1,
        })
        .collect();
    w.validate().unwrap();
    assert!(matches!(Scene::compile(&w), Err(SimError::GridTooLarge { .. })));
}
