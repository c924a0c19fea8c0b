//! Line charts as PNG, drawn with the simulator's [`Canvas`] (no plotting stack): several named
//! series, axes with "nice" tick labels, optional logarithmic y axis, a legend, a title, axis
//! labels and optional vertical markers (stage changes).
//!
//! Robust to what training produces: an empty series, a single point, NaN or infinite values
//! (they break the line; isolated points are drawn as dots), and, on a log axis, values ≤ 0
//! (left out like NaN). Nothing here panics on data.

use std::path::{Path, PathBuf};

use navifleet_sim::picture::Canvas;

use super::metrics_log::MetricsRecord;
use super::{Result, write_file};

/// Series colours, in order (colour-blind friendly "tab10" hues).
pub const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
];

const BG: [u8; 3] = [255, 255, 255];
const INK: [u8; 3] = [30, 30, 34];
const GRIDLINE: [u8; 3] = [226, 226, 230];
const MARKER: [u8; 3] = [150, 150, 156];
const TEXT_SCALE: i64 = 2;
const CHAR_H: i64 = 7 * TEXT_SCALE;

/// One named line of (x, y) points, drawn in order.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Legend label.
    pub name: String,
    /// Points in drawing order; non-finite coordinates break the line.
    pub points: Vec<[f64; 2]>,
    /// Line colour.
    pub color: [u8; 3],
}

impl Series {
    /// A series coloured by its position in the chart ([`PALETTE`], cycling).
    pub fn new(name: impl Into<String>, index: usize, points: Vec<[f64; 2]>) -> Series {
        Series { name: name.into(), points, color: PALETTE[index % PALETTE.len()] }
    }
}

/// A line chart: what to draw and how large.
#[derive(Clone, Debug, PartialEq)]
pub struct LineChart {
    /// Title above the plot.
    pub title: String,
    /// Label under the x axis.
    pub x_label: String,
    /// Label above the y axis.
    pub y_label: String,
    /// Logarithmic y axis (values ≤ 0 are left out).
    pub log_y: bool,
    /// Image width in pixels (at least 240).
    pub width: usize,
    /// Image height in pixels (at least 180).
    pub height: usize,
    /// The lines.
    pub series: Vec<Series>,
    /// Vertical dashed markers at an x value with a label (e.g. where the policy stage starts).
    pub markers: Vec<(f64, String)>,
}

impl LineChart {
    /// An empty 960 × 540 chart with linear axes.
    pub fn new(title: impl Into<String>, x_label: impl Into<String>, y_label: impl Into<String>) -> LineChart {
        LineChart {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            log_y: false,
            width: 960,
            height: 540,
            series: Vec::new(),
            markers: Vec::new(),
        }
    }

    /// Draws the chart.
    pub fn render(&self) -> Canvas {
        let (w, h) = (self.width.max(240) as i64, self.height.max(180) as i64);
        let mut c = Canvas::new(w as usize, h as usize, BG);
        let usable = |p: &[f64; 2]| p[0].is_finite() && p[1].is_finite() && (!self.log_y || p[1] > 0.0);

        // Data ranges over the usable points.
        let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for p in self.series.iter().flat_map(|s| s.points.iter()).filter(|p| usable(p)) {
            x0 = x0.min(p[0]);
            x1 = x1.max(p[0]);
            let y = if self.log_y { p[1].log10() } else { p[1] };
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        let has_data = x0 <= x1;
        if !has_data {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        let (x0, x1) = widen(x0, x1);
        let (y0, y1) = widen(y0, y1);
        // A little room above and below, so extremes do not sit on the frame (not across zero:
        // a non-negative series keeps its axis at 0).
        let pad = 0.04 * (y1 - y0);
        let y0 = if !self.log_y && y0 >= 0.0 { (y0 - pad).max(0.0) } else { y0 - pad };
        let y1 = if !self.log_y && y1 <= 0.0 { (y1 + pad).min(0.0) } else { y1 + pad };
        let (xt, (xa, xb)) = linear_axis(x0, x1, 8);
        let (yt, (ya, yb)) = if self.log_y { log_axis(y0, y1) } else { linear_axis(y0, y1, 6) };
        let ylabels: Vec<String> =
            yt.iter().map(|&t| if self.log_y { log_label(t) } else { tick_label(t, &yt) }).collect();
        let xlabels: Vec<String> = xt.iter().map(|&t| tick_label(t, &xt)).collect();

        // Layout.
        let ylab_w = ylabels.iter().map(|l| Canvas::text_width(l, TEXT_SCALE)).max().unwrap_or(0);
        let (left, right) = (16 + ylab_w + 10, w - 28);
        let (top, bottom) = (84, h - 62);
        let (pw, ph) = ((right - left).max(1) as f64, (bottom - top).max(1) as f64);
        let px = |x: f64| left as f64 + (x - xa) / (xb - xa) * pw;
        let py = |y: f64| bottom as f64 - (y - ya) / (yb - ya) * ph;

        // Title, y label, legend.
        c.text(16, 14, &self.title, 3, INK);
        c.text(16, 56, &self.y_label, TEXT_SCALE, INK);
        let mut at = right;
        for s in self.series.iter().rev() {
            let tw = Canvas::text_width(&s.name, TEXT_SCALE);
            at -= tw;
            c.text(at, 56, &s.name, TEXT_SCALE, INK);
            at -= 30;
            c.line([at as f64, 63.0], [at as f64 + 22.0, 63.0], 4.0, s.color, 1.0);
            at -= 20;
        }

        // Grid, ticks, labels.
        for (t, l) in yt.iter().zip(&ylabels) {
            let y = py(*t);
            c.line([left as f64, y], [right as f64, y], 1.0, GRIDLINE, 1.0);
            c.line([left as f64 - 5.0, y], [left as f64, y], 1.0, INK, 1.0);
            c.text(left - 10 - Canvas::text_width(l, TEXT_SCALE), y as i64 - CHAR_H / 2, l, TEXT_SCALE, INK);
        }
        let mut last_end = i64::MIN;
        for (t, l) in xt.iter().zip(&xlabels) {
            let x = px(*t);
            c.line([x, top as f64], [x, bottom as f64], 1.0, GRIDLINE, 1.0);
            c.line([x, bottom as f64], [x, bottom as f64 + 5.0], 1.0, INK, 1.0);
            let tw = Canvas::text_width(l, TEXT_SCALE);
            let lx = (x as i64 - tw / 2).min(w - tw).max(0);
            if lx > last_end + 8 {
                c.text(lx, bottom + 10, l, TEXT_SCALE, INK);
                last_end = lx + tw;
            }
        }
        let xl_w = Canvas::text_width(&self.x_label, TEXT_SCALE);
        c.text(left + (right - left - xl_w) / 2, h - 26, &self.x_label, TEXT_SCALE, INK);

        // Markers.
        for (x, label) in self.markers.iter().filter(|(x, _)| x.is_finite() && (xa..=xb).contains(x)) {
            let mx = px(*x);
            let mut y = top as f64;
            while y < bottom as f64 {
                c.line([mx, y], [mx, (y + 6.0).min(bottom as f64)], 1.5, MARKER, 1.0);
                y += 12.0;
            }
            c.text(mx as i64 + 5, top + 4, label, TEXT_SCALE, MARKER);
        }

        // The lines: runs of consecutive usable points.
        for s in &self.series {
            let pts: Vec<Option<[f64; 2]>> = s
                .points
                .iter()
                .map(|p| usable(p).then(|| [px(p[0]), py(if self.log_y { p[1].log10() } else { p[1] })]))
                .collect();
            for (i, p) in pts.iter().enumerate() {
                let Some(p) = *p else { continue };
                let prev = i.checked_sub(1).and_then(|j| pts[j]);
                let next = pts.get(i + 1).copied().flatten();
                if let Some(q) = next {
                    c.line(p, q, 2.0, s.color, 1.0);
                }
                if prev.is_none() && next.is_none() {
                    c.disc(p, 3.5, s.color, 1.0);
                }
            }
        }

        // Frame last, over the lines' ends.
        for (a, b) in [
            ([left, top], [right, top]),
            ([left, bottom], [right, bottom]),
            ([left, top], [left, bottom]),
            ([right, top], [right, bottom]),
        ] {
            c.line([a[0] as f64, a[1] as f64], [b[0] as f64, b[1] as f64], 1.0, INK, 1.0);
        }
        if !has_data {
            let msg = "NO DATA";
            let tw = Canvas::text_width(msg, 3);
            c.text(left + (right - left - tw) / 2, top + (bottom - top) / 2 - 10, msg, 3, MARKER);
        }
        c
    }

    /// Renders and writes the chart as a PNG file (atomically).
    pub fn save_png(&self, path: &Path) -> Result<()> {
        write_file(path, &self.render().to_png()?)
    }
}

/// A non-empty range: equal ends are spread apart by 10 % of their magnitude (±0.5 around 0).
fn widen(lo: f64, hi: f64) -> (f64, f64) {
    if hi > lo {
        (lo, hi)
    } else {
        let d = if lo == 0.0 { 0.5 } else { lo.abs() * 0.1 };
        (lo - d, hi + d)
    }
}

/// Heckbert's nice number: 1, 2, 5 or 10 times a power of ten, close to `x` (`round`) or at
/// least `x`.
fn nice(x: f64, round: bool) -> f64 {
    let e = x.log10().floor();
    let f = x / 10f64.powf(e);
    let n = if round {
        match f {
            f if f < 1.5 => 1.0,
            f if f < 3.0 => 2.0,
            f if f < 7.0 => 5.0,
            _ => 10.0,
        }
    } else {
        match f {
            f if f <= 1.0 => 1.0,
            f if f <= 2.0 => 2.0,
            f if f <= 5.0 => 5.0,
            _ => 10.0,
        }
    };
    n * 10f64.powf(e)
}

/// Nice tick values covering [lo, hi] with about `target` ticks (Heckbert's "loose" labels: the
/// first tick is at or below `lo`, the last at or above `hi`). Empty when the range is not finite
/// or not increasing.
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite() && hi > lo) {
        return Vec::new();
    }
    let step = nice(nice(hi - lo, false) / (target.max(2) - 1) as f64, true);
    let (first, last) = ((lo / step).floor(), (hi / step).ceil());
    if !(step > 0.0 && (last - first) < 1000.0) {
        return Vec::new();
    }
    // Integer multiples, so 0.1 * 3 shows as 0.3 and zero is exactly zero.
    (first as i64..=last as i64).map(|i| i as f64 * step).map(|t| if t == 0.0 { 0.0 } else { t }).collect()
}

/// Ticks and the axis range for a linear axis.
fn linear_axis(lo: f64, hi: f64, target: usize) -> (Vec<f64>, (f64, f64)) {
    let t = nice_ticks(lo, hi, target);
    match (t.first(), t.last()) {
        (Some(&a), Some(&b)) if b > a => (t, (a, b)),
        _ => (vec![lo, hi], (lo, hi)),
    }
}

/// Ticks (as log10 values) and the range for a log axis over log10 values [lo, hi]: whole
/// decades, thinned to at most 8 labels; a range within one or two decades also gets 2× and 5×.
fn log_axis(lo: f64, hi: f64) -> (Vec<f64>, (f64, f64)) {
    let (a, b) = (lo.floor(), hi.ceil().max(lo.floor() + 1.0));
    let decades = (b - a) as i64;
    let every = (decades + 7) / 8;
    let mut ticks = Vec::new();
    for d in 0..=decades {
        let e = a + d as f64;
        if d % every.max(1) == 0 {
            ticks.push(e);
        }
        if decades <= 2 && d < decades {
            ticks.extend([e + 2f64.log10(), e + 5f64.log10()]);
        }
    }
    ticks.sort_by(f64::total_cmp);
    (ticks, (a, b))
}

/// Label of a log-axis tick given as log10: plain for 0.001..=1000, `2E-5` style otherwise.
fn log_label(t: f64) -> String {
    let v = 10f64.powf(t);
    let e = t.floor();
    let m = (v / 10f64.powf(e)).round();
    if (-3.0..=3.0).contains(&e) {
        let decimals = (-e).max(0.0) as usize;
        format!("{:.*}", decimals, m * 10f64.powf(e))
    } else {
        format!("{m}E{e}")
    }
}

/// Label of a linear tick: as many decimals as the tick spacing needs, scientific for very
/// large or very small magnitudes.
fn tick_label(t: f64, ticks: &[f64]) -> String {
    let step = match ticks {
        [a, b, ..] => (b - a).abs(),
        _ => t.abs().max(1.0),
    };
    let big = ticks.iter().fold(0f64, |m, v| m.max(v.abs()));
    // Decimal exponent, robust to 0.01 arriving as 0.009999999999999998.
    let lg = |v: f64| (v.log10() + 1e-9).floor();
    if t == 0.0 {
        return "0".into();
    }
    if big >= 1e6 || step < 1e-3 {
        let digits = (lg(big) - lg(step)).clamp(0.0, 6.0) as usize;
        return format!("{t:.digits$e}").to_uppercase();
    }
    let decimals = (-lg(step)).max(0.0) as usize;
    format!("{t:.decimals$}")
}

/// Writes `loss.png` (total, action and distance loss vs step, log y) and `lr.png` (learning
/// rate vs step) into `out_dir`; returns their paths. Stage changes are marked. Works for an
/// empty log (charts saying NO DATA).
pub fn write_loss_charts(records: &[MetricsRecord], out_dir: &Path) -> Result<Vec<PathBuf>> {
    let x = |r: &MetricsRecord| r.step as f64;
    let opt = |f: fn(&MetricsRecord) -> Option<f64>| -> Vec<[f64; 2]> {
        records.iter().filter_map(|r| f(r).map(|v| [x(r), v])).collect()
    };
    let markers: Vec<(f64, String)> = records
        .windows(2)
        .filter(|w| w[0].stage != w[1].stage)
        .map(|w| (x(&w[1]), w[1].stage.name().to_uppercase()))
        .collect();

    let mut loss = LineChart::new("TRAINING LOSS", "STEP", "LOSS (LOG)");
    loss.log_y = true;
    loss.markers = markers.clone();
    let candidates = [
        ("TOTAL", records.iter().map(|r| [x(r), r.loss_total]).collect::<Vec<_>>()),
        ("ACTION", opt(|r| r.loss_action)),
        ("DISTANCE", opt(|r| r.loss_distance)),
    ];
    for (i, (name, pts)) in candidates.into_iter().enumerate() {
        if i == 0 || !pts.is_empty() {
            loss.series.push(Series::new(name, i, pts));
        }
    }
    let mut lr = LineChart::new("LEARNING RATE", "STEP", "LR");
    lr.markers = markers;
    lr.series.push(Series::new("LR", 0, records.iter().map(|r| [x(r), r.lr]).collect()));

    let paths = vec![out_dir.join("loss.png"), out_dir.join("lr.png")];
    loss.save_png(&paths[0])?;
    lr.save_png(&paths[1])?;
    Ok(paths)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test fails

    use super::*;
    use crate::report::metrics_log::Stage;

    fn decode(path: &Path) -> (u32, u32, Vec<u8>) {
        let bytes = std::fs::read(path).unwrap();
        let img = navifleet_dataset::image_io::decode_rgb(&bytes, &Default::default(), &|| path.display().to_string())
            .unwrap();
        (img.width(), img.height(), img.into_raw())
    }

    fn count(rgb: &[u8], c: [u8; 3]) -> usize {
        rgb.chunks_exact(3).filter(|p| *p == c).count()
    }

    /// Pixels of colour `c` in the plot area (below the legend row).
    fn count_in_plot(rgb: &[u8], width: u32, c: [u8; 3]) -> usize {
        count(&rgb[(84 * width as usize * 3).min(rgb.len())..], c)
    }

    fn rec(step: u64, loss: f64) -> MetricsRecord {
        MetricsRecord {
            step,
            epoch: 0,
            stage: if step < 50 { Stage::Cvae } else { Stage::Policy },
            lr: 1e-4 * (step as f64 / 100.0).min(1.0),
            loss_total: loss,
            loss_distance: (step >= 50).then_some(loss * 0.01),
            loss_action: Some(loss * 0.9),
            loss_states: None,
            loss_kl: None,
            samples_per_s: 100.0,
            data_wait_fraction: 0.0,
            wall_time_s: step as f64,
        }
    }

    #[test]
    fn nice_ticks_are_round_numbers_covering_the_range() {
        assert_eq!(nice_ticks(0.0, 10.0, 6), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        assert_eq!(
            nice_ticks(0.0, 12345.0, 8),
            (0..=7).map(|i| i as f64 * 2000.0).collect::<Vec<_>>(),
            "loose: the last tick is above the data"
        );
        let t = nice_ticks(0.013, 0.047, 5);
        assert_eq!(t.len(), 5);
        assert!((t[0] - 0.01).abs() < 1e-12 && (t[4] - 0.05).abs() < 1e-12, "{t:?}");
        assert_eq!(tick_label(t[2], &t), "0.03");
        assert_eq!(nice_ticks(-1.0, 1.0, 5), vec![-1.0, -0.5, 0.0, 0.5, 1.0]);
        assert!(nice_ticks(1.0, 1.0, 5).is_empty() && nice_ticks(f64::NAN, 1.0, 5).is_empty());
        let (lt, range) = log_axis(-3.2, 0.4);
        assert_eq!(range, (-4.0, 1.0));
        assert_eq!(lt.iter().map(|&t| log_label(t)).collect::<Vec<_>>(), ["1E-4", "0.001", "0.01", "0.1", "1", "10"]);
        let (lt, _) = log_axis(-0.9, -0.2);
        assert_eq!(lt.iter().map(|&t| log_label(t)).collect::<Vec<_>>(), ["0.1", "0.2", "0.5", "1"]);
        assert_eq!(tick_label(2_000_000.0, &[0.0, 2_000_000.0, 4_000_000.0]), "2E6");
    }

    #[test]
    fn loss_charts_are_pngs_of_the_chart_size_for_normal_empty_and_nan_input() {
        let tmp = tempfile::tempdir().unwrap();
        let records: Vec<MetricsRecord> = (1..=120).map(|s| rec(s, 2.0 / (s as f64).sqrt())).collect();
        let mut nan = records.clone();
        for r in nan.iter_mut().skip(30).step_by(7) {
            r.loss_total = f64::NAN;
            r.lr = f64::INFINITY;
        }
        nan[60].loss_total = -1.0; // not drawable on a log axis
        let all_nan: Vec<MetricsRecord> = (1..=5).map(|s| rec(s, f64::NAN)).collect();
        let single = vec![rec(7, 0.5)];
        for (name, input) in
            [("normal", &records), ("nan", &nan), ("empty", &vec![]), ("all-nan", &all_nan), ("one", &single)]
        {
            let dir = tmp.path().join(name);
            let paths = write_loss_charts(input, &dir).unwrap();
            assert_eq!(paths, vec![dir.join("loss.png"), dir.join("lr.png")]);
            for p in &paths {
                let (w, h, rgb) = decode(p);
                assert_eq!((w, h), (960, 540), "{name}: {}", p.display());
                let drawn = count_in_plot(&rgb, w, PALETTE[0]);
                let expect_line = !matches!(name, "empty" | "all-nan") || p.ends_with("lr.png") && name == "all-nan";
                assert_eq!(drawn > 20, expect_line, "{name} {}: {drawn} pixels of the first series", p.display());
            }
        }
    }

    #[test]
    fn a_single_point_and_a_flat_series_are_drawn() {
        let mut chart = LineChart::new("T", "X", "Y");
        chart.width = 300;
        chart.height = 200;
        chart.series.push(Series::new("ONE", 1, vec![[5.0, 5.0]]));
        chart.series.push(Series::new("FLAT", 2, vec![[0.0, 1.0], [10.0, 1.0]]));
        let c = chart.render();
        assert_eq!((c.width, c.height), (300, 200));
        assert!(count_in_plot(&c.data, 300, PALETTE[1]) > 10, "the single point is a dot");
        assert!(count_in_plot(&c.data, 300, PALETTE[2]) > 50, "the flat line is drawn");
    }
}
