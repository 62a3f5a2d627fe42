//! `figures/<route>+<driver>+<vehicle>.{png,svg}`: the paper's multi-panel
//! figure of one item, for every speed profile the item has.
//!
//! For an item with a route grid, a map first (`MapPanel`): the grid's
//! `lat, lon` [`project`]ed to local metres (1:1, no tiles), coloured by the
//! speed of the main profile, with the signs, start and end, a colour bar
//! and a scale bar. Drive cycles have no grid and no map.
//!
//! Panels against distance (km): speed (reference, PID, predicted, cycle…,
//! the model ensemble's range when the driver stage ran one)
//! with signals ▲, stop signs ■, yield signs ✕ and curve stretches (limit
//! type 2, shaded); grade; acceleration; power at the wheels, motor and
//! battery; cumulative battery energy; SOC. Lines are reduced to at most
//! [`MAX_POINTS`] per series by min–max bucketing, so stops and peaks survive
//! and an SVG stays small however long the route.
//!
//! Text is drawn with a TrueType font found at run time ([`register_font`]):
//! `BEV_BATCH_FONT`, DejaVu Sans from the system, or the copy `just setup`
//! puts under `$BEV_BATCH_HOME/fonts/`.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::{write_atomic, OutputError};
use crate::frames::ItemData;
use crate::frames::GRID;

pub const MAX_POINTS: usize = 1500;
/// The mean Earth radius `features::geometry` measures routes with (not
/// imported: `features` sits beside `output` and imports it).
const EARTH_RADIUS_M: f64 = 6_371_008.8;
/// Canvas of an item's figure without a map; one with a map is [`MAP_HEIGHT`] taller.
const SIZE: (u32, u32) = (1200, 1500);

pub fn path(dir: &Path, route: &str, driver: &str, vehicle: &str, ext: &str) -> PathBuf {
    dir.join("figures").join(format!("{route}+{driver}+{vehicle}.{ext}"))
}

/// Where the figures' font is looked for, in order.
pub fn font_candidates() -> Vec<PathBuf> {
    let mut v = Vec::new();
    if let Some(p) = std::env::var_os("BEV_BATCH_FONT") {
        v.push(PathBuf::from(p));
    }
    for p in
        ["/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf", "/usr/share/fonts/dejavu/DejaVuSans.ttf", "/usr/share/fonts/TTF/DejaVuSans.ttf"]
    {
        v.push(PathBuf::from(p));
    }
    let home = std::env::var_os("BEV_BATCH_HOME")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(std::env::var_os("HOME").unwrap_or_default()).join(".cache").join("bev-batch"));
    v.push(home.join("fonts").join("DejaVuSans.ttf"));
    v
}

/// No font to draw the figures' text with.
#[derive(Clone, Debug, thiserror::Error)]
pub enum FigureError {
    #[error(
        "figures need a TrueType font; none of {candidates} exists (run `just setup`, set BEV_BATCH_FONT, or set `output.figures: false`)"
    )]
    NoFont { candidates: String },
    #[error("{path}: {message}")]
    BadFont { path: PathBuf, message: String },
    /// Reading a figure's data, drawing it or writing it failed.
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
}

static FONT: OnceLock<Result<PathBuf, FigureError>> = OnceLock::new();

/// Register the font once per process (call before the worker pool starts).
pub fn register_font() -> Result<(), FigureError> {
    FONT.get_or_init(|| {
        let cands = font_candidates();
        let Some(p) = cands.iter().find(|p| p.is_file()) else {
            let list: Vec<String> = cands.iter().map(|p| p.display().to_string()).collect();
            return Err(FigureError::NoFont { candidates: list.join(", ") });
        };
        let bad = |message: String| FigureError::BadFont { path: p.clone(), message };
        let bytes = std::fs::read(p).map_err(|e| bad(e.to_string()))?;
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).map_err(|_| bad("not a usable TrueType font".into()))?;
        Ok(p.clone())
    })
    .as_ref()
    .map(|_| ())
    .map_err(|e| e.clone())
}

/// One line of a panel.
pub(super) struct Series {
    pub label: String,
    pub color: RGBColor,
    pub pts: Vec<(f64, f64)>,
}

/// Point annotations (x positions) with a marker shape.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Mark {
    Signal,
    Stop,
    Yield,
}

#[derive(Default)]
pub(super) struct Panel {
    pub title: &'static str,
    pub y_label: &'static str,
    pub series: Vec<Series>,
    pub marks: Vec<(f64, Mark)>,
    /// Shaded x ranges (curves).
    pub bands: Vec<(f64, f64)>,
}

/// At most `MAX_POINTS` points: per bucket, the first, minimum and maximum.
pub(super) fn reduce(xs: &[f64], ys: &[f64]) -> Vec<(f64, f64)> {
    let n = xs.len().min(ys.len());
    reduce_idx(&ys[..n]).into_iter().map(|i| (xs[i], ys[i])).collect()
}

/// The indices [`reduce`] keeps of `ys` (increasing, at most `MAX_POINTS + 1`,
/// the first and the last always among them).
fn reduce_idx(ys: &[f64]) -> Vec<usize> {
    let n = ys.len();
    let buckets = MAX_POINTS / 3;
    if n <= MAX_POINTS {
        return (0..n).collect();
    }
    let mut out = Vec::with_capacity(MAX_POINTS + 1);
    for b in 0..buckets {
        let (lo, hi) = (b * n / buckets, ((b + 1) * n / buckets).max(b * n / buckets + 1));
        let (mut imin, mut imax) = (lo, lo);
        for i in lo..hi {
            if ys[i] < ys[imin] {
                imin = i;
            }
            if ys[i] > ys[imax] {
                imax = i;
            }
        }
        let mut idx = [lo, imin, imax];
        idx.sort();
        out.extend(idx);
    }
    out.push(n - 1);
    out.dedup();
    out
}

/// Local metres (x east, y north) of points in degrees: equirectangular
/// about the points' mean latitude and longitude. Distances are kept to
/// well under 0.1 % over a route of tens of kilometres.
pub fn project(lat: &[f64], lon: &[f64]) -> Vec<(f64, f64)> {
    let n = lat.len().min(lon.len());
    if n == 0 {
        return Vec::new();
    }
    let lat0 = lat[..n].iter().sum::<f64>() / n as f64;
    let lon0 = lon[..n].iter().sum::<f64>() / n as f64;
    let kx = EARTH_RADIUS_M * lat0.to_radians().cos();
    lat[..n].iter().zip(&lon[..n]).map(|(la, lo)| (kx * (lo - lon0).to_radians(), EARTH_RADIUS_M * (la - lat0).to_radians())).collect()
}

/// Linear interpolation of `ys(xs)` (xs non-decreasing) at `x`, clamped at the ends.
pub(super) fn interp(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    let n = xs.len().min(ys.len());
    if n == 0 {
        return f64::NAN;
    }
    let i = xs[..n].partition_point(|&v| v <= x);
    if i == 0 {
        return ys[0];
    }
    if i == n {
        return ys[n - 1];
    }
    let (x0, x1) = (xs[i - 1], xs[i]);
    let t = if x1 > x0 { (x - x0) / (x1 - x0) } else { 0.0 };
    ys[i - 1] + t * (ys[i] - ys[i - 1])
}

/// A round step (1, 2 or 5 × 10ᵏ) near `x`, not above it.
fn nice_floor(x: f64) -> f64 {
    if !x.is_finite() || x <= 0.0 {
        return 1.0;
    }
    let p = 10f64.powf(x.log10().floor());
    [5.0, 2.0, 1.0].into_iter().map(|m| m * p).find(|&v| v <= x).unwrap_or(p)
}

/// How a map's values become colours.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Scale {
    /// `lo` (dark violet) to `hi` (yellow), viridis-like.
    Sequential { lo: f64, hi: f64 },
    /// `-a` (blue) through 0 (light grey) to `a` (red).
    Diverging { a: f64 },
}

/// Levels a map's colours are quantized to (runs of one level are one SVG path).
const LEVELS: usize = 48;

const VIRIDIS: [(u8, u8, u8); 9] = [
    (68, 1, 84),
    (71, 44, 122),
    (59, 81, 139),
    (44, 113, 142),
    (33, 144, 141),
    (39, 173, 129),
    (92, 200, 99),
    (170, 220, 50),
    (253, 231, 37),
];
const DIVERGING: [(u8, u8, u8); 5] = [(33, 102, 172), (120, 170, 210), (225, 225, 225), (230, 140, 110), (178, 24, 43)];

fn ramp(stops: &[(u8, u8, u8)], t: f64) -> RGBColor {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let f = t * (stops.len() - 1) as f64;
    let i = (f.floor() as usize).min(stops.len() - 2);
    let u = f - i as f64;
    let mix = |a: u8, b: u8| (a as f64 + u * (b as f64 - a as f64)).round() as u8;
    let (a, b) = (stops[i], stops[i + 1]);
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

impl Scale {
    fn range(self) -> (f64, f64) {
        match self {
            Scale::Sequential { lo, hi } => (lo, hi.max(lo + 1e-9)),
            Scale::Diverging { a } => (-a.max(1e-9), a.max(1e-9)),
        }
    }

    /// The level (0 ..< LEVELS) of a value.
    fn level(self, v: f64) -> usize {
        let (lo, hi) = self.range();
        let t = if v.is_finite() { ((v - lo) / (hi - lo)).clamp(0.0, 1.0) } else { 0.0 };
        ((t * LEVELS as f64) as usize).min(LEVELS - 1)
    }

    fn color_t(self, t: f64) -> RGBColor {
        match self {
            Scale::Sequential { .. } => ramp(&VIRIDIS, t),
            Scale::Diverging { .. } => ramp(&DIVERGING, t),
        }
    }

    fn level_color(self, level: usize) -> RGBColor {
        self.color_t((level as f64 + 0.5) / LEVELS as f64)
    }
}

/// A route drawn from its geometry: a polyline coloured by a value, with
/// the route's signs, start and end.
pub(super) struct MapPanel {
    pub title: String,
    /// Projected points (m, x east, y north), reduced, and the value at each.
    pub pts: Vec<(f64, f64)>,
    pub values: Vec<f64>,
    pub scale: Scale,
    /// The colour bar's caption, e.g. "speed (km/h)".
    pub scale_label: String,
    pub marks: Vec<((f64, f64), Mark)>,
}

impl MapPanel {
    /// The map of a grid's `lat, lon` (deg) with `values` at each grid point:
    /// points reduced by [`reduce_idx`] on the values (a stop or a peak
    /// survives), `flags` (true at a sign's metres) marked once per run.
    pub fn new(
        title: String,
        lat: &[f64],
        lon: &[f64],
        values: &[f64],
        scale: Scale,
        scale_label: String,
        flags: &[(Vec<bool>, Mark)],
    ) -> MapPanel {
        let xy = project(lat, lon);
        let n = xy.len().min(values.len());
        let idx = reduce_idx(&values[..n]);
        let mut marks = Vec::new();
        for (f, m) in flags {
            for i in 0..f.len().min(n) {
                if f[i] && (i == 0 || !f[i - 1]) {
                    marks.push((xy[i], *m));
                }
            }
        }
        MapPanel {
            title,
            pts: idx.iter().map(|&i| xy[i]).collect(),
            values: idx.iter().map(|&i| values[i]).collect(),
            scale,
            scale_label,
            marks,
        }
    }

    /// The value a stretch of values stands for on the map: the slowest
    /// (a stop stays visible) on a sequential scale, the largest in size on
    /// a diverging one.
    fn pick(&self, a: f64, b: f64) -> f64 {
        match self.scale {
            Scale::Sequential { .. } => a.min(b),
            Scale::Diverging { .. } => {
                if b.abs() > a.abs() {
                    b
                } else {
                    a
                }
            }
        }
    }

    /// Runs of segments of one colour level: (level, points), consecutive
    /// runs sharing their end point. Points closer than `step` (m) to the
    /// last one kept are dropped (their values still colour the segment,
    /// through [`MapPanel::pick`]), so a segment is a few pixels long.
    fn runs(&self, step: f64) -> Vec<(usize, Vec<(f64, f64)>)> {
        let n = self.pts.len().min(self.values.len());
        let mut out: Vec<(usize, Vec<(f64, f64)>)> = Vec::new();
        let Some(&first) = self.pts.first() else { return out };
        let (mut last, mut acc) = (first, None);
        for i in 1..n {
            let p = self.pts[i];
            let seg = self.pick(self.values[i - 1], self.values[i]);
            let v = acc.map_or(seg, |a| self.pick(a, seg));
            if ((p.0 - last.0).powi(2) + (p.1 - last.1).powi(2)).sqrt() < step && i + 1 < n {
                acc = Some(v);
                continue;
            }
            let level = self.scale.level(v);
            match out.last_mut() {
                Some((l, pts)) if *l == level => pts.push(p),
                _ => out.push((level, vec![last, p])),
            }
            (last, acc) = (p, None);
        }
        out
    }
}

/// Douglas–Peucker: the points of `pts` that keep the line within `tol` of
/// the original (the ends always kept). Straight streets become one segment,
/// so a thick line is drawn without a notch at every metre.
fn simplify(pts: &[(f64, f64)], tol: f64) -> Vec<(f64, f64)> {
    if pts.len() < 3 {
        return pts.to_vec();
    }
    let mut keep = vec![false; pts.len()];
    keep[0] = true;
    keep[pts.len() - 1] = true;
    let mut stack = vec![(0, pts.len() - 1)];
    while let Some((a, b)) = stack.pop() {
        let ((x0, y0), (x1, y1)) = (pts[a], pts[b]);
        let (dx, dy) = (x1 - x0, y1 - y0);
        let len = (dx * dx + dy * dy).sqrt();
        let dist = |&(x, y): &(f64, f64)| {
            if len > 0.0 {
                ((x - x0) * dy - (y - y0) * dx).abs() / len
            } else {
                ((x - x0).powi(2) + (y - y0).powi(2)).sqrt()
            }
        };
        let far = (a + 1..b).map(|i| (i, dist(&pts[i]))).max_by(|p, q| p.1.total_cmp(&q.1));
        if let Some((i, d)) = far {
            if d > tol {
                keep[i] = true;
                stack.push((a, i));
                stack.push((i, b));
            }
        }
    }
    pts.iter().zip(&keep).filter(|(_, k)| **k).map(|(p, _)| *p).collect()
}

/// The profile an item's map is coloured by: `predicted`, else `pid`, else
/// the first with energy results.
fn main_profile(item: &ItemData) -> Option<&str> {
    let has = |p: &str| item.summaries.contains_key(p) && item.frames.contains_key(p);
    ["predicted", "pid"].into_iter().find(|p| has(p)).or_else(|| item.summaries.keys().map(|k| k.as_str()).find(|p| has(p)))
}

/// The item's map panel: only for an item with a route grid (`lat, lon`),
/// coloured by the speed of its [`main_profile`].
fn map_panel(item: &ItemData) -> Result<Option<MapPanel>, String> {
    let Some(grid) = item.frames.get(GRID) else { return Ok(None) };
    if grid.column("lat").is_err() || grid.column("lon").is_err() {
        return Ok(None);
    }
    let col = |frame: &str, c: &str| item.f64s(frame, c).map_err(|e| e.to_string());
    let (lat, lon, d) = (col(GRID, "lat")?, col(GRID, "lon")?, col(GRID, "distance_m")?);
    let (speed, label) = match main_profile(item) {
        Some(p) => {
            let (pd, pv) = (col(p, "distance_m")?, col(p, "speed_mps")?);
            (d.iter().map(|&x| 3.6 * interp(&pd, &pv, x)).collect::<Vec<f64>>(), p.to_string())
        }
        None => match col(GRID, "v_ref_mps") {
            Ok(v) => (v.iter().map(|x| x * 3.6).collect(), "reference".to_string()),
            Err(_) => (vec![0.0; d.len()], "none".to_string()),
        },
    };
    let top = speed.iter().copied().filter(|v| v.is_finite()).fold(0.0f64, f64::max);
    let hi = ((top / 10.0).ceil() * 10.0).max(10.0);
    let mut flags = Vec::new();
    for (c, m) in [("traffic_signal", Mark::Signal), ("stop_sign", Mark::Stop), ("yield_sign", Mark::Yield)] {
        if let Ok(f) = item.bools(GRID, c) {
            flags.push((f, m));
        }
    }
    let title = format!("Route map · colour: speed of the {label} profile");
    Ok(Some(MapPanel::new(title, &lat, &lon, &speed, Scale::Sequential { lo: 0.0, hi }, "speed (km/h)".into(), &flags)))
}

/// Height of a map panel in a figure.
pub(super) const MAP_HEIGHT: u32 = 560;
const MAP_SIDE: u32 = 230;

fn draw_mark<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, (x, y): (i32, i32), m: Mark, size: i32) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    match m {
        Mark::Signal => area.draw(&TriangleMarker::new((x, y), size, RED.filled())),
        Mark::Stop => {
            area.draw(&Rectangle::new([(x - size + 1, y - size + 1), (x + size - 1, y + size - 1)], RGBColor(140, 0, 0).filled()))
        }
        Mark::Yield => area.draw(&Cross::new((x, y), size, RGBColor(230, 140, 0).stroke_width(3))),
    }
    .map_err(e)
}

/// Draw a map panel: the route (1:1, no tiles), its colour bar, a key of
/// its marks and a scale bar.
pub(super) fn draw_map<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, m: &MapPanel) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let area = area.margin(6, 6, 6, 6);
    let body = area.titled(&m.title, ("sans-serif", 15)).map_err(e)?;
    let (w, _) = body.dim_in_pixel();
    let (plot, side) = body.split_horizontally(w.saturating_sub(MAP_SIDE));
    let plot = plot.margin(4, 8, 8, 8);
    let (pw, ph) = plot.dim_in_pixel();
    let (pw, ph) = (pw.max(2) as f64, ph.max(2) as f64);
    // Bounds of the route and its marks, padded, then widened on one axis
    // so that a metre is as long across as up.
    let all = m.pts.iter().chain(m.marks.iter().map(|(p, _)| p)).filter(|(x, y)| x.is_finite() && y.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in all {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if !x0.is_finite() {
        (x0, x1, y0, y1) = (-50.0, 50.0, -50.0, 50.0);
    }
    let span = ((x1 - x0).max(y1 - y0) * 0.06).max(20.0);
    let mpp = ((x1 - x0 + 2.0 * span) / pw).max((y1 - y0 + 2.0 * span) / ph);
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    let (hx, hy) = (0.5 * mpp * pw, 0.5 * mpp * ph);
    plot.fill(&RGBColor(248, 248, 246)).map_err(e)?;
    let mut chart = ChartBuilder::on(&plot).build_cartesian_2d(cx - hx..cx + hx, cy - hy..cy + hy).map_err(e)?;
    // Pixel drawing on `plot` (the chart's whole area: no labels, no margin).
    let pa = &plot;
    let px = |(x, y): (f64, f64)| (((x - cx + hx) / mpp).round() as i32, ((cy + hy - y) / mpp).round() as i32);
    // The route: a dark casing under the coloured runs.
    let runs: Vec<(usize, Vec<(f64, f64)>)> = m.runs(2.5 * mpp).into_iter().map(|(l, pts)| (l, simplify(&pts, 0.6 * mpp))).collect();
    let casing = simplify(&m.pts, 0.6 * mpp);
    chart.draw_series(std::iter::once(PathElement::new(casing, RGBColor(70, 70, 70).stroke_width(7)))).map_err(e)?;
    chart.draw_series(runs.into_iter().map(|(l, pts)| PathElement::new(pts, m.scale.level_color(l).stroke_width(4)))).map_err(e)?;
    for &(p, mark) in &m.marks {
        draw_mark(pa, px(p), mark, 6)?;
    }
    let font = |size| ("sans-serif", size).into_font().color(&BLACK);
    for (p, label, c) in [(m.pts.first(), "start", RGBColor(44, 160, 44)), (m.pts.last(), "end", BLACK)] {
        let Some(&p) = p else { continue };
        let (x, y) = px(p);
        pa.draw(&Circle::new((x, y), 7, c.filled())).map_err(e)?;
        pa.draw(&Circle::new((x, y), 7, WHITE.stroke_width(2))).map_err(e)?;
        pa.draw(&Text::new(label, (x + 10, y - 18), font(13))).map_err(e)?;
    }
    // Scale bar, bottom left, about a fifth of the width.
    let len_m = nice_floor(0.2 * mpp * pw);
    let len_px = (len_m / mpp).round() as i32;
    let (bx, by) = (14, ph as i32 - 18);
    pa.draw(&Rectangle::new([(bx - 8, by - 24), (bx + len_px + 8, by + 8)], WHITE.mix(0.85).filled())).map_err(e)?;
    pa.draw(&Rectangle::new([(bx, by - 3), (bx + len_px, by + 3)], BLACK.filled())).map_err(e)?;
    let half = len_px / 2;
    pa.draw(&Rectangle::new([(bx + half, by - 2), (bx + len_px - 1, by + 2)], WHITE.filled())).map_err(e)?;
    let label = if len_m >= 1000.0 { format!("{} km", len_m / 1000.0) } else { format!("{len_m} m") };
    pa.draw(&Text::new(label, (bx, by - 21), font(12))).map_err(e)?;
    // North.
    let (nx, ny) = (pw as i32 - 22, 12);
    pa.draw(&PathElement::new(vec![(nx, ny + 26), (nx, ny + 4)], BLACK.stroke_width(2))).map_err(e)?;
    pa.draw(&Polygon::new(vec![(nx - 5, ny + 10), (nx, ny), (nx + 5, ny + 10)], BLACK.filled())).map_err(e)?;
    pa.draw(&Text::new("N", (nx - 4, ny + 28), font(12))).map_err(e)?;
    pa.draw(&Rectangle::new([(0, 0), (pw as i32 - 1, ph as i32 - 1)], RGBColor(180, 180, 180))).map_err(e)?;
    // The colour bar, its ticks, and the key of marks.
    let side = side.margin(10, 10, 16, 6);
    side.draw(&Text::new(m.scale_label.clone(), (0, 0), font(13))).map_err(e)?;
    let (bar_x, bar_top, bar_h, bar_w) = (6, 24, 240, 22);
    let (lo, hi) = m.scale.range();
    for k in 0..LEVELS {
        let y_hi = bar_top + bar_h - ((k + 1) as i32 * bar_h) / LEVELS as i32;
        let y_lo = bar_top + bar_h - (k as i32 * bar_h) / LEVELS as i32;
        side.draw(&Rectangle::new([(bar_x, y_hi), (bar_x + bar_w, y_lo)], m.scale.level_color(k).filled())).map_err(e)?;
    }
    side.draw(&Rectangle::new([(bar_x, bar_top), (bar_x + bar_w, bar_top + bar_h)], RGBColor(120, 120, 120))).map_err(e)?;
    let step = nice_floor((hi - lo) / 5.0);
    let mut v = (lo / step).ceil() * step;
    while v <= hi + 1e-9 * step {
        let y = bar_top + bar_h - (((v - lo) / (hi - lo)) * bar_h as f64).round() as i32;
        side.draw(&PathElement::new(vec![(bar_x + bar_w, y), (bar_x + bar_w + 5, y)], BLACK)).map_err(e)?;
        let t = if step >= 1.0 { format!("{v:.0}") } else { format!("{v:.*}", (-step.log10().floor()) as usize) };
        let t = if matches!(m.scale, Scale::Diverging { .. }) && v > 0.0 { format!("+{t}") } else { t };
        side.draw(&Text::new(t, (bar_x + bar_w + 9, y - 7), font(12))).map_err(e)?;
        v += step;
    }
    let mut y = bar_top + bar_h + 26;
    let mut present: Vec<Mark> = Vec::new();
    for (_, mk) in &m.marks {
        if !present.contains(mk) {
            present.push(*mk);
        }
    }
    present.sort_by_key(|mk| *mk as u8);
    for mk in present {
        draw_mark(&side, (bar_x + 8, y + 7), mk, 6)?;
        let name = match mk {
            Mark::Signal => "traffic signal",
            Mark::Stop => "stop sign",
            Mark::Yield => "yield sign",
        };
        side.draw(&Text::new(name, (bar_x + 24, y), font(12))).map_err(e)?;
        y += 22;
    }
    for (label, c) in [("start", RGBColor(44, 160, 44)), ("end", BLACK)] {
        side.draw(&Circle::new((bar_x + 8, y + 7), 6, c.filled())).map_err(e)?;
        side.draw(&Text::new(label, (bar_x + 24, y), font(12))).map_err(e)?;
        y += 22;
    }
    Ok(())
}

fn color_of(profile: &str) -> RGBColor {
    match profile {
        "pid" => RGBColor(31, 119, 180),
        "predicted" => RGBColor(255, 127, 14),
        "cycle" => RGBColor(44, 160, 44),
        _ => RGBColor(148, 103, 189),
    }
}

/// The panels of one item (profiles with energy results, in their order).
fn panels(item: &ItemData) -> Result<Vec<Panel>, String> {
    let km = |v: Vec<f64>| v.into_iter().map(|d| d / 1000.0).collect::<Vec<f64>>();
    let col = |frame: &str, c: &str| item.f64s(frame, c).map_err(|e| e.to_string());
    let mut speed = Panel { title: "Speed", y_label: "km/h", ..Default::default() };
    let mut grade = Panel { title: "Grade", y_label: "%", ..Default::default() };
    let mut accel = Panel { title: "Acceleration", y_label: "m/s²", ..Default::default() };
    let mut power = Panel { title: "Power (wheels, motor, battery)", y_label: "kW", ..Default::default() };
    let mut energy = Panel { title: "Battery energy (cumulative)", y_label: "Wh", ..Default::default() };
    let mut soc = Panel { title: "State of charge", y_label: "%", ..Default::default() };
    let grid = item.frames.contains_key(GRID);
    if grid {
        let d = km(col(GRID, "distance_m")?);
        if let Ok(v) = col(GRID, "v_ref_mps") {
            let v: Vec<f64> = v.iter().map(|x| x * 3.6).collect();
            speed.series.push(Series { label: "reference".into(), color: RGBColor(140, 140, 140), pts: reduce(&d, &v) });
        }
        for (c, m) in [("traffic_signal", Mark::Signal), ("stop_sign", Mark::Stop), ("yield_sign", Mark::Yield)] {
            if let Ok(flags) = item.bools(GRID, c) {
                speed.marks.extend(flags.iter().zip(&d).filter(|(f, _)| **f).map(|(_, &x)| (x, m)));
            }
        }
        if let Ok(t) = item.i64s(GRID, "limit_type") {
            let mut start = None;
            for i in 0..t.len() {
                match (t[i] == 2, start) {
                    (true, None) => start = Some(d[i]),
                    (false, Some(s)) => {
                        speed.bands.push((s, d[i]));
                        start = None;
                    }
                    _ => {}
                }
            }
            if let Some(s) = start {
                speed.bands.push((s, d[d.len() - 1]));
            }
        }
        let g: Vec<f64> = col(GRID, "grade")?.iter().map(|x| x * 100.0).collect();
        grade.series.push(Series { label: "grade".into(), color: RGBColor(120, 85, 40), pts: reduce(&d, &g) });
    }
    // The driver stage's model ensemble: the lowest and highest member speed
    // per metre, before any stop is drawn (the uncertainty stage's drives).
    if item.frames.contains_key(crate::frames::ENSEMBLE) {
        let (m, v) = (item.i64s(crate::frames::ENSEMBLE, "member").map_err(|e| e.to_string())?, col(crate::frames::ENSEMBLE, "speed_mps")?);
        let d = km(col(crate::frames::ENSEMBLE, "distance_m")?);
        let n = m.iter().filter(|&&k| k == 0).count();
        let members = m.iter().max().map_or(0, |&k| k + 1);
        if n > 0 && m.len() == n * members as usize {
            let (mut lo, mut hi) = (vec![f64::INFINITY; n], vec![f64::NEG_INFINITY; n]);
            for (i, x) in v.iter().enumerate() {
                lo[i % n] = lo[i % n].min(x * 3.6);
                hi[i % n] = hi[i % n].max(x * 3.6);
            }
            let color = RGBColor(250, 190, 130);
            speed.series.push(Series { label: format!("ensemble max ({members} models, no stops)"), color, pts: reduce(&d[..n], &hi) });
            speed.series.push(Series { label: format!("ensemble min ({members} models, no stops)"), color, pts: reduce(&d[..n], &lo) });
        }
    }
    let profiles: Vec<&String> = item.summaries.keys().collect();
    for (k, prof) in profiles.iter().enumerate() {
        let p = prof.as_str();
        let c = color_of(p);
        let d = km(col(p, "distance_m")?);
        let series = |label: String, color: RGBColor, ys: &[f64]| Series { label, color, pts: reduce(&d, ys) };
        let v: Vec<f64> = col(p, "speed_mps")?.iter().map(|x| x * 3.6).collect();
        speed.series.push(series(p.to_string(), c, &v));
        if !grid {
            let g: Vec<f64> = col(p, "grade")?.iter().map(|x| x * 100.0).collect();
            grade.series.push(series(p.to_string(), c, &g));
        }
        accel.series.push(series(p.to_string(), c, &col(p, "accel_mps2")?));
        let kw = |name: &str| -> Result<Vec<f64>, String> { Ok(col(p, name)?.iter().map(|x| x / 1000.0).collect()) };
        // Wheels and motor for the last profile (the driver's, when there is one).
        if k + 1 == profiles.len() {
            power.series.push(series(format!("wheels ({p})"), RGBColor(110, 110, 110), &kw("p_wheel_w")?));
            power.series.push(series(format!("motor ({p})"), RGBColor(214, 39, 40), &kw("p_motor_w")?));
        }
        power.series.push(series(format!("battery ({p})"), c, &kw("p_batt_w")?));
        energy.series.push(series(p.to_string(), c, &col(p, "energy_wh")?));
        let s: Vec<f64> = col(p, "soc")?.iter().map(|x| x * 100.0).collect();
        soc.series.push(series(p.to_string(), c, &s));
    }
    // The uncertainty stage's band (P10 and P90 of the SOC over its draws).
    if item.frames.contains_key(crate::frames::SOC_BAND) {
        let band = |c: &str| col(crate::frames::SOC_BAND, c);
        let d = km(band("distance_m")?);
        for (c, label) in [("soc_p90", "SOC P90 (uncertainty draws)"), ("soc_p10", "SOC P10 (uncertainty draws)")] {
            let y: Vec<f64> = band(c)?.iter().map(|x| x * 100.0).collect();
            soc.series.push(Series { label: label.into(), color: RGBColor(120, 160, 210), pts: reduce(&d, &y) });
        }
    }
    Ok(vec![speed, grade, accel, power, energy, soc])
}

fn bounds(p: &Panel) -> ((f64, f64), (f64, f64)) {
    let pts = p.series.iter().flat_map(|s| s.pts.iter()).filter(|(x, y)| x.is_finite() && y.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !x0.is_finite() {
        return ((0.0, 1.0), (0.0, 1.0));
    }
    let pad = ((y1 - y0) * 0.08).max(0.05);
    ((x0, x1.max(x0 + 1e-3)), (y0 - pad, y1 + pad))
}

/// The corner of a panel its lines cross least (upper right on a tie),
/// for the legend: a corner is the outer 30 % across and 40 % up or down.
fn legend_corner(p: &Panel, ((x0, x1), (y0, y1)): ((f64, f64), (f64, f64))) -> SeriesLabelPosition {
    let (xs, ys) = ((x1 - x0).max(1e-12), (y1 - y0).max(1e-12));
    let mut count = [0usize; 4];
    // Marks (drawn near the bottom) weigh as much as a stretch of line.
    let marks = p.marks.iter().flat_map(|&(x, _)| std::iter::repeat_n((x, y0 + 0.06 * ys), 10));
    for (x, y) in p.series.iter().flat_map(|s| s.pts.iter().copied()).chain(marks) {
        let (u, v) = ((x - x0) / xs, (y - y0) / ys);
        let (right, left, top, bottom) = (u > 0.7, u < 0.3, v > 0.6, v < 0.4);
        for (k, hit) in [right && top, left && top, right && bottom, left && bottom].into_iter().enumerate() {
            count[k] += hit as usize;
        }
    }
    let best = (0..4).min_by_key(|&k| count[k]).unwrap_or(0);
    [SeriesLabelPosition::UpperRight, SeriesLabelPosition::UpperLeft, SeriesLabelPosition::LowerRight, SeriesLabelPosition::LowerLeft][best]
        .clone()
}

/// The figure: a title, the map (if any, [`MAP_HEIGHT`] high), then the
/// panels one under another.
pub(super) fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    map: Option<&MapPanel>,
    panels: &[Panel],
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    let (head, body) = root.split_vertically(36);
    head.draw_text(title, &("sans-serif", 22).into_font().color(&BLACK), (14, 8)).map_err(e)?;
    let body = match map {
        Some(m) => {
            let (top, rest) = body.split_vertically(MAP_HEIGHT);
            draw_map(&top, m)?;
            rest
        }
        None => body,
    };
    let areas = body.split_evenly((panels.len(), 1));
    for (area, p) in areas.iter().zip(panels) {
        let ((x0, x1), (y0, y1)) = bounds(p);
        let mut chart = ChartBuilder::on(area)
            .margin(6)
            .caption(p.title, ("sans-serif", 15))
            .x_label_area_size(34)
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc("distance (km)")
            .y_desc(p.y_label)
            .label_style(("sans-serif", 11))
            .light_line_style(TRANSPARENT)
            .bold_line_style(RGBColor(225, 225, 225))
            .draw()
            .map_err(e)?;
        for &(a, b) in &p.bands {
            chart
                .draw_series(std::iter::once(Rectangle::new([(a, y0), (b, y1)], RGBColor(200, 170, 230).mix(0.35).filled())))
                .map_err(e)?;
        }
        for s in &p.series {
            let c = s.color;
            chart
                .draw_series(LineSeries::new(s.pts.iter().copied(), c.stroke_width(2)))
                .map_err(e)?
                .label(s.label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        }
        let ym = y0 + (y1 - y0) * 0.06;
        for &(x, m) in &p.marks {
            match m {
                Mark::Signal => chart.draw_series(std::iter::once(TriangleMarker::new((x, ym), 6, RED.filled()))),
                Mark::Stop => chart.draw_series(std::iter::once(Rectangle::new([(x, ym), (x, ym)], RGBColor(140, 0, 0).stroke_width(8)))),
                Mark::Yield => chart.draw_series(std::iter::once(Cross::new((x, ym), 5, RGBColor(230, 140, 0).stroke_width(2)))),
            }
            .map_err(e)?;
        }
        if !p.series.is_empty() {
            chart
                .configure_series_labels()
                .position(legend_corner(p, ((x0, x1), (y0, y1))))
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(180, 180, 180))
                .label_font(("sans-serif", 11))
                .draw()
                .map_err(e)?;
        }
    }
    root.present().map_err(e)
}

/// Write the item's figure as PNG and SVG (atomically): the map panel on
/// top when the item has a route grid, then the panels against distance.
pub fn write(item: &ItemData, out_dir: &Path, route: &str, driver: &str, vehicle: &str) -> Result<(), OutputError> {
    let png = path(out_dir, route, driver, vehicle, "png");
    let svg = path(out_dir, route, driver, vehicle, "svg");
    let fail = |m: String| OutputError::Io { path: png.clone(), source: std::io::Error::other(m) };
    register_font().map_err(|m| fail(m.to_string()))?;
    let ps = panels(item).map_err(fail)?;
    let map = map_panel(item).map_err(fail)?;
    let title = format!("{route} · driver {driver} · {vehicle}");
    let size = (SIZE.0, SIZE.1 + if map.is_some() { MAP_HEIGHT } else { 0 });
    write_png_svg(&png, &svg, size, |root| draw(root, &title, map.as_ref(), &ps), |root| draw(root, &title, map.as_ref(), &ps)).map_err(
        |e| match e {
            FigureError::File { path, message } => OutputError::Io { path, source: std::io::Error::other(message) },
            other => fail(other.to_string()),
        },
    )
}

/// Draw a figure of `size` px twice, as PNG and as SVG, and write both
/// atomically.
pub(super) fn write_png_svg(
    png: &Path,
    svg: &Path,
    size: (u32, u32),
    bitmap: impl FnOnce(DrawingArea<BitMapBackend, Shift>) -> Result<(), String>,
    vector: impl FnOnce(DrawingArea<SVGBackend, Shift>) -> Result<(), String>,
) -> Result<(), FigureError> {
    let fail = |path: &Path, message: String| FigureError::File { path: path.to_path_buf(), message };
    let (w, h) = size;
    let mut rgb = vec![0u8; (w * h * 3) as usize];
    bitmap(BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area()).map_err(|m| fail(png, m))?;
    let img = image::RgbImage::from_raw(w, h, rgb).ok_or_else(|| fail(png, "bitmap size".into()))?;
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageOutputFormat::Png).map_err(|e| fail(png, e.to_string()))?;
    write_atomic(png, |f| std::io::Write::write_all(f, &bytes).map_err(|source| OutputError::Io { path: png.to_path_buf(), source }))
        .map_err(FigureError::from)?;
    let mut text = String::new();
    vector(SVGBackend::with_string(&mut text, size).into_drawing_area()).map_err(|m| fail(svg, m))?;
    write_atomic(svg, |f| {
        std::io::Write::write_all(f, text.as_bytes()).map_err(|source| OutputError::Io { path: svg.to_path_buf(), source })
    })
    .map_err(FigureError::from)
}

impl From<OutputError> for FigureError {
    fn from(e: OutputError) -> FigureError {
        match e {
            OutputError::Io { path, source } => FigureError::File { path, message: source.to_string() },
            OutputError::Polars { path, source } => FigureError::File { path, message: source.to_string() },
            OutputError::Figure(f) => f,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reduction_keeps_extremes_and_ends() {
        let xs: Vec<f64> = (0..100_000).map(|i| i as f64).collect();
        let mut ys: Vec<f64> = xs.iter().map(|x| (x / 1000.0).sin()).collect();
        ys[54_321] = -7.0; // a stop-like spike
        let r = reduce(&xs, &ys);
        assert!(r.len() <= MAX_POINTS + 1);
        assert!(r.contains(&(54_321.0, -7.0)));
        assert_eq!(r.first(), Some(&(0.0, 0.0)));
        assert_eq!(r.last().unwrap().0, 99_999.0);
        assert!(r.windows(2).all(|w| w[1].0 > w[0].0));
    }

    #[test]
    fn projection_preserves_distances() {
        // The great circle, as `features::geometry::haversine_m` measures routes.
        let haversine_m = |a: (f64, f64), b: (f64, f64)| {
            let (la1, la2) = (a.0.to_radians(), b.0.to_radians());
            let h = ((la2 - la1) / 2.0).sin().powi(2) + la1.cos() * la2.cos() * ((b.1 - a.1).to_radians() / 2.0).sin().powi(2);
            2.0 * EARTH_RADIUS_M * h.sqrt().asin()
        };
        // 1 km north–south at Helsinki's latitude: 1000 m, and x unchanged.
        let dlat = (1000.0 / EARTH_RADIUS_M).to_degrees();
        let xy = project(&[60.17, 60.17 + dlat], &[24.94, 24.94]);
        let (dx, dy) = (xy[1].0 - xy[0].0, xy[1].1 - xy[0].1);
        assert!((dy - 1000.0).abs() < 1e-6 && dx.abs() < 1e-9, "{dx} {dy}");
        // East–west and diagonal legs of a 5 km route: within 0.1 % of the great circle.
        let lat = [60.17, 60.17, 60.19, 60.20];
        let lon = [24.90, 24.98, 24.98, 24.93];
        let xy = project(&lat, &lon);
        for k in 1..lat.len() {
            let flat = ((xy[k].0 - xy[k - 1].0).powi(2) + (xy[k].1 - xy[k - 1].1).powi(2)).sqrt();
            let gc = haversine_m((lat[k - 1], lon[k - 1]), (lat[k], lon[k]));
            assert!((flat - gc).abs() / gc < 1e-3, "leg {k}: {flat} m projected, {gc} m great circle");
        }
    }

    #[test]
    fn interp_is_linear_and_clamped() {
        let (xs, ys) = ([0.0, 10.0, 20.0], [0.0, 5.0, 5.0]);
        assert_eq!(interp(&xs, &ys, 4.0), 2.0);
        assert_eq!(interp(&xs, &ys, -1.0), 0.0);
        assert_eq!(interp(&xs, &ys, 99.0), 5.0);
        assert_eq!(nice_floor(740.0), 500.0);
        assert_eq!(nice_floor(0.3), 0.2);
    }

    #[test]
    fn map_runs_thin_points_but_keep_a_stop() {
        // 1000 m due east at 1 m steps, 10 m/s but for a stop at 500 m.
        let pts: Vec<(f64, f64)> = (0..1000).map(|i| (i as f64, 0.0)).collect();
        let values: Vec<f64> = (0..1000).map(|i| if i == 500 { 0.0 } else { 36.0 }).collect();
        let m = MapPanel {
            title: String::new(),
            pts,
            values,
            scale: Scale::Sequential { lo: 0.0, hi: 40.0 },
            scale_label: String::new(),
            marks: vec![],
        };
        let runs = m.runs(20.0);
        let points: usize = runs.iter().map(|(_, p)| p.len()).sum();
        assert!(points <= 2 * 1000 / 20 + 2, "{points} points");
        assert_eq!(runs.first().unwrap().1[0], (0.0, 0.0));
        assert_eq!(*runs.last().unwrap().1.last().unwrap(), (999.0, 0.0));
        let levels: Vec<usize> = runs.iter().map(|(l, _)| *l).collect();
        assert_eq!(levels, vec![m.scale.level(36.0), 0, m.scale.level(36.0)], "the stop's segment is coloured as a stop");
    }

    #[test]
    fn simplify_drops_collinear_points_only() {
        let line: Vec<(f64, f64)> = (0..=100).map(|i| (i as f64, 0.01 * ((i % 2) as f64))).collect();
        assert_eq!(simplify(&line, 0.1), vec![(0.0, 0.0), (100.0, 0.0)]);
        let corner = [(0.0, 0.0), (5.0, 0.0), (10.0, 0.0), (10.0, 5.0), (10.0, 10.0)];
        assert_eq!(simplify(&corner, 0.1), vec![(0.0, 0.0), (10.0, 0.0), (10.0, 10.0)]);
    }

    /// An item over `n` metres: a route grid (due north, a signal at 300 m)
    /// when `grid`, else a drive cycle's lone profile.
    fn item(n: usize, grid: bool) -> ItemData {
        use polars::prelude::*;
        let d: Vec<f64> = (0..n).map(|i| i as f64).collect();
        let mut it = ItemData::default();
        let prof = if grid { "predicted" } else { "cycle" };
        let mut cols = Vec::new();
        for name in super::super::trajectories::COLUMNS {
            let v: Vec<f64> = match *name {
                "distance_m" => d.clone(),
                "time_s" => d.iter().map(|x| x / 10.0).collect(),
                "speed_mps" => d.iter().map(|x| 10.0 + 5.0 * (x / 200.0).sin()).collect(),
                "energy_wh" => d.iter().map(|x| x * 0.15).collect(),
                "soc" => vec![0.9; n],
                _ => vec![0.0; n],
            };
            cols.push(Column::new((*name).into(), v));
        }
        it.frames.insert(prof.into(), DataFrame::new(n, cols).unwrap());
        it.summaries.insert(prof.into(), Default::default());
        if grid {
            let g = vec![
                Column::new("distance_m".into(), d.clone()),
                Column::new("lat".into(), d.iter().map(|x| 60.17 + (x / EARTH_RADIUS_M).to_degrees()).collect::<Vec<f64>>()),
                Column::new("lon".into(), vec![24.94; n]),
                Column::new("grade".into(), vec![0.0; n]),
                Column::new("v_ref_mps".into(), vec![12.0; n]),
                Column::new("traffic_signal".into(), (0..n).map(|i| (300..303).contains(&i)).collect::<Vec<bool>>()),
                Column::new("stop_sign".into(), vec![false; n]),
            ];
            it.frames.insert(GRID.into(), DataFrame::new(n, g).unwrap());
        }
        it
    }

    #[test]
    fn map_panel_only_with_a_route_grid() {
        let m = map_panel(&item(5000, true)).unwrap().expect("a route grid gives a map");
        assert!(m.pts.len() <= MAX_POINTS + 1 && m.pts.len() == m.values.len());
        // Due north: the projected route is 4999 m long in y, none in x.
        let (first, last) = (m.pts[0], *m.pts.last().unwrap());
        assert!((last.1 - first.1 - 4999.0).abs() < 0.5 && (last.0 - first.0).abs() < 1e-6);
        // One signal (a run of three flagged metres), none of the other marks.
        assert_eq!(m.marks.len(), 1);
        assert_eq!(m.marks[0].1, Mark::Signal);
        assert!((m.marks[0].0 .1 - first.1 - 300.0).abs() < 0.5);
        assert_eq!(m.scale, Scale::Sequential { lo: 0.0, hi: 60.0 }, "15 m/s = 54 km/h at most, rounded up");
        assert!(m.title.contains("predicted"));
        assert!(map_panel(&item(500, false)).unwrap().is_none(), "a drive cycle has no map");
        // Written: the figure with a map is MAP_HEIGHT taller, a drive cycle's is not.
        let t = tempfile::tempdir().unwrap();
        write(&item(5000, true), t.path(), "r", "d", "v").unwrap();
        write(&item(500, false), t.path(), "c", "d", "v").unwrap();
        let h = |r: &str| image::open(path(t.path(), r, "d", "v", "png")).unwrap().height();
        assert_eq!(h("r"), SIZE.1 + MAP_HEIGHT);
        assert_eq!(h("c"), SIZE.1);
        let svg = std::fs::read_to_string(path(t.path(), "r", "d", "v", "svg")).unwrap();
        assert!(svg.contains("speed (km/h)") && svg.contains("traffic signal") && svg.contains("\n2 km\n"), "colour bar, key, scale bar");
        assert!(!std::fs::read_to_string(path(t.path(), "c", "d", "v", "svg")).unwrap().contains("speed (km/h)"));
    }
}
