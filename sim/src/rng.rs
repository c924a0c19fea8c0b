//! Seeded randomness. Everything random in the simulator (world layout, task sampling, obstacle
//! placement, expert noise) draws from ChaCha8 streams derived from the user's seeds, so that
//! results are reproducible on every platform (ChaCha's output is specified bit for bit).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Independent streams of one seed, so that e.g. adding a draw to world generation does not shift
/// the task sampler's numbers.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Stream {
    WorldGen = 1,
    TaskSample = 2,
    Adaptation = 3,
    ExpertNoise = 4,
}

/// SplitMix64 finaliser: a cheap, well-mixed bijection used to derive sub-seeds.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A generator for `(seed, stream)`; `salt` separates further sub-streams (e.g. the world seed
/// mixed into a task seed).
pub(crate) fn stream_rng(seed: u64, stream: Stream, salt: u64) -> ChaCha8Rng {
    let s = splitmix64(seed ^ splitmix64((stream as u64) << 32 ^ salt));
    ChaCha8Rng::seed_from_u64(s)
}

/// Uniform float in `[lo, hi)`; returns `lo` when the range is empty so callers need no checks.
pub(crate) fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    if hi > lo { lo + (hi - lo) * rng.random::<f64>() } else { lo }
}

/// Uniform integer in `[0, n)` drawn through `u64` so the result does not depend on `usize` width.
pub(crate) fn index(rng: &mut ChaCha8Rng, n: usize) -> usize {
    if n <= 1 { 0 } else { (rng.random::<u64>() % n as u64) as usize }
}

/// True with probability `p`.
pub(crate) fn chance(rng: &mut ChaCha8Rng, p: f64) -> bool {
    rng.random::<f64>() < p
}

/// Standard normal sample (Box–Muller), kept local to avoid another dependency.
pub(crate) fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1 = rng.random::<f64>().max(1e-300);
    let u2 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: u64 = stream_rng(7, Stream::WorldGen, 0).random();
        let b: u64 = stream_rng(7, Stream::WorldGen, 0).random();
        let c: u64 = stream_rng(7, Stream::TaskSample, 0).random();
        assert_eq!(a, b);
        assert_ne!(a, c);
    }
}
