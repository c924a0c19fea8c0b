//! The episodes an environment adapter runs when no mission system chooses them (the built-in
//! simulator, an outside simulator over the environment protocol): every (scene, world seed,
//! task, seed) combination of its config's lists, scenes outermost and seeds innermost, cycled
//! forever. One definition, so `[environment.sim]` and `[environment.zenoh]` check and order
//! their lists alike.

use crate::error::{AgentError, Result};

/// Most (scene, world, task, seed) combinations one cycle may hold.
pub const MAX_COMBINATIONS: u64 = 1_000_000;

/// A view of a config's task lists.
#[derive(Debug, Clone, Copy)]
pub struct TaskCycle<'a> {
    /// Scene names.
    pub scenes: &'a [String],
    /// World seeds per scene.
    pub world_seeds: &'a [u64],
    /// Task names.
    pub tasks: &'a [String],
    /// First task seed.
    pub first_seed: u64,
    /// Task seeds per (scene, world, task): `first_seed .. first_seed + seeds`.
    pub seeds: u64,
}

/// One combination of the cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CycleTask<'a> {
    /// Scene name.
    pub scene: &'a str,
    /// World seed.
    pub world_seed: u64,
    /// Task name.
    pub task: &'a str,
    /// Task seed.
    pub seed: u64,
}

impl<'a> TaskCycle<'a> {
    /// Checks the lists of config section `section`: each non-empty, at most
    /// [`MAX_COMBINATIONS`] combinations, seeds that do not overflow.
    pub fn validate(&self, section: &str) -> Result<()> {
        if self.scenes.is_empty() || self.world_seeds.is_empty() || self.tasks.is_empty() || self.seeds == 0 {
            return Err(AgentError::config(section, "needs at least one scene, world seed, task and seed"));
        }
        let combos = self.len();
        if combos > MAX_COMBINATIONS {
            return Err(AgentError::config(section, format!("{combos} combinations, at most {MAX_COMBINATIONS}")));
        }
        if self.first_seed.checked_add(self.seeds).is_none() {
            return Err(AgentError::config(format!("{section}.seeds"), "first_seed + seeds overflows"));
        }
        Ok(())
    }

    /// Combinations in one cycle (saturating; [`validate`](Self::validate) bounds it).
    pub fn len(&self) -> u64 {
        (self.scenes.len() as u64)
            .saturating_mul(self.world_seeds.len() as u64)
            .saturating_mul(self.tasks.len() as u64)
            .saturating_mul(self.seeds)
    }

    /// Whether the cycle is empty (a config that fails [`validate`](Self::validate)).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Combination `n` (modulo the cycle's length); `None` for an empty cycle.
    pub fn nth(&self, n: u64) -> Option<CycleTask<'a>> {
        if self.is_empty() {
            return None;
        }
        let (seeds, tasks, worlds) = (self.seeds, self.tasks.len() as u64, self.world_seeds.len() as u64);
        let n = n % self.len();
        Some(CycleTask {
            scene: &self.scenes[(n / (seeds * tasks * worlds)) as usize],
            world_seed: self.world_seeds[((n / (seeds * tasks)) % worlds) as usize],
            task: &self.tasks[((n / seeds) % tasks) as usize],
            seed: self.first_seed + n % seeds,
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // a panic in a test is its failure report
mod tests {
    use super::*;

    #[test]
    fn scenes_outermost_seeds_innermost_and_bounded() {
        let (scenes, tasks) = (vec!["a".to_string(), "b".to_string()], vec!["basic".to_string()]);
        let cycle = TaskCycle { scenes: &scenes, world_seeds: &[7, 8], tasks: &tasks, first_seed: 10, seeds: 2 };
        cycle.validate("s").unwrap();
        let got: Vec<(&str, u64, u64)> =
            (0..9).map(|n| cycle.nth(n).unwrap()).map(|t| (t.scene, t.world_seed, t.seed)).collect();
        let want = [("a", 7, 10), ("a", 7, 11), ("a", 8, 10), ("a", 8, 11), ("b", 7, 10), ("b", 7, 11)];
        assert_eq!(&got[..6], &want);
        assert_eq!(got[8], ("a", 7, 10), "cycled");
        let none = TaskCycle { seeds: 0, ..cycle };
        assert!(none.validate("s").unwrap_err().to_string().contains("at least one"));
        assert_eq!(none.nth(0), None);
        let huge = TaskCycle { seeds: MAX_COMBINATIONS, ..cycle };
        assert!(huge.validate("s").is_err());
        let overflow = TaskCycle { scenes: &scenes[..1], world_seeds: &[1], first_seed: u64::MAX, seeds: 1, ..cycle };
        assert!(overflow.validate("s").unwrap_err().to_string().contains("overflows"));
    }
}
