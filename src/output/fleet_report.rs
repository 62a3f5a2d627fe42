//! `report.html` and `report.md`: the fleet report of a run directory.
//!
//! Built from what the run wrote (`aggregates.parquet`, `manifest.json`,
//! `figures/`), so `bev-batch report DIR` can remake it at any time. The
//! HTML page is self-contained: inline CSS and inline SVG charts, no script,
//! nothing fetched; it links the per-item figures and trajectories by
//! relative path.
//!
//! Sections: the run; per driver and per vehicle (items, km, Wh/km mean,
//! min, median, max with a strip chart of the distribution, SOC at arrival);
//! routes compared (Wh/km per route for each vehicle, driver and profile —
//! the urban vs hilly comparison); eco-delta; energy by cause, uncertainty
//! and climate (`insights_report`); failed items; every item with its links.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::Path;

use polars::prelude::*;

use super::insights_report::{InsightRow, Insights};
use super::{write_atomic, OutputError};
use crate::frames::Insight;

/// Long lists stop here (the page stays readable for a fleet run; every row
/// is in aggregates.parquet).
pub const MAX_LISTED: usize = 500;

/// One aggregates row, as the report needs it.
#[derive(Clone, Debug)]
struct Row {
    route: String,
    driver: String,
    vehicle: String,
    profile: String,
    distance_km: Option<f64>,
    duration_s: Option<f64>,
    energy_wh: Option<f64>,
    wh_per_km: Option<f64>,
    soc_end: Option<f64>,
    error: Option<String>,
    /// Wh/km above the reference profile's, and as %, when an `eco` stage judged this row.
    eco_wh_per_km: Option<f64>,
    eco_pct: Option<f64>,
    /// The insight columns this row has (attribution, uncertainty, climate).
    insights: BTreeMap<Insight, f64>,
}

fn strs(df: &DataFrame, c: &str) -> PolarsResult<Vec<Option<String>>> {
    let ca = df.column(c)?.str()?.clone();
    Ok((0..ca.len()).map(|i| ca.get(i).map(String::from)).collect())
}

fn f64s(df: &DataFrame, c: &str) -> PolarsResult<Vec<Option<f64>>> {
    let ca = df.column(c)?.f64()?.clone();
    Ok((0..ca.len()).map(|i| ca.get(i)).collect())
}

fn rows(df: &DataFrame) -> PolarsResult<Vec<Row>> {
    let (r, d, v, p, e) =
        (strs(df, "route_id")?, strs(df, "driver_id")?, strs(df, "vehicle_id")?, strs(df, "profile")?, strs(df, "error")?);
    let (km, wh, soc) = (f64s(df, "distance_km")?, f64s(df, "wh_per_km")?, f64s(df, "soc_end")?);
    let (dur, en) = (f64s(df, "duration_s")?, f64s(df, "energy_wh")?);
    // Absent in tables written before the eco columns existed.
    let opt = |c: &str| if df.column(c).is_ok() { f64s(df, c) } else { Ok(vec![None; df.height()]) };
    let (eco_wpk, eco_pct) = (opt("eco_delta_wh_per_km")?, opt("eco_delta_pct")?);
    let insights: Vec<(Insight, Vec<Option<f64>>)> = Insight::ALL
        .iter()
        .filter(|k| df.column(k.column()).is_ok())
        .map(|&k| f64s(df, k.column()).map(|v| (k, v)))
        .collect::<Result<_, _>>()?;
    Ok((0..df.height())
        .map(|i| Row {
            route: r[i].clone().unwrap_or_default(),
            driver: d[i].clone().unwrap_or_default(),
            vehicle: v[i].clone().unwrap_or_default(),
            profile: p[i].clone().unwrap_or_else(|| "-".into()),
            distance_km: km[i],
            duration_s: dur[i],
            energy_wh: en[i],
            wh_per_km: wh[i],
            soc_end: soc[i],
            error: e[i].clone(),
            eco_wh_per_km: eco_wpk[i],
            eco_pct: eco_pct[i],
            insights: insights.iter().filter_map(|(k, v)| v[i].map(|x| (*k, x))).collect(),
        })
        .collect())
}

/// The eco-delta groups, most energy above the reference first.
fn eco_ranked(m: &Model) -> Vec<(&String, &Eco)> {
    let mut v: Vec<(&String, &Eco)> = m.eco.iter().map(|(k, e)| (k, e)).collect();
    v.sort_by(|a, b| b.1.mean_pct().total_cmp(&a.1.mean_pct()));
    v
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Values kept per group: every value up to this many, then an every-k-th
/// sample (k doubling), so a group of a million items costs what one of
/// 20 000 does. Medians of larger groups are the sample's, and say so.
const SAMPLE: usize = 20_000;
/// Points drawn in a strip chart (an every-k-th subset of the sample).
const STRIP_POINTS: usize = 400;

/// Summary of one group of ok rows, accumulated row by row.
#[derive(Default)]
struct Stats {
    items: usize,
    km: f64,
    sum: f64,
    n: usize,
    min: f64,
    max: f64,
    soc_sum: f64,
    soc_n: usize,
    soc_min: f64,
    /// Every `stride`-th Wh/km value, in arrival order.
    values: Vec<f64>,
    stride: usize,
}

impl Stats {
    fn new() -> Stats {
        Stats { min: f64::INFINITY, max: f64::NEG_INFINITY, soc_min: f64::INFINITY, stride: 1, ..Default::default() }
    }

    fn add(&mut self, r: &Row) {
        self.items += 1;
        self.km += r.distance_km.unwrap_or(0.0);
        if let Some(x) = r.wh_per_km {
            if self.n.is_multiple_of(self.stride) {
                self.values.push(x);
                if self.values.len() >= 2 * SAMPLE {
                    // Keep every other one: the sample stays every k-th.
                    self.values = self.values.iter().step_by(2).copied().collect();
                    self.stride *= 2;
                }
            }
            self.n += 1;
            self.sum += x;
            self.min = self.min.min(x);
            self.max = self.max.max(x);
        }
        if let Some(soc) = r.soc_end {
            self.soc_sum += soc;
            self.soc_n += 1;
            self.soc_min = self.soc_min.min(soc);
        }
    }

    fn mean(&self) -> f64 {
        self.sum / self.n.max(1) as f64
    }

    fn soc_mean(&self) -> f64 {
        self.soc_sum / self.soc_n.max(1) as f64
    }

    /// The median (of the sample when the group is larger than it).
    fn median(&self) -> f64 {
        median(&mut self.values.clone())
    }

    fn sampled(&self) -> bool {
        self.stride > 1
    }

    fn strip(&self) -> Vec<f64> {
        let k = self.values.len().div_ceil(STRIP_POINTS).max(1);
        self.values.iter().step_by(k).copied().collect()
    }
}

/// A strip chart of values on a shared axis, as inline SVG.
fn strip_svg(values: &[f64], lo: f64, hi: f64) -> String {
    let (w, h) = (220.0, 18.0);
    let x = |v: f64| 4.0 + (w - 8.0) * if hi > lo { (v - lo) / (hi - lo) } else { 0.5 };
    let mut s = format!(
        r##"<svg class="strip" width="{w}" height="{h}" viewBox="0 0 {w} {h}"><line x1="4" y1="9" x2="{}" y2="9" stroke="#ccc"/>"##,
        w - 4.0
    );
    for &v in values {
        let _ = write!(s, r##"<circle cx="{:.1}" cy="9" r="3" fill="#1f77b4" fill-opacity="0.6"/>"##, x(v));
    }
    s.push_str("</svg>");
    s
}

/// What the report is made of, computed once for both formats, from
/// `aggregates.parquet` read in batches: sums and bounded samples per group,
/// the first [`MAX_LISTED`] routes, failed rows and rows, so the report of a
/// run of a million items fits in the memory of one of a thousand.
struct Model {
    title: String,
    facts: Vec<(String, String)>,
    by: Vec<(&'static str, Vec<(String, Stats)>)>,
    /// vehicle → (route → (driver/profile → Wh/km)), with the column order;
    /// the first [`MAX_LISTED`] routes.
    routes: Vec<(String, Vec<String>, BTreeMap<String, BTreeMap<String, f64>>)>,
    routes_total: usize,
    /// The first [`MAX_LISTED`] failed rows, and how many there are.
    failed: Vec<Row>,
    failed_total: usize,
    /// The first [`MAX_LISTED`] rows, and how many there are.
    rows: Vec<Row>,
    rows_total: usize,
    /// Per driver / profile judged by an `eco` stage: items, summed Wh/km
    /// and % above the reference, and the item of largest excess.
    eco: Vec<(String, Eco)>,
    /// The route being read (its eco rows so far), and the [`ECO_ROUTES`]
    /// routes of most energy above the reference, by mean %.
    eco_route: Option<(String, Eco)>,
    eco_routes: Vec<(String, Eco)>,
    /// Attribution, uncertainty and climate sections.
    insights: Insights,
    /// The driver-vs-driver figures (`figures/compare/*.png`, relative).
    comparisons: Vec<String>,
}

/// Routes listed in the report's eco-delta ranking (a fleet has too many to list all).
const ECO_ROUTES: usize = 20;

#[derive(Default)]
struct Eco {
    items: usize,
    wh_per_km: f64,
    pct: f64,
    /// (%, route, vehicle) of the largest excess.
    worst: Option<(f64, String, String)>,
}

impl Eco {
    fn mean_pct(&self) -> f64 {
        self.pct / self.items.max(1) as f64
    }
}

/// Rows read per batch.
const BATCH: usize = 8_192;

fn model(dir: &Path) -> Result<Model, OutputError> {
    let path = dir.join("aggregates.parquet");
    let bad = |source: PolarsError| OutputError::Polars { path: path.clone(), source };
    let mpath = dir.join("manifest.json");
    // Without its inputs list (one entry per route file), which the report
    // does not show.
    let m = super::manifest::read(&mpath, &mut |_| {}).map(serde_json::Value::Object).unwrap_or(serde_json::Value::Null);
    let get = |k: &str| m.get(k).map(|v| v.to_string().trim_matches('"').to_string()).unwrap_or_else(|| "?".into());
    let title = format!("bev-batch fleet report — {}", get("pipeline"));
    let mut facts = vec![
        ("pipeline file".to_string(), get("pipeline_file")),
        ("items".into(), format!("{} ok, {} failed of {}", get("items_ok"), get("items_failed"), get("items_total"))),
        ("wall time".into(), format!("{:.1} s on {} workers", m.get("wall_s").and_then(|v| v.as_f64()).unwrap_or(f64::NAN), get("jobs"))),
        ("Valhalla requests".into(), get("valhalla_requests")),
    ];
    match m.get("elevation").and_then(|v| v.as_str()) {
        Some("flat") => {
            facts.push(("elevation".into(), "FLAT: no DEM, grade 0 everywhere (the grade's share of the energy is missing)".into()))
        }
        Some(e) => facts.push(("elevation".into(), e.to_string())),
        None => {}
    }
    if let Some(inf) = m.get("inference").filter(|v| !v.is_null()) {
        facts.push(("driver inference".into(), format!("{} windows in {} calls", inf["windows"], inf["calls"])));
    }
    let mut model = Model {
        title,
        facts,
        by: Vec::new(),
        routes: Vec::new(),
        routes_total: 0,
        failed: Vec::new(),
        failed_total: 0,
        rows: Vec::new(),
        rows_total: 0,
        eco: Vec::new(),
        eco_route: None,
        eco_routes: Vec::new(),
        insights: Insights::default(),
        comparisons: Vec::new(),
    };
    let mut by_driver: Vec<(String, Stats)> = Vec::new();
    let mut by_vehicle: Vec<(String, Stats)> = Vec::new();
    let mut last_route: Option<String> = None;
    // At least one read, so that a damaged empty file is still an error.
    for off in (0..super::parquet_rows(&path)?.max(1)).step_by(BATCH) {
        let df = super::read_parquet_slice(&path, off, BATCH)?;
        for r in rows(&df).map_err(bad)? {
            model.add(r, &mut by_driver, &mut by_vehicle, &mut last_route);
        }
    }
    model.close_eco_route();
    model.insights.close_route();
    model.by = vec![("driver", by_driver), ("vehicle", by_vehicle)];
    model.by.iter_mut().for_each(|(_, g)| g.retain(|(_, st)| st.n > 0));
    Ok(model)
}

impl Model {
    /// The route read so far into the ranking (kept to the top [`ECO_ROUTES`]).
    fn close_eco_route(&mut self) {
        if let Some((route, e)) = self.eco_route.take() {
            self.eco_routes.push((route, e));
            self.eco_routes.sort_by(|a, b| b.1.mean_pct().total_cmp(&a.1.mean_pct()));
            self.eco_routes.truncate(ECO_ROUTES);
        }
    }

    fn add(
        &mut self,
        r: Row,
        by_driver: &mut Vec<(String, Stats)>,
        by_vehicle: &mut Vec<(String, Stats)>,
        last_route: &mut Option<String>,
    ) {
        // Rows come in plan order, a route's rows together.
        if last_route.as_deref() != Some(r.route.as_str()) {
            self.routes_total += 1;
            *last_route = Some(r.route.clone());
        }
        self.rows_total += 1;
        if self.rows.len() < MAX_LISTED {
            self.rows.push(r.clone());
        }
        if let (Some(wpk), Some(pct)) = (r.eco_wh_per_km, r.eco_pct) {
            let key = format!("{} / {}", r.driver, r.profile);
            let i = match self.eco.iter().position(|(k, _)| *k == key) {
                Some(i) => i,
                None => {
                    self.eco.push((key, Eco::default()));
                    self.eco.len() - 1
                }
            };
            if self.eco_route.as_ref().is_none_or(|(route, _)| *route != r.route) {
                self.close_eco_route();
                self.eco_route = Some((r.route.clone(), Eco::default()));
            }
            let route = &mut self.eco_route.as_mut().expect("just set").1;
            for e in [&mut self.eco[i].1, route] {
                e.items += 1;
                e.wh_per_km += wpk;
                e.pct += pct;
                if e.worst.as_ref().is_none_or(|w| pct > w.0) {
                    e.worst = Some((pct, r.route.clone(), r.vehicle.clone()));
                }
            }
        }
        if r.error.is_some() {
            self.failed_total += 1;
            if self.failed.len() < MAX_LISTED {
                self.failed.push(r);
            }
            return;
        }
        for (groups, key) in
            [(&mut *by_driver, format!("{} / {}", r.driver, r.profile)), (&mut *by_vehicle, format!("{} / {}", r.vehicle, r.profile))]
        {
            match groups.iter_mut().find(|(g, _)| *g == key) {
                Some((_, st)) => st.add(&r),
                None => {
                    let mut st = Stats::new();
                    st.add(&r);
                    groups.push((key, st));
                }
            }
        }
        let Some(x) = r.wh_per_km else { return };
        self.insights.add(&InsightRow {
            route: &r.route,
            driver: &r.driver,
            vehicle: &r.vehicle,
            profile: &r.profile,
            distance_km: r.distance_km.unwrap_or(0.0),
            wh_per_km: x,
            values: &r.insights,
        });
        if self.routes_total > MAX_LISTED {
            return;
        }
        let col = format!("{} / {}", r.driver, r.profile);
        let i = match self.routes.iter().position(|(v, _, _)| *v == r.vehicle) {
            Some(i) => i,
            None => {
                self.routes.push((r.vehicle.clone(), Vec::new(), BTreeMap::new()));
                self.routes.len() - 1
            }
        };
        let (_, cols, table) = &mut self.routes[i];
        if !cols.contains(&col) {
            cols.push(col.clone());
        }
        table.entry(r.route).or_default().insert(col, x);
    }
}

const CSS: &str = "body{font-family:sans-serif;margin:24px;color:#222;max-width:1300px}\
table{border-collapse:collapse;margin:8px 0 24px}td,th{border:1px solid #ddd;padding:4px 8px;font-size:13px;text-align:right}\
th{background:#f3f3f3}td.l,th.l{text-align:left}.bad{color:#b00}.bar{display:inline-block;height:9px;background:#ff7f0e;margin-left:6px}\
.gallery{display:flex;flex-wrap:wrap;gap:12px}.gallery figure{margin:0;width:290px}.gallery img{width:290px;border:1px solid #ddd}\
figcaption{font-size:12px}h1{font-size:22px}h2{font-size:18px;margin-top:28px}";

/// Under a table with a group larger than [`SAMPLE`].
const SAMPLED_NOTE: &str = "Medians of groups of more than 20 000 items are those of an every-k-th sample of 20 000–40 000 of them; means, minima and maxima are over all.";

/// The note under a list cut at [`MAX_LISTED`].
fn more(n: usize, what: &str) -> String {
    if n > MAX_LISTED {
        format!("<p>First {MAX_LISTED} of {n} {what}; all of them are in <code>aggregates.parquet</code>.</p>")
    } else {
        String::new()
    }
}

fn figure_name(r: &Row) -> String {
    format!("{}+{}+{}", r.route, r.driver, r.vehicle)
}

fn html(m: &Model, dir: &Path) -> String {
    let mut s = String::new();
    let _ = write!(
        s,
        "<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>{}</title><style>{CSS}</style></head><body><h1>{}</h1><table>",
        esc(&m.title),
        esc(&m.title)
    );
    for (k, v) in &m.facts {
        let _ = write!(s, "<tr><th class=\"l\">{}</th><td class=\"l\">{}</td></tr>", esc(k), esc(v));
    }
    s.push_str("</table>");
    for (what, groups) in &m.by {
        let (lo, hi) = groups.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (_, st)| (a.min(st.min), b.max(st.max)));
        let sampled = groups.iter().any(|(_, st)| st.sampled());
        let _ = write!(s, "<h2>Per {what} and profile</h2><table><tr><th class=\"l\">{what} / profile</th><th>items</th><th>km</th><th>Wh/km mean</th><th>min</th><th>median</th><th>max</th><th class=\"l\">distribution ({lo:.0}–{hi:.0} Wh/km)</th><th>SOC at arrival mean</th><th>min</th></tr>");
        for (k, st) in groups {
            let _ = write!(
                s,
                "<tr><td class=\"l\">{}</td><td>{}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td class=\"l\">{}</td><td>{:.1} %</td><td>{:.1} %</td></tr>",
                esc(k), st.items, st.km, st.mean(), st.min, st.median(), st.max, strip_svg(&st.strip(), lo, hi), 100.0 * st.soc_mean(), 100.0 * st.soc_min
            );
        }
        s.push_str("</table>");
        if sampled {
            let _ = write!(s, "<p>{SAMPLED_NOTE}</p>");
        }
    }
    s.push_str("<h2>Routes compared (Wh/km)</h2>");
    for (vehicle, cols, table) in &m.routes {
        let hi = table.values().flat_map(|r| r.values()).copied().fold(0.0, f64::max);
        let _ = write!(s, "<h3>{}</h3><table><tr><th class=\"l\">route</th>", esc(vehicle));
        for c in cols {
            let _ = write!(s, "<th>{}</th>", esc(c));
        }
        s.push_str("</tr>");
        for (route, vals) in table.iter().take(MAX_LISTED) {
            let _ = write!(s, "<tr><td class=\"l\">{}</td>", esc(route));
            for c in cols {
                match vals.get(c) {
                    Some(x) => {
                        let _ = write!(s, "<td>{x:.1}<span class=\"bar\" style=\"width:{:.0}px\"></span></td>", 60.0 * x / hi.max(1e-9));
                    }
                    None => s.push_str("<td>–</td>"),
                }
            }
            s.push_str("</tr>");
        }
        s.push_str("</table>");
    }
    s.push_str(&more(m.routes_total, "routes"));
    if !m.eco.is_empty() {
        s.push_str("<h2>Eco-delta (against the reference profile)</h2><table><tr><th class=\"l\">driver / profile</th><th>items</th><th>Wh/km above, mean</th><th>% above, mean</th><th class=\"l\">largest excess</th></tr>");
        for (k, e) in eco_ranked(m) {
            let n = e.items.max(1) as f64;
            let worst = e.worst.as_ref().map_or(String::new(), |(p, r, v)| format!("{p:+.1} % on {} ({})", esc(r), esc(v)));
            let _ = write!(
                s,
                "<tr><td class=\"l\">{}</td><td>{}</td><td>{:+.1}</td><td>{:+.1} %</td><td class=\"l\">{worst}</td></tr>",
                esc(k),
                e.items,
                e.wh_per_km / n,
                e.pct / n
            );
        }
        s.push_str("</table>");
        let _ = write!(s, "<h3>Routes with the most energy above the reference (first {})</h3><table><tr><th class=\"l\">route</th><th>items</th><th>Wh/km above, mean</th><th>% above, mean</th></tr>", m.eco_routes.len());
        for (route, e) in &m.eco_routes {
            let n = e.items.max(1) as f64;
            let _ = write!(
                s,
                "<tr><td class=\"l\">{}</td><td>{}</td><td>{:+.1}</td><td>{:+.1} %</td></tr>",
                esc(route),
                e.items,
                e.wh_per_km / n,
                e.pct / n
            );
        }
        s.push_str("</table>");
    }
    s.push_str(&m.insights.html());
    if !m.comparisons.is_empty() {
        s.push_str("<h2>Drivers compared</h2><div class=\"gallery\">");
        for png in &m.comparisons {
            let svg = png.replace(".png", ".svg");
            let name = png.trim_start_matches("figures/compare/").trim_end_matches(".png");
            let _ = write!(s, "<figure style=\"width:600px\"><a href=\"{}\"><img src=\"{}\" style=\"width:600px\" alt=\"{} drivers compared\"></a><figcaption>{}</figcaption></figure>", esc(&svg), esc(png), esc(name), esc(name));
        }
        s.push_str("</div>");
    }
    let failed = &m.failed;
    if !failed.is_empty() {
        s.push_str("<h2>Failed items</h2><table><tr><th class=\"l\">route</th><th class=\"l\">driver</th><th class=\"l\">vehicle</th><th class=\"l\">error</th></tr>");
        for r in failed.iter().take(MAX_LISTED) {
            let _ = write!(
                s,
                "<tr><td class=\"l\">{}</td><td class=\"l\">{}</td><td class=\"l\">{}</td><td class=\"l bad\">{}</td></tr>",
                esc(&r.route),
                esc(&r.driver),
                esc(&r.vehicle),
                esc(r.error.as_deref().unwrap_or(""))
            );
        }
        s.push_str("</table>");
        s.push_str(&more(m.failed_total, "failed rows"));
    }
    s.push_str("<h2>All items</h2><table><tr><th class=\"l\">route</th><th class=\"l\">driver</th><th class=\"l\">vehicle</th><th class=\"l\">profile</th><th>km</th><th>duration (s)</th><th>energy (Wh)</th><th>Wh/km</th><th>SOC at arrival</th><th class=\"l\">files</th></tr>");
    for r in m.rows.iter().take(MAX_LISTED) {
        let name = figure_name(r);
        let mut links = Vec::new();
        for (label, rel) in [("figure", format!("figures/{name}.svg")), ("trajectory", format!("trajectories/{name}.parquet"))] {
            if dir.join(&rel).is_file() {
                links.push(format!("<a href=\"{}\">{label}</a>", esc(&rel)));
            }
        }
        let f = |x: Option<f64>, k: f64| x.map_or("–".to_string(), |v| format!("{:.1}", v * k));
        let _ = write!(s, "<tr><td class=\"l\">{}</td><td class=\"l\">{}</td><td class=\"l\">{}</td><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{} %</td><td class=\"l\">{}</td></tr>",
            esc(&r.route), esc(&r.driver), esc(&r.vehicle), esc(&r.profile), f(r.distance_km, 1.0), f(r.duration_s, 1.0), f(r.energy_wh, 1.0), f(r.wh_per_km, 1.0), f(r.soc_end, 100.0), links.join(" · "));
    }
    s.push_str("</table>");
    s.push_str(&more(m.rows_total, "rows"));
    let mut seen = Vec::new();
    s.push_str("<h2>Figures</h2><div class=\"gallery\">");
    for r in &m.rows {
        let name = figure_name(r);
        if seen.len() >= MAX_LISTED || seen.contains(&name) || !dir.join(format!("figures/{name}.png")).is_file() {
            continue;
        }
        let _ = write!(
            s,
            "<figure><a href=\"figures/{0}.svg\"><img src=\"figures/{0}.png\" alt=\"{0}\"></a><figcaption>{0}</figcaption></figure>",
            esc(&name)
        );
        seen.push(name);
    }
    s.push_str("</div></body></html>\n");
    s
}

fn markdown(m: &Model, dir: &Path) -> String {
    let mut s = format!("# {}\n\n", m.title);
    for (k, v) in &m.facts {
        let _ = writeln!(s, "- **{k}**: {v}");
    }
    for (what, groups) in &m.by {
        let _ = write!(s, "\n## Per {what} and profile\n\n| {what} / profile | items | km | Wh/km mean | min | median | max | SOC at arrival mean | min |\n|---|---|---|---|---|---|---|---|---|\n");
        for (k, st) in groups {
            let _ = writeln!(
                s,
                "| {k} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} % | {:.1} % |",
                st.items,
                st.km,
                st.mean(),
                st.min,
                st.median(),
                st.max,
                100.0 * st.soc_mean(),
                100.0 * st.soc_min
            );
        }
        if groups.iter().any(|(_, st)| st.sampled()) {
            let _ = writeln!(s, "\n{SAMPLED_NOTE}");
        }
    }
    s.push_str("\n## Routes compared (Wh/km)\n");
    for (vehicle, cols, table) in &m.routes {
        let _ = write!(s, "\n### {vehicle}\n\n| route | {} |\n|---|{}\n", cols.join(" | "), "---|".repeat(cols.len()));
        for (route, vals) in table.iter().take(MAX_LISTED) {
            let cells: Vec<String> = cols.iter().map(|c| vals.get(c).map_or("–".into(), |x| format!("{x:.1}"))).collect();
            let _ = writeln!(s, "| {route} | {} |", cells.join(" | "));
        }
    }
    if m.routes_total > MAX_LISTED {
        let _ = writeln!(s, "\nFirst {MAX_LISTED} of {} routes; all of them are in `aggregates.parquet`.", m.routes_total);
    }
    if !m.eco.is_empty() {
        s.push_str("\n## Eco-delta (against the reference profile)\n\n| driver / profile | items | Wh/km above, mean | % above, mean | largest excess |\n|---|---|---|---|---|\n");
        for (k, e) in eco_ranked(m) {
            let n = e.items.max(1) as f64;
            let worst = e.worst.as_ref().map_or(String::new(), |(p, r, v)| format!("{p:+.1} % on {r} ({v})"));
            let _ = writeln!(s, "| {k} | {} | {:+.1} | {:+.1} % | {worst} |", e.items, e.wh_per_km / n, e.pct / n);
        }
        let _ = write!(s, "\n### Routes with the most energy above the reference (first {})\n\n| route | items | Wh/km above, mean | % above, mean |\n|---|---|---|---|\n", m.eco_routes.len());
        for (route, e) in &m.eco_routes {
            let n = e.items.max(1) as f64;
            let _ = writeln!(s, "| {route} | {} | {:+.1} | {:+.1} % |", e.items, e.wh_per_km / n, e.pct / n);
        }
    }
    s.push_str(&m.insights.markdown());
    if !m.comparisons.is_empty() {
        s.push_str("\n## Drivers compared\n\n");
        for png in &m.comparisons {
            let _ = writeln!(s, "- [{png}]({png}) ([SVG]({}))", png.replace(".png", ".svg"));
        }
    }
    let failed = &m.failed;
    if !failed.is_empty() {
        s.push_str("\n## Failed items\n\n| route | driver | vehicle | error |\n|---|---|---|---|\n");
        for r in failed.iter().take(MAX_LISTED) {
            let _ =
                writeln!(s, "| {} | {} | {} | {} |", r.route, r.driver, r.vehicle, r.error.as_deref().unwrap_or("").replace('|', "\\|"));
        }
    }
    s.push_str("\n## All items\n\n| route | driver | vehicle | profile | km | duration (s) | energy (Wh) | Wh/km | SOC at arrival |\n|---|---|---|---|---|---|---|---|---|\n");
    let f = |x: Option<f64>, k: f64| x.map_or("–".to_string(), |v| format!("{:.1}", v * k));
    for r in m.rows.iter().take(MAX_LISTED) {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} % |",
            r.route,
            r.driver,
            r.vehicle,
            r.profile,
            f(r.distance_km, 1.0),
            f(r.duration_s, 1.0),
            f(r.energy_wh, 1.0),
            f(r.wh_per_km, 1.0),
            f(r.soc_end, 100.0)
        );
    }
    if m.rows_total > MAX_LISTED {
        let _ = writeln!(s, "\nFirst {MAX_LISTED} of {} rows; all of them are in `aggregates.parquet`.", m.rows_total);
    }
    s.push_str("\n## Figures\n\n");
    let mut seen = Vec::new();
    for r in &m.rows {
        let name = figure_name(r);
        if seen.len() < MAX_LISTED && !seen.contains(&name) && dir.join(format!("figures/{name}.png")).is_file() {
            let _ = writeln!(s, "- [{name}](figures/{name}.png) ([SVG](figures/{name}.svg))");
            seen.push(name);
        }
    }
    s
}

/// Write `report.html` and `report.md` into the run directory `dir`.
pub fn write(dir: &Path) -> Result<(), OutputError> {
    let mut m = model(dir)?;
    // Without a font there are no figures to compare with, and no section.
    m.comparisons = match super::compare::write_comparisons(dir) {
        Ok(paths) => paths
            .iter()
            .filter_map(|p| p.strip_prefix(dir).ok())
            .filter(|p| p.extension().is_some_and(|e| e == "png"))
            .map(|p| p.display().to_string())
            .collect(),
        Err(super::figures::FigureError::NoFont { .. }) => Vec::new(),
        Err(e) => return Err(e.into()),
    };
    for (name, text) in [("report.html", html(&m, dir)), ("report.md", markdown(&m, dir))] {
        let path = dir.join(name);
        write_atomic(&path, |f| {
            std::io::Write::write_all(f, text.as_bytes()).map_err(|source| OutputError::Io { path: path.clone(), source })
        })?;
    }
    Ok(())
}
