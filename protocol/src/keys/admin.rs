//! Operator endpoints: `nf/<d>/rollout/...`, served by the trainer's control-plane daemon
//! (`navifleet-trainer serve`) and queried by the admin CLI (`navifleet-trainer rollout ...`,
//! `fleet status`).
//!
//! One queryable rather than a key per operation: every request is a typed
//! [`RolloutRequest`](crate::RolloutRequest), so a new operation is a new enum variant, not a new
//! key an ACL must learn; an ACL confines operators to this one key.

use super::{Family, Keys};
use crate::error::Result;

/// The rollout daemon's admin queryable: request payload `RolloutRequest`, reply `RolloutReply`.
pub const ROLLOUT_ADMIN: Family =
    Family { template: "rollout/admin", usage: "queryable: trainer daemon (admin CLI → controller)" };

impl Keys {
    /// `nf/<d>/rollout/admin`: where admin requests go.
    pub fn rollout_admin(&self) -> String {
        self.fill(&ROLLOUT_ADMIN, &[])
    }
    /// Parses [`Keys::rollout_admin`].
    pub fn parse_rollout_admin(&self, key: &str) -> Result<()> {
        self.split::<0>(&ROLLOUT_ADMIN, key).map(|[]| ())
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{assert_zenoh_key, keys};

    #[test]
    fn admin_round_trips() {
        let k = keys();
        assert_eq!(k.rollout_admin(), "nf/lab-1/rollout/admin");
        k.parse_rollout_admin(&k.rollout_admin()).unwrap();
        assert_zenoh_key(&k.rollout_admin());
        assert!(k.parse_rollout_admin("nf/lab-1/rollout/admin/x").is_err());
        assert!(k.parse_rollout_admin("nf/lab-2/rollout/admin").is_err());
        assert!(k.parse_rollout_admin(&k.agents()).is_err());
    }
}
