//! The same weights give the same outputs on every compiled backend. The LibTorch check only runs
//! in a `--features tch` build (see README for the PyTorch setup).

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic: a failure is a test failure

use burn::tensor::{Device, Distribution, Tensor};
use navifleet_policy::checkpoint::{module_from_bytes, module_to_bytes};
use navifleet_policy::config::PolicyConfig;

/// Runs encoder + distance head + one UNet call on `device` with weights and inputs from flex.
fn outputs_on(device: &Device) -> Vec<f32> {
    let cfg = PolicyConfig::small();
    let flex = Device::flex();
    let reference = cfg.init_model(&flex).unwrap();
    let bytes = module_to_bytes(&reference).unwrap();
    let model = module_from_bytes(cfg.init_model(device).unwrap(), bytes).unwrap();
    let [w, h] = cfg.image_size;
    let obs = Tensor::<4>::random([2, 12, h, w], Distribution::Normal(0.0, 1.0), &flex);
    let goal = Tensor::<4>::random([2, 3, h, w], Distribution::Normal(0.0, 1.0), &flex);
    let mask = Tensor::<1>::from_floats([0.0, 1.0], &flex);
    let run = |m: &navifleet_policy::NaviBridge, dev: &Device| {
        let c = m.vision_encoder.forward(
            obs.clone().to_device(dev),
            goal.clone().to_device(dev),
            mask.clone().to_device(dev),
        );
        let d = m.distance(c.clone());
        let x = Tensor::<3>::ones([2, 8, 2], dev) * 0.3;
        let e = m.noise_pred_net.forward(x, Tensor::<1>::from_floats([10.0, -50.0], dev), c);
        let mut v = d.into_data().try_into_vec::<f32>().unwrap();
        v.extend(e.into_data().try_into_vec::<f32>().unwrap());
        v
    };
    let want = run(&reference, &flex);
    let got = run(&model, device);
    for (a, b) in got.iter().zip(&want) {
        assert!((a - b).abs() <= 1e-3 * b.abs().max(1.0), "{device:?}: {a} vs {b}");
    }
    got
}

#[test]
fn flex_record_round_trip_is_exact() {
    outputs_on(&Device::flex());
}

#[cfg(feature = "tch")]
#[test]
fn libtorch_matches_flex() {
    let dev = navifleet_policy::device::DeviceSpec::Tch.device().unwrap();
    outputs_on(&dev);
}
