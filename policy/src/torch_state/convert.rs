//! An official state dict into a [`NaviBridge`] and back, strictly: every official key must be
//! present, of its official shape and float32, and no other key may be; every parameter of ours
//! must receive a tensor. The tensors the official module registers but never uses come back
//! as [`Carried`], so that exporting an imported model gives back the file's tensors bit for bit.

use std::collections::HashMap;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Tensor, TensorData};

use super::file::{StateDict, TorchTensor};
use super::keys::{Layout, OfficialKey, OfficialModel, Role, official_keys};
use crate::encoder::sinusoid_table;
use crate::error::{PolicyError, Result};
use crate::model::NaviBridge;
use crate::prior::cvae::Cvae;

/// The prefix `nn.DataParallel` puts on every key; such a file is accepted with it stripped.
pub const DATA_PARALLEL_PREFIX: &str = "module.";
/// Largest difference tolerated between a file's `pos_enc` buffer and the sinusoid we compute.
const POS_ENC_TOLERANCE: f32 = 1e-5;

/// Official tensors with no parameter of ours (the dead `_fc` heads and `sa_layer` template,
/// and the `pos_enc` buffer), by name (their order carries no meaning).
pub type Carried = Vec<(String, TorchTensor)>;

/// What [`import`] produced.
#[derive(Debug)]
pub struct Imported {
    /// The network with every parameter from the file.
    pub model: NaviBridge,
    /// The file's tensors that have no parameter here.
    pub carried: Carried,
    /// `Some("module.")` when the keys carried `nn.DataParallel`'s prefix.
    pub stripped_prefix: Option<&'static str>,
}

fn shape_str(s: &[usize]) -> String {
    format!("[{}]", s.iter().map(usize::to_string).collect::<Vec<_>>().join(", "))
}

/// Our parameter paths as the official names see them: the module tree's field names, with
/// enum variants (the backbone's `EfficientNetB0`) left out.
#[derive(Default)]
struct PathStack(Vec<Option<String>>);

impl PathStack {
    fn enter(&mut self, name: &str, container_type: &str) {
        self.0.push((!container_type.starts_with("Enum:")).then(|| name.to_string()));
    }
    fn exit(&mut self) {
        self.0.pop();
    }
    fn path(&self) -> String {
        self.0.iter().flatten().map(String::as_str).collect::<Vec<_>>().join(".")
    }
}

/// Replaces each parameter by the converted official tensor of the same path.
struct Loader {
    stack: PathStack,
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
    /// Path prefixes of parameters the file does not have and that keep their initial values.
    keep_initial: &'static [&'static str],
    errors: Vec<String>,
}

impl ModuleMapper for Loader {
    fn enter_module(&mut self, name: &str, container_type: &str) {
        self.stack.enter(name, container_type);
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.stack.exit();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let path = self.stack.path();
        let Some((shape, data)) = self.tensors.remove(&path) else {
            if self.keep_initial.iter().any(|p| path.starts_with(p)) {
                return param;
            }
            self.errors
                .push(format!("our parameter {path} has no official tensor (is this the reference architecture?)"));
            return param;
        };
        let ours = param.dims().to_vec();
        if ours != shape {
            self.errors.push(format!(
                "{path}: the official tensor converts to {} but our parameter is {}",
                shape_str(&shape),
                shape_str(&ours)
            ));
            return param;
        }
        param.map(|t| Tensor::from_data(TensorData::new(data, shape), &t.device()))
    }
}

/// Collects every parameter's path, shape and values.
#[derive(Default)]
struct Collector {
    stack: PathStack,
    out: HashMap<String, (Vec<usize>, Vec<f32>)>,
    errors: Vec<String>,
}

impl ModuleVisitor for Collector {
    fn enter_module(&mut self, name: &str, container_type: &str) {
        self.stack.enter(name, container_type);
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.stack.exit();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let shape = t.dims().to_vec();
        match t.into_data().convert::<f32>().try_into_vec::<f32>() {
            Ok(v) => {
                self.out.insert(self.stack.path(), (shape, v));
            }
            Err(e) => self.errors.push(format!("{}: {e:?}", self.stack.path())),
        }
    }
}

/// Checks a state dict against the official key list: names, shapes, the `pos_enc` buffer.
fn check(state: &StateDict, keys: &[OfficialKey], prefix: &str) -> Result<()> {
    let official: HashMap<&str, &OfficialKey> = keys.iter().map(|k| (k.key.as_str(), k)).collect();
    let name = |k: &str| k.strip_prefix(prefix).unwrap_or(k).to_string();
    let missing: Vec<String> =
        keys.iter().filter(|k| !state.contains_key(&format!("{prefix}{}", k.key))).map(|k| k.key.clone()).collect();
    let unexpected: Vec<String> = state.keys().filter(|k| !official.contains_key(name(k).as_str())).cloned().collect();
    let mut shapes = Vec::new();
    for (k, t) in state {
        if let Some(o) = official.get(name(k).as_str())
            && o.shape != t.shape
        {
            shapes.push(format!("{}: file {} vs official {}", o.key, shape_str(&t.shape), shape_str(&o.shape)));
        }
    }
    if !missing.is_empty() || !unexpected.is_empty() || !shapes.is_empty() {
        let detail = if shapes.is_empty() { String::new() } else { format!("; wrong shapes: {}", shapes.join(", ")) };
        return Err(PolicyError::TensorMismatch { missing, unexpected, detail });
    }
    Ok(())
}

/// Loads the official state dict `state` of `official` into `model` (built from the
/// `reference` preset's architecture, with the method and prior it is to run with).
pub fn import(state: StateDict, official: OfficialModel, model: NaviBridge) -> Result<Imported> {
    let keys = official_keys(official);
    let bare = keys.iter().any(|k| state.contains_key(&k.key));
    let prefix = if !bare && !state.is_empty() && state.keys().all(|k| k.starts_with(DATA_PARALLEL_PREFIX)) {
        DATA_PARALLEL_PREFIX
    } else {
        ""
    };
    check(&state, &keys, prefix)?;
    let mut state = state;
    let mut tensors = HashMap::new();
    let mut carried = Carried::new();
    for k in &keys {
        let t = state
            .remove(&format!("{prefix}{}", k.key))
            .ok_or_else(|| PolicyError::Store(format!("{} vanished", k.key)))?;
        match &k.role {
            Role::Param { path, layout } => {
                if layout.rank().is_some_and(|r| r != t.shape.len()) {
                    return Err(PolicyError::Store(format!(
                        "{}: a rank-{} tensor for {layout:?}",
                        k.key,
                        t.shape.len()
                    )));
                }
                tensors.insert(path.clone(), (layout.our_shape(&t.shape), layout.torch_to_ours(&t.data, &t.shape)));
            }
            Role::PositionalEncoding => {
                let ours = sinusoid_table(k.shape[1], k.shape[2]);
                let worst = ours.iter().zip(&t.data).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
                if worst > POS_ENC_TOLERANCE || ours.len() != t.data.len() {
                    return Err(PolicyError::Store(format!(
                        "{}: differs from the sinusoid table by {worst:e}; this importer only knows the standard encoding",
                        k.key
                    )));
                }
                carried.push((k.key.clone(), t));
            }
            Role::Unused => carried.push((k.key.clone(), t)),
        }
    }
    // NoMaD has no states head: ours keeps its initial values (only the rule prior reads it).
    let keep: &'static [&'static str] = match official {
        OfficialModel::NaviBridge => &[],
        OfficialModel::Nomad => &["states_pred_net."],
    };
    let model = load_params(model, tensors, keep)?;
    Ok(Imported { model, carried, stripped_prefix: (!prefix.is_empty()).then_some(DATA_PARALLEL_PREFIX) })
}

/// Sets every parameter of `module` from `tensors` (our path → our shape and data), refusing a
/// parameter without a tensor, a tensor without a parameter and any shape difference.
fn load_params<M: Module>(
    module: M,
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
    keep_initial: &'static [&'static str],
) -> Result<M> {
    let mut loader = Loader { stack: PathStack::default(), tensors, keep_initial, errors: Vec::new() };
    let module = module.map(&mut loader);
    let mut errors = loader.errors;
    let mut left: Vec<String> = loader.tensors.into_keys().collect();
    left.sort();
    errors.extend(left.into_iter().map(|p| format!("the official tensor for {p} has no parameter here")));
    if !errors.is_empty() {
        return Err(PolicyError::Store(format!(
            "the model does not match the official architecture: {}",
            errors.join("; ")
        )));
    }
    Ok(module)
}

/// Loads the official CVAE prior's `net` state dict (`VAEConditionalMLP`: `encoder.model.{0,2,4,6}`
/// and `decoder.model.{0,2,4,6}`, Linears with activations between) into `cvae`. A file saved as
/// the official trainer does (`{"net": …, "ema": …}`) is read with its `net.` prefix stripped and
/// the EMA entries left out.
pub fn import_cvae(state: StateDict, cvae: Cvae) -> Result<Cvae> {
    let nested = state.keys().any(|k| k.starts_with("net."));
    let mut tensors = HashMap::new();
    let mut unexpected = Vec::new();
    for (key, t) in state {
        let name = match (nested, key.strip_prefix("net.")) {
            (true, Some(n)) => n.to_string(),
            (true, None) if key.starts_with("ema.") => continue,
            _ => key.clone(),
        };
        let parts: Vec<&str> = name.split('.').collect();
        match parts.as_slice() {
            [net @ ("encoder" | "decoder"), "model", i, leaf @ ("weight" | "bias")]
                if i.parse::<usize>().is_ok_and(|i| i % 2 == 0) =>
            {
                let i = i.parse::<usize>().unwrap_or(0) / 2;
                let layout = if *leaf == "weight" { Layout::Transposed } else { Layout::Same };
                if layout.rank().is_some_and(|r| r != t.shape.len()) {
                    return Err(PolicyError::Store(format!("{key}: a rank-{} weight", t.shape.len())));
                }
                tensors.insert(
                    format!("{net}.model.{i}.{leaf}"),
                    (layout.our_shape(&t.shape), layout.torch_to_ours(&t.data, &t.shape)),
                );
            }
            _ => unexpected.push(key),
        }
    }
    if !unexpected.is_empty() {
        return Err(PolicyError::TensorMismatch {
            missing: vec![],
            unexpected,
            detail: " (not an official CVAE prior state dict)".into(),
        });
    }
    load_params(cvae, tensors, &[])
}

/// The official state dict of `model`, in the official key order. `carried` supplies the
/// tensors without a parameter here (as [`import`] returned them); when absent, the unused ones
/// are zeros and `pos_enc` is the sinusoid table, which the official `load_state_dict`
/// (strict) accepts and its forward never reads.
pub fn export(
    model: &NaviBridge,
    official: OfficialModel,
    carried: Option<&Carried>,
) -> Result<Vec<(String, TorchTensor)>> {
    let mut collector = Collector::default();
    model.visit(&mut collector);
    if !collector.errors.is_empty() {
        return Err(PolicyError::Store(collector.errors.join("; ")));
    }
    let carried: HashMap<&str, &TorchTensor> = carried.into_iter().flatten().map(|(k, t)| (k.as_str(), t)).collect();
    let mut out = Vec::new();
    for k in official_keys(official) {
        let tensor = match &k.role {
            Role::Param { path, layout } => {
                let (shape, data) = collector
                    .out
                    .remove(path)
                    .ok_or_else(|| PolicyError::Store(format!("{}: the model has no parameter {path}", k.key)))?;
                let torch = layout.torch_shape(&shape).unwrap_or_default();
                if torch != k.shape {
                    return Err(PolicyError::Store(format!(
                        "{}: our {path} is {} and converts to {}, official is {} (not the reference architecture)",
                        k.key,
                        shape_str(&shape),
                        shape_str(&torch),
                        shape_str(&k.shape)
                    )));
                }
                TorchTensor { data: layout.ours_to_torch(&data, &shape), shape: torch }
            }
            Role::PositionalEncoding | Role::Unused => match carried.get(k.key.as_str()) {
                Some(t) if t.shape == k.shape => (*t).clone(),
                Some(t) => {
                    return Err(PolicyError::Store(format!(
                        "{}: the carried tensor is {}, official is {}",
                        k.key,
                        shape_str(&t.shape),
                        shape_str(&k.shape)
                    )));
                }
                None if k.role == Role::PositionalEncoding => {
                    TorchTensor { data: sinusoid_table(k.shape[1], k.shape[2]), shape: k.shape.clone() }
                }
                None => TorchTensor { data: vec![0.0; k.shape.iter().product()], shape: k.shape.clone() },
            },
        };
        out.push((k.key, tensor));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use burn::tensor::Device;

    use super::*;
    use crate::config::PolicyConfig;

    /// Every parameter of the reference network is exactly one official key's, at the shape
    /// its layout gives, and no official parameter key is left over (NoMaD: the states head).
    #[test]
    fn the_official_keys_cover_the_reference_network_exactly() {
        let model = PolicyConfig::reference().init_model(&Device::flex()).unwrap();
        let mut collector = Collector::default();
        model.visit(&mut collector);
        let ours: std::collections::BTreeMap<String, Vec<usize>> =
            collector.out.into_iter().map(|(p, (shape, _))| (p, shape)).collect();
        let mapped = |official| -> std::collections::BTreeMap<String, Vec<usize>> {
            official_keys(official)
                .into_iter()
                .filter_map(|k| match k.role {
                    Role::Param { path, layout } => Some((path, layout.our_shape(&k.shape))),
                    _ => None,
                })
                .collect()
        };
        assert_eq!(ours.len(), 634);
        assert_eq!(mapped(OfficialModel::NaviBridge), ours);
        let nomad = mapped(OfficialModel::Nomad);
        assert_eq!(nomad.len(), 628);
        assert!(ours.iter().all(|(p, s)| p.starts_with("states_pred_net.") || nomad.get(p) == Some(s)));
    }
}
