//! What a model slot holds: a loaded checkpoint that can drive ([`Pilot`]), and the per-episode
//! navigation loop it starts ([`Navigate`]).
//!
//! [`PolicyPilot`] is the production pilot: a NaviBridger [`Policy`] decoded from a verified
//! checkpoint blob, driven by [`TopoNavigator`] (localisation with the distance head, sub-goal,
//! k-step bridge sampling, waypoint → (v, ω) with the reference PD controller). The traits exist
//! so the control loop, the slot switch and the health checks are tested against pilots that
//! misbehave on purpose (slow, non-finite), and so another model family could be plugged in.
//!
//! [`probe`] is the gate every checkpoint passes before it may enter a slot: one full
//! navigation step on a synthetic map and frame must infer and give finite waypoints and a finite
//! command.

use std::fmt;

use navifleet_dataset::ImageSize;
use navifleet_policy::navigate::{NavStep, NavigatorConfig, TopoNavigator};
use navifleet_policy::{Policy, PolicyError, PriorKind};
use navifleet_protocol::{CheckpointId, WirePrior};
use rand::SeedableRng;
use rand::rngs::StdRng;

/// One episode's navigation loop, stepped once per control tick.
pub trait Navigate: Send {
    /// One control step with the newest model-sized RGB8 HWC frame.
    fn step(&mut self, frame: &[u8], rng: &mut StdRng) -> navifleet_policy::Result<NavStep>;

    /// The reference navigator inside, if this is one (lets [`PolicyPilot::take_over`] keep its
    /// context and localisation across a hot swap).
    fn into_topo(self: Box<Self>) -> Option<TopoNavigator> {
        None
    }
}

impl Navigate for TopoNavigator {
    fn step(&mut self, frame: &[u8], rng: &mut StdRng) -> navifleet_policy::Result<NavStep> {
        TopoNavigator::step(self, frame, rng)
    }

    fn into_topo(self: Box<Self>) -> Option<TopoNavigator> {
        Some(*self)
    }
}

/// How a pilot samples, for episode provenance.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PilotSettings {
    /// The prior that starts the bridge (`gaussian`, `rule`, `cvae`).
    pub prior: String,
    /// Sampler steps k.
    pub k: u32,
    /// Candidate chunks per step.
    pub candidates: u32,
}

/// A checkpoint loaded and ready to drive.
pub trait Pilot: Send + Sync + fmt::Debug {
    /// The checkpoint's content id.
    fn checkpoint(&self) -> &CheckpointId;

    /// Model input size: frames and map images are transformed to it.
    fn input_size(&self) -> ImageSize;

    /// How it samples (recorded per episode).
    fn settings(&self) -> PilotSettings;

    /// A navigation loop over one episode's map (model-sized RGB8 HWC images, start to goal).
    fn navigator(&self, topomap: &[Vec<u8>]) -> navifleet_policy::Result<Box<dyn Navigate>>;

    /// Continues `running` (another pilot's loop) with this pilot. The default starts afresh
    /// on the map; pilots that can keep the context and localisation override it.
    fn take_over(
        &self,
        running: Box<dyn Navigate>,
        topomap: &[Vec<u8>],
    ) -> navifleet_policy::Result<Box<dyn Navigate>> {
        drop(running);
        self.navigator(topomap)
    }
}

/// The prior a wire manifest names.
pub fn prior_kind(p: WirePrior) -> PriorKind {
    match p {
        WirePrior::Gaussian => PriorKind::Gaussian,
        WirePrior::Rule => PriorKind::Rule,
        WirePrior::Cvae => PriorKind::Cvae,
    }
}

/// The snake_case name of a prior.
pub fn prior_name(p: PriorKind) -> &'static str {
    match p {
        PriorKind::Gaussian => "gaussian",
        PriorKind::Rule => "rule",
        PriorKind::Cvae => "cvae",
    }
}

/// A NaviBridger checkpoint on the reference navigation loop.
#[derive(Clone)]
pub struct PolicyPilot {
    checkpoint: CheckpointId,
    policy: Policy,
    navigator: NavigatorConfig,
}

impl fmt::Debug for PolicyPilot {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PolicyPilot")
            .field("checkpoint", &self.checkpoint)
            .field("navigator", &self.navigator)
            .finish_non_exhaustive()
    }
}

impl PolicyPilot {
    /// `policy` (checkpoint `checkpoint`) driving with `navigator`; its `prior` must be resolved
    /// (the override, else the manifest's). Checks the settings against the checkpoint.
    pub fn new(checkpoint: CheckpointId, policy: Policy, navigator: NavigatorConfig) -> navifleet_policy::Result<Self> {
        navigator.validate()?;
        let pilot = Self { checkpoint, policy, navigator };
        pilot.input_size_checked()?;
        Ok(pilot)
    }

    fn input_size_checked(&self) -> navifleet_policy::Result<ImageSize> {
        let [w, h] = self.policy.config().image_size;
        match (u32::try_from(w), u32::try_from(h)) {
            (Ok(width), Ok(height)) => Ok(ImageSize { width, height }),
            _ => Err(PolicyError::config("image_size", format!("{w}x{h} does not fit u32"))),
        }
    }

    /// The policy.
    pub fn policy(&self) -> &Policy {
        &self.policy
    }
}

impl Pilot for PolicyPilot {
    fn checkpoint(&self) -> &CheckpointId {
        &self.checkpoint
    }

    fn input_size(&self) -> ImageSize {
        self.input_size_checked().unwrap_or_default()
    }

    fn settings(&self) -> PilotSettings {
        let prior = self.navigator.prior.unwrap_or(self.policy.config().prior.kind);
        PilotSettings {
            prior: prior_name(prior).to_string(),
            k: u32::try_from(self.navigator.steps).unwrap_or(u32::MAX),
            candidates: u32::try_from(self.navigator.num_samples).unwrap_or(u32::MAX),
        }
    }

    fn navigator(&self, topomap: &[Vec<u8>]) -> navifleet_policy::Result<Box<dyn Navigate>> {
        let refs: Vec<&[u8]> = topomap.iter().map(Vec::as_slice).collect();
        Ok(Box::new(TopoNavigator::new(self.policy.clone(), &refs, self.navigator.clone())?))
    }

    fn take_over(
        &self,
        running: Box<dyn Navigate>,
        topomap: &[Vec<u8>],
    ) -> navifleet_policy::Result<Box<dyn Navigate>> {
        if let Some(mut nav) = running.into_topo() {
            match nav.replace_policy(self.policy.clone()) {
                Ok(()) => return Ok(Box::new(nav)),
                Err(error) => {
                    tracing::warn!(checkpoint = %self.checkpoint, %error, "cannot keep the running navigation state; restarting localisation")
                }
            }
        }
        self.navigator(topomap)
    }
}

/// One navigation step on a synthetic two-node map must infer and give finite waypoints and a
/// finite command; otherwise the pilot is refused before it can drive.
pub fn probe(pilot: &dyn Pilot) -> navifleet_policy::Result<()> {
    let size = pilot.input_size();
    let n = size.chw_len();
    if n == 0 {
        return Err(PolicyError::config("image_size", "the model input is empty"));
    }
    let node = |seed: u8| -> Vec<u8> { (0..n).map(|i| ((i * 37) % 200) as u8 ^ seed).collect() };
    let map = vec![node(0), node(0x55)];
    let frame = node(0x21);
    let mut nav = pilot.navigator(&map)?;
    let mut rng = StdRng::seed_from_u64(0x5eed);
    // A navigator that waits for a full context queue infers after at most a few frames.
    for _ in 0..16 {
        let step = nav.step(&frame, &mut rng)?;
        if !step.inferred {
            continue;
        }
        let finite = step.samples.iter().flatten().flatten().all(|v| v.is_finite())
            && step.waypoint.iter().all(|v| v.is_finite())
            && step.command.v.is_finite()
            && step.command.w.is_finite();
        if !finite || step.samples.is_empty() {
            return Err(PolicyError::Unsupported(format!(
                "probe: non-finite or empty output (waypoint {:?}, command {:?})",
                step.waypoint, step.command
            )));
        }
        return Ok(());
    }
    Err(PolicyError::Unsupported("probe: the navigator never ran the policy".into()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;
    use navifleet_policy::PolicyConfig;
    use navifleet_policy::navigate::ContextFill;

    fn pilot() -> PolicyPilot {
        let cfg = PolicyConfig::small();
        let model = cfg.init_model(&Device::flex()).unwrap();
        let policy = Policy::new(cfg, model, None).unwrap();
        let nav = NavigatorConfig { steps: 2, num_samples: 2, prior: Some(PriorKind::Gaussian), ..Default::default() };
        PolicyPilot::new(CheckpointId::new("local").unwrap(), policy, nav).unwrap()
    }

    #[test]
    fn a_random_small_policy_passes_the_probe() {
        let p = pilot();
        probe(&p).unwrap();
        assert_eq!(p.settings(), PilotSettings { prior: "gaussian".into(), k: 2, candidates: 2 });
        assert_eq!(p.input_size(), ImageSize { width: 96, height: 96 });
    }

    #[test]
    fn a_pilot_that_emits_nan_fails_the_probe() {
        #[derive(Debug)]
        struct Nan(CheckpointId);
        struct NanNav;
        impl Navigate for NanNav {
            fn step(&mut self, _: &[u8], _: &mut StdRng) -> navifleet_policy::Result<NavStep> {
                Ok(NavStep {
                    command: Default::default(),
                    closest_node: 0,
                    subgoal_node: 0,
                    reached_goal: false,
                    waypoint: [f64::NAN, 0.0],
                    samples: vec![vec![[f32::NAN, 0.0]]],
                    inferred: true,
                    inference_time: Default::default(),
                })
            }
        }
        impl Pilot for Nan {
            fn checkpoint(&self) -> &CheckpointId {
                &self.0
            }
            fn input_size(&self) -> ImageSize {
                ImageSize { width: 8, height: 6 }
            }
            fn settings(&self) -> PilotSettings {
                PilotSettings { prior: "gaussian".into(), k: 1, candidates: 1 }
            }
            fn navigator(&self, _: &[Vec<u8>]) -> navifleet_policy::Result<Box<dyn Navigate>> {
                Ok(Box::new(NanNav))
            }
        }
        let e = probe(&Nan(CheckpointId::new("nan").unwrap())).unwrap_err().to_string();
        assert!(e.contains("non-finite"), "{e}");
    }

    #[test]
    fn take_over_keeps_the_context_queue() {
        // With `ContextFill::Wait` a fresh loop infers only on its 4th frame (context 3 + 1).
        let wait = |p: PolicyPilot| PolicyPilot {
            navigator: NavigatorConfig { context_fill: ContextFill::Wait, ..p.navigator.clone() },
            ..p
        };
        let (a, b) = (wait(pilot()), wait(pilot()));
        let size = a.input_size();
        let map: Vec<Vec<u8>> = (0..12u8).map(|i| vec![i.wrapping_mul(20); size.chw_len()]).collect();
        let mut rng = StdRng::seed_from_u64(1);
        let mut nav = a.navigator(&map).unwrap();
        for _ in 0..3 {
            assert!(!nav.step(&map[3], &mut rng).unwrap().inferred);
        }
        let mut taken = b.take_over(nav, &map).unwrap();
        assert!(taken.step(&map[3], &mut rng).unwrap().inferred, "the three queued frames were kept");
        let mut fresh = b.navigator(&map).unwrap();
        assert!(!fresh.step(&map[3], &mut rng).unwrap().inferred);
    }

    #[test]
    fn priors_map_both_ways() {
        for (w, k) in [
            (WirePrior::Gaussian, PriorKind::Gaussian),
            (WirePrior::Rule, PriorKind::Rule),
            (WirePrior::Cvae, PriorKind::Cvae),
        ] {
            assert_eq!(prior_kind(w), k);
            assert_eq!(prior_name(k).parse::<PriorKind>().unwrap(), k);
        }
    }
}
