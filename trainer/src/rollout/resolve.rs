//! Turning an operator's checkpoint reference (`latest`, a full id, a unique prefix) into a
//! checkpoint of the store, with a typed refusal when it names none or several.

use navifleet_protocol::{AdminErrorKind, CheckpointManifest, CheckpointRef};

/// The manifest `r` names among `manifests` (in [`CheckpointStore::list`] order, newest last).
///
/// [`CheckpointStore::list`]: navifleet_protocol::CheckpointStore::list
pub fn resolve<'a>(
    manifests: &'a [CheckpointManifest],
    r: &CheckpointRef,
) -> Result<&'a CheckpointManifest, (AdminErrorKind, String)> {
    match r {
        CheckpointRef::Latest => {
            manifests.last().ok_or_else(|| (AdminErrorKind::NotFound, "the checkpoint store is empty".to_owned()))
        }
        CheckpointRef::Prefix(p) => {
            let found: Vec<&CheckpointManifest> =
                manifests.iter().filter(|m| m.content.id.as_str().starts_with(p.as_str())).collect();
            match found.as_slice() {
                [one] => Ok(one),
                [] => Err((AdminErrorKind::NotFound, format!("no checkpoint {p} in the store"))),
                many => {
                    let ids: Vec<&str> = many.iter().take(5).map(|m| &m.content.id.as_str()[..16]).collect();
                    Err((
                        AdminErrorKind::Conflict,
                        format!("{p} is ambiguous: {} checkpoints start with it ({}...)", many.len(), ids.join(", ")),
                    ))
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use navifleet_protocol::{CHECKPOINT_FORMAT_VERSION, CheckpointId, ManifestContent, WireActionStats, WirePrior};

    use super::*;

    fn manifest(hex_start: u8, step: u64) -> CheckpointManifest {
        let mut sha = [0u8; 32];
        sha[0] = hex_start;
        sha[31] = step as u8;
        CheckpointManifest {
            content: ManifestContent {
                format_version: CHECKPOINT_FORMAT_VERSION,
                id: CheckpointId::from_sha256(&sha),
                parent: None,
                model_config_json: "{}".into(),
                action_stats: WireActionStats { min: [0.0; 2], max: [1.0; 2] },
                prior: WirePrior::Gaussian,
                step,
                epoch: 0,
                loader_cursor: vec![],
                eval: None,
                chunk_size: 1,
                total_size: 0,
                chunk_sha256: vec![],
                created_at_ms: 0,
                signer: [0; 32],
            },
            signature: [0; 64],
        }
    }

    #[test]
    fn latest_prefixes_and_ambiguity() {
        let all = [manifest(0xab, 1), manifest(0xac, 2), manifest(0xcd, 3)];
        assert_eq!(resolve(&all, &CheckpointRef::Latest).unwrap().content.step, 3);
        assert_eq!(resolve(&all, &CheckpointRef::Prefix("ab".into())).unwrap().content.step, 1);
        let full = CheckpointRef::exact(&all[1].content.id);
        assert_eq!(resolve(&all, &full).unwrap().content.step, 2);
        assert_eq!(resolve(&all, &CheckpointRef::Prefix("a".into())).unwrap_err().0, AdminErrorKind::Conflict);
        assert_eq!(resolve(&all, &CheckpointRef::Prefix("ff".into())).unwrap_err().0, AdminErrorKind::NotFound);
        assert_eq!(resolve(&[], &CheckpointRef::Latest).unwrap_err().0, AdminErrorKind::NotFound);
    }
}
