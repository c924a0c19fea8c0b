//! The demo's files: its folder layout and the configuration each process runs with. They are
//! ordinary `trainer.toml` / `agent.toml` / simulator files, written into the demo folder so a
//! user can read them and re-run any step by hand.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use navifleet_trainer::config::TrainerConfig;

/// The demo's settings that shape the files (the flags of `demo`).
#[derive(Debug, Clone)]
pub struct DemoPlan {
    /// Expert episodes to synthesise.
    pub episodes: u32,
    /// Policy steps of the base run.
    pub steps: u64,
    /// Policy steps of the fine-tune.
    pub finetune_steps: u64,
    /// Samples per batch.
    pub batch_size: usize,
    /// Evaluation routes per world (before and after).
    pub eval_episodes: u64,
    /// Control-step cap of an episode, in evaluation and on the robots.
    pub max_steps: u32,
    /// Sampler steps k, for evaluation and on the robots.
    pub k: u32,
    /// Compute device of training and evaluation.
    pub device: String,
    /// The rollout's quality gate.
    pub gate: String,
}

/// Where everything lives under the demo folder.
#[derive(Debug, Clone)]
pub struct Layout {
    /// The demo folder.
    pub root: PathBuf,
}

impl Layout {
    /// The layout under `root` (an absolute path, so the files work from any folder).
    pub fn new(root: &Path) -> Result<Layout> {
        let root = std::path::absolute(root).with_context(|| format!("resolving {}", root.display()))?;
        Ok(Layout { root })
    }

    /// The trainer's signing key (its `.pub` beside it is what workers and robots trust).
    pub fn key(&self) -> PathBuf {
        self.root.join("keys/trainer.key")
    }
    /// The public half of [`Layout::key`].
    pub fn public_key(&self) -> PathBuf {
        self.root.join("keys/trainer.pub")
    }
    /// Expert demonstrations (MCAP episodes) from the simulator.
    pub fn expert(&self) -> PathBuf {
        self.root.join("data/expert")
    }
    /// Held-out expert episodes in a world the training data does not use, for the training
    /// run's diagnostics (the distance head and the action error on unseen views).
    pub fn heldout(&self) -> PathBuf {
        self.root.join("data/heldout")
    }
    /// Episodes the robots uploaded, as ingest stored them (`<robot>/<episode>.mcap`).
    pub fn fleet(&self) -> PathBuf {
        self.root.join("fleet")
    }
    /// The checkpoint store every trainer process of the demo shares.
    pub fn store(&self) -> PathBuf {
        self.root.join("checkpoints")
    }
    /// Training runs (`base`, `finetune`).
    pub fn runs(&self) -> PathBuf {
        self.root.join("runs")
    }
    /// One robot's own folder (checkpoint cache, state, spool).
    pub fn robot(&self, robot: &str) -> PathBuf {
        self.root.join("robots").join(robot)
    }
    /// One worker's checkpoint cache.
    pub fn worker_cache(&self, worker: &str) -> PathBuf {
        self.root.join("workers").join(worker)
    }
    /// Every process's log.
    pub fn logs(&self) -> PathBuf {
        self.root.join("logs")
    }
    /// Charts and pictures.
    pub fn plots(&self) -> PathBuf {
        self.root.join("plots")
    }
    /// The simulator settings shared by synthesis, evaluation and the robots.
    pub fn sim_config(&self) -> PathBuf {
        self.root.join("sim.toml")
    }
    /// The trainer configuration of both runs and the daemon.
    pub fn trainer_config(&self) -> PathBuf {
        self.root.join("trainer.toml")
    }
    /// The robots' configuration.
    pub fn agent_config(&self) -> PathBuf {
        self.root.join("agent.toml")
    }

    /// Whether the folder holds something (a file where the folder should be counts).
    fn occupied(&self) -> Result<bool> {
        if !self.root.exists() {
            return Ok(false);
        }
        if !self.root.is_dir() {
            bail!("{} is not a folder", self.root.display());
        }
        Ok(std::fs::read_dir(&self.root).with_context(|| format!("reading {}", self.root.display()))?.next().is_some())
    }

    /// An error unless the folder is missing, empty, or `force` allows replacing it. `force`
    /// only ever replaces an earlier demo's folder (one with `logs/demo.log`), never a folder
    /// that merely happens to be named.
    pub fn check_free(&self, force: bool) -> Result<()> {
        if !self.occupied()? {
            return Ok(());
        }
        if !force {
            bail!("{} already exists; pass --force to replace it, or --out another folder", self.root.display());
        }
        if !self.logs().join("demo.log").is_file() {
            bail!("{} is not an earlier demo's folder (no logs/demo.log): not replacing it", self.root.display());
        }
        Ok(())
    }

    /// Creates the folder (replacing it with `force`) and its subfolders. A folder that holds
    /// something is never touched without `force`.
    pub fn create(&self, force: bool) -> Result<()> {
        self.check_free(force)?;
        if self.occupied()? {
            std::fs::remove_dir_all(&self.root).with_context(|| format!("removing {}", self.root.display()))?;
        }
        for dir in
            [self.root.join("keys"), self.expert(), self.fleet(), self.store(), self.runs(), self.logs(), self.plots()]
        {
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        Ok(())
    }

    /// Writes the simulator, trainer and agent configurations; the trainer's is loaded back and
    /// validated, so a bad flag fails here and not in the middle of the demo.
    pub fn write_configs(&self, plan: &DemoPlan) -> Result<()> {
        write(&self.sim_config(), SIM_TOML)?;
        write(&self.trainer_config(), &self.trainer_toml(plan))?;
        TrainerConfig::load(&self.trainer_config()).context("the demo's trainer.toml")?;
        write(&self.agent_config(), &self.agent_toml(plan))
    }

    fn trainer_toml(&self, p: &DemoPlan) -> String {
        format!(
            r#"# The demo's trainer configuration (navifleet-trainer demo). Every other setting has the
# default listed in trainer/config/trainer.toml.
[run]
name = "base"
out_dir = "{runs}"
device = "{device}"

[model]
preset = "small"

[optim]
lr = 0.0003

[schedule]
kind = "constant"

[train]
epochs = 1000
max_steps = {steps}
log_every_steps = 5
state_every_steps = 100
publish_every_epochs = 0

[loader]
batch_size = {batch}

[data]
source = "workers"

[checkpoint]
key = "{key}"
store = "{store}"
keep_last = 20

# Held-out episodes (world 103, which no training episode uses): the distance head against the
# predict-the-mean baseline, the action error and the denoising error per σ, during training
# (runs/<run>/diagnostics.csv and plots/diagnostics-*.png).
[diagnostics]
data = ["{heldout}"]
every_steps = 500
max_samples = 96
k = [{k}]
num_samples = 4

# Unseen routes (task seeds 100..) in the worlds the expert data comes from; the same for the
# base checkpoint and the fine-tuned one.
[eval]
at_end = true
scenes = ["indoor"]
world_seeds = [101, 102]
tasks = ["basic"]
episodes = {eval_episodes}
first_seed = 100
k = [{k}]
num_samples = 4
max_steps = {max_steps}
sim_config = "{sim}"
trajectories = 4
timeout_s = 1800

[fleet]
episodes_dir = "{fleet}"
mix = "fleet=0.3,base=0.7"
select = ["success", "intervention"]

[rollout]
canary = 1
waves = [100]
gate = "{gate}"
min_episodes = 1
stage_timeout_s = 900
tick_ms = 500
"#,
            runs = self.runs().display(),
            device = p.device,
            steps = p.steps,
            batch = p.batch_size,
            key = self.key().display(),
            store = self.store().display(),
            heldout = self.heldout().display(),
            eval_episodes = p.eval_episodes,
            max_steps = p.max_steps,
            k = p.k,
            sim = self.sim_config().display(),
            fleet = self.fleet().display(),
            gate = p.gate,
        )
    }

    fn agent_toml(&self, p: &DemoPlan) -> String {
        format!(
            r#"# The demo robots' configuration (navifleet-trainer demo). Every other setting has the
# default listed in fleet-agent/config/agent.toml.
[agent]
shutdown_upload_grace_ms = 20000

[checkpoints]
retry_initial_ms = 500
retry_max_ms = 5000

# The demo's robots share two cores with the trainer, the worker and each other, so an inference
# may take longer than a real robot's control period; the budget is widened accordingly (a real
# robot keeps the default: one control period).
[control]
latency_budget_ms = 3000
max_overrun_fraction = 0.5
max_steps = {max_steps}

[sampler]
k = {k}
candidates = 4

[upload]
offer_interval_ms = 1000
max_offer_interval_ms = 4000

[status]
interval_ms = 500

# Routes the policy was neither trained nor evaluated on (task seeds 200..), driven back to back;
# the simulated operator takes over when a robot strays (HG-DAgger), and those ticks are labelled.
[environment.sim]
config_file = "{sim}"
realtime = false
scenes = ["indoor"]
world_seeds = [101, 102]
first_seed = 200
seeds = 20

[environment.sim.operator]
enabled = true
"#,
            k = p.k,
            max_steps = p.max_steps,
            sim = self.sim_config().display(),
        )
    }
}

/// Short indoor routes, so that a policy trained for minutes on a CPU has a chance to reach goals;
/// the camera the synthesised episodes record with.
const SIM_TOML: &str = r#"# The demo's simulator settings (sim/config/default.toml lists every other one).
[tasks]
route_length_m = [3.0, 6.0]

[camera]
width = 160
height = 120
"#;

fn write(path: &Path, text: &str) -> Result<()> {
    navifleet_dataset::write_atomic(path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))
}
