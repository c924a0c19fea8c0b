use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Distribution, Gradients, Tensor, TensorData, Tolerance};

use super::*;
use crate::config::PolicyConfig;
use crate::kernels::mish;

pub(super) fn reference_unet(device: &Device) -> ConditionalUnet1D {
    PolicyConfig::reference().unet.init(2, 256, device)
}

pub(super) fn inputs(b: usize, t: usize, g: usize, device: &Device) -> (Tensor<3>, Tensor<1>, Tensor<2>) {
    let sample = Tensor::random([b, t, 2], Distribution::Normal(0.0, 1.0), device);
    // c_noise spans roughly [-1554, 576] in sampling.
    let timestep = Tensor::random([b], Distribution::Uniform(-1500.0, 600.0), device);
    let cond = Tensor::random([b, g], Distribution::Normal(0.0, 1.0), device);
    (sample, timestep, cond)
}

/// Parameter count derived from the architecture description (spec §2.4), independently of the
/// module code: [time MLP, down, mid, up, final].
fn expected_params(cfg: &UnetConfig, input_dim: usize, g: usize) -> [usize; 5] {
    let (k, d) = (cfg.kernel_size, cfg.diffusion_step_embed_dim);
    let conv = |i: usize, o: usize, k: usize| i * o * k + o;
    let lin = |i: usize, o: usize| i * o + o;
    let block = |i, o| conv(i, o, k) + 2 * o;
    let film = |o| if cfg.cond_predict_scale { 2 * o } else { o };
    let res = |i, o| block(i, o) + block(o, o) + lin(d + g, film(o)) + if i != o { conv(i, o, 1) } else { 0 };
    let dims: Vec<usize> = std::iter::once(input_dim).chain(cfg.down_dims.iter().copied()).collect();
    let n = dims.len() - 1;
    let down = (0..n)
        .map(|l| {
            res(dims[l], dims[l + 1])
                + res(dims[l + 1], dims[l + 1])
                + if l + 1 < n { conv(dims[l + 1], dims[l + 1], 3) } else { 0 }
        })
        .sum();
    let up = (1..n).map(|l| res(2 * dims[l + 1], dims[l]) + res(dims[l], dims[l]) + conv(dims[l], dims[l], 4)).sum();
    [
        lin(d, 4 * d) + lin(4 * d, d),
        down,
        2 * res(dims[n], dims[n]),
        up,
        block(dims[1], dims[1]) + conv(dims[1], input_dim, 1),
    ]
}

fn measured_params(m: &ConditionalUnet1D) -> [usize; 5] {
    [
        m.diffusion_step_encoder.num_params(),
        m.down_modules.iter().map(Module::num_params).sum(),
        m.mid_modules.iter().map(Module::num_params).sum(),
        m.up_modules.iter().map(Module::num_params).sum(),
        m.final_conv.num_params(),
    ]
}

#[test]
fn mish_matches_burn_and_torch_threshold() {
    let device = Device::flex().autodiff();
    let v: Vec<f32> = (-400..=400).map(|i| i as f32 * 0.1).chain([-1e4, -90.0, 25.0, 1e4]).collect();
    let n = v.len();
    let x = Tensor::<1>::from_data(TensorData::new(v.clone(), [n]), &device).require_grad();
    let ours = mish(x.clone());
    let want = burn::tensor::activation::mish(x.clone());
    ours.clone()
        .into_data()
        .assert_approx_eq::<f32>(&want.clone().into_data(), Tolerance::relative(1e-6).set_absolute(1e-6));
    let g_ours = ours.sum().backward();
    let g_want = want.sum().backward();
    let (a, b) = (x.grad(&g_ours).unwrap(), x.grad(&g_want).unwrap());
    assert!(a.to_data().iter::<f32>().all(f32::is_finite));
    a.into_data().assert_approx_eq::<f32>(&b.into_data(), Tolerance::absolute(1e-5));
}

#[test]
fn reference_param_count() {
    let m = reference_unet(&Device::flex());
    let parts = measured_params(&m);
    assert_eq!(parts, [525_568, 1_465_600, 1_052_160, 793_600, 12_610]);
    assert_eq!(m.num_params(), 3_849_538);
    assert_eq!(parts, expected_params(&PolicyConfig::reference().unet, 2, 256));
    assert_eq!(m.down_modules.len(), 3);
    assert_eq!(m.up_modules.len(), 2);
    assert!(m.up_modules.iter().all(|s| s.upsample.is_some()), "both up stages upsample");
    assert_eq!(m.num_downsamples(), 2);
}

#[test]
fn sinusoidal_embedding_matches_reference() {
    // ddbm-vectors.md §7: c_noise computed in f64, then cast to f32 as the model receives it.
    let cases: [(f64, [f32; 12]); 3] = [
        (
            0.002,
            [
                -0.990981, 0.165667, 0.657963, -0.178652, -0.166275, -0.154741, -0.134006, 0.986182, 0.75305, 0.983912,
                0.986079, 0.987955,
            ],
        ),
        (1.0, [0., 0., 0., 0., 0., 0., 1., 1., 1., 1., 1., 1.]),
        (
            9.9999,
            [
                -0.668614, 0.96459, 0.9998, 0.0665006, 0.0618547, 0.0575326, -0.74361, 0.263756, 0.0199794, 0.997786,
                0.998085, 0.998344,
            ],
        ),
    ];
    let device = Device::flex();
    let c: Vec<f32> = cases.iter().map(|(s, _)| (250.0 * (s + 1e-44).ln()) as f32).collect();
    assert_eq!(c, [-1553.652f32, 0.0, 575.6438]);
    let emb = SinusoidalPosEmb::new(256).forward(Tensor::from_data(TensorData::new(c, [3]), &device));
    assert_eq!(emb.dims(), [3, 256]);
    let v: Vec<f32> = emb.into_data().iter::<f32>().collect();
    let idx = [0, 1, 2, 125, 126, 127, 128, 129, 130, 253, 254, 255];
    for (row, (sigma, want)) in cases.iter().enumerate() {
        for (&i, &w) in idx.iter().zip(want) {
            let got = v[row * 256 + i];
            assert!((got - w).abs() <= 1e-5 * w.abs() + 1e-7, "sigma {sigma} emb[{i}] = {got}, want {w}");
        }
    }
}

#[test]
fn shapes_for_several_horizons_and_batches() {
    let device = Device::flex();
    let m = reference_unet(&device);
    for (b, t) in [(1, 8), (3, 8), (2, 16), (1, 4)] {
        let (s, k, c) = inputs(b, t, 256, &device);
        m.check_input(&s, &k, &c).unwrap();
        let out = m.forward(s, k, c);
        assert_eq!(out.dims(), [b, t, 2]);
        assert!(out.into_data().iter::<f32>().all(f32::is_finite));
    }
}

#[test]
fn check_input_names_the_bad_tensor() {
    let device = Device::flex();
    let m = reference_unet(&device);
    let (s, k, c) = inputs(2, 6, 256, &device);
    assert!(m.check_input(&s, &k, &c).unwrap_err().to_string().contains("sample"));
    let (s, _, c) = inputs(2, 8, 256, &device);
    let k3 = Tensor::zeros([3], &device);
    assert!(m.check_input(&s, &k3, &c).unwrap_err().to_string().contains("timestep"));
    let c128 = Tensor::zeros([2, 128], &device);
    assert!(m.check_input(&s, &k3.narrow(0, 0, 1), &c128).unwrap_err().to_string().contains("global_cond"));
}

#[test]
fn cond_predict_scale_variant() {
    let device = Device::flex();
    let mut cfg = PolicyConfig::reference().unet;
    cfg.cond_predict_scale = true;
    let m = cfg.init(2, 256, &device);
    assert_eq!(measured_params(&m), expected_params(&cfg, 2, 256));
    assert!(m.num_params() > 3_849_538);
    let (s, k, c) = inputs(2, 8, 256, &device);
    assert_eq!(m.forward(s, k, c).dims(), [2, 8, 2]);
}

#[test]
fn small_preset_builds_and_runs() {
    let device = Device::flex();
    let cfg = PolicyConfig::small().unet;
    let m = cfg.init(2, 128, &device);
    let parts = measured_params(&m);
    assert_eq!(parts, expected_params(&cfg, 2, 128));
    println!("small UNet params: {} by part {parts:?}", m.num_params());
    assert_eq!(m.num_params(), 810_338);
    let (s, k, c) = inputs(3, 8, 128, &device);
    assert_eq!(m.forward(s, k, c).dims(), [3, 8, 2]);
}

/// Records, for every float parameter, whether the backward pass gave it a non-zero gradient.
struct GradCheck<'a> {
    grads: &'a Gradients,
    path: Vec<String>,
    seen: usize,
    bad: Vec<String>,
}

impl ModuleVisitor for GradCheck<'_> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.seen += 1;
        let max = param.val().grad(self.grads).map(|g| g.abs().max().into_scalar::<f32>());
        if !matches!(max, Some(v) if v > 0.0 && v.is_finite()) {
            self.bad.push(format!("{} ({max:?})", self.path.join(".")));
        }
    }
}

#[test]
fn gradients_reach_every_parameter() {
    let device = Device::flex().autodiff();
    let mut cfg = PolicyConfig::small().unet;
    for scale in [false, true] {
        cfg.cond_predict_scale = scale;
        let m = cfg.init(2, 128, &device);
        let (s, k, c) = inputs(4, 8, 128, &device);
        let target = Tensor::random([4, 8, 2], Distribution::Normal(0.0, 1.0), &device);
        let loss = (m.forward(s, k, c) - target).square().mean();
        let grads = loss.backward();
        let mut check = GradCheck { grads: &grads, path: Vec::new(), seen: 0, bad: Vec::new() };
        m.visit(&mut check);
        // 148 = the `noise_pred_net.` rows of the official state dict (same topology).
        assert_eq!(check.seen, 148, "visited every parameter tensor");
        assert!(check.bad.is_empty(), "scale={scale}: no useful gradient for {:?}", check.bad);
    }
}

/// Timing of the sampler's hot path; run with
/// `cargo test -p navifleet-policy --release --lib unet::tests::timing -- --ignored --nocapture`.
#[test]
#[ignore]
fn timing() {
    let device = Device::flex();
    let m = reference_unet(&device);
    let median = |f: &dyn Fn()| {
        for _ in 0..10 {
            f();
        }
        let mut v: Vec<f64> = (0..7)
            .map(|_| {
                let start = std::time::Instant::now();
                for _ in 0..29 {
                    f();
                }
                start.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        v.sort_by(f64::total_cmp);
        v[3]
    };
    for b in [1, 8] {
        let (s, k, c) = inputs(b, 8, 256, &device);
        let cond = m.precompute_cond(c.clone());
        let k1 = k.narrow(0, 0, 1);
        let time = m.time_film(k1.clone());
        let plain = median(&|| drop(m.forward(s.clone(), k1.clone(), c.clone()).into_data()));
        let with_cond = median(&|| drop(m.forward_with_cond(s.clone(), k1.clone(), &cond).into_data()));
        let parts = median(&|| drop(m.forward_with_parts(s.clone(), &time, &cond).into_data()));
        println!(
            "B={b}: 29 calls of forward {plain:.1} ms, forward_with_cond {with_cond:.1} ms, forward_with_parts (cached time) {parts:.1} ms"
        );
    }
}
