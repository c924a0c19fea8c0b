//! The A/B model slots as a sans-I/O state machine: `handle(event, now) -> actions`, no Zenoh,
//! tokio or files inside, so every rule below is unit-tested without a runtime.
//!
//! **Slots.** `active` drives; `standby` holds a verified, loaded, probed checkpoint waiting for
//! its swap; `previous` keeps the one the last swap replaced, loaded, for an instant revert (a
//! rollback to it needs no fetch either).
//!
//! **Desired state.** Only a [`FleetDesired`] with a higher `seq` than any seen (and than the one
//! acted on before a restart) is acted on. If its checkpoint is already loaded (active, standby
//! or previous) the swap rule is applied at once; if it is being fetched already, that fetch
//! serves it; otherwise the machine asks for a fetch ([`Action::Fetch`]) and drops the fetch of
//! a checkpoint no longer wanted ([`Action::CancelFetch`]). A failed
//! fetch (network cut, timeout) is retried with exponential backoff ([`Event::Tick`] fires due
//! retries) until it succeeds or the desired state changes; the robot keeps driving meanwhile.
//!
//! **Swap rules** ([`SwapPolicy`]): `NextTick` activates as soon as the checkpoint is ready,
//! `BetweenEpisodes` (the default of the controller) waits for the running episode to end,
//! `StageOnly` keeps it as standby until a later desired state for the same checkpoint says
//! otherwise.
//!
//! **Rejection.** A checkpoint that fails to fetch-verify, load or probe ([`Event::Refused`]), or
//! trips a health limit while driving ([`Event::Unhealthy`]: non-finite actions, too many latency
//! overruns in an episode) is rejected: reported, the active slot reverts to `previous`, and it is
//! not tried again for the same desired seq.
//!
//! **Counters** (episodes, successes, collisions, interventions, overruns) are for the active
//! checkpoint and reset on every change of it, so the rollout controller attributes health to
//! the checkpoint it deployed.

use std::time::{Duration, Instant};

use navifleet_protocol::{CheckpointId, FleetDesired, RolloutId, SwapPolicy};
use serde::{Deserialize, Serialize};

/// A checkpoint in a slot.
#[derive(Debug, Clone, PartialEq)]
pub struct Slot<M> {
    /// Its content id.
    pub checkpoint: CheckpointId,
    /// The rollout that asked for it (echoed in status).
    pub rollout: Option<RolloutId>,
    /// The loaded model.
    pub model: M,
}

/// Health counters of the active checkpoint (reset when it changes).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Episodes that ended with it active.
    pub episodes: u64,
    /// Of which reached their goal.
    pub successes: u64,
    /// Collisions in those episodes.
    pub collisions: u64,
    /// Operator or expert interventions (takeovers) in those episodes.
    pub interventions: u64,
    /// Control ticks whose inference overran the latency budget.
    pub overruns: u64,
}

/// A refused checkpoint and why.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rejection {
    /// The checkpoint.
    pub checkpoint: CheckpointId,
    /// Why (one line).
    pub reason: String,
    /// The desired seq it was refused for (not retried for it).
    pub seq: u64,
}

/// The background work for the desired checkpoint.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Job {
    /// Downloading and verifying chunks.
    Fetching {
        /// Desired seq.
        seq: u64,
        /// Checkpoint.
        checkpoint: CheckpointId,
        /// 1 for the first try.
        attempt: u32,
    },
    /// Fetched and verified; decoding and probing.
    Loading {
        /// Desired seq.
        seq: u64,
        /// Checkpoint.
        checkpoint: CheckpointId,
    },
    /// The last attempt failed; the next starts at `retry_at`.
    Waiting {
        /// Desired seq.
        seq: u64,
        /// Checkpoint.
        checkpoint: CheckpointId,
        /// Attempts made.
        attempt: u32,
        /// When to try again.
        retry_at: Instant,
    },
}

impl Job {
    fn seq(&self) -> u64 {
        match self {
            Job::Fetching { seq, .. } | Job::Loading { seq, .. } | Job::Waiting { seq, .. } => *seq,
        }
    }

    fn checkpoint(&self) -> &CheckpointId {
        match self {
            Job::Fetching { checkpoint, .. } | Job::Loading { checkpoint, .. } | Job::Waiting { checkpoint, .. } => {
                checkpoint
            }
        }
    }
}

/// Something that happened.
#[derive(Debug)]
pub enum Event<M> {
    /// A desired state arrived (history or live).
    Desired(FleetDesired),
    /// The fetch for `seq` verified the whole blob; loading starts.
    Fetched {
        /// Desired seq.
        seq: u64,
    },
    /// The fetch for `seq` failed in a way worth retrying (nobody answered, deadline, disk).
    FetchFailed {
        /// Desired seq.
        seq: u64,
        /// Why.
        reason: String,
    },
    /// The checkpoint of `seq` is verified, loaded and passed its probe.
    Ready {
        /// Desired seq.
        seq: u64,
        /// The loaded model.
        model: M,
    },
    /// The checkpoint of `seq` was refused (untrusted signer, bad hash, does not load, failed
    /// its probe).
    Refused {
        /// Desired seq.
        seq: u64,
        /// Why.
        reason: String,
    },
    /// The control loop began an episode.
    EpisodeStarted,
    /// The control loop ended an episode driven by `checkpoint`.
    EpisodeEnded {
        /// The checkpoint active at the end.
        checkpoint: CheckpointId,
        /// Goal reached.
        success: bool,
        /// Collision events.
        collisions: u32,
        /// Takeovers by an operator or expert.
        interventions: u32,
    },
    /// An inference of `checkpoint` overran the latency budget.
    Overrun {
        /// The checkpoint.
        checkpoint: CheckpointId,
    },
    /// `checkpoint` tripped a health limit while driving.
    Unhealthy {
        /// The checkpoint.
        checkpoint: CheckpointId,
        /// Which limit.
        reason: String,
    },
    /// Time passed (fires due retries).
    Tick,
}

/// What the driver should do (or log).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Action {
    /// Start fetching `checkpoint` for desired `seq` (replacing any running fetch).
    Fetch {
        /// Desired seq.
        seq: u64,
        /// Checkpoint.
        checkpoint: CheckpointId,
    },
    /// Stop the running fetch: the desired state moved on.
    CancelFetch,
    /// `checkpoint` is now active (`previous` kept for revert).
    Activated {
        /// The new active checkpoint.
        checkpoint: CheckpointId,
        /// The one it replaced.
        previous: Option<CheckpointId>,
    },
    /// `checkpoint` was rejected.
    Rejected {
        /// The checkpoint.
        checkpoint: CheckpointId,
        /// Why.
        reason: String,
    },
    /// The active slot went back from `from` to `to` after a rejection.
    Reverted {
        /// The rejected checkpoint.
        from: CheckpointId,
        /// What drives now (none if nothing was left).
        to: Option<CheckpointId>,
    },
}

/// Retry pacing of failed fetches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Backoff {
    /// Wait after the first failure.
    pub initial: Duration,
    /// Longest wait.
    pub max: Duration,
}

impl Backoff {
    /// The wait after `attempt` failed attempts: `initial · 2^(attempt−1)`, at most `max`.
    pub fn after(&self, attempt: u32) -> Duration {
        let factor = 1u32.checked_shl(attempt.saturating_sub(1).min(31)).unwrap_or(u32::MAX);
        self.initial.saturating_mul(factor).min(self.max)
    }
}

/// The slot state machine (see the module docs).
#[derive(Debug)]
pub struct Slots<M> {
    backoff: Backoff,
    active: Option<Slot<M>>,
    standby: Option<(Slot<M>, SwapPolicy)>,
    previous: Option<Slot<M>>,
    desired: Option<FleetDesired>,
    seen_seq: u64,
    acted_seq: u64,
    job: Option<Job>,
    rejected: Option<Rejection>,
    in_episode: bool,
    generation: u64,
    counters: Counters,
    message: String,
}

impl<M> Slots<M> {
    /// Empty slots.
    pub fn new(backoff: Backoff) -> Self {
        Self {
            backoff,
            active: None,
            standby: None,
            previous: None,
            desired: None,
            seen_seq: 0,
            acted_seq: 0,
            job: None,
            rejected: None,
            in_episode: false,
            generation: 0,
            counters: Counters::default(),
            message: String::new(),
        }
    }

    /// Puts back what a restart persisted: the active (and previous) checkpoint reloaded from
    /// the cache, the desired seq acted on (reported in status) and the last rejection.
    ///
    /// The desired state's history replays after a restart and is evaluated again, not skipped
    /// by seq: a standby that was waiting for its swap is not persisted and must be loaded again
    /// (from the cache, without network). Replays of the active checkpoint change nothing, and
    /// the persisted rejection keeps a refused checkpoint from being retried for its seq.
    pub fn restore(
        &mut self,
        active: Option<Slot<M>>,
        previous: Option<Slot<M>>,
        acted_seq: u64,
        rejected: Option<Rejection>,
    ) {
        if active.is_some() {
            self.generation += 1;
        }
        self.active = active;
        self.previous = previous;
        self.acted_seq = acted_seq;
        self.rejected = rejected;
    }

    /// The checkpoint driving.
    pub fn active(&self) -> Option<&Slot<M>> {
        self.active.as_ref()
    }

    /// The checkpoint waiting to be swapped in, and when it will be.
    pub fn standby(&self) -> Option<(&Slot<M>, SwapPolicy)> {
        self.standby.as_ref().map(|(s, p)| (s, *p))
    }

    /// The checkpoint kept for an instant revert.
    pub fn previous(&self) -> Option<&Slot<M>> {
        self.previous.as_ref()
    }

    /// Increases whenever the active slot changes (swap or revert).
    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// Health counters of the active checkpoint.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The desired seq acted on (activated, staged, or refused).
    pub fn acted_seq(&self) -> u64 {
        self.acted_seq
    }

    /// The newest desired state seen.
    pub fn desired(&self) -> Option<&FleetDesired> {
        self.desired.as_ref()
    }

    /// The background job, if any.
    pub fn job(&self) -> Option<&Job> {
        self.job.as_ref()
    }

    /// The last rejection.
    pub fn rejected(&self) -> Option<&Rejection> {
        self.rejected.as_ref()
    }

    /// The last warning (fetch retries, rejections); empty once the desired checkpoint is in.
    pub fn message(&self) -> &str {
        &self.message
    }

    /// Whether an episode is running.
    pub fn in_episode(&self) -> bool {
        self.in_episode
    }

    /// When [`Event::Tick`] next has something to do.
    pub fn next_deadline(&self) -> Option<Instant> {
        match &self.job {
            Some(Job::Waiting { retry_at, .. }) => Some(*retry_at),
            _ => None,
        }
    }

    /// Every checkpoint the machine holds or is getting (for cache retention).
    pub fn referenced(&self) -> Vec<CheckpointId> {
        let mut ids: Vec<CheckpointId> = [&self.active, &self.previous]
            .into_iter()
            .flatten()
            .map(|s| s.checkpoint.clone())
            .chain(self.standby.iter().map(|(s, _)| s.checkpoint.clone()))
            .chain(self.job.iter().map(|j| j.checkpoint().clone()))
            .collect();
        ids.sort();
        ids.dedup();
        ids
    }

    /// Applies `event` at `now`; returns what the driver should do, in order.
    pub fn handle(&mut self, event: Event<M>, now: Instant) -> Vec<Action> {
        let mut out = Vec::new();
        match event {
            Event::Desired(d) => self.on_desired(d, &mut out),
            Event::Fetched { seq } => {
                if let Some(Job::Fetching { seq: s, checkpoint, .. }) = &self.job
                    && *s == seq
                {
                    self.job = Some(Job::Loading { seq, checkpoint: checkpoint.clone() });
                }
            }
            Event::FetchFailed { seq, reason } => self.on_fetch_failed(seq, reason, now),
            Event::Ready { seq, model } => self.on_ready(seq, model, &mut out),
            Event::Refused { seq, reason } => {
                if self.job.as_ref().is_some_and(|j| j.seq() == seq)
                    && let Some(job) = self.job.take()
                {
                    let checkpoint = job.checkpoint().clone();
                    let seq = self.desired_seq_for(&checkpoint).unwrap_or(seq);
                    self.acted_seq = self.acted_seq.max(seq);
                    self.reject(checkpoint, reason, seq, &mut out);
                }
            }
            Event::EpisodeStarted => self.in_episode = true,
            Event::EpisodeEnded { checkpoint, success, collisions, interventions } => {
                self.in_episode = false;
                if self.active.as_ref().is_some_and(|a| a.checkpoint == checkpoint) {
                    let c = &mut self.counters;
                    c.episodes += 1;
                    c.successes += u64::from(success);
                    c.collisions += u64::from(collisions);
                    c.interventions += u64::from(interventions);
                }
                if matches!(self.standby, Some((_, SwapPolicy::BetweenEpisodes))) {
                    self.activate_standby(&mut out);
                }
            }
            Event::Overrun { checkpoint } => {
                if self.active.as_ref().is_some_and(|a| a.checkpoint == checkpoint) {
                    self.counters.overruns += 1;
                }
            }
            Event::Unhealthy { checkpoint, reason } => self.on_unhealthy(checkpoint, reason, &mut out),
            Event::Tick => {
                if let Some(Job::Waiting { seq, checkpoint, attempt, retry_at }) = &self.job
                    && now >= *retry_at
                {
                    let (seq, checkpoint) = (*seq, checkpoint.clone());
                    self.job = Some(Job::Fetching { seq, checkpoint: checkpoint.clone(), attempt: attempt + 1 });
                    out.push(Action::Fetch { seq, checkpoint });
                }
            }
        }
        out
    }

    fn on_desired(&mut self, d: FleetDesired, out: &mut Vec<Action>) {
        if d.seq <= self.seen_seq {
            tracing::debug!(seq = d.seq, seen = self.seen_seq, "ignoring a desired state that is not newer");
            return;
        }
        self.seen_seq = d.seq;
        if self.rejected.as_ref().is_some_and(|r| r.seq == d.seq && r.checkpoint == d.checkpoint) {
            tracing::info!(seq = d.seq, checkpoint = %d.checkpoint, "not retrying a checkpoint rejected for this desired seq");
            self.acted_seq = self.acted_seq.max(d.seq);
            return;
        }
        self.desired = Some(d.clone());
        if self.job.as_ref().is_some_and(|j| j.checkpoint() == &d.checkpoint) {
            // Already being fetched (or waiting to retry): that job's result serves this desired
            // state too. Restarting it would only race two fetches over one partial file.
            return;
        }
        if self.job.take().is_some() {
            out.push(Action::CancelFetch);
        }
        let rollout = Some(d.rollout.clone());
        if let Some(a) = self.active.as_mut()
            && a.checkpoint == d.checkpoint
        {
            a.rollout = rollout;
            self.acted_seq = d.seq;
            self.message.clear();
            // Whatever waited in standby is no longer wanted now.
            if let Some((_, policy)) = self.standby.as_mut() {
                *policy = SwapPolicy::StageOnly;
            }
            return;
        }
        let loaded = match self.standby.take() {
            Some((s, _)) if s.checkpoint == d.checkpoint => Some(s),
            other => {
                self.standby = other;
                match self.previous.take() {
                    Some(p) if p.checkpoint == d.checkpoint => Some(p),
                    other => {
                        self.previous = other;
                        None
                    }
                }
            }
        };
        match loaded {
            Some(mut slot) => {
                slot.rollout = rollout;
                self.standby = Some((slot, d.swap));
                self.acted_seq = d.seq;
                self.message.clear();
                self.apply_swap(out);
            }
            None => {
                self.job = Some(Job::Fetching { seq: d.seq, checkpoint: d.checkpoint.clone(), attempt: 1 });
                out.push(Action::Fetch { seq: d.seq, checkpoint: d.checkpoint });
            }
        }
    }

    /// The seq of the newest desired state, if it asks for `checkpoint`.
    fn desired_seq_for(&self, checkpoint: &CheckpointId) -> Option<u64> {
        self.desired.as_ref().filter(|d| &d.checkpoint == checkpoint).map(|d| d.seq)
    }

    fn on_fetch_failed(&mut self, seq: u64, reason: String, now: Instant) {
        let Some(job) = &self.job else { return };
        let attempt = match job {
            Job::Fetching { seq: s, attempt, .. } if *s == seq => *attempt,
            Job::Loading { seq: s, .. } if *s == seq => 1,
            _ => return,
        };
        let checkpoint = job.checkpoint().clone();
        let wait = self.backoff.after(attempt);
        self.message =
            format!("fetching checkpoint {checkpoint} failed (attempt {attempt}; retrying in {wait:.1?}): {reason}");
        self.job = Some(Job::Waiting { seq, checkpoint, attempt, retry_at: now + wait });
    }

    fn on_ready(&mut self, seq: u64, model: M, out: &mut Vec<Action>) {
        let Some(job) = &self.job else { return };
        if job.seq() != seq || matches!(job, Job::Waiting { .. }) {
            return;
        }
        let checkpoint = job.checkpoint().clone();
        self.job = None;
        let wanted = self.desired.as_ref().filter(|d| d.checkpoint == checkpoint);
        let swap = wanted.map_or(SwapPolicy::BetweenEpisodes, |d| d.swap);
        let rollout = wanted.map(|d| d.rollout.clone());
        let seq = wanted.map_or(seq, |d| d.seq);
        self.standby = Some((Slot { checkpoint, rollout, model }, swap));
        self.acted_seq = self.acted_seq.max(seq);
        self.message.clear();
        self.apply_swap(out);
    }

    fn on_unhealthy(&mut self, checkpoint: CheckpointId, reason: String, out: &mut Vec<Action>) {
        if self.active.as_ref().is_none_or(|a| a.checkpoint != checkpoint) {
            return;
        }
        self.active = self.previous.take();
        self.generation += 1;
        self.counters = Counters::default();
        let seq = self.acted_seq;
        self.reject(checkpoint.clone(), reason, seq, out);
        out.push(Action::Reverted { from: checkpoint, to: self.active.as_ref().map(|a| a.checkpoint.clone()) });
    }

    fn reject(&mut self, checkpoint: CheckpointId, reason: String, seq: u64, out: &mut Vec<Action>) {
        self.message = format!("rejected checkpoint {checkpoint}: {reason}");
        out.push(Action::Rejected { checkpoint: checkpoint.clone(), reason: reason.clone() });
        self.rejected = Some(Rejection { checkpoint, reason, seq });
    }

    fn apply_swap(&mut self, out: &mut Vec<Action>) {
        match self.standby.as_ref().map(|(_, p)| *p) {
            Some(SwapPolicy::NextTick) => self.activate_standby(out),
            Some(SwapPolicy::BetweenEpisodes) if !self.in_episode => self.activate_standby(out),
            _ => {}
        }
    }

    fn activate_standby(&mut self, out: &mut Vec<Action>) {
        let Some((slot, _)) = self.standby.take() else { return };
        let checkpoint = slot.checkpoint.clone();
        let old = self.active.replace(slot);
        let previous = old.as_ref().map(|o| o.checkpoint.clone());
        if old.is_some() {
            self.previous = old;
        }
        self.generation += 1;
        self.counters = Counters::default();
        out.push(Action::Activated { checkpoint, previous });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use navifleet_protocol::{RobotId, RolloutStage};

    const BACKOFF: Backoff = Backoff { initial: Duration::from_secs(1), max: Duration::from_secs(8) };

    fn ck(n: u8) -> CheckpointId {
        CheckpointId::from_sha256(&[n; 32])
    }

    fn desired(seq: u64, n: u8, swap: SwapPolicy) -> FleetDesired {
        FleetDesired {
            robot: RobotId::new("r1").unwrap(),
            seq,
            checkpoint: ck(n),
            rollout: RolloutId::new(format!("ro{seq}")).unwrap(),
            stage: RolloutStage::Canary,
            swap,
        }
    }

    /// Slots whose model is the checkpoint number, with `n` active after `seq` 1.
    fn running(n: u8) -> (Slots<u8>, Instant) {
        let mut s = Slots::new(BACKOFF);
        let now = Instant::now();
        assert_eq!(
            s.handle(Event::Desired(desired(1, n, SwapPolicy::NextTick)), now),
            vec![Action::Fetch { seq: 1, checkpoint: ck(n) }]
        );
        s.handle(Event::Fetched { seq: 1 }, now);
        let out = s.handle(Event::Ready { seq: 1, model: n }, now);
        assert_eq!(out, vec![Action::Activated { checkpoint: ck(n), previous: None }]);
        (s, now)
    }

    fn active(s: &Slots<u8>) -> Option<u8> {
        s.active().map(|a| a.model)
    }

    #[test]
    fn between_episodes_swaps_only_when_the_episode_ends() {
        let (mut s, now) = running(1);
        s.handle(Event::EpisodeStarted, now);
        s.handle(Event::Desired(desired(2, 2, SwapPolicy::BetweenEpisodes)), now);
        assert!(s.handle(Event::Ready { seq: 2, model: 2 }, now).is_empty());
        assert_eq!((active(&s), s.standby().map(|(x, _)| x.model)), (Some(1), Some(2)));
        let g = s.generation();
        let out =
            s.handle(Event::EpisodeEnded { checkpoint: ck(1), success: true, collisions: 1, interventions: 2 }, now);
        assert_eq!(out, vec![Action::Activated { checkpoint: ck(2), previous: Some(ck(1)) }]);
        assert_eq!((active(&s), s.previous().map(|p| p.model), s.generation()), (Some(2), Some(1), g + 1));
        // The episode counted for checkpoint 1, whose counters went with it.
        assert_eq!(s.counters(), Counters::default());
        assert_eq!(s.active().unwrap().rollout.as_ref().unwrap().as_str(), "ro2");
        assert_eq!(s.acted_seq(), 2);
    }

    #[test]
    fn between_episodes_swaps_at_once_when_idle_and_next_tick_mid_episode() {
        let (mut s, now) = running(1);
        s.handle(Event::Desired(desired(2, 2, SwapPolicy::BetweenEpisodes)), now);
        assert_eq!(s.handle(Event::Ready { seq: 2, model: 2 }, now).len(), 1);
        assert_eq!(active(&s), Some(2));
        s.handle(Event::EpisodeStarted, now);
        s.handle(Event::Desired(desired(3, 3, SwapPolicy::NextTick)), now);
        assert_eq!(s.handle(Event::Ready { seq: 3, model: 3 }, now).len(), 1);
        assert_eq!((active(&s), s.previous().map(|p| p.model)), (Some(3), Some(2)));
    }

    #[test]
    fn stage_only_waits_until_told_again_without_refetching() {
        let (mut s, now) = running(1);
        s.handle(Event::Desired(desired(2, 2, SwapPolicy::StageOnly)), now);
        assert!(s.handle(Event::Ready { seq: 2, model: 2 }, now).is_empty());
        s.handle(Event::EpisodeEnded { checkpoint: ck(1), success: false, collisions: 0, interventions: 0 }, now);
        assert_eq!(active(&s), Some(1), "stage only never swaps by itself");
        let out = s.handle(Event::Desired(desired(3, 2, SwapPolicy::NextTick)), now);
        assert_eq!(out, vec![Action::Activated { checkpoint: ck(2), previous: Some(ck(1)) }]);
        assert_eq!(s.acted_seq(), 3);
    }

    #[test]
    fn a_rollback_to_the_previous_checkpoint_is_instant() {
        let (mut s, now) = running(1);
        s.handle(Event::Desired(desired(2, 2, SwapPolicy::NextTick)), now);
        s.handle(Event::Ready { seq: 2, model: 2 }, now);
        let out = s.handle(Event::Desired(desired(3, 1, SwapPolicy::NextTick)), now);
        assert_eq!(out, vec![Action::Activated { checkpoint: ck(1), previous: Some(ck(2)) }]);
        assert_eq!((active(&s), s.previous().map(|p| p.model)), (Some(1), Some(2)));
    }

    #[test]
    fn unhealthy_active_reverts_to_previous_and_is_reported() {
        let (mut s, now) = running(1);
        s.handle(Event::Desired(desired(2, 2, SwapPolicy::NextTick)), now);
        s.handle(Event::Ready { seq: 2, model: 2 }, now);
        s.handle(Event::Overrun { checkpoint: ck(2) }, now);
        assert_eq!(s.counters().overruns, 1);
        let g = s.generation();
        let out = s.handle(Event::Unhealthy { checkpoint: ck(2), reason: "non-finite actions".into() }, now);
        assert_eq!(
            out,
            vec![
                Action::Rejected { checkpoint: ck(2), reason: "non-finite actions".into() },
                Action::Reverted { from: ck(2), to: Some(ck(1)) },
            ]
        );
        assert_eq!((active(&s), s.previous().map(|p| p.model), s.generation()), (Some(1), None, g + 1));
        assert_eq!(s.rejected().unwrap().checkpoint, ck(2));
        assert_eq!(s.rejected().unwrap().seq, 2);
        assert!(s.message().contains("non-finite"));
        assert_eq!(s.counters(), Counters::default());
        // Reports about a checkpoint that no longer drives change nothing.
        assert!(s.handle(Event::Unhealthy { checkpoint: ck(2), reason: "again".into() }, now).is_empty());
        // The same seq again (history replay) is not retried; a new seq is.
        assert!(s.handle(Event::Desired(desired(2, 2, SwapPolicy::NextTick)), now).is_empty());
        assert_eq!(
            s.handle(Event::Desired(desired(4, 2, SwapPolicy::NextTick)), now),
            vec![Action::Fetch { seq: 4, checkpoint: ck(2) }]
        );
        // Nothing left to revert to: the robot has no checkpoint.
        let (mut lone, now) = running(5);
        let out = lone.handle(Event::Unhealthy { checkpoint: ck(5), reason: "x".into() }, now);
        assert_eq!(out[1], Action::Reverted { from: ck(5), to: None });
        assert!(lone.active().is_none());
    }

    #[test]
    fn refused_checkpoints_are_rejected_once_per_seq() {
        let (mut s, now) = running(1);
        s.handle(Event::Desired(desired(2, 2, SwapPolicy::NextTick)), now);
        let out = s.handle(Event::Refused { seq: 2, reason: "signed by untrusted key".into() }, now);
        assert_eq!(out, vec![Action::Rejected { checkpoint: ck(2), reason: "signed by untrusted key".into() }]);
        assert_eq!((active(&s), s.acted_seq(), s.job()), (Some(1), 2, None));
        assert!(s.handle(Event::Desired(desired(2, 2, SwapPolicy::NextTick)), now).is_empty());
        // Restart: the persisted rejection keeps the history replay from retrying it ...
        let mut fresh: Slots<u8> = Slots::new(BACKOFF);
        let slot = |n: u8| Slot { checkpoint: ck(n), rollout: None, model: n };
        fresh.restore(Some(slot(1)), None, 2, s.rejected().cloned());
        assert!(fresh.handle(Event::Desired(desired(2, 2, SwapPolicy::NextTick)), now).is_empty());
        assert_eq!((fresh.rejected().unwrap().checkpoint.clone(), fresh.acted_seq()), (ck(2), 2));
        // ... while a replayed desired state whose standby was lost in the restart loads it again.
        let mut lost: Slots<u8> = Slots::new(BACKOFF);
        lost.restore(Some(slot(1)), None, 3, None);
        assert_eq!(
            lost.handle(Event::Desired(desired(3, 3, SwapPolicy::BetweenEpisodes)), now),
            vec![Action::Fetch { seq: 3, checkpoint: ck(3) }]
        );
    }

    #[test]
    fn only_the_highest_seq_counts_and_stale_results_are_dropped() {
        let (mut s, now) = running(1);
        s.handle(Event::Desired(desired(5, 2, SwapPolicy::NextTick)), now);
        assert!(s.handle(Event::Desired(desired(4, 3, SwapPolicy::NextTick)), now).is_empty());
        assert_eq!(
            s.handle(Event::Desired(desired(6, 3, SwapPolicy::NextTick)), now),
            vec![Action::CancelFetch, Action::Fetch { seq: 6, checkpoint: ck(3) }]
        );
        // The cancelled fetch's result arrives late: ignored.
        assert!(s.handle(Event::Ready { seq: 5, model: 2 }, now).is_empty());
        assert!(s.handle(Event::Refused { seq: 5, reason: "late".into() }, now).is_empty());
        assert_eq!((active(&s), s.rejected()), (Some(1), None));
        assert_eq!(s.handle(Event::Ready { seq: 6, model: 3 }, now).len(), 1);
        assert_eq!(active(&s), Some(3));
        // Desiring the active checkpoint again just records the seq and rollout.
        assert!(s.handle(Event::Desired(desired(7, 3, SwapPolicy::NextTick)), now).is_empty());
        assert_eq!((s.acted_seq(), s.active().unwrap().rollout.as_ref().unwrap().as_str()), (7, "ro7"));
    }

    #[test]
    fn a_newer_desired_state_for_the_checkpoint_being_fetched_keeps_the_fetch() {
        let (mut s, now) = running(1);
        s.handle(Event::Desired(desired(2, 2, SwapPolicy::StageOnly)), now);
        // The controller re-issues the same checkpoint with another swap rule: no second fetch.
        assert!(s.handle(Event::Desired(desired(3, 2, SwapPolicy::NextTick)), now).is_empty());
        assert!(matches!(s.job(), Some(Job::Fetching { seq: 2, .. })));
        let out = s.handle(Event::Ready { seq: 2, model: 2 }, now);
        assert_eq!(
            out,
            vec![Action::Activated { checkpoint: ck(2), previous: Some(ck(1)) }],
            "the newest swap rule applies"
        );
        assert_eq!((s.acted_seq(), s.active().unwrap().rollout.as_ref().unwrap().as_str()), (3, "ro3"));
    }

    #[test]
    fn failed_fetches_retry_with_capped_backoff() {
        let (mut s, t0) = running(1);
        s.handle(Event::Desired(desired(2, 2, SwapPolicy::NextTick)), t0);
        s.handle(Event::FetchFailed { seq: 2, reason: "no holder answered".into() }, t0);
        assert_eq!(s.next_deadline(), Some(t0 + Duration::from_secs(1)));
        assert!(s.message().contains("retrying") && s.message().contains("no holder"));
        assert!(s.handle(Event::Tick, t0 + Duration::from_millis(999)).is_empty());
        let t1 = t0 + Duration::from_secs(1);
        assert_eq!(s.handle(Event::Tick, t1), vec![Action::Fetch { seq: 2, checkpoint: ck(2) }]);
        assert!(matches!(s.job(), Some(Job::Fetching { attempt: 2, .. })));
        s.handle(Event::FetchFailed { seq: 2, reason: "deadline".into() }, t1);
        assert_eq!(s.next_deadline(), Some(t1 + Duration::from_secs(2)));
        assert_eq!(BACKOFF.after(3), Duration::from_secs(4));
        assert_eq!(BACKOFF.after(10), Duration::from_secs(8));
        assert_eq!(BACKOFF.after(u32::MAX), Duration::from_secs(8));
        // Still driving checkpoint 1 all along; a later success lands normally.
        assert_eq!(active(&s), Some(1));
        s.handle(Event::Tick, t1 + Duration::from_secs(2));
        s.handle(Event::Ready { seq: 2, model: 2 }, t1 + Duration::from_secs(3));
        assert_eq!((active(&s), s.message()), (Some(2), ""));
    }

    #[test]
    fn counters_are_for_the_active_checkpoint_only() {
        let (mut s, now) = running(1);
        s.handle(Event::EpisodeStarted, now);
        s.handle(Event::EpisodeEnded { checkpoint: ck(1), success: true, collisions: 2, interventions: 3 }, now);
        s.handle(Event::EpisodeEnded { checkpoint: ck(9), success: true, collisions: 5, interventions: 5 }, now);
        s.handle(Event::Overrun { checkpoint: ck(9) }, now);
        assert_eq!(s.counters(), Counters { episodes: 1, successes: 1, collisions: 2, interventions: 3, overruns: 0 });
        assert_eq!(s.referenced(), vec![ck(1)]);
        assert!(!s.in_episode());
    }
}
