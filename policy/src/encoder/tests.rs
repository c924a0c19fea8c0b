//! Tests of the assembled `VisionEncoder`: parameter counts, masking,
//! composition of the public pieces, pooling, dropout behaviour and shape errors.

#![allow(clippy::unwrap_used)] // a panic in a test is its failure report

use burn::module::Module;
use burn::tensor::{Bool, Device, Distribution, Tensor, TensorData};

use super::*;
use crate::config::PolicyConfig;

const F: usize = 4;

fn max_diff(a: &Tensor<2>, b: &Tensor<2>) -> f32 {
    let (a, b) = (a.try_to_vec_as::<f32>().unwrap(), b.try_to_vec_as::<f32>().unwrap());
    assert_eq!(a.len(), b.len());
    a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn images(b: usize, c: usize, side: usize, dev: &Device) -> Tensor<4> {
    Tensor::random([b, c, side, side], Distribution::Normal(0.0, 1.0), dev)
}

fn mask(values: &[f32], dev: &Device) -> Tensor<1> {
    Tensor::from_data(TensorData::new(values.to_vec(), [values.len()]), dev)
}

fn small(dev: &Device) -> VisionEncoder {
    PolicyConfig::small().encoder.try_init(F, dev).unwrap()
}

#[test]
fn reference_parameter_counts() {
    let enc = PolicyConfig::reference().encoder.init(F, &Device::flex());
    assert_eq!(enc.obs_encoder.num_params(), 4_007_548);
    assert_eq!(enc.goal_encoder.num_params(), 4_008_412);
    assert_eq!(enc.compress_obs_enc.num_params(), 327_936);
    assert_eq!(enc.compress_goal_enc.num_params(), 327_936);
    assert_eq!(enc.sa_encoder.num_params(), 3_159_040);
    assert_eq!(enc.positional_encoding.num_params(), 0);
    assert_eq!(enc.num_params(), 11_830_872);
}

#[test]
fn small_preset_has_625_360_params_and_the_right_output_shape() {
    let dev = Device::flex();
    let enc = small(&dev);
    // Backbones 97,680 + 98,112, projections 2 × 16,512, transformer 2 × 198,272.
    assert_eq!(enc.num_params(), 625_360);
    let c = enc.try_forward(images(2, 3 * F, 96, &dev), images(2, 3, 96, &dev), mask(&[0.0, 1.0], &dev)).unwrap();
    assert_eq!(c.dims(), [2, 128]);
}

#[test]
fn a_masked_goal_has_no_influence_and_an_unmasked_one_has() {
    let dev = Device::flex();
    let enc = small(&dev);
    let obs = images(2, 3 * F, 64, &dev);
    let (g1, g2) = (images(2, 3, 64, &dev), images(2, 3, 64, &dev));
    let c = |g: &Tensor<4>, m: &[f32]| enc.try_forward(obs.clone(), g.clone(), mask(m, &dev)).unwrap();
    assert_eq!(max_diff(&c(&g1, &[1.0, 1.0]), &c(&g2, &[1.0, 1.0])), 0.0);
    assert!(max_diff(&c(&g1, &[0.0, 0.0]), &c(&g2, &[0.0, 0.0])) > 1e-4);
    // Mixed batch: sample 1 (masked) is unaffected, sample 0 moves.
    let (a, b) = (c(&g1, &[0.0, 1.0]), c(&g2, &[0.0, 1.0]));
    assert_eq!(max_diff(&a.clone().narrow(0, 1, 1), &b.clone().narrow(0, 1, 1)), 0.0);
    assert!(max_diff(&a.narrow(0, 0, 1), &b.narrow(0, 0, 1)) > 1e-4);
}

/// Uses the plain (panicking) API, which the model calls.
#[test]
fn forward_is_the_composition_of_the_pieces() {
    let dev = Device::flex();
    let enc = small(&dev);
    let (obs, goal) = (images(3, 3 * F, 64, &dev), images(3, 3, 64, &dev));
    let m = mask(&[0.0, 1.0, 0.0], &dev);
    let direct = enc.forward(obs.clone(), goal.clone(), m.clone());

    // Per-frame tokens as deployment caches them: one frame at a time.
    let frames: Vec<Tensor<3>> =
        (0..F).map(|i| enc.encode_frames(obs.clone().narrow(1, 3 * i, 3)).unsqueeze_dim(1)).collect();
    let obs_tokens = Tensor::cat(frames, 1);
    let batched = enc.encode_obs(obs.clone());
    assert!(max_diff(&obs_tokens.clone().reshape([3, -1]), &batched.reshape([3, -1])) < 1e-6);
    let current = obs.clone().narrow(1, 3 * (F - 1), 3);
    let goal_token = enc.encode_goal(current, goal);
    let composed = enc.fuse(obs_tokens.clone(), goal_token, m);
    assert!(max_diff(&direct, &composed) < 1e-6);
    let all_masked = enc.fuse_masked(obs_tokens);
    assert!(max_diff(&enc.forward_masked(obs), &all_masked) < 1e-6);
}

#[test]
#[should_panic(expected = "VisionEncoder::forward")]
fn the_plain_api_panics_with_the_shape_error() {
    let dev = Device::flex();
    let enc = small(&dev);
    enc.forward(images(1, 9, 32, &dev), images(1, 3, 32, &dev), mask(&[0.0], &dev));
}

#[test]
fn all_masked_skips_the_goal_branch_with_the_same_output() {
    let dev = Device::flex();
    let enc = small(&dev);
    let (obs, goal) = (images(2, 3 * F, 64, &dev), images(2, 3, 64, &dev));
    let tokens = enc.try_encode_obs(obs.clone()).unwrap();
    let goal_token = enc.try_encode_goal(obs.clone().narrow(1, 3 * (F - 1), 3), goal.clone()).unwrap();
    // The full path (goal token present but padded) computed by hand through the pieces.
    let full = Tensor::cat(vec![tokens.clone(), goal_token.unsqueeze_dim(1)], 1);
    let full = enc.positional_encoding.forward(full).unwrap();
    let pad = Tensor::<2, Bool>::from_data(TensorData::new([false, false, false, false, true].repeat(2), [2, 5]), &dev);
    let out = enc.sa_encoder.forward(full, Some(pad)).narrow(1, 0, F).mean_dim(1).reshape([2, 128]);
    let skipped = enc.try_forward_masked(obs.clone()).unwrap();
    assert!(max_diff(&out, &skipped) < 1e-5);
    let via_forward = enc.try_forward(obs, goal, mask(&[1.0, 1.0], &dev)).unwrap();
    assert_eq!(max_diff(&via_forward, &skipped), 0.0);
}

#[test]
fn pooling_is_the_mean_over_unmasked_tokens() {
    let dev = Device::flex();
    let enc = small(&dev);
    let tokens = Tensor::<3>::random([2, F, 128], Distribution::Normal(0.0, 1.0), &dev);
    let goal = Tensor::<2>::random([2, 128], Distribution::Normal(0.0, 1.0), &dev);
    let c = enc.try_fuse(tokens.clone(), goal.clone(), mask(&[0.0, 1.0], &dev)).unwrap();
    let all = enc.positional_encoding.forward(Tensor::cat(vec![tokens, goal.unsqueeze_dim(1)], 1)).unwrap();
    let pad = Tensor::<2, Bool>::from_data(
        TensorData::new(vec![false, false, false, false, false, false, false, false, false, true], [2, 5]),
        &dev,
    );
    let out = enc.sa_encoder.forward(all, Some(pad)).try_to_vec_as::<f32>().unwrap();
    let c = c.try_to_vec_as::<f32>().unwrap();
    for (b, kept) in [(0usize, 5usize), (1, 4)] {
        for j in 0..128 {
            let mean = (0..kept).map(|t| out[(b * 5 + t) * 128 + j]).sum::<f32>() / kept as f32;
            assert!((c[b * 128 + j] - mean).abs() < 1e-5, "sample {b} dim {j}");
        }
    }
}

/// Two forwards agree on a plain device and differ in autodiff training; checked for the
/// reference config and for one where drop-connect is the only stochastic layer.
#[test]
fn dropout_and_drop_connect_only_in_autodiff_training() {
    let reference = PolicyConfig::reference().encoder;
    let mut drop_connect_only = reference.clone();
    drop_connect_only.dropout = 0.0;
    drop_connect_only.backbone = crate::config::BackboneConfig::EfficientNetB0 { dropout: 0.0, drop_connect: 0.2 };
    for config in [reference, drop_connect_only] {
        let plain = Device::flex();
        let enc = config.init(F, &plain);
        let obs = images(2, 3 * F, 32, &plain);
        let (goal, m) = (images(2, 3, 32, &plain), mask(&[0.0, 0.0], &plain));
        let run = |enc: &VisionEncoder, obs: &Tensor<4>, goal: &Tensor<4>, m: &Tensor<1>| {
            enc.try_forward(obs.clone(), goal.clone(), m.clone()).unwrap()
        };
        assert_eq!(max_diff(&run(&enc, &obs, &goal, &m), &run(&enc, &obs, &goal, &m)), 0.0);

        // Same weights and inputs on autodiff (`to_device` alone would keep them plain).
        let enc = enc.train();
        let (obs, goal, m) = (obs.autodiff(), goal.autodiff(), m.autodiff());
        assert!(obs.device().is_autodiff());
        assert!(max_diff(&run(&enc, &obs, &goal, &m), &run(&enc, &obs, &goal, &m)) > 1e-4);

        // `valid()` clears the training flags even though the inputs are still autodiff.
        let frozen = enc.valid();
        let (a, b) = (run(&frozen, &obs, &goal, &m), run(&frozen, &obs, &goal, &m));
        assert_eq!(max_diff(&a, &b), 0.0);
    }
}

#[test]
fn gradients_reach_both_backbones() {
    let train = Device::flex().autodiff();
    let enc = small(&train);
    let c = enc.try_forward(images(2, 3 * F, 32, &train), images(2, 3, 32, &train), mask(&[0.0, 1.0], &train)).unwrap();
    let grads = c.sum().backward();
    let Backbone::SmallCnn(goal) = &enc.goal_encoder else { panic!("small preset") };
    let g = goal.stages[0].conv.weight.grad(&grads).unwrap();
    assert!(g.abs().sum().into_scalar::<f32>() > 0.0);
}

#[test]
fn a_saved_record_loads_into_a_fresh_encoder() {
    let dev = Device::flex();
    let enc = small(&dev);
    let (obs, goal, m) = (images(1, 3 * F, 32, &dev), images(1, 3, 32, &dev), mask(&[0.0], &dev));
    let want = enc.try_forward(obs.clone(), goal.clone(), m.clone()).unwrap();
    let bytes = enc.into_record().into_bytes().unwrap();
    let record = burn::store::ModuleRecord::from_bytes(bytes).unwrap();
    let loaded = small(&dev).try_load_record(record).unwrap();
    assert_eq!(max_diff(&want, &loaded.try_forward(obs, goal, m).unwrap()), 0.0);
}

#[test]
fn bad_shapes_are_errors_not_panics() {
    let dev = Device::flex();
    let enc = small(&dev);
    let is_shape = |r: crate::Result<Tensor<2>>| matches!(r, Err(PolicyError::Shape { .. }));
    let (obs, goal) = (images(2, 3 * F, 32, &dev), images(2, 3, 32, &dev));
    assert!(is_shape(enc.try_forward(images(2, 9, 32, &dev), goal.clone(), mask(&[0.0, 0.0], &dev))));
    assert!(is_shape(enc.try_forward(obs.clone(), images(1, 3, 32, &dev), mask(&[0.0, 0.0], &dev))));
    assert!(is_shape(enc.try_forward(obs.clone(), goal.clone(), mask(&[0.0], &dev))));
    assert!(is_shape(enc.try_forward_masked(images(2, 3 * F + 1, 32, &dev))));
    assert!(is_shape(enc.try_encode_frames(images(2, 6, 32, &dev))));
    assert!(is_shape(enc.try_encode_goal(images(2, 3, 32, &dev), images(2, 3, 16, &dev))));
    let tokens = Tensor::<3>::zeros([2, F + 1, 128], &dev);
    assert!(is_shape(enc.try_fuse(tokens, Tensor::zeros([2, 128], &dev), mask(&[0.0, 0.0], &dev))));
    assert!(PolicyConfig::reference().encoder.try_init(0, &dev).is_err());
}

/// Wall-clock of the reference encoder at B = 1 (run with `--ignored --nocapture`; numbers are
/// only meaningful on an otherwise idle machine).
#[test]
#[ignore]
fn timing_reference_b1() {
    let dev = Device::flex();
    let enc = PolicyConfig::reference().encoder.init(F, &dev);
    let (obs, goal) = (images(1, 3 * F, 96, &dev), images(1, 3, 96, &dev));
    let time = |name: &str, f: &dyn Fn() -> Tensor<2>| {
        let _ = f().try_to_vec_as::<f32>().unwrap();
        let mut runs: Vec<f64> = (0..15)
            .map(|_| {
                let t = std::time::Instant::now();
                let _ = f().try_to_vec_as::<f32>().unwrap();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        runs.sort_by(f64::total_cmp);
        eprintln!("{name}: median {:.1} ms, min {:.1} ms", runs[7], runs[0]);
    };
    time("forward, goal used", &|| enc.forward(obs.clone(), goal.clone(), mask(&[0.0], &dev)));
    time("forward, goal masked", &|| enc.forward(obs.clone(), goal.clone(), mask(&[1.0], &dev)));
    time("one frame", &|| enc.encode_frames(goal.clone()));
}

/// The two-thread split of the backbone work gives the tokens of the one-thread computation.
#[test]
fn splitting_the_backbones_over_two_threads_changes_nothing() {
    let dev = Device::flex();
    let enc = small(&dev);
    for b in [1usize, 2, 3] {
        let frames = images(F * b, 3, 64, &dev);
        let (current, goal) = (images(b, 3, 64, &dev), images(b, 3, 64, &dev));
        let (tokens, goal_token) =
            enc.encode_frames_and_goal(frames.clone(), Some((current.clone(), goal.clone()))).unwrap();
        assert!(max_diff(&tokens, &enc.encode_frames(frames.clone())) < 1e-6);
        assert!(max_diff(&goal_token.unwrap(), &enc.encode_goal(current, goal)) < 1e-6);
        let (masked, none) = enc.encode_frames_and_goal(frames.clone(), None).unwrap();
        assert!(none.is_none());
        assert!(max_diff(&masked, &enc.encode_frames(frames)) < 1e-6);
    }
}
