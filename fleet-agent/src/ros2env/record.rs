//! `navifleet-agent topomap record`: saves a route's topological map from the robot's own
//! camera while someone drives it (a joystick, teleop, a route follower — the recorder never
//! commands the base), one node every N metres or seconds, in NoMaD's folder convention. Each
//! node is written to a temporary file, fsynced and renamed, so a cut-off recording is a
//! valid, shorter map.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use navifleet_ros2::definitions::ODOMETRY;
use navifleet_ros2::node::{Node, open_session};
use navifleet_ros2::rmw_zenoh::Qos;

use super::Ros2EnvConfig;
use super::sensors::{decode_camera, decode_odometry};
use super::topomap::{MAX_NODES, NodeSpacing};
use crate::environment::Odometry;
use crate::error::{AgentError, Result};

/// How a recording runs.
#[derive(Debug, Clone)]
pub struct RecordSettings {
    /// Node spacing.
    pub every_m: f64,
    /// See `every_m`.
    pub every_s: f64,
    /// Stop after this many nodes.
    pub max_nodes: usize,
    /// Stop after this long (None: until `stop`).
    pub duration: Option<Duration>,
}

#[derive(Default)]
struct Latest {
    camera: Option<(u64, Vec<u8>)>,
    odom: Option<Odometry>,
}

/// Records into `out` (created; refused when it already holds `0.png`) until `stop` is set,
/// `duration` passes or `max_nodes` are saved; returns the number of nodes saved.
pub fn record_topomap(cfg: &Ros2EnvConfig, out: &Path, settings: &RecordSettings, stop: &AtomicBool) -> Result<usize> {
    cfg.validate()?;
    let mut spacing = NodeSpacing::new(settings.every_m, settings.every_s)?;
    if settings.max_nodes == 0 || settings.max_nodes > MAX_NODES {
        return Err(AgentError::config("topomap", format!("--max-nodes must be 1..={MAX_NODES}")));
    }
    if out.join("0.png").exists() {
        return Err(AgentError::config(
            "topomap",
            format!("{} already holds a map (0.png); pick a new folder", out.display()),
        ));
    }
    std::fs::create_dir_all(out).map_err(|e| AgentError::io("create", out, e))?;
    let env_err = |e: navifleet_ros2::Error| AgentError::Environment { reason: e.to_string() };
    let session = open_session(&cfg.router).map_err(env_err)?;
    let node =
        Node::new(session, cfg.domain_id, &cfg.namespace, &format!("{}_topomap", cfg.node_name)).map_err(env_err)?;
    let latest = Arc::new(Mutex::new(Latest::default()));
    let l = latest.clone();
    let _camera = node
        .subscribe(&cfg.camera_topic, cfg.camera_message.type_name(), Qos::SENSOR_DATA, move |r| {
            let mut g = l.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            let n = g.camera.as_ref().map_or(0, |(n, _)| n + 1);
            g.camera = Some((n, r.payload.to_vec()));
        })
        .map_err(env_err)?;
    let l = latest.clone();
    let _odom = node
        .subscribe(&cfg.odom_topic, ODOMETRY, Qos::DEFAULT, move |r| {
            if let Ok(o) = decode_odometry(r.payload) {
                l.lock().unwrap_or_else(std::sync::PoisonError::into_inner).odom = Some(o);
            }
        })
        .map_err(env_err)?;
    tracing::info!(out = %out.display(), camera = %cfg.camera_topic, "recording a topological map; drive the route");
    let started = Instant::now();
    let mut last_frame = None;
    let mut saved = 0usize;
    while !stop.load(Ordering::Relaxed)
        && saved < settings.max_nodes
        && settings.duration.is_none_or(|d| started.elapsed() < d)
    {
        std::thread::sleep(Duration::from_millis(20));
        let (camera, odom) = {
            let g = latest.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            (g.camera.clone(), g.odom)
        };
        let (Some((n, payload)), Some(odom)) = (camera, odom) else { continue };
        if last_frame == Some(n) {
            continue;
        }
        last_frame = Some(n);
        if !spacing.should_save(odom, started.elapsed().as_secs_f64()) {
            continue;
        }
        let frame = match decode_camera(cfg.camera_message, &payload, cfg.max_image_pixels) {
            Ok(f) => f,
            Err(e) => {
                tracing::warn!(error = %e, "camera frame dropped");
                continue;
            }
        };
        write_node(out, saved, &frame.rgb, frame.width, frame.height)?;
        tracing::info!(node = saved, x = odom.x, y = odom.y, "saved");
        saved += 1;
    }
    Ok(saved)
}

/// `<out>/<index>.png`, atomically.
fn write_node(out: &Path, index: usize, rgb: &[u8], width: u32, height: u32) -> Result<()> {
    let path = out.join(format!("{index}.png"));
    let tmp = out.join(format!(".{index}.png.partial"));
    let img = image::RgbImage::from_raw(width, height, rgb.to_vec())
        .ok_or_else(|| AgentError::Environment { reason: format!("frame {width}x{height} has {} bytes", rgb.len()) })?;
    img.save_with_format(&tmp, image::ImageFormat::Png)
        .map_err(|e| AgentError::io("write", &tmp, std::io::Error::other(e.to_string())))?;
    std::fs::File::open(&tmp).and_then(|f| f.sync_all()).map_err(|e| AgentError::io("fsync", &tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| AgentError::io("rename", &path, e))?;
    std::fs::File::open(out).and_then(|d| d.sync_all()).map_err(|e| AgentError::io("fsync", out, e))
}
