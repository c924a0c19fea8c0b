//! Topological maps as NoMaD / NaviBridger deployment uses them: a chain of nodes, each a camera
//! image and the pose it was taken at, recorded every N control steps of a traversal. The node
//! images come from the world *as mapped*; an adaptation task changes the world afterwards, so
//! the images never show its obstacles.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::files;
use crate::geometry::Pose2;
use crate::render::Renderer;
use crate::scene::Scene;
use crate::trajectory::Trajectory;

/// Topological-map settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TopoMapConfig {
    /// A node every this many control steps of the mapping traversal (default 4: one image per
    /// second at 4 Hz like NoMaD's `create_topomap --dt 1`, about 0.3 m apart at full speed).
    pub every_n_steps: u32,
}

impl Default for TopoMapConfig {
    fn default() -> Self {
        TopoMapConfig { every_n_steps: 4 }
    }
}

impl TopoMapConfig {
    /// Checks ranges; `prefix` is prepended to field names.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        if !(1..=1000).contains(&self.every_n_steps) {
            return Err(SimError::config(format!("{prefix}.every_n_steps"), "must be in 1..=1000"));
        }
        Ok(())
    }
}

/// One node: where its image was taken.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TopoNode {
    /// Camera pose of the node image.
    pub pose: Pose2,
    /// Control step of the traversal the node was taken at.
    pub step: usize,
}

/// A node chain with one RGB8 image per node; the last node is the goal.
#[derive(Clone, Debug, PartialEq)]
pub struct TopoMap {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Nodes from start to goal.
    pub nodes: Vec<TopoNode>,
    images: Vec<u8>,
}

impl TopoMap {
    /// Samples nodes every `every_n_steps` along `traversal` (plus its final pose) and renders
    /// their images in `scene` with `renderer`.
    pub fn from_trajectory(
        traversal: &Trajectory,
        every_n_steps: u32,
        scene: &Scene,
        renderer: &mut Renderer,
    ) -> Result<TopoMap> {
        let n = every_n_steps.max(1) as usize;
        let mut nodes: Vec<TopoNode> =
            traversal.steps.iter().enumerate().step_by(n).map(|(i, s)| TopoNode { pose: s.pose, step: i }).collect();
        let last = TopoNode { pose: traversal.final_pose, step: traversal.steps.len() };
        if nodes.last().is_none_or(|l| l.step != last.step) {
            nodes.push(last);
        }
        let cam = renderer.camera().clone();
        let len = cam.frame_len();
        let mut images = vec![0u8; len * nodes.len()];
        for (node, img) in nodes.iter().zip(images.chunks_exact_mut(len)) {
            renderer.render_into(scene, node.pose, img)?;
        }
        Ok(TopoMap { width: cam.width, height: cam.height, nodes, images })
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// Whether the map has no nodes.
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// Index of the goal node (NoMaD's `goal_node = N`).
    pub fn goal_node(&self) -> usize {
        self.nodes.len().saturating_sub(1)
    }

    /// Image of node `i`, RGB8 HWC.
    pub fn image(&self, i: usize) -> Option<&[u8]> {
        let n = self.width as usize * self.height as usize * 3;
        self.images.get(i * n..(i + 1) * n)
    }

    /// Writes the map in NoMaD's topomap layout: `0.png … N.png` in `dir`, plus `nodes.json`
    /// with the node poses (for evaluation and pictures; NoMaD itself only reads the images).
    pub fn save_dir(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|source| SimError::Io {
            op: "creating directory",
            path: dir.to_path_buf(),
            source,
        })?;
        for i in 0..self.len() {
            let img = self.image(i).unwrap_or_default();
            let png = crate::picture::encode_png(img, self.width, self.height)?;
            files::write_atomic(&dir.join(format!("{i}.png")), &png)?;
        }
        let text = files::to_text(&self.nodes, files::FileFormat::Json, "topomap nodes")?;
        files::write_atomic(&dir.join("nodes.json"), text.as_bytes())
    }
}
