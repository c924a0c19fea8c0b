//! Harness of navifleet's cross-process tests: builds and starts the real binaries as child
//! processes, makes episode fixtures with `navifleet-worker synth`, and signals processes
//! (SIGKILL, SIGSTOP, SIGCONT, SIGTERM) the way a cluster's failures would.
//!
//! Every child is killed when its [`Proc`] is dropped, so a failing test leaves nothing
//! running; each child's stderr goes to a log file whose tail is printed on failure.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test harness: a panic is the failure report

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU32, Ordering};

/// The target folder the test binaries run from (`target/debug`).
fn target_profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current exe");
    // target/debug/deps/<test>-<hash>
    exe.parent().and_then(Path::parent).expect("test binary lives in target/<profile>/deps").to_path_buf()
}

/// Path of workspace binary `name`, built (once per test process) so a test never runs a stale one.
pub fn binary(name: &str) -> PathBuf {
    static BUILT: OnceLock<()> = OnceLock::new();
    BUILT.get_or_init(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        // Build with the profile this test binary was built with (`debug` is the dev profile's
        // folder; benches run from `release`).
        let dir = target_profile_dir();
        let profile = match dir.file_name().and_then(|n| n.to_str()) {
            Some("debug") | None => "dev".to_owned(),
            Some(other) => other.to_owned(),
        };
        let mut build = Command::new(cargo);
        // `cargo test` gave this process the test package's variables (CARGO_PKG_NAME,
        // CARGO_MANIFEST_DIR, ...). Build scripts with `rerun-if-env-changed` on them (ring)
        // would rebuild — and the whole Zenoh stack after them — here and again on the next
        // plain `cargo build`/`cargo test`.
        for (name, _) in std::env::vars() {
            let set_for_package = name.starts_with("CARGO_PKG_")
                || matches!(
                    name.as_str(),
                    "CARGO_MANIFEST_DIR"
                        | "CARGO_MANIFEST_PATH"
                        | "CARGO_MANIFEST_LINKS"
                        | "CARGO_CRATE_NAME"
                        | "CARGO_BIN_NAME"
                        | "CARGO_PRIMARY_PACKAGE"
                        | "CARGO_RUSTC_CURRENT_DIR"
                );
            if set_for_package {
                build.env_remove(name);
            }
        }
        let status = build
            .args(["build", "--quiet", "--profile", &profile, "-p", "navifleet-worker", "--bin", "navifleet-worker"])
            .args(["-p", "navifleet-trainer", "--bin", "navifleet-trainer"])
            .args(["-p", "navifleet-agent", "--bin", "navifleet-agent"])
            .args(["-p", "navifleet-ops", "--bin", "navifleet-ops"])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .status()
            .expect("run cargo build");
        assert!(status.success(), "cargo build of the binaries failed");
    });
    let path = target_profile_dir().join(name);
    assert!(path.exists(), "{} was not built", path.display());
    path
}

/// Sends this process's `tracing` output to the test's captured output, filtered by `RUST_LOG`
/// (default `warn`); call at the start of a test.
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into());
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_test_writer().try_init();
}

/// Runs the cross-process tests of one binary one at a time: each starts several processes,
/// and on a small CI machine four such tests at once would starve each other's heartbeats and
/// measure the machine instead of navifleet. Hold the guard for the whole test.
pub fn exclusive() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

/// A unique deployment name per call, so tests in one process never hear each other.
pub fn deployment(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!("{tag}-{}-{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed))
}

/// A child process, killed on drop.
pub struct Proc {
    /// The name used in messages.
    pub name: String,
    child: Child,
    log: PathBuf,
}

impl Proc {
    /// Starts `bin` with `args`, stderr (and stdout) to `log_dir/<name>.log`.
    pub fn spawn(name: &str, bin: &Path, args: &[String], log_dir: &Path) -> Self {
        let log = log_dir.join(format!("{name}.log"));
        let file = std::fs::File::create(&log).expect("create log");
        let child = Command::new(bin)
            .args(args)
            .env("NAVIFLEET_LOG_LEVEL", std::env::var("NAVIFLEET_TEST_CHILD_LOG").unwrap_or_else(|_| "info".into()))
            .stdin(Stdio::null())
            .stdout(file.try_clone().expect("dup log"))
            .stderr(file)
            .spawn()
            .unwrap_or_else(|e| panic!("start {}: {e}", bin.display()));
        Self { name: name.to_owned(), child, log }
    }

    /// The OS process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Sends `signal` (`KILL`, `STOP`, `CONT`, `TERM`, ...).
    pub fn signal(&self, signal: &str) {
        let status = Command::new("kill").args([format!("-{signal}"), self.pid().to_string()]).status().unwrap();
        assert!(status.success(), "kill -{signal} {} failed", self.name);
    }

    /// SIGKILL and reap.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Waits for exit, at most `limit`; the exit status, or `None` if it still runs.
    pub fn wait_timeout(&mut self, limit: std::time::Duration) -> Option<std::process::ExitStatus> {
        let start = std::time::Instant::now();
        while start.elapsed() < limit {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        None
    }

    /// The last lines of its log.
    pub fn log_tail(&self, lines: usize) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let all: Vec<&str> = text.lines().collect();
        all[all.len().saturating_sub(lines)..].join("\n")
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        // SIGKILL also ends a stopped process.
        self.kill();
        if std::thread::panicking() {
            eprintln!("---- {} log (tail) ----\n{}", self.name, self.log_tail(30));
        }
    }
}

/// `navifleet-worker serve` for `deployment`, serving `data`, joining the hub at `endpoint`.
pub fn spawn_worker(id: &str, deployment: &str, endpoint: &str, data: &[PathBuf], log_dir: &Path) -> Proc {
    spawn_worker_with(id, deployment, endpoint, data, &[], log_dir)
}

/// A loopback endpoint on a port that was free a moment ago, for a child process to listen on.
pub fn free_endpoint() -> String {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind a free port");
    format!("tcp/127.0.0.1:{}", listener.local_addr().expect("local addr").port())
}

/// [`spawn_worker`] with extra `serve` flags (e.g. `--trusted-key` for evaluation).
pub fn spawn_worker_with(
    id: &str,
    deployment: &str,
    endpoint: &str,
    data: &[PathBuf],
    extra: &[String],
    log_dir: &Path,
) -> Proc {
    let mut args: Vec<String> =
        vec!["serve".into(), "--id".into(), id.into(), "--deployment".into(), deployment.into()];
    args.extend(["--connect".into(), endpoint.into(), "--listen".into(), "tcp/127.0.0.1:0".into()]);
    args.extend(["--threads".into(), "1".into(), "--exit-with-parent".into()]);
    for d in data {
        args.extend(["--data".into(), d.display().to_string()]);
    }
    args.extend(extra.iter().cloned());
    Proc::spawn(id, &binary("navifleet-worker"), &args, log_dir)
}

/// Expert episodes from the simulator, made once per test process and shared: `groups`
/// folders of `per_group` episodes each (different worlds per folder). Returns the folders.
pub fn episode_groups(groups: usize, per_group: u32) -> Vec<PathBuf> {
    static FIXTURE: OnceLock<(tempfile::TempDir, Vec<PathBuf>)> = OnceLock::new();
    let (_, dirs) = FIXTURE.get_or_init(|| {
        let root = tempfile::Builder::new().prefix("nf-episodes-").tempdir().expect("tempdir");
        // Short routes (≈ 60–100 frames per episode) keep an epoch to about a thousand samples.
        let sim_config = root.path().join("short-routes.toml");
        std::fs::write(&sim_config, "[tasks]\nroute_length_m = [4.0, 7.0]\n").expect("write sim config");
        let dirs: Vec<PathBuf> = (0..groups)
            .map(|g| {
                let dir = root.path().join(format!("group-{g}"));
                let status = Command::new(binary("navifleet-worker"))
                    .args(["synth", "--out", &dir.display().to_string(), "--episodes", &per_group.to_string()])
                    .args(["--sim-config", &sim_config.display().to_string()])
                    .args(["--episodes-per-world", "2", "--seed", &(100 * g as u64).to_string(), "--threads", "2"])
                    .env("NAVIFLEET_LOG_LEVEL", "warn")
                    .stdout(Stdio::null())
                    .status()
                    .expect("run synth");
                assert!(status.success(), "synth failed");
                dir
            })
            .collect();
        (root, dirs)
    });
    assert_eq!(dirs.len(), groups, "episode_groups is made once per process with one shape");
    dirs.clone()
}

/// The Python gate of the interop tests (one copy, in the protocol's test kit).
pub use navifleet_protocol::testkit::python_has;

/// The repository root (the folder of the workspace's Cargo.toml).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}
