//! The inference API: shapes, determinism, the "source" (prior-only) mode, every prior and method,
//! and that the cached fast path equals a plain sampler run over the uncached UNet.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic: a failure is a test failure

use burn::tensor::{Device, Distribution, Tensor};
use navifleet_policy::bridge::{HostNoise, VeBridge, sampler};
use navifleet_policy::config::{Method, PolicyConfig, PriorKind};
use navifleet_policy::{EncodedContext, GenerateOptions, Policy};
use rand::SeedableRng;
use rand::rngs::StdRng;

fn policy(cfg: PolicyConfig) -> Policy {
    let dev = Device::flex();
    let model = cfg.init_model(&dev).unwrap();
    let cvae = (cfg.prior.kind == PriorKind::Cvae).then(|| cfg.init_cvae(&dev).unwrap());
    Policy::new(cfg, model, cvae).unwrap()
}

fn context(p: &Policy, b: usize) -> EncodedContext {
    let dev = Device::flex();
    let cfg = p.config();
    let [w, h] = cfg.image_size;
    let obs = Tensor::<4>::random([b, 3 * cfg.num_frames(), h, w], Distribution::Normal(0.0, 1.0), &dev);
    let goal = Tensor::<4>::random([b, 3, h, w], Distribution::Normal(0.0, 1.0), &dev);
    p.encode(obs, goal, Tensor::zeros([b], &dev)).unwrap()
}

fn values(t: Tensor<3>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

fn opts(prior: PriorKind, steps: usize, num_samples: usize) -> GenerateOptions {
    GenerateOptions::new(prior, steps, num_samples)
}

#[test]
fn shapes_clamping_and_determinism() {
    let p = policy(PolicyConfig::small());
    let ctx = context(&p, 2);
    let o = opts(PriorKind::Gaussian, 4, 3);
    let a = p.generate(&ctx, &o, &mut StdRng::seed_from_u64(1)).unwrap();
    assert_eq!(a.ndeltas.dims(), [6, 8, 2]);
    assert_eq!(a.waypoints.dims(), [6, 8, 2]);
    assert_eq!(a.nfe, 4, "the small preset's ancestral sampler: one network call per step");
    let heun = GenerateOptions { sampler: Some(navifleet_policy::SamplerKind::Heun), ..o };
    assert_eq!(p.generate(&ctx, &heun, &mut StdRng::seed_from_u64(1)).unwrap().nfe, 11, "the reference: 3k - 1");
    let nd = values(a.ndeltas);
    assert!(nd.iter().all(|v| v.is_finite() && (-1.0..=1.0).contains(v)));
    let b = p.generate(&ctx, &o, &mut StdRng::seed_from_u64(1)).unwrap();
    assert_eq!(nd, values(b.ndeltas));
    let c = p.generate(&ctx, &o, &mut StdRng::seed_from_u64(2)).unwrap();
    assert_ne!(nd, values(c.ndeltas));
}

#[test]
fn cached_fast_path_equals_a_plain_sampler_run() {
    let p = policy(PolicyConfig::small());
    let ctx = context(&p, 1);
    let n = 4;
    let got =
        values(p.generate(&ctx, &opts(PriorKind::Gaussian, 10, n), &mut StdRng::seed_from_u64(5)).unwrap().ndeltas);
    // Twice, so the second run is served from the warm noise-level cache.
    let again =
        values(p.generate(&ctx, &opts(PriorKind::Gaussian, 10, n), &mut StdRng::seed_from_u64(5)).unwrap().ndeltas);
    assert_eq!(got, again);

    let cfg = p.config().clone();
    let mut rng = StdRng::seed_from_u64(5);
    let x_end = navifleet_policy::prior::gaussian(n, cfg.len_traj_pred, &mut rng, &Device::flex());
    let c = ctx.c.clone().repeat_dim(0, n);
    let bridge = VeBridge::new(cfg.bridge.clone());
    let unet = &p.model().noise_pred_net;
    let mut denoise = |x: Tensor<3>, sigma: f64| {
        let s = bridge.scalings(sigma);
        let cn = Tensor::<1>::full([n], VeBridge::c_noise(sigma), &Device::flex());
        x.clone() * s.c_skip + unet.forward(x * s.c_in, cn, c.clone()) * s.c_out
    };
    let out = sampler::sample(&bridge.sampler_settings(10), &mut denoise, x_end, &mut HostNoise(&mut rng));
    for (a, b) in got.iter().zip(values(out.x)) {
        assert!((a - b).abs() < 1e-4, "cached {a} vs plain {b}");
    }
}

#[test]
fn zero_steps_returns_the_prior_sample() {
    let p = policy(PolicyConfig::small());
    let ctx = context(&p, 1);
    let g = p.generate(&ctx, &opts(PriorKind::Gaussian, 0, 2), &mut StdRng::seed_from_u64(9)).unwrap();
    let want = navifleet_policy::prior::gaussian(2, 8, &mut StdRng::seed_from_u64(9), &Device::flex());
    assert_eq!(values(g.ndeltas), values(want));
    assert_eq!(g.nfe, 0);
}

#[test]
fn every_prior_and_the_ddpm_baseline_generate() {
    for kind in [PriorKind::Rule, PriorKind::Cvae] {
        let mut cfg = PolicyConfig::small();
        cfg.prior.kind = kind;
        let p = policy(cfg);
        let ctx = context(&p, 1);
        let g = p.generate(&ctx, &opts(kind, 2, 4), &mut StdRng::seed_from_u64(3)).unwrap();
        assert_eq!(g.ndeltas.dims(), [4, 8, 2]);
        assert!(values(g.waypoints).iter().all(|v| v.is_finite()), "{kind}");
    }
    let mut cfg = PolicyConfig::small();
    cfg.method = Method::Ddpm;
    let p = policy(cfg);
    let ctx = context(&p, 1);
    for (k, nfe) in [(10, 10), (7, 10), (4, 5), (1, 1)] {
        let g = p.generate(&ctx, &opts(PriorKind::Gaussian, k, 2), &mut StdRng::seed_from_u64(3)).unwrap();
        assert_eq!(g.nfe, nfe, "DDPM k={k}");
    }
    // A CVAE request on a policy without a CVAE is an error, not a panic.
    let p = policy(PolicyConfig::small());
    let ctx = context(&p, 1);
    assert!(p.generate(&ctx, &opts(PriorKind::Cvae, 2, 1), &mut StdRng::seed_from_u64(0)).is_err());
}

#[test]
fn distances_to_candidate_goals() {
    let p = policy(PolicyConfig::small());
    let dev = Device::flex();
    let [w, h] = p.config().image_size;
    let obs = Tensor::<4>::random([1, 12, h, w], Distribution::Normal(0.0, 1.0), &dev);
    let cands = Tensor::<4>::random([5, 3, h, w], Distribution::Normal(0.0, 1.0), &dev);
    let d = p.predict_distances(obs.clone(), cands).unwrap();
    assert_eq!(d.len(), 5);
    assert!(d.iter().all(|v| v.is_finite()));
    let two = Tensor::<4>::random([2, 12, h, w], Distribution::Normal(0.0, 1.0), &dev);
    assert!(p.predict_distances(two, Tensor::zeros([1, 3, h, w], &dev)).is_err());
}
