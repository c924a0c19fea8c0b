//! The deployment files under `ops/` against the real binaries:
//!
//! * every example config (`ops/examples/{agent,trainer,worker}.toml`) is accepted by what reads
//!   it, and a copy with a typo is refused (so the check can fail), and the worker's `[sample]`
//!   equals the trainer's;
//! * `ops/install/install-agent.sh --root` stages a robot from a throwaway PKI made by
//!   `navifleet-ops` with the expected layout and modes, a re-run changes nothing, an upgrade
//!   replaces the binary atomically and keeps the spool, every missing input is a clear error,
//!   `--dry-run` writes nothing, and `uninstall-agent.sh` keeps the spool unless `--purge`;
//! * docs/episodes.md states the schema texts and channel metadata the episode writer stores;
//! * every unit under `ops/systemd` parses as a systemd unit with the sections and keys the
//!   deployment relies on, its `ExecStart` binary and subcommand exist (`--help` with the same
//!   flags), the environment variables it sets are ones the binary reads, and, where
//!   `systemd-analyze` exists, `systemd-analyze verify` accepts it.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use navifleet_tests::binary;
use navifleet_trainer::config::TrainerConfig;

/// The repository root.
fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn ops() -> PathBuf {
    repo().join("ops")
}

/// `cmd` with an environment holding only PATH: no NAVIFLEET_* of the caller's shell can make a
/// bad file pass or a good one fail.
fn clean(mut cmd: Command) -> Command {
    cmd.env_clear().env("PATH", std::env::var("PATH").unwrap_or_else(|_| "/usr/bin:/bin".into()));
    cmd
}

fn run(cmd: &mut Command) -> Output {
    cmd.output().unwrap_or_else(|e| panic!("start {cmd:?}: {e}"))
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// A copy of `example` in `dir` with `line` added after its first line: a key the program does
/// not know, which it must refuse.
fn with_typo(example: &Path, dir: &Path, section_line: &str, line: &str) -> PathBuf {
    let text = std::fs::read_to_string(example).unwrap();
    assert!(text.contains(section_line), "{} has no {section_line:?}", example.display());
    let broken = text.replacen(section_line, &format!("{section_line}\n{line}"), 1);
    let path = dir.join(format!("typo-{}", example.file_name().unwrap().to_string_lossy()));
    std::fs::write(&path, broken).unwrap();
    path
}

// ---- example configs ---------------------------------------------------------------------------

#[test]
fn the_agent_example_is_accepted_by_navifleet_agent_config() {
    let example = ops().join("examples/agent.toml");
    let out = run(clean(Command::new(binary("navifleet-agent"))).args(["config", "--config"]).arg(&example));
    assert!(out.status.success(), "navifleet-agent config refused the example:\n{}", text(&out));
    let effective = String::from_utf8_lossy(&out.stdout);
    for want in [
        "robot = \"robot-1\"",
        "dir = \"/var/lib/navifleet/agent/spool\"",
        "cache_dir = \"/var/lib/navifleet/agent/checkpoints\"",
        "trusted_keys = [\"/etc/navifleet/keys/trainer.pub\"]",
        "connect = [\"tcp/127.0.0.1:7447\"]",
        "mode = \"peer\"",
    ] {
        assert!(effective.contains(want), "the effective config lacks {want:?}:\n{effective}");
    }
    let tmp = tempfile::tempdir().unwrap();
    let typo = with_typo(&example, tmp.path(), "[spool]", "limit_byte = 1");
    let out = run(clean(Command::new(binary("navifleet-agent"))).args(["config", "--config"]).arg(&typo));
    assert!(!out.status.success() && text(&out).contains("limit_byte"), "a typo passed:\n{}", text(&out));
}

#[test]
fn the_trainer_example_loads_validates_and_is_accepted_by_serve() {
    // The trainer binary has no config-check command; `TrainerConfig::load` + `validate` is what
    // `train`, `serve` and `finetune` run first.
    let example = ops().join("examples/trainer.toml");
    let cfg = TrainerConfig::load(&example).unwrap();
    cfg.validate().unwrap();
    assert_eq!(cfg.checkpoint.store.as_deref(), Some(Path::new("/var/lib/navifleet/trainer/checkpoints")));
    assert_eq!(cfg.fleet.episodes_dir, Path::new("/var/lib/navifleet/trainer/fleet-episodes"));
    assert!(cfg.run.out_dir.starts_with("/var/lib/navifleet/trainer"));
    let net = cfg.network.clone().expect("the example has a [network] section");
    assert_eq!(net.mode, navifleet_protocol::Mode::Client);
    assert!(net.connect.iter().all(|e| e.starts_with("tls/")), "{:?}", net.connect);
    net.validate().unwrap();

    // And through the binary: `serve` parses and validates the file, then fails only where it
    // opens the Zenoh session (the node config is not installed on a test machine).
    let out = run(clean(Command::new(binary("navifleet-trainer"))).args(["serve", "--config"]).arg(&example));
    let t = text(&out);
    assert!(
        !out.status.success() && t.contains("opening the Zenoh session"),
        "serve did not get past the config:\n{t}"
    );
    let tmp = tempfile::tempdir().unwrap();
    let typo = with_typo(&example, tmp.path(), "[fleet]", "episode_dir = \"x\"");
    let out = run(clean(Command::new(binary("navifleet-trainer"))).args(["serve", "--config"]).arg(&typo));
    let t = text(&out);
    assert!(!out.status.success() && t.contains("episode_dir") && !t.contains("Zenoh session"), "{t}");
}

#[test]
fn the_worker_example_is_accepted_by_serve_and_builds_the_trainers_samples() {
    let example = ops().join("examples/worker.toml");
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("no-such-data");
    // `serve --config` merges and validates everything first; with a data folder that does not
    // exist it then fails at the scan: the config itself was accepted.
    let serve = |config: &Path| {
        run(clean(Command::new(binary("navifleet-worker")))
            .args(["serve", "--config"])
            .arg(config)
            .arg("--data")
            .arg(&missing))
    };
    let out = serve(&example);
    let t = text(&out);
    assert!(!out.status.success() && t.contains("listing the data directories"), "serve refused the example:\n{t}");
    let typo = with_typo(&example, tmp.path(), "[sample]", "context = 3");
    let out = serve(&typo);
    let t = text(&out);
    assert!(!out.status.success() && t.contains("unknown field") && !t.contains("listing the data"), "{t}");

    // Workers and trainer must build samples alike (the announcement carries the digest): the
    // worker's [sample] read as the trainer's [data.sample] equals the trainer example's.
    let worker_text = std::fs::read_to_string(&example).unwrap();
    let start = worker_text.find("\n[sample]\n").expect("[sample] in worker.toml") + 1;
    let rest = &worker_text[start + "[sample]\n".len()..];
    let end = rest.find("\n[").map_or(rest.len(), |i| i + 1);
    let as_trainer = tmp.path().join("sample-as-trainer.toml");
    std::fs::write(&as_trainer, format!("[data.sample]\n{}", &rest[..end])).unwrap();
    let worker_sample = TrainerConfig::load(&as_trainer).unwrap().data.sample;
    let trainer_sample = TrainerConfig::load(&ops().join("examples/trainer.toml")).unwrap().data.sample;
    assert_eq!(worker_sample, trainer_sample, "worker.toml [sample] differs from the trainer's");
}

// ---- install-agent.sh ---------------------------------------------------------------------------

/// A throwaway PKI + Zenoh configs for an inventory with robot `r7`, made by the real
/// `navifleet-ops`.
fn throwaway_pki(dir: &Path) -> (PathBuf, PathBuf) {
    let inventory = dir.join("inventory.toml");
    std::fs::write(
        &inventory,
        r#"deployment = "opsfiles"

[[routers]]
id = "site"
hosts = ["localhost", "127.0.0.1"]
listen = ["tls/127.0.0.1:17447"]

[[trainers]]
id = "trainer"

[[workers]]
id = "w1"

[[robots]]
id = "r7"
groups = ["lab", "canary"]

[[operators]]
id = "ops1"
"#,
    )
    .unwrap();
    let (pki, zenoh) = (dir.join("pki"), dir.join("zenoh"));
    let ops_bin = binary("navifleet-ops");
    let out = run(Command::new(&ops_bin).arg("pki").arg("--inventory").arg(&inventory).arg("--out").arg(&pki));
    assert!(out.status.success(), "navifleet-ops pki failed:\n{}", text(&out));
    let out = run(Command::new(&ops_bin)
        .arg("zenoh-config")
        .arg("--inventory")
        .arg(&inventory)
        .arg("--pki")
        .arg(&pki)
        .arg("--out")
        .arg(&zenoh));
    assert!(out.status.success(), "navifleet-ops zenoh-config failed:\n{}", text(&out));
    (pki, zenoh)
}

struct Installer {
    tmp: PathBuf,
    pki: PathBuf,
    zenoh: PathBuf,
    public_key: PathBuf,
    agent: PathBuf,
    zenohd: PathBuf,
}

impl Installer {
    fn args(&self, root: &Path) -> Vec<String> {
        let s = |p: &Path| p.display().to_string();
        [
            ("--robot", "r7".to_owned()),
            ("--groups", "lab,canary".to_owned()),
            ("--deployment", "opsfiles".to_owned()),
            ("--trusted-key", s(&self.public_key)),
            ("--pki", s(&self.pki)),
            ("--zenoh", s(&self.zenoh)),
            ("--binary", s(&self.agent)),
            ("--zenohd", s(&self.zenohd)),
            ("--root", s(root)),
        ]
        .into_iter()
        .flat_map(|(f, v)| [f.to_owned(), v])
        .collect()
    }

    fn install(&self, args: &[String]) -> Output {
        run(clean(Command::new(ops().join("install/install-agent.sh"))).args(args).current_dir(&self.tmp))
    }

    /// Runs the installer with `args` minus the flag `drop` (and its value), plus `extra`.
    fn install_without(&self, root: &Path, drop: &str, extra: &[&str]) -> Output {
        let mut args = Vec::new();
        let full = self.args(root);
        let mut it = full.iter();
        while let Some(a) = it.next() {
            let v = it.next().unwrap();
            if a != drop {
                args.extend([a.clone(), v.clone()]);
            }
        }
        args.extend(extra.iter().map(|s| s.to_string()));
        self.install(&args)
    }
}

fn mode(p: &Path) -> u32 {
    std::fs::metadata(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())).permissions().mode() & 0o7777
}

/// Every file under `root` with its (mode, inode, mtime).
fn snapshot(root: &Path) -> BTreeMap<PathBuf, (u32, u64, i64)> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let m = e.metadata().unwrap();
            if m.is_dir() {
                stack.push(e.path());
            }
            out.insert(
                e.path(),
                (m.permissions().mode() & 0o7777, m.ino(), m.mtime_nsec() + m.mtime() * 1_000_000_000),
            );
        }
    }
    out
}

#[test]
fn install_agent_stages_a_robot_idempotently_and_refuses_missing_inputs() {
    let tmp = tempfile::tempdir().unwrap();
    let (pki, zenoh) = throwaway_pki(tmp.path());
    let key = tmp.path().join("trainer.key");
    let out = run(Command::new(binary("navifleet-trainer")).arg("keygen").arg("--out").arg(&key));
    assert!(out.status.success(), "{}", text(&out));
    // zenohd is only copied by the installer; any executable file stands in for it.
    let zenohd = tmp.path().join("zenohd");
    std::fs::write(&zenohd, "#!/bin/sh\necho zenohd stand-in\n").unwrap();
    std::fs::set_permissions(&zenohd, std::fs::Permissions::from_mode(0o755)).unwrap();
    let inst = Installer {
        tmp: tmp.path().to_path_buf(),
        pki: pki.clone(),
        zenoh,
        public_key: key.with_extension("pub"),
        agent: binary("navifleet-agent"),
        zenohd,
    };
    let root = tmp.path().join("root");
    std::fs::create_dir(&root).unwrap();

    // First install.
    let out = inst.install(&inst.args(&root));
    assert!(out.status.success(), "install-agent.sh failed:\n{}", text(&out));
    let r = |p: &str| root.join(p.trim_start_matches('/'));
    for (path, want) in [
        ("usr/local/bin/navifleet-agent", 0o755),
        ("usr/local/bin/zenohd", 0o755),
        ("etc/navifleet/agent.toml", 0o644),
        ("etc/navifleet/keys/trainer.pub", 0o644),
        ("etc/navifleet/pki/ca.crt", 0o644),
        ("etc/navifleet/pki/nodes/r7/cert.pem", 0o644),
        ("etc/navifleet/pki/nodes/r7/key.pem", 0o600),
        ("etc/navifleet/zenoh/robot.json5", 0o644),
        ("etc/navifleet/zenohd.env", 0o644),
        ("etc/navifleet/navifleet.env", 0o644),
        ("etc/systemd/system/navifleet-agent.service", 0o644),
        ("etc/systemd/system/zenohd.service", 0o644),
        ("var/lib/navifleet/agent/spool", 0o750),
        ("var/lib/navifleet/agent/checkpoints", 0o750),
    ] {
        assert_eq!(mode(&r(path)), want, "mode of {path}");
    }
    let same = |a: &Path, b: &Path| assert_eq!(std::fs::read(a).unwrap(), std::fs::read(b).unwrap(), "{}", b.display());
    same(&inst.agent, &r("usr/local/bin/navifleet-agent"));
    same(&pki.join("nodes/r7/key.pem"), &r("etc/navifleet/pki/nodes/r7/key.pem"));
    same(&pki.join("nodes/r7/cert.pem"), &r("etc/navifleet/pki/nodes/r7/cert.pem"));
    same(&pki.join("ca.crt"), &r("etc/navifleet/pki/ca.crt"));
    same(&inst.public_key, &r("etc/navifleet/keys/trainer.pub"));
    for unit in ["navifleet-agent.service", "zenohd.service"] {
        same(&ops().join("systemd").join(unit), &r(&format!("etc/systemd/system/{unit}")));
    }
    let read = |p: &str| std::fs::read_to_string(r(p)).unwrap();
    assert!(read("etc/navifleet/navifleet.env").lines().any(|l| l == "NAVIFLEET_DEPLOYMENT=opsfiles"));
    assert!(read("etc/navifleet/zenohd.env").lines().any(|l| l == "ZENOHD_CONFIG=/etc/navifleet/zenoh/robot.json5"));
    // The router config names the installed TLS files, nothing under the PKI folder.
    let router = read("etc/navifleet/zenoh/robot.json5");
    for p in
        ["/etc/navifleet/pki/ca.crt", "/etc/navifleet/pki/nodes/r7/cert.pem", "/etc/navifleet/pki/nodes/r7/key.pem"]
    {
        assert!(router.contains(p), "robot.json5 does not name {p}:\n{router}");
    }
    assert!(!router.contains(&pki.display().to_string()), "robot.json5 still names the PKI folder:\n{router}");
    // The installed config, as the agent reads it.
    let out = run(clean(Command::new(r("usr/local/bin/navifleet-agent")))
        .args(["config", "--config"])
        .arg(r("etc/navifleet/agent.toml")));
    assert!(out.status.success(), "{}", text(&out));
    let effective = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        effective.contains("robot = \"r7\"") && effective.contains("groups = [\"lab\", \"canary\"]"),
        "{effective}"
    );

    // A re-run with the same inputs changes nothing (same inodes, modes, times), and a spooled
    // episode is left alone.
    let spooled = r("var/lib/navifleet/agent/spool/r7-1-0.mcap");
    std::fs::write(&spooled, b"not yet acknowledged").unwrap();
    let before = snapshot(&root);
    let out = inst.install(&inst.args(&root));
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    assert!(t.contains("unchanged") && !t.contains("installed "), "a re-run installed something:\n{t}");
    assert_eq!(snapshot(&root), before, "a re-run changed the tree");

    // An upgrade: a new binary replaces the old one by rename (a new inode: a running agent keeps
    // its file), the config is checked with it, and the spool stays.
    let new_agent = tmp.path().join("navifleet-agent-v2");
    std::fs::write(&new_agent, format!("#!/bin/sh\nexec '{}' \"$@\"\n", inst.agent.display())).unwrap();
    std::fs::set_permissions(&new_agent, std::fs::Permissions::from_mode(0o755)).unwrap();
    let old_inode = std::fs::metadata(r("usr/local/bin/navifleet-agent")).unwrap().ino();
    let out = inst.install_without(&root, "--binary", &["--binary", &new_agent.display().to_string()]);
    assert!(out.status.success(), "{}", text(&out));
    same(&new_agent, &r("usr/local/bin/navifleet-agent"));
    assert_ne!(std::fs::metadata(r("usr/local/bin/navifleet-agent")).unwrap().ino(), old_inode);
    assert_eq!(std::fs::read(&spooled).unwrap(), b"not yet acknowledged");
    assert!(
        std::fs::read_dir(r("usr/local/bin"))
            .unwrap()
            .flatten()
            .all(|e| !e.file_name().to_string_lossy().contains(".tmp")),
        "a temporary file was left behind"
    );

    // Missing or bad inputs: a clear message naming the input, a non-zero exit, nothing staged.
    let fresh = tmp.path().join("fresh");
    std::fs::create_dir(&fresh).unwrap();
    let cases: Vec<(Output, &str)> = vec![
        (inst.install_without(&fresh, "--pki", &[]), "missing --pki"),
        (inst.install_without(&fresh, "--robot", &[]), "missing --robot"),
        (inst.install_without(&fresh, "--trusted-key", &[]), "missing --trusted-key"),
        (inst.install_without(&fresh, "--deployment", &[]), "missing --deployment"),
        (inst.install_without(&fresh, "--robot", &["--robot", "r8"]), "missing robot certificate"),
        (inst.install_without(&fresh, "--groups", &["--groups", "lab,bad group"]), "'bad group'"),
        (
            inst.install_without(&fresh, "--trusted-key", &["--trusted-key", &key.display().to_string()]),
            "not a trainer public key",
        ),
        (
            inst.install_without(&fresh, "--zenoh", &["--zenoh", &tmp.path().join("nope").display().to_string()]),
            "is not a folder",
        ),
    ];
    for (out, want) in cases {
        let t = text(&out);
        assert!(!out.status.success(), "succeeded without {want}:\n{t}");
        assert!(t.contains("install-agent.sh: error:") && t.contains(want), "expected {want:?}:\n{t}");
    }
    assert_eq!(std::fs::read_dir(&fresh).unwrap().count(), 0, "a refused install staged files");

    // --dry-run says what it would do and writes nothing.
    let out = inst.install_without(&fresh, "", &["--dry-run"]);
    let t = text(&out);
    assert!(out.status.success() && t.contains("would install /etc/navifleet/pki/nodes/r7/key.pem"), "{t}");
    assert_eq!(std::fs::read_dir(&fresh).unwrap().count(), 0, "--dry-run wrote files");

    // Uninstall keeps the spool; --purge removes it.
    let uninstall = |extra: &[&str]| {
        run(clean(Command::new(ops().join("install/uninstall-agent.sh"))).arg("--root").arg(&root).args(extra))
    };
    let out = uninstall(&[]);
    assert!(out.status.success(), "{}", text(&out));
    for gone in ["usr/local/bin/navifleet-agent", "etc/navifleet/agent.toml", "etc/navifleet/pki/nodes/r7/key.pem"] {
        assert!(!r(gone).exists(), "{gone} survived uninstall");
    }
    assert_eq!(std::fs::read(&spooled).unwrap(), b"not yet acknowledged", "uninstall touched the spool");
    let out = uninstall(&["--purge"]);
    assert!(out.status.success(), "{}", text(&out));
    assert!(!r("var/lib/navifleet/agent").exists(), "--purge kept the state folder");
    assert!(!r("etc/navifleet").exists(), "uninstall left /etc/navifleet behind");
}

// ---- systemd units ------------------------------------------------------------------------------

/// A parsed unit: section → [(key, value)] in file order (keys repeat: EnvironmentFile=, ...).
type Unit = BTreeMap<String, Vec<(String, String)>>;

/// Parses systemd's unit syntax: `[Section]` headers, `Key=Value` lines, `#`/`;` comments, blank
/// lines, `\` continuations. Anything else is an error naming the line.
fn parse_unit(path: &Path) -> Unit {
    let text = std::fs::read_to_string(path).unwrap();
    let mut unit = Unit::new();
    let mut section: Option<String> = None;
    let mut pending = String::new();
    for (n, raw) in text.lines().enumerate() {
        let line = if pending.is_empty() { raw.trim().to_owned() } else { format!("{pending} {}", raw.trim()) };
        if let Some(cont) = line.strip_suffix('\\') {
            pending = cont.trim_end().to_owned();
            continue;
        }
        pending.clear();
        if line.is_empty() || line.starts_with('#') || line.starts_with(';') {
            continue;
        }
        if let Some(name) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
            assert!(["Unit", "Service", "Install"].contains(&name), "{}:{}: section [{name}]", path.display(), n + 1);
            assert!(!unit.contains_key(name), "{}:{}: [{name}] twice", path.display(), n + 1);
            unit.insert(name.to_owned(), Vec::new());
            section = Some(name.to_owned());
            continue;
        }
        let (k, v) =
            line.split_once('=').unwrap_or_else(|| panic!("{}:{}: not Key=Value: {line}", path.display(), n + 1));
        let k = k.trim();
        assert!(
            !k.is_empty() && k.chars().all(|c| c.is_ascii_alphanumeric()),
            "{}:{}: key {k:?}",
            path.display(),
            n + 1
        );
        let s = section.clone().unwrap_or_else(|| panic!("{}:{}: key outside a section", path.display(), n + 1));
        unit.get_mut(&s).unwrap().push((k.to_owned(), v.trim().to_owned()));
    }
    assert!(pending.is_empty(), "{}: ends in a continuation", path.display());
    unit
}

fn values<'u>(unit: &'u Unit, section: &str, key: &str) -> Vec<&'u str> {
    unit.get(section)
        .map(|kv| kv.iter().filter(|(k, _)| k == key).map(|(_, v)| v.as_str()).collect())
        .unwrap_or_default()
}

fn one<'u>(unit: &'u Unit, section: &str, key: &str, file: &str) -> &'u str {
    let v = values(unit, section, key);
    assert_eq!(v.len(), 1, "{file}: [{section}] {key}= should appear once, found {v:?}");
    v[0]
}

/// systemd time span (`30s`, `5min`, `2min 30s`, a bare number of seconds) in seconds.
fn seconds(span: &str) -> u64 {
    span.split_whitespace()
        .map(|part| {
            let digits: String = part.chars().take_while(char::is_ascii_digit).collect();
            let n: u64 = digits.parse().unwrap_or_else(|_| panic!("time span {span:?}"));
            match &part[digits.len()..] {
                "" | "s" | "sec" => n,
                "min" | "m" => n * 60,
                "h" => n * 3600,
                other => panic!("unit {other:?} in {span:?}"),
            }
        })
        .sum()
}

/// The zenohd binary, if this machine has one: $NAVIFLEET_ZENOHD, ops/install-zenohd.sh's default
/// folder, or PATH.
fn zenohd() -> Option<PathBuf> {
    let candidates = [
        std::env::var_os("NAVIFLEET_ZENOHD").map(PathBuf::from),
        Some(repo().join("target/zenohd-1.10.2/bin/zenohd")),
        std::env::var_os("PATH")
            .and_then(|p| std::env::split_paths(&p).map(|d| d.join("zenohd")).find(|c| c.is_file())),
    ];
    candidates.into_iter().flatten().find(|p| p.is_file())
}

/// The binary a unit's `/usr/local/bin/<name>` stands for on this machine.
fn local_binary(name: &str) -> Option<PathBuf> {
    match name {
        "navifleet-agent" | "navifleet-trainer" | "navifleet-worker" => Some(binary(name)),
        "zenohd" => zenohd(),
        other => panic!("a unit runs /usr/local/bin/{other}, which navifleet does not build"),
    }
}

#[test]
fn systemd_units_parse_and_name_real_binaries_commands_and_settings() {
    let dir = ops().join("systemd");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "service"))
        .collect();
    files.sort();
    let names: Vec<String> = files.iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
    for want in [
        "zenohd.service",
        "navifleet-serve.service",
        "navifleet-train@.service",
        "navifleet-worker.service",
        "navifleet-agent.service",
    ] {
        assert!(names.iter().any(|n| n == want), "ops/systemd lacks {want}");
    }
    let agent_grace_s = {
        let out = run(clean(Command::new(binary("navifleet-agent")))
            .args(["config", "--config"])
            .arg(ops().join("examples/agent.toml")));
        let t = String::from_utf8_lossy(&out.stdout).into_owned();
        let line = t.lines().find(|l| l.starts_with("shutdown_upload_grace_ms")).expect("grace in the agent config");
        line.split('=').nth(1).unwrap().trim().parse::<u64>().unwrap().div_ceil(1000)
    };

    for (path, name) in files.iter().zip(&names) {
        let unit = parse_unit(path);
        let stem = name.trim_end_matches(".service");
        let instance = if stem.ends_with('@') { format!("{stem}%i") } else { stem.to_owned() };
        assert!(!one(&unit, "Unit", "Description", name).is_empty());
        assert_eq!(one(&unit, "Install", "WantedBy", name), "multi-user.target", "{name}");
        for (key, want) in [
            ("User", "navifleet"),
            ("Group", "navifleet"),
            ("Restart", "on-failure"),
            ("NoNewPrivileges", "yes"),
            ("ProtectSystem", "strict"),
            ("ProtectHome", "yes"),
            ("PrivateTmp", "yes"),
            ("ConfigurationDirectory", "navifleet"),
        ] {
            assert_eq!(one(&unit, "Service", key, name), want, "{name}: {key}");
        }
        let env_files = values(&unit, "Service", "EnvironmentFile");
        assert!(
            env_files.contains(&"-/etc/navifleet/navifleet.env"),
            "{name}: no optional navifleet.env: {env_files:?}"
        );
        let own = format!("-/etc/navifleet/{instance}.env");
        assert!(env_files.contains(&own.as_str()), "{name}: no optional {own}: {env_files:?}");
        assert!(
            values(&unit, "Service", "ReadWritePaths").is_empty(),
            "{name}: writable paths beyond its StateDirectory"
        );
        let stop = seconds(one(&unit, "Service", "TimeoutStopSec", name));

        // ExecStart: /usr/local/bin/<binary> <subcommand> <flags>, all of which the binary takes.
        let exec = one(&unit, "Service", "ExecStart", name);
        let words: Vec<String> = exec.split_whitespace().map(|w| w.replace("%i", "run1")).collect();
        let bin_name = words[0].strip_prefix("/usr/local/bin/").unwrap_or_else(|| panic!("{name}: ExecStart {exec}"));
        let Some(bin) = local_binary(bin_name) else {
            eprintln!(
                "note: {name}: no {bin_name} on this machine (ops/install-zenohd.sh): its --help check is skipped"
            );
            continue;
        };
        // zenohd reads ${ZENOHD_CONFIG}: give the flag a value for the help check.
        let args: Vec<String> = words[1..]
            .iter()
            .map(|w| if w.starts_with("${") { "/etc/navifleet/zenoh/router.json5".to_owned() } else { w.clone() })
            .collect();
        let out = run(clean(Command::new(&bin)).args(&args).arg("--help"));
        assert!(out.status.success(), "{name}: `{bin_name} {} --help` failed:\n{}", args.join(" "), text(&out));
        let help = String::from_utf8_lossy(&out.stdout).into_owned();
        for (key, value) in unit["Service"].iter().filter(|(k, _)| k == "Environment") {
            let var = value.split('=').next().unwrap();
            if var.starts_with("NAVIFLEET_") {
                assert!(help.contains(&format!("env: {var}=")), "{name}: {bin_name} {} does not read {var}", words[1]);
            } else {
                assert!(bin_name == "zenohd" && ["RUST_LOG", "ZENOHD_CONFIG"].contains(&var), "{name}: {key}={value}");
            }
        }

        match bin_name {
            "zenohd" => assert!(values(&unit, "Service", "StateDirectory").is_empty(), "zenohd writes nothing"),
            _ => {
                let state = one(&unit, "Service", "StateDirectory", name);
                assert!(state.starts_with("navifleet/"), "{name}: StateDirectory={state}");
                assert_eq!(one(&unit, "Service", "WorkingDirectory", name), format!("/var/lib/{state}"), "{name}");
                let after = one(&unit, "Unit", "After", name);
                let wants = one(&unit, "Unit", "Wants", name);
                assert!(after.contains("zenohd.service") && wants.contains("zenohd.service"), "{name}: local router");
            }
        }
        match stem {
            "navifleet-agent" => {
                // SIGTERM: the episode ends at the next tick, then the upload grace, then the
                // session closes; the unit must not SIGKILL it in the middle.
                assert!(stop >= agent_grace_s + 10, "{name}: TimeoutStopSec {stop}s < grace {agent_grace_s}s + 10s");
                assert_eq!(words[1], "run");
                assert!(exec.contains("--config /etc/navifleet/agent.toml"), "{exec}");
            }
            "navifleet-train@" => {
                assert!(words.iter().any(|w| w == "--resume"), "a restarted run must resume: {exec}");
                assert!(exec.contains("--name %i"), "the run folder is the instance: {exec}");
            }
            "navifleet-serve" => assert!(exec.contains("serve --config /etc/navifleet/trainer.toml"), "{exec}"),
            "navifleet-worker" => assert!(exec.contains("serve --config /etc/navifleet/worker.toml"), "{exec}"),
            "zenohd" => assert!(exec.contains("--config"), "{exec}"),
            other => panic!("unexpected unit {other}"),
        }
    }

    // systemd's own verifier, on copies whose ExecStart points at this machine's binaries.
    let analyze = Command::new("systemd-analyze").arg("--version").output();
    if !analyze.is_ok_and(|o| o.status.success()) {
        eprintln!("note: systemd-analyze is not installed: `systemd-analyze verify` of ops/systemd skipped");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let mut copies = Vec::new();
    for (path, name) in files.iter().zip(&names) {
        let mut text = std::fs::read_to_string(path).unwrap();
        for bin in ["navifleet-agent", "navifleet-trainer", "navifleet-worker", "zenohd"] {
            let local = local_binary(bin).unwrap_or_else(|| {
                eprintln!("note: no zenohd on this machine: verify checks zenohd.service with /bin/true as its binary");
                PathBuf::from("/bin/true")
            });
            text = text.replace(&format!("/usr/local/bin/{bin} "), &format!("{} ", local.display()));
        }
        // A template is verified through one of its instances.
        let copy = tmp.path().join(name.replace("@.", "@run1."));
        std::fs::write(&copy, &text).unwrap();
        if name.contains('@') {
            std::fs::write(tmp.path().join(name), &text).unwrap();
        }
        copies.push(copy);
    }
    let out = run(Command::new("systemd-analyze")
        .arg("verify")
        .args(&copies)
        .env("SYSTEMD_UNIT_PATH", format!("{}:", tmp.path().display())));
    let t = text(&out);
    let ours: Vec<&str> =
        t.lines().filter(|l| names.iter().any(|n| l.contains(n.trim_end_matches(".service")))).collect();
    assert!(out.status.success() && ours.is_empty(), "systemd-analyze verify:\n{t}");
}

// ---- docs/episodes.md ---------------------------------------------------------------------------

/// The fenced block after `marker` in `doc`, with a final newline (as the schema texts end).
fn block_after(doc: &str, marker: &str, fence: &str) -> String {
    let at = doc.find(marker).unwrap_or_else(|| panic!("docs/episodes.md lacks {marker}"));
    let rest = &doc[at + marker.len()..];
    let open = rest.find(fence).unwrap_or_else(|| panic!("no {fence} after {marker}")) + fence.len();
    let body = &rest[open..];
    let close = body.find("\n```").unwrap_or_else(|| panic!("unclosed block after {marker}"));
    format!("{}\n", &body[..close])
}

#[test]
fn the_episode_page_states_the_schemas_and_qos_the_writer_stores() {
    use navifleet_dataset::episode::schemas;
    let doc = std::fs::read_to_string(repo().join("docs/episodes.md")).unwrap();
    for (_, type_name) in schemas::CHANNELS {
        let schema = schemas::schema(type_name).unwrap();
        let marker = format!("<!-- episode-schema: {} -->\n", schema.name);
        let stated = block_after(&doc, &marker, "```text\n");
        assert_eq!(
            stated, schema.text,
            "docs/episodes.md states another {} schema than the writer stores",
            schema.name
        );
    }
    let qos = block_after(&doc, "offered_qos_profiles` with the YAML", "```yaml\n");
    assert_eq!(qos.trim_end(), schemas::offered_qos_profiles(), "the QoS YAML in docs/episodes.md");
    for topic in [
        navifleet_dataset::episode::TOPIC_CAMERA,
        navifleet_dataset::episode::TOPIC_ODOM,
        navifleet_dataset::episode::TOPIC_CMD_VEL,
        navifleet_dataset::episode::TOPIC_POLICY,
        navifleet_dataset::episode::TOPIC_TF,
        navifleet_dataset::episode::TOPIC_CAMERA_INFO,
        navifleet_dataset::episode::TOPIC_WAYPOINTS,
        navifleet_dataset::episode::META_RECORD,
    ] {
        assert!(doc.contains(&format!("`{topic}`")), "docs/episodes.md does not name {topic}");
    }
}

/// The Foxglove layout in docs/ is valid JSON, every panel it lays out is configured, and every
/// topic it names is one an episode file carries.
#[test]
fn the_foxglove_layout_names_only_episode_topics() {
    use navifleet_dataset::episode::*;
    let text = std::fs::read_to_string(repo().join("docs/foxglove-layout.json")).unwrap();
    let layout: serde_json::Value = serde_json::from_str(&text).unwrap();
    let topics = [TOPIC_CAMERA, TOPIC_ODOM, TOPIC_CMD_VEL, TOPIC_POLICY, TOPIC_TF, TOPIC_CAMERA_INFO, TOPIC_WAYPOINTS];
    let configs = layout["configById"].as_object().unwrap();
    fn panels(v: &serde_json::Value, out: &mut Vec<String>) {
        match v {
            serde_json::Value::String(s) => out.push(s.clone()),
            serde_json::Value::Object(o) => {
                for k in ["first", "second"] {
                    if let Some(c) = o.get(k) {
                        panels(c, out);
                    }
                }
            }
            _ => {}
        }
    }
    let mut laid_out = Vec::new();
    panels(&layout["layout"], &mut laid_out);
    assert_eq!(laid_out.len(), configs.len());
    for p in &laid_out {
        assert!(configs.contains_key(p), "{p} is laid out but not configured");
    }
    let mut named = 0;
    for word in text.split('"').filter(|w| w.starts_with('/')) {
        let topic = word.split('.').next().unwrap();
        assert!(topics.contains(&topic), "the layout names {topic}, which no episode carries");
        named += 1;
    }
    assert!(named >= 6, "{named} topics named");
}
