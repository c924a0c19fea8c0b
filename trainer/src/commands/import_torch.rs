//! `import-torch`: an official PyTorch checkpoint (NaviBridger's or NoMaD's `state_dict()`)
//! becomes a navifleet checkpoint — signed into a store, so it is evaluated, rolled out and
//! fine-tuned like any other, or written as a checkpoint folder.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use navifleet_policy::checkpoint::{
    FORMAT_VERSION, PolicySidecar, SIDECAR_FILE, encode_policy_blob_with, save_policy_with,
};
use navifleet_policy::torch_state::{self, OfficialModel};
use navifleet_policy::{ActionStats, Method, PolicyConfig, PriorKind};
use navifleet_protocol::WireActionStats;
use navifleet_protocol::transfer::{CheckpointStore, ManifestDraft};

use navifleet_trainer::publish::{now_ms, wire_prior};

/// The official network a state dict comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ModelArg {
    /// NaviBridger's `NaviBridge` (a bridge policy).
    Navibridge,
    /// NoMaD's `NoMaD` (the DDPM method; no states head, which stays at its initial values).
    Nomad,
}

/// The generative method the imported policy runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodArg {
    /// The diffusion bridge (NaviBridger).
    Bridge,
    /// The DDPM baseline (NoMaD).
    Ddpm,
}

/// Flags of `import-torch`.
#[derive(Debug, clap::Args)]
pub struct ImportTorchArgs {
    /// The state dict: what `torch.save(model.state_dict())` writes (`.pth`, `.pt`), or a
    /// `.safetensors` file of the same tensors. `nn.DataParallel`'s `module.` prefix is accepted.
    #[arg(long, value_name = "FILE")]
    pub state_dict: PathBuf,
    /// The official network that wrote it.
    #[arg(long, value_enum, default_value = "navibridge")]
    pub model: ModelArg,
    /// The method the policy runs (default: the network's own — bridge for NaviBridge, DDPM for
    /// NoMaD). `--model nomad --method bridge` starts a bridge from NoMaD's weights: the vision
    /// encoder and distance head carry over as they are; the UNet only as an initialisation (it
    /// was trained to predict ε at integer DDPM steps, not the bridge's denoiser), so fine-tune
    /// it (`finetune --from`); the states head starts from its initial values.
    #[arg(long, value_enum)]
    pub method: Option<MethodArg>,
    /// The prior the policy starts its bridge from (gaussian, rule, cvae; bridge policies only).
    #[arg(long, value_name = "PRIOR", default_value = "gaussian")]
    pub prior: PriorKind,
    /// The official CVAE prior checkpoint (`{"net": state_dict, "ema": …}` or its bare
    /// `state_dict`); required with `--prior cvae`.
    #[arg(long, value_name = "FILE")]
    pub cvae: Option<PathBuf>,
    /// The action statistics the policy was trained with, `MIN_DX,MIN_DY,MAX_DX,MAX_DY` in
    /// normalised waypoint units (default: the official data config's -2.5,-4,5,4).
    #[arg(long, value_name = "MIN_DX,MIN_DY,MAX_DX,MAX_DY")]
    pub action_stats: Option<String>,
    /// The checkpoint store to sign the checkpoint into (a run's `checkpoints/`; created if
    /// missing).
    #[arg(long, value_name = "DIR", env = "NAVIFLEET_STORE", required_unless_present = "out", conflicts_with = "out")]
    pub store: Option<PathBuf>,
    /// The trainer's signing key (with `--store`).
    #[arg(long, default_value = "trainer.key", env = "NAVIFLEET_TRAINER_KEY")]
    pub key: PathBuf,
    /// Write a checkpoint folder (`model.safetensors`, `policy.json`, …) instead of a store entry.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

/// Parses `MIN_DX,MIN_DY,MAX_DX,MAX_DY`.
pub fn parse_action_stats(text: &str) -> Result<ActionStats> {
    let v: Vec<f64> = text
        .split(',')
        .map(|p| p.trim().parse::<f64>().with_context(|| format!("--action-stats: `{p}` is not a number")))
        .collect::<Result<_>>()?;
    let [a, b, c, d] = v.as_slice() else {
        bail!("--action-stats needs 4 numbers MIN_DX,MIN_DY,MAX_DX,MAX_DY, got {}", v.len())
    };
    if !(v.iter().all(|x| x.is_finite()) && a < c && b < d) {
        bail!("--action-stats: each minimum must be below its maximum, finite ({text})");
    }
    Ok(ActionStats { min: [*a, *b], max: [*c, *d] })
}

fn sha256_file(path: &Path) -> Result<String> {
    Ok(hex::encode(navifleet_dataset::file_sha256(path)?))
}

/// Imports the state dict; nothing is written unless every check passed.
pub fn run(args: &ImportTorchArgs) -> Result<String> {
    let t0 = Instant::now();
    let (official, native) = match args.model {
        ModelArg::Navibridge => (OfficialModel::NaviBridge, Method::Bridge),
        ModelArg::Nomad => (OfficialModel::Nomad, Method::Ddpm),
    };
    let method = match args.method {
        None => native,
        Some(MethodArg::Bridge) => Method::Bridge,
        Some(MethodArg::Ddpm) => Method::Ddpm,
    };
    let prior = args.prior;
    if method == Method::Ddpm && prior != PriorKind::Gaussian {
        bail!("a DDPM policy starts from Gaussian noise: --prior {prior} does not apply");
    }
    if (prior == PriorKind::Cvae) != args.cvae.is_some() {
        bail!("--cvae FILE goes with --prior cvae, and only with it");
    }
    if let Some(out) = &args.out
        && out.join(SIDECAR_FILE).exists()
    {
        bail!("{} already holds a policy; choose another --out", out.display());
    }
    let mut config = PolicyConfig::reference();
    config.method = method;
    config.prior.kind = prior;
    if let Some(s) = &args.action_stats {
        config.action_stats = parse_action_stats(s)?;
    }
    config.validate()?;

    let device = Device::flex();
    let (container, state) = torch_state::read_state_dict(&args.state_dict)?;
    let tensors = state.len();
    let imported = torch_state::import(state, official, config.init_model(&device)?)
        .with_context(|| format!("importing {}", args.state_dict.display()))?;
    let cvae = match &args.cvae {
        Some(path) => {
            let (_, state) = torch_state::read_state_dict(path)?;
            Some(
                torch_state::import_cvae(state, config.init_cvae(&device)?)
                    .with_context(|| format!("importing the CVAE prior {}", path.display()))?,
            )
        }
        None => None,
    };
    let file_name = args.state_dict.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let mut origin = format!(
        "imported from the official {official:?} state dict {file_name} (sha256 {}, {container:?})",
        sha256_file(&args.state_dict)?
    );
    if let Some(c) = &args.cvae {
        origin.push_str(&format!("; CVAE prior from {} (sha256 {})", c.display(), sha256_file(c)?));
    }
    if let Some(p) = imported.stripped_prefix {
        tracing::info!("the state dict's keys carried nn.DataParallel's `{p}` prefix; stripped");
    }
    let sidecar = PolicySidecar {
        format_version: FORMAT_VERSION,
        config: config.clone(),
        prior,
        has_cvae: cvae.is_some(),
        origin: Some(origin.clone()),
    };
    let carried = torch_state::to_safetensors(&imported.carried)?;
    let destination = match (&args.out, &args.store) {
        (Some(out), _) => {
            save_policy_with(out, &sidecar, &imported.model, cvae.as_ref(), Some(&carried))?;
            format!("checkpoint folder {}", out.display())
        }
        (None, Some(store)) => {
            let key = super::load_key(&args.key)?;
            let blob = encode_policy_blob_with(&sidecar, &imported.model, cvae.as_ref(), Some(&carried))?;
            let store =
                CheckpointStore::open(store).with_context(|| format!("opening the store {}", store.display()))?;
            let stats = config.action_stats;
            let draft = ManifestDraft {
                parent: None,
                model_config_json: serde_json::to_string(&config)?,
                action_stats: WireActionStats { min: stats.min, max: stats.max },
                prior: wire_prior(prior),
                step: 0,
                epoch: 0,
                loader_cursor: Vec::new(),
                eval: None,
                created_at_ms: now_ms(),
            };
            let manifest =
                store.publish(&blob, draft, navifleet_trainer::config::CheckpointConfig::default().chunk_size, &key)?;
            tracing::info!(id = %manifest.content.id, "imported checkpoint");
            format!("checkpoint {} in {}", manifest.content.id, store.root().display())
        }
        (None, None) => bail!("give --store DIR or --out DIR"),
    };
    Ok(format!(
        "| | |\n|---|---|\n| wrote | {destination} |\n| from | {origin} |\n| network | {official:?}, method {method:?}, prior {prior:?} |\n| tensors | {tensors} read, {} kept beside the weights (unused by the official forward) |\n| took | {:.2} s |",
        imported.carried.len(),
        t0.elapsed().as_secs_f64()
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_stats_parse_and_refuse() {
        let s = parse_action_stats("-2.5, -4, 5, 4").unwrap();
        assert_eq!((s.min, s.max), ([-2.5, -4.0], [5.0, 4.0]));
        assert!(parse_action_stats("1,2,3").is_err());
        assert!(parse_action_stats("5,0,1,1").is_err());
        assert!(parse_action_stats("a,b,c,d").is_err());
        assert!(parse_action_stats("0,0,NaN,1").is_err());
    }
}
