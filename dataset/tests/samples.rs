//! Sample construction against hand-computed cases from the spec (§1.3–1.5) and the
//! normalisation numbers of ddbm-vectors.md §5.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests and benches may panic on failure

mod common;

use std::f64::consts::{FRAC_PI_2, PI};
use std::path::PathBuf;

use navifleet_dataset::actions::{self, ActionStats, DIRECTION_BINS};
use navifleet_dataset::image_io::{PixelLayout, encode_jpeg};
use navifleet_dataset::sample::{SampleConfig, plan};
use navifleet_dataset::{
    Dataset, DatasetConfig, DatasetIndex, EpisodeInfo, EpisodeMeta, EpisodeStep, EpisodeWriter, Odom, Source,
    WriterConfig,
};

fn info(id: &str, positions: Vec<[f64; 2]>, yaws: Vec<f64>, spacing: f64) -> EpisodeInfo {
    EpisodeInfo { episode_id: id.into(), path: PathBuf::from(id), positions, yaws, metric_waypoint_spacing: spacing }
}

/// Driving along +x at 0.25 m per step, heading 0.
fn straight(n: usize) -> EpisodeInfo {
    info("straight", (0..n).map(|k| [0.25 * k as f64, 0.0]).collect(), vec![0.0; n], 0.25)
}

fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

#[test]
fn index_ranges_and_context_frames_follow_the_spec() {
    let cfg = SampleConfig::default();
    assert_eq!(cfg.curr_range(20), 3..12);
    assert_eq!(SampleConfig { end_slack: 3, ..cfg.clone() }.curr_range(20), 3..9);
    assert_eq!(SampleConfig { waypoint_spacing: 2, ..cfg.clone() }.curr_range(30), 6..14);
    assert!(cfg.curr_range(11).is_empty());
    let ds = DatasetIndex::new(
        vec![
            straight(20),
            info("short", vec![[0.0; 2]; 11], vec![0.0; 11], 0.25),
            info("b", vec![[0.0; 2]; 13], vec![0.0; 13], 0.25),
        ],
        cfg,
    )
    .unwrap();
    assert_eq!(ds.len(), 9 + 2, "the 11-frame episode yields no sample");
    assert_eq!(ds.total_frames(), 44);
    assert_eq!(ds.locate(0).unwrap(), (0, 3));
    assert_eq!(ds.locate(8).unwrap(), (0, 11));
    assert_eq!(ds.locate(9).unwrap(), (2, 3));
    assert_eq!(ds.sample_id(10).unwrap().to_string(), "b@4");
    assert_eq!(ds.samples_of(1), 9..9);
    assert_eq!(ds.goal(20).unwrap(), (1, 0));
    assert_eq!(ds.goal(43).unwrap(), (2, 12));
    assert!(ds.locate(11).is_err() && ds.goal(44).is_err());
    let p = plan(&ds, 4, 0, 0).unwrap();
    assert_eq!(p.context, vec![4, 5, 6, 7]);
}

#[test]
fn straight_line_gives_unit_steps_forward() {
    let ds = DatasetIndex::new(vec![straight(40)], SampleConfig::default()).unwrap();
    let want: Vec<f32> = (1..=8).flat_map(|k| [k as f32, 0.0]).collect();
    for i in 0..ds.len() {
        let p = plan(&ds, i, 7, 0).unwrap();
        assert!(close(&p.actions, &want, 1e-6), "{:?}", p.actions);
        assert_eq!(p.action_category, 0);
        if !p.goal_is_negative {
            assert!((p.goal_pos[0] - p.distance as f32).abs() < 1e-5 && p.goal_pos[1].abs() < 1e-6);
        }
    }
    // Without normalisation the actions stay in metres.
    let raw =
        DatasetIndex::new(vec![straight(40)], SampleConfig { normalize: false, ..SampleConfig::default() }).unwrap();
    let p = plan(&raw, 0, 7, 0).unwrap();
    assert!(close(&p.actions[..4], &[0.25, 0.0, 0.5, 0.0], 1e-6));
}

#[test]
fn turning_robot_uses_its_own_frame() {
    let n = 30;
    // Facing +y (yaw 90°) while sliding along +x: the motion is to the robot's right.
    let right = info("right", (0..n).map(|k| [0.5 * k as f64, 2.0]).collect(), vec![FRAC_PI_2; n], 0.5);
    // Facing +y while moving along -x: to the left.
    let left = info("left", (0..n).map(|k| [-0.5 * k as f64, 2.0]).collect(), vec![FRAC_PI_2; n], 0.5);
    // Facing 180° while moving along -x: straight ahead.
    let back = info("back", (0..n).map(|k| [-0.5 * k as f64, 0.0]).collect(), vec![PI; n], 0.5);
    // Facing +x while moving along -x: backwards.
    let rev = info("rev", (0..n).map(|k| [-0.5 * k as f64, 0.0]).collect(), vec![0.0; n], 0.5);
    let ds = DatasetIndex::new(vec![right, left, back, rev], SampleConfig::default()).unwrap();
    let expect = [(0.0f32, -1.0f32, 4u8), (0.0, 1.0, 1), (1.0, 0.0, 0), (-1.0, 0.0, 3)];
    for (e, (dx, dy, class)) in expect.iter().enumerate() {
        let p = plan(&ds, ds.samples_of(e).start, 1, 0).unwrap();
        let want: Vec<f32> = (1..=8).flat_map(|k| [dx * k as f32, dy * k as f32]).collect();
        assert!(close(&p.actions, &want, 1e-5), "episode {e}: {:?}", p.actions);
        assert_eq!(p.action_category, *class, "episode {e}");
    }
    // A quarter circle of radius 1 (0.1 m spacing): pose 0 at (1, 0) heading 90°.
    let th: Vec<f64> = (0..n).map(|k| k as f64 * PI / 16.0).collect();
    let circle = info(
        "circle",
        th.iter().map(|t| [t.cos(), t.sin()]).collect(),
        th.iter().map(|t| t + FRAC_PI_2).collect(),
        0.1,
    );
    let (a, _) = actions::compute_actions(&circle.positions, &circle.yaws, 0, 0, 8, 1, Some(0.1));
    // Waypoint k in the robot frame: (sin θk, 1 − cos θk)... rotated so +x is the heading:
    // forward = sin θ, left = 1 − cos θ, divided by 0.1.
    for k in 1..=8 {
        let t = k as f64 * PI / 16.0;
        assert!((a[2 * (k - 1)] as f64 - t.sin() / 0.1).abs() < 1e-5);
        assert!((a[2 * (k - 1) + 1] as f64 - (1.0 - t.cos()) / 0.1).abs() < 1e-5);
    }
    // Last waypoint at θ = 90°: (10, 10) → 45° → class 0.
    assert_eq!(actions::direction_class([a[14], a[15]], &DIRECTION_BINS), 0);
}

#[test]
fn trajectory_end_repeats_the_last_pose() {
    let e = straight(10);
    let (a, goal) = actions::compute_actions(&e.positions, &e.yaws, 5, 30, 8, 1, Some(0.25));
    let want: Vec<f32> = [1, 2, 3, 4, 4, 4, 4, 4].iter().flat_map(|&k| [k as f32, 0.0]).collect();
    assert!(close(&a, &want, 1e-6), "{a:?}");
    assert!((goal[0] - 4.0).abs() < 1e-6, "goal clamps to the last frame: {goal:?}");
    // With stride 2 the slice positions[4:21:2] ends at frame 8, which is repeated.
    let (a, _) = actions::compute_actions(&e.positions, &e.yaws, 4, 4, 8, 2, Some(0.5));
    let want: Vec<f32> = [1, 2, 2, 2, 2, 2, 2, 2].iter().flat_map(|&k| [k as f32, 0.0]).collect();
    assert!(close(&a, &want, 1e-6), "{a:?}");
}

#[test]
fn goal_distances_masks_and_negatives() {
    let other = info("other", (0..50).map(|k| [0.0, k as f64]).collect(), vec![0.0; 50], 0.25);
    let ds = DatasetIndex::new(vec![straight(60), other], SampleConfig::default()).unwrap();
    let mut seen = [0usize; 21];
    let (mut negatives, mut to_other, mut total) = (0, 0, 0);
    for epoch in 0..40 {
        for i in ds.samples_of(0) {
            let p = plan(&ds, i, 3, epoch).unwrap();
            let curr = *p.context.last().unwrap();
            let max_goal = 20.min(60 - curr - 1);
            total += 1;
            if p.goal_is_negative {
                negatives += 1;
                assert_eq!(p.distance, 20);
                assert_eq!(p.action_mask, 0.0);
                to_other += usize::from(p.goal_episode == 1);
            } else {
                let d = p.distance as usize;
                assert!((1..=max_goal).contains(&d), "distance {d} > {max_goal}");
                assert_eq!((p.goal_episode, p.goal_frame), (0, curr + d));
                let want = if d > 3 && d < 20 { 1.0 } else { 0.0 };
                assert_eq!(p.action_mask, want, "distance {d}");
                seen[d] += 1;
            }
        }
    }
    // Every distance 1..=20 occurs; negatives are ~1/21 of the draws.
    assert!(seen[1..].iter().all(|&c| c > 0), "{seen:?}");
    let rate = negatives as f64 / total as f64;
    assert!((0.03..0.07).contains(&rate), "negative rate {rate}");
    // Negatives come from the whole dataset (the other episode has 50 of 110 frames).
    assert!(to_other > 0 && to_other < negatives, "{to_other}/{negatives}");
}

#[test]
fn plans_are_deterministic_per_seed_epoch_episode_and_curr() {
    let a = DatasetIndex::new(vec![straight(60), straight2()], SampleConfig::default()).unwrap();
    // The same episode at another position in the dataset gives the same sample.
    let b = DatasetIndex::new(vec![straight2(), straight(60)], SampleConfig::default()).unwrap();
    let pa = plan(&a, 5, 9, 2).unwrap();
    let pb = plan(&b, b.samples_of(1).start + 5, 9, 2).unwrap();
    assert_eq!(pa.id, pb.id);
    assert_eq!((pa.distance, pa.goal_is_negative), (pb.distance, pb.goal_is_negative));
    assert_eq!(pa, plan(&a, 5, 9, 2).unwrap());
    let differs = (0..a.len()).any(|i| plan(&a, i, 9, 2).unwrap().distance != plan(&a, i, 9, 3).unwrap().distance);
    assert!(differs, "epochs must reshuffle goals");
}

fn straight2() -> EpisodeInfo {
    EpisodeInfo { episode_id: "second".into(), ..straight(30) }
}

#[test]
fn action_normalisation_matches_ddbm_vectors_section_5() {
    let actions = [1.0, 0.0, 2.0, 0.1, 3.0, 0.3, 3.9, 0.6, 4.8, 1.0, 5.6, 1.5, 6.3, 2.1, 6.9, 2.8];
    let deltas = [1.0, 0.0, 1.0, 0.1, 1.0, 0.2, 0.9, 0.3, 0.9, 0.4, 0.8, 0.5, 0.7, 0.6, 0.6, 0.7];
    let normalized = [
        -0.0666667, 0.0, -0.0666667, 0.025, -0.0666667, 0.05, -0.0933333, 0.075, -0.0933333, 0.1, -0.12, 0.125,
        -0.146667, 0.15, -0.173333, 0.175,
    ];
    let stats = ActionStats::default();
    let d = actions::get_delta(&actions);
    assert!(close(&d, &deltas, 1e-6), "{d:?}");
    let n = actions::normalize_deltas(&d, &stats);
    assert!(close(&n, &normalized, 1e-6), "{n:?}");
    let back = actions::deltas_to_actions(&n, &stats);
    assert!(close(&back, &actions, 1e-5), "{back:?}");
    let zeros = actions::deltas_to_actions(&[0.0; 16], &stats);
    let want: Vec<f32> = (1..=8).flat_map(|k| [1.25 * k as f32, 0.0]).collect();
    assert!(close(&zeros, &want, 1e-5), "{zeros:?}");
}

/// A solid-colour 160×120 JPEG whose red channel encodes the frame number.
fn coded_jpeg(i: usize) -> Vec<u8> {
    let px: Vec<u8> = (0..160 * 120).flat_map(|_| [(i * 10) as u8, 100, 50]).collect();
    encode_jpeg(&px, 160, 120, PixelLayout::Rgb8, 95).unwrap()
}

#[test]
fn dataset_builds_uint8_chw_samples_from_episode_files() {
    let dir = tempfile::tempdir().unwrap();
    let mut paths = Vec::new();
    for (id, n) in [("ep-a", 20usize), ("ep-b", 14)] {
        let path = dir.path().join(format!("{id}.mcap"));
        let mut w =
            EpisodeWriter::create(&path, EpisodeMeta::new(id, Source::SimExpert, 0.25, 4.0), WriterConfig::default())
                .unwrap();
        for i in 0..n {
            let odom = Odom { x: 0.25 * i as f64, ..Odom::default() };
            w.add_step(&EpisodeStep {
                stamp_ns: i as u64 * 250_000_000,
                jpeg: coded_jpeg(i),
                odom,
                cmd: None,
                policy: None,
            })
            .unwrap();
        }
        paths.push(w.finish(None).unwrap().path);
    }
    let mut ds = Dataset::open(&paths, DatasetConfig::default()).unwrap();
    assert_eq!(ds.len(), 9 + 3);
    let hw = 96 * 96;
    for i in 0..ds.len() {
        let s = ds.get(i, 0).unwrap();
        assert_eq!(s.obs_images.len(), 4 * 3 * hw);
        assert_eq!(s.goal_image.len(), 3 * hw);
        assert_eq!(s.actions.len(), 16);
        let curr = s.id.curr as usize;
        // Oldest first: context image k is frame curr - 3 + k (red = 10·frame).
        for k in 0..4 {
            let red = s.obs_images[k * 3 * hw + hw / 2 + 48] as i32;
            let want = ((curr - 3 + k) * 10) as i32;
            assert!((red - want).abs() <= 3, "sample {i} context {k}: red {red}, want {want}");
            let green = s.obs_images[k * 3 * hw + hw + hw / 2] as i32;
            assert!((green - 100).abs() <= 3);
        }
        let p = ds.plan(i, 0).unwrap();
        let red = s.goal_image[hw / 2 + 48] as i32;
        assert!((red - (p.goal_frame * 10) as i32).abs() <= 3);
        assert_eq!(ds.get(i, 0).unwrap(), s, "cached rebuild is identical");
    }
    // A fork (one per worker thread) builds the same samples.
    let mut fork = ds.fork();
    assert_eq!(fork.get(5, 1).unwrap(), ds.get(5, 1).unwrap());
    // Other model sizes.
    let cfg = DatasetConfig {
        sample: SampleConfig {
            image_size: navifleet_dataset::ImageSize { width: 64, height: 48 },
            ..SampleConfig::default()
        },
        ..DatasetConfig::default()
    };
    let mut small = Dataset::open(&paths, cfg).unwrap();
    let s = small.get(0, 0).unwrap();
    assert_eq!((s.obs_images.len(), s.goal_image.len()), (4 * 3 * 64 * 48, 3 * 64 * 48));
}
