//! Expanding `[eval]` into evaluations: one per sampler-step count k (plus the prior alone when
//! `source` is on), each over the same episodes — every (scene, world seed, task, task seed)
//! combination — so rows of the report compare like with like.
//!
//! Each oracle in `oracle` adds evaluations after the normal ones, over the same episodes:
//! `true_localisation` one per k (the action generator is what k changes), `expert_actions` one
//! only (no action is generated, so k does not matter; it carries the first bridge k so its row
//! sits beside that one). A repeated oracle, or `none`, adds nothing.

use navifleet_protocol::{CheckpointId, EvalEpisodeSpec, EvalOracle, WirePrior};

use crate::config::EvalConfig;

/// One evaluation: a checkpoint run with one (prior, k) over a list of episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalRequest {
    /// Unique per trainer run; every job and result carries it.
    pub eval: u64,
    /// The checkpoint.
    pub checkpoint: CheckpointId,
    /// Prior that starts the bridge.
    pub prior: WirePrior,
    /// Sampler steps (0 = the prior alone).
    pub k: u32,
    /// Candidate chunks per control step.
    pub num_samples: u32,
    /// Control-step cap per episode.
    pub max_steps: u32,
    /// Simulator configuration (TOML) every worker runs with.
    pub sim_config: String,
    /// JPEG round trip of the camera frames (0: lossless).
    pub jpeg_quality: u8,
    /// What the workers replace with ground truth (none: the policy alone).
    pub oracle: EvalOracle,
    /// The episodes, `index` = position.
    pub episodes: Vec<EvalEpisodeSpec>,
}

/// The episodes `[eval]` describes, indexed in order.
pub fn episodes(cfg: &EvalConfig) -> Vec<EvalEpisodeSpec> {
    let mut out = Vec::new();
    for scene in &cfg.scenes {
        for &world_seed in &cfg.world_seeds {
            for task in &cfg.tasks {
                for seed in cfg.first_seed..cfg.first_seed + cfg.episodes {
                    let index = out.len() as u32;
                    out.push(EvalEpisodeSpec { index, scene: scene.clone(), world_seed, task: task.clone(), seed });
                }
            }
        }
    }
    out
}

/// The evaluations of `checkpoint` that `[eval]` asks for; ids start at `first_id`.
pub fn plan(
    cfg: &EvalConfig,
    checkpoint: &CheckpointId,
    prior: WirePrior,
    sim_config: &str,
    first_id: u64,
) -> Vec<EvalRequest> {
    let eps = episodes(cfg);
    let ks: Vec<u32> = cfg.source.then_some(0).into_iter().chain(cfg.k.iter().copied().filter(|&k| k > 0)).collect();
    let mut runs: Vec<(u32, EvalOracle)> = ks.iter().map(|&k| (k, EvalOracle::None)).collect();
    let mut seen = vec![EvalOracle::None];
    for &oracle in &cfg.oracle {
        if seen.contains(&oracle) {
            continue;
        }
        seen.push(oracle);
        match oracle {
            EvalOracle::None => {}
            EvalOracle::TrueLocalisation => runs.extend(ks.iter().map(|&k| (k, oracle))),
            EvalOracle::ExpertActions => {
                let k = ks.iter().copied().find(|&k| k > 0).or_else(|| ks.first().copied());
                runs.extend(k.map(|k| (k, oracle)));
            }
        }
    }
    runs.into_iter()
        .enumerate()
        .map(|(i, (k, oracle))| EvalRequest {
            eval: first_id + i as u64,
            checkpoint: checkpoint.clone(),
            prior,
            k,
            num_samples: cfg.num_samples,
            max_steps: cfg.max_steps,
            sim_config: sim_config.to_owned(),
            jpeg_quality: cfg.jpeg_quality,
            oracle,
            episodes: eps.clone(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_combination_once_per_k_with_the_source_row_first() {
        let cfg = EvalConfig {
            scenes: vec!["indoor".into(), "outdoor".into()],
            world_seeds: vec![1, 2],
            tasks: vec!["basic".into()],
            episodes: 3,
            k: vec![10, 2],
            source: true,
            ..EvalConfig::default()
        };
        let id = CheckpointId::from_sha256(&[1; 32]);
        let p = plan(&cfg, &id, WirePrior::Gaussian, "", 7);
        assert_eq!(p.iter().map(|r| (r.eval, r.k)).collect::<Vec<_>>(), [(7, 0), (8, 10), (9, 2)]);
        assert!(p.iter().all(|r| r.oracle == EvalOracle::None));
        assert!(p.iter().all(|r| r.episodes.len() == 12));
        let eps = &p[0].episodes;
        assert!(eps.iter().enumerate().all(|(i, e)| e.index as usize == i));
        let distinct: std::collections::HashSet<_> =
            eps.iter().map(|e| (&e.scene, e.world_seed, &e.task, e.seed)).collect();
        assert_eq!(distinct.len(), 12);
    }

    #[test]
    fn oracles_add_evaluations_beside_the_normal_ones() {
        let cfg = EvalConfig {
            k: vec![10, 2],
            source: true,
            oracle: vec![
                EvalOracle::ExpertActions,
                EvalOracle::TrueLocalisation,
                EvalOracle::None,
                EvalOracle::ExpertActions,
            ],
            ..EvalConfig::default()
        };
        let id = CheckpointId::from_sha256(&[2; 32]);
        let p = plan(&cfg, &id, WirePrior::Rule, "", 100);
        let runs: Vec<(u64, u32, EvalOracle)> = p.iter().map(|r| (r.eval, r.k, r.oracle)).collect();
        assert_eq!(
            runs,
            [
                (100, 0, EvalOracle::None),
                (101, 10, EvalOracle::None),
                (102, 2, EvalOracle::None),
                // Expert actions once, at the first bridge k; true localisation per k.
                (103, 10, EvalOracle::ExpertActions),
                (104, 0, EvalOracle::TrueLocalisation),
                (105, 10, EvalOracle::TrueLocalisation),
                (106, 2, EvalOracle::TrueLocalisation),
            ]
        );
        // The same routes in every evaluation.
        assert!(p.iter().all(|r| r.episodes == p[0].episodes));
        // Only the source row: the expert row takes it.
        let source_only = EvalConfig { k: vec![], source: true, oracle: vec![EvalOracle::ExpertActions], ..cfg };
        let p = plan(&source_only, &id, WirePrior::Rule, "", 0);
        assert_eq!(
            p.iter().map(|r| (r.k, r.oracle)).collect::<Vec<_>>(),
            [(0, EvalOracle::None), (0, EvalOracle::ExpertActions)]
        );
    }
}
