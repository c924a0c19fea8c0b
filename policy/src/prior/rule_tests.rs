// Panicking on an unexpected error is what a test should do.
#![allow(clippy::unwrap_used)]

use burn::tensor::{Device, TensorData};
use rand::SeedableRng;
use rand::rngs::StdRng;

use super::*;

const LEN: usize = 8;

fn prior(fixed_axes: bool) -> RulePrior {
    let mut config = RulePriorConfig::reference();
    config.fixed_axes = fixed_axes;
    RulePrior::new(config, ActionStats::reference()).unwrap()
}

fn one_hot(class: usize) -> Vec<f32> {
    (0..5).map(|i| if i == class { 1.0 } else { 0.0 }).collect()
}

/// Samples `n` trajectories of one confident class with L_mean = 10 (std_len 1 at p = 1, so L > 0)
/// and returns their end points in robot-frame positions.
fn end_points(p: &RulePrior, class: usize, n: usize) -> Vec<[f32; 2]> {
    let probs: Vec<f32> = (0..n).flat_map(|_| one_hot(class)).collect();
    let coords: Vec<f32> = (0..n).flat_map(|_| [6.0, 8.0]).collect();
    let nd = p.sample(&probs, &coords, LEN, &mut StdRng::seed_from_u64(11)).unwrap();
    let stats = ActionStats::reference();
    nd.chunks_exact(LEN * 2)
        .map(|row| {
            let pos = stats.unnormalize_slice(row);
            [pos[2 * LEN - 2], pos[2 * LEN - 1]]
        })
        .collect()
}

fn angle_deg([x, y]: [f32; 2]) -> f32 {
    y.atan2(x).to_degrees()
}

#[test]
fn points_lie_on_the_reference_parabola() {
    for fixed_axes in [false, true] {
        let p = prior(fixed_axes);
        let mut rng = StdRng::seed_from_u64(3);
        for i in 0..200 {
            let probs = [0.1, 0.3, 0.2, 0.15, 0.25];
            let draw = p.draw(&probs, 2.0 + (i % 5) as f64, &mut rng).unwrap();
            let [x_e, y_e] = draw.end;
            if x_e.abs() < 1e-3 {
                continue;
            }
            // The reference's own formula, valid away from x_e = 0.
            let h = draw.h_ratio * x_e;
            let a = y_e / (x_e * (x_e - 2.0 * h));
            let k = -a * h * h;
            let pos = p.positions(&draw, LEN);
            for (j, pt) in pos.chunks_exact(2).enumerate() {
                let x = x_e * j as f64 / (LEN - 1) as f64;
                let y = a * (x - h).powi(2) + k;
                let want = if fixed_axes { [x, y] } else { [y, x] };
                for d in 0..2 {
                    let tol = 1e-4 * (1.0 + want[d].abs());
                    assert!((f64::from(pt[d]) - want[d]).abs() < tol, "{draw:?} point {j}: {pt:?} vs {want:?}");
                }
            }
            let first = [pos[0], pos[1]];
            let last = [pos[2 * LEN - 2], pos[2 * LEN - 1]];
            assert_eq!(first, [0.0, 0.0]);
            let end = if fixed_axes { [x_e, y_e] } else { [y_e, x_e] };
            assert!((f64::from(last[0]) - end[0]).abs() < 1e-5 && (f64::from(last[1]) - end[1]).abs() < 1e-5);
        }
    }
}

#[test]
fn first_delta_is_the_origin() {
    let p = prior(false);
    let probs: Vec<f32> = (0..32).flat_map(|_| [0.2f32; 5]).collect();
    let coords: Vec<f32> = (0..32).flat_map(|i| [0.1 * i as f32, -0.3]).collect();
    let nd = p.sample(&probs, &coords, LEN, &mut StdRng::seed_from_u64(1)).unwrap();
    assert_eq!(nd.len(), 32 * LEN * 2);
    for row in nd.chunks_exact(LEN * 2) {
        assert!((row[0] + 1.0 / 3.0).abs() < 1e-6 && row[1].abs() < 1e-6, "{:?}", &row[..2]);
    }
    assert!(nd.iter().all(|v| v.is_finite()));
}

#[test]
fn swap_turns_left_into_straight_ahead() {
    for end in end_points(&prior(false), 1, 50) {
        assert!(end[0] > 0.0 && angle_deg(end).abs() < 20.0, "class 1 with the swap: {end:?}");
    }
    for end in end_points(&prior(true), 1, 50) {
        assert!(end[1] > 0.0 && (angle_deg(end) - 90.0).abs() < 20.0, "class 1, fixed axes: {end:?}");
    }
}

#[test]
fn swap_turns_ahead_right_into_back_left() {
    for end in end_points(&prior(false), 4, 50) {
        assert!((angle_deg(end) - 135.0).abs() < 20.0, "class 4 with the swap: {end:?}");
    }
    for end in end_points(&prior(true), 4, 50) {
        assert!((angle_deg(end) + 45.0).abs() < 20.0, "class 4, fixed axes: {end:?}");
    }
}

#[test]
fn intermediate_points_move_forward_with_the_swap() {
    // Class 1 with the swap: the parabola value is the forward axis and grows monotonically.
    let p = prior(false);
    let nd = p.sample(&one_hot(1), &[6.0, 8.0], LEN, &mut StdRng::seed_from_u64(5)).unwrap();
    let pos = ActionStats::reference().unnormalize_slice(&nd);
    for w in pos.chunks_exact(2).collect::<Vec<_>>().windows(2) {
        assert!(w[1][0] >= w[0][0] - 1e-5, "{pos:?}");
    }
}

#[test]
fn degenerate_end_points_stay_finite() {
    let p = prior(true);
    for end in [[0.0, 1.0], [0.0, -1.0], [-0.0, 0.0], [1e-300, 3.0], [0.0, 0.0]] {
        for h_ratio in [1.0, 1.999, 0.25, 0.374] {
            let draw = RuleDraw { category: 1, end, h_ratio };
            let pos = p.positions(&draw, LEN);
            assert!(pos.iter().all(|v| v.is_finite()), "{draw:?}: {pos:?}");
            assert_eq!(pos[2 * LEN - 1], end[1] as f32, "{draw:?} must end at y_e");
        }
    }
    assert_eq!(p.positions(&RuleDraw { category: 0, end: [1.0, 1.0], h_ratio: 1.5 }, 1), vec![0.0, 0.0]);
}

#[test]
fn categories_follow_the_probabilities() {
    let mut rng = StdRng::seed_from_u64(9);
    let mut counts = [0usize; 5];
    for _ in 0..4000 {
        counts[categorical(&[0.25, 0.0, 0.75, 0.0, 0.0], &mut rng).unwrap()] += 1;
    }
    assert_eq!(counts[1] + counts[3] + counts[4], 0, "{counts:?}");
    assert!((counts[2] as f64 / 4000.0 - 0.75).abs() < 0.03, "{counts:?}");
    // Unnormalised weights are accepted, as by torch.multinomial.
    assert_eq!(categorical(&[0.0, 0.0, 3.0, 0.0, 0.0], &mut rng).unwrap(), 2);
}

#[test]
fn seeded_samples_repeat_and_tensor_path_agrees() {
    let p = prior(false);
    let probs = [0.1f32, 0.2, 0.3, 0.2, 0.2, 0.6, 0.1, 0.1, 0.1, 0.1];
    let coords = [0.5f32, 0.2, -0.1, 0.4];
    let a = p.sample(&probs, &coords, LEN, &mut StdRng::seed_from_u64(4)).unwrap();
    let b = p.sample(&probs, &coords, LEN, &mut StdRng::seed_from_u64(4)).unwrap();
    assert_eq!(a, b);

    let dev = Device::flex();
    let probs_t = Tensor::<2>::from_data(TensorData::new(probs.to_vec(), [2, 5]), &dev);
    // Only the last row of coords matters.
    let mut full = vec![9.0f32; 2 * LEN * 2];
    full[2 * LEN - 2..2 * LEN].copy_from_slice(&coords[..2]);
    full[4 * LEN - 2..].copy_from_slice(&coords[2..]);
    let coords_t = Tensor::<3>::from_data(TensorData::new(full, [2, LEN, 2]), &dev);
    let t = p.sample_tensor(probs_t, coords_t, &mut StdRng::seed_from_u64(4)).unwrap();
    assert_eq!(t.dims(), [2, LEN, 2]);
    assert_eq!(t.try_into_vec_as::<f32>().unwrap(), a);
}

#[test]
fn bad_inputs_are_refused() {
    let p = prior(false);
    let mut rng = StdRng::seed_from_u64(0);
    let shape = |e: PolicyError| matches!(e, PolicyError::Shape { .. });
    assert!(shape(p.sample(&[0.2; 4], &[0.0, 0.0], LEN, &mut rng).unwrap_err()));
    assert!(shape(p.sample(&[0.2; 5], &[0.0, 0.0, 1.0], LEN, &mut rng).unwrap_err()));
    assert!(shape(p.sample(&[0.2; 5], &[0.0, 0.0], 0, &mut rng).unwrap_err()));
    assert!(p.sample(&[f32::NAN, 0.2, 0.2, 0.2, 0.2], &[0.0, 0.0], LEN, &mut rng).is_err());
    assert!(p.sample(&[0.0; 5], &[0.0, 0.0], LEN, &mut rng).is_err());
    assert!(p.sample(&[0.2; 5], &[f32::INFINITY, 0.0], LEN, &mut rng).is_err());
    let mut bad = RulePriorConfig::reference();
    bad.angle_ranges.pop();
    assert!(RulePrior::new(bad, ActionStats::reference()).is_err());
}

#[test]
fn direction_classes_match_the_dataset_labels() {
    let r = RulePriorConfig::reference().angle_ranges;
    assert_eq!(direction_class([1.0, 0.0], &r), 0);
    assert_eq!(direction_class([0.0, 0.0], &r), 0, "atan2(0, 0) = 0");
    assert_eq!(direction_class([1.0, -0.0], &r), 0, "−0° is not negative");
    assert_eq!(direction_class([1.0, 1.0], &r), 0);
    assert_eq!(direction_class([0.0, 1.0], &r), 1);
    assert_eq!(direction_class([-1.0, 1.0], &r), 2);
    assert_eq!(direction_class([-1.0, 0.0], &r), 3, "180° opens class 3");
    assert_eq!(direction_class([-1.0, -0.0], &r), 3, "atan2(−0, −1) = −180° → 180°");
    assert_eq!(direction_class([-1.0, -1.0], &r), 3);
    assert_eq!(direction_class([0.0, -1.0], &r), 4, "−90° → 270°");
    assert_eq!(direction_class([1.0, -1e-3], &r), 4);
    assert_eq!(angle_class(67.5, &r), 1);
    assert_eq!(angle_class(67.499, &r), 0);
    assert_eq!(angle_class(112.5, &r), 2);
    assert_eq!(angle_class(359.9, &r), 4);
    assert_eq!(angle_class(-0.1, &r), 4);
    assert_eq!(angle_class(-90.0, &r), 4);
    assert_eq!(angle_class(-135.0, &r), 3);
    assert_eq!(angle_class(360.0, &r), 4, "no bin matches: the last class");
    assert_eq!(angle_class(-1e-14, &r), 4, "rounds to 360.0");
    assert_eq!(angle_class(f64::NAN, &r), 4);
    assert_eq!(angle_class(10.0, &[]), 0);
}

#[test]
fn states_loss_matches_hand_values() {
    let p = prior(false);
    let dev = Device::flex();
    let logits = Tensor::<2>::zeros([3, 5], &dev);
    let naction = Tensor::<3>::zeros([3, LEN, 2], &dev);
    let coords = naction.clone().add_scalar(0.5);
    let cat = Tensor::<1, Int>::from_data(TensorData::new(vec![0i64, 2, 4], [3]), &dev);
    let loss = p.loss(logits.clone(), coords, cat.clone(), naction.clone()).unwrap();
    let want = -(0.2f64 + 1e-8).ln() + 0.25;
    let got = f64::from(loss.into_scalar::<f32>());
    assert!((got - want).abs() < 1e-5, "{got} vs {want}");

    // A confidently wrong class is capped by the +1e-8.
    let wrong = Tensor::<2>::from_data(TensorData::new(vec![100.0f32, 0., 0., 0., 0.], [1, 5]), &dev);
    let one = Tensor::<1, Int>::from_data(TensorData::new(vec![1i64], [1]), &dev);
    let z = Tensor::<3>::zeros([1, LEN, 2], &dev);
    let capped = f64::from(p.loss(wrong, z.clone(), one, z).unwrap().into_scalar::<f32>());
    assert!((capped + (1e-8f64).ln()).abs() < 0.05, "{capped}");

    let e = p.loss(logits, naction.clone().narrow(1, 0, 4), cat, naction).unwrap_err();
    assert!(matches!(e, PolicyError::Shape { .. }), "{e}");
}
