//! Reading a PyTorch state dict from disk (`torch.save`'s `.pth` / `.pt`, or a `.safetensors`
//! file), bounded like every reader here, and writing one as safetensors.
//!
//! A `.pth` is read with `pytorch-reader` (the reader behind burn-store): a pickle stack machine
//! in Rust that builds tensors from `torch._utils._rebuild_tensor*` calls and nothing else, so
//! a file that names `os.system` or any other global cannot run it; such an object simply is not
//! a tensor, and a file without the tensors we expect is refused by name.

use std::collections::BTreeMap;
use std::path::Path;

use pytorch_reader::{DType, PickleValue, PytorchReader};

use crate::error::{PolicyError, Result};

/// Largest state-dict file read (the official NaviBridge is 76 MB, its CVAE 458 MB).
pub const MAX_FILE_BYTES: u64 = 1 << 30;
/// Most tensors a state dict may hold (the official NaviBridge has 651).
pub const MAX_TENSORS: usize = 4096;

/// One float32 tensor of a state dict, row-major in its torch shape.
#[derive(Debug, Clone, PartialEq)]
pub struct TorchTensor {
    /// Torch shape.
    pub shape: Vec<usize>,
    /// Elements, row-major.
    pub data: Vec<f32>,
}

/// A state dict: tensor name → tensor, in name order.
pub type StateDict = BTreeMap<String, TorchTensor>;

/// The two containers a state dict comes in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Container {
    /// `torch.save`'s zip-pickle (or a legacy / plain pickle).
    Pickle,
    /// A safetensors file.
    Safetensors,
}

/// A [`PolicyError::TorchFile`] for `path`.
pub(super) fn bad(path: &Path, reason: impl Into<String>) -> PolicyError {
    PolicyError::TorchFile { path: path.to_path_buf(), reason: reason.into() }
}

/// Which container a file of `len` bytes starting with `head` is.
fn sniff(head: &[u8], len: u64) -> Option<Container> {
    // safetensors: a little-endian u64 header length that fits the file, then the JSON header.
    // Checked first: that length's low byte may well be 0x80, a pickle's first byte.
    if let Some(n) = head.get(..8).map(|b| u64::from_le_bytes(b.try_into().unwrap_or([0xff; 8])))
        && head.get(8) == Some(&b'{')
        && n <= len.saturating_sub(8)
    {
        return Some(Container::Safetensors);
    }
    match head {
        [b'P', b'K', 3, 4, ..] | [0x80, 2..=5, ..] => Some(Container::Pickle),
        _ => None,
    }
}

/// Reads every tensor of the state dict at `path`, refusing anything that is not a float32
/// state dict of at most [`MAX_TENSORS`] tensors in a file of at most [`MAX_FILE_BYTES`].
pub fn read_state_dict(path: &Path) -> Result<(Container, StateDict)> {
    let io = |source| PolicyError::Io { path: path.to_path_buf(), source };
    let len = std::fs::metadata(path).map_err(io)?.len();
    if len > MAX_FILE_BYTES {
        return Err(bad(path, format!("{len} bytes is more than the {MAX_FILE_BYTES} a state dict may have")));
    }
    let mut head = [0u8; 9];
    let n = {
        use std::io::Read;
        let mut f = std::fs::File::open(path).map_err(io)?;
        let mut n = 0;
        while n < head.len() {
            match f.read(&mut head[n..]).map_err(io)? {
                0 => break,
                k => n += k,
            }
        }
        n
    };
    match sniff(&head[..n], len) {
        Some(Container::Pickle) => Ok((Container::Pickle, read_pickle(path)?)),
        Some(Container::Safetensors) => {
            let bytes = std::fs::read(path).map_err(io)?;
            Ok((Container::Safetensors, parse_safetensors(path, &bytes)?))
        }
        None => Err(bad(path, "neither a torch.save file (zip or pickle) nor safetensors")),
    }
}

fn dtype_name(d: DType) -> &'static str {
    match d {
        DType::F64 => "float64",
        DType::F32 => "float32",
        DType::F16 => "float16",
        DType::BF16 => "bfloat16",
        DType::I64 => "int64",
        DType::I32 => "int32",
        DType::I16 => "int16",
        DType::I8 => "int8",
        DType::U64 => "uint64",
        DType::U32 => "uint32",
        DType::U16 => "uint16",
        DType::U8 => "uint8",
        DType::Bool => "bool",
    }
}

/// Little-endian float32 bytes as values.
pub(super) fn le_f32(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

fn read_pickle(path: &Path) -> Result<StateDict> {
    let reader = PytorchReader::new(path).map_err(|e| match e {
        // The container was read but its root object is something else (a list, an object).
        pytorch_reader::PytorchError::InvalidFormat(what) => bad(path, format!("not a state dict: {what}")),
        e => bad(path, format!("not a readable torch.save file: {e}")),
    })?;
    if reader.is_empty() {
        // Say what the file holds instead, so a pickle of something else reads as such.
        let what = match PytorchReader::read_pickle_data(path, None) {
            Ok(PickleValue::Unsupported(name)) => format!("a `{name}` object"),
            Ok(PickleValue::Dict(d)) => format!("a dict of {} entries without tensors", d.len()),
            Ok(PickleValue::List(_)) => "a list".into(),
            Ok(other) => format!("{other:?}").chars().take(60).collect(),
            Err(e) => e.to_string(),
        };
        return Err(bad(path, format!("not a state dict: it holds no tensors ({what})")));
    }
    if reader.len() > MAX_TENSORS {
        return Err(bad(path, format!("{} tensors, more than the {MAX_TENSORS} allowed", reader.len())));
    }
    let mut out = StateDict::new();
    for (name, t) in reader.tensors() {
        if t.dtype() != DType::F32 {
            return Err(bad(
                path,
                format!("tensor {name} is {}; only float32 state dicts are imported", dtype_name(t.dtype())),
            ));
        }
        let bytes = t.read().map_err(|e| bad(path, format!("reading tensor {name}: {e}")))?;
        if bytes.len() != t.num_elements() * 4 {
            return Err(bad(path, format!("tensor {name}: {} bytes for {} elements", bytes.len(), t.num_elements())));
        }
        out.insert(name.clone(), TorchTensor { shape: t.shape().to_vec(), data: le_f32(&bytes) });
    }
    Ok(out)
}

/// Parses safetensors `bytes` (from `path`, for errors) into a state dict.
pub fn parse_safetensors(path: &Path, bytes: &[u8]) -> Result<StateDict> {
    let st =
        safetensors::SafeTensors::deserialize(bytes).map_err(|e| bad(path, format!("not a safetensors file: {e}")))?;
    if st.len() > MAX_TENSORS {
        return Err(bad(path, format!("{} tensors, more than the {MAX_TENSORS} allowed", st.len())));
    }
    if st.is_empty() {
        return Err(bad(path, "not a state dict: it holds no tensors"));
    }
    let mut out = StateDict::new();
    for (name, view) in st.tensors() {
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(bad(
                path,
                format!("tensor {name} is {:?}; only float32 state dicts are imported", view.dtype()),
            ));
        }
        out.insert(name, TorchTensor { shape: view.shape().to_vec(), data: le_f32(view.data()) });
    }
    Ok(out)
}

/// Serialises `tensors` (name, tensor), in the given order, as safetensors bytes.
pub fn to_safetensors(tensors: &[(String, TorchTensor)]) -> Result<Vec<u8>> {
    let bytes: Vec<Vec<u8>> =
        tensors.iter().map(|(_, t)| t.data.iter().flat_map(|v| v.to_le_bytes()).collect()).collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, t), b)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, t.shape.clone(), b)
                .map(|v| (name.clone(), v))
                .map_err(|e| PolicyError::Store(format!("tensor {name}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    safetensors::serialize(views, None).map_err(|e| PolicyError::Store(e.to_string()))
}
