//! The contact sheet of `inspect --png`: a header, a grid of evenly spaced frames labelled with
//! their number, index and time, and beside it a top-down plot of the odometry (start and end
//! markers, the grid frames' positions, a scale bar). Drawn with the simulator's [`Canvas`] so
//! all navifleet pictures share one look and one PNG writer.

use std::path::Path;

use anyhow::Result;
use navifleet_dataset::EpisodeReader;
use navifleet_sim::picture::Canvas;

use super::Summary;

/// Border around the sheet, pixels.
const MARGIN: i64 = 16;
/// Space between cells and panels, pixels.
const GAP: i64 = 10;
/// Background (the sim pictures' dark slate, so the sheets read as one family).
const BG: [u8; 3] = [28, 30, 34];
/// The plot panel, a shade lighter than the background.
const PANEL: [u8; 3] = [44, 46, 54];
/// Labels.
const TEXT: [u8; 3] = [236, 236, 236];
/// Secondary text.
const SUBTLE: [u8; 3] = [160, 164, 172];
/// The driven path (the sim pictures' "driven" magenta).
const PATH: [u8; 3] = [225, 20, 140];
/// Start marker (green, as in the sim pictures).
const START: [u8; 3] = [20, 160, 60];
/// End marker (red, as the sim pictures' goal).
const END: [u8; 3] = [200, 30, 40];
/// Frames are shown between these widths (integer zoom up, integer subsampling down).
const CELL_MIN_W: u32 = 150;
const CELL_MAX_W: u32 = 320;

/// `k` indices spread evenly over `0..n`, first and last included.
pub fn spread(n: usize, k: usize) -> Vec<usize> {
    let k = k.min(n);
    let mut v: Vec<usize> = (0..k).map(|i| if k == 1 { 0 } else { (i * (n - 1) + (k - 1) / 2) / (k - 1) }).collect();
    v.dedup();
    v
}

/// An RGB8 image resized by an integer factor into the cell width range (nearest neighbour;
/// good enough to recognise a scene, and no resampling dependency).
fn fit(rgb: &[u8], w: u32, h: u32) -> (Vec<u8>, u32, u32) {
    let (w_us, h_us) = (w as usize, h as usize);
    if w > CELL_MAX_W {
        let d = w.div_ceil(CELL_MAX_W) as usize;
        let (nw, nh) = (w_us / d, h_us / d);
        let mut out = Vec::with_capacity(nw * nh * 3);
        for y in 0..nh {
            for x in 0..nw {
                let s = ((y * d) * w_us + x * d) * 3;
                out.extend_from_slice(&rgb[s..s + 3]);
            }
        }
        (out, nw as u32, nh as u32)
    } else {
        let z = (CELL_MIN_W / w.max(1)).max(1) as usize;
        let mut out = Vec::with_capacity(w_us * z * h_us * z * 3);
        for y in 0..h_us * z {
            for x in 0..w_us * z {
                let s = ((y / z) * w_us + x / z) * 3;
                out.extend_from_slice(&rgb[s..s + 3]);
            }
        }
        (out, (w_us * z) as u32, (h_us * z) as u32)
    }
}

/// A round scale-bar length (1, 2 or 5 times a power of ten) near a quarter of `span_m`.
fn bar_length(span_m: f64) -> f64 {
    let target = (span_m / 4.0).max(1e-3);
    let p = 10f64.powf(target.log10().floor());
    [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * p).rfind(|l| *l <= target).unwrap_or(p)
}

/// Draws and writes the sheet for `summary`'s episode with `count` frames.
pub fn write(path: &Path, reader: &mut EpisodeReader, summary: &Summary, count: usize) -> Result<()> {
    let picks = spread(reader.len(), count);
    let stamps: Vec<u64> = reader.frames().iter().map(|f| f.stamp_ns).collect();
    let t0 = stamps.first().copied().unwrap_or(0);
    let mut cells = Vec::with_capacity(picks.len());
    for &i in &picks {
        let img = reader.rgb(i)?;
        cells.push(fit(img.as_raw(), img.width(), img.height()));
    }
    reader.release();
    let (cw, ch) = cells.first().map_or((CELL_MIN_W as i64, 120), |c| (c.1 as i64, c.2 as i64));
    let cols = (picks.len() as f64).sqrt().ceil().max(1.0) as i64;
    let rows = (picks.len() as i64 + cols - 1) / cols;
    let label_h = 20;
    let grid_w = cols * (cw + GAP) - GAP;
    let grid_h = (rows * (label_h + ch + GAP) - GAP).max(0);
    let plot = grid_h.max(360);
    let header_h = 52;
    let width = (MARGIN + grid_w + 2 * GAP + plot + MARGIN).max(640);
    let height = MARGIN + header_h + grid_h.max(plot + 24) + MARGIN;
    let mut c = Canvas::new(width as usize, height as usize, BG);

    c.text(MARGIN, MARGIN, &format!("EPISODE {}", summary.episode_id), 2, TEXT);
    let sub = format!(
        "{}   {} FRAMES   {:.1} S AT {} HZ   {:.1} M DRIVEN   {}",
        summary.source,
        summary.frames,
        summary.duration_s,
        summary.control_rate_hz,
        summary.path_length_m,
        match summary.outcome {
            Some(o) if o.success => format!("SUCCESS, {} COLLISIONS", o.collisions),
            Some(o) => format!("FAILURE, {} COLLISIONS", o.collisions),
            None => "NO OUTCOME".into(),
        }
    );
    c.text(MARGIN, MARGIN + 24, &sub, 2, SUBTLE);

    let top = MARGIN + header_h;
    let labels: Vec<String> = picks
        .iter()
        .enumerate()
        .map(|(k, &i)| format!("{}  #{i}  {:.1} S", k + 1, (stamps[i] - t0) as f64 / 1e9))
        .collect();
    // One label size for the whole grid: the large font where every label fits its cell.
    let scale = if labels.iter().all(|l| Canvas::text_width(l, 2) <= cw) { 2 } else { 1 };
    for (k, (label, (rgb, w, h))) in labels.iter().zip(&cells).enumerate() {
        let (col, row) = (k as i64 % cols, k as i64 / cols);
        let (x, y) = (MARGIN + col * (cw + GAP), top + row * (label_h + ch + GAP));
        c.text(x, y, label, scale, TEXT);
        c.blit(rgb, *w as usize, *h as usize, x, y + label_h, 1);
    }

    // The top-down plot, odometry frame: x right, y up.
    let (px, py) = (MARGIN + grid_w + 2 * GAP, top);
    c.fill_rect(px, py, px + plot, py + plot, PANEL, 1.0);
    let b = summary.bbox_m;
    let span = (b[2] - b[0]).max(b[3] - b[1]).max(1.0);
    let pad = 28.0;
    let s = (plot as f64 - 2.0 * pad) / span;
    let (cx, cy) = ((b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0);
    let to_px = |p: [f64; 2]| {
        [px as f64 + plot as f64 / 2.0 + (p[0] - cx) * s, py as f64 + plot as f64 / 2.0 - (p[1] - cy) * s]
    };
    let pts = reader.positions();
    for w in pts.windows(2) {
        c.line(to_px(w[0]), to_px(w[1]), 2.5, PATH, 1.0);
    }
    for (k, &i) in picks.iter().enumerate() {
        let q = to_px(pts[i]);
        c.ring(q, 4.0, 1.5, TEXT, 1.0);
        c.text(q[0] as i64 + 6, q[1] as i64 - 12, &(k + 1).to_string(), 1, TEXT);
    }
    if let (Some(first), Some(last)) = (pts.first(), pts.last()) {
        for (p, colour, name) in [(*first, START, "START"), (*last, END, "END")] {
            let q = to_px(p);
            c.disc(q, 7.0, colour, 1.0);
            c.text(q[0] as i64 + 10, q[1] as i64 + 4, name, 1, colour);
        }
    }
    let bar = bar_length(span);
    let (bx, by) = (px as f64 + 14.0, (py + plot) as f64 - 14.0);
    c.line([bx, by], [bx + bar * s, by], 3.0, TEXT, 1.0);
    c.text(bx as i64, by as i64 - 16, &format!("{bar} M"), 1, TEXT);
    c.text(px, py + plot + 8, "ODOMETRY (X RIGHT, Y UP), NUMBERS = FRAMES ON THE LEFT", 1, SUBTLE);
    c.save_png(path)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_includes_both_ends_and_never_repeats() {
        assert_eq!(spread(100, 5), [0, 25, 50, 74, 99]);
        assert_eq!(spread(3, 12), [0, 1, 2]);
        assert_eq!(spread(10, 1), [0]);
        assert!(spread(0, 4).is_empty());
    }

    #[test]
    fn frames_are_fitted_into_the_cell_range() {
        let small = vec![7u8; 96 * 96 * 3];
        let (img, w, h) = fit(&small, 96, 96);
        assert_eq!((w, h, img.len()), (96, 96, 96 * 96 * 3));
        let (_, w, h) = fit(&vec![0u8; 64 * 48 * 3], 64, 48);
        assert_eq!((w, h), (128, 96));
        let (img, w, h) = fit(&vec![0u8; 640 * 480 * 3], 640, 480);
        assert_eq!((w, h, img.len()), (320, 240, 320 * 240 * 3));
        assert_eq!(bar_length(40.0), 10.0);
        assert_eq!(bar_length(3.0), 0.5);
    }
}
