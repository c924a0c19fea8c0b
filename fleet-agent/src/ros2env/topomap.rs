//! Topological maps on disk, in NoMaD's folder convention: `0.png, 1.png, … N.png`, one image
//! per node from start to goal. [`load`] reads one for an episode; [`NodeSpacing`] decides,
//! while `navifleet-agent topomap record` drives (or follows teleop), when the next node is
//! saved.

use std::path::Path;

use crate::environment::{MapNode, Odometry};
use crate::error::{AgentError, Result};

/// The most nodes a map may have (a 1 m spacing gives 10 km).
pub const MAX_NODES: usize = 10_000;

/// A loaded map.
#[derive(Debug, Clone, PartialEq)]
pub struct Topomap {
    /// Nodes in order, RGB8.
    pub nodes: Vec<MapNode>,
    /// Their common width.
    pub width: u32,
    /// Their common height.
    pub height: u32,
}

/// Reads the map in `dir`: every `<i>.png` from 0 without gaps, all one size, each at most
/// `max_pixels`; anything else in the folder is ignored.
pub fn load(dir: &Path, max_pixels: u64) -> Result<Topomap> {
    let bad = |reason: String| AgentError::config("environment.ros2.topomap", format!("{}: {reason}", dir.display()));
    let entries = std::fs::read_dir(dir).map_err(|e| AgentError::io("read", dir, e))?;
    let mut indices = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| AgentError::io("read", dir, e))?;
        let name = entry.file_name();
        let Some(stem) = name.to_str().and_then(|n| n.strip_suffix(".png")) else { continue };
        if let Ok(i) = stem.parse::<usize>()
            && stem == i.to_string()
        {
            indices.push(i);
        }
        if indices.len() > MAX_NODES {
            return Err(bad(format!("more than {MAX_NODES} nodes")));
        }
    }
    indices.sort_unstable();
    if indices.is_empty() {
        return Err(bad("no node images (0.png, 1.png, …)".into()));
    }
    if let Some(gap) = indices.iter().enumerate().find(|(k, i)| *k != **i) {
        return Err(bad(format!("node {} is missing (nodes are 0.png … N.png without gaps)", gap.0)));
    }
    let mut nodes = Vec::with_capacity(indices.len());
    let mut size = None;
    for i in indices {
        let path = dir.join(format!("{i}.png"));
        let mut reader = image::ImageReader::open(&path).map_err(|e| AgentError::io("read", &path, e))?;
        reader.set_format(image::ImageFormat::Png);
        let mut limits = image::Limits::default();
        limits.max_alloc = Some(max_pixels.saturating_mul(4).max(1 << 20));
        reader.limits(limits);
        let img = reader.decode().map_err(|e| bad(format!("{i}.png: {e}")))?.to_rgb8();
        let (w, h) = img.dimensions();
        if u64::from(w) * u64::from(h) > max_pixels {
            return Err(bad(format!("{i}.png is {w}x{h}, over {max_pixels} pixels")));
        }
        match size {
            None => size = Some((w, h)),
            Some(s) if s != (w, h) => {
                return Err(bad(format!("{i}.png is {w}x{h}, node 0 is {}x{}: all nodes must be one size", s.0, s.1)));
            }
            Some(_) => {}
        }
        nodes.push(MapNode { id: i as u32, image: img.into_raw() });
    }
    let (width, height) = size.unwrap_or((0, 0));
    Ok(Topomap { nodes, width, height })
}

/// When a recorder saves the next node: after `every_m` metres driven or `every_s` seconds,
/// whichever comes first (a zero disables that rule).
#[derive(Debug, Clone, PartialEq)]
pub struct NodeSpacing {
    every_m: f64,
    every_s: f64,
    last: Option<(Odometry, f64)>,
    driven: f64,
    previous: Option<Odometry>,
}

impl NodeSpacing {
    /// Spacing rules; at least one must be positive.
    pub fn new(every_m: f64, every_s: f64) -> Result<Self> {
        let ok = |x: f64| x.is_finite() && x >= 0.0;
        if !ok(every_m) || !ok(every_s) || (every_m == 0.0 && every_s == 0.0) {
            return Err(AgentError::config("topomap", "--every-m and --every-s must be ≥ 0, and one of them > 0"));
        }
        Ok(Self { every_m, every_s, last: None, driven: 0.0, previous: None })
    }

    /// A frame arrived at `t` seconds with the robot at `odom`: save it as the next node?
    /// The first frame is always saved.
    pub fn should_save(&mut self, odom: Odometry, t: f64) -> bool {
        if let Some(p) = self.previous {
            self.driven += (odom.x - p.x).hypot(odom.y - p.y);
        }
        self.previous = Some(odom);
        let due = match self.last {
            None => true,
            Some((_, t_last)) => {
                (self.every_m > 0.0 && self.driven >= self.every_m)
                    || (self.every_s > 0.0 && t - t_last >= self.every_s)
            }
        };
        if due {
            self.last = Some((odom, t));
            self.driven = 0.0;
        }
        due
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_png(path: &Path, w: u32, h: u32, shade: u8) {
        image::RgbImage::from_pixel(w, h, image::Rgb([shade, 0, 0])).save(path).unwrap();
    }

    #[test]
    fn loads_nodes_in_order_and_refuses_gaps_and_mixed_sizes() {
        let dir = tempfile::tempdir().unwrap();
        for i in [2, 0, 1] {
            write_png(&dir.path().join(format!("{i}.png")), 4, 3, i as u8);
        }
        std::fs::write(dir.path().join("notes.txt"), "ignored").unwrap();
        let map = load(dir.path(), 100).unwrap();
        assert_eq!(map.nodes.iter().map(|n| n.id).collect::<Vec<_>>(), [0, 1, 2]);
        assert_eq!((map.width, map.height), (4, 3));
        assert_eq!(map.nodes[2].image[0], 2);
        assert!(load(dir.path(), 5).unwrap_err().to_string().contains("over 5 pixels"));
        write_png(&dir.path().join("4.png"), 4, 3, 4);
        assert!(load(dir.path(), 100).unwrap_err().to_string().contains("node 3 is missing"));
        write_png(&dir.path().join("3.png"), 5, 3, 3);
        assert!(load(dir.path(), 100).unwrap_err().to_string().contains("one size"));
        let empty = tempfile::tempdir().unwrap();
        assert!(load(empty.path(), 100).unwrap_err().to_string().contains("no node images"));
        std::fs::write(empty.path().join("0.png"), b"not a png").unwrap();
        assert!(load(empty.path(), 100).unwrap_err().to_string().contains("0.png"));
    }

    #[test]
    fn nodes_every_metre_or_every_few_seconds() {
        let at = |x: f64| Odometry { x, y: 0.0, yaw: 0.0 };
        let mut s = NodeSpacing::new(1.0, 0.0).unwrap();
        let saved: Vec<bool> = [0.0, 0.4, 0.8, 1.1, 1.5, 2.2].iter().map(|&x| s.should_save(at(x), x)).collect();
        assert_eq!(saved, [true, false, false, true, false, true]);
        let mut s = NodeSpacing::new(0.0, 2.0).unwrap();
        let saved: Vec<bool> = [0.0, 1.0, 2.0, 3.0, 4.5].iter().map(|&t| s.should_save(at(0.0), t)).collect();
        assert_eq!(saved, [true, false, true, false, true]);
        assert!(NodeSpacing::new(0.0, 0.0).is_err());
        assert!(NodeSpacing::new(f64::NAN, 1.0).is_err());
    }
}
