//! `figures/compare/<route>+<vehicle>.{png,svg}`: the drivers of one route
//! and vehicle side by side, for every (route, vehicle) with at least two
//! drivers' `predicted` profiles in `trajectories/`.
//!
//! Panels against distance (km): speed (each driver's predicted profile,
//! and the `pid` profile once, as the reference); cumulative battery energy;
//! each driver's cumulative energy minus the reference's. The legend names
//! each driver with its Wh/km. When the route's grid (`routes/<route>.parquet`)
//! is in the directory, a map on top colours the route by the Wh per 100 m
//! the second driver used beyond the first (drivers in the manifest's order,
//! else by name).
//!
//! A pure function of the files in a run directory ([`write_comparisons`]),
//! so `bev-batch report DIR` can remake the figures.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use polars::prelude::*;
use rayon::prelude::*;

use super::figures::{self, FigureError, MapPanel, Mark, Panel, Scale, Series};
use super::{read_parquet, route_grid_path};
use crate::frames::ItemData;

/// Segment length of the comparison map's colours (m).
pub const MAP_SEGMENT_M: f64 = 100.0;
/// Height of one panel against distance (px); the canvas is 1200 wide.
const PANEL_HEIGHT: u32 = 300;
const WIDTH: u32 = 1200;

/// `figures/compare/<route>+<vehicle>.<ext>`.
pub fn path(dir: &Path, route: &str, vehicle: &str, ext: &str) -> PathBuf {
    dir.join("figures").join("compare").join(format!("{route}+{vehicle}.{ext}"))
}

/// One profile of one trajectory file, against distance.
struct Trace {
    /// Driver id, or "pid" for the reference.
    name: String,
    distance_m: Vec<f64>,
    speed_mps: Vec<f64>,
    energy_wh: Vec<f64>,
}

impl Trace {
    fn wh_per_km(&self) -> Option<f64> {
        let (d, e) = (self.distance_m.last()?, self.energy_wh.last()?);
        (*d > 0.0).then(|| e / (d / 1000.0))
    }

    /// Cumulative energy at distance `d` (interpolated).
    fn energy_at(&self, d: f64) -> f64 {
        figures::interp(&self.distance_m, &self.energy_wh, d)
    }
}

/// The rows of `profile` in a trajectory table, if any.
fn trace(df: &DataFrame, profile: &str, name: &str) -> Result<Option<Trace>, String> {
    let prof = df.column("profile").and_then(|c| c.str().cloned()).map_err(|e| e.to_string())?;
    let mask = prof.equal(profile);
    if !mask.any() {
        return Ok(None);
    }
    let sub = df.filter(&mask).map_err(|e| e.to_string())?;
    let mut data = ItemData::default();
    data.frames.insert("t".into(), sub);
    let col = |c: &str| data.f64s("t", c).map_err(|e| e.to_string());
    Ok(Some(Trace { name: name.to_string(), distance_m: col("distance_m")?, speed_mps: col("speed_mps")?, energy_wh: col("energy_wh")? }))
}

/// Drivers in the order of the run's manifest (`drivers[].id`), when it
/// lists them.
fn manifest_order(run_dir: &Path) -> Vec<String> {
    let Ok(text) = std::fs::read_to_string(run_dir.join("manifest.json")) else { return Vec::new() };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else { return Vec::new() };
    v.get("drivers")
        .and_then(|d| d.as_array())
        .map(|a| a.iter().filter_map(|d| d.get("id")?.as_str().map(String::from)).collect())
        .unwrap_or_default()
}

/// `(route, driver, vehicle)` of a trajectory file name (ids never hold `+`).
fn parse_name(p: &Path) -> Option<(String, String, String)> {
    let stem = p.file_name()?.to_str()?.strip_suffix(".parquet")?;
    let mut it = stem.split('+');
    let (r, d, v) = (it.next()?, it.next()?, it.next()?);
    (it.next().is_none() && !r.is_empty() && !d.is_empty() && !v.is_empty()).then(|| (r.into(), d.into(), v.into()))
}

const DRIVER_COLORS: [Rgb; 8] =
    [(255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207)];
type Rgb = (u8, u8, u8);
const REFERENCE_COLOR: Rgb = (90, 90, 90);

fn rgb(c: Rgb) -> plotters::style::RGBColor {
    plotters::style::RGBColor(c.0, c.1, c.2)
}

/// Write the comparison figures of a run directory: one per (route,
/// vehicle) with at least two drivers' `predicted` profiles, PNG and SVG.
/// Returns the files written (PNG then SVG of each, by route then vehicle);
/// figures under `figures/compare/` of groups that no longer qualify are
/// removed. A directory without `trajectories/` gives none.
pub fn write_comparisons(run_dir: &Path) -> Result<Vec<PathBuf>, FigureError> {
    let tdir = run_dir.join("trajectories");
    let fail = |path: &Path, message: String| FigureError::File { path: path.to_path_buf(), message };
    let mut groups: BTreeMap<(String, String), Vec<(String, PathBuf)>> = BTreeMap::new();
    if tdir.is_dir() {
        for entry in std::fs::read_dir(&tdir).map_err(|e| fail(&tdir, e.to_string()))? {
            let p = entry.map_err(|e| fail(&tdir, e.to_string()))?.path();
            if let Some((r, d, v)) = parse_name(&p) {
                groups.entry((r, v)).or_default().push((d, p));
            }
        }
    }
    groups.retain(|_, ds| ds.len() >= 2);
    let order = manifest_order(run_dir);
    let rank = |d: &str| order.iter().position(|o| o == d).unwrap_or(usize::MAX);
    for ds in groups.values_mut() {
        ds.sort_by(|a, b| (rank(&a.0), &a.0).cmp(&(rank(&b.0), &b.0)));
    }
    if !groups.is_empty() {
        figures::register_font()?;
    }
    let written: Vec<Vec<PathBuf>> =
        groups.par_iter().map(|((route, vehicle), ds)| write_one(run_dir, route, vehicle, ds)).collect::<Result<_, _>>()?;
    let written: Vec<PathBuf> = written.into_iter().flatten().collect();
    // Figures of groups that no longer qualify must not pass for this directory's.
    if let Ok(entries) = std::fs::read_dir(run_dir.join("figures").join("compare")) {
        for p in entries.flatten().map(|e| e.path()) {
            let ours = matches!(p.extension().and_then(|x| x.to_str()), Some("png" | "svg"));
            if ours && !written.contains(&p) {
                let _ = std::fs::remove_file(&p);
            }
        }
    }
    Ok(written)
}

/// One (route, vehicle): the figure, if at least two drivers have a
/// predicted profile.
fn write_one(run_dir: &Path, route: &str, vehicle: &str, drivers: &[(String, PathBuf)]) -> Result<Vec<PathBuf>, FigureError> {
    let mut traces = Vec::new();
    let mut pid: Option<Trace> = None;
    for (driver, p) in drivers {
        let bad = |m: String| FigureError::File { path: p.clone(), message: m };
        let df = read_parquet(p).map_err(FigureError::from)?;
        if let Some(t) = trace(&df, "predicted", driver).map_err(bad)? {
            traces.push(t);
        }
        if pid.is_none() {
            pid = trace(&df, "pid", "pid").map_err(bad)?;
        }
    }
    if traces.len() < 2 {
        return Ok(Vec::new());
    }
    let png = path(run_dir, route, vehicle, "png");
    let svg = path(run_dir, route, vehicle, "svg");
    let map = match route_map(run_dir, route, &traces[0], &traces[1]) {
        Ok(m) => m,
        Err(message) => return Err(FigureError::File { path: route_grid_path(run_dir, route), message }),
    };
    let panels = compare_panels(&traces, pid.as_ref());
    let title = format!("{route} · {vehicle} · drivers compared");
    let h = 36 + PANEL_HEIGHT * panels.len() as u32 + if map.is_some() { figures::MAP_HEIGHT } else { 0 };
    figures::write_png_svg(
        &png,
        &svg,
        (WIDTH, h),
        |root| figures::draw(root, &title, map.as_ref(), &panels),
        |root| figures::draw(root, &title, map.as_ref(), &panels),
    )?;
    Ok(vec![png, svg])
}

fn label(t: &Trace, what: &str) -> String {
    match t.wh_per_km() {
        Some(w) => format!("{}{what} · {w:.1} Wh/km", t.name),
        None => format!("{}{what}", t.name),
    }
}

/// Speed, cumulative energy, and energy against the reference (`pid`, else
/// the first driver).
fn compare_panels(traces: &[Trace], pid: Option<&Trace>) -> Vec<Panel> {
    let km = |t: &Trace| t.distance_m.iter().map(|d| d / 1000.0).collect::<Vec<f64>>();
    let mut speed = Panel { title: "Speed", y_label: "km/h", ..Default::default() };
    let mut energy = Panel { title: "Battery energy (cumulative)", y_label: "Wh", ..Default::default() };
    let (reference, diff_title) = match pid {
        Some(p) => (p, "Cumulative energy minus the PID profile's"),
        None => (&traces[0], "Cumulative energy minus the first driver's"),
    };
    let mut diff = Panel { title: diff_title, y_label: "Wh", ..Default::default() };
    if let Some(p) = pid {
        let (d, c) = (km(p), rgb(REFERENCE_COLOR));
        let v: Vec<f64> = p.speed_mps.iter().map(|x| x * 3.6).collect();
        speed.series.push(Series { label: label(p, " (reference)"), color: c, pts: figures::reduce(&d, &v) });
        energy.series.push(Series { label: label(p, " (reference)"), color: c, pts: figures::reduce(&d, &p.energy_wh) });
        diff.series.push(Series {
            label: "pid (reference)".into(),
            color: c,
            pts: vec![(0.0, 0.0), (d.last().copied().unwrap_or(0.0), 0.0)],
        });
    }
    for (k, t) in traces.iter().enumerate() {
        let (d, c) = (km(t), rgb(DRIVER_COLORS[k % DRIVER_COLORS.len()]));
        let v: Vec<f64> = t.speed_mps.iter().map(|x| x * 3.6).collect();
        speed.series.push(Series { label: label(t, ""), color: c, pts: figures::reduce(&d, &v) });
        energy.series.push(Series { label: label(t, ""), color: c, pts: figures::reduce(&d, &t.energy_wh) });
        let de: Vec<f64> = t.distance_m.iter().zip(&t.energy_wh).map(|(&x, &e)| e - reference.energy_at(x)).collect();
        diff.series.push(Series { label: label(t, ""), color: c, pts: figures::reduce(&d, &de) });
    }
    vec![speed, energy, diff]
}

/// Energy per `MAP_SEGMENT_M` of `b` minus `a`'s, at each of `distance_m`.
fn segment_delta(a: &Trace, b: &Trace, distance_m: &[f64]) -> Vec<f64> {
    let end = distance_m.last().copied().unwrap_or(0.0);
    let n = (end / MAP_SEGMENT_M).ceil().max(1.0) as usize;
    let seg: Vec<f64> = (0..n)
        .map(|k| {
            let (s, e) = (k as f64 * MAP_SEGMENT_M, ((k + 1) as f64 * MAP_SEGMENT_M).min(end));
            (b.energy_at(e) - b.energy_at(s)) - (a.energy_at(e) - a.energy_at(s))
        })
        .collect();
    distance_m.iter().map(|&d| seg[((d / MAP_SEGMENT_M).floor().max(0.0) as usize).min(n - 1)]).collect()
}

/// The route's map coloured by [`segment_delta`] of the first two drivers,
/// when its grid with `lat, lon` is in the directory.
fn route_map(run_dir: &Path, route: &str, a: &Trace, b: &Trace) -> Result<Option<MapPanel>, String> {
    let gp = route_grid_path(run_dir, route);
    if !gp.is_file() {
        return Ok(None);
    }
    let df = read_parquet(&gp).map_err(|e| e.to_string())?;
    if df.column("lat").is_err() || df.column("lon").is_err() {
        return Ok(None);
    }
    let mut item = ItemData::default();
    item.frames.insert("grid".into(), df);
    let col = |c: &str| item.f64s("grid", c).map_err(|e| e.to_string());
    let (lat, lon, d) = (col("lat")?, col("lon")?, col("distance_m")?);
    let delta = segment_delta(a, b, &d);
    let top = delta.iter().copied().filter(|v| v.is_finite()).fold(0.0f64, |m, v| m.max(v.abs()));
    let a_max = if top > 0.0 { top } else { 1.0 };
    let mut flags = Vec::new();
    for (c, m) in [("traffic_signal", Mark::Signal), ("stop_sign", Mark::Stop), ("yield_sign", Mark::Yield)] {
        if let Ok(f) = item.bools("grid", c) {
            flags.push((f, m));
        }
    }
    let title = format!("Route map · colour: Wh per {MAP_SEGMENT_M:.0} m, {} minus {} (red: {} used more)", b.name, a.name, b.name);
    let label = format!("Wh / {MAP_SEGMENT_M:.0} m, {} − {}", b.name, a.name);
    Ok(Some(MapPanel::new(title, &lat, &lon, &delta, Scale::Diverging { a: a_max }, label, &flags)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::output::write_parquet;

    /// A trajectory table: `profile` rows over `n` metres at a constant
    /// speed, with energy growing by `wh_per_m` (trajectories.rs's columns).
    fn traj(route: &str, driver: &str, vehicle: &str, profiles: &[(&str, f64, f64)], n: usize) -> DataFrame {
        let mut out: Option<DataFrame> = None;
        for &(profile, speed, wh_per_m) in profiles {
            let d: Vec<f64> = (0..n).map(|i| i as f64).collect();
            let mut cols = vec![
                Column::new("route_id".into(), vec![route; n]),
                Column::new("driver_id".into(), vec![driver; n]),
                Column::new("vehicle_id".into(), vec![vehicle; n]),
                Column::new("profile".into(), vec![profile; n]),
            ];
            for name in super::super::trajectories::COLUMNS {
                let v: Vec<f64> = match *name {
                    "distance_m" => d.clone(),
                    "time_s" => d.iter().map(|x| x / speed).collect(),
                    "speed_mps" | "speed_mean_mps" => vec![speed; n],
                    "energy_wh" => d.iter().map(|x| x * wh_per_m).collect(),
                    "soc" => vec![0.9; n],
                    _ => vec![0.0; n],
                };
                if *name == "soc_clamped" {
                    cols.push(Column::new((*name).into(), vec![false; n]));
                } else {
                    cols.push(Column::new((*name).into(), v));
                }
            }
            let part = DataFrame::new(n, cols).unwrap();
            out = Some(match out {
                None => part,
                Some(mut acc) => {
                    acc.vstack_mut_owned(part).unwrap();
                    acc
                }
            });
        }
        out.unwrap()
    }

    fn put(dir: &Path, route: &str, driver: &str, vehicle: &str, profiles: &[(&str, f64, f64)]) {
        let mut df = traj(route, driver, vehicle, profiles, 800);
        write_parquet(&super::super::trajectories::path(dir, route, driver, vehicle), &mut df).unwrap();
    }

    #[test]
    fn comparisons_written_for_two_drivers_and_skipped_for_one() {
        let t = tempfile::tempdir().unwrap();
        let dir = t.path();
        // Route a: two drivers on the leaf; route b: one driver.
        put(dir, "a", "calm", "leaf", &[("pid", 12.0, 0.12), ("predicted", 11.0, 0.11)]);
        put(dir, "a", "aggressive", "leaf", &[("pid", 12.0, 0.12), ("predicted", 14.0, 0.15)]);
        put(dir, "b", "calm", "leaf", &[("pid", 12.0, 0.12), ("predicted", 11.0, 0.11)]);
        // A stale figure of a group that does not qualify goes.
        let stale = path(dir, "b", "leaf", "png");
        std::fs::create_dir_all(stale.parent().unwrap()).unwrap();
        std::fs::write(&stale, b"old").unwrap();
        let written = write_comparisons(dir).unwrap();
        assert_eq!(written, vec![path(dir, "a", "leaf", "png"), path(dir, "a", "leaf", "svg")]);
        let img = image::open(&written[0]).unwrap();
        assert_eq!(img.width(), WIDTH);
        assert_eq!(img.height(), 36 + 3 * PANEL_HEIGHT, "no route grid: no map");
        let svg = std::fs::read_to_string(&written[1]).unwrap();
        assert!(svg.starts_with("<svg"));
        assert!(svg.contains("aggressive · 150.0 Wh/km"), "legend with Wh/km");
        assert!(svg.contains("calm · 110.0 Wh/km"));
        assert!(svg.contains("pid (reference) · 120.0 Wh/km"));
        assert!(!stale.exists());
        assert!(!path(dir, "b", "leaf", "svg").exists());
    }

    #[test]
    fn comparison_map_when_the_route_grid_is_there() {
        let t = tempfile::tempdir().unwrap();
        let dir = t.path();
        put(dir, "a", "calm", "leaf", &[("pid", 12.0, 0.12), ("predicted", 11.0, 0.11)]);
        put(dir, "a", "aggressive", "leaf", &[("pid", 12.0, 0.12), ("predicted", 14.0, 0.15)]);
        // The grid: 800 m due north from Helsinki, a signal at 400 m.
        let n = 800;
        let lat: Vec<f64> = (0..n).map(|i| 60.17 + i as f64 / 111_195.0).collect();
        let mut grid = DataFrame::new(
            n,
            vec![
                Column::new("distance_m".into(), (0..n).map(|i| i as f64).collect::<Vec<f64>>()),
                Column::new("lat".into(), lat),
                Column::new("lon".into(), vec![24.94; n]),
                Column::new("traffic_signal".into(), (0..n).map(|i| i == 400).collect::<Vec<bool>>()),
            ],
        )
        .unwrap();
        write_parquet(&route_grid_path(dir, "a"), &mut grid).unwrap();
        let written = write_comparisons(dir).unwrap();
        let img = image::open(&written[0]).unwrap();
        assert_eq!(img.height(), 36 + 3 * PANEL_HEIGHT + figures::MAP_HEIGHT);
        let svg = std::fs::read_to_string(&written[1]).unwrap();
        assert!(svg.contains("Wh / 100 m, aggressive − calm") || svg.contains("Wh / 100 m, calm − aggressive"));
    }

    #[test]
    fn segment_delta_is_the_energy_difference_per_segment() {
        let mk = |name: &str, wh_per_m: f64| Trace {
            name: name.into(),
            distance_m: (0..=1000).map(|i| i as f64).collect(),
            speed_mps: vec![10.0; 1001],
            energy_wh: (0..=1000).map(|i| i as f64 * wh_per_m).collect(),
        };
        let (a, b) = (mk("a", 0.1), mk("b", 0.13));
        let d: Vec<f64> = (0..=1000).map(|i| i as f64).collect();
        let s = segment_delta(&a, &b, &d);
        assert!(s.iter().all(|v| (v - 3.0).abs() < 1e-9), "0.03 Wh/m over 100 m: {:?}", &s[..3]);
        assert!(segment_delta(&a, &a, &d).iter().all(|v| v.abs() < 1e-12));
    }

    #[test]
    fn no_trajectories_no_figures() {
        let t = tempfile::tempdir().unwrap();
        assert!(write_comparisons(t.path()).unwrap().is_empty());
    }
}
