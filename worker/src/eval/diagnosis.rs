//! Which part of the policy failed an evaluation episode: the localisation error per control
//! tick against the simulator's exact pose, its statistics ([`LocalizationStats`]) and the
//! episode's class ([`OutcomeClass`]).
//!
//! **Truth.** The true node of a tick is the map node nearest (Euclidean) to the robot's exact
//! odometry, over the whole map ([`true_closest_node`]). Node poses are where the mapping
//! traversal took each image, so "nearest" is what an ideal distance head would pick. The
//! whole-map search is exact for the simulator's routes, which are planned shortest paths and do
//! not run back alongside themselves; a route that did would make the truth ambiguous there.
//!
//! **Rule** ([`classify`]), first match wins:
//! 1. `error`: the episode could not run or broke off;
//! 2. `success`: the goal was reached;
//! 3. `lost`: more than half ([`LOST_MAJORITY`]) of the last [`LATE_WINDOW_SHARE`] (rounded up)
//!    of the localised ticks were more than [`LOST_ERROR_NODES`] nodes off. Only the end counts,
//!    because that is where the failure happened: an early slip the robot recovered from did not
//!    fail it, and a localisation that drifted off late did, even if it was right for most of
//!    the route;
//! 4. `collision`: at least one collision, or stuck while in contact with an obstacle;
//! 5. `timeout`: anything else (time limit, step cap, stuck in free space).

use navifleet_protocol::{LATE_WINDOW_SHARE, LOST_ERROR_NODES, LocalizationStats, OutcomeClass};
use navifleet_sim::Point;

/// Share of the late window that must be off for `lost`: more than half, so a localisation that
/// flickers around the threshold is not called lost.
pub const LOST_MAJORITY: f64 = 0.5;

/// The map node nearest to `p` (the first of equally near ones); 0 for an empty map.
pub fn true_closest_node(nodes: &[Point], p: Point) -> usize {
    let d2 = |q: &Point| (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2);
    let mut best = 0;
    for (i, q) in nodes.iter().enumerate() {
        if d2(q) < nodes.get(best).map_or(f64::INFINITY, d2) {
            best = i;
        }
    }
    best
}

/// How an episode ended, as far as the class is concerned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Ending {
    /// The episode could not run or its control loop broke off.
    pub error: bool,
    /// The goal was reached.
    pub success: bool,
    /// Collision events (contact starts).
    pub collisions: u32,
    /// The runner ended it as stuck while the bumper was pressed (against an obstacle).
    pub stuck_in_contact: bool,
}

/// How many of `ticks` localised ticks, counted from the end, form the late window.
pub fn late_window(ticks: usize) -> usize {
    (ticks as f64 * LATE_WINDOW_SHARE).ceil() as usize
}

fn off_fraction(abs_errors: &[u32]) -> f64 {
    if abs_errors.is_empty() {
        return 0.0;
    }
    abs_errors.iter().filter(|e| **e > LOST_ERROR_NODES).count() as f64 / abs_errors.len() as f64
}

fn late_off_fraction(abs_errors: &[u32]) -> f64 {
    off_fraction(&abs_errors[abs_errors.len() - late_window(abs_errors.len()).min(abs_errors.len())..])
}

/// The statistics of the absolute localisation errors (nodes), one per localised tick in order.
pub fn localization_stats(abs_errors: &[u32]) -> LocalizationStats {
    if abs_errors.is_empty() {
        return LocalizationStats::default();
    }
    let n = abs_errors.len();
    LocalizationStats {
        ticks: u32::try_from(n).unwrap_or(u32::MAX),
        mean_abs_nodes: (abs_errors.iter().map(|e| f64::from(*e)).sum::<f64>() / n as f64) as f32,
        max_abs_nodes: abs_errors.iter().copied().max().unwrap_or(0),
        off_fraction: off_fraction(abs_errors) as f32,
        late_off_fraction: late_off_fraction(abs_errors) as f32,
    }
}

/// The episode's class by the rule in the module documentation.
pub fn classify(ending: &Ending, abs_errors: &[u32]) -> OutcomeClass {
    if ending.error {
        OutcomeClass::Error
    } else if ending.success {
        OutcomeClass::Success
    } else if !abs_errors.is_empty() && late_off_fraction(abs_errors) > LOST_MAJORITY {
        OutcomeClass::Lost
    } else if ending.collisions > 0 || ending.stuck_in_contact {
        OutcomeClass::Collision
    } else {
        OutcomeClass::Timeout
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FAILED: Ending = Ending { error: false, success: false, collisions: 0, stuck_in_contact: false };

    #[test]
    fn the_rule_in_order() {
        let lost = [0, 0, 0, 0, 0, 0, 5, 5, 5, 5];
        // Errors and successes win whatever the localisation did.
        assert_eq!(classify(&Ending { error: true, success: true, ..FAILED }, &lost), OutcomeClass::Error);
        assert_eq!(classify(&Ending { success: true, ..FAILED }, &lost), OutcomeClass::Success);
        // Lost beats a collision: driving into a wall because the map says so is a localisation failure.
        assert_eq!(classify(&Ending { collisions: 3, ..FAILED }, &lost), OutcomeClass::Lost);
        let good = [0, 1, 2, 1, 0, 2, 2, 1, 0, 0];
        assert_eq!(classify(&Ending { collisions: 1, ..FAILED }, &good), OutcomeClass::Collision);
        assert_eq!(classify(&Ending { stuck_in_contact: true, ..FAILED }, &good), OutcomeClass::Collision);
        assert_eq!(classify(&FAILED, &good), OutcomeClass::Timeout);
        // No localised tick at all (stuck waiting for context): never lost.
        assert_eq!(classify(&FAILED, &[]), OutcomeClass::Timeout);
    }

    #[test]
    fn only_the_end_of_the_episode_decides_lost() {
        // Ten ticks: the late window is the last four. Three of four off (> half): lost.
        assert_eq!(late_window(10), 4);
        assert_eq!(classify(&FAILED, &[0, 0, 0, 0, 0, 0, 0, 3, 3, 3]), OutcomeClass::Lost);
        // Two of four is exactly half, not more: not lost.
        assert_eq!(classify(&FAILED, &[0, 0, 0, 0, 0, 0, 0, 0, 3, 3]), OutcomeClass::Timeout);
        // Off for most of the route but recovered at the end: not lost.
        assert_eq!(classify(&FAILED, &[9, 9, 9, 9, 9, 9, 0, 0, 0, 0]), OutcomeClass::Timeout);
        // Exactly two nodes off is not off (> 2 is).
        assert_eq!(classify(&FAILED, &[2; 10]), OutcomeClass::Timeout);
        assert_eq!(classify(&FAILED, &[3; 10]), OutcomeClass::Lost);
        // The window rounds up: one tick is a window of one, three ticks a window of two.
        assert_eq!((late_window(1), late_window(3), late_window(0)), (1, 2, 0));
        assert_eq!(classify(&FAILED, &[4]), OutcomeClass::Lost);
        assert_eq!(classify(&FAILED, &[4, 4, 0]), OutcomeClass::Timeout, "one of the last two off");
    }

    #[test]
    fn statistics_of_the_errors() {
        assert_eq!(localization_stats(&[]), LocalizationStats::default());
        let s = localization_stats(&[0, 1, 3, 0, 6, 0, 0, 4, 0, 0]);
        assert_eq!((s.ticks, s.max_abs_nodes), (10, 6));
        assert!((s.mean_abs_nodes - 1.4).abs() < 1e-6, "{s:?}");
        assert!((s.off_fraction - 0.3).abs() < 1e-6, "{s:?}");
        assert!((s.late_off_fraction - 0.25).abs() < 1e-6, "one of the last four: {s:?}");
        let perfect = localization_stats(&[0; 7]);
        assert_eq!((perfect.mean_abs_nodes, perfect.off_fraction, perfect.late_off_fraction), (0.0, 0.0, 0.0));
    }

    #[test]
    fn the_true_node_is_the_nearest_one() {
        let nodes = [[0.0, 0.0], [0.3, 0.0], [0.6, 0.0], [0.6, 0.3]];
        assert_eq!(true_closest_node(&nodes, [0.0, 0.1]), 0);
        assert_eq!(true_closest_node(&nodes, [0.4, -0.2]), 1);
        assert_eq!(true_closest_node(&nodes, [0.7, 0.5]), 3);
        // Ties take the first node.
        assert_eq!(true_closest_node(&[[0.0, 0.0], [2.0, 0.0]], [1.0, 0.0]), 0);
        assert_eq!(true_closest_node(&[], [1.0, 1.0]), 0);
    }
}
