//! Sample construction throughput, single-threaded, from an MCAP episode on disk.
//!
//! 160×120 recorded JPEGs (the GNM processing size) → 96×96 model input. `cold` disables the
//! frame cache, so every sample decodes and resizes its 5 frames (4 context + goal); `cached`
//! walks samples in order with the default cache, as a worker serving one episode does.
//!
//! Run: CARGO_TARGET_DIR=/work/target-dataset cargo bench -p navifleet-dataset --bench samples

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests and benches may panic on failure
#![allow(missing_docs)] // criterion_group! generates an undocumented fn

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use navifleet_dataset::image_io::{PixelLayout, encode_jpeg};
use navifleet_dataset::{Dataset, DatasetConfig, EpisodeMeta, EpisodeStep, EpisodeWriter, Odom, Source, WriterConfig};

const FRAMES: usize = 240;

/// A textured frame so the JPEG is camera-sized (a few KB), not a flat colour.
fn frame(i: usize) -> Vec<u8> {
    let (w, h) = (160u32, 120u32);
    let mut state = 0x9E37_79B9u32 ^ i as u32;
    let mut px = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            let n = state & 0x1F;
            px.push(((x + i as u32) * 255 / w + n) as u8);
            px.push((y * 255 / h + n) as u8);
            px.push((((x / 8 + y / 8) % 2) * 120 + n) as u8);
        }
    }
    encode_jpeg(&px, w, h, PixelLayout::Rgb8, 85).unwrap_or_default()
}

fn bench(c: &mut Criterion) {
    let dir = std::env::temp_dir().join(format!("navifleet-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).ok();
    let path = dir.join("bench.mcap");
    let _ = std::fs::remove_file(&path);
    let meta = EpisodeMeta::new("bench/ep", Source::SimExpert, 0.25, 4.0);
    let mut w =
        EpisodeWriter::create(&path, meta, WriterConfig { fsync_chunks: false, ..WriterConfig::default() }).unwrap();
    for i in 0..FRAMES {
        let t = i as f64 * 0.05;
        let odom = Odom { x: t.cos() * 5.0, y: t.sin() * 5.0, yaw: t + 1.57, ..Odom::default() };
        w.add_step(&EpisodeStep { stamp_ns: i as u64 * 250_000_000, jpeg: frame(i), odom, cmd: None, policy: None })
            .unwrap();
    }
    let done = w.finish(None).unwrap();
    eprintln!("episode: {} frames, {} bytes ({} B/frame)", done.frames, done.bytes, done.bytes / done.frames);

    let mut g = c.benchmark_group("sample");
    g.throughput(Throughput::Elements(1));
    g.measurement_time(Duration::from_secs(6));
    let mut cold =
        Dataset::open(std::slice::from_ref(&path), DatasetConfig { frame_cache_bytes: 0, ..DatasetConfig::default() })
            .unwrap();
    let n = cold.len();
    let mut i = 0usize;
    g.bench_function("cold_decode_5_jpegs", |b| {
        b.iter(|| {
            i = (i + 37) % n;
            black_box(cold.get(i, 0).unwrap())
        })
    });
    let mut cached = Dataset::open(std::slice::from_ref(&path), DatasetConfig::default()).unwrap();
    let mut j = 0usize;
    g.bench_function("cached_sequential", |b| {
        b.iter(|| {
            j = (j + 1) % n;
            black_box(cached.get(j, 0).unwrap())
        })
    });
    let mut k = 0usize;
    g.bench_function("plan_only", |b| {
        b.iter(|| {
            k = (k + 1) % n;
            black_box(cold.plan(k, 0).unwrap())
        })
    });
    let mut reader = navifleet_dataset::EpisodeReader::open(&path).unwrap();
    let mut f = 0usize;
    g.bench_function("piece_fetch_jpeg", |b| {
        b.iter(|| {
            f = (f + 37) % FRAMES;
            black_box(reader.jpeg(f).unwrap())
        })
    });
    let jpeg = reader.jpeg(10).unwrap();
    let limits = navifleet_dataset::ReadLimits::default();
    g.bench_function("piece_decode_jpeg", |b| {
        b.iter(|| black_box(navifleet_dataset::image_io::decode_rgb(&jpeg, &limits, &|| String::new()).unwrap()))
    });
    let rgb = navifleet_dataset::image_io::decode_rgb(&jpeg, &limits, &|| String::new()).unwrap();
    g.bench_function("piece_resize", |b| {
        b.iter(|| black_box(navifleet_dataset::transform::resize_and_aspect_crop(&rgb, Default::default())))
    });
    g.finish();
    // Wall time on a shared 2-core box depends on whatever else runs; the thread's own CPU
    // time does not, so print that too (Linux only).
    if let Some(t0) = thread_cpu_ns() {
        let rounds = 400;
        for r in 0..rounds {
            black_box(cold.get((r * 37) % n, 1).unwrap());
        }
        if let Some(t1) = thread_cpu_ns() {
            let per = (t1 - t0) as f64 / rounds as f64;
            eprintln!("cold sample: {:.0} us thread CPU time each -> {:.0} samples/s per core", per / 1e3, 1e9 / per);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Nanoseconds this thread has run on a CPU (first field of /proc/thread-self/schedstat).
fn thread_cpu_ns() -> Option<u64> {
    std::fs::read_to_string("/proc/thread-self/schedstat").ok()?.split_whitespace().next()?.parse().ok()
}

criterion_group!(benches, bench);
criterion_main!(benches);
