//! Corrupt and hostile input: typed errors, no panics, no unbounded allocations.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests and benches may panic on failure

mod common;

use std::path::Path;

use navifleet_dataset::import::{RosbagImportConfig, import_rosbag, read_traj_data};
use navifleet_dataset::{EpisodeReader, Error, ReadLimits, WriterConfig, recover_to};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const MAGIC: &[u8] = b"\x89MCAP0\r\n";

fn rec(op: u8, body: &[u8]) -> Vec<u8> {
    let mut v = vec![op];
    v.extend_from_slice(&(body.len() as u64).to_le_bytes());
    v.extend_from_slice(body);
    v
}

fn s(x: &str) -> Vec<u8> {
    let mut v = (x.len() as u32).to_le_bytes().to_vec();
    v.extend_from_slice(x.as_bytes());
    v
}

fn header() -> Vec<u8> {
    let mut b = s("ros2");
    b.extend(s("test"));
    rec(0x01, &b)
}

/// Opens `bytes` as an episode and touches every frame; must never panic.
fn exercise(dir: &Path, name: &str, bytes: &[u8]) -> Result<usize, Error> {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    let mut r = EpisodeReader::open(&p)?;
    let mut ok = 0;
    for i in 0..r.len() {
        if r.rgb(i).is_ok() {
            ok += 1;
        }
    }
    // Recovery must cope with the same bytes.
    let _ = recover_to(&p, dir.join(format!("{name}.recovered")));
    let _ = std::fs::remove_file(dir.join(format!("{name}.recovered")));
    Ok(ok)
}

#[test]
fn random_bytes_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for n in [0usize, 1, 7, 8, 9, 100, 5000] {
        let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
        assert!(exercise(dir.path(), "rand.mcap", &bytes).is_err());
        let mut with_magic = MAGIC.to_vec();
        with_magic.extend(&bytes);
        assert!(exercise(dir.path(), "magic.mcap", &with_magic).is_err());
    }
    match exercise(dir.path(), "gif.mcap", b"GIF89a................") {
        Err(Error::NotMcap { .. }) => {}
        other => panic!("{other:?}"),
    }
}

#[test]
fn bit_flips_and_cuts_in_a_valid_episode_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = WriterConfig { chunk_ticks: 3, fsync_chunks: false, ..WriterConfig::default() };
    let path = common::write_episode(dir.path(), "flip", &common::arc_steps(9, 48, 36), cfg);
    let good = std::fs::read(&path).unwrap();
    assert_eq!(exercise(dir.path(), "good.mcap", &good).unwrap(), 9);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let (mut errors, mut oks) = (0, 0);
    for round in 0..300 {
        let mut bytes = good.clone();
        for _ in 0..rng.random_range(1..4) {
            let i = rng.random_range(0..bytes.len());
            bytes[i] ^= 1 << rng.random_range(0..8);
        }
        if round % 3 == 0 {
            bytes.truncate(rng.random_range(0..bytes.len()));
        }
        match exercise(dir.path(), "mut.mcap", &bytes) {
            Ok(_) => oks += 1,
            Err(_) => errors += 1,
        }
    }
    assert!(errors > 0 && oks > 0, "errors {errors}, oks {oks}");
}

#[test]
fn huge_declared_lengths_are_typed_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("h.mcap");
    let open = |bytes: &[u8]| {
        std::fs::write(&p, bytes).unwrap();
        EpisodeReader::open(&p)
    };
    // A record declaring u64::MAX bytes: the file is treated as cut off, nothing allocated.
    let mut b = MAGIC.to_vec();
    b.extend(header());
    b.push(0x06);
    b.extend(u64::MAX.to_le_bytes());
    b.extend([0u8; 64]);
    assert!(matches!(open(&b), Err(Error::Incomplete { .. })), "{:?}", open(&b));
    // A 20-byte channel record whose topic claims 4 GiB.
    let mut body = vec![1, 0, 1, 0];
    body.extend(u32::MAX.to_le_bytes());
    body.extend(b"/odom/......");
    let mut b = MAGIC.to_vec();
    b.extend(header());
    b.extend(rec(0x04, &body));
    assert!(matches!(open(&b), Err(Error::Malformed { .. })), "{:?}", open(&b));
    // A chunk claiming to expand to 1 TiB.
    let mut chunk = Vec::new();
    chunk.extend(0u64.to_le_bytes());
    chunk.extend(0u64.to_le_bytes());
    chunk.extend((1u64 << 40).to_le_bytes());
    chunk.extend(0u32.to_le_bytes());
    chunk.extend(s("zstd"));
    chunk.extend(16u64.to_le_bytes());
    chunk.extend([0u8; 16]);
    let mut b = MAGIC.to_vec();
    b.extend(header());
    b.extend(rec(0x06, &chunk));
    assert!(matches!(open(&b), Err(Error::TooLarge { what: "decompressed chunk", .. })), "{:?}", open(&b));
    // Limits are enforced on valid files too.
    let ep = common::write_episode(dir.path(), "lim", &common::arc_steps(12, 64, 48), WriterConfig::default());
    let small = ReadLimits { max_record_bytes: 1000, ..ReadLimits::default() };
    assert!(matches!(EpisodeReader::open_with(&ep, &small), Err(Error::TooLarge { .. })));
    let few = ReadLimits { max_frames: 5, ..ReadLimits::default() };
    assert!(matches!(EpisodeReader::open_with(&ep, &few), Err(Error::TooLarge { what: "frame count", .. })));
    let tiny = ReadLimits { max_image_side: 32, ..ReadLimits::default() };
    let mut r = EpisodeReader::open_with(&ep, &tiny).unwrap();
    assert!(matches!(r.rgb(0), Err(Error::Image { .. })));
}

/// A protocol-2 pickle of {"position": [(0,0), (1,0.5), (2,1)], "yaw": [0, 0.1, 0.2]} using
/// plain lists, written opcode by opcode.
fn small_pickle() -> Vec<u8> {
    let f = |v: f64| {
        let mut b = vec![b'G'];
        b.extend(v.to_be_bytes());
        b
    };
    let mut p = vec![0x80, 2, b'}', b'('];
    p.extend([0x8c, 8]);
    p.extend(b"position");
    p.extend([b']', b'(']);
    for (x, y) in [(0.0, 0.0), (1.0, 0.5), (2.0, 1.0)] {
        p.extend(f(x));
        p.extend(f(y));
        p.push(0x86);
    }
    p.push(b'e');
    p.extend([0x8c, 3]);
    p.extend(b"yaw");
    p.extend([b']', b'(']);
    for y in [0.0, 0.1, 0.2] {
        p.extend(f(y));
    }
    p.extend([b'e', b'u', b'.']);
    p
}

#[test]
fn hostile_pickles_are_typed_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("traj_data.pkl");
    let read = |bytes: &[u8]| {
        std::fs::write(&p, bytes).unwrap();
        read_traj_data(&p, &ReadLimits::default())
    };
    let good = small_pickle();
    let t = read(&good).unwrap();
    assert_eq!(t.positions, vec![[0.0, 0.0], [1.0, 0.5], [2.0, 1.0]]);
    assert_eq!(t.yaws, vec![0.0, 0.1, 0.2]);
    for cut in 0..good.len() {
        assert!(matches!(read(&good[..cut]), Err(Error::Pickle { .. })), "cut {cut}");
    }
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..500 {
        let mut b = good.clone();
        let i = rng.random_range(0..b.len());
        b[i] = rng.random();
        let _ = read(&b);
    }
    // 2^60-byte BINBYTES8, a memo slot at 4 G, a 10^12-element ndarray with 8 data bytes.
    let mut huge = vec![0x80, 4, 0x8e];
    huge.extend((1u64 << 60).to_le_bytes());
    assert!(read(&huge).is_err());
    let mut memo = vec![0x80, 2, b'N', b'r'];
    memo.extend(u32::MAX.to_le_bytes());
    assert!(read(&memo).unwrap_err().to_string().contains("memo"));
    let mut arr = vec![0x80, 2, b'c'];
    arr.extend(b"numpy.core.multiarray\n_reconstruct\n");
    arr.extend([b')', b'R', b'(', b'K', 1, b'J']);
    arr.extend(1_000_000i32.to_le_bytes());
    arr.push(b'J');
    arr.extend(1_000_000i32.to_le_bytes());
    arr.push(0x86);
    arr.push(b'c');
    arr.extend(b"numpy\ndtype\n");
    arr.extend([0x8c, 2]);
    arr.extend(b"f8");
    arr.extend([0x85, b'R', 0x89, b'C', 8, 0, 0, 0, 0, 0, 0, 0, 0, b't', b'b', b'.']);
    assert!(read(&arr).unwrap_err().to_string().contains("needs"), "{:?}", read(&arr));
    let mut evil = vec![0x80, 2, b'c'];
    evil.extend(b"os\nsystem\n");
    evil.extend([0x8c, 4]);
    evil.extend(b"true");
    evil.extend([0x85, b'R', b'.']);
    assert!(read(&evil).is_err(), "unknown callables are never called");
}

#[test]
fn bag_import_of_damaged_files_never_panics() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = WriterConfig { chunk_ticks: 4, fsync_chunks: false, ..WriterConfig::default() };
    // A navifleet episode is also a valid ROS 2 bag (camera + odometry + cmd_vel).
    let bag = common::write_episode(dir.path(), "bag", &common::arc_steps(16, 48, 36), cfg);
    let good = std::fs::read(&bag).unwrap();
    let out = dir.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    let icfg = RosbagImportConfig { min_frames: 4, episode_prefix: Some("b0".into()), ..RosbagImportConfig::new(0.25) };
    let eps = import_rosbag(&bag, &out, &icfg).unwrap();
    assert_eq!(eps.iter().map(|e| e.frames).sum::<usize>(), 16);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for k in 0..60 {
        let mut b = good.clone();
        let i = rng.random_range(0..b.len());
        b[i] ^= 1 << rng.random_range(0..8);
        let p = dir.path().join("bad.mcap");
        std::fs::write(&p, &b).unwrap();
        let cfg = RosbagImportConfig {
            min_frames: 4,
            episode_prefix: Some(format!("b{}", k + 1)),
            ..RosbagImportConfig::new(0.25)
        };
        let _ = import_rosbag(&p, &out, &cfg);
    }
}
