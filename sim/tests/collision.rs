//! Collisions: a wall stops the robot at contact, once per contact event, never inside.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

mod common;

use navifleet_sim::{Command, Pose2, Robot, RobotConfig, Scene};

fn drive(robot: &mut Robot, scene: &Scene, cfg: &RobotConfig, cmd: Command, steps: usize) -> u32 {
    let mut events = 0;
    for _ in 0..steps {
        let r = robot.step(scene, cfg, cmd);
        events += r.collided as u32;
        // The body never overlaps a surface.
        assert!(scene.clearance(robot.pose.point(), 1.0) >= cfg.radius_m - 1e-4);
    }
    events
}

#[test]
fn driving_into_a_wall_counts_one_collision_and_stops_at_contact() {
    let scene = Scene::compile(&common::box_room()).unwrap();
    let cfg = RobotConfig::default();
    // Facing the x = 10 wall from 2 m away.
    let mut robot = Robot::new(&scene, &cfg, Pose2::new(8.0, 5.0, 0.0)).unwrap();
    let events = drive(&mut robot, &scene, &cfg, Command { v: 0.3, w: 0.0 }, 60);
    assert_eq!(events, 1);
    assert_eq!(robot.collisions, 1);
    assert!(robot.in_contact);
    let gap = 10.0 - robot.pose.x;
    assert!(gap >= cfg.radius_m - 1e-4 && gap <= cfg.radius_m + 0.01, "stopped {gap} m from the wall");
    assert!((robot.pose.y - 5.0).abs() < 1e-9, "not pushed sideways");
    // The odometer counts only the distance actually driven (about 1.8 m).
    assert!((robot.odometer_m - (2.0 - cfg.radius_m)).abs() < 0.02);

    // Pushing on does not count again and does not move the robot.
    let x = robot.pose.x;
    assert_eq!(drive(&mut robot, &scene, &cfg, Command { v: 0.3, w: 0.0 }, 20), 0);
    assert!((robot.pose.x - x).abs() < 1e-6);

    // Turn around, back off, come back: a second event.
    drive(&mut robot, &scene, &cfg, Command { v: 0.0, w: 0.4 }, 32);
    drive(&mut robot, &scene, &cfg, Command { v: 0.3, w: 0.0 }, 8);
    assert!(!robot.in_contact);
    drive(&mut robot, &scene, &cfg, Command { v: 0.0, w: 0.4 }, 32);
    assert_eq!(drive(&mut robot, &scene, &cfg, Command { v: 0.3, w: 0.0 }, 40), 1);
    assert_eq!(robot.collisions, 2);
}

#[test]
fn grazing_along_a_wall_is_one_event_and_turning_in_contact_is_free() {
    let scene = Scene::compile(&common::box_room()).unwrap();
    let cfg = RobotConfig::default();
    // Heading slightly into the y = 0 wall while driving along it.
    let mut robot = Robot::new(&scene, &cfg, Pose2::new(2.0, 0.5, -0.3)).unwrap();
    let events = drive(&mut robot, &scene, &cfg, Command { v: 0.3, w: 0.0 }, 40);
    assert_eq!(events, 1);
    // Rotating in place while touching never collides (the body is a disc).
    assert_eq!(drive(&mut robot, &scene, &cfg, Command { v: 0.0, w: 0.4 }, 40), 0);
}

#[test]
fn obstacles_block_like_walls_and_starts_inside_are_rejected() {
    let scene = Scene::compile(&common::room_with_box()).unwrap();
    let cfg = RobotConfig::default();
    let mut robot = Robot::new(&scene, &cfg, Pose2::new(3.0, 5.0, 0.0)).unwrap();
    assert_eq!(drive(&mut robot, &scene, &cfg, Command { v: 0.3, w: 0.0 }, 60), 1);
    assert!((5.5 - robot.pose.x - cfg.radius_m).abs() < 0.01);
    assert!(Robot::new(&scene, &cfg, Pose2::new(6.0, 5.0, 0.0)).is_err());
    assert!(Robot::new(&scene, &cfg, Pose2::new(9.9, 5.0, 0.0)).is_err());
}

#[test]
fn commands_are_clipped_to_the_limits() {
    let cfg = RobotConfig::default();
    let c = cfg.clip(Command { v: 5.0, w: -3.0 });
    assert_eq!(c, Command { v: 0.3, w: -0.4 });
    assert_eq!(cfg.clip(Command { v: f64::NAN, w: -0.1 }), Command { v: 0.0, w: -0.1 });
    assert_eq!(cfg.clip(Command { v: -1.0, w: 0.0 }).v, 0.0);
}
