//! Membership, the training data plane and evaluation: `nf/<d>/trainer`, `nf/<d>/workers/...`,
//! `nf/<d>/train/...`, `nf/<d>/eval/...`.
//!
//! Per-worker keys everywhere (rather than one shared topic) so that the key alone says who sent
//! or should receive a message, and so that an ACL can confine each worker to its own keys.

use super::{Family, Keys, parse_number};
use crate::error::Result;
use crate::ids::WorkerId;

/// Liveliness token of the trainer.
pub const TRAINER: Family = Family { template: "trainer", usage: "liveliness: trainer" };
/// Liveliness token of each worker (membership: the trainer leases only to live workers).
pub const WORKER: Family = Family { template: "workers/{worker}", usage: "liveliness: worker" };
/// `ShardAnnouncement`s, worker → trainer.
pub const SHARDS: Family = Family { template: "train/shards/{worker}", usage: "pub/sub: worker → trainer" };
/// `LeaseGrant` / `LeaseRevoke`, trainer → worker.
pub const LEASE: Family = Family { template: "train/lease/{worker}", usage: "pub/sub: trainer → worker" };
/// `SampleBatch`es of one lease, worker → trainer. The lease id in the key lets the trainer route a
/// batch before decoding its body.
pub const BATCH: Family = Family { template: "train/batch/{worker}/{lease}", usage: "pub/sub: worker → trainer" };
/// `Credit`s (flow control), trainer → worker.
pub const CREDIT: Family = Family { template: "train/credit/{worker}", usage: "pub/sub: trainer → worker" };
/// `WorkerProgress`, `LeaseDone`, `LeaseFailed`, worker → trainer.
pub const PROGRESS: Family = Family { template: "train/progress/{worker}", usage: "pub/sub: worker → trainer" };
/// Liveliness token of a worker that can run evaluation rollouts (it holds a trusted key and a
/// simulator); the trainer's eval scheduler spreads jobs over these.
pub const EVAL_WORKER: Family = Family { template: "eval/workers/{worker}", usage: "liveliness: eval-capable worker" };
/// `EvalJob`s, trainer → worker.
pub const EVAL_JOBS: Family = Family { template: "eval/jobs/{worker}", usage: "pub/sub: trainer → worker" };
/// `EvalResult`s, worker → trainer (per worker, so the sender is known and ACL-checkable).
pub const EVAL_RESULTS: Family = Family { template: "eval/results/{worker}", usage: "pub/sub: worker → trainer" };

impl Keys {
    /// `nf/<d>/trainer`: the trainer's liveliness token.
    pub fn trainer(&self) -> String {
        self.fill(&TRAINER, &[])
    }
    /// Parses [`Keys::trainer`].
    pub fn parse_trainer(&self, key: &str) -> Result<()> {
        self.split::<0>(&TRAINER, key).map(|[]| ())
    }

    /// `nf/<d>/workers/<worker>`: a worker's liveliness token.
    pub fn worker(&self, worker: &WorkerId) -> String {
        self.fill(&WORKER, &[worker.as_str()])
    }
    /// Parses [`Keys::worker`].
    pub fn parse_worker(&self, key: &str) -> Result<WorkerId> {
        let [w] = self.split(&WORKER, key)?;
        WorkerId::new(w)
    }
    /// `nf/<d>/workers/*`: every worker's liveliness.
    pub fn workers(&self) -> String {
        self.wildcard(&WORKER)
    }

    /// `nf/<d>/train/shards/<worker>`: the worker's shard announcements.
    pub fn shards(&self, worker: &WorkerId) -> String {
        self.fill(&SHARDS, &[worker.as_str()])
    }
    /// Parses [`Keys::shards`].
    pub fn parse_shards(&self, key: &str) -> Result<WorkerId> {
        let [w] = self.split(&SHARDS, key)?;
        WorkerId::new(w)
    }
    /// `nf/<d>/train/shards/*`.
    pub fn all_shards(&self) -> String {
        self.wildcard(&SHARDS)
    }

    /// `nf/<d>/train/lease/<worker>`: lease grants and revokes for the worker.
    pub fn lease(&self, worker: &WorkerId) -> String {
        self.fill(&LEASE, &[worker.as_str()])
    }
    /// Parses [`Keys::lease`].
    pub fn parse_lease(&self, key: &str) -> Result<WorkerId> {
        let [w] = self.split(&LEASE, key)?;
        WorkerId::new(w)
    }

    /// `nf/<d>/train/batch/<worker>/<lease>`: sample batches of one lease.
    pub fn batch(&self, worker: &WorkerId, lease: u64) -> String {
        self.fill(&BATCH, &[worker.as_str(), &lease.to_string()])
    }
    /// Parses [`Keys::batch`] into (worker, lease id).
    pub fn parse_batch(&self, key: &str) -> Result<(WorkerId, u64)> {
        let [w, lease] = self.split(&BATCH, key)?;
        Ok((WorkerId::new(w)?, parse_number(&BATCH, key, lease)?))
    }
    /// `nf/<d>/train/batch/*/*`: every batch (the trainer's subscriber).
    pub fn all_batches(&self) -> String {
        self.wildcard(&BATCH)
    }
    /// `nf/<d>/train/batch/<worker>/*`: every batch of one worker (its ACL rule).
    pub fn worker_batches(&self, worker: &WorkerId) -> String {
        self.fill(&BATCH, &[worker.as_str()])
    }

    /// `nf/<d>/train/credit/<worker>`: flow-control credits for the worker.
    pub fn credit(&self, worker: &WorkerId) -> String {
        self.fill(&CREDIT, &[worker.as_str()])
    }
    /// Parses [`Keys::credit`].
    pub fn parse_credit(&self, key: &str) -> Result<WorkerId> {
        let [w] = self.split(&CREDIT, key)?;
        WorkerId::new(w)
    }

    /// `nf/<d>/train/progress/<worker>`: heartbeats and lease outcomes.
    pub fn progress(&self, worker: &WorkerId) -> String {
        self.fill(&PROGRESS, &[worker.as_str()])
    }
    /// Parses [`Keys::progress`].
    pub fn parse_progress(&self, key: &str) -> Result<WorkerId> {
        let [w] = self.split(&PROGRESS, key)?;
        WorkerId::new(w)
    }
    /// `nf/<d>/train/progress/*`.
    pub fn all_progress(&self) -> String {
        self.wildcard(&PROGRESS)
    }

    /// `nf/<d>/eval/workers/<worker>`: the worker's eval-capability token.
    pub fn eval_worker(&self, worker: &WorkerId) -> String {
        self.fill(&EVAL_WORKER, &[worker.as_str()])
    }
    /// Parses [`Keys::eval_worker`].
    pub fn parse_eval_worker(&self, key: &str) -> Result<WorkerId> {
        let [w] = self.split(&EVAL_WORKER, key)?;
        WorkerId::new(w)
    }
    /// `nf/<d>/eval/workers/*`: every eval-capable worker.
    pub fn eval_workers(&self) -> String {
        self.wildcard(&EVAL_WORKER)
    }

    /// `nf/<d>/eval/jobs/<worker>`: evaluation jobs for the worker.
    pub fn eval_jobs(&self, worker: &WorkerId) -> String {
        self.fill(&EVAL_JOBS, &[worker.as_str()])
    }
    /// Parses [`Keys::eval_jobs`].
    pub fn parse_eval_jobs(&self, key: &str) -> Result<WorkerId> {
        let [w] = self.split(&EVAL_JOBS, key)?;
        WorkerId::new(w)
    }

    /// `nf/<d>/eval/results/<worker>`: evaluation results from the worker.
    pub fn eval_results(&self, worker: &WorkerId) -> String {
        self.fill(&EVAL_RESULTS, &[worker.as_str()])
    }
    /// Parses [`Keys::eval_results`].
    pub fn parse_eval_results(&self, key: &str) -> Result<WorkerId> {
        let [w] = self.split(&EVAL_RESULTS, key)?;
        WorkerId::new(w)
    }
    /// `nf/<d>/eval/results/*`.
    pub fn all_eval_results(&self) -> String {
        self.wildcard(&EVAL_RESULTS)
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{assert_zenoh_key, keys};
    use super::*;

    fn w() -> WorkerId {
        WorkerId::new("w-7").unwrap()
    }

    #[test]
    fn membership_round_trips() {
        let k = keys();
        assert_eq!(k.trainer(), "nf/lab-1/trainer");
        k.parse_trainer(&k.trainer()).unwrap();
        assert!(k.parse_trainer("nf/lab-1/trainer/x").is_err());
        assert_eq!(k.worker(&w()), "nf/lab-1/workers/w-7");
        assert_eq!(k.parse_worker(&k.worker(&w())).unwrap(), w());
        assert_eq!(k.workers(), "nf/lab-1/workers/*");
        assert!(k.parse_worker(&k.workers()).is_err(), "a wildcard is not a worker id");
    }

    #[test]
    fn data_plane_round_trips() {
        let k = keys();
        assert_eq!(k.parse_shards(&k.shards(&w())).unwrap(), w());
        assert_eq!(k.all_shards(), "nf/lab-1/train/shards/*");
        assert_eq!(k.parse_lease(&k.lease(&w())).unwrap(), w());
        assert_eq!(k.batch(&w(), 42), "nf/lab-1/train/batch/w-7/42");
        assert_eq!(k.parse_batch(&k.batch(&w(), u64::MAX)).unwrap(), (w(), u64::MAX));
        assert_eq!(k.all_batches(), "nf/lab-1/train/batch/*/*");
        assert_eq!(k.worker_batches(&w()), "nf/lab-1/train/batch/w-7/*");
        assert!(k.parse_batch("nf/lab-1/train/batch/w-7/042").is_err());
        assert_eq!(k.parse_credit(&k.credit(&w())).unwrap(), w());
        assert_eq!(k.parse_progress(&k.progress(&w())).unwrap(), w());
        assert_eq!(k.all_progress(), "nf/lab-1/train/progress/*");
        // Families do not parse as each other.
        assert!(k.parse_credit(&k.lease(&w())).is_err());
    }

    #[test]
    fn eval_round_trips() {
        let k = keys();
        assert_eq!(k.parse_eval_jobs(&k.eval_jobs(&w())).unwrap(), w());
        assert_eq!(k.parse_eval_worker(&k.eval_worker(&w())).unwrap(), w());
        assert_eq!(k.eval_workers(), "nf/lab-1/eval/workers/*");
        assert!(k.parse_eval_worker(&k.eval_jobs(&w())).is_err());
        assert_eq!(k.parse_eval_results(&k.eval_results(&w())).unwrap(), w());
        assert_eq!(k.all_eval_results(), "nf/lab-1/eval/results/*");
    }

    #[test]
    fn built_keys_are_canonical_zenoh_keys() {
        let k = keys();
        for key in [
            k.trainer(),
            k.worker(&w()),
            k.workers(),
            k.shards(&w()),
            k.lease(&w()),
            k.batch(&w(), 0),
            k.all_batches(),
            k.worker_batches(&w()),
            k.credit(&w()),
            k.progress(&w()),
            k.eval_jobs(&w()),
            k.eval_results(&w()),
        ] {
            assert_zenoh_key(&key);
        }
    }
}
