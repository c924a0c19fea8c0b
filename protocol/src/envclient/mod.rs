//! The client side of the environment protocol ([`crate::messages::environment`],
//! docs/environment-protocol.md): [`EnvClient`] resets an environment server for a task and
//! steps it, one blocking request/reply per call. It is the one client both users share: the
//! agent's `[environment] kind = "zenoh"` (called from its control thread) and the evaluation
//! worker's `--eval-environment zenoh` episodes (called from a blocking task).
//!
//! Every request is a Zenoh query through a querier (Control QoS, no consolidation, the
//! request's timeout) that takes the first reply. No reply within the timeout is retried, up to
//! `attempts` queries with a backoff of `retry_backoff_ms × attempt`; this is safe because the
//! episode nonce and the step number make a repeated request an idempotent one at the server.
//! A refusal, an undecodable reply (another protocol version included) or a reply that does not
//! answer the request is an error at once. Every reply is bounded before it is used: its
//! envelope by its kind's size class, its images by `max_image_pixels`, its map by
//! `max_map_nodes`, and its invariants by the message's validation. Every failure is logged
//! with the key it concerns.

mod error;

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use zenoh::Wait;
use zenoh::query::{ConsolidationMode, Querier};

pub use error::EnvError;

use crate::envelope::{decode, encode, peek_kind};
use crate::ids::EnvId;
use crate::keys::Keys;
use crate::kind::{Kind, Message};
use crate::messages::environment::{
    EnvAct, EnvAction, EnvImage, EnvRefusal, EnvReset, EnvStarted, EnvStep, EnvTask, MAX_ENV_IMAGE_SIDE,
    MAX_ENV_MAP_NODES,
};
use crate::traffic::TrafficClass;

/// `Result` with [`EnvError`].
pub type EnvResult<T> = std::result::Result<T, EnvError>;

/// How often [`EnvClient::wait_for_server`] looks for the server's queryable.
const MATCH_POLL: Duration = Duration::from_millis(20);

/// Which environment server to use and how patiently.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvClientConfig {
    /// The server's environment id: its keys are `nf/<deployment>/env/<env>/{reset,act}`.
    pub env: String,
    /// How long one reset query waits for its reply, ms (a simulator may build a world).
    pub reset_timeout_ms: u64,
    /// How long one act query waits for its reply, ms.
    pub act_timeout_ms: u64,
    /// Queries per request before it fails with no reply.
    pub attempts: u32,
    /// Wait before retry n is `n × retry_backoff_ms`.
    pub retry_backoff_ms: u64,
    /// Largest image (camera frame or map node) accepted, pixels.
    pub max_image_pixels: u64,
    /// Largest topological map accepted, nodes.
    pub max_map_nodes: usize,
}

impl Default for EnvClientConfig {
    fn default() -> Self {
        Self {
            env: "sim-1".into(),
            reset_timeout_ms: 30_000,
            act_timeout_ms: 5_000,
            attempts: 3,
            retry_backoff_ms: 200,
            max_image_pixels: 1 << 22,
            max_map_nodes: 512,
        }
    }
}

impl EnvClientConfig {
    /// Names the first bad field.
    pub fn validate(&self) -> EnvResult<()> {
        let bad = |field: &str, reason: String| Err(EnvError::Config { field: field.into(), reason });
        if let Err(e) = EnvId::new(self.env.as_str()) {
            return bad("env", e.to_string());
        }
        for (field, ms) in [("reset_timeout_ms", self.reset_timeout_ms), ("act_timeout_ms", self.act_timeout_ms)] {
            if !(1..=600_000).contains(&ms) {
                return bad(field, format!("is {ms}, must be 1..=600000"));
            }
        }
        if !(1..=100).contains(&self.attempts) {
            return bad("attempts", format!("is {}, must be 1..=100", self.attempts));
        }
        if self.retry_backoff_ms > 60_000 {
            return bad("retry_backoff_ms", format!("is {}, must be at most 60000", self.retry_backoff_ms));
        }
        let most = u64::from(MAX_ENV_IMAGE_SIDE) * u64::from(MAX_ENV_IMAGE_SIDE);
        if !(1..=most).contains(&self.max_image_pixels) {
            return bad("max_image_pixels", format!("is {}, must be 1..={most}", self.max_image_pixels));
        }
        if !(1..=MAX_ENV_MAP_NODES).contains(&self.max_map_nodes) {
            return bad("max_map_nodes", format!("is {}, must be 1..={MAX_ENV_MAP_NODES}", self.max_map_nodes));
        }
        Ok(())
    }

    /// The environment id (after [`validate`](Self::validate)).
    pub fn env_id(&self) -> EnvResult<EnvId> {
        EnvId::new(self.env.as_str()).map_err(|e| EnvError::Config { field: "env".into(), reason: e.to_string() })
    }
}

/// The running episode, as the client numbers it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Running {
    episode: u64,
    /// The last step sent.
    step: u32,
}

/// A blocking client of one environment server (see the module docs). One episode at a time.
pub struct EnvClient {
    env: EnvId,
    cfg: EnvClientConfig,
    reset: Querier<'static>,
    act: Querier<'static>,
    reset_key: String,
    act_key: String,
    running: Option<Running>,
}

impl std::fmt::Debug for EnvClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EnvClient").field("env", &self.env).field("running", &self.running).finish_non_exhaustive()
    }
}

impl EnvClient {
    /// A client of the server `cfg.env` in `keys`' deployment over `session`. Declares its two
    /// queriers; sends nothing.
    pub fn new(session: &zenoh::Session, keys: &Keys, cfg: &EnvClientConfig) -> EnvResult<Self> {
        cfg.validate()?;
        let env = cfg.env_id()?;
        let (reset_key, act_key) = (keys.env_reset(&env), keys.env_act(&env));
        let querier = |key: &str, timeout_ms: u64| {
            TrafficClass::Control
                .apply(session.declare_querier(key.to_owned()))
                .consolidation(ConsolidationMode::None)
                .timeout(Duration::from_millis(timeout_ms))
                .wait()
                .map_err(|e| crate::Error::zenoh(format!("declare querier {key}"), e))
        };
        let reset = querier(&reset_key, cfg.reset_timeout_ms)?;
        let act = querier(&act_key, cfg.act_timeout_ms)?;
        Ok(Self { env, cfg: cfg.clone(), reset, act, reset_key, act_key, running: None })
    }

    /// The server's environment id.
    pub fn env(&self) -> &EnvId {
        &self.env
    }

    /// The settings.
    pub fn config(&self) -> &EnvClientConfig {
        &self.cfg
    }

    /// Whether a server's reset queryable is visible now (does not wait).
    pub fn server_visible(&self) -> EnvResult<bool> {
        let status =
            self.reset.matching_status().wait().map_err(|e| crate::Error::zenoh("querier matching status", e))?;
        Ok(status.matching())
    }

    /// Waits up to `limit` for a server's reset queryable to be visible (a fresh session learns
    /// declarations in the background); whether one is.
    pub fn wait_for_server(&self, limit: Duration) -> EnvResult<bool> {
        let until = Instant::now() + limit;
        loop {
            if self.server_visible()? {
                return Ok(true);
            }
            if Instant::now() >= until {
                return Ok(false);
            }
            std::thread::sleep(MATCH_POLL);
        }
    }

    /// Starts an episode of `task` (a fresh episode nonce) and returns the server's
    /// [`EnvStarted`], checked against the request and the client's limits.
    pub fn reset(&mut self, task: EnvTask) -> EnvResult<EnvStarted> {
        self.running = None;
        let episode = new_nonce();
        let request = EnvReset { episode, task };
        let limits = (self.cfg.max_image_pixels, self.cfg.max_map_nodes);
        let timeout = Duration::from_millis(self.cfg.reset_timeout_ms);
        let started: EnvStarted =
            request_reply(&self.reset, &self.reset_key, &self.cfg, timeout, &encode(&request)?, |s: &EnvStarted| {
                check_started(s, episode, limits)
            })?;
        self.running = Some(Running { episode, step: 0 });
        Ok(started)
    }

    /// One control period of the running episode: `action` → the server's [`EnvStep`]. After a
    /// step that says `done`, the episode is over and `act` fails until the next `reset`.
    pub fn act(&mut self, action: EnvAction) -> EnvResult<EnvStep> {
        let Some(running) = self.running else {
            return Err(EnvError::NoEpisode { env: self.env.to_string() });
        };
        let step = running.step.checked_add(1).ok_or_else(|| EnvError::BadReply {
            key: self.act_key.clone(),
            reason: "the episode ran out of step numbers".into(),
        })?;
        let request = EnvAct { episode: running.episode, step, action };
        let max_pixels = self.cfg.max_image_pixels;
        let timeout = Duration::from_millis(self.cfg.act_timeout_ms);
        let reply: EnvStep =
            request_reply(&self.act, &self.act_key, &self.cfg, timeout, &encode(&request)?, |s: &EnvStep| {
                if (s.episode, s.step) != (running.episode, step) {
                    return Err(format!(
                        "answers episode {} step {}, the request was episode {} step {step}",
                        s.episode, s.step, running.episode
                    ));
                }
                check_pixels("observation.image", &s.observation.image, max_pixels)
            })?;
        self.running = if reply.done.is_some() { None } else { Some(Running { episode: running.episode, step }) };
        Ok(reply)
    }

    /// The running episode's nonce, if one is running.
    pub fn episode(&self) -> Option<u64> {
        self.running.map(|r| r.episode)
    }
}

/// A random non-zero episode nonce (the clock, should the OS have no randomness to give).
fn new_nonce() -> u64 {
    let n = getrandom::u64().unwrap_or_else(|_| {
        let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
        t.as_nanos() as u64
    });
    n.max(1)
}

fn check_pixels(field: &str, image: &EnvImage, max: u64) -> Result<(), String> {
    let pixels = u64::from(image.width) * u64::from(image.height);
    if pixels > max {
        return Err(format!("{field} is {}x{} = {pixels} pixels, over the limit of {max}", image.width, image.height));
    }
    Ok(())
}

fn check_started(s: &EnvStarted, episode: u64, (max_pixels, max_nodes): (u64, usize)) -> Result<(), String> {
    if s.episode != episode {
        return Err(format!("answers episode {}, the reset was for episode {episode}", s.episode));
    }
    if s.map.len() > max_nodes {
        return Err(format!("the map has {} nodes, over the limit of {max_nodes}", s.map.len()));
    }
    if let Some(node) = s.map.first() {
        check_pixels("map images", &node.image, max_pixels)?;
    }
    check_pixels("observation.image", &s.observation.image, max_pixels)
}

/// Sends `payload` through `querier` (whose queries time out after `timeout`) until a reply
/// comes, at most `cfg.attempts` queries, and decodes it as `T` (or an [`EnvRefusal`]), checked
/// by `check`.
fn request_reply<T: Message>(
    querier: &Querier<'static>,
    key: &str,
    cfg: &EnvClientConfig,
    timeout: Duration,
    payload: &[u8],
    check: impl Fn(&T) -> Result<(), String>,
) -> EnvResult<T> {
    let started = Instant::now();
    for attempt in 1..=cfg.attempts {
        if attempt > 1 {
            std::thread::sleep(Duration::from_millis(cfg.retry_backoff_ms.saturating_mul(u64::from(attempt - 1))));
        }
        let replies = querier
            .get()
            .payload(payload.to_vec())
            .wait()
            .map_err(|e| crate::Error::zenoh(format!("query {key}"), e))?;
        // The querier's timeout ends the query; the margin only covers its bookkeeping.
        let reply = match replies.recv_timeout(timeout + Duration::from_millis(500)) {
            Ok(Some(reply)) => reply,
            Ok(None) | Err(_) => {
                tracing::warn!(key, attempt, attempts = cfg.attempts, "no reply from the environment server");
                continue;
            }
        };
        let bytes = match reply.result() {
            Ok(sample) => sample.payload().to_bytes().into_owned(),
            Err(err) => {
                let reason = format!("error reply: {}", String::from_utf8_lossy(&err.payload().to_bytes()));
                tracing::warn!(key, %reason, "bad reply from the environment server");
                return Err(EnvError::BadReply { key: key.to_owned(), reason });
            }
        };
        return decode_reply(key, &bytes, &check);
    }
    Err(EnvError::NoReply {
        key: key.to_owned(),
        attempts: cfg.attempts,
        waited_ms: u64::try_from(started.elapsed().as_millis()).unwrap_or(u64::MAX),
    })
}

/// A reply's bytes → `T`, or the refusal / decoding error they carry.
fn decode_reply<T: Message>(key: &str, bytes: &[u8], check: &impl Fn(&T) -> Result<(), String>) -> EnvResult<T> {
    let undecodable = |source: crate::Error| {
        tracing::warn!(key, error = %source, "undecodable reply from the environment server");
        EnvError::Undecodable { key: key.to_owned(), source }
    };
    if peek_kind(bytes).map_err(undecodable)? == Kind::EnvRefusal {
        let r: EnvRefusal = decode(bytes).map_err(undecodable)?;
        tracing::warn!(key, kind = ?r.kind, message = %r.message, "the environment server refused");
        return Err(EnvError::Refused { key: key.to_owned(), kind: r.kind, message: r.message });
    }
    let reply: T = decode(bytes).map_err(undecodable)?;
    check(&reply).map_err(|reason| {
        tracing::warn!(key, %reason, "bad reply from the environment server");
        EnvError::BadReply { key: key.to_owned(), reason }
    })?;
    Ok(reply)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_defaults_validate_and_bad_fields_are_named() {
        EnvClientConfig::default().validate().unwrap();
        type Change = fn(&mut EnvClientConfig);
        let cases: [(Change, &str); 6] = [
            (|c| c.env = "a/b".into(), "env"),
            (|c| c.act_timeout_ms = 0, "act_timeout_ms"),
            (|c| c.reset_timeout_ms = 700_000, "reset_timeout_ms"),
            (|c| c.attempts = 0, "attempts"),
            (|c| c.max_image_pixels = 0, "max_image_pixels"),
            (|c| c.max_map_nodes = MAX_ENV_MAP_NODES + 1, "max_map_nodes"),
        ];
        for (change, field) in cases {
            let mut c = EnvClientConfig::default();
            change(&mut c);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
        assert!(toml::from_str::<EnvClientConfig>("timeout_ms = 3").is_err());
    }

    #[test]
    fn replies_are_decoded_refused_or_rejected() {
        let ok = |_: &EnvStarted| Ok(());
        let s = crate::messages::environment::tests::started();
        assert_eq!(decode_reply::<EnvStarted>("k", &encode(&s).unwrap(), &ok).unwrap(), s);
        let refusal =
            EnvRefusal { episode: 9, kind: crate::messages::EnvErrorKind::BadTask, message: "no such world".into() };
        let e = decode_reply::<EnvStarted>("k", &encode(&refusal).unwrap(), &ok).unwrap_err();
        assert!(matches!(&e, EnvError::Refused { message, .. } if message == "no such world"), "{e}");
        let mut newer = encode(&s).unwrap();
        newer[2] = 2;
        let e = decode_reply::<EnvStarted>("k", &newer, &ok).unwrap_err().to_string();
        assert!(e.contains("protocol v2") && e.contains("upgrade this node"), "{e}");
        let e = decode_reply::<EnvStarted>("k", b"garbage", &ok).unwrap_err();
        assert!(matches!(e, EnvError::Undecodable { .. }));
        let small = |s: &EnvStarted| check_started(s, 9, (11, 512));
        let e = decode_reply::<EnvStarted>("k", &encode(&s).unwrap(), &small).unwrap_err().to_string();
        assert!(e.contains("over the limit of 11"), "{e}");
        let other = |s: &EnvStarted| check_started(s, 10, (1 << 20, 512));
        assert!(decode_reply::<EnvStarted>("k", &encode(&s).unwrap(), &other).is_err());
        let two = |s: &EnvStarted| check_started(s, 9, (1 << 20, 2));
        assert!(
            decode_reply::<EnvStarted>("k", &encode(&s).unwrap(), &two).unwrap_err().to_string().contains("3 nodes")
        );
    }
}
