// Panicking on an unexpected error is what a test should do.
#![allow(clippy::unwrap_used)]

use std::time::Instant;

use burn::optim::{AdamWConfig, GradientsParams};
use burn::store::ModuleSnapshot;
use burn::tensor::TensorData;
use rand::SeedableRng;
use rand::rngs::StdRng;

use super::*;
use crate::error::PolicyError;
use crate::prior::normal;

fn small() -> CvaePriorConfig {
    PolicyConfig::small().prior.cvae
}

fn scalar(t: Tensor<1>) -> f64 {
    f64::from(t.into_scalar::<f32>())
}

#[test]
fn reference_parameter_counts() {
    let policy = PolicyConfig::reference();
    let cfg = &policy.prior.cvae;
    let cond_dim = cfg.condition_dim(&policy);
    assert_eq!(cond_dim, 110_592);
    assert_eq!(cfg.param_count(cond_dim, 8), (57_222_784, 57_189_904));
    // Burn initialises parameters lazily, so building the 114M-parameter net costs nothing until
    // it runs; the count comes from the module itself.
    let t0 = Instant::now();
    let net = cfg.init(cond_dim, 8, &Device::flex());
    assert_eq!(net.encoder.num_params(), 57_222_784);
    assert_eq!(net.decoder.num_params(), 57_189_904);
    assert_eq!(net.num_params(), 114_412_688);
    assert!(t0.elapsed().as_secs() < 20, "{:?}", t0.elapsed());
}

#[test]
fn reference_decoder_runs_on_pixels() {
    // Materialises only the decoder (57M parameters, ≈230 MB) and runs it once on 110,592 pixels.
    let t0 = Instant::now();
    let dev = Device::flex();
    let policy = PolicyConfig::reference();
    let cfg = &policy.prior.cvae;
    let net = cfg.init(cfg.condition_dim(&policy), 8, &dev);
    let mut rng = StdRng::seed_from_u64(1);
    let cond = normal([2, 110_592], &mut rng, &dev);
    let x = net.sample(cond, normal([2, 64], &mut rng, &dev)).unwrap();
    assert_eq!(x.dims(), [2, 8, 2]);
    assert!(x.try_into_vec_as::<f32>().unwrap().iter().all(|v| v.is_finite()));
    eprintln!("reference cvae decoder: init + one sample in {:?}", t0.elapsed());
}

#[test]
fn parameter_names_parallel_the_reference() {
    let net = small().init(128, 8, &Device::flex());
    let mut names: Vec<(String, Vec<usize>)> =
        net.collect(None, None, false).into_iter().map(|t| (t.name, t.shape.to_vec())).collect();
    names.sort();
    let mut want = Vec::new();
    for (part, d_in, d_out) in [("encoder", 128 + 16, 32), ("decoder", 128 + 16, 16)] {
        for (i, shape) in Mlp::layer_shapes(d_in, 256, d_out, 3).into_iter().enumerate() {
            want.push((format!("{part}.model.{i}.bias"), vec![shape[1]]));
            want.push((format!("{part}.model.{i}.weight"), shape.to_vec()));
        }
    }
    want.sort();
    assert_eq!(names, want);
}

#[test]
fn posterior_std_is_clamped_and_shapes_are_checked() {
    let dev = Device::flex();
    let cfg = small();
    let net = cfg.init(128, 8, &dev);
    let mut rng = StdRng::seed_from_u64(0);
    // Huge inputs push the std pre-activations far out on both sides.
    let cond = normal([4, 128], &mut rng, &dev).mul_scalar(1e4);
    let a = normal([4, 8, 2], &mut rng, &dev);
    let (mu, std) = net.encode(cond.clone(), a.clone()).unwrap();
    assert_eq!(mu.dims(), [4, 16]);
    let s = std.try_into_vec_as::<f32>().unwrap();
    assert!(s.iter().all(|v| (0.01..=10.0).contains(v)), "{s:?}");
    let x = net.sample(cond.clone(), normal([4, 16], &mut rng, &dev)).unwrap();
    assert_eq!(x.dims(), [4, 8, 2]);

    let shape = |e: PolicyError| matches!(e, PolicyError::Shape { .. });
    assert!(shape(net.sample(cond.clone(), Tensor::zeros([4, 15], &dev)).unwrap_err()));
    assert!(shape(net.sample(Tensor::zeros([4, 127], &dev), Tensor::zeros([4, 16], &dev)).unwrap_err()));
    assert!(shape(net.encode(cond.clone(), Tensor::zeros([4, 7, 2], &dev)).unwrap_err()));
    assert!(shape(net.loss(cond, a, 0.1, Tensor::zeros([3, 16], &dev)).unwrap_err()));
}

#[test]
fn loss_matches_hand_computation() {
    // rec and kl against host arithmetic on the encoder's own μ and std.
    let dev = Device::flex();
    let net = small().init(128, 8, &dev);
    let mut rng = StdRng::seed_from_u64(2);
    let cond = normal([3, 128], &mut rng, &dev);
    let a = normal([3, 8, 2], &mut rng, &dev);
    let eps = normal([3, 16], &mut rng, &dev);
    let (mu, std) = net.encode(cond.clone(), a.clone()).unwrap();
    let z = mu.clone() + std.clone() * eps.clone();
    let rec_want = 10.0 * scalar((net.sample(cond.clone(), z).unwrap() - a.clone()).square().mean());
    let (m, s) = (mu.try_into_vec_as::<f32>().unwrap(), std.try_into_vec_as::<f32>().unwrap());
    let kl_sum: f64 = m
        .iter()
        .zip(&s)
        .map(|(m, s)| {
            let (m, s) = (f64::from(*m), f64::from(*s));
            -(s + 1e-9).ln() + (s * s + m * m) / 2.0 - 0.5
        })
        .sum();
    let loss = net.loss(cond, a, 0.05, eps).unwrap();
    let (total, rec, kl) = (scalar(loss.total), scalar(loss.rec), scalar(loss.kl));
    assert!((rec - rec_want).abs() < 1e-4 * rec_want.max(1.0), "{rec} vs {rec_want}");
    assert!((kl - 0.05 * kl_sum / 3.0).abs() < 1e-4, "{kl} vs {}", 0.05 * kl_sum / 3.0);
    assert!((total - rec - kl).abs() < 1e-5);
}

#[test]
fn kl_schedule_ramps_caps_and_round_trips() {
    let policy = PolicyConfig::reference();
    let mut k = KlSchedule::new(&policy.prior.cvae);
    assert_eq!(k.advance(), 0.0, "the first call trains without KL");
    assert!((k.advance() - 1e-4).abs() < 1e-12);
    for _ in 0..2000 {
        k.advance();
    }
    assert_eq!(k.beta, 0.1);
    assert_eq!(k.advance(), 0.1);
    let json = serde_json::to_string(&k).unwrap();
    assert_eq!(serde_json::from_str::<KlSchedule>(&json).unwrap(), k);
}

#[test]
fn elu_matches_definition_and_survives_large_inputs() {
    let dev = Device::flex().autodiff();
    let x = Tensor::<2>::from_data(TensorData::new(vec![-2.0f32, -0.5, 0.0, 0.5, 200.0, -200.0], [1, 6]), &dev)
        .require_grad();
    let y = elu(x.clone());
    let want = [(-2.0f32).exp() - 1.0, (-0.5f32).exp() - 1.0, 0.0, 0.5, 200.0, -1.0];
    for (g, w) in y.clone().try_into_vec_as::<f32>().unwrap().iter().zip(want) {
        assert!((g - w).abs() < 1e-6, "{g} vs {w}");
    }
    let grads = y.sum().backward();
    let g = x.grad(&grads).unwrap().try_into_vec_as::<f32>().unwrap();
    assert!(g.iter().all(|v| v.is_finite()), "{g:?}");
    assert!((g[4] - 1.0).abs() < 1e-6 && (g[0] - (-2.0f32).exp()).abs() < 1e-6, "{g:?}");
}

#[test]
fn adamw_training_reduces_the_loss() {
    let t0 = Instant::now();
    let dev = Device::flex().autodiff();
    let cfg = small();
    let mut net = cfg.init(128, 8, &dev);
    let mut rng = StdRng::seed_from_u64(42);
    let cond = normal([16, 128], &mut rng, &dev);
    // Targets in the normalised-delta range, like real actions.
    let a = normal([16, 8, 2], &mut rng, &dev).mul_scalar(0.5).clamp(-1.0, 1.0);
    let mut opt = AdamWConfig::new().init();
    let mut kl = KlSchedule::new(&cfg);
    let mut losses = Vec::new();
    for _ in 0..300 {
        let eps = normal([16, cfg.latent_dim], &mut rng, &dev);
        let loss = net.loss(cond.clone(), a.clone(), kl.advance(), eps).unwrap();
        losses.push(scalar(loss.total.clone().detach()));
        let grads = GradientsParams::from_grads(loss.total.backward(), &net);
        net = opt.step(1e-3, net, grads);
    }
    let first = losses[0];
    let last = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    assert!(losses.iter().all(|l| l.is_finite()));
    assert!(last * 5.0 <= first, "loss {first} → {last}");
    eprintln!("cvae: loss {first:.4} → {last:.4} in 300 steps, {:?}", t0.elapsed());
}
