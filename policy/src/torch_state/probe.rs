//! The official model's forward calls on named inputs, with named outputs: what
//! `navifleet-worker infer` runs and the parity tests compare with the official code's outputs.
//!
//! Inputs (the parity fixture's names): `obs_img` `[B, 3F, H, W]` and `goal_img` `[B, 3, H, W]`
//! ImageNet-normalised — or `obs_img_raw` / `goal_img_raw` in `[0, 1]`, normalised here when the
//! normalised ones are absent —, `input_goal_mask` `[B]` (1 masks the goal), `x` `[B, 8, 2]`
//! and `t` `[B]` (the UNet's sample and timestep, fed as they are). Outputs:
//!
//! | name | official call |
//! |---|---|
//! | `c` | `model("vision_encoder", obs_img, goal_img, input_goal_mask)` |
//! | `dist` | `model("dist_pred_net", obsgoal_cond=c)` |
//! | `unet_out` | `model("noise_pred_net", sample=x, timestep=t, global_cond=c)` |
//! | `c_goalmasked` | `c` with every goal masked |
//! | `states0`, `states1` | `model("states_pred_net", obsgoal_cond=c)`: class probabilities, coordinates |

use std::collections::BTreeMap;
use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};

use super::file::{MAX_FILE_BYTES, MAX_TENSORS, TorchTensor, bad, le_f32};
use crate::error::{PolicyError, Result};
use crate::model::NaviBridge;
use crate::processor::{IMAGENET_MEAN, IMAGENET_STD};

/// Named tensors of a probe file, as float32 (integer masks converted).
pub type Named = BTreeMap<String, TorchTensor>;

/// Reads a safetensors file of inputs (see [`parse_inputs`]), its size checked before it is read.
pub fn read_inputs(path: &Path) -> Result<Named> {
    let io = |source| PolicyError::Io { path: path.to_path_buf(), source };
    let len = std::fs::metadata(path).map_err(io)?.len();
    if len > MAX_FILE_BYTES {
        return Err(bad(path, format!("{len} bytes is more than the {MAX_FILE_BYTES} an input file may have")));
    }
    parse_inputs(path, &std::fs::read(path).map_err(io)?)
}

/// Parses a safetensors file of inputs: float32, float64, int64 and int32 tensors, as float32.
pub fn parse_inputs(path: &Path, bytes: &[u8]) -> Result<Named> {
    let st =
        safetensors::SafeTensors::deserialize(bytes).map_err(|e| bad(path, format!("not a safetensors file: {e}")))?;
    if st.len() > MAX_TENSORS {
        return Err(bad(path, format!("{} tensors, more than the {MAX_TENSORS} allowed", st.len())));
    }
    let mut out = Named::new();
    for (name, v) in st.tensors() {
        let d = v.data();
        let data: Vec<f32> = match v.dtype() {
            safetensors::Dtype::F32 => le_f32(d),
            safetensors::Dtype::F64 => {
                d.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32).collect()
            }
            safetensors::Dtype::I64 => {
                d.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32).collect()
            }
            safetensors::Dtype::I32 => {
                d.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32).collect()
            }
            other => return Err(bad(path, format!("tensor {name} is {other:?}; inputs are float or integer"))),
        };
        out.insert(name, TorchTensor { shape: v.shape().to_vec(), data });
    }
    Ok(out)
}

fn tensor<const D: usize>(t: &TorchTensor, device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(t.data.clone(), t.shape.clone()), device)
}

fn host<const D: usize>(t: Tensor<D>) -> Result<TorchTensor> {
    let shape = t.dims().to_vec();
    let data = t
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| PolicyError::Unsupported(format!("cannot read tensor: {e:?}")))?;
    Ok(TorchTensor { shape, data })
}

/// `raw` images `[B, 3n, H, W]` in [0, 1], ImageNet-normalised per 3-channel chunk.
fn normalise(raw: &TorchTensor) -> TorchTensor {
    let (channels, plane) = (raw.shape[1].max(1), raw.shape[2..].iter().product::<usize>().max(1));
    let data = raw
        .data
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let ch = (i / plane) % channels % 3;
            (v - IMAGENET_MEAN[ch]) / IMAGENET_STD[ch]
        })
        .collect();
    TorchTensor { shape: raw.shape.clone(), data }
}

/// Runs the official forward calls of [`module docs`](self) on `inputs`.
pub fn probe(model: &NaviBridge, inputs: &Named, device: &Device) -> Result<Named> {
    let get = |name: &str| inputs.get(name).ok_or_else(|| PolicyError::Unsupported(format!("input {name} is missing")));
    let shaped = |t: &TorchTensor, want: &[Option<usize>], name: &str| {
        let fits = t.shape.len() == want.len() && t.shape.iter().zip(want).all(|(d, w)| w.is_none_or(|w| *d == w));
        if fits {
            Ok(())
        } else {
            let expected = want.iter().map(|w| w.map_or("_".to_string(), |w| w.to_string())).collect::<Vec<_>>();
            Err(PolicyError::Shape {
                op: "infer",
                expected: format!("{name} [{}]", expected.join(", ")),
                got: t.shape.clone(),
            })
        }
    };
    let image = |name: &str| -> Result<TorchTensor> {
        match inputs.get(name) {
            Some(t) => Ok(t.clone()),
            None => {
                let raw = get(&format!("{name}_raw"))?;
                shaped(raw, &[None; 4], &format!("{name}_raw"))?;
                Ok(normalise(raw))
            }
        }
    };
    let (obs, goal, mask, x, t) =
        (image("obs_img")?, image("goal_img")?, get("input_goal_mask")?, get("x")?, get("t")?);
    let b = Some(obs.shape.first().copied().unwrap_or(0));
    shaped(&obs, &[b, None, None, None], "obs_img")?;
    shaped(&goal, &[b, Some(3), None, None], "goal_img")?;
    shaped(mask, &[b], "input_goal_mask")?;
    // The UNet's down/up path needs the trajectory length it was built for.
    shaped(x, &[b, Some(model.states_pred_net.len_traj_pred), Some(2)], "x")?;
    shaped(t, &[b], "t")?;
    let enc = &model.vision_encoder;
    let (obs, goal): (Tensor<4>, Tensor<4>) = (tensor(&obs, device), tensor(&goal, device));
    let c = enc.try_forward(obs.clone(), goal.clone(), tensor(mask, device))?;
    let masked = Tensor::<1>::ones([mask.shape[0]], device);
    let c_goalmasked = enc.try_forward(obs, goal, masked)?;
    let dist = model.dist_pred_net.forward(c.clone());
    let unet_out = model.noise_pred_net.forward(tensor(x, device), tensor(t, device), c.clone());
    let states = model.states_pred_net.forward(c.clone());
    let mut out = Named::new();
    out.insert("c".into(), host(c)?);
    out.insert("dist".into(), host(dist)?);
    out.insert("unet_out".into(), host(unet_out)?);
    out.insert("c_goalmasked".into(), host(c_goalmasked)?);
    out.insert("states0".into(), host(states.probs)?);
    out.insert("states1".into(), host(states.coords)?);
    Ok(out)
}
