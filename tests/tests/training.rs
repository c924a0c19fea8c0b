//! The training loop is a function of (config, data order, step): a run stopped half way and
//! resumed from its snapshot takes exactly the steps of an uninterrupted run — same losses to
//! the bit, same final weights. In-process, on the local loader; the multi-process version with
//! a SIGKILLed trainer is in `tests/trainer.rs`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use anyhow::Result;
use burn::tensor::Device;
use navifleet_policy::checkpoint::decode_policy_blob;
use navifleet_tests::episode_groups;
use navifleet_trainer::config::{DataSource, TrainerConfig};
use navifleet_trainer::loader::{LoaderConfig, LocalLoader};
use navifleet_trainer::train::state::{Snapshot, Stage, TrainProgress};
use navifleet_trainer::train::{Hooks, PublishRequest, RunEnd, StepMetrics, Trainer};

#[derive(Default)]
struct Recorder {
    metrics: Vec<StepMetrics>,
    snapshot: Option<Snapshot>,
    blobs: Vec<Vec<u8>>,
    stop_at: Option<u64>,
    step: u64,
}

impl Hooks for Recorder {
    fn on_step(&mut self, m: &StepMetrics) -> Result<()> {
        self.step = m.step;
        self.metrics.push(m.clone());
        Ok(())
    }
    fn save_state(&mut self, s: &Snapshot) -> Result<()> {
        self.snapshot = Some(s.clone());
        Ok(())
    }
    fn publish(&mut self, r: PublishRequest<'_>) -> Result<String> {
        self.blobs.push(r.blob);
        Ok(format!("{:064x}", self.blobs.len()))
    }
    fn on_epoch_end(&mut self, _: Stage, _: u64, _: &TrainProgress) -> Result<()> {
        Ok(())
    }
    fn should_stop(&mut self) -> bool {
        self.stop_at.is_some_and(|s| self.step >= s)
    }
}

fn config() -> TrainerConfig {
    let mut cfg = TrainerConfig::default();
    cfg.data.source = DataSource::Local;
    cfg.data.local = episode_groups(3, 4);
    cfg.loader = LoaderConfig { batch_size: 8, seed: 3, ..LoaderConfig::default() };
    cfg.train.max_steps = Some(10);
    cfg.train.log_every_steps = 1;
    cfg.train.state_every_steps = 1000;
    cfg.train.publish_every_epochs = 0;
    cfg.optim.lr = 1e-3;
    cfg
}

fn loader(cfg: &TrainerConfig) -> LocalLoader {
    let dataset = navifleet_dataset::DatasetConfig {
        sample: cfg.data.sample.clone(),
        seed: cfg.loader.seed,
        ..Default::default()
    };
    LocalLoader::open(&cfg.data.local, dataset, cfg.loader.clone(), 2).unwrap()
}

#[test]
fn a_resumed_run_takes_exactly_the_steps_of_an_uninterrupted_one() {
    let _guard = navifleet_tests::exclusive();
    let cfg = config();
    let device = Device::flex().autodiff();

    let mut whole = Recorder::default();
    let mut t = Trainer::new(cfg.clone(), device.clone()).unwrap();
    assert_eq!(t.run(&mut loader(&cfg), &mut whole).unwrap(), RunEnd::Finished);
    assert_eq!(whole.metrics.len(), 10);
    assert!(whole.metrics.iter().all(|m| m.loss.is_finite()));

    let mut first = Recorder { stop_at: Some(4), ..Recorder::default() };
    let mut t = Trainer::new(cfg.clone(), device.clone()).unwrap();
    assert_eq!(t.run(&mut loader(&cfg), &mut first).unwrap(), RunEnd::Stopped);
    drop(t);
    let snap = first.snapshot.clone().expect("stopping saves the state");
    assert_eq!(snap.progress.step, 4);

    let mut second = Recorder::default();
    let mut t = Trainer::resume(cfg.clone(), device, &snap).unwrap();
    assert_eq!(t.run(&mut loader(&cfg), &mut second).unwrap(), RunEnd::Finished);

    let resumed: Vec<_> =
        first.metrics.iter().chain(&second.metrics).map(|m| (m.step, m.lr, m.loss.to_bits(), m.samples)).collect();
    let reference: Vec<_> = whole.metrics.iter().map(|m| (m.step, m.lr, m.loss.to_bits(), m.samples)).collect();
    assert_eq!(resumed, reference, "(step, lr, loss bits, samples) of the resumed run differ");

    // The final published weights are the same numbers.
    let (a, b) = (whole.blobs.last().unwrap(), second.blobs.last().unwrap());
    let (_, pa) = decode_policy_blob(a, &Device::flex()).unwrap();
    let (_, pb) = decode_policy_blob(b, &Device::flex()).unwrap();
    let c = burn::tensor::Tensor::<2>::ones([2, pa.config().encoder.encoding_size], &Device::flex());
    let d: f32 = (pa.model().distance(c.clone()) - pb.model().distance(c)).abs().max().into_scalar();
    assert_eq!(d, 0.0, "final EMA weights differ");
}

/// The CVAE prior: one run pre-trains the CVAE, then trains the policy with it frozen; stopped
/// in the CVAE stage and resumed, it takes the same steps in both stages.
#[test]
fn the_cvae_run_resumes_bit_exact_across_its_two_stages() {
    let _guard = navifleet_tests::exclusive();
    let mut cfg = config();
    cfg.model.prior = navifleet_policy::PriorKind::Cvae;
    cfg.cvae.max_steps = Some(4);
    cfg.cvae.lr = 1e-3;
    cfg.train.max_steps = Some(3);
    let device = Device::flex().autodiff();

    let mut whole = Recorder::default();
    let mut t = Trainer::new(cfg.clone(), device.clone()).unwrap();
    assert_eq!(t.run(&mut loader(&cfg), &mut whole).unwrap(), RunEnd::Finished);
    let stages: Vec<Stage> = whole.metrics.iter().map(|m| m.stage).collect();
    assert_eq!(stages, [[Stage::Cvae; 4].as_slice(), &[Stage::Policy; 3]].concat());
    assert!(whole.metrics.iter().all(|m| m.loss.is_finite()));
    let globals: Vec<u64> = whole.metrics.iter().map(|m| m.global_step).collect();
    assert_eq!(globals, (1..=7).collect::<Vec<_>>(), "the global step runs on across stages");

    let mut first = Recorder { stop_at: Some(2), ..Recorder::default() };
    let mut t = Trainer::new(cfg.clone(), device.clone()).unwrap();
    assert_eq!(t.run(&mut loader(&cfg), &mut first).unwrap(), RunEnd::Stopped);
    let snap = first.snapshot.clone().unwrap();
    assert_eq!((snap.progress.stage, snap.progress.step), (Stage::Cvae, 2));
    let mut second = Recorder::default();
    let mut t = Trainer::resume(cfg.clone(), device, &snap).unwrap();
    assert_eq!(t.run(&mut loader(&cfg), &mut second).unwrap(), RunEnd::Finished);
    let key = |m: &StepMetrics| (m.stage, m.step, m.loss.to_bits(), m.action.to_bits(), m.states.to_bits());
    let resumed: Vec<_> = first.metrics.iter().chain(&second.metrics).map(key).collect();
    let reference: Vec<_> = whole.metrics.iter().map(key).collect();
    assert_eq!(resumed, reference);
    let (_, p) = decode_policy_blob(second.blobs.last().unwrap(), &Device::flex()).unwrap();
    assert!(p.cvae().is_some(), "the published policy carries its CVAE");
}
