//! The fused kernels against the composed Burn forms they replace, values and gradients, on
//! flex: plain and autodiff, contiguous and strided inputs, shared and unique buffers.

use burn::tensor::activation::silu;
use burn::tensor::{Device, Distribution, Tensor};

use super::{composed_mish, composed_swish, mish, swish};

/// `n` values in [−1, 1] from a xorshift generator seeded with `seed`: deterministic test data
/// for the slice kernels' tests.
pub(super) fn values(n: usize, seed: u32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2_654_435_761).max(1);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s as f32 / u32::MAX as f32) * 2.0 - 1.0
        })
        .collect()
}

fn assert_close(what: &str, a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    assert!(!a.is_empty(), "{what}: empty");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol * x.abs().max(1.0), "{what}[{i}]: composed {x}, fused {y}");
    }
}

#[test]
fn fused_activations_equal_the_composed_forms_forward_and_backward() {
    let device = Device::flex();
    let x = Tensor::<4>::random([2, 3, 40, 41], Distribution::Normal(0.0, 4.0), &device);
    // Extreme values too: far below −88 (where exp overflows) and above the Mish clamp.
    let x = x.slice_assign(
        [0..1, 0..1, 0..1, 0..4],
        Tensor::<4>::from_floats([[[[-1000.0, -90.0, 25.0, 1000.0]]]], &device),
    );
    type Act = fn(Tensor<4>) -> Tensor<4>;
    let pairs: [(&str, Act, Act); 2] =
        [("swish", swish::<4>, composed_swish::<4>), ("mish", mish::<4>, composed_mish::<4>)];
    for (name, fused, composed) in pairs {
        let values = |t: Tensor<4>| t.try_to_vec_as::<f32>().unwrap();
        // Plain device, contiguous.
        assert_close(&format!("{name} plain"), &values(composed(x.clone())), &values(fused(x.clone())), 2e-6);
        // A strided view (transposed), which the kernel must copy to contiguous first.
        let t = || x.clone().swap_dims(1, 3);
        assert_close(&format!("{name} strided"), &values(composed(t())), &values(fused(t())), 2e-6);
        // Autodiff: the gradient of sum(act(x) · w).
        let ad = device.clone().autodiff();
        let w = Tensor::<4>::random([2, 3, 40, 41], Distribution::Normal(0.0, 1.0), &device);
        let grad = |act: Act| {
            let xa = Tensor::<4>::from_data(x.to_data(), &ad).require_grad();
            let y = act(xa.clone()) * Tensor::<4>::from_data(w.to_data(), &ad);
            let grads = y.sum().backward();
            xa.grad(&grads).map(values).unwrap_or_default()
        };
        let (gc, gf) = (grad(composed), grad(fused));
        assert_close(&format!("{name} gradient"), &gc, &gf, 1e-5);
        assert!(gf.iter().all(|g| g.is_finite()), "{name}: a non-finite gradient");
    }
}

#[test]
fn swish_matches_silu_and_has_finite_gradients() {
    let dev = Device::flex();
    let x = Tensor::<4>::random([2, 3, 8, 8], Distribution::Normal(0.0, 6.0), &dev);
    assert!(max_rel(swish(x.clone()), silu(x)) < 1e-6);
    // A very negative input gives a finite value within 1e-30 of the true −0 (the fused kernel's
    // exp stops at e^−87.3, the smallest normal f32, rather than underflowing).
    let v = swish(Tensor::<1>::from_floats([-200.0, -90.0, 90.0], &dev)).try_to_vec_as::<f32>().unwrap();
    assert!(v[0].abs() < 1e-30 && v[1].abs() < 1e-30 && (v[2] - 90.0).abs() < 1e-4, "{v:?}");

    let train = Device::flex().autodiff();
    let x = Tensor::<1>::from_floats([-200.0, -90.0, -5.0, 0.0, 5.0, 200.0], &train).require_grad();
    let y = swish(x.clone());
    let grad = x.grad(&y.clone().sum().backward()).unwrap();
    let values = y.try_to_vec_as::<f32>().unwrap();
    let grads = grad.try_to_vec_as::<f32>().unwrap();
    assert!(values.iter().chain(&grads).all(|v| v.is_finite()));
    assert!(values[0].abs() < 1e-30 && (values[5] - 200.0).abs() < 1e-3);
    // d/dx x·σ(x) at 0 is 1/2.
    assert!((grads[3] - 0.5).abs() < 1e-6);
}

fn max_rel(a: Tensor<4>, b: Tensor<4>) -> f32 {
    let (a, b) = (a.try_to_vec_as::<f32>().unwrap(), b.try_to_vec_as::<f32>().unwrap());
    a.iter().zip(&b).map(|(x, y)| (x - y).abs() / (1.0 + y.abs())).fold(0.0, f32::max)
}

#[test]
fn fused_group_norm_equals_the_composed_form_with_parameter_gradients() {
    use burn::module::Param;
    use burn::nn::GroupNormConfig;

    use super::Activation;
    use crate::encoder::ops::group_norm;

    let device = Device::flex();
    // 48 channels in 3 groups on a 9×10 map (large enough for the parallel path), a far-off mean.
    let x = Tensor::<4>::random([3, 48, 9, 10], Distribution::Normal(25.0, 3.0), &device);
    let w = Tensor::<4>::random([3, 48, 9, 10], Distribution::Normal(0.0, 1.0), &device);
    let gamma = Tensor::<1>::random([48], Distribution::Normal(1.0, 0.3), &device);
    let beta = Tensor::<1>::random([48], Distribution::Normal(0.0, 0.3), &device);
    for act in [Activation::Identity, Activation::Swish, Activation::Mish] {
        let run = |fused: bool, d: &Device| {
            let leaf = |t: &Tensor<1>| {
                let t = Tensor::<1>::from_data(t.to_data(), d);
                if d.is_autodiff() { t.require_grad() } else { t }
            };
            let mut gn = GroupNormConfig::new(3, 48).with_epsilon(1e-5).init(d);
            gn.gamma = Some(Param::from_tensor(leaf(&gamma)));
            gn.beta = Some(Param::from_tensor(leaf(&beta)));
            let xa = Tensor::<4>::from_data(x.to_data(), d);
            let xa = if d.is_autodiff() { xa.require_grad() } else { xa };
            // A transposed-back view: the kernel must not assume a contiguous input.
            let input = xa.clone().swap_dims(2, 3).swap_dims(2, 3);
            let y = if fused {
                super::fused_group_norm(&gn, &input, act).expect("the fused path applies on flex")
            } else {
                let y = group_norm(&gn, input);
                match act {
                    Activation::Identity => y,
                    Activation::Swish => composed_swish(y),
                    Activation::Mish => composed_mish(y),
                }
            };
            let value = y.clone().try_to_vec_as::<f32>().unwrap();
            if !d.is_autodiff() {
                return vec![value];
            }
            let grads = (y * Tensor::from_data(w.to_data(), d)).sum().backward();
            let grad_of = |t: Option<Tensor<1>>| t.map(|t| t.try_to_vec_as::<f32>().unwrap()).unwrap_or_default();
            let gx = xa.grad(&grads).map(|g| g.try_to_vec_as::<f32>().unwrap()).unwrap_or_default();
            let gg = grad_of(gn.gamma.as_ref().and_then(|p| p.val().grad(&grads)));
            let gb = grad_of(gn.beta.as_ref().and_then(|p| p.val().grad(&grads)));
            vec![value, gx, gg, gb]
        };
        let (composed, fused) = (run(false, &device), run(true, &device));
        assert_close(&format!("{act:?} plain"), &composed[0], &fused[0], 2e-5);
        // A GroupNorm without affine parameters is handed back for the composed form.
        let plain = GroupNormConfig::new(3, 48).with_affine(false).init(&device);
        assert!(super::fused_group_norm(&plain, &x, act).is_none());
        let ad = device.clone().autodiff();
        let (composed, fused) = (run(false, &ad), run(true, &ad));
        for ((what, c), f) in ["value", "dx", "dγ", "dβ"].iter().zip(&composed).zip(&fused) {
            // dγ and dβ sum 270 terms per sample and channel: a looser bound.
            let tol = if *what == "value" { 2e-5 } else { 2e-4 };
            assert_close(&format!("{act:?} {what}"), c, f, tol);
        }
    }
}

#[test]
fn fused_channels_last_group_norm_equals_the_unet_composed_form() {
    use burn::module::Param;
    use burn::nn::GroupNormConfig;

    use super::{Activation, fused_group_norm_channels_last};
    use crate::unet::conv::group_norm;

    let device = Device::flex().autodiff();
    // The UNet's shape at one sample × 8 candidates: [8, T = 8, C = 256], 8 groups.
    let x = Tensor::<3>::random([8, 8, 256], Distribution::Normal(0.5, 2.0), &device).require_grad();
    let w = Tensor::<3>::random([8, 8, 256], Distribution::Normal(0.0, 1.0), &device);
    let mut gn = GroupNormConfig::new(8, 256).init(&device);
    gn.gamma = Some(Param::from_tensor(Tensor::random([256], Distribution::Normal(1.0, 0.3), &device).require_grad()));
    gn.beta = Some(Param::from_tensor(Tensor::random([256], Distribution::Normal(0.0, 0.3), &device).require_grad()));
    let run = |fused: bool| {
        let y = if fused {
            fused_group_norm_channels_last(&gn, &x, Activation::Mish).expect("the fused path applies")
        } else {
            composed_mish(group_norm(&gn, x.clone()))
        };
        let value = y.clone().try_to_vec_as::<f32>().unwrap();
        let grads = (y * w.clone()).sum().backward();
        let vec = |t: Option<Tensor<1>>| t.map(|t| t.try_to_vec_as::<f32>().unwrap()).unwrap_or_default();
        let gx = x.grad(&grads).map(|g| g.try_to_vec_as::<f32>().unwrap()).unwrap_or_default();
        let gg = vec(gn.gamma.as_ref().and_then(|p| p.val().grad(&grads)));
        let gb = vec(gn.beta.as_ref().and_then(|p| p.val().grad(&grads)));
        [value, gx, gg, gb]
    };
    let (composed, fused) = (run(false), run(true));
    for ((what, c), f) in ["value", "dx", "dγ", "dβ"].iter().zip(&composed).zip(&fused) {
        assert_close(what, c, f, if *what == "value" { 2e-5 } else { 2e-4 });
    }
}

#[test]
fn fused_depthwise_equals_burns_grouped_conv_with_gradients() {
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;

    let device = Device::flex().autodiff();
    // B0's 5×5 stride-2 geometry with TF-same padding (asymmetric), and a 3×3 stride-1 one.
    for (k, stride, padding, bias) in [(5, 2, (1, 1, 2, 2), false), (3, 1, (1, 1, 1, 1), true)] {
        let conv = Conv2dConfig::new([24, 24], [k, k])
            .with_stride([stride, stride])
            .with_groups(24)
            .with_bias(bias)
            .with_padding(PaddingConfig2d::Explicit(padding.0, padding.1, padding.2, padding.3))
            .init(&device);
        let x = Tensor::<4>::random([3, 24, 13, 12], Distribution::Normal(0.0, 1.0), &device).require_grad();
        let fused = super::fused_depthwise(&conv, &x, [padding.0, padding.1, padding.2, padding.3])
            .expect("the fused path applies on flex");
        let composed = conv.forward(x.clone());
        assert_eq!(fused.dims(), composed.dims());
        let w = Tensor::<4>::random(fused.dims(), Distribution::Normal(0.0, 1.0), &device);
        let grads_of = |y: Tensor<4>| {
            let grads = (y.clone() * w.clone()).sum().backward();
            let v = |t: Option<Tensor<4>>| t.map(|t| t.try_to_vec_as::<f32>().unwrap()).unwrap_or_default();
            let gb = conv.bias.as_ref().and_then(|b| b.val().grad(&grads)).map(|t| t.try_to_vec_as::<f32>().unwrap());
            [
                y.try_to_vec_as::<f32>().unwrap(),
                v(x.grad(&grads)),
                v(conv.weight.val().grad(&grads)),
                gb.unwrap_or_default(),
            ]
        };
        let (f, c) = (grads_of(fused), grads_of(composed));
        for ((what, c), f) in ["value", "dx", "dweight", "dbias"].iter().zip(&c).zip(&f) {
            if *what == "dbias" && !bias {
                continue;
            }
            assert_close(&format!("k={k} s={stride} {what}"), c, f, 2e-4);
        }
    }
}

#[test]
fn fused_dense_conv_equals_burns_conv_with_gradients() {
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;

    let device = Device::flex().autodiff();
    // The small CNN's 3×3 stride-2 convs on both sides of the K ≤ P rule (K = 27 against P = 64;
    // K = 144 against P = 9), a stride-1 one, an asymmetric padding, and an input that needs no
    // gradient (the images).
    let cases = [
        (3, 16, 16, 3, 2, (1, 1, 1, 1), true),
        (16, 8, 6, 3, 2, (1, 1, 1, 1), true),
        (4, 6, 7, 3, 1, (1, 1, 1, 1), true),
        (5, 7, 9, 5, 2, (1, 1, 2, 2), true),
        (6, 16, 12, 3, 2, (1, 1, 1, 1), false),
    ];
    for (c_in, c_out, side, k, stride, padding, input_grad) in cases {
        let conv = Conv2dConfig::new([c_in, c_out], [k, k])
            .with_stride([stride, stride])
            .with_bias(false)
            .with_padding(PaddingConfig2d::Explicit(padding.0, padding.1, padding.2, padding.3))
            .init(&device);
        let x = Tensor::<4>::random([3, c_in, side, side + 1], Distribution::Normal(0.0, 1.0), &device);
        let x = if input_grad { x.require_grad() } else { x };
        let fused = super::fused_conv2d(&conv, &x, [padding.0, padding.1, padding.2, padding.3])
            .expect("the fused path applies on flex");
        let composed = conv.forward(x.clone());
        assert_eq!(fused.dims(), composed.dims());
        let w = Tensor::<4>::random(fused.dims(), Distribution::Normal(0.0, 1.0), &device);
        let grads_of = |y: Tensor<4>| {
            let grads = (y.clone() * w.clone()).sum().backward();
            let v = |t: Option<Tensor<4>>| t.map(|t| t.try_to_vec_as::<f32>().unwrap()).unwrap_or_default();
            [y.try_to_vec_as::<f32>().unwrap(), v(x.grad(&grads)), v(conv.weight.val().grad(&grads))]
        };
        let (f, c) = (grads_of(fused), grads_of(composed));
        let what = format!("{c_in}->{c_out} k={k} s={stride}");
        assert_close(&format!("{what} value"), &c[0], &f[0], 1e-5);
        assert_eq!(f[1].is_empty(), !input_grad, "{what}: input gradient only where asked for");
        if input_grad {
            assert_close(&format!("{what} dx"), &c[1], &f[1], 1e-4);
        }
        assert_close(&format!("{what} dweight"), &c[2], &f[2], 2e-4);
    }
    // Grouped convs and convs with a bias are not its job.
    let grouped = Conv2dConfig::new([4, 4], [3, 3]).with_groups(2).with_bias(false).init(&device);
    assert!(super::fused_conv2d(&grouped, &Tensor::zeros([1, 4, 5, 5], &device), [0; 4]).is_none());
    let biased = Conv2dConfig::new([4, 4], [3, 3]).init(&device);
    assert!(super::fused_conv2d(&biased, &Tensor::zeros([1, 4, 5, 5], &device), [0; 4]).is_none());
}
