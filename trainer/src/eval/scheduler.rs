//! Running evaluations on workers: jobs of a few episodes go to eval-capable workers (those
//! holding an `eval/workers/<id>` liveliness token), one job per worker at a time; results come
//! back per episode on `eval/results/<worker>` and are counted once by (evaluation, episode).
//!
//! A worker that leaves (token lost) or makes no progress for `episode_deadline` gets its
//! unfinished episodes taken back and sent elsewhere in a new job; a late result of the old job
//! is still accepted if it is the first for its episode, and dropped as a duplicate otherwise.
//! Malformed or misattributed results are logged, counted and dropped.

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use navifleet_protocol::{EvalJob, EvalResult, Keys, TrafficClass, WorkerId, decode, encode};
use tracing::{info, warn};
use zenoh::sample::SampleKind;

use super::plan::EvalRequest;

/// Scheduler settings.
#[derive(Debug, Clone, PartialEq)]
pub struct SchedulerConfig {
    /// Episodes per job: small, so work spreads over workers and a lost worker costs little.
    pub episodes_per_job: usize,
    /// A job whose worker reports nothing for this long is taken back.
    pub episode_deadline: Duration,
    /// The whole evaluation fails after this long.
    pub timeout: Duration,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        Self { episodes_per_job: 2, episode_deadline: Duration::from_secs(600), timeout: Duration::from_secs(3600) }
    }
}

/// What an evaluation produced.
#[derive(Debug, Clone, Default)]
pub struct EvalOutcome {
    /// One result per (evaluation, episode), in request order.
    pub results: Vec<EvalResult>,
    /// Episodes taken back from a lost or stalled worker and run elsewhere.
    pub reassigned: u64,
    /// Results dropped because their episode already had one.
    pub duplicates: u64,
    /// Messages dropped as malformed, per reason.
    pub malformed: BTreeMap<String, u64>,
    /// Episodes each worker returned (first results only).
    pub by_worker: BTreeMap<String, u64>,
}

struct Active {
    job: u64,
    eval: usize,
    remaining: BTreeSet<u32>,
    last_progress: Instant,
}

#[derive(Default)]
struct Slot {
    live: bool,
    active: Option<Active>,
}

/// Runs `requests` to completion on the deployment's eval workers; `progress(done, total)` is
/// called after every new result.
pub async fn run_evaluations(
    session: &zenoh::Session,
    keys: &Keys,
    requests: &[EvalRequest],
    cfg: &SchedulerConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<EvalOutcome> {
    let zerr = |op: &'static str| move |e: zenoh::Error| navifleet_protocol::Error::zenoh(op, e);
    let tokens = session
        .liveliness()
        .declare_subscriber(keys.eval_workers())
        .history(true)
        .await
        .map_err(zerr("subscribe eval workers"))?;
    let results = session.declare_subscriber(keys.all_eval_results()).await.map_err(zerr("subscribe eval results"))?;
    let by_eval: HashMap<u64, usize> = requests.iter().enumerate().map(|(i, r)| (r.eval, i)).collect();
    let total: usize = requests.iter().map(|r| r.episodes.len()).sum();
    let mut done: HashMap<(u64, u32), EvalResult> = HashMap::new();
    let mut queue: VecDeque<(usize, u32)> =
        requests.iter().enumerate().flat_map(|(i, r)| r.episodes.iter().map(move |e| (i, e.index))).collect();
    let mut slots: BTreeMap<WorkerId, Slot> = BTreeMap::new();
    let mut out = EvalOutcome::default();
    let mut next_job = rand::random::<u64>() >> 2;
    let started = Instant::now();
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    let mut warned_idle = false;
    let malformed = |out: &mut EvalOutcome, reason: &str, detail: String| {
        warn!(reason, "dropped eval message: {detail}");
        *out.malformed.entry(reason.to_owned()).or_default() += 1;
    };
    while done.len() < total {
        tokio::select! {
            Ok(s) = tokens.recv_async() => match keys.parse_eval_worker(s.key_expr().as_str()) {
                Ok(w) => {
                    let slot = slots.entry(w.clone()).or_default();
                    if s.kind() == SampleKind::Put {
                        info!(worker = %w, "eval worker available");
                        slot.live = true;
                    } else {
                        info!(worker = %w, "eval worker left");
                        slot.live = false;
                        if let Some(a) = slot.active.take() {
                            out.reassigned += a.remaining.len() as u64;
                            queue.extend(a.remaining.iter().map(|&e| (a.eval, e)));
                        }
                    }
                }
                Err(e) => malformed(&mut out, "token/key", e.to_string()),
            },
            Ok(s) = results.recv_async() => {
                let sender = match keys.parse_eval_results(s.key_expr().as_str()) {
                    Ok(w) => w,
                    Err(e) => { malformed(&mut out, "result/key", e.to_string()); continue; }
                };
                let r: EvalResult = match decode(&s.payload().to_bytes()) {
                    Ok(r) => r,
                    Err(e) => { malformed(&mut out, "result/decode", e.to_string()); continue; }
                };
                if r.worker != sender {
                    malformed(&mut out, "result/worker", format!("{} sent a result signed as {}", sender, r.worker));
                    continue;
                }
                let Some(&ri) = by_eval.get(&r.eval) else { continue }; // another evaluation's
                let req = &requests[ri];
                if r.episode as usize >= req.episodes.len()
                    || r.checkpoint != req.checkpoint
                    || r.k != req.k
                    || r.oracle != req.oracle
                {
                    malformed(&mut out, "result/mismatch", format!("episode {} of eval {} does not match the request", r.episode, r.eval));
                    continue;
                }
                if let Some(slot) = slots.get_mut(&sender)
                    && let Some(a) = slot.active.as_mut()
                    && a.job == r.job
                {
                    a.remaining.remove(&r.episode);
                    a.last_progress = Instant::now();
                    if a.remaining.is_empty() {
                        slot.active = None;
                    }
                }
                if done.contains_key(&(r.eval, r.episode)) {
                    out.duplicates += 1;
                    continue;
                }
                *out.by_worker.entry(sender.to_string()).or_default() += 1;
                queue.retain(|&(e, i)| !(e == ri && i == r.episode));
                done.insert((r.eval, r.episode), r);
                progress(done.len(), total);
            },
            _ = tick.tick() => {
                if started.elapsed() > cfg.timeout {
                    bail!("evaluation timed out after {:?}: {} of {total} episodes done", cfg.timeout, done.len());
                }
                for (w, slot) in slots.iter_mut() {
                    let stale = slot.active.as_ref().is_some_and(|a| a.last_progress.elapsed() > cfg.episode_deadline);
                    if stale && let Some(a) = slot.active.take() {
                        warn!(worker = %w, job = a.job, left = a.remaining.len(), "eval job stalled; running its episodes elsewhere");
                        out.reassigned += a.remaining.len() as u64;
                        queue.extend(a.remaining.iter().map(|&e| (a.eval, e)));
                    }
                }
            }
        }
        // Drop queued episodes that a late result already finished, then hand out jobs.
        queue.retain(|&(e, i)| !done.contains_key(&(requests[e].eval, i)));
        for (w, slot) in slots.iter_mut().filter(|(_, s)| s.live && s.active.is_none()) {
            let Some(&(eval, _)) = queue.front() else { break };
            let mut picked = BTreeSet::new();
            while picked.len() < cfg.episodes_per_job.max(1) {
                match queue.iter().position(|&(e, _)| e == eval) {
                    Some(p) => {
                        if let Some((_, i)) = queue.remove(p) {
                            picked.insert(i);
                        }
                    }
                    None => break,
                }
            }
            let req = &requests[eval];
            next_job += 1;
            let job = EvalJob {
                eval: req.eval,
                job: next_job,
                checkpoint: req.checkpoint.clone(),
                prior: req.prior,
                k: req.k,
                num_samples: req.num_samples,
                max_steps: req.max_steps,
                sim_config: req.sim_config.clone(),
                jpeg_quality: req.jpeg_quality,
                oracle: req.oracle,
                episodes: picked.iter().map(|&i| req.episodes[i as usize].clone()).collect(),
                deadline_ms: cfg.episode_deadline.as_millis() as u64,
            };
            let bytes = encode(&job)?;
            if let Err(e) = TrafficClass::Control.apply(session.put(keys.eval_jobs(w), bytes)).await {
                warn!(worker = %w, "sending eval job failed: {e}");
                queue.extend(picked.iter().map(|&i| (eval, i)));
                continue;
            }
            info!(worker = %w, job = next_job, eval = req.eval, episodes = picked.len(), "eval job sent");
            slot.active = Some(Active { job: next_job, eval, remaining: picked, last_progress: Instant::now() });
        }
        if !warned_idle && !slots.values().any(|s| s.live) && started.elapsed() > Duration::from_secs(10) {
            warned_idle = true;
            warn!("no eval-capable worker is online (start workers with `navifleet-worker serve --trusted-key ...`)");
        }
    }
    let mut results: Vec<EvalResult> = done.into_values().collect();
    results.sort_by_key(|r| (by_eval.get(&r.eval).copied().unwrap_or(usize::MAX), r.episode));
    out.results = results;
    Ok(out)
}
