//! The learning-rate schedule: linear warm-up, then cosine decay.
//!
//! The reference wraps `CosineAnnealingLR(T_max = epochs)` in `GradualWarmupScheduler(total_epoch
//! = 4)` and steps it **twice per epoch** (once inside `if train_model:` and once at the end of
//! the epoch). Its effect (spec §5): epoch 0 trains with lr = 0, warm-up ends after two epochs,
//! the cosine reaches ≈0 at epoch 17 and, being periodic, rises again to ≈0.87·base by epoch 29.
//! [`ScheduleKind::Intended`] (the default) is what that code means to do: warm up linearly over
//! the warm-up epochs, step by step from the first step (never lr = 0), then one half cosine from
//! `base` to `min_lr` over the rest of the run. [`ScheduleKind::ReferenceDoubleStep`] reproduces
//! the reference's per-epoch values exactly, for parity runs.

use serde::{Deserialize, Serialize};

/// Which schedule to follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ScheduleKind {
    /// Per-step linear warm-up over `warmup_epochs`, then a half cosine to `min_lr` at the end
    /// of the run.
    #[default]
    Intended,
    /// The reference's per-epoch values with its scheduler stepped twice per epoch.
    ReferenceDoubleStep,
    /// `base` throughout (the CVAE pre-training's effectively constant StepLR).
    Constant,
}

/// Learning-rate schedule settings (`[schedule]`, `[cvae.schedule]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScheduleConfig {
    /// The shape.
    pub kind: ScheduleKind,
    /// Warm-up length in epochs (reference: 4, as `GradualWarmupScheduler.total_epoch`).
    pub warmup_epochs: f64,
    /// Floor of the cosine (intended schedule only). Default 0.
    pub min_lr: f64,
    /// `CosineAnnealingLR.T_max` of the reference schedule, in scheduler steps. Default 30
    /// (the reference's epoch count).
    pub reference_t_max: f64,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self { kind: ScheduleKind::Intended, warmup_epochs: 4.0, min_lr: 0.0, reference_t_max: 30.0 }
    }
}

/// A schedule bound to a run's length: `lr(step)` is a pure function, so a resumed run needs
/// nothing but the step counter to continue the schedule exactly.
#[derive(Debug, Clone, PartialEq)]
pub struct LrSchedule {
    config: ScheduleConfig,
    base: f64,
    steps_per_epoch: u64,
    total_steps: u64,
}

impl LrSchedule {
    /// `base` lr, `steps_per_epoch` (≥ 1) and the run's total optimiser steps.
    pub fn new(config: ScheduleConfig, base: f64, steps_per_epoch: u64, total_steps: u64) -> Self {
        Self { config, base, steps_per_epoch: steps_per_epoch.max(1), total_steps: total_steps.max(1) }
    }

    /// The learning rate of optimiser step `step` (0-based).
    pub fn lr(&self, step: u64) -> f64 {
        let c = &self.config;
        match c.kind {
            ScheduleKind::Constant => self.base,
            ScheduleKind::Intended => {
                let warmup = (c.warmup_epochs * self.steps_per_epoch as f64).round() as u64;
                let warmup = warmup.min(self.total_steps);
                if step < warmup {
                    return self.base * (step + 1) as f64 / warmup as f64;
                }
                let decay = (self.total_steps - warmup).max(1) as f64;
                let t = ((step - warmup) as f64 / decay).min(1.0);
                c.min_lr + (self.base - c.min_lr) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
            }
            ScheduleKind::ReferenceDoubleStep => reference_epoch_lr(self.base, step / self.steps_per_epoch, c),
        }
    }
}

/// The reference's lr during epoch `epoch`: the scheduler has been stepped `2·epoch` times.
/// Warm-up gives `base·p/W` up to p = W; after it the wrapped cosine runs at `p − W − 1`
/// (GradualWarmupScheduler hands over one step late), in closed form.
fn reference_epoch_lr(base: f64, epoch: u64, c: &ScheduleConfig) -> f64 {
    let p = 2.0 * epoch as f64;
    let w = c.warmup_epochs;
    if p <= w {
        return if w > 0.0 { base * p / w } else { base };
    }
    let t = p - w - 1.0;
    base * 0.5 * (1.0 + (std::f64::consts::PI * t / c.reference_t_max).cos())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The per-epoch values the spec reproduced by simulating the reference's scheduler.
    #[test]
    fn reference_double_step_matches_the_simulated_table() {
        let cfg = ScheduleConfig { kind: ScheduleKind::ReferenceDoubleStep, ..ScheduleConfig::default() };
        let s = LrSchedule::new(cfg, 1e-4, 10, 300);
        let table = [
            (0, 0.0),
            (1, 5e-5),
            (2, 1e-4),
            (3, 1e-4),
            (4, 9.78e-5),
            (5, 9.36e-5),
            (6, 8.74e-5),
            (7, 7.96e-5),
            (8, 7.05e-5),
            (9, 6.06e-5),
            (10, 5.01e-5),
            (11, 3.97e-5),
            (16, 2.45e-6),
            (17, 2.75e-7),
            (18, 2.74e-7),
            (29, 8.72e-5),
        ];
        for (epoch, want) in table {
            let got = s.lr(epoch * 10 + 3);
            let tol = 0.006 * want + 2e-9;
            assert!((got - want).abs() <= tol, "epoch {epoch}: {got:e} vs {want:e}");
        }
    }

    #[test]
    fn intended_warms_up_from_the_first_step_and_decays_to_the_floor() {
        let cfg = ScheduleConfig { min_lr: 1e-6, ..ScheduleConfig::default() };
        let s = LrSchedule::new(cfg, 1e-4, 100, 3000);
        assert!((s.lr(0) - 1e-4 / 400.0).abs() < 1e-15, "step 0 trains, unlike the reference");
        assert!((s.lr(399) - 1e-4).abs() < 1e-15);
        assert!(s.lr(1000) < s.lr(500));
        assert!((s.lr(2999) - 1e-6).abs() < 1e-9);
        assert!((s.lr(10_000) - 1e-6).abs() < 1e-12, "past the end it stays at the floor, no periodic rise");
        let mut last = f64::INFINITY;
        for step in 400..3000 {
            assert!(s.lr(step) <= last + 1e-18);
            last = s.lr(step);
        }
    }

    #[test]
    fn degenerate_lengths_do_not_divide_by_zero() {
        let s = LrSchedule::new(ScheduleConfig::default(), 1e-3, 0, 0);
        assert!(s.lr(0).is_finite() && s.lr(5).is_finite());
        let c = LrSchedule::new(ScheduleConfig { kind: ScheduleKind::Constant, ..Default::default() }, 2e-3, 1, 1);
        assert_eq!(c.lr(123), 2e-3);
    }
}
