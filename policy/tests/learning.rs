//! Learning works: on a fixed small batch the bridge, DDPM and CVAE losses each fall by ≥ 5× within
//! a bounded number of AdamW steps (`small` preset), and gradients reach every parameter.
//!
//! "Fixed batch" includes the step's randomness: the RNG is re-seeded before every step so the goal
//! mask, σ, noise and prior draws are the same each time and the objective is a fixed function.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic: a failure is a test failure

use std::collections::BTreeMap;

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor};
use navifleet_policy::config::{Method, PolicyConfig, PriorKind};
use navifleet_policy::losses::{cvae_loss, training_loss};
use navifleet_policy::processor::{HostBatch, TrainBatch};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn synthetic_batch(cfg: &PolicyConfig, b: usize, device: &Device) -> TrainBatch {
    let mut rng = StdRng::seed_from_u64(42);
    let [w, h] = cfg.image_size;
    let f = cfg.num_frames();
    let t = cfg.len_traj_pred;
    let mut actions = Vec::with_capacity(b * t * 2);
    for _ in 0..b {
        let curve: f32 = rng.random_range(-0.3..0.3);
        for k in 1..=t {
            let x = k as f32 * rng.random_range(0.8..1.2);
            actions.extend([x, curve * x * x / t as f32]);
        }
    }
    HostBatch {
        batch_size: b,
        frames: f,
        hw: [h, w],
        len_traj_pred: t,
        obs: (0..b * f * 3 * h * w).map(|_| rng.random()).collect(),
        goal: (0..b * 3 * h * w).map(|_| rng.random()).collect(),
        actions,
        distance: (0..b).map(|_| rng.random_range(0..20) as f32).collect(),
        action_mask: vec![1.0; b],
        action_category: (0..b).map(|_| rng.random_range(0..5)).collect(),
    }
    .to_device(device)
    .unwrap()
}

/// Trains `steps` AdamW steps on one batch and returns (first loss, last loss).
fn overfit(mut cfg: PolicyConfig, steps: usize, lr: f64) -> (f32, f32) {
    cfg.loss.alpha = 1e-4;
    let device = Device::flex().autodiff();
    let batch = synthetic_batch(&cfg, 8, &device);
    let mut model = cfg.init_model(&device).unwrap();
    let mut opt = AdamWConfig::new().with_weight_decay(0.01).init();
    let mut losses = Vec::new();
    for _ in 0..steps {
        let mut rng = StdRng::seed_from_u64(7);
        let terms = training_loss(&model, None, &cfg, &batch, 0.5, &mut rng).unwrap();
        losses.push(terms.action);
        let grads = GradientsParams::from_grads(terms.total.backward(), &model);
        model = opt.step(lr, model, grads);
    }
    (losses[0], *losses.last().unwrap())
}

#[test]
fn bridge_loss_falls_five_fold() {
    let (first, last) = overfit(PolicyConfig::small(), 150, 1e-3);
    assert!(last * 5.0 <= first, "bridge loss {first} → {last}");
}

#[test]
fn ddpm_loss_falls_five_fold() {
    let mut cfg = PolicyConfig::small();
    cfg.method = Method::Ddpm;
    let (first, last) = overfit(cfg, 150, 1e-3);
    assert!(last * 5.0 <= first, "ddpm loss {first} → {last}");
}

#[test]
fn cvae_loss_falls_five_fold() {
    let cfg = PolicyConfig::small();
    let device = Device::flex().autodiff();
    let batch = synthetic_batch(&cfg, 8, &device);
    let encoder = cfg.init_model(&device).unwrap();
    let mut cvae = cfg.init_cvae(&device).unwrap();
    let mut opt = AdamWConfig::new().init();
    let mut losses = Vec::new();
    for _ in 0..150 {
        let mut rng = StdRng::seed_from_u64(3);
        let l = cvae_loss(&cvae, Some(&encoder), &cfg, &batch, 0.0, &mut rng).unwrap();
        losses.push(l.total.clone().into_scalar::<f32>());
        let grads = GradientsParams::from_grads(l.total.backward(), &cvae);
        cvae = opt.step(1e-3, cvae, grads);
    }
    let (first, last) = (losses[0], *losses.last().unwrap());
    assert!(last * 5.0 <= first, "cvae loss {first} → {last}");
}

/// Collects every float parameter's id and path-free numel.
#[derive(Default)]
struct Params(BTreeMap<ParamId, usize>);

impl ModuleVisitor for Params {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.insert(param.id, param.val().shape().num_elements());
    }
}

struct GradCheck<'a> {
    grads: &'a GradientsParams,
    missing: usize,
    zero: usize,
    total: usize,
}

impl ModuleVisitor for GradCheck<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.total += 1;
        match self.grads.get::<D>(param.id) {
            None => self.missing += 1,
            Some(g) => {
                if g.abs().sum().into_scalar::<f32>() == 0.0 {
                    self.zero += 1;
                }
            }
        }
    }
}

#[test]
fn gradients_reach_every_parameter() {
    // The rule prior exercises every child: encoder, UNet, distance head and states head.
    let mut cfg = PolicyConfig::small();
    cfg.prior.kind = PriorKind::Rule;
    let device = Device::flex().autodiff();
    let batch = synthetic_batch(&cfg, 8, &device);
    let model = cfg.init_model(&device).unwrap();
    let mut rng = StdRng::seed_from_u64(11);
    let terms = training_loss(&model, None, &cfg, &batch, 0.5, &mut rng).unwrap();
    let grads = GradientsParams::from_grads(terms.total.backward(), &model);
    let mut all = Params::default();
    model.visit(&mut all);
    let mut check = GradCheck { grads: &grads, missing: 0, zero: 0, total: 0 };
    model.visit(&mut check);
    assert_eq!(check.total, all.0.len());
    assert_eq!(check.missing, 0, "{} of {} parameters got no gradient", check.missing, check.total);
    assert_eq!(check.zero, 0, "{} of {} parameters got an all-zero gradient", check.zero, check.total);
}
