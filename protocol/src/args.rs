//! The network flags every navifleet binary flattens into its clap arguments
//! (`#[command(flatten)] net: NetworkArgs`), so all binaries take the same flags and env vars.

use std::path::PathBuf;

use crate::error::Result;
use crate::ids::Deployment;
use crate::keys::Keys;
use crate::network::{Mode, NetworkConfig, Role};

/// Shared network flags. Each overrides the matching [`NetworkConfig`] field only when given.
#[derive(Debug, Clone, PartialEq, clap::Args)]
pub struct NetworkArgs {
    /// Installation name: the `<deployment>` in every key `nf/<deployment>/...`.
    #[arg(long, env = "NAVIFLEET_DEPLOYMENT", default_value = "dev")]
    pub deployment: String,
    /// Zenoh mode [default: peer].
    #[arg(long, env = "NAVIFLEET_MODE", value_enum)]
    pub mode: Option<Mode>,
    /// Endpoint to listen on, repeatable or comma-separated (e.g. tcp/127.0.0.1:7447).
    #[arg(long = "listen", env = "NAVIFLEET_LISTEN", value_name = "ENDPOINT", value_delimiter = ',')]
    pub listen: Vec<String>,
    /// Endpoint to connect to, repeatable or comma-separated (e.g. tcp/trainer.lan:7447).
    #[arg(long = "connect", env = "NAVIFLEET_CONNECT", value_name = "ENDPOINT", value_delimiter = ',')]
    pub connect: Vec<String>,
    /// Do not connect anywhere (overrides the member default of connecting to the hub).
    #[arg(long, conflicts_with = "connect")]
    pub no_connect: bool,
    /// Enable multicast scouting (off by default: it reaches beyond this machine).
    #[arg(long)]
    pub multicast_scouting: bool,
    /// Raw Zenoh config override KEY:VALUE (JSON5 value), repeatable, applied last.
    #[arg(long = "cfg", value_name = "KEY:VALUE")]
    pub cfg: Vec<String>,
    /// Zenoh JSON5 config file used as the base (TLS, auth, ACL).
    #[arg(long = "zenoh-config", env = "NAVIFLEET_ZENOH_CONFIG", value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
}

impl NetworkArgs {
    /// `base` with every given flag applied (a service's config file section is the usual base).
    pub fn apply(&self, mut base: NetworkConfig) -> NetworkConfig {
        if let Some(mode) = self.mode {
            base.mode = mode;
        }
        if !self.listen.is_empty() {
            base.listen = self.listen.clone();
        }
        if !self.connect.is_empty() {
            base.connect = self.connect.clone();
        }
        if self.no_connect {
            base.connect.clear();
        }
        if self.multicast_scouting {
            base.multicast_scouting = true;
        }
        if self.zenoh_config.is_some() {
            base.zenoh_config_file = self.zenoh_config.clone();
        }
        base.cfg.extend(self.cfg.iter().cloned());
        base
    }

    /// The role's defaults with every given flag applied, validated.
    pub fn config(&self, role: Role) -> Result<NetworkConfig> {
        let net = self.apply(NetworkConfig::for_role(role));
        net.validate()?;
        Ok(net)
    }

    /// The validated deployment.
    pub fn deployment(&self) -> Result<Deployment> {
        Deployment::new(self.deployment.as_str())
    }

    /// The key space of the deployment.
    pub fn keys(&self) -> Result<Keys> {
        self.deployment().map(Keys::new)
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        net: NetworkArgs,
    }

    fn parse(args: &[&str]) -> NetworkArgs {
        Cli::try_parse_from(std::iter::once("bin").chain(args.iter().copied())).unwrap().net
    }

    #[test]
    fn flags_override_role_defaults() {
        let args = parse(&["--mode", "client", "--connect", "tcp/a:1,tcp/b:2", "--cfg", "k/x:1", "--deployment", "ci"]);
        let net = args.config(Role::Member).unwrap();
        assert_eq!(net.mode, Mode::Client);
        assert_eq!(net.connect, ["tcp/a:1", "tcp/b:2"]);
        assert_eq!(net.cfg, ["k/x:1"]);
        assert_eq!(args.keys().unwrap().trainer(), "nf/ci/trainer");
    }

    #[test]
    fn no_flags_keep_defaults() {
        let args = parse(&[]);
        assert_eq!(args.config(Role::Hub).unwrap(), NetworkConfig::for_role(Role::Hub));
        assert_eq!(args.deployment, "dev");
        assert!(parse(&["--no-connect"]).config(Role::Member).unwrap().connect.is_empty());
    }

    #[test]
    fn bad_values_are_refused() {
        assert!(parse(&["--deployment", "a/b"]).deployment().is_err());
        assert!(parse(&["--listen", "bogus"]).config(Role::Hub).is_err());
        assert!(Cli::try_parse_from(["bin", "--mode", "satellite"]).is_err());
    }
}
