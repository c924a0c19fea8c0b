//! Exponential moving average of the weights, as the reference keeps it (`diffusers.EMAModel`
//! with `power = 0.75`, spec §5). Evaluation and published checkpoints use the EMA weights.
//!
//! With k the number of EMA updates already taken, the decay is 0 for k ≤ 1 and
//! `min(max_decay, 1 − k^−power)` after (0.999 at k = 10⁴); the update is
//! `ema = decay·ema + (1 − decay)·param`. The EMA copy lives on the plain (non-autodiff) device.
//! Only float parameters are averaged; the models have no running buffers.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

/// EMA settings (`[ema]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EmaConfig {
    /// Keep an EMA at all. Default true.
    pub enabled: bool,
    /// Warm-up power of the decay schedule (reference: 0.75).
    pub power: f64,
    /// Decay cap (reference: 0.9999).
    pub max_decay: f64,
}

impl Default for EmaConfig {
    fn default() -> Self {
        Self { enabled: true, power: 0.75, max_decay: 0.9999 }
    }
}

impl EmaConfig {
    /// The decay of the update that follows `k` earlier updates.
    pub fn decay(&self, k: u64) -> f64 {
        if k <= 1 { 0.0 } else { (1.0 - (k as f64).powf(-self.power)).clamp(0.0, self.max_decay) }
    }
}

/// The averaged copy of a module and the number of updates it has seen.
#[derive(Debug, Clone)]
pub struct Ema<M: Module> {
    /// The averaged weights (plain device).
    pub model: M,
    /// Updates taken so far (the k of the decay schedule); saved with the training state.
    pub updates: u64,
}

impl<M: Module> Ema<M> {
    /// Starts an EMA from `model` (already on the plain device) that has seen `updates` updates.
    pub fn new(model: M, updates: u64) -> Self {
        Self { model, updates }
    }

    /// Folds `current` (the freshly stepped weights, plain device) into the average.
    pub fn update(&mut self, current: &M, config: &EmaConfig) {
        let decay = config.decay(self.updates);
        let mut collect = Collect(Vec::new());
        current.visit(&mut collect);
        let mut count = Count(0);
        self.model.visit(&mut count);
        if count.0 != collect.0.len() {
            // Both come from the same config, so this is a programming error; fall back to a
            // copy rather than average mismatched tensors.
            tracing::error!(ema = count.0, model = collect.0.len(), "EMA and model differ in parameter count; copying");
        }
        let mut blend = Blend { current: collect.0.into_iter(), decay };
        self.model = self.model.clone().map(&mut blend);
        self.updates += 1;
    }
}

struct Collect(Vec<Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let n = t.shape().num_elements();
        self.0.push(t.reshape([n]));
    }
}

struct Count(usize);

impl ModuleVisitor for Count {
    fn visit_float<const D: usize>(&mut self, _param: &Param<Tensor<D>>) {
        self.0 += 1;
    }
}

struct Blend {
    current: std::vec::IntoIter<Tensor<1>>,
    decay: f64,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(cur) = self.current.next() else { return param };
        let decay = self.decay;
        param.map(|ema| {
            let shape = ema.shape();
            if decay == 0.0 {
                cur.reshape(shape)
            } else {
                ema.mul_scalar(decay) + cur.reshape(shape).mul_scalar(1.0 - decay)
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::Device;

    #[test]
    fn decay_follows_the_reference_schedule() {
        let c = EmaConfig::default();
        assert_eq!(c.decay(0), 0.0);
        assert_eq!(c.decay(1), 0.0);
        assert!((c.decay(2) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-15);
        assert!((c.decay(10_000) - 0.999).abs() < 1e-12);
        assert_eq!(c.decay(u64::MAX), 0.9999);
    }

    #[test]
    fn update_blends_every_parameter() {
        let dev = Device::flex();
        let a: Linear = LinearConfig::new(3, 2).init(&dev);
        let b: Linear = LinearConfig::new(3, 2).init(&dev);
        let cfg = EmaConfig::default();
        let mut ema = Ema::new(a.clone(), 0);
        ema.update(&b, &cfg); // decay 0: a copy of b
        let diff =
            |x: &Linear, y: &Linear| -> f32 { (x.weight.val() - y.weight.val()).abs().max().into_scalar::<f32>() };
        assert_eq!(diff(&ema.model, &b), 0.0);
        ema.update(&a, &cfg); // k = 1: still a copy
        assert_eq!(diff(&ema.model, &a), 0.0);
        ema.update(&b, &cfg); // k = 2: d·a + (1 − d)·b
        let d = cfg.decay(2) as f32;
        let want = a.weight.val().mul_scalar(d) + b.weight.val().mul_scalar(1.0 - d);
        let got = ema.model.weight.val();
        assert!((got - want).abs().max().into_scalar::<f32>() < 1e-6);
        let bias = |l: &Linear| l.bias.as_ref().map(|p| p.val()).unwrap();
        let want_b = bias(&a).mul_scalar(d) + bias(&b).mul_scalar(1.0 - d);
        assert!((bias(&ema.model) - want_b).abs().max().into_scalar::<f32>() < 1e-6);
        assert_eq!(ema.updates, 3);
    }
}
