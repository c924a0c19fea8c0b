//! Parity of the channels-last implementation with a plain torch-layout reference, of the fast
//! paths with the plain forward (the parameter tree against the official state dict: `torch_state`).

use burn::tensor::{Device, Tensor, TensorData, Tolerance};

use super::tests::{inputs, reference_unet};
use super::*;
use crate::config::PolicyConfig;

/// diffusion_policy's forward written out plainly in torch's `[B, C, T]` layout with Burn's own
/// `conv1d`, `conv_transpose1d`, `GroupNorm` and `mish`, the weights permuted back to torch's
/// layout: `cat(time_emb, c)` and one `cond_encoder` call per block. Checks the channels-last
/// taps-first implementation and the split-condition fast path at once.
fn naive_forward(m: &ConditionalUnet1D, sample: Tensor<3>, timestep: Tensor<1>, cond: Tensor<2>) -> Tensor<3> {
    use burn::tensor::activation::mish as burn_mish;
    use burn::tensor::module::{conv_transpose1d, conv1d};
    use burn::tensor::ops::{ConvOptions, ConvTransposeOptions};
    let conv = |c: &TapConv1d, x: Tensor<3>| {
        let k = c.weight.dims()[0];
        let options = ConvOptions::new([c.stride], [(k - 1) / 2], [1], 1);
        conv1d(x, c.weight.val().permute([2, 1, 0]), Some(c.bias.val()), options)
    };
    let block = |b: &Conv1dBlock, x: Tensor<3>| burn_mish(b.norm.forward(conv(&b.conv, x)));
    let t = m.diffusion_step_encoder.pos_emb.forward(timestep);
    let t = m.diffusion_step_encoder.linear2.forward(burn_mish(m.diffusion_step_encoder.linear1.forward(t)));
    let feature = burn_mish(Tensor::cat(vec![t, cond], 1));
    let run = |r: &ResBlock, x: Tensor<3>| {
        let film: Tensor<3> = r.cond_encoder.forward(feature.clone()).unsqueeze_dim(2);
        let h = block(&r.blocks[0], x.clone());
        let h = if r.cond_predict_scale {
            let o = r.film_width() / 2;
            h * film.clone().narrow(1, 0, o) + film.narrow(1, o, o)
        } else {
            h + film
        };
        let h = block(&r.blocks[1], h);
        h + r.residual_conv.as_ref().map_or(x.clone(), |c| conv(c, x))
    };
    let mut x = sample.swap_dims(1, 2);
    let mut h = Vec::new();
    for stage in &m.down_modules {
        x = run(&stage.res[1], run(&stage.res[0], x));
        h.push(x.clone());
        if let Some(d) = &stage.downsample {
            x = conv(&d.conv, x);
        }
    }
    for b in &m.mid_modules {
        x = run(b, x);
    }
    for stage in &m.up_modules {
        x = Tensor::cat(vec![x, h.pop().unwrap()], 1);
        x = run(&stage.res[1], run(&stage.res[0], x));
        if let Some(u) = &stage.upsample {
            let options = ConvTransposeOptions::new([2], [1], [0], [1], 1);
            x = conv_transpose1d(x, u.conv.weight.val().permute([1, 2, 0]), Some(u.conv.bias.val()), options);
        }
    }
    let fc = &m.final_conv;
    conv(&fc.proj, block(&fc.block, x)).swap_dims(1, 2)
}

fn assert_close(a: Tensor<3>, b: Tensor<3>) {
    a.into_data().assert_approx_eq::<f32>(&b.into_data(), Tolerance::absolute(1e-5));
}

#[test]
fn fast_path_matches_plain_forward() {
    let device = Device::flex();
    for scale in [false, true] {
        let mut cfg = PolicyConfig::reference().unet;
        cfg.cond_predict_scale = scale;
        let m = cfg.init(2, 256, &device);
        let (s, k, c) = inputs(4, 8, 256, &device);
        let naive = naive_forward(&m, s.clone(), k.clone(), c.clone());
        let cond = m.precompute_cond(c.clone());
        assert_eq!(cond.batch_size(), 4);
        assert_close(m.forward_with_cond(s.clone(), k.clone(), &cond), naive.clone());
        assert_close(m.forward(s, k, c), naive);
    }
}

#[test]
fn cached_time_film_matches_per_call_embedding() {
    let device = Device::flex();
    let m = reference_unet(&device);
    let (s, _, c) = inputs(3, 8, 256, &device);
    let cond = m.precompute_cond(c);
    let mut cache = TimeFilmCache::new();
    for c_noise in [-1553.652f32, 0.0, 575.6438, 0.0] {
        let per_row = Tensor::from_data(TensorData::new(vec![c_noise; 3], [3]), &device);
        let want = m.forward_with_cond(s.clone(), per_row, &cond);
        let time = cache.get(&m, c_noise, &device);
        assert_eq!(time.batch_size(), 1);
        assert_close(m.forward_with_parts(s.clone(), &time, &cond), want);
    }
    assert_eq!(cache.len(), 3, "a repeated noise level is served from the cache");
    cache.clear();
    assert!(cache.is_empty());
}

#[test]
fn one_condition_broadcasts_over_samples() {
    let device = Device::flex();
    let m = reference_unet(&device);
    let (s, k, c) = inputs(5, 8, 256, &device);
    let c1 = c.narrow(0, 0, 1);
    let cond = m.precompute_cond(c1.clone());
    let repeated = m.forward(s.clone(), k.clone(), c1.repeat_dim(0, 5));
    assert_close(m.forward_with_cond(s, k, &cond), repeated);
}
