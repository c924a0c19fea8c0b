//! Official PyTorch checkpoints through the command line, as a user brings one: `import-torch`
//! signs it into a store (or writes a folder), `checkpoints` lists it, `infer` runs it,
//! `export-torch` gives the official state dict back — read by the `safetensors` Python package
//! and equal to what went in —, and a bad file is refused with its reason and leaves nothing
//! behind. The state dict is the official layout of a freshly initialised reference model
//! (`policy/tests/torch_state.rs` checks the parity fixture made with the official code).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Output};

use burn::tensor::Device;
use navifleet_policy::PolicyConfig;
use navifleet_policy::torch_state::{OfficialModel, TorchTensor, export, to_safetensors};
use navifleet_tests::binary;

fn run(bin: &str, args: &[&str], dir: &Path) -> Output {
    Command::new(binary(bin)).args(args).current_dir(dir).output().unwrap()
}

fn ok(out: Output) -> String {
    assert!(out.status.success(), "{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

fn store_ids(dir: &Path) -> Vec<String> {
    let text = ok(run("navifleet-trainer", &["checkpoints", "--store", "store"], dir));
    text.lines().skip(2).filter_map(|l| l.split('|').nth(1)).map(|s| s.trim().to_string()).collect()
}

fn python_ok() -> bool {
    let ok =
        Command::new("python3").args(["-c", "import safetensors, numpy"]).output().is_ok_and(|o| o.status.success());
    assert!(
        ok || std::env::var("NAVIFLEET_REQUIRE_PY").map_or(true, |v| v != "1"),
        "NAVIFLEET_REQUIRE_PY=1 but python3 with safetensors and numpy is missing"
    );
    ok
}

#[test]
fn an_official_state_dict_is_imported_run_exported_and_bad_ones_leave_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let device = Device::flex();
    let official: Vec<(String, TorchTensor)> =
        export(&PolicyConfig::reference().init_model(&device).unwrap(), OfficialModel::NaviBridge, None).unwrap();
    std::fs::write(dir.join("official.safetensors"), to_safetensors(&official).unwrap()).unwrap();
    ok(run("navifleet-trainer", &["keygen", "--out", "trainer.key"], dir));

    // Into the store, signed; listed like any checkpoint.
    let text = ok(run(
        "navifleet-trainer",
        &["import-torch", "--state-dict", "official.safetensors", "--store", "store"],
        dir,
    ));
    assert!(text.contains("651 read") && text.contains("sha256"), "{text}");
    let ids = store_ids(dir);
    assert_eq!(ids.len(), 1, "{ids:?}");

    // Back out: the official key names and layouts, every tensor bit for bit.
    ok(run(
        "navifleet-trainer",
        &["export-torch", "--checkpoint", &ids[0], "--store", "store", "--out", "back.safetensors"],
        dir,
    ));
    if python_ok() {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests-py/read_torch_export.py");
        let out = Command::new("python3")
            .arg(script)
            .args(["back.safetensors", "official.safetensors"])
            .current_dir(dir)
            .output()
            .unwrap();
        assert_eq!(ok(out).trim(), "ok 651");
    }

    // The folder form and `infer` on both: the same outputs.
    ok(run("navifleet-trainer", &["import-torch", "--state-dict", "official.safetensors", "--out", "folder"], dir));
    let b = 2;
    let raw = |n: usize, seed: u32| -> Vec<f32> {
        (0..n).map(|i| (((i as u32).wrapping_mul(2654435761) ^ seed) % 1000) as f32 / 1000.0).collect()
    };
    let inputs = vec![
        ("obs_img_raw".to_string(), TorchTensor { shape: vec![b, 12, 96, 96], data: raw(b * 12 * 96 * 96, 1) }),
        ("goal_img_raw".to_string(), TorchTensor { shape: vec![b, 3, 96, 96], data: raw(b * 3 * 96 * 96, 2) }),
        ("input_goal_mask".to_string(), TorchTensor { shape: vec![b], data: vec![0.0, 1.0] }),
        ("x".to_string(), TorchTensor { shape: vec![b, 8, 2], data: raw(b * 16, 3) }),
        ("t".to_string(), TorchTensor { shape: vec![b], data: vec![-89.16874, 10.0] }),
    ];
    std::fs::write(dir.join("inputs.safetensors"), to_safetensors(&inputs).unwrap()).unwrap();
    let text = ok(run(
        "navifleet-worker",
        &["infer", "--checkpoint", "folder", "--inputs", "inputs.safetensors", "--out", "a.safetensors"],
        dir,
    ));
    assert!(text.contains("unet_out [2, 8, 2]") && text.contains("c [2, 256]"), "{text}");
    ok(run(
        "navifleet-worker",
        &[
            "infer",
            "--checkpoint",
            &ids[0],
            "--store",
            "store",
            "--inputs",
            "inputs.safetensors",
            "--out",
            "b.safetensors",
        ],
        dir,
    ));
    assert_eq!(std::fs::read(dir.join("a.safetensors")).unwrap(), std::fs::read(dir.join("b.safetensors")).unwrap());

    // A wrong key: refused by name, the store unchanged, no folder written.
    let mut bad = official.clone();
    bad[10].0 = format!("{}_renamed", bad[10].0);
    std::fs::write(dir.join("bad.safetensors"), to_safetensors(&bad).unwrap()).unwrap();
    for dest in [["--store", "store"], ["--out", "bad-folder"]] {
        let out = run("navifleet-trainer", &["import-torch", "--state-dict", "bad.safetensors", dest[0], dest[1]], dir);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(&official[10].0) && err.contains("_renamed"), "{err}");
    }
    assert_eq!(store_ids(dir), ids);
    assert!(!dir.join("bad-folder").exists());
    // A CVAE prior needs the CVAE file.
    let out = run(
        "navifleet-trainer",
        &["import-torch", "--state-dict", "official.safetensors", "--prior", "cvae", "--store", "store"],
        dir,
    );
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--cvae"));

    // Fine-tuning starts from the imported weights like from any checkpoint (two steps of the
    // reference network on simulator episodes; its checkpoint names the import as parent).
    let dirs = navifleet_tests::episode_groups(2, 2);
    std::fs::create_dir_all(dir.join("fleet/r1")).unwrap();
    for e in
        std::fs::read_dir(&dirs[1]).unwrap().flatten().filter(|e| e.path().extension().is_some_and(|x| x == "mcap"))
    {
        std::fs::copy(e.path(), dir.join("fleet/r1").join(e.file_name())).unwrap();
    }
    let config = format!(
        "[run]\nname = \"base\"\nout_dir = \"{out}\"\n[model]\npreset = \"reference\"\n[train]\nmax_steps = 2\nseed = 3\n\
         log_every_steps = 1\nstate_every_steps = 2\npublish_every_steps = 2\npublish_every_epochs = 0\n[loader]\nbatch_size = 2\n\
         [data]\nsource = \"local\"\nlocal = [{base:?}]\n[checkpoint]\nkey = {key:?}\n",
        out = dir.join("runs").display(),
        base = dirs[0].display().to_string(),
        key = dir.join("trainer.key").display().to_string(),
    );
    std::fs::write(dir.join("trainer.toml"), config).unwrap();
    let endpoint = navifleet_tests::free_endpoint();
    let text = ok(run(
        "navifleet-trainer",
        &["finetune", "--config", "trainer.toml", "--name", "ft", "--fleet-dir", "fleet", "--from", &ids[0][..12]]
            .into_iter()
            .chain(["--from-store", "store", "--mix", "fleet=0.3,base=0.7", "--listen", &endpoint, "--no-connect"])
            .collect::<Vec<_>>(),
        dir,
    ));
    assert!(text.contains(&format!("fine-tune of {}", ids[0])) && text.contains("last checkpoint: "), "{text}");

    // NoMaD: 645 tensors, the DDPM method; as a bridge initialisation on request.
    let nomad: Vec<_> = official.iter().filter(|(k, _)| !k.starts_with("states_pred_net.")).cloned().collect();
    std::fs::write(dir.join("nomad.safetensors"), to_safetensors(&nomad).unwrap()).unwrap();
    let text = ok(run(
        "navifleet-trainer",
        &["import-torch", "--state-dict", "nomad.safetensors", "--model", "nomad", "--out", "nomad"],
        dir,
    ));
    assert!(text.contains("method Ddpm"), "{text}");
    let text = ok(run(
        "navifleet-trainer",
        &[
            "import-torch",
            "--state-dict",
            "nomad.safetensors",
            "--model",
            "nomad",
            "--method",
            "bridge",
            "--out",
            "nomad-bridge",
        ],
        dir,
    ));
    assert!(text.contains("method Bridge"), "{text}");
    let text = ok(run(
        "navifleet-trainer",
        &["export-torch", "--checkpoint", "nomad", "--out", "nomad-back.safetensors"],
        dir,
    ));
    assert!(text.contains("645 tensors"), "{text}");
}

/// The parity fixture (`../shared/reference/parity`, or `$NAVIFLEET_TORCH_FIXTURE`), if present.
fn fixture() -> Option<std::path::PathBuf> {
    let dir = std::env::var_os("NAVIFLEET_TORCH_FIXTURE")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference/parity"));
    if dir.join("model.pth").is_file() {
        return Some(dir);
    }
    assert!(
        std::env::var("NAVIFLEET_REQUIRE_TORCH_FIXTURE").map_or(true, |v| v != "1"),
        "NAVIFLEET_REQUIRE_TORCH_FIXTURE=1 but there is no parity fixture at {}",
        dir.display()
    );
    use std::io::Write;
    let _ =
        writeln!(std::io::stderr(), "\n!!!!!!!! SKIPPED: no PyTorch parity fixture at {} !!!!!!!!\n", dir.display());
    None
}

#[test]
fn the_official_pth_through_import_torch_and_infer_gives_the_official_outputs() {
    let Some(fixture) = fixture() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let pth = fixture.join("model.pth").display().to_string();
    ok(run("navifleet-trainer", &["import-torch", "--state-dict", &pth, "--out", "official"], dir));
    let inputs = fixture.join("inputs.safetensors").display().to_string();
    ok(run(
        "navifleet-worker",
        &["infer", "--checkpoint", "official", "--inputs", &inputs, "--out", "ours.safetensors"],
        dir,
    ));
    let read = |p: &Path| navifleet_policy::torch_state::probe::read_inputs(p).unwrap();
    let (ours, theirs) = (read(&dir.join("ours.safetensors")), read(&fixture.join("outputs.safetensors")));
    for name in ["c", "dist", "unet_out", "c_goalmasked", "states0", "states1"] {
        let (a, b) = (&ours[name], &theirs[&format!("{name}_nofastpath")]);
        assert_eq!(a.shape, b.shape, "{name}");
        for (x, y) in a.data.iter().zip(&b.data) {
            assert!((x - y).abs() <= 1e-5 * y.abs() + 1e-5, "{name}: {x} vs {y}");
        }
    }
}
