//! `figures/<route>+<driver>+<vehicle>.{png,svg}`: the paper's multi-panel
//! figure of one item, for every speed profile the item has.
//!
//! Panels against distance (km): speed (reference, PID, predicted, cycle…)
//! with signals ▲, stop signs ■, yield signs ▼ and curve stretches (limit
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
struct Series {
    label: String,
    color: RGBColor,
    pts: Vec<(f64, f64)>,
}

/// Point annotations (x positions) with a marker shape.
#[derive(Clone, Copy)]
enum Mark {
    Signal,
    Stop,
    Yield,
}

#[derive(Default)]
struct Panel {
    title: &'static str,
    y_label: &'static str,
    series: Vec<Series>,
    marks: Vec<(f64, Mark)>,
    /// Shaded x ranges (curves).
    bands: Vec<(f64, f64)>,
}

/// At most `MAX_POINTS` points: per bucket, the first, minimum and maximum.
fn reduce(xs: &[f64], ys: &[f64]) -> Vec<(f64, f64)> {
    let n = xs.len().min(ys.len());
    let buckets = MAX_POINTS / 3;
    if n <= MAX_POINTS {
        return xs.iter().zip(ys).map(|(&x, &y)| (x, y)).collect();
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
        out.extend(idx.iter().map(|&i| (xs[i], ys[i])));
    }
    out.push((xs[n - 1], ys[n - 1]));
    out.dedup();
    out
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

fn draw<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, title: &str, panels: &[Panel]) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    let (head, body) = root.split_vertically(36);
    head.draw_text(title, &("sans-serif", 22).into_font().color(&BLACK), (14, 8)).map_err(e)?;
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
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(180, 180, 180))
                .label_font(("sans-serif", 11))
                .draw()
                .map_err(e)?;
        }
    }
    root.present().map_err(e)
}

/// Write the item's figure as PNG and SVG (atomically).
pub fn write(item: &ItemData, out_dir: &Path, route: &str, driver: &str, vehicle: &str) -> Result<(), OutputError> {
    let fail = |path: &Path, m: String| OutputError::Io { path: path.to_path_buf(), source: std::io::Error::other(m) };
    let png = path(out_dir, route, driver, vehicle, "png");
    let svg = path(out_dir, route, driver, vehicle, "svg");
    register_font().map_err(|m| fail(&png, m.to_string()))?;
    let ps = panels(item).map_err(|m| fail(&png, m))?;
    let title = format!("{route} · driver {driver} · {vehicle}");
    let (w, h) = SIZE;
    let mut rgb = vec![0u8; (w * h * 3) as usize];
    draw(BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area(), &title, &ps).map_err(|m| fail(&png, m))?;
    let img = image::RgbImage::from_raw(w, h, rgb).ok_or_else(|| fail(&png, "bitmap size".into()))?;
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageOutputFormat::Png).map_err(|e| fail(&png, e.to_string()))?;
    write_atomic(&png, |f| std::io::Write::write_all(f, &bytes).map_err(|source| OutputError::Io { path: png.clone(), source }))?;
    let mut text = String::new();
    draw(SVGBackend::with_string(&mut text, SIZE).into_drawing_area(), &title, &ps).map_err(|m| fail(&svg, m))?;
    write_atomic(&svg, |f| std::io::Write::write_all(f, text.as_bytes()).map_err(|source| OutputError::Io { path: svg.clone(), source }))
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
}
