//! Resampling asynchronous camera/odometry/command streams to a fixed control rate.
//!
//! For each output tick: the latest image at or before it, odometry interpolated between the
//! samples around it (yaw along the shorter arc), the latest command at or before it. A tick
//! where the image is staler than `max_gap` or the odometry has a hole wider than `max_gap`
//! ends the current segment; each segment becomes one episode.

use crate::episode::{Cmd, Odom};

/// One resampled tick.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Tick {
    /// Tick time in nanoseconds.
    pub t: u64,
    /// Index into the sorted image list.
    pub image: usize,
    pub odom: Odom,
    pub cmd: Option<Cmd>,
}

fn wrap(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    a - two_pi * ((a + std::f64::consts::PI) / two_pi).floor()
}

fn lerp_odom(a: &Odom, b: &Odom, s: f64) -> Odom {
    let l = |x: f64, y: f64| x + (y - x) * s;
    Odom {
        x: l(a.x, b.x),
        y: l(a.y, b.y),
        yaw: wrap(a.yaw + wrap(b.yaw - a.yaw) * s),
        linear_x: l(a.linear_x, b.linear_x),
        angular_z: l(a.angular_z, b.angular_z),
    }
}

/// Odometry at `t`, or `None` outside the samples or across a hole wider than `max_gap`.
fn odom_at(odom: &[(u64, Odom)], t: u64, max_gap: u64) -> Option<Odom> {
    let j = odom.partition_point(|(ot, _)| *ot <= t);
    if j == 0 {
        return None;
    }
    let (t0, o0) = &odom[j - 1];
    if *t0 == t {
        return Some(*o0);
    }
    let (t1, o1) = odom.get(j)?;
    if t1 - t0 > max_gap {
        return None;
    }
    Some(lerp_odom(o0, o1, (t - t0) as f64 / (t1 - t0) as f64))
}

/// Splits the streams (each sorted by time) into segments of at most `max_len` ticks at
/// `rate_hz`. Stretches without data are skipped in one jump, so a hostile bag with two
/// samples a century apart costs nothing.
pub(crate) fn resample(
    images: &[u64],
    odom: &[(u64, Odom)],
    cmds: &[(u64, Cmd)],
    rate_hz: f64,
    max_gap_ns: u64,
    max_len: usize,
) -> Vec<Vec<Tick>> {
    let mut segments = Vec::new();
    let (Some(&i0), Some(&(o0, _)), Some(&(o_end, _))) = (images.first(), odom.first(), odom.last()) else {
        return segments;
    };
    let start = i0.max(o0);
    let period = 1e9 / rate_hz;
    let tick_at = |k: u64| start.checked_add((k as f64 * period).round() as u64);
    let mut current: Vec<Tick> = Vec::new();
    let mut k = 0u64;
    while let Some(t) = tick_at(k) {
        if t > o_end {
            break;
        }
        let img = images.partition_point(|&it| it <= t);
        let image = (img > 0 && t - images[img - 1] <= max_gap_ns).then(|| img - 1);
        let pose = odom_at(odom, t, max_gap_ns);
        if let (Some(image), Some(odom)) = (image, pose) {
            let c = cmds.partition_point(|(ct, _)| *ct <= t);
            let cmd = (c > 0 && t - cmds[c - 1].0 <= max_gap_ns).then(|| cmds[c - 1].1);
            current.push(Tick { t, image, odom, cmd });
            if current.len() >= max_len {
                segments.push(std::mem::take(&mut current));
            }
            k += 1;
            continue;
        }
        if !current.is_empty() {
            segments.push(std::mem::take(&mut current));
        }
        // The earliest time both streams can be usable again.
        let next_img = if image.is_some() { Some(t) } else { images.get(img).copied() };
        let next_odom =
            if pose.is_some() { Some(t) } else { odom.get(odom.partition_point(|(ot, _)| *ot <= t)).map(|o| o.0) };
        let (Some(a), Some(b)) = (next_img, next_odom) else { break };
        let resume = a.max(b).max(t + 1);
        let k_resume = (((resume - start) as f64) / period).ceil() as u64;
        k = k_resume.max(k + 1);
    }
    if !current.is_empty() {
        segments.push(current);
    }
    segments
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    fn o(x: f64, yaw: f64) -> Odom {
        Odom { x, yaw, ..Odom::default() }
    }

    #[test]
    fn latest_image_and_interpolated_odometry() {
        // Camera at 3 Hz, odometry at 10 Hz moving 1 m/s along x, output 4 Hz.
        let images: Vec<u64> = (0..7).map(|i| i * S / 3).collect();
        let odom: Vec<(u64, Odom)> = (0..21).map(|i| (i * S / 10, o(i as f64 / 10.0, 0.0))).collect();
        let seg = resample(&images, &odom, &[], 4.0, S, 1000);
        assert_eq!(seg.len(), 1);
        let ticks = &seg[0];
        assert_eq!(ticks.len(), 9); // 0, 0.25, ..., 2.0 s
        assert_eq!(ticks[1].t, S / 4);
        assert_eq!(ticks[1].image, 0); // image at 0.333 s is after 0.25 s
        assert_eq!(ticks[2].image, 1);
        assert!((ticks[1].odom.x - 0.25).abs() < 1e-12);
        assert!((ticks[8].odom.x - 2.0).abs() < 1e-12);
    }

    #[test]
    fn yaw_interpolates_across_pi() {
        let odom = [(0, o(0.0, 3.0)), (S, o(0.0, -3.0))];
        let got = odom_at(&odom, S / 2, S).unwrap().yaw;
        assert!((got.abs() - std::f64::consts::PI).abs() < 1e-9, "{got}");
    }

    #[test]
    fn gaps_split_segments() {
        let images: Vec<u64> = (0..40).filter(|i| !(10..20).contains(i)).map(|i| i * S / 4).collect();
        let odom: Vec<(u64, Odom)> = (0..40).map(|i| (i * S / 4, o(i as f64, 0.0))).collect();
        let seg = resample(&images, &odom, &[], 4.0, S / 2, 1000);
        assert_eq!(seg.len(), 2, "{:?}", seg.iter().map(Vec::len).collect::<Vec<_>>());
        assert_eq!(seg[0].len(), 12); // images up to 2.25 s serve ticks up to 2.75 s
        assert_eq!(seg[1].len(), 20);
        let capped = resample(&images, &odom, &[], 4.0, S / 2, 5);
        assert_eq!(capped.iter().map(Vec::len).collect::<Vec<_>>(), vec![5, 5, 2, 5, 5, 5, 5]);
    }

    #[test]
    fn empty_stretches_are_skipped_not_walked() {
        let far = u64::MAX / 2;
        let images = [0, S / 4, far, far + S / 4];
        let odom = [(0, o(0.0, 0.0)), (S / 4, o(1.0, 0.0)), (far, o(2.0, 0.0)), (far + S / 4, o(3.0, 0.0))];
        let seg = resample(&images, &odom, &[], 4.0, S, 1000);
        assert_eq!(seg.len(), 2);
        let late = [(0, o(0.0, 0.0)), (u64::MAX, o(1.0, 0.0))];
        assert_eq!(resample(&[0], &late, &[], 4.0, S, 1000).len(), 1);
    }
}
