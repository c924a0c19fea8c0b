//! Environment servers: `nf/<d>/env/<env>/...`, queryables of an outside simulator that the
//! agent (`[environment] kind = "zenoh"`) and evaluation workers (`--eval-environment zenoh`)
//! query (docs/environment-protocol.md).
//!
//! One key per operation, each a queryable of the server named by `<env>`, so an ACL can let a
//! client drive exactly one simulator.

use super::{Family, Keys};
use crate::error::Result;
use crate::ids::EnvId;

/// Starts an episode: query payload `EnvReset`, reply `EnvStarted` or `EnvRefusal`.
pub const ENV_RESET: Family = Family { template: "env/{env}/reset", usage: "queryable: environment server" };
/// One control period: query payload `EnvAct`, reply `EnvStep` or `EnvRefusal`.
pub const ENV_ACT: Family = Family { template: "env/{env}/act", usage: "queryable: environment server" };

impl Keys {
    /// `nf/<d>/env/<env>/reset`.
    pub fn env_reset(&self, env: &EnvId) -> String {
        self.fill(&ENV_RESET, &[env.as_str()])
    }
    /// Parses [`Keys::env_reset`].
    pub fn parse_env_reset(&self, key: &str) -> Result<EnvId> {
        let [e] = self.split(&ENV_RESET, key)?;
        EnvId::new(e)
    }

    /// `nf/<d>/env/<env>/act`.
    pub fn env_act(&self, env: &EnvId) -> String {
        self.fill(&ENV_ACT, &[env.as_str()])
    }
    /// `nf/<d>/env/*/reset`: every environment server's reset (an ACL grant to clients).
    pub fn all_env_resets(&self) -> String {
        self.wildcard(&ENV_RESET)
    }

    /// `nf/<d>/env/*/act`: every environment server's act.
    pub fn all_env_acts(&self) -> String {
        self.wildcard(&ENV_ACT)
    }

    /// Parses [`Keys::env_act`].
    pub fn parse_env_act(&self, key: &str) -> Result<EnvId> {
        let [e] = self.split(&ENV_ACT, key)?;
        EnvId::new(e)
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{assert_zenoh_key, keys};
    use crate::ids::EnvId;

    #[test]
    fn environment_keys_round_trip() {
        let k = keys();
        let e = EnvId::new("sim-1").unwrap();
        assert_eq!(k.env_reset(&e), "nf/lab-1/env/sim-1/reset");
        assert_eq!(k.env_act(&e), "nf/lab-1/env/sim-1/act");
        assert_eq!(k.parse_env_reset(&k.env_reset(&e)).unwrap(), e);
        assert_eq!(k.parse_env_act(&k.env_act(&e)).unwrap(), e);
        assert_zenoh_key(&k.env_reset(&e));
        assert_zenoh_key(&k.env_act(&e));
        assert!(k.parse_env_reset(&k.env_act(&e)).is_err());
        assert!(k.parse_env_act("nf/lab-1/env/a*b/act").is_err());
        assert!(k.parse_env_act("nf/lab-2/env/sim-1/act").is_err());
        assert!(k.parse_env_reset("nf/lab-1/env/sim-1/reset/x").is_err());
        assert_eq!(k.all_env_resets(), "nf/lab-1/env/*/reset");
        assert_eq!(k.all_env_acts(), "nf/lab-1/env/*/act");
    }
}
