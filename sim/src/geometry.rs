//! Small 2-D geometry helpers shared by the world, collision, planner and controllers.
//!
//! Points are `[f64; 2]` in metres in the world frame (x east, y north); yaw is counter-clockwise
//! from +x in radians, the same convention as the GNM/NaviBridger odometry (`traj_data.pkl`).

use serde::{Deserialize, Serialize};

/// A world-frame point in metres.
pub type Point = [f64; 2];

/// A planar pose: the robot's odometry and the camera pose.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Pose2 {
    /// x in metres.
    pub x: f64,
    /// y in metres.
    pub y: f64,
    /// Heading in radians, counter-clockwise from +x.
    pub yaw: f64,
}

impl Pose2 {
    /// Builds a pose.
    pub fn new(x: f64, y: f64, yaw: f64) -> Self {
        Pose2 { x, y, yaw }
    }

    /// The position part.
    pub fn point(&self) -> Point {
        [self.x, self.y]
    }
}

/// Wraps an angle to `(-pi, pi]` so heading errors never take the long way round.
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut r = (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI;
    if r <= -std::f64::consts::PI {
        r += two_pi;
    }
    r
}

/// Euclidean distance.
pub fn dist(a: Point, b: Point) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Distance from `p` to the segment `a`–`b` (a degenerate segment is a point).
pub fn dist_point_segment(p: Point, a: Point, b: Point) -> f64 {
    let (ex, ey) = (b[0] - a[0], b[1] - a[1]);
    let len2 = ex * ex + ey * ey;
    let t = if len2 > 0.0 { (((p[0] - a[0]) * ex + (p[1] - a[1]) * ey) / len2).clamp(0.0, 1.0) } else { 0.0 };
    dist(p, [a[0] + t * ex, a[1] + t * ey])
}

/// Linear interpolation between two points.
pub fn lerp(a: Point, b: Point, t: f64) -> Point {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]
}

/// Total length of a polyline.
pub fn polyline_length(points: &[Point]) -> f64 {
    points.windows(2).map(|w| dist(w[0], w[1])).sum()
}

/// The point at arc length `s` along a polyline (clamped to its ends), with the index of the
/// segment it lies on.
pub fn point_at_arc(points: &[Point], s: f64) -> (Point, usize) {
    let mut acc = 0.0;
    for (i, w) in points.windows(2).enumerate() {
        let l = dist(w[0], w[1]);
        if acc + l >= s && l > 0.0 {
            return (lerp(w[0], w[1], ((s - acc) / l).clamp(0.0, 1.0)), i);
        }
        acc += l;
    }
    match points.last() {
        Some(p) => (*p, points.len().saturating_sub(2)),
        None => ([0.0, 0.0], 0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_angle_stays_in_range() {
        for k in -20..20 {
            let a = k as f64 * 0.7;
            let w = wrap_angle(a);
            assert!(w > -std::f64::consts::PI - 1e-12 && w <= std::f64::consts::PI + 1e-12);
            let turns = (a - w) / std::f64::consts::TAU;
            assert!((turns - turns.round()).abs() < 1e-9);
        }
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-9);
    }

    #[test]
    fn segment_distance() {
        assert!((dist_point_segment([0.0, 1.0], [-1.0, 0.0], [1.0, 0.0]) - 1.0).abs() < 1e-12);
        assert!((dist_point_segment([3.0, 0.0], [-1.0, 0.0], [1.0, 0.0]) - 2.0).abs() < 1e-12);
    }

    #[test]
    fn arc_point() {
        let pl = [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]];
        assert!((polyline_length(&pl) - 4.0).abs() < 1e-12);
        let (p, i) = point_at_arc(&pl, 3.0);
        assert_eq!(i, 1);
        assert!(dist(p, [2.0, 1.0]) < 1e-12);
        assert_eq!(point_at_arc(&pl, 10.0).0, [2.0, 2.0]);
    }
}
