//! The checkpoint transfer module: key files, the on-disk store (atomicity, retention, bounds),
//! and serving/fetching over real Zenoh sessions on loopback (corrupt chunks, untrusted
//! manifests, a cut transfer that resumes, a stalled one that hits its deadline, and the
//! `ckpt/latest` history for late subscribers).

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic on failure

use std::collections::{HashMap, HashSet};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use navifleet_protocol::testkit::{self, Loopback};
use navifleet_protocol::transfer::{chunk_hashes, store::PARTIAL_DIR};
use navifleet_protocol::*;
use rand::{RngCore, SeedableRng};
use zenoh::Wait;
use zenoh::query::{Query, Queryable};

// ---------------------------------------------------------------------------------------------
// helpers

/// A directory removed on drop (no tempfile dependency).
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        static N: AtomicU64 = AtomicU64::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        let path = std::env::temp_dir().join(format!("nf-transfer-{}-{n}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&path);
        std::fs::create_dir_all(&path).unwrap();
        Self(path)
    }
    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn keys() -> Keys {
    Keys::new(Deployment::new("transfer-test").unwrap())
}

fn blob(len: usize, seed: u64) -> Vec<u8> {
    let mut out = vec![0u8; len];
    rand_chacha::ChaCha8Rng::seed_from_u64(seed).fill_bytes(&mut out);
    out
}

fn draft(step: u64) -> ManifestDraft {
    ManifestDraft {
        parent: None,
        model_config_json: r#"{"layers":2}"#.into(),
        action_stats: WireActionStats { min: [-1.0, -2.0], max: [1.0, 2.0] },
        prior: WirePrior::Rule,
        step,
        epoch: step / 10,
        loader_cursor: vec![1, 2, 3],
        eval: None,
        created_at_ms: 1_700_000_000_000 + step,
    }
}

fn key(seed: u8) -> TrainerKey {
    TrainerKey::from_seed(&[seed; 32])
}

fn trust(k: &TrainerKey) -> TrustedKeys {
    TrustedKeys::new().with(k.public())
}

fn fast_config() -> FetchConfig {
    FetchConfig {
        query_timeout: Duration::from_millis(500),
        attempts: 2,
        in_flight: 4,
        deadline: Duration::from_secs(8),
        retry_backoff: Duration::from_millis(20),
    }
}

fn read_blob(store: &CheckpointStore, id: &CheckpointId) -> Vec<u8> {
    std::fs::read(store.blob_path(id).unwrap()).unwrap()
}

/// Waits until a manifest query for `id` gets a reply (queryable declarations propagate
/// asynchronously).
async fn wait_served(session: &zenoh::Session, keys: &Keys, id: &CheckpointId) {
    ztimeout!(async {
        loop {
            let replies = session.get(keys.ckpt_manifest(id)).timeout(Duration::from_millis(300)).await.unwrap();
            if let Ok(reply) = replies.recv_async().await
                && reply.result().is_ok()
            {
                return;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    });
}

async fn wait_for(what: &str, mut cond: impl FnMut() -> bool) {
    testkit::within(Duration::from_secs(5), what, async {
        while !cond() {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await
}

/// What the hand-written test server does with a chunk query.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Act {
    Serve,
    /// Serve with one byte flipped.
    Flip,
    /// Drop the query unanswered.
    Ignore,
    /// Keep the query open and never answer.
    Hold,
}

/// A queryable pair written against `Keys` directly (not `CheckpointServer`), so the tests can
/// misbehave on purpose. `policy(index, nth request for that index)`.
struct TestServer {
    requests: Arc<Mutex<HashMap<u32, u64>>>,
    /// Priorities of the queries received (manifest and chunk).
    priorities: Arc<Mutex<HashSet<(bool, u8)>>>,
    _manifest: Queryable<()>,
    _chunks: Queryable<()>,
}

impl TestServer {
    async fn start(
        session: &zenoh::Session,
        source: Arc<CheckpointStore>,
        manifest_bytes: Vec<u8>,
        policy: impl Fn(u32, u64) -> Act + Send + Sync + 'static,
    ) -> Self {
        let keys = keys();
        let k = keys.clone();
        let priorities = Arc::new(Mutex::new(HashSet::new()));
        let seen = priorities.clone();
        let manifest = session
            .declare_queryable(keys.all_ckpt_manifests())
            .callback(move |q: Query| {
                k.parse_ckpt_manifest(q.key_expr().as_str()).unwrap();
                seen.lock().unwrap().insert((false, q.priority() as u8));
                q.reply(q.key_expr().clone(), manifest_bytes.clone()).wait().unwrap();
            })
            .await
            .unwrap();
        let requests = Arc::new(Mutex::new(HashMap::new()));
        let held = Arc::new(Mutex::new(Vec::new()));
        let (k, counts, seen) = (keys.clone(), requests.clone(), priorities.clone());
        let chunks = session
            .declare_queryable(keys.all_ckpt_chunks())
            .callback(move |q: Query| {
                let (id, index) = k.parse_ckpt_chunk(q.key_expr().as_str()).unwrap();
                seen.lock().unwrap().insert((true, q.priority() as u8));
                let nth = {
                    let mut counts = counts.lock().unwrap();
                    let n = counts.entry(index).or_insert(0);
                    *n += 1;
                    *n
                };
                let act = policy(index, nth);
                if act == Act::Ignore || !source.contains(&id) {
                    return;
                }
                if act == Act::Hold {
                    held.lock().unwrap().push(q);
                    return;
                }
                let mut bytes = source.read_chunk(&id, index).unwrap();
                if act == Act::Flip {
                    bytes[7] ^= 0x40;
                }
                let chunk = encode(&Chunk { checkpoint: id, index, bytes }).unwrap();
                TrafficClass::Bulk.apply(q.reply(q.key_expr().clone(), chunk)).wait().unwrap();
            })
            .await
            .unwrap();
        Self { requests, priorities, _manifest: manifest, _chunks: chunks }
    }

    fn total_requests(&self) -> u64 {
        self.requests.lock().unwrap().values().sum()
    }

    fn requests_for(&self, index: u32) -> u64 {
        self.requests.lock().unwrap().get(&index).copied().unwrap_or(0)
    }
}

/// A source store holding one published blob.
fn source_with(
    dir: &TempDir,
    len: usize,
    chunk: u32,
    k: &TrainerKey,
) -> (Arc<CheckpointStore>, CheckpointManifest, Vec<u8>) {
    let store = CheckpointStore::open(dir.path().join("source")).unwrap();
    let data = blob(len, len as u64);
    let manifest = store.publish(&data, draft(1), chunk, k).unwrap();
    (Arc::new(store), manifest, data)
}

// ---------------------------------------------------------------------------------------------
// signing

#[test]
fn key_files_round_trip_and_refuse_overwrite() {
    let dir = TempDir::new("keys");
    let secret = dir.path().join("trainer.key");
    let k = TrainerKey::generate().unwrap();
    k.save(&secret).unwrap();
    assert_eq!(std::fs::metadata(&secret).unwrap().permissions().mode() & 0o777, 0o600);
    let text = std::fs::read_to_string(&secret).unwrap();
    assert!(text.starts_with("navifleet-trainer-secret-key v1\n"), "{text}");

    let loaded = TrainerKey::load(&secret).unwrap();
    assert_eq!(loaded.public(), k.public());
    assert_ne!(TrainerKey::generate().unwrap().public(), k.public(), "generate draws fresh randomness");

    // Refuses to overwrite, and leaves the original intact.
    let other = TrainerKey::generate().unwrap();
    assert!(matches!(other.save(&secret), Err(TransferError::KeyFileExists { .. })));
    assert_eq!(TrainerKey::load(&secret).unwrap().public(), k.public());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "no temporary file left behind");

    // Public key: file, Display/FromStr, bare hex file.
    let public = dir.path().join("trainer.pub");
    k.public().save(&public).unwrap();
    assert_eq!(PublicKey::load(&public).unwrap(), k.public());
    assert!(matches!(k.public().save(&public), Err(TransferError::KeyFileExists { .. })));
    let hex: String = k.public().to_string();
    assert_eq!(hex.len(), 64);
    assert_eq!(hex.parse::<PublicKey>().unwrap(), k.public());
    let bare = dir.path().join("bare.pub");
    std::fs::write(&bare, format!("{hex}\n")).unwrap();
    let trusted = TrustedKeys::load([&bare], Vec::<String>::new()).unwrap();
    assert!(trusted.contains(&k.public()) && trusted.len() == 1);
    let other_hex = other.public().to_string();
    let trusted = TrustedKeys::load([&public], [other_hex.as_str()]).unwrap();
    assert!(trusted.contains(&k.public()) && trusted.contains(&other.public()) && trusted.len() == 2);

    // Malformed files are typed errors.
    for (name, content) in [
        ("short", format!("navifleet-trainer-secret-key v1\n{}\n", &hex[..62])),
        ("header", format!("navifleet-trainer-public-key v1\n{hex}\n")),
        ("noheader", format!("{hex}\n")),
        ("extra", format!("navifleet-trainer-secret-key v1\n{hex}\n{hex}\n")),
        ("nothex", format!("navifleet-trainer-secret-key v1\n{}\n", "zz".repeat(32))),
        ("empty", String::new()),
    ] {
        let path = dir.path().join(name);
        std::fs::write(&path, content).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert!(matches!(TrainerKey::load(&path), Err(TransferError::KeyFile { .. })), "{name}");
    }
    assert!(matches!("12".parse::<PublicKey>(), Err(TransferError::InvalidPublicKey { .. })));
    // A group-readable secret still loads (with a warning).
    std::fs::set_permissions(&secret, std::fs::Permissions::from_mode(0o644)).unwrap();
    assert_eq!(TrainerKey::load(&secret).unwrap().public(), k.public());
}

#[test]
fn signatures_bind_signer_and_content() {
    let dir = TempDir::new("sig");
    let (_store, manifest, _) = source_with(&dir, 5000, 1024, &key(1));
    assert_eq!(manifest.content.signer, key(1).public().to_bytes());
    trust(&key(1)).verify(&manifest).unwrap();
    assert!(matches!(trust(&key(2)).verify(&manifest), Err(TransferError::UnknownSigner { .. })));
    assert!(matches!(TrustedKeys::new().verify(&manifest), Err(TransferError::UnknownSigner { .. })));

    let mut tampered = manifest.clone();
    tampered.content.step += 1;
    assert!(matches!(trust(&key(1)).verify(&tampered), Err(TransferError::BadSignature { .. })));
    let mut tampered = manifest.clone();
    tampered.signature[0] ^= 1;
    assert!(matches!(trust(&key(1)).verify(&tampered), Err(TransferError::BadSignature { .. })));
    // Claiming another trusted signer does not help either.
    let mut claimed = manifest.clone();
    claimed.content.signer = key(2).public().to_bytes();
    let both = trust(&key(1)).with(key(2).public());
    assert!(matches!(both.verify(&claimed), Err(TransferError::BadSignature { .. })));
}

// ---------------------------------------------------------------------------------------------
// store

#[test]
fn store_publish_is_idempotent_and_chunks_are_bounded() {
    let dir = TempDir::new("store");
    let store = CheckpointStore::open(dir.path()).unwrap();
    let k = key(1);
    let data = blob(10_000, 1);
    let m = store.publish(&data, draft(3), 4096, &k).unwrap();
    let c = &m.content;
    assert_eq!(c.id.as_str(), hex_sha256(&data));
    assert_eq!((c.chunk_size, c.total_size, c.chunk_count()), (4096, 10_000, 3));
    assert_eq!(c.chunk_sha256, chunk_hashes(&data, 4096));
    assert_eq!(c.format_version, CHECKPOINT_FORMAT_VERSION);
    assert!(dir.path().join(c.id.as_str()).join("manifest.bin").is_file());
    assert!(dir.path().join(c.id.as_str()).join("blob").is_file());

    // Idempotent: same blob, other draft → the stored manifest, unchanged; still one entry.
    let again = store.publish(&data, draft(99), 4096, &k).unwrap();
    assert_eq!(again, m);
    assert_eq!(store.list().unwrap(), vec![m.clone()]);
    assert_eq!(store.manifest(&c.id).unwrap(), m);

    // Chunks: exact ranges, last one short, index checked.
    let chunks: Vec<Vec<u8>> = (0..3).map(|i| store.read_chunk(&c.id, i).unwrap()).collect();
    assert_eq!(chunks[2].len(), 10_000 - 8192);
    assert_eq!(chunks.concat(), data);
    assert!(matches!(store.read_chunk(&c.id, 3), Err(TransferError::ChunkOutOfRange { index: 3, chunks: 3, .. })));
    let unknown = CheckpointId::from_sha256(&[9; 32]);
    assert!(matches!(store.read_chunk(&unknown, 0), Err(TransferError::NotFound { .. })));
    assert!(matches!(store.manifest(&unknown), Err(TransferError::NotFound { .. })));
    store.verify_blob(&c.id).unwrap();

    // Bad chunk sizes are refused.
    assert!(store.publish(&data, draft(1), 0, &k).is_err());
    assert!(store.publish(&data, draft(1), MAX_CHUNK_SIZE + 1, &k).is_err());

    // Bit rot on disk: the store refuses to hand out the bad chunk, the others still serve.
    let path = store.blob_path(&c.id).unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[5000] ^= 1;
    std::fs::write(&path, &bytes).unwrap();
    assert!(matches!(store.read_chunk(&c.id, 1), Err(TransferError::BlobMismatch { .. })));
    assert_eq!(store.read_chunk(&c.id, 0).unwrap(), chunks[0]);
    assert!(matches!(store.verify_blob(&c.id), Err(TransferError::BlobMismatch { .. })));

    // remove is atomic and reports whether it removed anything.
    assert!(store.remove(&c.id).unwrap());
    assert!(!store.remove(&c.id).unwrap());
    assert!(store.list().unwrap().is_empty());
}

fn hex_sha256(data: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(data))
}

#[test]
fn a_command_line_spec_resolves_to_a_verified_blob() {
    let dir = TempDir::new("resolve");
    let store = CheckpointStore::open(dir.path()).unwrap();
    assert!(matches!(store.read_verified("latest"), Err(TransferError::EmptyStore { .. })));
    let (a, b) = (blob(5_000, 1), blob(5_000, 2));
    let ma = store.publish(&a, draft(1), 4096, &key(1)).unwrap();
    let mb = store.publish(&b, draft(2), 4096, &key(1)).unwrap();
    let (m, bytes) = store.read_verified("latest").unwrap();
    assert_eq!((m.content.id.clone(), bytes), (mb.content.id.clone(), b));
    assert_eq!(store.read_verified(ma.content.id.as_str()).unwrap().1, a);
    assert!(store.read_verified("not-an-id").is_err());
    // A blob changed on disk is refused, not read.
    std::fs::write(dir.path().join(ma.content.id.as_str()).join("blob"), blob(5_000, 3)).unwrap();
    assert!(matches!(store.read_verified(ma.content.id.as_str()), Err(TransferError::BlobMismatch { .. })));
}

#[test]
fn update_manifest_resigns_under_the_same_id() {
    let dir = TempDir::new("update");
    let store = CheckpointStore::open(dir.path()).unwrap();
    let k = key(1);
    let m = store.publish(&blob(3000, 2), draft(5), 1000, &k).unwrap();
    let id = m.content.id.clone();
    let eval = EvalSummary {
        episodes: 20,
        success_rate: 0.75,
        collisions_per_episode: 0.1,
        mean_path_length_m: 12.0,
        mean_time_s: 30.0,
    };
    let mut content = m.content.clone();
    content.eval = Some(eval.clone());
    let updated = store.update_manifest(&id, content.clone(), &k).unwrap();
    assert_eq!(store.manifest(&id).unwrap(), updated);
    assert_eq!(updated.content.eval, Some(eval));
    assert_ne!(updated.signature, m.signature);
    trust(&k).verify(&updated).unwrap();
    assert_eq!(store.list().unwrap().len(), 1);

    let mut bad = content.clone();
    bad.chunk_size = 500;
    assert!(matches!(
        store.update_manifest(&id, bad, &k),
        Err(TransferError::ImmutableField { field: "chunk_size", .. })
    ));
    let mut bad = content.clone();
    bad.id = CheckpointId::from_sha256(&[1; 32]);
    assert!(matches!(store.update_manifest(&id, bad, &k), Err(TransferError::IdMismatch { .. })));
    assert_eq!(store.manifest(&id).unwrap(), updated, "a refused update changes nothing");
}

#[test]
fn prune_keeps_the_newest_and_the_pinned() {
    let dir = TempDir::new("prune");
    let store = CheckpointStore::open(dir.path()).unwrap();
    let k = key(1);
    // Published out of order: retention follows the step, not the publication order.
    let ids: HashMap<u64, CheckpointId> = [4u64, 1, 5, 2, 3]
        .into_iter()
        .map(|step| (step, store.publish(&blob(100, step), draft(step), 64, &k).unwrap().content.id))
        .collect();
    let steps = |s: &CheckpointStore| s.list().unwrap().iter().map(|m| m.content.step).collect::<Vec<_>>();
    assert_eq!(steps(&store), vec![1, 2, 3, 4, 5]);

    let pinned = HashSet::from([ids[&1].clone()]);
    let removed = store.prune(2, &pinned).unwrap();
    assert_eq!(removed, vec![ids[&2].clone(), ids[&3].clone()]);
    assert_eq!(steps(&store), vec![1, 4, 5]);
    assert!(store.prune(2, &pinned).unwrap().is_empty());
    assert_eq!(store.prune(0, &HashSet::new()).unwrap().len(), 3);
    assert!(store.list().unwrap().is_empty());
}

#[test]
fn torn_writes_never_become_visible() {
    let dir = TempDir::new("torn");
    let root = dir.path().join("store");
    let k = key(1);
    let good = {
        let store = CheckpointStore::open(&root).unwrap();
        store.publish(&blob(5000, 10), draft(1), 1024, &k).unwrap()
    };
    let scratch = CheckpointStore::open(dir.path().join("scratch")).unwrap();
    let mk = |seed| scratch.publish(&blob(5000, seed), draft(seed), 1024, &k).unwrap();
    let (torn_tmp, truncated, no_manifest, garbage) = (mk(11), mk(12), mk(13), mk(14));
    let copy_entry = |m: &CheckpointManifest, to: &Path| {
        std::fs::create_dir_all(to).unwrap();
        for f in ["manifest.bin", "blob"] {
            std::fs::copy(scratch.root().join(m.content.id.as_str()).join(f), to.join(f)).unwrap();
        }
    };

    // A crashed writer's temporary directory (dead pid), with a half-written blob.
    let tmp = root.join(format!(".tmp-{}-999999999-0", torn_tmp.content.id));
    copy_entry(&torn_tmp, &tmp);
    truncate(&tmp.join("blob"), 2000);
    // A temporary directory of a live writer (this process) must be left alone.
    let live = root.join(format!(".tmp-{}-{}-12345", torn_tmp.content.id, std::process::id()));
    std::fs::create_dir_all(&live).unwrap();
    // A final directory whose blob is truncated.
    let t = root.join(truncated.content.id.as_str());
    copy_entry(&truncated, &t);
    truncate(&t.join("blob"), 3000);
    // A final directory with a blob but no manifest.
    let n = root.join(no_manifest.content.id.as_str());
    copy_entry(&no_manifest, &n);
    std::fs::remove_file(n.join("manifest.bin")).unwrap();
    // A manifest that does not decode.
    let g = root.join(garbage.content.id.as_str());
    copy_entry(&garbage, &g);
    std::fs::write(g.join("manifest.bin"), b"NF\x01\x00garbage").unwrap();
    // A manifest update interrupted by a crash.
    let good_dir = root.join(good.content.id.as_str());
    std::fs::write(good_dir.join("manifest.bin.tmp-999999999-3"), b"half").unwrap();

    let store = CheckpointStore::open(&root).unwrap();
    assert!(!tmp.exists(), "open removes a dead writer's temporary directory");
    assert!(live.exists(), "open keeps a live writer's temporary directory");
    assert!(!good_dir.join("manifest.bin.tmp-999999999-3").exists());
    assert_eq!(store.list().unwrap(), vec![good.clone()]);
    for m in [&torn_tmp, &truncated, &no_manifest, &garbage] {
        assert!(!store.contains(&m.content.id));
        assert!(store.read_chunk(&m.content.id, 0).is_err());
        assert!(store.blob_path(&m.content.id).is_err());
    }
    assert!(matches!(store.manifest(&truncated.content.id), Err(TransferError::BlobMismatch { .. })));
    assert!(matches!(store.manifest(&no_manifest.content.id), Err(TransferError::NotFound { .. })));

    // Publishing a damaged checkpoint's blob again repairs it.
    let repaired = store.publish(&blob(5000, 12), draft(12), 1024, &k).unwrap();
    assert_eq!(repaired.content.id, truncated.content.id);
    store.verify_blob(&repaired.content.id).unwrap();
    assert_eq!(store.list().unwrap().len(), 2);
}

fn truncate(path: &Path, len: u64) {
    std::fs::OpenOptions::new().write(true).open(path).unwrap().set_len(len).unwrap();
}

const CRASH_ENV: &str = "NAVIFLEET_TRANSFER_CRASH_ROOT";

/// Child of `killed_publisher_leaves_only_complete_checkpoints`: publishes forever into the store
/// named by the environment. Does nothing when run on its own.
#[test]
#[ignore = "helper: run as a child process by killed_publisher_leaves_only_complete_checkpoints"]
fn crash_child_publishes_forever() {
    let Some(root) = std::env::var_os(CRASH_ENV) else { return };
    let store = CheckpointStore::open(PathBuf::from(root)).unwrap();
    let k = key(7);
    for n in 0u64.. {
        store.publish(&blob(1 << 20, 1000 + n), draft(n), 64 << 10, &k).unwrap();
    }
}

#[test]
fn killed_publisher_leaves_only_complete_checkpoints() {
    let dir = TempDir::new("crash");
    let root = dir.path().join("store");
    let trusted = trust(&key(7));
    let (mut seen, mut torn_total) = (0, 0);
    // At least 5 rounds, and on until a kill has landed inside a publish (most do: writing and
    // fsyncing dominate a publish's time, but on a loaded machine a few rounds may all land
    // between two publishes).
    let mut round = 0u64;
    while round < 5 || (torn_total == 0 && round < 40) {
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "crash_child_publishes_forever", "--ignored", "--test-threads=1", "--quiet"])
            .env(CRASH_ENV, &root)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // Let it get going (a few checkpoints more than last round), then SIGKILL it at an
        // arbitrary point of a publish.
        let start = Instant::now();
        loop {
            let n = std::fs::read_dir(&root).map(|d| d.count()).unwrap_or(0);
            if n >= seen + 3 {
                break;
            }
            assert!(start.elapsed() < Duration::from_secs(20), "the child publishes nothing");
            assert!(child.try_wait().unwrap().is_none(), "the child exited");
            std::thread::sleep(Duration::from_millis(5));
        }
        std::thread::sleep(Duration::from_millis(2 + 5 * (round % 5)));
        child.kill().unwrap();
        child.wait().unwrap();
        let torn = std::fs::read_dir(&root)
            .unwrap()
            .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with(".tmp-"))
            .count();
        torn_total += torn;

        let store = CheckpointStore::open(&root).unwrap();
        let leftovers: Vec<_> = std::fs::read_dir(&root)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(".tmp-"))
            .collect();
        assert!(leftovers.is_empty(), "open removes the killed writer's temporaries: {leftovers:?}");
        let listed = store.list().unwrap();
        assert!(listed.len() >= seen + 2, "round {round}: {} checkpoints", listed.len());
        for m in &listed {
            trusted.verify(m).unwrap();
            store.verify_blob(&m.content.id).unwrap();
        }
        seen = listed.len();
        round += 1;
    }
    // At least one kill must have landed mid-publish, or this test proved nothing.
    assert!(torn_total > 0, "no kill landed mid-publish in {round} rounds");
}

// ---------------------------------------------------------------------------------------------
// serve + fetch over Zenoh

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn server_and_fetcher_end_to_end() {
    let dir = TempDir::new("e2e");
    let k = key(1);
    let (source, manifest, data) = source_with(&dir, 300_000, 64 << 10, &k);
    let id = manifest.content.id.clone();
    let net = ztimeout!(Loopback::start()).unwrap();
    let server = ztimeout!(CheckpointServer::start(&net.hub, keys(), source.clone())).unwrap();
    let worker = ztimeout!(net.join()).unwrap();
    wait_served(&worker, &keys(), &id).await;

    let dest = CheckpointStore::open(dir.path().join("dest")).unwrap();
    let fetcher = CheckpointFetcher::new(&worker, keys(), fast_config());
    let mut reports = Vec::new();
    let out = ztimeout!(fetcher.fetch(&id, &trust(&k), &dest, |p| reports.push(p))).unwrap();
    assert_eq!((out.chunks_fetched, out.chunks_reused, out.corrupt_chunks_refetched), (5, 0, 0));
    assert!(!out.already_present);
    assert_eq!(out.manifest, manifest);
    assert_eq!(read_blob(&dest, &id), data);
    assert_eq!(dest.list().unwrap(), vec![manifest.clone()]);
    assert!(!dest.partial_dir(&id).exists(), "the partial transfer is cleaned up");
    let last = *reports.last().unwrap();
    assert_eq!((last.bytes_done, last.bytes_total, last.chunks_done, last.chunks_total), (300_000, 300_000, 5, 5));
    assert!(reports.windows(2).all(|w| w[0].bytes_done < w[1].bytes_done));
    wait_for("chunk replies counted", || server.stats().chunks_served == 5).await;

    // Already there: nothing is transferred.
    let again = ztimeout!(fetcher.fetch(&id, &trust(&k), &dest, |_| {})).unwrap();
    assert!(again.already_present && again.chunks_fetched == 0);
    assert_eq!(server.stats().chunks_served, 5);

    // Unknown checkpoint: no reply at all, a typed error, counted by the server.
    let unknown = CheckpointId::from_sha256(&[0xee; 32]);
    let err = ztimeout!(fetcher.fetch(&unknown, &trust(&k), &dest, |_| {})).unwrap_err();
    assert!(matches!(err, TransferError::ManifestUnavailable { attempts: 2, .. }), "{err}");
    assert!(err.is_retryable());
    wait_for("not_found counted", || server.stats().not_found == 2).await;

    // Malformed requests are counted and unanswered; the server keeps serving.
    let wildcard = ztimeout!(worker.get(keys().ckpt_chunks(&id)).timeout(Duration::from_millis(500))).unwrap();
    assert!(ztimeout!(wildcard.recv_async()).is_err(), "a wildcard chunk query gets no reply");
    wait_for("malformed key counted", || server.stats().malformed_keys == 1).await;
    let confused = encode(&ChunkRequest { checkpoint: id.clone(), index: 1 }).unwrap();
    let replies =
        ztimeout!(worker.get(keys().ckpt_chunk(&id, 0)).payload(confused).timeout(Duration::from_millis(500))).unwrap();
    assert!(ztimeout!(replies.recv_async()).is_err(), "a request disagreeing with its key gets no reply");
    let past_end = ztimeout!(worker.get(keys().ckpt_chunk(&id, 5)).timeout(Duration::from_millis(500))).unwrap();
    assert!(ztimeout!(past_end.recv_async()).is_err());
    wait_for("bad requests counted", || server.stats().bad_requests == 2).await;

    // Chunk replies travel at bulk priority. (Zenoh 1.10 routes a reply with its query's QoS,
    // which is why the fetcher's chunk queries are Bulk; see `flipped_byte...` for that side.)
    let get = TrafficClass::Bulk.apply(worker.get(keys().ckpt_chunk(&id, 4)));
    let replies = ztimeout!(get.timeout(Duration::from_secs(2))).unwrap();
    let reply = ztimeout!(replies.recv_async()).unwrap();
    let sample = reply.result().unwrap();
    assert_eq!(sample.priority(), TrafficClass::Bulk.settings().priority);
    let chunk: Chunk = decode(&sample.payload().to_bytes()).unwrap();
    assert_eq!(chunk.bytes, data[4 * (64 << 10)..]);
    assert_eq!(server.stats().errors, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flipped_byte_is_detected_and_refetched() {
    let dir = TempDir::new("flip");
    let k = key(1);
    let (source, manifest, data) = source_with(&dir, 100_000, 16 << 10, &k);
    let id = manifest.content.id.clone();
    let (holder, worker) = ztimeout!(testkit::loopback_pair()).unwrap();
    let server = TestServer::start(&holder, source, encode(&manifest).unwrap(), |index, nth| {
        if index == 2 && nth == 1 { Act::Flip } else { Act::Serve }
    })
    .await;
    wait_served(&worker, &keys(), &id).await;

    let dest = CheckpointStore::open(dir.path().join("dest")).unwrap();
    let fetcher = CheckpointFetcher::new(&worker, keys(), fast_config());
    let out = ztimeout!(fetcher.fetch(&id, &trust(&k), &dest, |_| {})).unwrap();
    assert_eq!(out.corrupt_chunks_refetched, 1);
    assert_eq!(out.chunks_fetched, manifest.content.chunk_count());
    assert_eq!(server.requests_for(2), 2, "the corrupt chunk is asked for again");
    assert_eq!(server.requests_for(3), 1);
    assert_eq!(read_blob(&dest, &id), data);
    dest.verify_blob(&id).unwrap();
    // The fetcher asks for chunks at bulk priority (Zenoh replies with the query's QoS), and for
    // manifests at control priority. (The probe in `wait_served` uses the default priority.)
    let priorities = server.priorities.lock().unwrap().clone();
    let chunk_priorities: Vec<u8> = priorities.iter().filter(|(chunk, _)| *chunk).map(|(_, p)| *p).collect();
    assert_eq!(chunk_priorities, vec![TrafficClass::Bulk.settings().priority as u8]);
    assert!(priorities.contains(&(false, TrafficClass::Control.settings().priority as u8)));

    // A holder that always corrupts the chunk: a typed error after `attempts` tries, nothing stored.
    let dest2 = CheckpointStore::open(dir.path().join("dest2")).unwrap();
    drop(server);
    let (source2, manifest2, _) = {
        let store = CheckpointStore::open(dir.path().join("source2")).unwrap();
        let data = blob(50_000, 77);
        let m = store.publish(&data, draft(2), 16 << 10, &k).unwrap();
        (Arc::new(store), m, data)
    };
    let _bad = TestServer::start(&holder, source2, encode(&manifest2).unwrap(), |index, _| {
        if index == 1 { Act::Flip } else { Act::Serve }
    })
    .await;
    wait_served(&worker, &keys(), &manifest2.content.id).await;
    let err = ztimeout!(fetcher.fetch(&manifest2.content.id, &trust(&k), &dest2, |_| {})).unwrap_err();
    assert!(matches!(err, TransferError::ChunkCorrupt { index: 1, attempts: 2, corrupt: 2, .. }), "{err}");
    assert!(dest2.list().unwrap().is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn untrusted_manifests_are_refused_and_leave_nothing() {
    let dir = TempDir::new("untrusted");
    let (trainer, stranger) = (key(1), key(2));
    let (source, manifest, _) = source_with(&dir, 40_000, 8 << 10, &trainer);
    let id = manifest.content.id.clone();
    let (holder, worker) = ztimeout!(testkit::loopback_pair()).unwrap();
    let dest = CheckpointStore::open(dir.path().join("dest")).unwrap();
    let fetcher = CheckpointFetcher::new(&worker, keys(), fast_config());

    let by_stranger = stranger.sign(manifest.content.clone()).unwrap();
    let mut bad_sig = manifest.clone();
    bad_sig.signature[10] ^= 0x01;
    let mut tampered = manifest.clone();
    tampered.content.step = 1_000_000; // e.g. to win "newest checkpoint"
    let other = {
        let s = CheckpointStore::open(dir.path().join("other")).unwrap();
        s.publish(&blob(1000, 5), draft(5), 512, &trainer).unwrap()
    };
    for (what, served) in
        [("stranger", by_stranger), ("flipped signature", bad_sig), ("tampered", tampered), ("other id", other)]
    {
        let server = TestServer::start(&holder, source.clone(), encode(&served).unwrap(), |_, _| Act::Serve).await;
        wait_served(&worker, &keys(), &id).await;
        let err = ztimeout!(fetcher.fetch(&id, &trust(&trainer), &dest, |_| {})).unwrap_err();
        match what {
            "stranger" => assert!(matches!(err, TransferError::UnknownSigner { .. }), "{what}: {err}"),
            "other id" => assert!(matches!(err, TransferError::IdMismatch { .. }), "{what}: {err}"),
            _ => assert!(matches!(err, TransferError::BadSignature { .. }), "{what}: {err}"),
        }
        assert!(!err.is_retryable());
        assert_eq!(server.total_requests(), 0, "{what}: no chunk is asked for");
        assert!(dest.list().unwrap().is_empty(), "{what}");
        assert!(!dest.root().join(PARTIAL_DIR).exists(), "{what}: no partial transfer is started");
        drop(server);
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cut_transfer_fails_in_time_then_resumes() {
    let dir = TempDir::new("cut");
    let k = key(1);
    let (source, manifest, data) = source_with(&dir, 8 * (16 << 10) - 100, 16 << 10, &k);
    let id = manifest.content.id.clone();
    let chunks = manifest.content.chunk_count();
    let half = (chunks / 2) as u32;
    let net = ztimeout!(Loopback::start()).unwrap();
    let worker = ztimeout!(net.join()).unwrap();
    let dest = CheckpointStore::open(dir.path().join("dest")).unwrap();
    let config = fast_config();
    let fetcher = CheckpointFetcher::new(&worker, keys(), config.clone());

    // First holder answers the manifest and the first half of the chunks, then goes silent.
    let holder1 = ztimeout!(net.join()).unwrap();
    let first = TestServer::start(&holder1, source.clone(), encode(&manifest).unwrap(), move |index, _| {
        if index < half { Act::Serve } else { Act::Ignore }
    })
    .await;
    wait_served(&worker, &keys(), &id).await;
    let started = Instant::now();
    let err = ztimeout!(fetcher.fetch(&id, &trust(&k), &dest, |_| {})).unwrap_err();
    assert!(started.elapsed() < config.deadline, "fails within its deadline");
    assert!(matches!(err, TransferError::ChunkUnavailable { attempts: 2, .. }), "{err}");
    assert!(err.is_retryable());
    assert!(dest.list().unwrap().is_empty());
    assert!(dest.partial_dir(&id).join("blob.part").exists());
    drop(first);
    ztimeout!(holder1.close()).unwrap();

    // A full holder: the fetch resumes, asking only for the missing half.
    let holder2 = ztimeout!(net.join()).unwrap();
    let second = TestServer::start(&holder2, source, encode(&manifest).unwrap(), |_, _| Act::Serve).await;
    wait_served(&worker, &keys(), &id).await;
    let mut first_report = None;
    let out = ztimeout!(fetcher.fetch(&id, &trust(&k), &dest, |p| {
        first_report.get_or_insert(p);
    }))
    .unwrap();
    assert_eq!(out.chunks_reused, u64::from(half));
    assert_eq!(out.chunks_fetched, chunks - u64::from(half));
    assert_eq!(second.total_requests(), chunks - u64::from(half));
    assert!((0..half).all(|i| second.requests_for(i) == 0));
    assert_eq!(first_report.unwrap().chunks_done, u64::from(half), "progress starts from the reused chunks");
    assert_eq!(read_blob(&dest, &id), data);
    assert!(!dest.partial_dir(&id).exists());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn resume_ignores_torn_partial_chunks() {
    let dir = TempDir::new("torn-partial");
    let k = key(1);
    let (source, manifest, data) = source_with(&dir, 6 * 4096, 4096, &k);
    let id = manifest.content.id.clone();
    let dest = CheckpointStore::open(dir.path().join("dest")).unwrap();
    // A partial file as a crash could leave it: chunk 0 complete, chunk 1 torn (half written),
    // chunk 2 complete, the rest never written.
    let partial = dest.partial_dir(&id);
    std::fs::create_dir_all(&partial).unwrap();
    let mut part = vec![0u8; data.len()];
    part[..4096].copy_from_slice(&data[..4096]);
    part[4096..6144].copy_from_slice(&data[4096..6144]);
    part[8192..12288].copy_from_slice(&data[8192..12288]);
    std::fs::write(partial.join("blob.part"), &part[..12288]).unwrap(); // also short

    let (holder, worker) = ztimeout!(testkit::loopback_pair()).unwrap();
    let server = TestServer::start(&holder, source, encode(&manifest).unwrap(), |_, _| Act::Serve).await;
    wait_served(&worker, &keys(), &id).await;
    let out = ztimeout!(CheckpointFetcher::new(&worker, keys(), fast_config()).fetch(&id, &trust(&k), &dest, |_| {}))
        .unwrap();
    assert_eq!((out.chunks_reused, out.chunks_fetched), (2, 4));
    assert_eq!(server.requests_for(0) + server.requests_for(2), 0);
    assert_eq!(server.requests_for(1), 1);
    assert_eq!(read_blob(&dest, &id), data);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_holder_hits_the_deadline() {
    let dir = TempDir::new("stall");
    let k = key(1);
    let (source, manifest, _) = source_with(&dir, 20_000, 4096, &k);
    let id = manifest.content.id.clone();
    let (holder, worker) = ztimeout!(testkit::loopback_pair()).unwrap();
    let _server =
        TestServer::start(
            &holder,
            source,
            encode(&manifest).unwrap(),
            |index, _| {
                if index == 0 { Act::Serve } else { Act::Hold }
            },
        )
        .await;
    wait_served(&worker, &keys(), &id).await;
    let config =
        FetchConfig { query_timeout: Duration::from_secs(30), deadline: Duration::from_millis(800), ..fast_config() };
    let dest = CheckpointStore::open(dir.path().join("dest")).unwrap();
    let started = Instant::now();
    let err =
        ztimeout!(CheckpointFetcher::new(&worker, keys(), config).fetch(&id, &trust(&k), &dest, |_| {})).unwrap_err();
    let took = started.elapsed();
    assert!(matches!(err, TransferError::Deadline { .. }), "{err}");
    assert!(took >= Duration::from_millis(800) && took < Duration::from_secs(3), "{took:?}");
    assert!(dest.list().unwrap().is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn late_subscriber_gets_the_newest_announcement() {
    let dir = TempDir::new("latest");
    let store = Arc::new(CheckpointStore::open(dir.path()).unwrap());
    let net = ztimeout!(Loopback::start()).unwrap();
    let server = ztimeout!(CheckpointServer::start(&net.hub, keys(), store)).unwrap();
    let announce = |step: u64| CheckpointAnnouncement {
        id: CheckpointId::from_sha256(&[step as u8; 32]),
        parent: None,
        step,
        epoch: 0,
        total_size: 1000 * step,
        created_at_ms: step,
        eval: None,
    };
    ztimeout!(server.announce(&announce(1))).unwrap();
    ztimeout!(server.announce(&announce(2))).unwrap();

    let agent = ztimeout!(net.join()).unwrap();
    let mut watcher = ztimeout!(watch_latest(&agent, &keys())).unwrap();
    assert_eq!(ztimeout!(watcher.next()).unwrap(), announce(2), "history holds the newest only");

    // Live announcements follow; garbage on the key is dropped and counted.
    let raw = ztimeout!(net.hub.declare_publisher(keys().ckpt_latest())).unwrap();
    ztimeout!(raw.put(b"not an announcement".to_vec())).unwrap();
    ztimeout!(server.announce(&announce(3))).unwrap();
    assert_eq!(ztimeout!(watcher.next()).unwrap(), announce(3));
    wait_for("garbage counted", || watcher.malformed() == 1).await;
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(watcher.try_next(), None, "each announcement is delivered once");
}
