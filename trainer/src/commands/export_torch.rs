//! `export-torch`: a stored checkpoint (or a checkpoint folder) → a safetensors file with the
//! official key names and layouts, which the official code loads with
//! `model.load_state_dict(safetensors.torch.load_file(f), strict=True)`.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use navifleet_policy::Method;
use navifleet_policy::checkpoint::{
    SIDECAR_FILE, blob_carried, decode_policy_blob, load_policy, load_policy_carried, write_atomic,
};
use navifleet_policy::torch_state::{self, OfficialModel};
use navifleet_protocol::transfer::CheckpointStore;

/// Flags of `export-torch`.
#[derive(Debug, clap::Args)]
pub struct ExportTorchArgs {
    /// The checkpoint: an id (or `latest`) in `--store`, or a checkpoint folder.
    #[arg(long)]
    pub checkpoint: String,
    /// The checkpoint store holding it (not needed for a folder).
    #[arg(long, value_name = "DIR", env = "NAVIFLEET_STORE")]
    pub store: Option<PathBuf>,
    /// The safetensors file to write (atomically).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
}

/// Writes the official state dict of the checkpoint.
pub fn run(args: &ExportTorchArgs) -> Result<String> {
    let device = Device::flex();
    let folder = PathBuf::from(&args.checkpoint);
    let (sidecar, policy, carried, source) = if folder.join(SIDECAR_FILE).is_file() {
        let (sidecar, policy) = load_policy(&folder, &device)?;
        let carried = load_policy_carried(&folder)?;
        (sidecar, policy, carried, folder.display().to_string())
    } else {
        let Some(store) = &args.store else {
            bail!("{} is not a checkpoint folder; give --store DIR to export a stored checkpoint", args.checkpoint)
        };
        let (manifest, blob) = CheckpointStore::open(store)?.read_verified(&args.checkpoint)?;
        let id = manifest.content.id;
        let (sidecar, policy) = decode_policy_blob(&blob, &device)?;
        (sidecar, policy, blob_carried(&blob)?, format!("checkpoint {id}"))
    };
    let official = match sidecar.config.method {
        Method::Bridge => OfficialModel::NaviBridge,
        Method::Ddpm => OfficialModel::Nomad,
    };
    let tensors = torch_state::export(policy.model(), official, carried.as_ref())
        .with_context(|| format!("{source} cannot be written as an official {official:?} state dict"))?;
    let bytes = torch_state::to_safetensors(&tensors)?;
    write_atomic(&args.out, &bytes)?;
    Ok(format!(
        "wrote {} ({} tensors of the official {official:?} state dict, {:.1} MiB) from {source}{}",
        args.out.display(),
        tensors.len(),
        bytes.len() as f64 / (1 << 20) as f64,
        if carried.is_some() { "" } else { "; its unused official tensors are zeros (trained here, never imported)" }
    ))
}
