//! Official PyTorch weights in and out, against the parity fixture made with the official code
//! (`../shared/reference/parity`, or `$NAVIFLEET_TORCH_FIXTURE`): import the `.pth` and the
//! `.safetensors`, run the official forward calls, match the official outputs; export back and
//! get the official tensors bit for bit.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use burn::tensor::Device;
use navifleet_policy::PolicyConfig;
use navifleet_policy::torch_state::probe::{Named, probe, read_inputs};
use navifleet_policy::torch_state::{OfficialModel, StateDict, export, import, read_state_dict};

fn fixture() -> Option<PathBuf> {
    let dir = std::env::var_os("NAVIFLEET_TORCH_FIXTURE")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference/parity"));
    if dir.join("model.pth").is_file() {
        return Some(dir);
    }
    let required = std::env::var("NAVIFLEET_REQUIRE_TORCH_FIXTURE").is_ok_and(|v| v == "1");
    assert!(!required, "NAVIFLEET_REQUIRE_TORCH_FIXTURE=1 but there is no parity fixture at {}", dir.display());
    // Written to the stderr handle, not with eprintln!, so the test harness does not swallow it.
    use std::io::Write;
    let _ = writeln!(
        std::io::stderr(),
        "\n!!!!!!!! SKIPPED: no PyTorch parity fixture at {} (set NAVIFLEET_TORCH_FIXTURE to its folder) !!!!!!!!\n",
        dir.display()
    );
    None
}

fn named(path: PathBuf) -> Named {
    read_inputs(&path).unwrap()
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
    official_outputs_on(&Device::flex());
}

/// The same parity on LibTorch (a `--features tch` build; README: the PyTorch setup).
#[cfg(feature = "tch")]
#[test]
fn libtorch_gives_the_official_outputs() {
    official_outputs_on(&navifleet_policy::device::DeviceSpec::Tch.device().unwrap());
}

fn official_outputs_on(device: &Device) {
    let Some(dir) = fixture() else { return };
    let device = device.clone();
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

// ---- Refusals: every bad file is a clear error, and nothing reaches a model. ----

use navifleet_policy::PolicyError;
use navifleet_policy::torch_state::{TorchTensor, to_safetensors};

fn hex(s: &str) -> Vec<u8> {
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
}

/// An official-layout state dict of a freshly initialised reference model (our export), so the
/// refusal tests run without the fixture.
fn official_tensors(device: &Device) -> Vec<(String, TorchTensor)> {
    let model = PolicyConfig::reference().init_model(device).unwrap();
    export(&model, OfficialModel::NaviBridge, None).unwrap()
}

fn import_bytes(dir: &std::path::Path, name: &str, bytes: &[u8], device: &Device) -> Result<(), PolicyError> {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    let (_, state) = read_state_dict(&path)?;
    import(state, OfficialModel::NaviBridge, PolicyConfig::reference().init_model(device).unwrap()).map(|_| ())
}

#[test]
fn exported_reference_weights_import_back_and_bad_variants_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let good = official_tensors(&device);
    assert_eq!(good.len(), 651);
    import_bytes(dir.path(), "good.safetensors", &to_safetensors(&good).unwrap(), &device).unwrap();

    // nn.DataParallel's prefix is accepted.
    let prefixed: Vec<_> = good.iter().map(|(k, t)| (format!("module.{k}"), t.clone())).collect();
    import_bytes(dir.path(), "dp.safetensors", &to_safetensors(&prefixed).unwrap(), &device).unwrap();

    // A renamed key: the official name is missing and the new one unexpected, both by name.
    let mut renamed = good.clone();
    renamed[3].0 = "vision_encoder.obs_encoder._bn0.gamma".into();
    let e = import_bytes(dir.path(), "renamed.safetensors", &to_safetensors(&renamed).unwrap(), &device).unwrap_err();
    let text = e.to_string();
    assert!(matches!(e, PolicyError::TensorMismatch { .. }), "{text}");
    assert!(text.contains(&good[3].0) && text.contains("_bn0.gamma"), "{text}");

    // A wrong shape names the key and both shapes.
    let mut reshaped = good.clone();
    let (key, t) = &mut reshaped[0];
    t.shape = vec![t.shape[1], t.shape[0], t.shape[2], t.shape[3]];
    let key = key.clone();
    let text = import_bytes(dir.path(), "shape.safetensors", &to_safetensors(&reshaped).unwrap(), &device)
        .unwrap_err()
        .to_string();
    assert!(text.contains(&format!("{key}: file [3, 32, 3, 3] vs official [32, 3, 3, 3]")), "{text}");

    // A missing tensor.
    let text = import_bytes(dir.path(), "missing.safetensors", &to_safetensors(&good[1..]).unwrap(), &device)
        .unwrap_err()
        .to_string();
    assert!(text.contains(&good[0].0), "{text}");

    // A float16 tensor.
    let half: Vec<u8> = vec![0; 2 * 4];
    let views =
        vec![("x".to_string(), safetensors::tensor::TensorView::new(safetensors::Dtype::F16, vec![4], &half).unwrap())];
    let text = import_bytes(dir.path(), "half.safetensors", &safetensors::serialize(views, None).unwrap(), &device)
        .unwrap_err()
        .to_string();
    assert!(text.contains("F16") && text.contains("float32"), "{text}");

    // A truncated file.
    let bytes = to_safetensors(&good).unwrap();
    let text = import_bytes(dir.path(), "cut.safetensors", &bytes[..bytes.len() / 2], &device).unwrap_err().to_string();
    assert!(text.contains("not a safetensors file"), "{text}");
    // Not a state dict container at all.
    let text = import_bytes(dir.path(), "text.pth", b"hello, world", &device).unwrap_err().to_string();
    assert!(text.contains("neither a torch.save file"), "{text}");
}

#[test]
fn pickles_that_are_not_state_dicts_are_refused_and_nothing_runs() {
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let marker = std::path::Path::new("/tmp/pwned");
    let _ = std::fs::remove_file(marker);
    // pickle.dumps(obj, protocol=2) of: a list; an object whose __reduce__ calls
    // os.system("echo pwned > /tmp/pwned"); a dict of plain numbers.
    let cases = [
        ("list.pth", "80025d7100284b014b024b03652e", "found list"),
        (
            "system.pth",
            "800263706f7369780a73797374656d0a710058170000006563686f2070776e6564203e202f746d702f70776e656471018571025271032e",
            "posix.system",
        ),
        (
            "config.pth",
            "80027d710028580500000065706f636871014b0358020000006c727102473fb999999999999a752e",
            "without tensors",
        ),
    ];
    for (name, bytes, says) in cases {
        let e = import_bytes(dir.path(), name, &hex(bytes), &device).unwrap_err();
        let text = e.to_string();
        assert!(matches!(e, PolicyError::TorchFile { .. }), "{name}: {text}");
        assert!(text.contains("not a state dict") && text.contains(says), "{name}: {text}");
    }
    assert!(!marker.exists(), "reading a pickle ran its code");
}

#[test]
fn a_cut_off_official_pth_is_refused() {
    let Some(dir) = fixture() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(dir.join("model.pth")).unwrap();
    for cut in [bytes.len() / 3, bytes.len() - 100] {
        let e = import_bytes(tmp.path(), "cut.pth", &bytes[..cut], &Device::flex()).unwrap_err();
        assert!(matches!(e, PolicyError::TorchFile { .. }), "{e}");
    }
}

#[test]
fn nomad_state_dicts_have_no_states_head() {
    let device = Device::flex();
    let nomad: StateDict =
        official_tensors(&device).into_iter().filter(|(k, _)| !k.starts_with("states_pred_net.")).collect();
    assert_eq!(nomad.len(), 645);
    let mut cfg = PolicyConfig::reference();
    cfg.method = navifleet_policy::Method::Ddpm;
    let imported = import(nomad.clone(), OfficialModel::Nomad, cfg.init_model(&device).unwrap()).unwrap();
    let back = export(&imported.model, OfficialModel::Nomad, Some(&imported.carried)).unwrap();
    assert_eq!(back.len(), 645);
    assert!(back.iter().all(|(k, t)| nomad[k] == *t), "NoMaD round trip");
    // A NaviBridge file is not a NoMaD one (and the other way round), by name.
    let full: StateDict = official_tensors(&device).into_iter().collect();
    let e = import(full, OfficialModel::Nomad, cfg.init_model(&device).unwrap()).unwrap_err().to_string();
    assert!(e.contains("states_pred_net.network.0.weight"), "{e}");
    let e = import(nomad, OfficialModel::NaviBridge, cfg.init_model(&device).unwrap()).unwrap_err().to_string();
    assert!(e.contains("missing") && e.contains("states_pred_net.network.4.bias"), "{e}");
}

#[test]
fn a_float16_pth_is_refused() {
    let Some(dir) = fixture() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let half = tmp.path().join("half.pth");
    // The official file with its storages declared HalfStorage: what torch.save writes for
    // `model.half().state_dict()`, up to the bytes (which are never reached).
    let script = r#"
import sys, zipfile
src, dst = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(src) as z, zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED) as out:
    for info in z.infolist():
        d = z.read(info.filename)
        if info.filename.endswith("data.pkl"):
            d = d.replace(b"ctorch\nFloatStorage\n", b"ctorch\nHalfStorage\n")
        out.writestr(info.filename, d)
"#;
    let status = std::process::Command::new("python3")
        .args(["-c", script])
        .arg(dir.join("model.pth"))
        .arg(&half)
        .status()
        .expect("python3 runs");
    assert!(status.success());
    let e = read_state_dict(&half).unwrap_err().to_string();
    assert!(e.contains("float16") && e.contains("only float32"), "{e}");
}

#[test]
fn a_small_preset_model_has_no_official_layout() {
    let model = PolicyConfig::small().init_model(&Device::flex()).unwrap();
    let e = export(&model, OfficialModel::NaviBridge, None).unwrap_err().to_string();
    assert!(e.contains("not the reference architecture") || e.contains("has no parameter"), "{e}");
}

#[test]
fn the_official_cvae_layout_loads_into_our_cvae() {
    use burn::tensor::Tensor;
    use navifleet_policy::torch_state::import_cvae;
    let device = Device::flex();
    let cfg = PolicyConfig::small();
    let source = cfg.init_cvae(&device).unwrap();
    // The official file: {"net": VAEConditionalMLP.state_dict(), "ema": …}, Linears at the
    // Sequential's even indices, weights [out, in].
    let mut state = StateDict::new();
    for (net, mlp) in [("encoder", &source.encoder), ("decoder", &source.decoder)] {
        for (i, layer) in mlp.model.iter().enumerate() {
            let w = layer.weight.val();
            let [d_in, d_out] = w.dims();
            let data = w.transpose().into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
            state.insert(format!("net.{net}.model.{}.weight", 2 * i), TorchTensor { shape: vec![d_out, d_in], data });
            let b = layer.bias.as_ref().unwrap().val().into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
            state.insert(format!("net.{net}.model.{}.bias", 2 * i), TorchTensor { shape: vec![d_out], data: b });
        }
    }
    state.insert("ema.shadow_params.0".into(), TorchTensor { shape: vec![1], data: vec![0.0] });
    let loaded = import_cvae(state.clone(), cfg.init_cvae(&device).unwrap()).unwrap();
    let cond = Tensor::<2>::ones([2, cfg.prior.cvae.condition_dim(&cfg)], &device);
    let z = Tensor::<2>::ones([2, cfg.prior.cvae.latent_dim], &device) * 0.3;
    let diff: f32 =
        (source.sample(cond.clone(), z.clone()).unwrap() - loaded.sample(cond, z).unwrap()).abs().max().into_scalar();
    assert_eq!(diff, 0.0, "the same weights give the same prior samples");
    // An extra layer, or a missing one, is refused by name.
    let mut extra = state.clone();
    extra.insert("net.decoder.model.8.weight".into(), TorchTensor { shape: vec![1, 1], data: vec![0.0] });
    let e = import_cvae(extra, cfg.init_cvae(&device).unwrap()).unwrap_err().to_string();
    assert!(e.contains("decoder.model.8.weight") || e.contains("decoder.model.4"), "{e}");
    let mut missing = state;
    missing.remove("net.encoder.model.0.bias");
    let e = import_cvae(missing, cfg.init_cvae(&device).unwrap()).unwrap_err().to_string();
    assert!(e.contains("encoder.model.0.bias"), "{e}");
}

#[test]
fn probe_refuses_inputs_of_the_wrong_shape() {
    let device = Device::flex();
    let cfg = PolicyConfig::small();
    let model = cfg.init_model(&device).unwrap();
    let [w, h] = cfg.image_size;
    let t = |shape: Vec<usize>| TorchTensor { data: vec![0.5; shape.iter().product()], shape };
    let mut inputs = Named::new();
    inputs.insert("obs_img_raw".into(), t(vec![1, 12, h, w]));
    inputs.insert("goal_img_raw".into(), t(vec![1, 3, h, w]));
    inputs.insert("input_goal_mask".into(), t(vec![1]));
    inputs.insert("x".into(), t(vec![1, 8, 2]));
    inputs.insert("t".into(), t(vec![1]));
    assert_eq!(probe(&model, &inputs, &device).unwrap().len(), 6);
    for (name, shape) in
        [("x", vec![1, 6, 2]), ("t", vec![2]), ("obs_img_raw", vec![1, 9, h, w]), ("goal_img_raw", vec![1, 3, 8])]
    {
        let mut bad = inputs.clone();
        bad.insert(name.into(), t(shape));
        assert!(probe(&model, &bad, &device).is_err(), "{name}");
    }
    let mut missing = inputs;
    missing.remove("t");
    assert!(probe(&model, &missing, &device).unwrap_err().to_string().contains("input t is missing"));
}
