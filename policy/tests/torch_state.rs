//! Official PyTorch weights in and out, against the parity fixture made with the official code
//! (`../shared/reference/parity`, or `$NAVIFLEET_TORCH_FIXTURE`): import the `.pth` and the
//! `.safetensors`, run the official forward calls, match the official outputs; export back and
//! get the official tensors bit for bit.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use burn::tensor::Device;
use navifleet_policy::PolicyConfig;
use navifleet_policy::torch_state::probe::{Named, parse_inputs, probe};
use navifleet_policy::torch_state::{OfficialModel, StateDict, export, import, read_state_dict};

fn fixture() -> Option<PathBuf> {
    let dir = std::env::var_os("NAVIFLEET_TORCH_FIXTURE")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference/parity"));
    if dir.join("model.pth").is_file() {
        Some(dir)
    } else {
        eprintln!("SKIPPED: no parity fixture at {} (set NAVIFLEET_TORCH_FIXTURE)", dir.display());
        None
    }
}

fn named(path: PathBuf) -> Named {
    parse_inputs(&path, &std::fs::read(&path).unwrap()).unwrap()
}

fn import_file(path: PathBuf, device: &Device) -> navifleet_policy::torch_state::Imported {
    let (_, state) = read_state_dict(&path).unwrap();
    let model = PolicyConfig::reference().init_model(device).unwrap();
    import(state, OfficialModel::NaviBridge, model).unwrap()
}

/// `|ours − theirs| ≤ rtol·|theirs| + atol` everywhere.
fn assert_close(name: &str, ours: &Named, theirs: &Named, key: &str, rtol: f32, atol: f32) {
    let (a, b) = (&ours[name], &theirs[key]);
    assert_eq!(a.shape, b.shape, "{name} vs {key}");
    let mut worst = 0.0f32;
    for (x, y) in a.data.iter().zip(&b.data) {
        let excess = (x - y).abs() - (rtol * y.abs() + atol);
        worst = worst.max(excess);
        assert!(excess <= 0.0, "{name} vs {key}: {x} vs {y}");
    }
    let max_abs = a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    eprintln!("{name} vs {key}: max |diff| {max_abs:e}");
}

#[test]
fn the_official_pth_and_safetensors_give_the_official_outputs() {
    let Some(dir) = fixture() else { return };
    let device = Device::flex();
    let inputs = named(dir.join("inputs.safetensors"));
    let outputs = named(dir.join("outputs.safetensors"));
    for file in ["model.pth", "model.safetensors"] {
        let imported = import_file(dir.join(file), &device);
        let ours = probe(&imported.model, &inputs, &device).unwrap();
        for name in ["c", "dist", "unet_out", "c_goalmasked", "states0", "states1"] {
            assert_close(name, &ours, &outputs, &format!("{name}_nofastpath"), 1e-5, 1e-5);
            assert_close(name, &ours, &outputs, name, 0.0, 1e-4);
        }
        // The raw images, normalised here, give the same.
        let mut raw = inputs.clone();
        raw.remove("obs_img");
        raw.remove("goal_img");
        let from_raw = probe(&imported.model, &raw, &device).unwrap();
        assert_close("c", &from_raw, &outputs, "c_nofastpath", 1e-5, 1e-5);
    }
}

#[test]
fn official_to_ours_to_official_is_the_identity() {
    let Some(dir) = fixture() else { return };
    let device = Device::flex();
    let (_, original): (_, StateDict) = read_state_dict(&dir.join("model.pth")).unwrap();
    let imported = import_file(dir.join("model.pth"), &device);
    let exported = export(&imported.model, OfficialModel::NaviBridge, Some(&imported.carried)).unwrap();
    assert_eq!(exported.len(), original.len());
    for (key, t) in &exported {
        let o = &original[key];
        assert_eq!(t.shape, o.shape, "{key}");
        let same = t.data.iter().zip(&o.data).all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same, "{key} differs after the round trip");
    }
    // And the pth and safetensors files hold the same tensors.
    let (_, st) = read_state_dict(&dir.join("model.safetensors")).unwrap();
    assert_eq!(st, original);
}
