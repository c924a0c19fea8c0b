//! Expanding `[eval]` into evaluations: one per sampler-step count k (plus the prior alone when
//! `source` is on), each over the same episodes — every (scene, world seed, task, task seed)
//! combination — so rows of the report compare like with like.

use navifleet_protocol::{CheckpointId, EvalEpisodeSpec, WirePrior};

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
    let ks = cfg.source.then_some(0).into_iter().chain(cfg.k.iter().copied().filter(|&k| k > 0));
    ks.enumerate()
        .map(|(i, k)| EvalRequest {
            eval: first_id + i as u64,
            checkpoint: checkpoint.clone(),
            prior,
            k,
            num_samples: cfg.num_samples,
            max_steps: cfg.max_steps,
            sim_config: sim_config.to_owned(),
            jpeg_quality: cfg.jpeg_quality,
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
        assert!(p.iter().all(|r| r.episodes.len() == 12));
        let eps = &p[0].episodes;
        assert!(eps.iter().enumerate().all(|(i, e)| e.index as usize == i));
        let distinct: std::collections::HashSet<_> =
            eps.iter().map(|e| (&e.scene, e.world_seed, &e.task, e.seed)).collect();
        assert_eq!(distinct.len(), 12);
    }
}
