//! Shared by the ingest tests: real episode files and a scripted agent that serves them (and
//! can lie or go silent).
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use navifleet_dataset::image_io::{PixelLayout, encode_jpeg};
use navifleet_dataset::{
    ControlSource, EpisodeMeta, EpisodeStep, EpisodeWriter, Odom, Outcome, PolicyOutput, Source, WriterConfig,
};
use navifleet_protocol::{
    CheckpointId, EpisodeAck, EpisodeChunk, EpisodeId, EpisodeOffer, Keys, RobotId, decode, encode,
};
use sha2::{Digest, Sha256};
use zenoh::pubsub::Subscriber;
use zenoh::query::Queryable;

/// The checkpoint the episodes name.
pub fn checkpoint() -> CheckpointId {
    CheckpointId::from_sha256(&[7; 32])
}

/// The bytes of a real fleet episode `id` of `ticks` ticks (success, interventions on 3..5).
pub fn episode_bytes(robot: &RobotId, id: &str, ticks: u64) -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("e.mcap");
    let mut meta = EpisodeMeta::new(id, Source::Fleet, 0.25, 4.0);
    meta.robot_id = Some(robot.to_string());
    meta.checkpoint_id = Some(checkpoint().to_string());
    let mut w = EpisodeWriter::create(&path, meta, WriterConfig::default()).unwrap();
    for i in 0..ticks {
        let pixels: Vec<u8> = (0..16 * 12 * 3).map(|p: u64| (p * 17 + i * 3) as u8).collect();
        let intervention = (3..5).contains(&i);
        w.add_step(&EpisodeStep {
            stamp_ns: 1_000_000_000 + i * 250_000_000,
            jpeg: encode_jpeg(&pixels, 16, 12, PixelLayout::Rgb8, 80).unwrap(),
            odom: Odom { x: i as f64 * 0.1, ..Default::default() },
            cmd: None,
            policy: Some(PolicyOutput {
                checkpoint_id: checkpoint().to_string(),
                waypoints: vec![[0.1, 0.0]; 8],
                latency_ms: 4.0,
                intervention,
                source: if intervention { ControlSource::Operator } else { ControlSource::Policy },
            }),
        })
        .unwrap();
    }
    w.finish(Some(Outcome { success: true, collisions: 0, path_length_m: 2.0 })).unwrap();
    std::fs::read(&path).unwrap()
}

/// sha256 of bytes.
pub fn sha(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

/// How the scripted agent answers chunk queries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// The right bytes.
    Honest,
    /// Chunk `n` with one byte flipped (right length).
    Corrupt(u32),
    /// The file's byte at this offset flipped (ASCII case), wherever it falls.
    FlipCase(u64),
    /// No reply for chunks `>= n` (as if the agent went away mid-transfer).
    SilentFrom(u32),
}

/// A stand-in for a robot's uploader: serves the files it holds, publishes offers, records acks.
pub struct FakeAgent {
    pub session: zenoh::Session,
    pub keys: Keys,
    pub robot: RobotId,
    pub chunk_size: u32,
    files: Arc<Mutex<HashMap<EpisodeId, Vec<u8>>>>,
    mode: Arc<Mutex<Mode>>,
    served: Arc<AtomicU64>,
    acks: Arc<Mutex<Vec<EpisodeAck>>>,
    _queryable: Queryable<()>,
    _acks: Subscriber<()>,
}

impl FakeAgent {
    /// Declares the chunk queryable and the ack subscriber of `robot`.
    pub async fn start(session: &zenoh::Session, keys: &Keys, robot: &RobotId, chunk_size: u32) -> FakeAgent {
        let files: Arc<Mutex<HashMap<EpisodeId, Vec<u8>>>> = Arc::default();
        let mode = Arc::new(Mutex::new(Mode::Honest));
        let served = Arc::new(AtomicU64::new(0));
        let (f, m, s, k) = (files.clone(), mode.clone(), served.clone(), keys.clone());
        let queryable = session
            .declare_queryable(keys.episode_chunks(robot))
            .callback(move |query| {
                let Ok((robot, episode, index)) = k.parse_episode_chunk(query.key_expr().as_str()) else { return };
                let Some(file) = f.lock().unwrap().get(&episode).cloned() else { return };
                let start = index as usize * chunk_size as usize;
                if start >= file.len() {
                    return;
                }
                let mut bytes = file[start..(start + chunk_size as usize).min(file.len())].to_vec();
                match *m.lock().unwrap() {
                    Mode::Honest => {}
                    Mode::Corrupt(n) if n == index => bytes[0] ^= 0x40,
                    Mode::Corrupt(_) => {}
                    Mode::FlipCase(at) => {
                        if let Some(b) = (at as usize).checked_sub(start).and_then(|i| bytes.get_mut(i)) {
                            *b ^= 0x20;
                        }
                    }
                    Mode::SilentFrom(n) if index >= n => return,
                    Mode::SilentFrom(_) => {}
                }
                s.fetch_add(1, Ordering::Relaxed);
                let payload = encode(&EpisodeChunk { robot, episode, index, bytes }).unwrap();
                use zenoh::Wait;
                query.reply(query.key_expr().clone(), payload).wait().unwrap();
            })
            .await
            .unwrap();
        let acks: Arc<Mutex<Vec<EpisodeAck>>> = Arc::default();
        let a = acks.clone();
        let subscriber = session
            .declare_subscriber(keys.episode_ack(robot))
            .callback(move |sample| a.lock().unwrap().push(decode(&sample.payload().to_bytes()).unwrap()))
            .await
            .unwrap();
        FakeAgent {
            session: session.clone(),
            keys: keys.clone(),
            robot: robot.clone(),
            chunk_size,
            files,
            mode,
            served,
            acks,
            _queryable: queryable,
            _acks: subscriber,
        }
    }

    /// Holds `bytes` as episode `id`; returns the offer for it.
    pub fn hold(&self, id: &str, bytes: Vec<u8>) -> EpisodeOffer {
        let episode = EpisodeId::new(id).unwrap();
        let offer = EpisodeOffer {
            robot: self.robot.clone(),
            episode: episode.clone(),
            sha256: sha(&bytes),
            size: bytes.len() as u64,
            chunk_size: self.chunk_size,
            success: true,
            interventions: 1,
            checkpoint: Some(checkpoint()),
        };
        self.files.lock().unwrap().insert(episode, bytes);
        offer
    }

    /// Publishes `offer` on this robot's offer key.
    pub async fn offer(&self, offer: &EpisodeOffer) {
        self.session.put(self.keys.episode_offer(&self.robot), encode(offer).unwrap()).await.unwrap();
    }

    /// Sets how chunk queries are answered.
    pub fn set_mode(&self, mode: Mode) {
        *self.mode.lock().unwrap() = mode;
    }

    /// Chunk replies sent.
    pub fn served(&self) -> u64 {
        self.served.load(Ordering::Relaxed)
    }

    /// Acks received so far.
    pub fn acks(&self) -> Vec<EpisodeAck> {
        self.acks.lock().unwrap().clone()
    }
}

/// Polls `cond` every 10 ms until it holds; panics after `limit` naming `what`.
pub async fn wait_until(limit: Duration, what: &str, mut cond: impl FnMut() -> bool) {
    let start = tokio::time::Instant::now();
    while !cond() {
        assert!(start.elapsed() < limit, "timed out after {limit:?} waiting for: {what}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// Offers `offer` every 100 ms, as an agent re-offers, until `cond` holds (a first offer can
/// precede the subscriber's declaration reaching the agent's session); panics after `limit`.
pub async fn offer_until(
    fake: &FakeAgent,
    offer: &EpisodeOffer,
    limit: Duration,
    what: &str,
    mut cond: impl FnMut() -> bool,
) {
    let start = tokio::time::Instant::now();
    while !cond() {
        assert!(start.elapsed() < limit, "timed out after {limit:?} waiting for: {what}");
        fake.offer(offer).await;
        for _ in 0..10 {
            if cond() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }
}

/// Names of the files under `dir` (recursively, relative), sorted.
pub fn files(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    fn walk(base: &Path, dir: &Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(base, &p, out);
            } else {
                out.push(p.strip_prefix(base).unwrap().to_string_lossy().into_owned());
            }
        }
    }
    walk(dir, dir, &mut out);
    out.sort();
    out
}

/// Logs to the test output (`RUST_LOG=debug`).
pub fn init_logs() {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_test_writer()
        .try_init();
}
