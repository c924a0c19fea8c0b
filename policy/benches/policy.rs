//! Policy benchmark: medians for the rows the official PyTorch code was measured on (spec §9),
//! for the `reference` and `small` presets on the flex backend with 2 rayon threads.
//!
//! `cargo bench -p navifleet-policy --bench policy [-- --quick] [-- --preset small] [-- --only <substring>]`
//! Prints a Markdown table (median and p90 over the timed runs, after warm-up). Rows marked
//! "composed ops" run with the fused CPU kernels off (`set_fused_kernels(false)`), timed call by
//! call alternately with the row above them.

use std::time::{Duration, Instant};

use burn::optim::AdamWConfig;
use burn::tensor::{Device, Distribution, Tensor};
use navifleet_policy::config::{Method, PolicyConfig, PriorKind};
use navifleet_policy::encoder::set_parallel_backbones;
use navifleet_policy::processor::TrainBatch;
use navifleet_policy::train_step::data_parallel_gradients;
use navifleet_policy::{GenerateOptions, Policy, set_fused_kernels};
use rand::SeedableRng;
use rand::rngs::StdRng;

struct Row {
    preset: &'static str,
    work: String,
    median_ms: f64,
    p90_ms: f64,
    runs: usize,
}

/// Times `f` until `budget` is spent (at least `min_runs`, at most `max_runs`) after `warmup` calls.
fn time(mut f: impl FnMut(), warmup: usize, min_runs: usize, max_runs: usize, budget: Duration) -> (f64, f64, usize) {
    for _ in 0..warmup {
        f();
    }
    let start = Instant::now();
    let mut samples = Vec::new();
    while samples.len() < min_runs || (samples.len() < max_runs && start.elapsed() < budget) {
        let t = Instant::now();
        f();
        samples.push(t.elapsed().as_secs_f64() * 1e3);
    }
    samples.sort_by(f64::total_cmp);
    let median = samples[samples.len() / 2];
    let p90 = samples[(samples.len() * 9 / 10).min(samples.len() - 1)];
    (median, p90, samples.len())
}

/// Times `f` with the fused kernels on and off (every activation, GroupNorm and depthwise conv
/// composed from Burn ops, `set_fused_kernels(false)`), alternating call by call so that a change
/// of the machine's speed during the run hits both alike; as [`time`] otherwise.
fn time_fused_and_composed(
    mut f: impl FnMut(),
    warmup: usize,
    min_runs: usize,
    max_runs: usize,
    budget: Duration,
) -> [(f64, f64, usize); 2] {
    let mut samples = [Vec::new(), Vec::new()];
    let start = Instant::now();
    let mut round = 0;
    while round < warmup + min_runs || (round < warmup + max_runs && start.elapsed() < 2 * budget) {
        for (i, fused) in [true, false].into_iter().enumerate() {
            set_fused_kernels(fused);
            let t = Instant::now();
            f();
            if round >= warmup {
                samples[i].push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        round += 1;
    }
    set_fused_kernels(true);
    samples.map(|mut v| {
        v.sort_by(f64::total_cmp);
        (v[v.len() / 2], v[(v.len() * 9 / 10).min(v.len() - 1)], v.len())
    })
}

fn images(b: usize, ch: usize, cfg: &PolicyConfig, device: &Device) -> Tensor<4> {
    let [w, h] = cfg.image_size;
    Tensor::random([b, ch, h, w], Distribution::Normal(0.0, 1.0), device)
}

fn bench_preset(name: &'static str, cfg: PolicyConfig, quick: bool, filter: Option<&str>, rows: &mut Vec<Row>) {
    let want = |work: &str| filter.is_none_or(|f| work.contains(f));
    let device = Device::flex();
    let budget = Duration::from_secs_f64(if quick { 1.0 } else { 4.0 });
    let (warm, min) = if quick { (1, 3) } else { (3, 10) };
    let f3 = 3 * cfg.num_frames();
    let mut push = |work: String, (median_ms, p90_ms, runs): (f64, f64, usize)| {
        println!("{name:>9} | {work:<48} | {median_ms:>9.2} ms (p90 {p90_ms:.2}, n={runs})");
        rows.push(Row { preset: name, work, median_ms, p90_ms, runs });
    };
    let model = match cfg.init_model(&device) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("cannot build {name}: {e}");
            return;
        }
    };
    let Ok(policy) = Policy::new(cfg.clone(), model, None) else {
        return;
    };
    let mut rng = StdRng::seed_from_u64(0);

    for b in [1usize, 8] {
        let obs = images(b, f3, &cfg, &device);
        let goal = images(b, 3, &cfg, &device);
        // Goal used (mask 0): all five backbones run, as the reference always does.
        let mask = Tensor::<1>::zeros([b], &device);
        let encode = || {
            if let Ok(ctx) = policy.encode(obs.clone(), goal.clone(), mask.clone()) {
                drop(ctx.c.into_data());
            }
        };
        if want(&format!("encoder B={b}")) {
            let [fused, composed] = time_fused_and_composed(encode, warm, min, 200, budget);
            push(format!("encoder B={b}"), fused);
            push(format!("encoder B={b}, composed ops"), composed);
        }
        // The same with the backbone work on one thread of ops (see `set_parallel_backbones`).
        let work = format!("encoder B={b}, backbones not split over 2 threads");
        if want(&work) {
            set_parallel_backbones(false);
            push(work, time(encode, warm, min, 200, budget));
            set_parallel_backbones(true);
        }
        let masked = || {
            if let Ok(ctx) = policy.encode_masked(obs.clone()) {
                drop(ctx.c.into_data());
            }
        };
        let work = format!("encoder B={b}, goal masked (goal backbone skipped)");
        if want(&work) {
            push(work, time(masked, warm, min, 200, budget));
        }
    }

    let Ok(c) = policy.encode(images(1, f3, &cfg, &device), images(1, 3, &cfg, &device), Tensor::ones([1], &device))
    else {
        return;
    };
    let unet = &policy.model().noise_pred_net;
    let x = Tensor::<3>::random([1, cfg.len_traj_pred, 2], Distribution::Normal(0.0, 1.0), &device);
    let cond = unet.precompute_cond(c.c.clone());
    let ts = Tensor::<1>::full([1], 100.0, &device);
    if want("one denoiser call B=1") {
        push(
            "one denoiser call B=1".to_string(),
            time(|| drop(unet.forward_with_cond(x.clone(), ts.clone(), &cond).into_data()), warm, min, 500, budget),
        );
    }

    // `compare`: the fused kernels against the composed ops, interleaved (two rows), else one row.
    let generate = |b: usize, n: usize, k: usize, method: Method, rng: &mut StdRng, compare: bool| {
        let mut pc = cfg.clone();
        pc.method = method;
        let Ok(p) = Policy::new(pc, policy.model().clone(), None) else {
            return Vec::new();
        };
        let obs = images(b, f3, &cfg, &device);
        let goal = images(b, 3, &cfg, &device);
        let mask = Tensor::<1>::zeros([b], &device);
        let opts = GenerateOptions::new(PriorKind::Gaussian, k, n);
        let run = || {
            if let Ok(ctx) = p.encode(obs.clone(), goal.clone(), mask.clone())
                && let Ok(g) = p.generate(&ctx, &opts, rng)
            {
                drop(g.waypoints.into_data());
            }
        };
        if compare {
            time_fused_and_composed(run, warm, min, 100, budget).to_vec()
        } else {
            vec![time(run, warm, min, 100, budget)]
        }
    };
    // Each generation row; B = 1, k = 10 and 1 × 8 also with the kernels off, interleaved.
    let mut rows: Vec<(String, usize, usize, usize, Method, bool)> = Vec::new();
    for b in [1usize, 8] {
        for k in [1usize, 4, 7, 10] {
            rows.push((format!("generate gaussian B={b} k={k}"), b, 1, k, Method::Bridge, b == 1 && k == 10));
        }
    }
    rows.push(("1 context × 8 samples k=10".to_string(), 1, 8, 10, Method::Bridge, true));
    rows.push(("NoMaD DDPM B=1 k=10".to_string(), 1, 1, 10, Method::Ddpm, false));
    for (work, b, n, k, method, compare) in rows {
        if want(&work) {
            let mut timed = generate(b, n, k, method, &mut rng, compare).into_iter();
            if let Some(fused) = timed.next() {
                push(work.clone(), fused);
            }
            if let Some(composed) = timed.next() {
                push(format!("{work}, composed ops"), composed);
            }
        }
    }
    // One training step at B=32: forward + backward + AdamW, on one thread (the step before
    // data-parallel shards) and cut into 2 shards on the 2 threads (`train_step`).
    let tdev = Device::flex().autodiff();
    let b = 32;
    let [w, h] = cfg.image_size;
    let batch = TrainBatch {
        obs: Tensor::random([b, f3, h, w], Distribution::Normal(0.0, 1.0), &tdev),
        goal: Tensor::random([b, 3, h, w], Distribution::Normal(0.0, 1.0), &tdev),
        actions: Tensor::random([b, cfg.len_traj_pred, 2], Distribution::Uniform(0.0, 3.0), &tdev),
        distance: Tensor::random([b], Distribution::Uniform(0.0, 20.0), &tdev),
        action_mask: Tensor::ones([b], &tdev),
        action_category: Tensor::zeros([b], &tdev),
    };
    // The variants are timed in interleaved blocks of steps, so that a change of the machine's
    // speed during the run hits them alike. (Single steps interleaved were measured up to 50 %
    // slower than blocks, 2 shards 497 ms against 386 ms, probably as the variants' models
    // evict each other's buffers.)
    let variants: Vec<(usize, bool, String)> = [(1usize, true), (2, true), (2, false)]
        .into_iter()
        .map(|(shards, fused)| {
            let mut work = match shards {
                1 => "train step B=32 (fwd + bwd + AdamW), 1 shard".to_string(),
                n => format!("train step B=32 (fwd + bwd + AdamW), {n} shards"),
            };
            if !fused {
                work.push_str(", composed ops");
            }
            (shards, fused, work)
        })
        .filter(|(_, _, work)| want(work))
        .collect();
    let mut states = Vec::new();
    for _ in &variants {
        let Ok(m) = cfg.init_model(&tdev) else { return };
        states.push((m, AdamWConfig::new().with_weight_decay(0.01).init()));
    }
    let (rounds, block) = if quick { (1, 4) } else { (3, 6) };
    let mut samples = vec![Vec::new(); variants.len()];
    for round in 0..rounds {
        for (i, (shards, fused, _)) in variants.iter().enumerate() {
            let (model, opt) = &mut states[i];
            set_fused_kernels(*fused);
            // The block's first step is its warm-up.
            for step in 0..=block {
                let t = Instant::now();
                let seed = (round * 100 + step) as u64;
                if let Ok(g) = data_parallel_gradients(model, None, &cfg, &batch, 0.5, seed, *shards) {
                    *model = opt.step(1e-4, model.clone(), g.grads);
                }
                if step > 0 {
                    samples[i].push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
        }
    }
    set_fused_kernels(true);
    for ((_, _, work), mut v) in variants.into_iter().zip(samples) {
        v.sort_by(f64::total_cmp);
        let p90 = v[(v.len() * 9 / 10).min(v.len() - 1)];
        push(work, (v[v.len() / 2], p90, v.len()));
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick");
    let only = args.iter().position(|a| a == "--preset").and_then(|i| args.get(i + 1)).cloned();
    // `--only <substring>`: run just the rows whose name contains it.
    let filter = args.iter().position(|a| a == "--only").and_then(|i| args.get(i + 1)).cloned();
    if let Err(e) = rayon::ThreadPoolBuilder::new().num_threads(2).build_global() {
        eprintln!("rayon pool: {e}");
    }
    let mut rows = Vec::new();
    for (name, cfg) in [("reference", PolicyConfig::reference()), ("small", PolicyConfig::small())] {
        if only.as_deref().is_some_and(|o| o != name) {
            continue;
        }
        bench_preset(name, cfg, quick, filter.as_deref(), &mut rows);
    }
    println!("\n| preset | work | median ms | p90 ms | runs |\n|---|---|---|---|---|");
    for r in &rows {
        println!("| {} | {} | {:.2} | {:.2} | {} |", r.preset, r.work, r.median_ms, r.p90_ms, r.runs);
    }
}
