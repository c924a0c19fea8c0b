//! `checkpoints`: the store as a table, newest last.

use std::fmt::Write;
use std::path::PathBuf;

use anyhow::Result;
use navifleet_policy::checkpoint::read_blob_sidecar;
use navifleet_protocol::transfer::CheckpointStore;

/// Flags of `checkpoints`.
#[derive(Debug, clap::Args)]
pub struct CheckpointsArgs {
    /// The checkpoint store (a run's `checkpoints/` folder).
    #[arg(long)]
    pub store: PathBuf,
}

/// Lists the store.
pub fn run(args: &CheckpointsArgs) -> Result<String> {
    let store = CheckpointStore::open(&args.store)?;
    let mut out = String::from(
        "| id | step | epoch | MiB | parent | success | collisions/trial | origin |\n|---|---:|---:|---:|---|---:|---:|---|\n",
    );
    for m in store.list()? {
        let c = &m.content;
        let parent = c.parent.as_ref().map(|p| p.as_str()[..12].to_owned()).unwrap_or_else(|| "—".into());
        let (s, col) = match &c.eval {
            Some(e) => (format!("{:.2}", e.success_rate), format!("{:.2}", e.collisions_per_episode)),
            None => ("—".into(), "—".into()),
        };
        // Trained here unless the sidecar says where the weights came from (an import).
        let origin = match store.blob_path(&c.id).map(|p| read_blob_sidecar(&p)) {
            Ok(Ok(side)) => side.origin.unwrap_or_else(|| "trained".into()),
            Ok(Err(e)) => format!("unreadable sidecar: {e}"),
            Err(e) => format!("no blob: {e}"),
        };
        let _ = writeln!(
            out,
            "| {} | {} | {} | {:.2} | {parent} | {s} | {col} | {origin} |",
            c.id,
            c.step,
            c.epoch,
            c.total_size as f64 / (1 << 20) as f64
        );
    }
    Ok(out)
}
