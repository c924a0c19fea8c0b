//! The commented default config file stays in sync with the built-in defaults; bad values name
//! their field.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

use navifleet_sim::{FileFormat, SimConfig, SimError};

#[test]
fn default_file_matches_defaults() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/default.toml");
    assert_eq!(SimConfig::load(&path).unwrap(), SimConfig::default());
    SimConfig::default().validate().unwrap();
}

#[test]
fn partial_files_take_defaults_and_unknown_keys_fail() {
    let c = SimConfig::from_text("[robot]\nmax_v = 0.5\n", FileFormat::Toml).unwrap();
    assert_eq!(c.robot.max_v, 0.5);
    assert_eq!(c.camera, SimConfig::default().camera);
    assert!(matches!(SimConfig::from_text("[robot]\nmax_vel = 0.5\n", FileFormat::Toml), Err(SimError::Format { .. })));
    assert!(SimConfig::from_text("[rob0t]\n", FileFormat::Toml).is_err());
}

#[test]
fn bad_values_name_the_field() {
    for (text, field) in [
        ("[robot]\nmax_v = -1.0\n", "robot.max_v"),
        ("[camera]\nwidth = 2\n", "camera.width"),
        ("[tasks]\nroute_length_m = [50.0, 10.0]\n", "tasks.route_length_m[1]"),
        ("[worldgen.outdoor]\nblocks = [0, 4]\n", "worldgen.outdoor.blocks"),
        ("[planner]\nresolution_m = 0.0\n", "planner.resolution_m"),
    ] {
        match SimConfig::from_text(text, FileFormat::Toml) {
            Err(SimError::InvalidConfig { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{text}: {other:?}"),
        }
    }
}
