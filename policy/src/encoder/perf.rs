//! Timing probes for the backbone and the op variants behind `ops.rs` (ignored tests; run in
//! release with
//! `cargo test --release -p navifleet-policy --lib encoder::perf -- --ignored --nocapture --test-threads 1`).
//! Numbers are wall-clock medians and minima on whatever machine runs them; variants are always
//! timed interleaved in one process so that load changes hit them alike (on a loaded machine
//! the minimum is the better estimate of the uncontended cost).

#![allow(clippy::unwrap_used)] // a panic in a test is its failure report

use std::collections::BTreeMap;
use std::time::Instant;

use burn::tensor::module::adaptive_avg_pool2d;
use burn::tensor::{Device, Distribution, Tensor};

use super::efficientnet::EfficientNet;
use super::ops::{conv1x1, depthwise, global_mean, group_norm, group_norm_then, pointwise_pooled};
use crate::kernels::{Activation, swish};

fn sync<const D: usize>(x: &Tensor<D>) {
    // Reading one element forces the work on lazy backends; flex is eager anyway.
    let _ = x.clone().flatten::<1>(0, D - 1).narrow(0, 0, 1).try_to_vec_as::<f32>().unwrap();
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

struct Laps {
    acc: BTreeMap<String, f64>,
    wall: Instant,
}

impl Laps {
    fn new() -> Self {
        Self { acc: BTreeMap::new(), wall: Instant::now() }
    }
    fn lap<const D: usize>(&mut self, name: &str, x: &Tensor<D>) {
        sync(x);
        *self.acc.entry(name.to_string()).or_default() += self.wall.elapsed().as_secs_f64() * 1e3;
        self.wall = Instant::now();
    }
}

/// Per-stage wall and CPU time of one backbone forward, accumulated by op kind.
fn profile_forward(net: &EfficientNet, input: Tensor<4>, l: &mut Laps) -> Tensor<4> {
    let x = net.conv_stem.forward(input);
    l.lap("stem conv", &x);
    let mut x = group_norm_then(&net.bn0, x, Activation::Swish);
    l.lap("groupnorm+swish", &x);
    for block in &net.blocks {
        let side = x.dims()[2];
        let shortcut = block.residual.then(|| x.clone());
        if let (Some(conv), Some(bn)) = (&block.expand_conv, &block.bn0) {
            x = conv1x1(conv, x);
            l.lap(&format!("expand 1x1 @{side}"), &x);
            x = group_norm_then(bn, x, Activation::Swish);
            l.lap("groupnorm+swish", &x);
        }
        x = depthwise(&block.depthwise_conv, x);
        let k = block.depthwise_conv.kernel_size[0];
        let s = block.depthwise_conv.stride[0];
        l.lap(&format!("dw k{k} s{s} @{side}"), &x);
        x = group_norm_then(&block.bn1, x, Activation::Swish);
        l.lap("groupnorm+swish", &x);
        let [n, mid, _, _] = x.dims();
        let squeezed = global_mean(x.clone());
        l.lap("se pool", &squeezed);
        let excite = pointwise_pooled(&block.se_expand, swish(pointwise_pooled(&block.se_reduce, squeezed)));
        let gate = burn::tensor::activation::sigmoid(excite).reshape([n, mid, 1, 1]);
        l.lap("se fc", &gate);
        x = x * gate;
        l.lap("se scale", &x);
        x = conv1x1(&block.project_conv, x);
        l.lap(&format!("project 1x1 @{}", x.dims()[2]), &x);
        x = group_norm_then(&block.bn2, x, Activation::Identity);
        l.lap("groupnorm", &x);
        if let Some(s) = shortcut {
            x = x + s;
            l.lap("residual add", &x);
        }
    }
    let x = conv1x1(&net.conv_head, x);
    l.lap("head 1x1", &x);
    let x = group_norm_then(&net.bn1, x, Activation::Swish);
    l.lap("groupnorm+swish", &x);
    x
}

/// Where one backbone forward spends its time, for the obs batch (4 frames, 3 ch) and the goal
/// batch (1 image, 6 ch) of a B = 1 encoder call, with the fused kernels and without them.
/// (Run alone: it flips the process-wide kernel switch.)
#[test]
#[ignore]
fn profile_backbone_layers() {
    let dev = Device::flex();
    for (n, c, fused) in
        [(4usize, 3usize), (3, 3), (1, 3), (1, 6)].into_iter().flat_map(|(n, c)| [(n, c, true), (n, c, false)])
    {
        crate::kernels::set_fused_kernels(fused);
        let net = EfficientNet::b0(c, 0.0, 0.0, &dev);
        let input = Tensor::<4>::random([n, c, 96, 96], Distribution::Normal(0.0, 1.0), &dev);
        let mut runs = Vec::new();
        for r in 0..22 {
            let mut laps = Laps::new();
            let _ = profile_forward(&net, input.clone(), &mut laps);
            if r >= 2 {
                runs.push(laps.acc);
            }
        }
        let mut rows: Vec<(String, f64, f64)> = runs[0]
            .keys()
            .map(|k| {
                let mut v: Vec<f64> = runs.iter().map(|m| m[k]).collect();
                let med = median(&mut v);
                (k.clone(), med, v[0])
            })
            .collect();
        rows.sort_by(|a, b| b.2.total_cmp(&a.2));
        let med: f64 = rows.iter().map(|r| r.1).sum();
        let min: f64 = rows.iter().map(|r| r.2).sum();
        let kernels = if fused { "fused kernels" } else { "composed ops" };
        eprintln!("\n== backbone N={n} C={c}, {kernels}: sum of medians {med:.1} ms, sum of minima {min:.1} ms");
        eprintln!("{:>24} {:>9} {:>9} {:>6}", "op", "median", "min", "min %");
        for (k, md, mn) in rows {
            eprintln!("{k:>24} {md:9.2} {mn:9.2} {:6.1}", 100.0 * mn / min);
        }
    }
    crate::kernels::set_fused_kernels(true);
}

/// Times each closure `reps` times, interleaved, and prints the wall-clock median and minimum
/// (on a loaded machine the minimum is the better estimate of the uncontended cost).
fn compare(title: &str, variants: &[(&str, &dyn Fn())], reps: usize) {
    for (_, f) in variants {
        f();
    }
    let mut wall: Vec<Vec<f64>> = vec![Vec::new(); variants.len()];
    for _ in 0..reps {
        for (i, (_, f)) in variants.iter().enumerate() {
            let t = Instant::now();
            f();
            wall[i].push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    eprintln!("== {title}   (wall median / min, ms)");
    for i in 0..variants.len() {
        let m = median(&mut wall[i]);
        eprintln!("{:>40} {m:8.3} {:8.3}", variants[i].0, wall[i][0]);
    }
}

#[test]
#[ignore]
fn elementwise_costs() {
    let dev = Device::flex();
    for shape in [[4usize, 96, 48, 48], [1, 96, 48, 48], [4, 1152, 3, 3]] {
        let x = Tensor::<4>::random(shape, Distribution::Normal(0.0, 2.0), &dev);
        let xs = || x.clone().add_scalar(0.0); // a unique copy
        compare(
            &format!("elementwise {shape:?}"),
            &[
                ("copy (add_scalar on shared)", &|| sync(&xs())),
                ("copy + neg in place", &|| sync(&xs().neg())),
                ("copy + exp in place", &|| sync(&xs().exp())),
                ("copy + mul_scalar", &|| sync(&xs().mul_scalar(2.0))),
                ("copy + recip", &|| sync(&xs().recip())),
                ("copy + mul by shared", &|| sync(&(xs() * x.clone()))),
                ("copy + sigmoid", &|| sync(&burn::tensor::activation::sigmoid(xs()))),
                ("copy + tanh", &|| sync(&xs().tanh())),
                ("copy + swish", &|| sync(&swish(xs()))),
                ("copy + silu", &|| sync(&burn::tensor::activation::silu(xs()))),
            ],
            25,
        );
    }
}

#[test]
#[ignore]
fn group_norm_variants() {
    use burn::nn::GroupNormConfig;
    let dev = Device::flex();
    for shape in [
        [4usize, 96, 48, 48],
        [1, 96, 48, 48],
        [4, 144, 24, 24],
        [4, 240, 12, 12],
        [4, 672, 6, 6],
        [4, 1152, 3, 3],
        [1, 1152, 3, 3],
        [32, 1152, 3, 3],
    ] {
        let c = shape[1];
        let gn = GroupNormConfig::new(c / 16, c).with_epsilon(1e-5).init(&dev);
        let x = Tensor::<4>::random(shape, Distribution::Normal(0.0, 2.0), &dev);
        compare(
            &format!("group norm {shape:?}"),
            &[
                ("ops::group_norm", &|| sync(&group_norm(&gn, x.clone()))),
                ("burn GroupNorm", &|| sync(&gn.forward(x.clone()))),
                ("ops::group_norm + swish", &|| sync(&swish(group_norm(&gn, x.clone())))),
                ("fused group norm + swish", &|| {
                    sync(&crate::kernels::fused_group_norm(&gn, &x, Activation::Swish).unwrap())
                }),
            ],
            25,
        );
    }
}

#[test]
#[ignore]
fn depthwise_variants() {
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;
    let dev = Device::flex();
    // (N, C, side, k, stride, pad lo, pad hi) as in B0 at 96 px; `DW_SHAPES=split` for the
    // batch sizes of the split B = 1 encoder.
    let shapes: Vec<(usize, usize, usize, usize, usize, usize, usize)> = match std::env::var("DW_SHAPES").as_deref() {
        // The shapes the split B = 1 encoder runs: 3 frames on one thread, 2 (or 1) on the other.
        Ok("split") => [3usize, 2]
            .into_iter()
            .flat_map(|n| {
                [
                    (n, 1152, 3, 5, 1, 2, 2),
                    (n, 1152, 3, 3, 1, 1, 1),
                    (n, 672, 6, 5, 2, 1, 2),
                    (n, 672, 6, 5, 1, 2, 2),
                    (n, 480, 6, 3, 1, 1, 1),
                    (n, 240, 12, 5, 1, 2, 2),
                    (n, 144, 24, 3, 1, 1, 1),
                    (n, 96, 48, 3, 2, 0, 1),
                    (n, 144, 24, 5, 2, 1, 2),
                    (n, 240, 12, 3, 2, 0, 1),
                ]
            })
            .collect(),
        _ => vec![
            (4, 1152, 3, 5, 1, 2, 2),
            (1, 1152, 3, 5, 1, 2, 2),
            (4, 1152, 3, 3, 1, 1, 1),
            (4, 672, 6, 5, 1, 2, 2),
            (1, 672, 6, 5, 1, 2, 2),
            (4, 480, 6, 3, 1, 1, 1),
            (4, 672, 6, 5, 2, 1, 2),
            (1, 672, 6, 5, 2, 1, 2),
            (1, 480, 6, 3, 1, 1, 1),
            (8, 672, 6, 5, 1, 2, 2),
            (32, 672, 6, 5, 1, 2, 2),
            (32, 480, 6, 3, 1, 1, 1),
            (32, 240, 12, 5, 1, 2, 2),
            (32, 1152, 3, 5, 1, 2, 2),
            (4, 240, 12, 5, 1, 2, 2),
            (4, 144, 24, 3, 1, 1, 1),
            (4, 32, 48, 3, 1, 1, 1),
            (32, 144, 24, 3, 1, 1, 1),
        ],
    };
    for (n, c, side, k, s, lo, hi) in shapes {
        let conv = Conv2dConfig::new([c, c], [k, k])
            .with_stride([s, s])
            .with_groups(c)
            .with_padding(PaddingConfig2d::Explicit(lo, lo, hi, hi))
            .with_bias(false)
            .init(&dev);
        let x = Tensor::<4>::random([n, c, side, side], Distribution::Normal(0.0, 1.0), &dev);
        let want = conv.forward(x.clone());
        let got = super::ops::depthwise_dense(&conv, x.clone(), [lo, lo, hi, hi]);
        let err = (want.clone() - got).abs().max().into_scalar::<f32>();
        assert!(err < 1e-4, "{err}");
        let stackable = n > 1 && s == 1 && lo == hi;
        if stackable {
            let wide = super::ops::depthwise_side_by_side(&conv, x.clone());
            let err = (want - wide).abs().max().into_scalar::<f32>();
            assert!(err < 1e-4, "{err}");
        }
        compare(
            &format!("depthwise N={n} C={c} @{side} k{k} s{s} pad {lo}/{hi}"),
            &[
                ("burn conv (flex depthwise path)", &|| sync(&conv.forward(x.clone()))),
                ("dense per-channel matmul", &|| {
                    sync(&super::ops::depthwise_dense(&conv, x.clone(), [lo, lo, hi, hi]))
                }),
                ("ops::depthwise (dispatch)", &|| sync(&depthwise(&conv, x.clone()))),
                ("side by side", &|| {
                    if stackable {
                        sync(&super::ops::depthwise_side_by_side(&conv, x.clone()))
                    }
                }),
            ],
            25,
        );
    }
}

/// 1×1 conv as a batched matmul on `[N, C, HW]` vs one 2-D matmul on `[C, N·HW]`.
#[test]
#[ignore]
fn pointwise_variants() {
    use burn::nn::conv::Conv2dConfig;
    let dev = Device::flex();
    for (n, ci, co, side) in [
        (4usize, 192usize, 1152usize, 3usize),
        (4, 1152, 192, 3),
        (1, 192, 1152, 3),
        (1, 1152, 192, 3),
        (4, 112, 672, 6),
        (4, 672, 112, 6),
        (1, 672, 112, 6),
        (4, 40, 240, 12),
        (4, 24, 144, 24),
        (4, 16, 96, 48),
        (1, 16, 96, 48),
        (4, 320, 1280, 3),
    ] {
        let conv = Conv2dConfig::new([ci, co], [1, 1]).with_bias(false).init(&dev);
        let x = Tensor::<4>::random([n, ci, side, side], Distribution::Normal(0.0, 1.0), &dev);
        let hw = side * side;
        let two_d = || {
            let w = conv.weight.val().reshape([co, ci]);
            let xt = x.clone().reshape([n, ci, hw]).swap_dims(0, 1).reshape([ci, n * hw]);
            w.matmul(xt).reshape([co, n, hw]).swap_dims(0, 1).reshape([n, co, side, side])
        };
        let rows = || {
            // [N·HW, Ci] · Wᵀ
            let w = conv.weight.val().reshape([co, ci]).transpose();
            let xt = x.clone().reshape([n, ci, hw]).swap_dims(1, 2).reshape([n * hw, ci]);
            xt.matmul(w).reshape([n, hw, co]).swap_dims(1, 2).reshape([n, co, side, side])
        };
        let pointwise = |conv: &burn::nn::conv::Conv2d, x: Tensor<4>| {
            let weight = conv.weight.val().reshape([1, co, ci]);
            weight.matmul(x.reshape([n, ci, hw])).reshape([n, co, side, side])
        };
        let err = (pointwise(&conv, x.clone()) - two_d()).abs().max().into_scalar::<f32>();
        assert!(err < 1e-3, "{err}");
        compare(
            &format!("pointwise N={n} {ci}->{co} @{side}"),
            &[
                ("batched matmul [1,Co,Ci]·[N,Ci,HW]", &|| sync(&pointwise(&conv, x.clone()))),
                ("ops::conv1x1", &|| sync(&conv1x1(&conv, x.clone()))),
                ("burn conv", &|| sync(&conv.forward(x.clone()))),
                ("2-D on [C, N·HW]", &|| sync(&two_d())),
                ("2-D on [N·HW, C]", &|| sync(&rows())),
            ],
            25,
        );
    }
}

#[test]
#[ignore]
fn pool_variants() {
    let dev = Device::flex();
    for shape in [[4usize, 96, 48, 48], [4, 144, 24, 24], [4, 480, 6, 6], [4, 1152, 3, 3], [1, 96, 48, 48]] {
        let [n, c, h, w] = shape;
        let x = Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), &dev);
        let ones = Tensor::<2>::ones([h * w, 1], &dev);
        compare(
            &format!("global pool {shape:?}"),
            &[
                ("adaptive_avg_pool2d", &|| sync(&adaptive_avg_pool2d(x.clone(), [1, 1]).reshape([n, c]))),
                ("mean_dim", &|| sync(&x.clone().reshape([n, c, h * w]).mean_dim(2).reshape([n, c]))),
                ("matmul with ones", &|| {
                    sync(
                        &x.clone()
                            .reshape([n * c, h * w])
                            .matmul(ones.clone())
                            .div_scalar((h * w) as f64)
                            .reshape([n, c]),
                    )
                }),
                ("sum_dim", &|| {
                    sync(&x.clone().reshape([n, c, h * w]).sum_dim(2).div_scalar((h * w) as f64).reshape([n, c]))
                }),
            ],
            25,
        );
    }
}

/// Obs and goal backbones one after the other vs split over two threads as `try_forward` does
/// (reference encoder).
#[test]
#[ignore]
fn concurrent_backbones() {
    let dev = Device::flex();
    let enc = crate::config::PolicyConfig::reference().encoder.init(4, &dev);
    for b in [1usize, 8] {
        let obs = Tensor::<4>::random([b, 12, 96, 96], Distribution::Normal(0.0, 1.0), &dev);
        let goal = Tensor::<4>::random([b, 3, 96, 96], Distribution::Normal(0.0, 1.0), &dev);
        let current = obs.clone().narrow(1, 9, 3);
        let frames = obs.clone().reshape([b, 4, 3, 96, 96]).swap_dims(0, 1).reshape([4 * b, 3, 96, 96]);
        let seq = || {
            sync(&enc.try_encode_frames(frames.clone()).unwrap());
            sync(&enc.try_encode_goal(current.clone(), goal.clone()).unwrap());
        };
        let split = || {
            let (t, g) = enc.encode_frames_and_goal(frames.clone(), Some((current.clone(), goal.clone()))).unwrap();
            sync(&t);
            sync(&g.unwrap());
        };
        let seq_masked = || sync(&enc.try_encode_frames(frames.clone()).unwrap());
        let split_masked = || sync(&enc.encode_frames_and_goal(frames.clone(), None).unwrap().0);
        compare(
            &format!("backbones, B={b}"),
            &[
                ("sequential", &seq),
                ("split over two threads", &split),
                ("goal masked: sequential", &seq_masked),
                ("goal masked: split", &split_masked),
            ],
            if b == 1 { 21 } else { 5 },
        );
    }
}

/// Forward + backward of the backbone's ops at training sizes (B = 32: 128 frames).
#[test]
#[ignore]
fn training_op_variants() {
    use burn::nn::conv::Conv2dConfig;
    use burn::nn::{GroupNormConfig, PaddingConfig2d};
    let dev = Device::flex().autodiff();
    let fwd_bwd = |y: Tensor<4>| {
        let g = y.sum().backward();
        drop(g);
    };
    let n = 32usize;
    for (ci, co, side) in
        [(16usize, 96usize, 48usize), (144, 24, 24), (40, 240, 12), (672, 112, 6), (112, 672, 6), (192, 1152, 3)]
    {
        let conv = Conv2dConfig::new([ci, co], [1, 1]).with_bias(false).init(&dev);
        let x = Tensor::<4>::random([n, ci, side, side], Distribution::Normal(0.0, 1.0), &dev).require_grad();
        let hw = side * side;
        let matmul = || {
            let w = conv.weight.val().reshape([1, co, ci]);
            w.matmul(x.clone().reshape([n, ci, hw])).reshape([n, co, side, side])
        };
        let two_d = || {
            let w = conv.weight.val().reshape([co, ci]);
            let xt = x.clone().reshape([n, ci, hw]).swap_dims(0, 1).reshape([ci, n * hw]);
            w.matmul(xt).reshape([co, n, hw]).swap_dims(0, 1).reshape([n, co, side, side])
        };
        compare(
            &format!("train 1x1 N={n} {ci}->{co} @{side}"),
            &[
                ("burn conv", &|| fwd_bwd(conv.forward(x.clone()))),
                ("batched matmul", &|| fwd_bwd(matmul())),
                ("2-D [C, N·HW]", &|| fwd_bwd(two_d())),
                ("ops::conv1x1", &|| fwd_bwd(conv1x1(&conv, x.clone()))),
            ],
            3,
        );
    }
    for (c, side, k, s, lo, hi) in [
        (240usize, 12usize, 5usize, 1usize, 2usize, 2usize),
        (240, 12, 3, 2, 0, 1),
        (672, 6, 5, 1, 2, 2),
        (1152, 3, 5, 1, 2, 2),
    ] {
        let conv = Conv2dConfig::new([c, c], [k, k])
            .with_stride([s, s])
            .with_groups(c)
            .with_padding(PaddingConfig2d::Explicit(lo, lo, hi, hi))
            .with_bias(false)
            .init(&dev);
        let x = Tensor::<4>::random([n, c, side, side], Distribution::Normal(0.0, 1.0), &dev).require_grad();
        compare(
            &format!("train depthwise N={n} C={c} @{side} k{k} s{s}"),
            &[
                ("burn conv", &|| fwd_bwd(conv.forward(x.clone()))),
                ("ops::depthwise", &|| fwd_bwd(depthwise(&conv, x.clone()))),
                ("dense", &|| fwd_bwd(super::ops::depthwise_dense(&conv, x.clone(), [lo, lo, hi, hi]))),
                ("forward only (burn conv)", &|| sync(&conv.forward(x.clone()))),
            ],
            3,
        );
    }
    for shape in [[n / 4, 96, 48, 48], [n, 240, 12, 12], [n, 1152, 3, 3]] {
        let c = shape[1];
        let gn = GroupNormConfig::new(c / 16, c).init(&dev);
        let x = Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), &dev).require_grad();
        let gn_mean_dim = || {
            let [n, c, h, w] = shape;
            let g = c / 16;
            let rows = x.clone().reshape([n * g, 16 * h * w]);
            let centred = rows.clone() - rows.mean_dim(1);
            let var = centred.clone().square().mean_dim(1);
            let scale =
                var.add_scalar(1e-5).sqrt().recip().reshape([n, g, 1, 1]).expand([n, g, 16, 1]).reshape([n, c, 1, 1]);
            let scale = scale * gn.gamma.as_ref().unwrap().val().reshape([1, c, 1, 1]);
            centred.reshape([n, c, h, w]) * scale + gn.beta.as_ref().unwrap().val().reshape([1, c, 1, 1])
        };
        compare(
            &format!("train gn / swish {shape:?}"),
            &[
                ("ops::group_norm", &|| fwd_bwd(group_norm(&gn, x.clone()))),
                ("burn GroupNorm", &|| fwd_bwd(gn.forward(x.clone()))),
                ("mean_dim sums", &|| fwd_bwd(gn_mean_dim())),
                ("swish", &|| fwd_bwd(swish(x.clone()))),
                ("silu", &|| fwd_bwd(burn::tensor::activation::silu(x.clone()))),
                ("global_mean", &|| fwd_bwd(global_mean(x.clone()).reshape([shape[0], c, 1, 1]))),
            ],
            3,
        );
    }
}

/// Encoder calls from inside the global rayon pool, as many at once as it has workers.
#[test]
#[ignore]
fn encoder_inside_rayon_pool() {
    use rayon::prelude::*;
    let dev = Device::flex();
    let enc = crate::config::PolicyConfig::reference().encoder.init(4, &dev);
    let obs = Tensor::<4>::random([1, 12, 96, 96], Distribution::Normal(0.0, 1.0), &dev);
    let goal = Tensor::<4>::random([1, 3, 96, 96], Distribution::Normal(0.0, 1.0), &dev);
    let mask = Tensor::<1>::zeros([1], &dev);
    let n = rayon::current_num_threads() * 8;
    (0..n).into_par_iter().for_each(|_| {
        sync(&enc.try_forward(obs.clone(), goal.clone(), mask.clone()).unwrap());
        sync(&enc.try_forward_masked(obs.clone()).unwrap());
    });
    eprintln!("{n} calls from {} workers done", rayon::current_num_threads());
}

/// The non-backbone part of a B = 1 encoder call: projections and the token transformer.
#[test]
#[ignore]
fn fusion_cost() {
    let dev = Device::flex();
    let enc = crate::config::PolicyConfig::reference().encoder.init(4, &dev);
    let feats = Tensor::<2>::random([5, 1280], Distribution::Normal(0.0, 1.0), &dev);
    let tokens = Tensor::<3>::random([1, 4, 256], Distribution::Normal(0.0, 1.0), &dev);
    let goal = Tensor::<2>::random([1, 256], Distribution::Normal(0.0, 1.0), &dev);
    let mask = Tensor::<1>::zeros([1], &dev);
    compare(
        "fusion B=1",
        &[
            ("compress (5 tokens)", &|| sync(&enc.compress_obs_enc.forward(feats.clone()))),
            ("fuse (transformer, goal used)", &|| {
                sync(&enc.try_fuse(tokens.clone(), goal.clone(), mask.clone()).unwrap())
            }),
            ("fuse_masked", &|| sync(&enc.try_fuse_masked(tokens.clone()).unwrap())),
        ],
        31,
    );
}

/// The small preset's 3×3 stride-2 convs at training sizes (B = 32: 128 frames, 32 goal
/// pairs), forward + backward (with and without the input gradient), and forward alone for
/// inference sizes: Burn's conv against [`crate::kernels::fused_conv2d`].
#[test]
#[ignore]
fn small_cnn_conv_variants() {
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;
    for training in [true, false] {
        let dev = if training { Device::flex().autodiff() } else { Device::flex() };
        let sizes: &[usize] = if training { &[128, 32] } else { &[5, 40] };
        for &n in sizes {
            for (ci, co, side) in [(3usize, 16usize, 96usize), (6, 16, 96), (16, 32, 48), (32, 64, 24), (64, 128, 12)] {
                let conv = Conv2dConfig::new([ci, co], [3, 3])
                    .with_stride([2, 2])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .with_bias(false)
                    .init(&dev);
                let x = Tensor::<4>::random([n, ci, side, side], Distribution::Normal(0.0, 1.0), &dev);
                let xg = if training { x.clone().require_grad() } else { x.clone() };
                let fused = |x: &Tensor<4>| crate::kernels::fused_conv2d(&conv, x, [1, 1, 1, 1]).unwrap();
                let run = |y: Tensor<4>| {
                    if training {
                        drop(y.sum().backward());
                    } else {
                        sync(&y);
                    }
                };
                compare(
                    &format!("{} conv N={n} {ci}->{co} @{side}", if training { "train" } else { "infer" }),
                    &[
                        ("burn conv", &|| run(conv.forward(x.clone()))),
                        ("burn conv, input gradient too", &|| run(conv.forward(xg.clone()))),
                        ("burn conv forward", &|| sync(&conv.forward(x.clone()))),
                        ("fused conv", &|| run(fused(&x))),
                        ("fused conv, input gradient too", &|| run(fused(&xg))),
                    ],
                    5,
                );
            }
        }
    }
}
