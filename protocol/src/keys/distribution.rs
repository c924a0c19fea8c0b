//! Checkpoint distribution and the fleet: `nf/<d>/ckpt/...`, `nf/<d>/fleet/...`.
//!
//! Checkpoint and episode transfer is pull-based (queryables addressed per chunk) so a receiver
//! paces itself and resumes after a disconnect by asking again for the chunks it lacks.

use super::{Family, Keys, parse_index};
use crate::error::Result;
use crate::ids::{CheckpointId, EpisodeId, RobotId};

/// Newest `CheckpointAnnouncement`; published with history so a late joiner gets it.
pub const CKPT_LATEST: Family = Family { template: "ckpt/latest", usage: "advanced pub/sub with history: trainer" };
/// A checkpoint's `CheckpointManifest`, served by any holder.
pub const CKPT_MANIFEST: Family = Family { template: "ckpt/{checkpoint}/manifest", usage: "queryable: holder" };
/// One `Chunk` of a checkpoint's weights, served by any holder.
pub const CKPT_CHUNK: Family = Family { template: "ckpt/{checkpoint}/chunk/{n}", usage: "queryable: holder" };
/// Liveliness token of each robot's agent.
pub const AGENT: Family = Family { template: "fleet/agents/{robot}", usage: "liveliness: agent" };
/// `FleetDesired` for a robot; published with history (the robot must learn it after a reboot).
pub const DESIRED: Family =
    Family { template: "fleet/desired/{robot}", usage: "advanced pub/sub with history: controller → agent" };
/// `FleetStatus` of a robot (version, health).
pub const STATUS: Family = Family { template: "fleet/status/{robot}", usage: "pub/sub: agent → controller" };
/// `EpisodeOffer`s: a robot has an episode to upload.
pub const EPISODE_OFFER: Family =
    Family { template: "fleet/episodes/{robot}/offer", usage: "pub/sub: agent → trainer" };
/// One `EpisodeChunk` of a recorded episode, served by the robot's agent.
pub const EPISODE_CHUNK: Family =
    Family { template: "fleet/episodes/{robot}/{episode}/chunk/{n}", usage: "queryable: agent" };
/// `EpisodeAck`s: the trainer has durably ingested an episode; the agent may delete it.
pub const EPISODE_ACK: Family = Family { template: "fleet/episodes/{robot}/ack", usage: "pub/sub: trainer → agent" };

impl Keys {
    /// `nf/<d>/ckpt/latest`: the newest checkpoint announcement.
    pub fn ckpt_latest(&self) -> String {
        self.fill(&CKPT_LATEST, &[])
    }
    /// Parses [`Keys::ckpt_latest`].
    pub fn parse_ckpt_latest(&self, key: &str) -> Result<()> {
        self.split::<0>(&CKPT_LATEST, key).map(|[]| ())
    }

    /// `nf/<d>/ckpt/<id>/manifest`.
    pub fn ckpt_manifest(&self, id: &CheckpointId) -> String {
        self.fill(&CKPT_MANIFEST, &[id.as_str()])
    }
    /// Parses [`Keys::ckpt_manifest`].
    pub fn parse_ckpt_manifest(&self, key: &str) -> Result<CheckpointId> {
        let [id] = self.split(&CKPT_MANIFEST, key)?;
        CheckpointId::new(id)
    }
    /// `nf/<d>/ckpt/*/manifest`: a holder's queryable for every manifest it has.
    pub fn all_ckpt_manifests(&self) -> String {
        self.wildcard(&CKPT_MANIFEST)
    }

    /// `nf/<d>/ckpt/<id>/chunk/<n>`.
    pub fn ckpt_chunk(&self, id: &CheckpointId, index: u32) -> String {
        self.fill(&CKPT_CHUNK, &[id.as_str(), &index.to_string()])
    }
    /// Parses [`Keys::ckpt_chunk`] into (checkpoint, chunk index).
    pub fn parse_ckpt_chunk(&self, key: &str) -> Result<(CheckpointId, u32)> {
        let [id, n] = self.split(&CKPT_CHUNK, key)?;
        Ok((CheckpointId::new(id)?, parse_index(&CKPT_CHUNK, key, n)?))
    }
    /// `nf/<d>/ckpt/<id>/chunk/*`: the queryable serving one checkpoint's chunks.
    pub fn ckpt_chunks(&self, id: &CheckpointId) -> String {
        self.fill(&CKPT_CHUNK, &[id.as_str()])
    }
    /// `nf/<d>/ckpt/*/chunk/*`: every chunk of every checkpoint.
    pub fn all_ckpt_chunks(&self) -> String {
        self.wildcard(&CKPT_CHUNK)
    }

    /// `nf/<d>/fleet/agents/<robot>`: an agent's liveliness token.
    pub fn agent(&self, robot: &RobotId) -> String {
        self.fill(&AGENT, &[robot.as_str()])
    }
    /// Parses [`Keys::agent`].
    pub fn parse_agent(&self, key: &str) -> Result<RobotId> {
        let [r] = self.split(&AGENT, key)?;
        RobotId::new(r)
    }
    /// `nf/<d>/fleet/agents/*`: every agent's liveliness.
    pub fn agents(&self) -> String {
        self.wildcard(&AGENT)
    }

    /// `nf/<d>/fleet/desired/<robot>`.
    pub fn desired(&self, robot: &RobotId) -> String {
        self.fill(&DESIRED, &[robot.as_str()])
    }
    /// `nf/<d>/fleet/desired/*`: every robot's desired state (the trainer's ACL rule).
    pub fn all_desired(&self) -> String {
        self.wildcard(&DESIRED)
    }
    /// Parses [`Keys::desired`].
    pub fn parse_desired(&self, key: &str) -> Result<RobotId> {
        let [r] = self.split(&DESIRED, key)?;
        RobotId::new(r)
    }

    /// `nf/<d>/fleet/status/<robot>`.
    pub fn status(&self, robot: &RobotId) -> String {
        self.fill(&STATUS, &[robot.as_str()])
    }
    /// Parses [`Keys::status`].
    pub fn parse_status(&self, key: &str) -> Result<RobotId> {
        let [r] = self.split(&STATUS, key)?;
        RobotId::new(r)
    }
    /// `nf/<d>/fleet/status/*`: the controller's subscriber.
    pub fn all_status(&self) -> String {
        self.wildcard(&STATUS)
    }

    /// `nf/<d>/fleet/episodes/<robot>/offer`.
    pub fn episode_offer(&self, robot: &RobotId) -> String {
        self.fill(&EPISODE_OFFER, &[robot.as_str()])
    }
    /// Parses [`Keys::episode_offer`].
    pub fn parse_episode_offer(&self, key: &str) -> Result<RobotId> {
        let [r] = self.split(&EPISODE_OFFER, key)?;
        RobotId::new(r)
    }
    /// `nf/<d>/fleet/episodes/*/offer`: the trainer's subscriber.
    pub fn all_episode_offers(&self) -> String {
        self.wildcard(&EPISODE_OFFER)
    }

    /// `nf/<d>/fleet/episodes/<robot>/<episode>/chunk/<n>`.
    pub fn episode_chunk(&self, robot: &RobotId, episode: &EpisodeId, index: u32) -> String {
        self.fill(&EPISODE_CHUNK, &[robot.as_str(), episode.as_str(), &index.to_string()])
    }
    /// Parses [`Keys::episode_chunk`] into (robot, episode, chunk index).
    pub fn parse_episode_chunk(&self, key: &str) -> Result<(RobotId, EpisodeId, u32)> {
        let [r, e, n] = self.split(&EPISODE_CHUNK, key)?;
        Ok((RobotId::new(r)?, EpisodeId::new(e)?, parse_index(&EPISODE_CHUNK, key, n)?))
    }
    /// `nf/<d>/fleet/episodes/<robot>/*/chunk/*`: the agent's queryable for all its episodes.
    pub fn episode_chunks(&self, robot: &RobotId) -> String {
        self.fill(&EPISODE_CHUNK, &[robot.as_str()])
    }

    /// `nf/<d>/fleet/episodes/<robot>/ack`.
    pub fn episode_ack(&self, robot: &RobotId) -> String {
        self.fill(&EPISODE_ACK, &[robot.as_str()])
    }
    /// Parses [`Keys::episode_ack`].
    pub fn parse_episode_ack(&self, key: &str) -> Result<RobotId> {
        let [r] = self.split(&EPISODE_ACK, key)?;
        RobotId::new(r)
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{assert_zenoh_key, keys};
    use super::*;

    fn ck() -> CheckpointId {
        CheckpointId::from_sha256(&[7; 32])
    }
    fn r() -> RobotId {
        RobotId::new("robot_42").unwrap()
    }
    fn e() -> EpisodeId {
        EpisodeId::new("ep-0001").unwrap()
    }

    #[test]
    fn checkpoint_round_trips() {
        let k = keys();
        assert_eq!(k.ckpt_latest(), "nf/lab-1/ckpt/latest");
        k.parse_ckpt_latest(&k.ckpt_latest()).unwrap();
        assert_eq!(k.parse_ckpt_manifest(&k.ckpt_manifest(&ck())).unwrap(), ck());
        assert_eq!(k.all_ckpt_manifests(), "nf/lab-1/ckpt/*/manifest");
        assert_eq!(k.parse_ckpt_chunk(&k.ckpt_chunk(&ck(), 9)).unwrap(), (ck(), 9));
        assert_eq!(k.ckpt_chunks(&ck()), format!("nf/lab-1/ckpt/{ck}/chunk/*", ck = ck()));
        assert_eq!(k.all_ckpt_chunks(), "nf/lab-1/ckpt/*/chunk/*");
        // `latest` is three segments, a manifest four: they cannot be confused.
        assert!(k.parse_ckpt_manifest(&k.ckpt_latest()).is_err());
    }

    #[test]
    fn fleet_round_trips() {
        let k = keys();
        assert_eq!(k.parse_agent(&k.agent(&r())).unwrap(), r());
        assert_eq!(k.agents(), "nf/lab-1/fleet/agents/*");
        assert_eq!(k.parse_desired(&k.desired(&r())).unwrap(), r());
        assert_eq!(k.all_desired(), "nf/lab-1/fleet/desired/*");
        assert_eq!(k.parse_status(&k.status(&r())).unwrap(), r());
        assert_eq!(k.all_status(), "nf/lab-1/fleet/status/*");
    }

    #[test]
    fn episode_round_trips() {
        let k = keys();
        assert_eq!(k.parse_episode_offer(&k.episode_offer(&r())).unwrap(), r());
        assert_eq!(k.all_episode_offers(), "nf/lab-1/fleet/episodes/*/offer");
        let key = k.episode_chunk(&r(), &e(), 3);
        assert_eq!(key, "nf/lab-1/fleet/episodes/robot_42/ep-0001/chunk/3");
        assert_eq!(k.parse_episode_chunk(&key).unwrap(), (r(), e(), 3));
        assert_eq!(k.episode_chunks(&r()), "nf/lab-1/fleet/episodes/robot_42/*/chunk/*");
        assert_eq!(k.parse_episode_ack(&k.episode_ack(&r())).unwrap(), r());
        assert!(k.parse_episode_ack(&k.episode_offer(&r())).is_err());
    }

    #[test]
    fn built_keys_are_canonical_zenoh_keys() {
        let k = keys();
        for key in [
            k.ckpt_latest(),
            k.ckpt_manifest(&ck()),
            k.ckpt_chunk(&ck(), 0),
            k.ckpt_chunks(&ck()),
            k.agent(&r()),
            k.desired(&r()),
            k.status(&r()),
            k.episode_offer(&r()),
            k.episode_chunk(&r(), &e(), 1),
            k.episode_chunks(&r()),
            k.episode_ack(&r()),
        ] {
            assert_zenoh_key(&key);
        }
    }
}
