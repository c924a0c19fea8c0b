//! What to do with one episode offer: a pure function of the offer, what the index holds and
//! what is in flight, so every case is unit-tested without a network or a disk.

use navifleet_protocol::{EpisodeOffer, RobotId};

use super::config::{IngestConfig, MAX_OFFER_CHUNKS};
use super::index::IngestedEpisode;

/// The ingest's answer to an offer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Decision {
    /// Pull the episode.
    Fetch,
    /// Already stored with this sha256: acknowledge again (the previous ack was lost), fetch
    /// nothing.
    Reack,
    /// Stored with another sha256: keep the stored one, log, do not ack.
    Conflict {
        /// sha256 of the stored file.
        stored: [u8; 32],
    },
    /// Never ingest this offer as it is (logged, counted, not acked).
    Refuse(String),
    /// This episode is being transferred already.
    InFlight,
    /// Every transfer slot is busy; the agent's next offer will find one.
    Defer,
}

/// Decides about `offer`, received on the offer key of `key_robot` (see [`Decision`]).
/// `stored` is the index entry for (robot, episode), `in_flight` whether it is being fetched,
/// `active` the number of transfers running.
pub fn decide(
    key_robot: &RobotId,
    offer: &EpisodeOffer,
    stored: Option<&IngestedEpisode>,
    in_flight: bool,
    active: usize,
    config: &IngestConfig,
) -> Decision {
    if &offer.robot != key_robot {
        return Decision::Refuse(format!("offer names robot {} but came on the key of {key_robot}", offer.robot));
    }
    if let Some(s) = stored {
        return if s.sha256 == offer.sha256 { Decision::Reack } else { Decision::Conflict { stored: s.sha256 } };
    }
    if offer.size == 0 {
        return Decision::Refuse("an empty file is not an episode".into());
    }
    if offer.size > config.max_episode_bytes {
        return Decision::Refuse(format!(
            "{} bytes is over max_episode_bytes {}",
            offer.size, config.max_episode_bytes
        ));
    }
    let chunks = offer.size.div_ceil(u64::from(offer.chunk_size.max(1)));
    if chunks > MAX_OFFER_CHUNKS {
        return Decision::Refuse(format!("{chunks} chunks of {} bytes is over {MAX_OFFER_CHUNKS}", offer.chunk_size));
    }
    if in_flight {
        return Decision::InFlight;
    }
    if active >= config.max_concurrent_episodes {
        return Decision::Defer;
    }
    Decision::Fetch
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use navifleet_protocol::EpisodeId;

    use super::*;

    fn offer(size: u64, sha: u8) -> EpisodeOffer {
        EpisodeOffer {
            robot: RobotId::new("r1").unwrap(),
            episode: EpisodeId::new("r1-1-0").unwrap(),
            sha256: [sha; 32],
            size,
            chunk_size: 1000,
            success: true,
            interventions: 0,
            checkpoint: None,
        }
    }

    fn stored(sha: u8) -> IngestedEpisode {
        IngestedEpisode {
            robot: RobotId::new("r1").unwrap(),
            episode: EpisodeId::new("r1-1-0").unwrap(),
            sha256: [sha; 32],
            path: PathBuf::from("x"),
            size: 10,
            success: true,
            interventions: 0,
            checkpoint: None,
            ingested_at_ms: 0,
        }
    }

    #[test]
    fn every_case() {
        let c = IngestConfig { max_episode_bytes: 10_000, max_concurrent_episodes: 2, ..IngestConfig::default() };
        let r1 = RobotId::new("r1").unwrap();
        let r2 = RobotId::new("r2").unwrap();
        assert_eq!(decide(&r1, &offer(5000, 1), None, false, 0, &c), Decision::Fetch);
        assert!(matches!(decide(&r2, &offer(5000, 1), None, false, 0, &c), Decision::Refuse(_)));
        assert_eq!(decide(&r1, &offer(5000, 1), Some(&stored(1)), false, 0, &c), Decision::Reack);
        assert_eq!(
            decide(&r1, &offer(5000, 1), Some(&stored(2)), false, 0, &c),
            Decision::Conflict { stored: [2; 32] }
        );
        // Stored wins over size limits: a lost ack is re-sent even if the limit shrank.
        assert_eq!(decide(&r1, &offer(50_000, 1), Some(&stored(1)), false, 0, &c), Decision::Reack);
        assert!(
            matches!(decide(&r1, &offer(10_001, 1), None, false, 0, &c), Decision::Refuse(r) if r.contains("max_episode_bytes"))
        );
        assert!(matches!(decide(&r1, &offer(0, 1), None, false, 0, &c), Decision::Refuse(_)));
        let mut tiny = offer(10_000, 1);
        tiny.chunk_size = 1;
        let c_big = IngestConfig { max_episode_bytes: 1 << 40, ..c.clone() };
        tiny.size = MAX_OFFER_CHUNKS + 1;
        assert!(matches!(decide(&r1, &tiny, None, false, 0, &c_big), Decision::Refuse(r) if r.contains("chunks")));
        assert_eq!(decide(&r1, &offer(5000, 1), None, true, 1, &c), Decision::InFlight);
        assert_eq!(decide(&r1, &offer(5000, 1), None, false, 2, &c), Decision::Defer);
    }
}
