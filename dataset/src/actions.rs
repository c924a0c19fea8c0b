//! Action geometry and normalisation, as the reference computes them.
//!
//! Dataset side (spec §1.4): future poses in the robot frame of the current pose, cumulative,
//! in "waypoint steps" (metres / (metric_waypoint_spacing · s)), plus the direction class of
//! the last waypoint. Model side (spec §1.5, ddbm-vectors §5): per-step deltas mapped to
//! [-1, 1] with the action statistics, and back. The policy crate applies the model side;
//! it lives here too so both sides are tested against the same reference numbers.

/// The reference direction bins in degrees: first `i` with `lo <= θ < hi`, else the last.
pub const DIRECTION_BINS: [[f64; 2]; 5] = [[0.0, 67.5], [67.5, 112.5], [112.5, 180.0], [180.0, 270.0], [270.0, 360.0]];

/// `p` in the frame of a robot at `origin` heading `yaw`: `R(yaw)^T (p − origin)`, so +x is
/// forward and +y is left.
pub fn to_local(p: [f64; 2], origin: [f64; 2], yaw: f64) -> [f64; 2] {
    let (s, c) = yaw.sin_cos();
    let (dx, dy) = (p[0] - origin[0], p[1] - origin[1]);
    [dx * c + dy * s, -dx * s + dy * c]
}

/// The reference `_compute_actions` for the sample at `curr`.
///
/// Takes `len + 1` poses `positions[curr : curr + len·s + 1 : s]` (the last pose repeated if
/// the trajectory ends), expresses them in the frame of the first, drops the first. With
/// `scale = Some(metric_waypoint_spacing · s)` everything is divided by it. `goal_pos` is
/// `positions[min(goal_time, T − 1)]` of *this* trajectory, transformed alike (for negatives
/// `goal_time` is the other trajectory's frame, exactly as the reference does; it is only
/// used for visualisation). Returns (actions row-major `len × 2`, goal_pos).
pub fn compute_actions(
    positions: &[[f64; 2]],
    yaws: &[f64],
    curr: usize,
    goal_time: usize,
    len: usize,
    s: usize,
    scale: Option<f64>,
) -> (Vec<f32>, [f32; 2]) {
    let last = positions.len().saturating_sub(1);
    // The strided slice ends at the last pose it reaches, and that pose is repeated.
    let reach = last.saturating_sub(curr) / s.max(1);
    let pick = |k: usize| (curr + k.min(reach) * s).min(last);
    let origin = positions[pick(0)];
    let yaw0 = yaws[pick(0)];
    let div = scale.unwrap_or(1.0);
    let mut actions = Vec::with_capacity(2 * len);
    for k in 1..=len {
        let l = to_local(positions[pick(k)], origin, yaw0);
        actions.push((l[0] / div) as f32);
        actions.push((l[1] / div) as f32);
    }
    let g = to_local(positions[goal_time.min(last)], origin, yaw0);
    (actions, [(g[0] / div) as f32, (g[1] / div) as f32])
}

/// Direction class of the last waypoint: θ = atan2(y, x) in degrees mapped to [0, 360).
pub fn direction_class(last: [f32; 2], bins: &[[f64; 2]]) -> u8 {
    let theta = (f64::from(last[1]).atan2(f64::from(last[0])).to_degrees() + 360.0) % 360.0;
    let i = bins.iter().position(|b| b[0] <= theta && theta < b[1]).unwrap_or(bins.len().saturating_sub(1));
    u8::try_from(i).unwrap_or(u8::MAX)
}

/// Per-dimension min/max of the normalised deltas (data_config.yaml `action_stats`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionStats {
    /// Minimum (dx, dy). Default [-2.5, -4].
    pub min: [f32; 2],
    /// Maximum (dx, dy). Default [5, 4].
    pub max: [f32; 2],
}

impl Default for ActionStats {
    fn default() -> Self {
        ActionStats { min: [-2.5, -4.0], max: [5.0, 4.0] }
    }
}

/// `get_delta`: d₁ = a₁ − 0, dₖ = aₖ − aₖ₋₁ (row-major `n × 2`).
pub fn get_delta(actions: &[f32]) -> Vec<f32> {
    let mut prev = [0.0f32; 2];
    actions
        .chunks_exact(2)
        .flat_map(|a| {
            let d = [a[0] - prev[0], a[1] - prev[1]];
            prev = [a[0], a[1]];
            d
        })
        .collect()
}

/// `normalize_data`: 2·(d − min)/(max − min) − 1 per dimension, not clipped.
pub fn normalize_deltas(deltas: &[f32], stats: &ActionStats) -> Vec<f32> {
    deltas
        .iter()
        .enumerate()
        .map(|(i, &d)| {
            let (lo, hi) = (stats.min[i % 2], stats.max[i % 2]);
            2.0 * (d - lo) / (hi - lo) - 1.0
        })
        .collect()
}

/// `get_action`: un-normalise ((nd + 1)/2·(max − min) + min), then cumulative sum.
pub fn deltas_to_actions(ndeltas: &[f32], stats: &ActionStats) -> Vec<f32> {
    let mut acc = [0.0f32; 2];
    ndeltas
        .iter()
        .enumerate()
        .map(|(i, &nd)| {
            let (lo, hi) = (stats.min[i % 2], stats.max[i % 2]);
            acc[i % 2] += (nd + 1.0) / 2.0 * (hi - lo) + lo;
            acc[i % 2]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_frame_is_forward_left() {
        // Robot at (1, 1) facing +y: a point at (1, 3) is 2 m ahead, (0, 1) is 1 m to the left.
        let yaw = std::f64::consts::FRAC_PI_2;
        let a = to_local([1.0, 3.0], [1.0, 1.0], yaw);
        let b = to_local([0.0, 1.0], [1.0, 1.0], yaw);
        assert!((a[0] - 2.0).abs() < 1e-12 && a[1].abs() < 1e-12);
        assert!(b[0].abs() < 1e-12 && (b[1] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn direction_bins_edges() {
        let b = &DIRECTION_BINS;
        assert_eq!(direction_class([1.0, 0.0], b), 0);
        assert_eq!(direction_class([1.0, 1.0], b), 0); // 45°
        assert_eq!(direction_class([0.0, 1.0], b), 1); // 90°
        assert_eq!(direction_class([-1.0, 0.5], b), 2); // ~153°
        assert_eq!(direction_class([-1.0, -0.0001], b), 3); // just past 180°
        assert_eq!(direction_class([1.0, -1.0], b), 4); // 315°
        assert_eq!(direction_class([0.0, 0.0], b), 0); // standing still: atan2(0, 0) = 0
    }
}
