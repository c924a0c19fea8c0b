//! Running a kernel with the CPU's best vector instruction set (AVX2 + FMA or AVX-512 where the
//! CPU has them, detected at run time by [`pulp`]), over slabs of a tensor on the rayon pool.
//!
//! A kernel is a *type* implementing [`SlabKernel`], not a closure: pulp compiles one function
//! per instruction set and the kernel's `#[inline(always)]` method is inlined into each. A
//! closure's body may instead stay out of line, compiled for baseline x86-64, which was measured:
//! the GroupNorm kernels written as closures ran at a fifth of their speed, with every `mul_add`
//! a call to software `fmaf`. (The kernels also use `a * b + c`, never `mul_add`, so that code
//! outside the vectorised context still compiles to SSE2 vector instructions.)

use pulp::{Arch, Simd, WithSimd};
use rayon::prelude::*;

/// Values per rayon task: below this a tensor runs on the calling thread (a fork costs a few µs,
/// a 16 K-element SiLU about as much).
pub(crate) const CHUNK: usize = 16 * 1024;

/// The work on one slab: `run(index, input, output, aux)` with the slab's index and its parts of
/// the input, the output and an auxiliary per-slab result (statistics, partial sums).
pub(crate) trait SlabKernel<T>: Sync {
    /// Computes one slab; called inside the vectorised context.
    fn run(&self, index: usize, input: &[f32], output: &mut [f32], aux: &mut [T]);
}

/// One slab's call, as pulp's [`WithSimd`] operation.
struct OnSlab<'a, K, T> {
    kernel: &'a K,
    index: usize,
    input: &'a [f32],
    output: &'a mut [f32],
    aux: &'a mut [T],
}

impl<K: SlabKernel<T>, T> WithSimd for OnSlab<'_, K, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        self.kernel.run(self.index, self.input, self.output, self.aux);
    }
}

/// Runs `kernel` over consecutive slabs (`in_slab` input values, `out_slab` output values and
/// `aux_slab` auxiliary results each), on the calling thread for small tensors and on the rayon
/// pool otherwise. Slabs past the shortest of the three are not visited.
pub(crate) fn for_each_slab<T: Send, K: SlabKernel<T>>(
    kernel: &K,
    (input, in_slab): (&[f32], usize),
    (output, out_slab): (&mut [f32], usize),
    (aux, aux_slab): (&mut [T], usize),
) {
    if in_slab == 0 || out_slab == 0 || aux_slab == 0 {
        return;
    }
    let arch = Arch::new();
    type Slab<'s, T> = (usize, ((&'s [f32], &'s mut [f32]), &'s mut [T]));
    let run = |(index, ((input, output), aux)): Slab<'_, T>| {
        arch.dispatch(OnSlab { kernel, index, input, output, aux });
    };
    if input.len() + output.len() <= CHUNK {
        input.chunks(in_slab).zip(output.chunks_mut(out_slab)).zip(aux.chunks_mut(aux_slab)).enumerate().for_each(run);
    } else {
        input
            .par_chunks(in_slab)
            .zip(output.par_chunks_mut(out_slab))
            .zip(aux.par_chunks_mut(aux_slab))
            .enumerate()
            .for_each(run);
    }
}
