//! The Zenoh side of `serve`: the worker's liveliness token, its announcements, the lease and
//! credit subscribers, the sender task that publishes batches and lease outcomes, and the
//! heartbeat. It only translates: decoded messages go into the lease table, what the table
//! wants sent goes out (docs/data-plane.md, "Worker").

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use navifleet_protocol::{
    AnyMessage, Credit, Keys, ShardAnnouncement, TrafficClass, WorkerId, WorkerProgress, decode, decode_any, encode,
};
use tokio::sync::watch;
use tokio::time::{MissedTickBehavior, interval, interval_at};
use zenoh::Session;
use zenoh::pubsub::Publisher;
use zenoh::sample::{Sample, SampleKind};

use super::builder::{BuildPool, Shared};
use super::config::ServeConfig;
use super::leases::{Counters, GrantOutcome, LeaseTable, Outgoing, TableLimits};
use super::shards::Catalogue;

/// Headroom under the bulk size limit for a batch's own fields and the envelope.
const BATCH_HEADROOM: usize = 64 << 10;
/// Malformed messages logged one by one before the log switches to every 1000th.
const MALFORMED_LOGGED: u64 = 20;

/// What a serving run did, for the final report.
#[derive(Debug, Clone, Copy)]
pub struct Served {
    /// Lease and sample totals.
    pub counters: Counters,
    /// Undecodable or unexpected messages dropped.
    pub malformed: u64,
    /// How long the worker served.
    pub uptime: Duration,
    /// Why serving stopped (a signal, the session closing, or [`RESCAN`]).
    pub why: &'static str,
}

/// The stop reason [`serve`] is given when the data directories changed: the caller scans them
/// again and serves the new catalogue on the same session.
pub const RESCAN: &str = "the data directories changed";

fn zenoh_err(op: &'static str) -> impl Fn(zenoh::Error) -> anyhow::Error {
    move |e| anyhow!("zenoh: {op}: {e}")
}

/// Serves `catalogue` on `session` until `shutdown` resolves, then withdraws the liveliness
/// token and stops the builders before returning; the caller closes the session.
///
/// Every call is a new incarnation: after a rescan the trainer sees the worker leave and come
/// back with the new shard set, voids the old incarnation's leases and leases again (the same
/// path as a restarted worker, so no sample is lost or counted twice).
pub async fn serve(
    cfg: &ServeConfig,
    catalogue: Catalogue,
    session: &Session,
    shutdown: impl Future<Output = &'static str>,
) -> Result<Served> {
    let started = Instant::now();
    let (keys, me) = (&cfg.keys, &cfg.id);
    let incarnation: u64 = rand::random();
    let limits = TableLimits {
        max_leases: cfg.max_leases,
        max_queued: cfg.max_queued_samples,
        max_batch_bytes: navifleet_protocol::SizeClass::Bulk.limit() - BATCH_HEADROOM,
    };
    let shared = Shared::new(LeaseTable::new(me.clone(), incarnation, limits));
    let pool = BuildPool::start(shared.clone(), &catalogue.dataset, cfg.threads)?;

    let token = session.liveliness().declare_token(keys.worker(me)).await.map_err(zenoh_err("declare token"))?;
    let shards_pub = TrafficClass::Control
        .apply(session.declare_publisher(keys.shards(me)))
        .await
        .map_err(zenoh_err("declare shards publisher"))?;
    let outcomes = TrafficClass::Control
        .apply(session.declare_publisher(keys.progress(me)))
        .await
        .map_err(zenoh_err("declare progress publisher"))?;
    let heartbeats = TrafficClass::Telemetry
        .apply(session.declare_publisher(keys.progress(me)))
        .await
        .map_err(zenoh_err("declare heartbeat publisher"))?;
    let lease_sub = session.declare_subscriber(keys.lease(me)).await.map_err(zenoh_err("subscribe to leases"))?;
    let credit_sub = session.declare_subscriber(keys.credit(me)).await.map_err(zenoh_err("subscribe to credits"))?;
    let trainer_sub = session
        .liveliness()
        .declare_subscriber(keys.trainer())
        .history(true)
        .await
        .map_err(zenoh_err("subscribe to the trainer's liveliness"))?;

    let mut announcer = Announcer {
        publisher: shards_pub,
        msg: ShardAnnouncement {
            worker: me.clone(),
            incarnation,
            seq: 0,
            sample_config: cfg.sample.digest(),
            shards: catalogue.shards.clone(),
        },
    };
    if let Err(e) = encode(&announcer.msg) {
        anyhow::bail!("the shard announcement cannot be sent ({e}): serve fewer files per worker");
    }
    announcer.announce().await;
    tracing::info!(incarnation = format!("{incarnation:016x}"), threads = cfg.threads, "worker {me} joined");
    ready_line(&catalogue, me);

    let (stop_tx, stop_rx) = watch::channel(false);
    let sender = tokio::spawn(send_loop(session.clone(), keys.clone(), me.clone(), shared.clone(), outcomes, stop_rx));

    let mut driver = Driver { shared: shared.clone(), catalogue: &catalogue, malformed: 0 };
    let mut announce_tick = interval_at(tokio::time::Instant::now() + cfg.announce_interval, cfg.announce_interval);
    announce_tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
    let mut heartbeat_tick = interval(cfg.heartbeat);
    heartbeat_tick.set_missed_tick_behavior(MissedTickBehavior::Skip);
    let mut heartbeat_seq = 0u64;
    tokio::pin!(shutdown);
    let why = loop {
        tokio::select! {
            why = &mut shutdown => break why,
            s = lease_sub.recv_async() => match s {
                Ok(s) => driver.on_lease(&s),
                Err(_) => break "the session closed",
            },
            s = credit_sub.recv_async() => match s {
                Ok(s) => driver.on_credit(&s),
                Err(_) => break "the session closed",
            },
            s = trainer_sub.recv_async() => match s {
                Ok(s) if s.kind() == SampleKind::Put => {
                    tracing::info!("trainer is up: announcing");
                    announcer.announce().await;
                }
                Ok(_) => {
                    let dropped = shared.update(LeaseTable::drop_all);
                    tracing::warn!("trainer is gone: dropped {dropped} leases");
                }
                Err(_) => break "the session closed",
            },
            _ = announce_tick.tick() => announcer.announce().await,
            _ = heartbeat_tick.tick() => {
                heartbeat(&heartbeats, &shared, me, heartbeat_seq, started).await;
                heartbeat_seq += 1;
            }
        }
    };
    tracing::info!("stopping: {why}");

    // The token first, so the trainer reassigns the leases at once.
    if let Err(e) = token.undeclare().await {
        tracing::warn!("withdrawing the liveliness token: {e}");
    }
    let _ = stop_tx.send(true);
    let _ = sender.await;
    let counters = shared.read(LeaseTable::counters);
    tokio::task::spawn_blocking(move || pool.join()).await.map_err(|e| anyhow!("joining the builders: {e}"))?;
    Ok(Served { counters, malformed: driver.malformed, uptime: started.elapsed(), why })
}

/// The line tests and operators wait for: the worker is announced and listening for leases.
fn ready_line(catalogue: &Catalogue, me: &WorkerId) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "serving {} shards ({} samples) as worker {me}", catalogue.shards.len(), catalogue.samples());
    let _ = out.flush();
}

/// Publishes the full shard set with an increasing `seq`.
struct Announcer {
    publisher: Publisher<'static>,
    msg: ShardAnnouncement,
}

impl Announcer {
    async fn announce(&mut self) {
        match encode(&self.msg) {
            Ok(bytes) => {
                if let Err(e) = self.publisher.put(bytes).await {
                    tracing::warn!("publishing the shard announcement: {e}");
                }
            }
            Err(e) => tracing::error!("encoding the shard announcement: {e}"),
        }
        self.msg.seq += 1;
    }
}

/// Turns incoming samples into table updates, counting what cannot be used.
struct Driver<'a> {
    shared: Arc<Shared>,
    catalogue: &'a Catalogue,
    malformed: u64,
}

impl Driver<'_> {
    fn on_lease(&mut self, s: &Sample) {
        match decode_any(&s.payload().to_bytes()) {
            Ok(AnyMessage::LeaseGrant(g)) => {
                let (lease, shard, n) = (g.lease, g.shard.clone(), g.indices.len());
                let outcome = self.shared.update(|t| t.grant(g, |s| self.catalogue.lookup(s)));
                match outcome {
                    GrantOutcome::Accepted => tracing::debug!(lease, %shard, samples = n, "lease accepted"),
                    // The sender logs the refusal with its reason when it publishes it.
                    GrantOutcome::Refused => tracing::debug!(lease, %shard, "lease refused"),
                    GrantOutcome::WrongIncarnation => {
                        tracing::debug!(lease, "grant for another incarnation ignored")
                    }
                    GrantOutcome::Duplicate => tracing::debug!(lease, "duplicate grant ignored"),
                }
            }
            Ok(AnyMessage::LeaseRevoke(r)) => {
                if self.shared.update(|t| t.revoke(r.lease)) {
                    tracing::info!(lease = r.lease, "lease revoked: {}", r.reason);
                }
            }
            Ok(other) => self.malformed(s, &format!("unexpected {} message", other.kind().name())),
            Err(e) => self.malformed(s, &e.to_string()),
        }
    }

    fn on_credit(&mut self, s: &Sample) {
        match decode::<Credit>(&s.payload().to_bytes()) {
            Ok(c) => {
                if !self.shared.update(|t| t.credit(&c)) {
                    tracing::debug!("credit for another incarnation ignored");
                }
            }
            Err(e) => self.malformed(s, &e.to_string()),
        }
    }

    fn malformed(&mut self, s: &Sample, reason: &str) {
        self.malformed += 1;
        let n = self.malformed;
        if n <= MALFORMED_LOGGED || n.is_multiple_of(1000) {
            tracing::warn!(count = n, "dropping a message on {}: {reason}", s.key_expr());
        }
    }
}

/// Publishes whatever the table has ready, until told to stop.
async fn send_loop(
    session: Session,
    keys: Keys,
    me: WorkerId,
    shared: Arc<Shared>,
    outcomes: Publisher<'static>,
    mut stop: watch::Receiver<bool>,
) {
    loop {
        while let Some(out) = shared.poll() {
            let sent = async {
                match out {
                    Outgoing::Batch(b) => {
                        let lease = b.lease;
                        match encode(&b) {
                            Ok(bytes) => {
                                let put = TrafficClass::Bulk.apply(session.put(keys.batch(&me, lease), bytes));
                                put.await.map_err(|e| format!("publishing batch {} of lease {lease}: {e}", b.seq))
                            }
                            Err(e) => {
                                tracing::error!(lease, "encoding a batch: {e}");
                                shared.update(|t| t.fail(lease, format!("cannot encode a batch: {e}"), false));
                                Ok(())
                            }
                        }
                    }
                    Outgoing::Done(d) => put_outcome(&outcomes, encode(&d)).await,
                    Outgoing::Failed(f) => {
                        tracing::warn!(lease = f.lease, retryable = f.retryable, "lease failed: {}", f.reason);
                        put_outcome(&outcomes, encode(&f)).await
                    }
                }
            };
            tokio::select! {
                r = sent => if let Err(e) = r { tracing::warn!("{e}") },
                _ = stop.changed() => return,
            }
        }
        tokio::select! {
            _ = shared.outgoing.notified() => {}
            _ = stop.changed() => return,
        }
    }
}

async fn put_outcome(p: &Publisher<'_>, msg: navifleet_protocol::Result<Vec<u8>>) -> Result<(), String> {
    let bytes = msg.map_err(|e| format!("encoding a lease outcome: {e}"))?;
    p.put(bytes).await.map_err(|e| format!("publishing a lease outcome: {e}"))
}

/// One `WorkerProgress`.
async fn heartbeat(p: &Publisher<'_>, shared: &Shared, me: &WorkerId, seq: u64, started: Instant) {
    let (leases, samples_sent, depth) = shared.read(|t| (t.progress(), t.counters().samples_sent, t.queue_depth()));
    let msg = WorkerProgress {
        worker: me.clone(),
        seq,
        leases,
        samples_sent,
        queue_depth: u32::try_from(depth).unwrap_or(u32::MAX),
        uptime_ms: u64::try_from(started.elapsed().as_millis()).unwrap_or(u64::MAX),
    };
    match encode(&msg) {
        Ok(bytes) => {
            if let Err(e) = p.put(bytes).await {
                tracing::debug!("publishing a heartbeat: {e}");
            }
        }
        Err(e) => tracing::error!("encoding a heartbeat: {e}"),
    }
}
