//! The demo's other processes: finding the worker and agent binaries, and running each one as a
//! child whose output goes to its own log file, that is stopped gracefully (SIGTERM, then
//! SIGKILL after a grace period) and that never outlives the demo.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};

/// The three navifleet binaries the demo starts.
#[derive(Debug, Clone)]
pub struct Binaries {
    /// This binary (`navifleet-trainer`): the control-plane daemon runs as a child of it.
    pub trainer: PathBuf,
    /// `navifleet-worker`: synthesis of expert episodes, shard serving and evaluation.
    pub worker: PathBuf,
    /// `navifleet-agent`: one simulated robot.
    pub agent: PathBuf,
}

impl Binaries {
    /// The binaries in `bin_dir`, or beside this one. Started through `cargo run`, the demo first
    /// has cargo build the worker and the agent with this binary's profile, so one command is
    /// enough on a fresh clone (cargo does nothing when they are up to date).
    pub fn locate(bin_dir: Option<&Path>) -> Result<Binaries> {
        let trainer = std::env::current_exe().context("finding this binary")?;
        let here = trainer.parent().context("this binary has no folder")?.to_path_buf();
        let dir = bin_dir.map(Path::to_path_buf).unwrap_or_else(|| here.clone());
        if bin_dir.is_none()
            && let (Some(cargo), Some(manifest)) = (std::env::var_os("CARGO"), std::env::var_os("CARGO_MANIFEST_DIR"))
        {
            build_with_cargo(Path::new(&cargo), Path::new(&manifest), &here)?;
        }
        let find = |name: &str| -> Result<PathBuf> {
            let path = dir.join(name);
            if path.is_file() {
                return Ok(path);
            }
            bail!(
                "{name} is not in {} (build it with `cargo build --release -p navifleet-worker -p navifleet-agent`, \
                 or pass --bin-dir)",
                dir.display()
            )
        };
        Ok(Binaries { trainer, worker: find("navifleet-worker")?, agent: find("navifleet-agent")? })
    }
}

/// `cargo build` of the worker and the agent with the profile `target_dir` (e.g. `target/release`)
/// was built with.
fn build_with_cargo(cargo: &Path, manifest_dir: &Path, target_dir: &Path) -> Result<()> {
    let profile = target_dir.file_name().and_then(|n| n.to_str()).unwrap_or("debug");
    let mut cmd = Command::new(cargo);
    cmd.current_dir(manifest_dir).args(["build", "-p", "navifleet-worker", "-p", "navifleet-agent"]);
    // `cargo run` gave this process the variables of the trainer package (CARGO_PKG_NAME,
    // CARGO_MANIFEST_DIR, ...). Build scripts that declare `rerun-if-env-changed` on them (ring
    // does) would see them "changed" and rebuild, and with them half the tree, once here and once
    // more on the next plain `cargo build`.
    for (name, _) in std::env::vars_os() {
        if name.to_str().is_some_and(cargo_run_variable) {
            cmd.env_remove(&name);
        }
    }
    match profile {
        "debug" => {}
        "release" => {
            cmd.arg("--release");
        }
        other => {
            cmd.args(["--profile", other]);
        }
    }
    eprintln!("building navifleet-worker and navifleet-agent ({profile} profile) ...");
    let status = cmd.status().with_context(|| format!("running {}", cargo.display()))?;
    if !status.success() {
        bail!("`cargo build -p navifleet-worker -p navifleet-agent` failed ({status})");
    }
    Ok(())
}

/// Whether `name` is one of the variables cargo sets for the package it runs (not for itself).
fn cargo_run_variable(name: &str) -> bool {
    name.starts_with("CARGO_PKG_")
        || matches!(
            name,
            "CARGO_MANIFEST_DIR"
                | "CARGO_MANIFEST_PATH"
                | "CARGO_MANIFEST_LINKS"
                | "CARGO_CRATE_NAME"
                | "CARGO_BIN_NAME"
                | "CARGO_PRIMARY_PACKAGE"
                | "CARGO_RUSTC_CURRENT_DIR"
        )
}

/// One child process; its stdout and stderr go to `<log dir>/<name>.log`.
pub struct ChildProc {
    name: String,
    child: Child,
    log: PathBuf,
}

impl ChildProc {
    /// Starts `bin args...` with its output in `log_dir/<name>.log`.
    pub fn spawn(name: &str, bin: &Path, args: &[String], log_dir: &Path) -> Result<ChildProc> {
        let log = log_dir.join(format!("{name}.log"));
        let out = File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        let err = out.try_clone().context("duplicating a log file handle")?;
        let child = Command::new(bin)
            .args(args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .with_context(|| format!("starting {} ({name})", bin.display()))?;
        tracing::info!(name, pid = child.id(), log = %log.display(), "started");
        Ok(ChildProc { name: name.to_owned(), child, log })
    }

    /// Runs `bin args...` to completion (at most `limit`); an error with the log's end if it fails.
    pub fn run(name: &str, bin: &Path, args: &[String], log_dir: &Path, limit: Duration) -> Result<()> {
        let mut p = ChildProc::spawn(name, bin, args, log_dir)?;
        let start = Instant::now();
        loop {
            if let Some(status) = p.child.try_wait().context("waiting for a child")? {
                if status.success() {
                    return Ok(());
                }
                bail!("{name} failed ({status}); the end of {}:\n{}", p.log.display(), p.log_tail(15));
            }
            if start.elapsed() > limit {
                bail!("{name} did not finish within {} s; see {}", limit.as_secs(), p.log.display());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// The child's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// An error if the child has exited (a component the demo still needs died).
    pub fn check_running(&mut self) -> Result<()> {
        if let Some(status) = self.child.try_wait().context("polling a child")? {
            bail!(
                "{} exited unexpectedly ({status}); the end of {}:\n{}",
                self.name,
                self.log.display(),
                self.log_tail(15)
            );
        }
        Ok(())
    }

    /// SIGTERM, then SIGKILL if it has not exited within `grace`; its exit status.
    pub fn stop(&mut self, grace: Duration) -> Result<ExitStatus> {
        if let Some(status) = self.child.try_wait()? {
            return Ok(status);
        }
        // std has no way to send SIGTERM and the workspace forbids `unsafe`; kill(1) is on every
        // Unix. (A signal crate here would change the features of a dependency the worker and the
        // agent share, and with them the build of half the tree.)
        let sent = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
        if !sent.is_ok_and(|s| s.success()) {
            tracing::warn!(name = %self.name, "could not send SIGTERM: killing");
        }
        let start = Instant::now();
        while start.elapsed() < grace {
            if let Some(status) = self.child.try_wait()? {
                return Ok(status);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        tracing::warn!(name = %self.name, "did not stop in time: killed");
        self.child.kill().ok();
        Ok(self.child.wait()?)
    }

    /// The last `lines` lines of its log.
    pub fn log_tail(&self, lines: usize) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let all: Vec<&str> = text.lines().collect();
        all[all.len().saturating_sub(lines)..].join("\n")
    }
}

impl Drop for ChildProc {
    /// A child is never left running: on an early return or a panic it is killed.
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            self.child.kill().ok();
            self.child.wait().ok();
        }
    }
}
