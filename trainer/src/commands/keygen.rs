//! `keygen`: the trainer's ed25519 key pair. The secret key signs every checkpoint manifest; the
//! public key file is what workers and robots are configured to trust (`--trusted-key`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use navifleet_protocol::transfer::TrainerKey;

/// Flags of `keygen`.
#[derive(Debug, clap::Args)]
pub struct KeygenArgs {
    /// Where to write the secret key (mode 0600; an existing file is never overwritten).
    #[arg(long, default_value = "trainer.key", env = "NAVIFLEET_TRAINER_KEY")]
    pub out: PathBuf,
}

/// Creates the key pair; prints the public key.
pub fn run(args: &KeygenArgs) -> Result<String> {
    let key = TrainerKey::generate()?;
    key.save(&args.out).with_context(|| format!("writing {}", args.out.display()))?;
    let public = super::public_key_path(&args.out);
    key.public().save(&public).with_context(|| format!("writing {}", public.display()))?;
    Ok(format!(
        "secret key: {}\npublic key: {} ({})\ngive the public key file to workers and robots (--trusted-key)",
        args.out.display(),
        public.display(),
        key.public()
    ))
}
