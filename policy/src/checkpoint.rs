//! Policy checkpoint I/O: weights as safetensors (burn-store) plus a JSON sidecar with the model
//! configuration, action statistics and default prior.
//!
//! Loading is strict: a file whose tensors do not match the model exactly (missing, unexpected or
//! wrongly shaped) is refused with the lists. Records trained on an autodiff device load into a
//! plain inference device unchanged. Writes are atomic (temp file, fsync, rename, fsync dir) so a
//! crash never leaves a half-written checkpoint under the final name.
//!
//! For distribution a policy is also one byte string, the *policy blob* ([`encode_policy_blob`],
//! [`decode_policy_blob`]): the same three files as named sections in a small container, so a
//! checkpoint travels and is content-addressed (sha256) as a single object and loads without
//! touching the disk. The container is `b"NFPOLICY"`, a u32 version, a u32 section count, then per
//! section a u16 name length, the UTF-8 name and a u64 length (all little-endian), then the
//! section bytes in order. Decoding checks every length against the bytes actually present
//! before allocating.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::config::{PolicyConfig, PriorKind};
use crate::error::{PolicyError, Result};
use crate::inference::Policy;
use crate::model::NaviBridge;
use crate::prior::cvae::Cvae;

/// Version of the sidecar / directory layout; bumped on incompatible changes.
pub const FORMAT_VERSION: u32 = 1;
/// The network's weights inside a policy directory.
pub const MODEL_FILE: &str = "model.safetensors";
/// The CVAE prior's weights, when present.
pub const CVAE_FILE: &str = "cvae.safetensors";
/// The JSON sidecar.
pub const SIDECAR_FILE: &str = "policy.json";
/// The official tensors an imported PyTorch state dict holds beyond our parameters (its dead
/// `_fc` and `sa_layer` tensors and the `pos_enc` buffer), kept so `export-torch` gives the
/// imported file's tensors back exactly; absent for policies trained here.
pub const CARRIED_FILE: &str = "torch_carried.safetensors";

/// What travels beside the weights so they are never loaded into a model of another shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySidecar {
    /// [`FORMAT_VERSION`] at write time.
    pub format_version: u32,
    /// The full model configuration (includes the action statistics).
    pub config: PolicyConfig,
    /// The prior the policy was trained with and uses by default.
    pub prior: PriorKind,
    /// Whether a CVAE file accompanies the model.
    pub has_cvae: bool,
    /// Where the weights came from when they were not trained by navifleet (an imported PyTorch
    /// file: its name, sha256 and network), so a rolled-out policy can be traced to its source.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin: Option<String>,
}

impl PolicySidecar {
    /// Parses and checks a sidecar.
    pub fn from_json(bytes: &[u8], path: &Path) -> Result<Self> {
        let err = |reason: String| PolicyError::Sidecar { path: path.to_path_buf(), reason };
        let s: Self = serde_json::from_slice(bytes).map_err(|e| err(e.to_string()))?;
        if s.format_version != FORMAT_VERSION {
            return Err(err(format!(
                "format version {} is not supported by this build (expects {FORMAT_VERSION}); re-export the checkpoint with a matching navifleet",
                s.format_version
            )));
        }
        s.config.validate()?;
        Ok(s)
    }
}

/// Serialises any module's tensors to safetensors bytes.
pub fn module_to_bytes<M: ModuleSnapshot>(module: &M) -> Result<Vec<u8>> {
    let mut store = SafetensorsStore::from_bytes(None);
    module.save_into(&mut store).map_err(|e| PolicyError::Store(e.to_string()))?;
    store.get_bytes().map_err(|e| PolicyError::Store(e.to_string()))
}

/// Loads safetensors bytes into `module` strictly: every tensor must be present, used and of the
/// right shape.
pub fn module_from_bytes<M: ModuleSnapshot>(mut module: M, bytes: Vec<u8>) -> Result<M> {
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).allow_partial(true);
    let res = module.load_from(&mut store).map_err(|e| PolicyError::Store(e.to_string()))?;
    if !res.missing.is_empty() || !res.unused.is_empty() || !res.errors.is_empty() {
        return Err(PolicyError::TensorMismatch {
            missing: res.missing.into_iter().map(|(p, _)| p).collect(),
            unexpected: res.unused,
            detail: if res.errors.is_empty() { String::new() } else { format!("; errors: {:?}", res.errors) },
        });
    }
    Ok(module)
}

/// Writes `bytes` to `path` atomically: temp file in the same directory, fsync, rename, fsync dir.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let io = |source: std::io::Error| PolicyError::Io { path: path.to_path_buf(), source };
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp: PathBuf = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let mut f = fs::File::create(&tmp).map_err(io)?;
    f.write_all(bytes).map_err(io)?;
    f.sync_all().map_err(io)?;
    drop(f);
    fs::rename(&tmp, path).map_err(io)?;
    fs::File::open(dir).and_then(|d| d.sync_all()).map_err(io)
}

/// Saves a policy directory: `model.safetensors`, optional `cvae.safetensors`, `policy.json`
/// (written last, so a directory with a sidecar is complete).
pub fn save_policy(
    dir: &Path,
    config: &PolicyConfig,
    prior: PriorKind,
    model: &NaviBridge,
    cvae: Option<&Cvae>,
) -> Result<()> {
    let sidecar = PolicySidecar {
        format_version: FORMAT_VERSION,
        config: config.clone(),
        prior,
        has_cvae: cvae.is_some(),
        origin: None,
    };
    save_policy_with(dir, &sidecar, model, cvae, None)
}

/// [`save_policy`] with a given sidecar and, for an imported policy, its [`CARRIED_FILE`].
pub fn save_policy_with(
    dir: &Path,
    sidecar: &PolicySidecar,
    model: &NaviBridge,
    cvae: Option<&Cvae>,
    carried: Option<&[u8]>,
) -> Result<()> {
    if sidecar.has_cvae != cvae.is_some() {
        return Err(PolicyError::Store(format!(
            "sidecar says has_cvae = {} but the CVAE does not agree",
            sidecar.has_cvae
        )));
    }
    fs::create_dir_all(dir).map_err(|source| PolicyError::Io { path: dir.to_path_buf(), source })?;
    write_atomic(&dir.join(MODEL_FILE), &module_to_bytes(model)?)?;
    if let Some(c) = cvae {
        write_atomic(&dir.join(CVAE_FILE), &module_to_bytes(c)?)?;
    }
    if let Some(c) = carried {
        write_atomic(&dir.join(CARRIED_FILE), c)?;
    }
    let json = serde_json::to_vec_pretty(sidecar).map_err(|e| PolicyError::Store(e.to_string()))?;
    write_atomic(&dir.join(SIDECAR_FILE), &json)
}

/// Loads a policy directory onto `device` (plain or autodiff), strictly.
pub fn load_policy(dir: &Path, device: &Device) -> Result<(PolicySidecar, Policy)> {
    let read = |p: PathBuf| fs::read(&p).map_err(|source| PolicyError::Io { path: p, source });
    let sidecar_path = dir.join(SIDECAR_FILE);
    let sidecar = PolicySidecar::from_json(&read(sidecar_path.clone())?, &sidecar_path)?;
    let model = module_from_bytes(sidecar.config.init_model(device)?, read(dir.join(MODEL_FILE))?)?;
    let cvae = if sidecar.has_cvae {
        Some(module_from_bytes(sidecar.config.init_cvae(device)?, read(dir.join(CVAE_FILE))?)?)
    } else {
        None
    };
    let policy = Policy::new(sidecar.config.clone(), model.no_grad(), cvae)?;
    Ok((sidecar, policy))
}

/// First bytes of a policy blob.
pub const BLOB_MAGIC: &[u8; 8] = b"NFPOLICY";
/// Container version of [`encode_policy_blob`].
pub const BLOB_VERSION: u32 = 1;
/// Most sections a blob may declare (it has at most four; the bound caps a hostile header).
const MAX_BLOB_SECTIONS: u32 = 16;
/// Longest section name.
const MAX_SECTION_NAME: usize = 64;

/// Serialises a policy (sidecar + network + optional CVAE) into one byte string. The bytes are not
/// canonical (burn-store's safetensors header order may vary between calls), so a checkpoint is
/// identified by the hash of the blob as written, never by re-encoding the weights.
pub fn encode_policy_blob(sidecar: &PolicySidecar, model: &NaviBridge, cvae: Option<&Cvae>) -> Result<Vec<u8>> {
    encode_policy_blob_with(sidecar, model, cvae, None)
}

/// [`encode_policy_blob`] with the [`CARRIED_FILE`] section of an imported policy.
pub fn encode_policy_blob_with(
    sidecar: &PolicySidecar,
    model: &NaviBridge,
    cvae: Option<&Cvae>,
    carried: Option<&[u8]>,
) -> Result<Vec<u8>> {
    if sidecar.has_cvae != cvae.is_some() {
        return Err(PolicyError::Store(format!(
            "sidecar says has_cvae = {} but a CVAE was {}given",
            sidecar.has_cvae,
            if cvae.is_some() { "" } else { "not " }
        )));
    }
    let json = serde_json::to_vec_pretty(sidecar).map_err(|e| PolicyError::Store(e.to_string()))?;
    let mut sections: Vec<(&str, Vec<u8>)> = vec![(SIDECAR_FILE, json), (MODEL_FILE, module_to_bytes(model)?)];
    if let Some(c) = cvae {
        sections.push((CVAE_FILE, module_to_bytes(c)?));
    }
    if let Some(c) = carried {
        sections.push((CARRIED_FILE, c.to_vec()));
    }
    let mut out = Vec::with_capacity(sections.iter().map(|(n, b)| n.len() + b.len() + 10).sum::<usize>() + 16);
    out.extend_from_slice(BLOB_MAGIC);
    out.extend_from_slice(&BLOB_VERSION.to_le_bytes());
    out.extend_from_slice(&(sections.len() as u32).to_le_bytes());
    for (name, bytes) in &sections {
        out.extend_from_slice(&(name.len() as u16).to_le_bytes());
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
    }
    for (_, bytes) in &sections {
        out.extend_from_slice(bytes);
    }
    Ok(out)
}

/// Reads a policy blob's header from `r`: magic, container version and the declared sections
/// (name, length), every field bounded before anything is allocated for it.
fn read_blob_header(r: &mut impl std::io::Read) -> Result<Vec<(String, u64)>> {
    let bad = |reason: String| PolicyError::Store(format!("policy blob: {reason}"));
    let mut take = |buf: &mut [u8]| r.read_exact(buf).map_err(|_| bad("truncated header".into()));
    let mut fixed = [0u8; 16];
    take(&mut fixed)?;
    if &fixed[..8] != BLOB_MAGIC {
        return Err(bad("not a navifleet policy blob (bad magic)".into()));
    }
    let version = u32::from_le_bytes([fixed[8], fixed[9], fixed[10], fixed[11]]);
    if version != BLOB_VERSION {
        return Err(bad(format!("container version {version} is not supported (expects {BLOB_VERSION})")));
    }
    let count = u32::from_le_bytes([fixed[12], fixed[13], fixed[14], fixed[15]]);
    if count > MAX_BLOB_SECTIONS {
        return Err(bad(format!("declares {count} sections, at most {MAX_BLOB_SECTIONS} allowed")));
    }
    let mut heads = Vec::with_capacity(count as usize);
    for _ in 0..count {
        let mut l = [0u8; 2];
        take(&mut l)?;
        let name_len = usize::from(u16::from_le_bytes(l));
        if name_len > MAX_SECTION_NAME {
            return Err(bad(format!("section name of {name_len} bytes")));
        }
        let mut name = vec![0u8; name_len];
        take(&mut name)?;
        let name = String::from_utf8(name).map_err(|_| bad("section name is not UTF-8".into()))?;
        let mut len = [0u8; 8];
        take(&mut len)?;
        heads.push((name, u64::from_le_bytes(len)));
    }
    Ok(heads)
}

/// Splits a policy blob into its named sections, checking every declared length first.
pub fn blob_sections(blob: &[u8]) -> Result<Vec<(String, &[u8])>> {
    let bad = |reason: String| PolicyError::Store(format!("policy blob: {reason}"));
    let mut rest = blob;
    let heads = read_blob_header(&mut rest)?;
    let mut out = Vec::with_capacity(heads.len());
    for (name, len) in heads {
        let len = usize::try_from(len).map_err(|_| bad(format!("section {name} is too large")))?;
        if len > rest.len() {
            return Err(bad(format!("section {name} declares {len} bytes past the end")));
        }
        let (body, tail) = rest.split_at(len);
        out.push((name, body));
        rest = tail;
    }
    if !rest.is_empty() {
        return Err(bad(format!("{} trailing bytes", rest.len())));
    }
    Ok(out)
}

/// Loads a policy blob onto `device` (plain or autodiff), strictly, like [`load_policy`].
pub fn decode_policy_blob(blob: &[u8], device: &Device) -> Result<(PolicySidecar, Policy)> {
    let sections = blob_sections(blob)?;
    let find = |name: &str| {
        let mut hits = sections.iter().filter(|(n, _)| n == name);
        match (hits.next(), hits.next()) {
            (Some((_, b)), None) => Ok(Some(*b)),
            (None, _) => Ok(None),
            (Some(_), Some(_)) => Err(PolicyError::Store(format!("policy blob: section {name} appears twice"))),
        }
    };
    if let Some((n, _)) =
        sections.iter().find(|(n, _)| ![SIDECAR_FILE, MODEL_FILE, CVAE_FILE, CARRIED_FILE].contains(&n.as_str()))
    {
        return Err(PolicyError::Store(format!("policy blob: unknown section {n}")));
    }
    let missing = |name: &str| PolicyError::Store(format!("policy blob: section {name} is missing"));
    let sidecar_bytes = find(SIDECAR_FILE)?.ok_or_else(|| missing(SIDECAR_FILE))?;
    let sidecar = PolicySidecar::from_json(sidecar_bytes, Path::new(SIDECAR_FILE))?;
    let model_bytes = find(MODEL_FILE)?.ok_or_else(|| missing(MODEL_FILE))?;
    let model = module_from_bytes(sidecar.config.init_model(device)?, model_bytes.to_vec())?;
    let cvae = match (sidecar.has_cvae, find(CVAE_FILE)?) {
        (true, Some(b)) => Some(module_from_bytes(sidecar.config.init_cvae(device)?, b.to_vec())?),
        (false, None) => None,
        (true, None) => return Err(missing(CVAE_FILE)),
        (false, Some(_)) => return Err(PolicyError::Store("policy blob: CVAE section but has_cvae = false".into())),
    };
    let policy = Policy::new(sidecar.config.clone(), model.no_grad(), cvae)?;
    Ok((sidecar, policy))
}

/// Largest sidecar [`read_blob_sidecar`] reads (a sidecar is a few KB of JSON).
const MAX_SIDECAR_BYTES: u64 = 1 << 20;

/// The sidecar of the policy blob in `file`, reading only the header and that section (a
/// listing of a store should not read every blob's weights).
pub fn read_blob_sidecar(file: &Path) -> Result<PolicySidecar> {
    use std::io::{Read, Seek, SeekFrom};
    let io = |source| PolicyError::Io { path: file.to_path_buf(), source };
    let bad = |reason: String| PolicyError::Store(format!("policy blob {}: {reason}", file.display()));
    let mut f = std::io::BufReader::new(fs::File::open(file).map_err(io)?);
    let heads = read_blob_header(&mut f)?;
    let mut at = f.stream_position().map_err(io)?;
    for (name, len) in heads {
        if name == SIDECAR_FILE {
            if len > MAX_SIDECAR_BYTES {
                return Err(bad(format!("a sidecar of {len} bytes")));
            }
            f.seek(SeekFrom::Start(at)).map_err(io)?;
            let mut json = vec![0u8; len as usize];
            f.read_exact(&mut json).map_err(io)?;
            return PolicySidecar::from_json(&json, Path::new(SIDECAR_FILE));
        }
        at = at.checked_add(len).ok_or_else(|| bad("section lengths overflow".into()))?;
    }
    Err(bad(format!("section {SIDECAR_FILE} is missing")))
}

/// The [`CARRIED_FILE`] of a policy folder, parsed (`None` for a policy trained here).
pub fn load_policy_carried(dir: &Path) -> Result<Option<crate::torch_state::Carried>> {
    let path = dir.join(CARRIED_FILE);
    match fs::read(&path) {
        Ok(bytes) => Ok(Some(crate::torch_state::file::parse_safetensors(&path, &bytes)?.into_iter().collect())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(PolicyError::Io { path, source }),
    }
}

/// The [`CARRIED_FILE`] section of a policy blob, parsed (`None` for a policy trained here).
pub fn blob_carried(blob: &[u8]) -> Result<Option<crate::torch_state::Carried>> {
    let sections = blob_sections(blob)?;
    let Some((_, bytes)) = sections.iter().find(|(n, _)| n == CARRIED_FILE) else { return Ok(None) };
    let tensors = crate::torch_state::file::parse_safetensors(Path::new(CARRIED_FILE), bytes)?;
    Ok(Some(tensors.into_iter().collect()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Tensor;

    fn tmpdir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("navifleet-policy-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn autodiff_trained_record_loads_on_plain_device() {
        let cfg = PolicyConfig::small();
        let train = cfg.init_model(&Device::flex().autodiff()).unwrap();
        let dir = tmpdir("roundtrip");
        save_policy(&dir, &cfg, PriorKind::Gaussian, &train, None).unwrap();
        let (side, policy) = load_policy(&dir, &Device::flex()).unwrap();
        assert_eq!(side.config, cfg);
        let c = Tensor::<2>::ones([2, cfg.encoder.encoding_size], &Device::flex());
        let a = train.valid().to_device(&Device::flex()).distance(c.clone());
        let b = policy.model().distance(c);
        let d: f32 = (a - b).abs().max().into_scalar();
        assert!(d < 1e-5, "outputs differ by {d}");
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn mismatched_tensors_are_listed() {
        let dir = tmpdir("mismatch");
        let small = PolicyConfig::small();
        let model = small.init_model(&Device::flex()).unwrap();
        save_policy(&dir, &small, PriorKind::Gaussian, &model, None).unwrap();
        // A sidecar that claims another UNet width: shapes no longer match.
        let mut other = small.clone();
        other.unet.down_dims = vec![16, 32, 64];
        let side = PolicySidecar {
            format_version: FORMAT_VERSION,
            config: other,
            prior: PriorKind::Gaussian,
            has_cvae: false,
            origin: None,
        };
        write_atomic(&dir.join(SIDECAR_FILE), &serde_json::to_vec(&side).unwrap()).unwrap();
        let e = load_policy(&dir, &Device::flex()).unwrap_err().to_string();
        assert!(e.contains("noise_pred_net"), "{e}");
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn blob_round_trips_and_refuses_damage() {
        let cfg = PolicyConfig::small();
        let model = cfg.init_model(&Device::flex()).unwrap();
        let side = PolicySidecar {
            format_version: FORMAT_VERSION,
            config: cfg.clone(),
            prior: PriorKind::Gaussian,
            has_cvae: false,
            origin: None,
        };
        let blob = encode_policy_blob(&side, &model, None).unwrap();
        let (back, policy) = decode_policy_blob(&blob, &Device::flex()).unwrap();
        assert_eq!(back, side);
        let c = Tensor::<2>::ones([1, cfg.encoder.encoding_size], &Device::flex());
        let d: f32 = (model.distance(c.clone()) - policy.model().distance(c)).abs().max().into_scalar();
        assert_eq!(d, 0.0);
        // Every truncation, and a wrong magic, is a typed error.
        for cut in [0, 7, 12, 20, blob.len() / 2, blob.len() - 1] {
            assert!(decode_policy_blob(&blob[..cut], &Device::flex()).is_err(), "cut at {cut}");
        }
        let mut bad = blob.clone();
        bad[0] = b'X';
        assert!(decode_policy_blob(&bad, &Device::flex()).unwrap_err().to_string().contains("magic"));
        let mut long = blob.clone();
        long.push(0);
        assert!(decode_policy_blob(&long, &Device::flex()).unwrap_err().to_string().contains("trailing"));
        // A section count that would make the header huge is refused before any allocation.
        let mut hostile = blob[..12].to_vec();
        hostile.extend_from_slice(&u32::MAX.to_le_bytes());
        assert!(blob_sections(&hostile).unwrap_err().to_string().contains("sections"));
        let wrong = PolicySidecar { has_cvae: true, ..side };
        assert!(encode_policy_blob(&wrong, &model, None).is_err());
    }

    #[test]
    fn bad_sidecars_are_refused() {
        let p = Path::new("policy.json");
        assert!(PolicySidecar::from_json(b"{", p).is_err());
        let mut v = serde_json::to_value(PolicySidecar {
            format_version: FORMAT_VERSION,
            config: PolicyConfig::small(),
            prior: PriorKind::Gaussian,
            has_cvae: false,
            origin: None,
        })
        .unwrap();
        v["format_version"] = serde_json::json!(99);
        let e = PolicySidecar::from_json(&serde_json::to_vec(&v).unwrap(), p).unwrap_err().to_string();
        assert!(e.contains("format version 99"), "{e}");
    }

    #[test]
    fn the_sidecar_is_read_alone_and_a_carried_section_travels() {
        let cfg = PolicyConfig::small();
        let model = cfg.init_model(&Device::flex()).unwrap();
        let side = PolicySidecar {
            format_version: FORMAT_VERSION,
            config: cfg,
            prior: PriorKind::Gaussian,
            has_cvae: false,
            origin: Some("imported from x.pth".into()),
        };
        let carried = crate::torch_state::to_safetensors(&[(
            "vision_encoder.sa_layer.norm1.weight".to_string(),
            crate::torch_state::TorchTensor { shape: vec![2], data: vec![1.0, -0.5] },
        )])
        .unwrap();
        let blob = encode_policy_blob_with(&side, &model, None, Some(&carried)).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("blob");
        fs::write(&file, &blob).unwrap();
        assert_eq!(read_blob_sidecar(&file).unwrap(), side);
        let (back, _) = decode_policy_blob(&blob, &Device::flex()).unwrap();
        assert_eq!(back.origin.as_deref(), Some("imported from x.pth"));
        let c = blob_carried(&blob).unwrap().unwrap();
        assert_eq!(c[0].1.data, vec![1.0, -0.5]);
        assert!(blob_carried(&encode_policy_blob(&side, &model, None).unwrap()).unwrap().is_none());
        for cut in [4, 20, 40] {
            fs::write(&file, &blob[..cut]).unwrap();
            assert!(read_blob_sidecar(&file).is_err(), "cut at {cut}");
        }
    }
}
