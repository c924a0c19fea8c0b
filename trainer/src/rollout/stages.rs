//! Splitting a group into stages: the canary (the first N robots in sorted id order), then waves
//! as cumulative percentages of the group. Deterministic, so a restarted controller (or an
//! operator reading the plan) gets exactly the same robots per stage.

use navifleet_protocol::RolloutStage;

/// One planned stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlannedStage {
    /// Canary, Wave(n) (numbered from 1) or Full (the stage that reaches every robot).
    pub stage: RolloutStage,
    /// Robots covered once this stage is released, cumulative (an index into the sorted robots).
    pub end: usize,
    /// `end` as a share of the group, percent (rounded down).
    pub percent: u8,
}

/// The stages for a group of `robots` robots: `canary` robots first (0: none), then each wave
/// `w` reaches `ceil(w% of robots)` robots. A wave that would add nobody is dropped; 100 % is
/// appended when the waves stop short of it, so the last stage always covers the whole group and
/// is [`RolloutStage::Full`] (unless the canary already does). Empty for an empty group.
pub fn plan_stages(robots: usize, canary: u32, waves: &[u8]) -> Vec<PlannedStage> {
    let mut out = Vec::new();
    if robots == 0 {
        return out;
    }
    let percent = |end: usize| (end * 100 / robots) as u8;
    let mut covered = 0;
    if canary > 0 {
        covered = (canary as usize).min(robots);
        out.push(PlannedStage { stage: RolloutStage::Canary, end: covered, percent: percent(covered) });
    }
    let mut wave = 1;
    for w in waves.iter().copied().chain(std::iter::once(100)) {
        if covered == robots {
            break;
        }
        let end = (robots * usize::from(w.min(100))).div_ceil(100);
        if end <= covered {
            continue;
        }
        let stage = if end == robots { RolloutStage::Full } else { RolloutStage::Wave(wave) };
        wave += 1;
        out.push(PlannedStage { stage, end, percent: percent(end) });
        covered = end;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape(robots: usize, canary: u32, waves: &[u8]) -> Vec<(RolloutStage, usize)> {
        plan_stages(robots, canary, waves).into_iter().map(|s| (s.stage, s.end)).collect()
    }

    #[test]
    fn canary_then_cumulative_waves() {
        use RolloutStage::*;
        assert_eq!(shape(10, 1, &[25, 50, 100]), [(Canary, 1), (Wave(1), 3), (Wave(2), 5), (Full, 10)]);
        assert_eq!(shape(3, 1, &[50, 100]), [(Canary, 1), (Wave(1), 2), (Full, 3)]);
        // 100 is appended; a wave that adds nobody is dropped.
        assert_eq!(shape(4, 2, &[10, 50]), [(Canary, 2), (Full, 4)]);
        assert_eq!(shape(2, 0, &[50]), [(Wave(1), 1), (Full, 2)]);
        // A canary as large as the group is the whole rollout.
        assert_eq!(shape(2, 5, &[50, 100]), [(Canary, 2)]);
        assert!(plan_stages(0, 1, &[100]).is_empty());
        let p = plan_stages(10, 1, &[25]);
        assert_eq!(p.iter().map(|s| s.percent).collect::<Vec<_>>(), [10, 30, 100]);
    }
}
