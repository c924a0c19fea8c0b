//! Stable-toolchain fuzzing of the decoder: a seeded random-mutation loop over one valid
//! envelope per kind, run for `NAVIFLEET_FUZZ_SECS` seconds (default 3) in CI.
//! `NAVIFLEET_FUZZ_SEED` replays a run. The coverage-guided fuzzer is `protocol/fuzz` (nightly).
//!
//! Checked per input: `decode_any` returns (never panics, never aborts on allocation), and
//! anything it accepts re-encodes to bytes that decode and re-encode identically.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic on failure

mod common;

use std::time::{Duration, Instant};

use navifleet_protocol::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn env_u64(name: &str, default: u64) -> u64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn mutate(rng: &mut ChaCha8Rng, seeds: &[Vec<u8>], input: &mut Vec<u8>) {
    let len = input.len();
    match rng.random_range(0..9) {
        0 if len > 0 => {
            let at = rng.random_range(0..len);
            input[at] ^= 1 << rng.random_range(0..8);
        }
        1 if len > 0 => {
            let at = rng.random_range(0..len);
            input[at] = [0, 0xff, 0x7f, 0x80, 0xfb, 0xfc, 0xfd, rng.random()][rng.random_range(0..8)];
        }
        2 => {
            let at = rng.random_range(0..=len);
            let n = rng.random_range(1..16);
            let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            input.splice(at..at, bytes);
        }
        3 if len > 0 => {
            let at = rng.random_range(0..len);
            let end = (at + rng.random_range(1..16)).min(len);
            input.drain(at..end);
        }
        4 => input.truncate(rng.random_range(0..=len)),
        5 if len >= 6 => {
            // Another kind's header on this body: every decoder sees every other body.
            let kind = Kind::ALL[rng.random_range(0..Kind::ALL.len())];
            input[4..6].copy_from_slice(&(kind as u16).to_le_bytes());
        }
        6 if len >= 10 => {
            // Fix up the length field so the body decoder, not the length check, sees the damage.
            let body = (len - HEADER_LEN) as u32;
            input[6..10].copy_from_slice(&body.to_le_bytes());
        }
        7 if len >= 10 => {
            let body: u32 = rng.random_range(0..=u32::MAX);
            input[6..10].copy_from_slice(&body.to_le_bytes());
        }
        _ => {
            // Splice a piece of another seed in.
            let other = &seeds[rng.random_range(0..seeds.len())];
            let from = rng.random_range(0..other.len());
            let to = (from + rng.random_range(1..64)).min(other.len());
            let at = rng.random_range(0..=len);
            input.splice(at..at, other[from..to].iter().copied());
        }
    }
}

#[test]
fn mutated_envelopes_never_panic() {
    let secs = env_u64("NAVIFLEET_FUZZ_SECS", 3);
    let seed = env_u64("NAVIFLEET_FUZZ_SEED", 0x6e61_7669);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let seeds: Vec<Vec<u8>> = common::one_of_each().iter().map(|m| m.encode().unwrap()).collect();
    let deadline = Instant::now() + Duration::from_secs(secs);
    let (mut runs, mut accepted) = (0u64, 0u64);
    let mut errors = std::collections::BTreeMap::<&'static str, u64>::new();
    while Instant::now() < deadline {
        let mut input = seeds[rng.random_range(0..seeds.len())].clone();
        for _ in 0..rng.random_range(1..6) {
            mutate(&mut rng, &seeds, &mut input);
        }
        runs += 1;
        match decode_any(&input) {
            Ok(msg) => {
                accepted += 1;
                let again = msg.encode().expect("an accepted message re-encodes");
                let back = decode_any(&again).expect("a re-encoded message decodes");
                assert_eq!(back.encode().unwrap(), again, "seed {seed}, run {runs}: re-encoding is not stable");
            }
            Err(e) => *errors.entry(error_name(&e)).or_default() += 1,
        }
    }
    println!("fuzz_decode: seed {seed}, {runs} inputs in {secs} s, {accepted} accepted, errors {errors:?}");
    assert!(runs > 1000, "too few runs ({runs}) to mean anything");
}

fn error_name(e: &Error) -> &'static str {
    match e {
        Error::Truncated { .. } => "Truncated",
        Error::BadMagic { .. } => "BadMagic",
        Error::UnsupportedVersion { .. } => "UnsupportedVersion",
        Error::UnknownKind { .. } => "UnknownKind",
        Error::KindMismatch { .. } => "KindMismatch",
        Error::TooLarge { .. } => "TooLarge",
        Error::Malformed { .. } => "Malformed",
        Error::Invalid { .. } => "Invalid",
        _ => "other",
    }
}
