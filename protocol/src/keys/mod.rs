//! The navifleet key space, defined once. No other crate formats a key string.
//!
//! Every key is `nf/<deployment>/<family path>`. A [`Family`] is a path template such as
//! `workers/{worker}`; [`Keys`] (bound to one deployment) has, per family, a constructor, a parser
//! right beside it, and where subscribers need one a wildcard form built from the same template,
//! so the three can never drift apart. Variable segments are validated ids
//! ([`crate::ids`]) or canonical decimal numbers, so a built key never contains `*`, `$`, `#` or `?`.
//!
//! The families, grouped by plane, are in [`train`] (membership, the data plane, evaluation),
//! [`distribution`] (checkpoints and the fleet), [`admin`] (the operator's rollout endpoint) and
//! [`environment`] (outside simulators' reset / act queryables);
//! the table is [`FAMILIES`].

pub mod admin;
pub mod distribution;
pub mod environment;
pub mod train;

use crate::error::{Error, Result};
use crate::ids::Deployment;

/// First segment of every navifleet key.
pub const ROOT: &str = "nf";

/// A key family: the path after `nf/<deployment>/`, with `{name}` marking a variable segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Family {
    /// The template, e.g. `train/batch/{worker}/{lease}`.
    pub template: &'static str,
    /// How the key is used (liveliness, pub/sub, queryable), for docs and ops ACLs.
    pub usage: &'static str,
}

/// Every family, for documentation, ACL generation and tests.
pub const FAMILIES: &[Family] = &[
    train::TRAINER,
    train::WORKER,
    train::SHARDS,
    train::LEASE,
    train::BATCH,
    train::CREDIT,
    train::PROGRESS,
    train::EVAL_WORKER,
    train::EVAL_JOBS,
    train::EVAL_RESULTS,
    distribution::CKPT_LATEST,
    distribution::CKPT_MANIFEST,
    distribution::CKPT_CHUNK,
    distribution::AGENT,
    distribution::DESIRED,
    distribution::STATUS,
    distribution::EPISODE_OFFER,
    distribution::EPISODE_CHUNK,
    distribution::EPISODE_ACK,
    admin::ROLLOUT_ADMIN,
    environment::ENV_RESET,
    environment::ENV_ACT,
];

fn is_var(segment: &str) -> bool {
    segment.starts_with('{') && segment.ends_with('}')
}

/// Key builder and parser for one deployment.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    deployment: Deployment,
}

impl Keys {
    /// Keys of `deployment`.
    pub fn new(deployment: Deployment) -> Self {
        Self { deployment }
    }

    /// The deployment these keys belong to.
    pub fn deployment(&self) -> &Deployment {
        &self.deployment
    }

    /// `nf/<d>/**`: everything of this deployment (monitoring, ACLs).
    pub fn everything(&self) -> String {
        format!("{ROOT}/{}/**", self.deployment)
    }

    /// Fills the variables of `family` in order. `vars` are already-validated ids or numbers, or
    /// `*` for a wildcard form; the count always matches because only this module calls it.
    fn fill(&self, family: &Family, vars: &[&str]) -> String {
        let mut key = format!("{ROOT}/{}", self.deployment);
        let mut vars = vars.iter();
        for segment in family.template.split('/') {
            key.push('/');
            if is_var(segment) {
                key.push_str(vars.next().copied().unwrap_or("*"));
            } else {
                key.push_str(segment);
            }
        }
        key
    }

    /// The wildcard form of `family`: every variable segment replaced by `*`.
    fn wildcard(&self, family: &Family) -> String {
        self.fill(family, &[])
    }

    /// Matches `key` against `family` and returns its `N` variable segments, in order.
    fn split<'k, const N: usize>(&self, family: &Family, key: &'k str) -> Result<[&'k str; N]> {
        let bad = |reason: String| Error::InvalidKey { key: key.to_owned(), family: family.template, reason };
        let mut parts = key.split('/');
        if parts.next() != Some(ROOT) {
            return Err(bad(format!("does not start with `{ROOT}/`")));
        }
        match parts.next() {
            Some(d) if d == self.deployment.as_str() => {}
            other => return Err(bad(format!("deployment {other:?} is not {:?}", self.deployment.as_str()))),
        }
        let mut out = [""; N];
        let mut n = 0;
        for segment in family.template.split('/') {
            let Some(part) = parts.next() else {
                return Err(bad("too few segments".into()));
            };
            if is_var(segment) {
                if n == N {
                    return Err(bad("template has more variables than expected".into()));
                }
                out[n] = part;
                n += 1;
            } else if part != segment {
                return Err(bad(format!("segment {part:?} is not `{segment}`")));
            }
        }
        if parts.next().is_some() {
            return Err(bad("too many segments".into()));
        }
        if n != N {
            return Err(bad("template has fewer variables than expected".into()));
        }
        Ok(out)
    }
}

/// Parses a canonical decimal segment (no sign, no leading zeros) so that parse ∘ format is the identity.
fn parse_number(family: &Family, key: &str, segment: &str) -> Result<u64> {
    let canonical = !segment.is_empty()
        && segment.bytes().all(|b| b.is_ascii_digit())
        && (segment == "0" || !segment.starts_with('0'));
    let value = if canonical { segment.parse::<u64>().ok() } else { None };
    value.ok_or_else(|| Error::InvalidKey {
        key: key.to_owned(),
        family: family.template,
        reason: format!("segment {segment:?} is not a canonical decimal number"),
    })
}

/// Like [`parse_number`] for `u32` segments (chunk indices).
fn parse_index(family: &Family, key: &str, segment: &str) -> Result<u32> {
    let value = parse_number(family, key, segment)?;
    u32::try_from(value).map_err(|_| Error::InvalidKey {
        key: key.to_owned(),
        family: family.template,
        reason: format!("index {value} does not fit in u32"),
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn keys() -> Keys {
        Keys::new(Deployment::new("lab-1").unwrap())
    }

    /// Asserts that `key` is a canonical Zenoh key expression.
    pub(crate) fn assert_zenoh_key(key: &str) {
        let ke = zenoh::key_expr::KeyExpr::try_from(key.to_owned()).unwrap();
        assert_eq!(ke.as_str(), key, "not canonical");
    }

    #[test]
    fn every_family_is_well_formed_and_distinct() {
        let k = keys();
        let mut seen = std::collections::HashSet::new();
        for family in FAMILIES {
            let wildcard = k.wildcard(family);
            assert_zenoh_key(&wildcard);
            assert!(seen.insert(wildcard), "duplicate family {}", family.template);
        }
        assert_zenoh_key(&k.everything());
    }

    #[test]
    fn split_rejects_other_deployments_and_shapes() {
        let k = keys();
        let f = &train::WORKER;
        assert_eq!(k.split::<1>(f, "nf/lab-1/workers/w1").unwrap(), ["w1"]);
        for bad in [
            "",
            "nf",
            "xx/lab-1/workers/w1",
            "nf/lab-2/workers/w1",
            "nf/lab-1/worker/w1",
            "nf/lab-1/workers",
            "nf/lab-1/workers/w1/extra",
        ] {
            let err = k.split::<1>(f, bad).unwrap_err();
            assert!(matches!(err, Error::InvalidKey { .. }), "{bad}");
        }
    }

    #[test]
    fn numbers_are_canonical() {
        let f = &train::BATCH;
        assert_eq!(parse_number(f, "k", "0").unwrap(), 0);
        assert_eq!(parse_number(f, "k", "18446744073709551615").unwrap(), u64::MAX);
        for bad in ["", "01", "+1", "-1", "1a", "18446744073709551616", "*"] {
            assert!(parse_number(f, "k", bad).is_err(), "{bad}");
        }
        assert!(parse_index(f, "k", "4294967296").is_err());
    }
}
