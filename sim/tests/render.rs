//! Renderer: geometry lands where the camera model says, buffers are checked, places differ.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

mod common;

use navifleet_sim::{CameraConfig, Pose2, Renderer, Scene, SimError};

fn px(img: &[u8], w: usize, x: usize, y: usize) -> [u8; 3] {
    let i = (y * w + x) * 3;
    [img[i], img[i + 1], img[i + 2]]
}

#[test]
fn walls_floor_and_ceiling_land_on_the_expected_rows() {
    let scene = Scene::compile(&common::box_room()).unwrap();
    let cam = CameraConfig::default();
    let mut r = Renderer::new(&cam).unwrap();
    // 5.5 m from the x = 0 wall, looking at it; the floor just ahead is the green region (x < 5).
    let img = r.render(&scene, Pose2::new(5.5, 5.0, std::f64::consts::PI));
    assert_eq!(img.len(), 96 * 96 * 3);
    // With a 90 degree FOV, f = 48 px; the wall base is at cy + f * 0.5 / 5.5 = 48 + 4.4 rows and
    // its top at 48 - f * 2.0 / 5.5 = 48 - 17.5 rows.
    let wall = px(&img, 96, 48, 48);
    assert!(wall[0] > 2 * wall[1] && wall[0] > 2 * wall[2], "centre is red wall: {wall:?}");
    assert_eq!(px(&img, 96, 48, 35), wall, "wall is uniformly shaded");
    let ceiling = px(&img, 96, 48, 5);
    assert!(ceiling[0].abs_diff(ceiling[1]) < 8, "grey ceiling above the wall: {ceiling:?}");
    let floor = px(&img, 96, 48, 90);
    assert!(floor[1] > floor[0] && floor[1] > floor[2], "green floor region near the robot: {floor:?}");
}

#[test]
fn short_obstacles_occlude_only_the_lower_part_of_the_wall() {
    let scene = Scene::compile(&common::room_with_box()).unwrap();
    let mut r = Renderer::new(&CameraConfig::default()).unwrap();
    let img = r.render(&scene, Pose2::new(3.0, 5.0, 0.0));
    // The 0.4 m box (front face 2.5 m away) is below the 0.5 m camera: it covers rows 50..57,
    // below the horizon only.
    let low = px(&img, 96, 48, 54);
    assert!(low[2] > 2 * low[0], "blue box in front: {low:?}");
    let high = px(&img, 96, 48, 40);
    assert!(high[0] > 2 * high[2], "red wall above it: {high:?}");
}

#[test]
fn render_into_checks_the_buffer_and_does_not_depend_on_history() {
    let scene = Scene::compile(&common::box_room()).unwrap();
    let cam = CameraConfig { width: 160, height: 120, ..CameraConfig::default() };
    let mut r = Renderer::new(&cam).unwrap();
    let mut small = vec![0u8; 10];
    assert!(matches!(
        r.render_into(&scene, Pose2::default(), &mut small),
        Err(SimError::BufferSize { got: 10, need: 57600 })
    ));
    let a = r.render(&scene, Pose2::new(5.0, 5.0, 0.3));
    let _ = r.render(&scene, Pose2::new(2.0, 7.0, 2.0));
    let mut b = vec![0u8; cam.frame_len()];
    r.render_into(&scene, Pose2::new(5.0, 5.0, 0.3), &mut b).unwrap();
    assert_eq!(a, b);
}

#[test]
fn camera_config_errors_name_the_field() {
    let bad = CameraConfig { hfov_deg: 5.0, ..CameraConfig::default() };
    let err = Renderer::new(&bad).unwrap_err().to_string();
    assert!(err.contains("camera.hfov_deg"), "{err}");
}
