//! Dropout whose masks can come from a host RNG scoped to the calling thread.
//!
//! Burn's `Dropout` draws its masks from the backend's one global RNG. When a training step is
//! split over threads ([`crate::train_step`]), the threads' draws from that RNG interleave in
//! whatever order the scheduler gives them, and the run stops being a function of its seed.
//! Inside [`with_mask_rng`] every [`dropout`] call on that thread draws from the given RNG
//! instead, so each shard's masks depend only on its own seed. Outside it, [`dropout`] is
//! Burn's `Dropout::forward` (same keep probability, same `1 / keep` scaling), so modules keep
//! their `Dropout` field and their records do not change.

use std::cell::RefCell;

use burn::nn::Dropout;
use burn::tensor::{Tensor, TensorData};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

thread_local! {
    static MASK_RNG: RefCell<Option<StdRng>> = const { RefCell::new(None) };
}

/// Runs `f` with dropout masks on this thread drawn from an RNG seeded with `seed`. Nested
/// scopes (a work-stealing pool can run one task inside another's wait) restore the outer RNG
/// when they end.
pub fn with_mask_rng<R>(seed: u64, f: impl FnOnce() -> R) -> R {
    let outer = MASK_RNG.with(|cell| cell.replace(Some(StdRng::seed_from_u64(seed))));
    // Restores the outer RNG on every exit, a panic included.
    struct Restore(Option<StdRng>);
    impl Drop for Restore {
        fn drop(&mut self) {
            let outer = self.0.take();
            MASK_RNG.with(|cell| *cell.borrow_mut() = outer);
        }
    }
    let _restore = Restore(outer);
    f()
}

/// `layer` applied to `input`: the identity unless the layer is training on an autodiff
/// device with a nonzero probability; then each element is kept with probability `1 − p` and
/// scaled by `1 / (1 − p)`.
pub fn dropout<const D: usize>(layer: &Dropout, input: Tensor<D>) -> Tensor<D> {
    if !layer.training.is_enabled() || !input.device().is_autodiff() || layer.prob == 0.0 {
        return input;
    }
    let keep = 1.0 - layer.prob;
    let scale = (1.0 / keep) as f32;
    let dims = input.dims();
    let n: usize = dims.iter().product();
    let mask = MASK_RNG.with(|cell| {
        cell.borrow_mut()
            .as_mut()
            .map(|rng| (0..n).map(|_| if rng.random_bool(keep) { scale } else { 0.0 }).collect::<Vec<f32>>())
    });
    match mask {
        Some(mask) => {
            let mask = Tensor::<D>::from_data(TensorData::new(mask, dims), &input.device());
            input * mask
        }
        None => layer.forward(input),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // a panic in a test is its failure report
mod tests {
    use super::*;
    use burn::nn::DropoutConfig;
    use burn::tensor::Device;

    fn drop_values(seed: u64, layer: &Dropout) -> Vec<f32> {
        let x = Tensor::<2>::ones([64, 64], &Device::flex().autodiff());
        with_mask_rng(seed, || dropout(layer, x)).try_to_vec_as::<f32>().unwrap()
    }

    #[test]
    fn scoped_masks_are_a_function_of_the_seed_and_keep_the_expectation() {
        let layer = DropoutConfig::new(0.25).init();
        let a = drop_values(7, &layer);
        assert_eq!(a, drop_values(7, &layer));
        assert_ne!(a, drop_values(8, &layer));
        // Kept values are scaled by 1 / 0.75; the kept share is 0.75 within a few sigma.
        assert!(a.iter().all(|v| *v == 0.0 || (*v - 4.0 / 3.0).abs() < 1e-6));
        let kept = a.iter().filter(|v| **v > 0.0).count() as f64 / a.len() as f64;
        assert!((kept - 0.75).abs() < 0.03, "{kept}");
    }

    #[test]
    fn inference_and_zero_probability_are_the_identity() {
        let x = Tensor::<2>::ones([4, 4], &Device::flex());
        let layer = DropoutConfig::new(0.5).init();
        let y = with_mask_rng(1, || dropout(&layer, x.clone()));
        assert_eq!(y.try_to_vec_as::<f32>().unwrap(), vec![1.0; 16]);
        let none = DropoutConfig::new(0.0).init();
        let y = with_mask_rng(1, || dropout(&none, Tensor::<2>::ones([4, 4], &Device::flex().autodiff())));
        assert_eq!(y.try_to_vec_as::<f32>().unwrap(), vec![1.0; 16]);
    }

    #[test]
    fn nested_scopes_restore_the_outer_rng() {
        let layer = DropoutConfig::new(0.5).init();
        let dev = Device::flex().autodiff();
        let x = || Tensor::<1>::ones([256], &dev);
        let plain = with_mask_rng(3, || {
            let first = dropout(&layer, x()).try_to_vec_as::<f32>().unwrap();
            let second = dropout(&layer, x()).try_to_vec_as::<f32>().unwrap();
            (first, second)
        });
        let nested = with_mask_rng(3, || {
            let first = dropout(&layer, x()).try_to_vec_as::<f32>().unwrap();
            let _ = with_mask_rng(99, || dropout(&layer, x()));
            let second = dropout(&layer, x()).try_to_vec_as::<f32>().unwrap();
            (first, second)
        });
        assert_eq!(plain, nested);
    }
}
