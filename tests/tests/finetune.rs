//! `finetune` end to end on local files: a base run publishes a checkpoint; the fine-tune starts
//! from its weights, trains on fleet episodes mixed with the base data, and publishes checkpoints
//! whose manifests name the base checkpoint as their parent. Bad requests fail with one clear
//! error line and leave no run behind.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use navifleet_protocol::CheckpointId;
use navifleet_protocol::transfer::CheckpointStore;
use navifleet_tests::{Proc, binary, episode_groups, free_endpoint};

fn config(dir: &Path, base: &Path) -> PathBuf {
    let text = format!(
        r#"[run]
name = "base"
out_dir = "{out}"

[model]
preset = "small"

[train]
epochs = 1000
max_steps = 6
seed = 3
log_every_steps = 1
state_every_steps = 3
publish_every_steps = 6
publish_every_epochs = 0

[loader]
batch_size = 4
seed = 2

[data]
source = "local"
local = ["{base}"]

[checkpoint]
key = "{key}"
"#,
        out = dir.join("runs").display(),
        base = base.display(),
        key = dir.join("trainer.key").display(),
    );
    let path = dir.join("trainer.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn trainer(name: &str, args: &[&str], logs: &Path) -> (bool, String) {
    let args: Vec<String> = args.iter().map(|s| s.to_string()).collect();
    let mut p = Proc::spawn(name, &binary("navifleet-trainer"), &args, logs);
    let status = p.wait_timeout(Duration::from_secs(600)).expect("the trainer finishes");
    (status.success(), std::fs::read_to_string(logs.join(format!("{name}.log"))).unwrap())
}

fn last_checkpoint(out: &str) -> String {
    out.lines().find_map(|l| l.strip_prefix("last checkpoint: ")).expect("a checkpoint was published").to_owned()
}

#[test]
fn a_finetune_starts_from_the_checkpoint_and_trains_on_fleet_episodes() {
    let _guard = navifleet_tests::exclusive();
    let dirs = episode_groups(2, 4);
    let tmp = tempfile::tempdir().unwrap();
    let logs = tmp.path();
    let key = tmp.path().join("trainer.key");
    assert!(Command::new(binary("navifleet-trainer")).args(["keygen", "--out"]).arg(&key).status().unwrap().success());

    // "Fleet" episodes, laid out as ingest stores them: <dir>/<robot>/<file>. Two of them: fewer
    // samples than 30 % of an epoch, so every fleet sample is taken and the base subsampled.
    let fleet = tmp.path().join("fleet");
    std::fs::create_dir_all(fleet.join("r1")).unwrap();
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dirs[1])
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    let fleet_files = 2;
    for f in &files[..fleet_files] {
        std::fs::copy(f, fleet.join("r1").join(f.file_name().unwrap())).unwrap();
    }

    let cfg = config(tmp.path(), &dirs[0]);
    let cfg_s = cfg.display().to_string();
    let ep = free_endpoint();
    let net = ["--listen", ep.as_str(), "--no-connect"];
    let (ok, out) = trainer("base", &[&["train", "--config", &cfg_s][..], &net].concat(), logs);
    assert!(ok, "{out}");
    let parent = last_checkpoint(&out);

    // Refusals: an unknown checkpoint, a selection nothing matches, a bad rule.
    let fleet_s = fleet.display().to_string();
    let ft = |name: &str, extra: &[&str]| {
        let mut a = vec!["finetune", "--config", &cfg_s, "--name", name, "--fleet-dir", &fleet_s];
        a.extend_from_slice(extra);
        a.extend_from_slice(&net);
        a.into_iter().map(str::to_owned).collect::<Vec<_>>()
    };
    for (name, extra, want) in [
        ("bad1", vec!["--from", "ffff"], "no checkpoint ffff"),
        ("bad2", vec!["--from", &parent[..12], "--select", "intervention"], "no fleet episode"),
        ("bad3", vec!["--from", &parent[..12], "--select", "lucky"], "--select `lucky`"),
        ("bad4", vec!["--from", &parent[..12], "--mix", "fleet=0.3,robots=0.7"], "group `robots`"),
    ] {
        let a = ft(name, &extra);
        let (ok, out) = trainer(name, &a.iter().map(String::as_str).collect::<Vec<_>>(), logs);
        assert!(!ok && out.contains(want), "{name}: {out}");
        assert!(!tmp.path().join("runs").join(name).join("finetune.json").exists(), "{name} left a run");
    }

    // The fine-tune: 30 % fleet, from a prefix of the base checkpoint's id.
    let a = ft("ft", &["--from", &parent[..16], "--mix", "fleet=0.3,base=0.7"]);
    let (ok, out) = trainer("ft", &a.iter().map(String::as_str).collect::<Vec<_>>(), logs);
    assert!(ok, "{out}");
    assert!(out.contains(&format!("fine-tune of {parent} on {fleet_files} of {fleet_files} fleet episodes")), "{out}");
    // The loader's mix: every fleet sample, and base subsampled to 70 %.
    let mix_line = |group: &str| {
        out.lines().find(|l| l.contains("fine-tune mix") && l.contains(&format!("group={group}"))).unwrap().to_owned()
    };
    let field = |line: &str, f: &str| -> u64 {
        let at = line.find(&format!("{f}=")).unwrap() + f.len() + 1;
        line[at..].split(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap()
    };
    let (fl, base) = (mix_line("fleet"), mix_line("base"));
    assert!(field(&fl, "available") > 0 && field(&fl, "per_epoch") == field(&fl, "available"), "{fl}");
    let (fleet_n, base_n) = (field(&fl, "per_epoch") as f64, field(&base, "per_epoch") as f64);
    assert!((fleet_n / (fleet_n + base_n) - 0.3).abs() < 0.01, "{fl} / {base}");

    // Lineage: the first checkpoint of the fine-tune names the base checkpoint as its parent.
    let store = CheckpointStore::open(tmp.path().join("runs/ft/checkpoints")).unwrap();
    let manifests = store.list().unwrap();
    assert!(!manifests.is_empty());
    let child = CheckpointId::new(last_checkpoint(&out).as_str()).unwrap();
    let m = store.manifest(&child).unwrap();
    assert_eq!(m.content.parent.as_ref().map(|p| p.to_string()), Some(parent.clone()));
    assert_ne!(child.to_string(), parent, "it trained");
    // The frozen selection is the run's provenance.
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(tmp.path().join("runs/ft/finetune.json")).unwrap()).unwrap();
    assert_eq!(record["parent"], parent.as_str());
    assert_eq!(record["fleet"].as_array().unwrap().len(), fleet_files);
    assert!(record["fleet"].as_array().unwrap().iter().all(|e| e["selected"] == true && e["robot"].is_null()));

    // Starting it again without --resume is refused; --resume continues it.
    let (ok, out2) = trainer("ft-again", &a.iter().map(String::as_str).collect::<Vec<_>>(), logs);
    assert!(!ok && out2.contains("already holds a fine-tune"), "{out2}");
    // ... and so is continuing it as a plain run, which would drop its mix.
    let plain: Vec<&str> =
        ["train", "--config", &cfg_s, "--name", "ft", "--resume"].into_iter().chain(net.iter().copied()).collect();
    let (ok, out3) = trainer("ft-as-train", &plain, logs);
    assert!(!ok && out3.contains("holds a fine-tune; continue it with"), "{out3}");
}
