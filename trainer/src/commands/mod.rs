//! One module per subcommand: its flags (a clap `Args` struct) and `run(&args) -> Result<String>`.

pub mod action_mse;
pub mod checkpoints;
pub mod eval;
pub mod export_torch;
pub mod finetune;
pub mod fleet;
pub mod import_torch;
pub mod keygen;
pub mod rollout;
pub mod serve;
pub mod train;

use std::path::PathBuf;

use anyhow::{Context, Result};
use navifleet_protocol::transfer::TrainerKey;

/// The public key file written beside a secret key file (`trainer.key` → `trainer.pub`).
pub fn public_key_path(secret: &std::path::Path) -> PathBuf {
    secret.with_extension("pub")
}

/// Loads the trainer's secret key, saying how to create one when it is missing.
pub fn load_key(path: &std::path::Path) -> Result<TrainerKey> {
    if !path.exists() {
        anyhow::bail!(
            "no signing key at {} (create one with `navifleet-trainer keygen --out {}`)",
            path.display(),
            path.display()
        );
    }
    TrainerKey::load(path).with_context(|| format!("loading signing key {}", path.display()))
}
