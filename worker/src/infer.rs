//! `infer`: the official model's forward calls on named input tensors, outputs to a
//! safetensors file — the tool for anyone who doubts a port. Feed it the inputs the official
//! code was run on (the parity fixture's `inputs.safetensors`, or your own) and compare its
//! `c`, `dist`, `unet_out`, `c_goalmasked`, `states0` and `states1` with PyTorch's
//! (`navifleet_policy::torch_state::probe` documents the names).

use std::fmt;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use navifleet_policy::checkpoint::{SIDECAR_FILE, decode_policy_blob, load_policy, write_atomic};
use navifleet_policy::device::DeviceSpec;
use navifleet_policy::torch_state::probe::{probe, read_inputs};
use navifleet_policy::torch_state::to_safetensors;
use navifleet_protocol::transfer::CheckpointStore;

/// Flags of `infer`.
#[derive(Debug, clap::Args)]
pub struct InferArgs {
    /// The checkpoint: a policy folder, a checkpoint blob file, or an id (or `latest`) in `--store`.
    #[arg(long, value_name = "ID|DIR")]
    pub checkpoint: String,
    /// The checkpoint store, for an id.
    #[arg(long, value_name = "DIR", env = "NAVIFLEET_STORE")]
    pub store: Option<PathBuf>,
    /// Input tensors (safetensors): `obs_img`, `goal_img` (or `obs_img_raw`, `goal_img_raw`),
    /// `input_goal_mask`, `x`, `t`.
    #[arg(long, value_name = "FILE")]
    pub inputs: PathBuf,
    /// Where the outputs go (safetensors, written atomically).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Inference device: flex (CPU), or tch / tch-cuda:N / cuda:N where compiled in.
    #[arg(long, default_value = "flex", env = "NAVIFLEET_INFER_DEVICE")]
    pub device: DeviceSpec,
}

/// What `infer` prints.
#[derive(Debug)]
pub struct InferReport {
    out: PathBuf,
    source: String,
    outputs: Vec<(String, Vec<usize>)>,
    seconds: f64,
}

impl fmt::Display for InferReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "wrote {} from {} in {:.2} s", self.out.display(), self.source, self.seconds)?;
        for (name, shape) in &self.outputs {
            writeln!(f, "  {name} {shape:?}")?;
        }
        Ok(())
    }
}

/// Loads the checkpoint, runs the forward calls, writes the outputs.
pub fn run(args: &InferArgs) -> Result<InferReport> {
    let started = Instant::now();
    let device = args.device.device()?;
    let path = PathBuf::from(&args.checkpoint);
    let (_, policy) = if path.join(SIDECAR_FILE).is_file() {
        load_policy(&path, &device)?
    } else if path.is_file() {
        decode_policy_blob(&std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?, &device)?
    } else {
        let Some(store) = &args.store else {
            bail!(
                "{} is neither a policy folder nor a blob file; give --store DIR for a checkpoint id",
                args.checkpoint
            )
        };
        let (_, blob) = CheckpointStore::open(store)?.read_verified(&args.checkpoint)?;
        decode_policy_blob(&blob, &device)?
    };
    let inputs = read_inputs(&args.inputs)?;
    let outputs = probe(policy.model(), &inputs, &device)?;
    let named: Vec<_> = outputs.into_iter().collect();
    write_atomic(&args.out, &to_safetensors(&named)?)?;
    Ok(InferReport {
        out: args.out.clone(),
        source: args.checkpoint.clone(),
        outputs: named.iter().map(|(n, t)| (n.clone(), t.shape.clone())).collect(),
        seconds: started.elapsed().as_secs_f64(),
    })
}
