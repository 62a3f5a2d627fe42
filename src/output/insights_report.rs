//! The fleet report's insight sections, accumulated while the aggregates
//! stream past (so a fleet of any size costs the same):
//!
//! - **Where the energy goes, by cause** (the `attribution` stage's
//!   `cause_*_wh`): per driver and profile, Wh/km by cause with a bar of
//!   the parts (negative ones to the left of zero).
//! - **Routes: who uses more, and why**: per route and vehicle, each
//!   driver's profile against the route's most economical one — how much
//!   more, and which causes make up the difference ("… 2/3 of it at the 14
//!   signals").
//! - **Uncertainty** (the `uncertainty` stage): P10/P50/P90 and the mean of Wh/km and of
//!   the SOC at arrival per item, with a band bar.
//! - **Climate** (vehicles or routes with an ambient temperature): Wh/km
//!   and the heating/cooling power per temperature.

use std::collections::BTreeMap;
use std::fmt::Write;

use crate::frames::Insight;

/// The causes in the order of the bars, with their labels and colours.
pub const CAUSES: &[(Insight, &str, &str)] = &[
    (Insight::CauseBaseWh, "base (cruise at the limits, flat)", "#9e9e9e"),
    (Insight::CauseGradeWh, "grade", "#8c564b"),
    (Insight::CauseStopSignalWh, "stops at signals", "#d62728"),
    (Insight::CauseStopSignWh, "stops at stop signs", "#ff7f0e"),
    (Insight::CauseYieldWh, "stops at yields", "#bcbd22"),
    (Insight::CauseJunctionWh, "stops at junction turns", "#e377c2"),
    (Insight::CauseCurveWh, "curves", "#17becf"),
    (Insight::CauseSpeedingWh, "speeding", "#9467bd"),
    (Insight::CauseStyleWh, "style (vs the PID driver)", "#1f77b4"),
    (Insight::CauseAuxStandingWh, "auxiliaries while standing", "#2ca02c"),
];

/// "± s.d. (members)" of a band row's model ensemble, "–" without one.
fn model_spread(x: &[f64; 12]) -> String {
    if x[8].is_finite() && x[7] > 1.0 {
        format!("± {:.1} Wh/km ({})", x[8], x[7])
    } else {
        "–".into()
    }
}

/// "± x.x %" of a band row's drawn route error (the driver model's own
/// error on a route, `route_error_rel_sd`; "(prior)" when it is the one of
/// the model a fine-tuned model started from, `route_error_prior`), "–"
/// without one.
fn route_error(x: &[f64; 12]) -> String {
    if x[10].is_finite() && x[10] > 0.0 {
        format!("± {:.1} %{}", 100.0 * x[10], if x[11] == 1.0 { " (prior)" } else { "" })
    } else {
        "–".into()
    }
}

/// Under the uncertainty table when a row's route error is a prior.
const PRIOR_NOTE_MD: &str = "\n(prior): the route error of the model a fine-tuned model started from (its `bev_batch.route_error_prior`), drawn until `bev-batch route-error` measures the model's own.\n";
const PRIOR_NOTE_HTML: &str = "<p>(prior): the route error of the model a fine-tuned model started from (its <code>bev_batch.route_error_prior</code>), drawn until <code>bev-batch route-error</code> measures the model's own.</p>";

/// Routes and items listed (a fleet has too many to list all).
pub const LISTED: usize = 20;

/// One ok aggregates row as these sections need it.
pub struct InsightRow<'a> {
    pub route: &'a str,
    pub driver: &'a str,
    pub vehicle: &'a str,
    pub profile: &'a str,
    pub distance_km: f64,
    pub wh_per_km: f64,
    pub values: &'a BTreeMap<Insight, f64>,
}

#[derive(Default)]
struct Causes {
    km: f64,
    wh: BTreeMap<Insight, f64>,
}

/// A route's rows with attribution: (driver / profile, vehicle, km, Wh/km, causes).
type RouteRows = Vec<(String, String, f64, f64, BTreeMap<Insight, f64>)>;

#[derive(Default)]
pub struct Insights {
    causes: Vec<(String, Causes)>,
    route: Option<(String, RouteRows)>,
    /// Sentences per route, the first [`LISTED`] routes with attribution.
    route_notes: Vec<(String, Vec<String>)>,
    bands: Vec<(String, [f64; 12])>,
    bands_total: usize,
    /// (vehicle / profile, temperature) → (items, Σ Wh/km, Σ hvac W).
    climate: BTreeMap<(String, i64), (usize, f64, f64)>,
}

impl Insights {
    pub fn add(&mut self, r: &InsightRow<'_>) {
        let v = r.values;
        let key = format!("{} / {}", r.driver, r.profile);
        if v.contains_key(&Insight::CauseBaseWh) {
            let i = self.causes.iter().position(|(k, _)| *k == key).unwrap_or_else(|| {
                self.causes.push((key.clone(), Causes::default()));
                self.causes.len() - 1
            });
            let c = &mut self.causes[i].1;
            c.km += r.distance_km;
            for (k, _, _) in CAUSES {
                *c.wh.entry(*k).or_default() += v.get(k).copied().unwrap_or(0.0);
            }
            if self.route.as_ref().is_none_or(|(route, _)| route != r.route) {
                self.close_route();
                self.route = Some((r.route.to_string(), Vec::new()));
            }
            if let Some((_, rows)) = self.route.as_mut() {
                rows.push((key.clone(), r.vehicle.to_string(), r.distance_km, r.wh_per_km, v.clone()));
            }
        }
        if let (Some(p10), Some(p50), Some(p90)) = (v.get(&Insight::WhPerKmP10), v.get(&Insight::WhPerKmP50), v.get(&Insight::WhPerKmP90)) {
            self.bands_total += 1;
            if self.bands.len() < LISTED {
                let soc = |k| v.get(&k).copied().unwrap_or(f64::NAN);
                let name = format!("{}+{}+{} / {}", r.route, r.driver, r.vehicle, r.profile);
                let row = [
                    r.wh_per_km,
                    *p10,
                    *p50,
                    *p90,
                    soc(Insight::SocEndP10),
                    soc(Insight::SocEndP50),
                    soc(Insight::SocEndP90),
                    soc(Insight::ModelMembersN),
                    soc(Insight::WhPerKmModelSd),
                    soc(Insight::WhPerKmMean),
                    soc(Insight::RouteErrorRelSd),
                    soc(Insight::RouteErrorPrior),
                ];
                self.bands.push((name, row));
            }
        }
        if let Some(t) = v.get(&Insight::TemperatureC) {
            let e = self.climate.entry((format!("{} / {}", r.vehicle, r.profile), t.round() as i64)).or_default();
            e.0 += 1;
            e.1 += r.wh_per_km;
            e.2 += v.get(&Insight::HvacW).copied().unwrap_or(0.0);
        }
    }

    /// The route read so far into its sentences.
    pub fn close_route(&mut self) {
        let Some((route, rows)) = self.route.take() else { return };
        if self.route_notes.len() >= LISTED {
            return;
        }
        let mut notes = Vec::new();
        // Drivers compared on the same vehicle and profile (a profile every
        // driver shares, like the PID's, has nothing to compare).
        let mut groups: Vec<(&str, &str)> = Vec::new();
        for r in &rows {
            let g = (r.1.as_str(), r.0.rsplit(" / ").next().unwrap_or(""));
            if !groups.contains(&g) {
                groups.push(g);
            }
        }
        for (veh, profile) in groups {
            let of: Vec<_> = rows.iter().filter(|r| r.1 == veh && r.0.rsplit(" / ").next() == Some(profile)).collect();
            let Some(best) = of.iter().min_by(|a, b| a.3.total_cmp(&b.3)) else { continue };
            for r in of.iter().filter(|r| r.0 != best.0 && (r.3 - best.3).abs() > 1e-9) {
                notes.push(compare(veh, best, r));
            }
        }
        if !notes.is_empty() {
            self.route_notes.push((route, notes));
        }
    }

    pub fn is_empty(&self) -> bool {
        self.causes.is_empty() && self.bands.is_empty() && self.climate.is_empty()
    }

    pub fn html(&self) -> String {
        let mut s = String::new();
        if !self.causes.is_empty() {
            s.push_str("<h2>Where the energy goes, by cause (Wh/km)</h2><p>Each part is the energy of a counterfactual the engine computed without that cause (docs/energy-model.md, \"Attribution by cause\"); the parts add up to the total. Negative parts (left of the line) are savings: a calmer style than the PID driver, a descent.</p>");
            s.push_str(&legend());
            s.push_str("<table><tr><th class=\"l\">driver / profile</th><th>km</th><th>total</th>");
            for (_, label, _) in CAUSES {
                let _ = write!(s, "<th>{label}</th>");
            }
            s.push_str("<th class=\"l\">parts</th></tr>");
            let hi = self.causes.iter().map(|(_, c)| c.wh.values().map(|x| x.abs()).sum::<f64>() / c.km.max(1e-9)).fold(1e-9, f64::max);
            for (k, c) in &self.causes {
                let per = |x: f64| x / c.km.max(1e-9);
                let total: f64 = c.wh.values().sum();
                let _ = write!(s, "<tr><td class=\"l\">{}</td><td>{:.1}</td><td>{:.1}</td>", esc(k), c.km, per(total));
                for (key, _, _) in CAUSES {
                    let _ = write!(s, "<td>{:.1}</td>", per(c.wh.get(key).copied().unwrap_or(0.0)));
                }
                let _ = write!(s, "<td class=\"l\">{}</td></tr>", bar_svg(&c.wh, c.km, hi));
            }
            s.push_str("</table>");
        }
        if !self.route_notes.is_empty() {
            s.push_str("<h2>Routes: who uses more, and why</h2><ul>");
            for (route, notes) in &self.route_notes {
                for n in notes {
                    let _ = write!(s, "<li><b>{}</b>: {}</li>", esc(route), esc(n));
                }
            }
            s.push_str("</ul>");
        }
        if !self.bands.is_empty() {
            let _ = write!(s, "<h2>Uncertainty (P10 / P50 / P90 and mean over the draws)</h2><table><tr><th class=\"l\">item / profile</th><th>Wh/km</th><th>P10</th><th>P50</th><th>P90</th><th>mean</th><th class=\"l\">band</th><th>SOC at arrival P10</th><th>P50</th><th>P90</th><th>model s.d. (members)</th><th>route error</th></tr>");
            let (lo, hi) =
                self.bands.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (_, x)| (a.min(x[1]).min(x[0]), b.max(x[3]).max(x[0])));
            for (k, x) in &self.bands {
                let _ = write!(
                    s,
                    "<tr><td class=\"l\">{}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td class=\"l\">{}</td><td>{:.1} %</td><td>{:.1} %</td><td>{:.1} %</td><td>{}</td><td>{}</td></tr>",
                    esc(k), x[0], x[1], x[2], x[3], x[9], band_svg(x, lo, hi), 100.0 * x[4], 100.0 * x[5], 100.0 * x[6], model_spread(x), route_error(x)
                );
            }
            s.push_str("</table>");
            if self.bands.iter().any(|(_, x)| x[11] == 1.0) {
                s.push_str(PRIOR_NOTE_HTML);
            }
            if self.bands_total > self.bands.len() {
                let _ = write!(
                    s,
                    "<p>First {} of {} items; all of them are in <code>aggregates.parquet</code>.</p>",
                    self.bands.len(),
                    self.bands_total
                );
            }
        }
        if !self.climate.is_empty() {
            s.push_str("<h2>Climate</h2><table><tr><th class=\"l\">vehicle / profile</th><th>ambient °C</th><th>items</th><th>heating/cooling W</th><th>Wh/km mean</th></tr>");
            for ((k, t), (n, wpk, hvac)) in &self.climate {
                let n = *n as f64;
                let _ = write!(
                    s,
                    "<tr><td class=\"l\">{}</td><td>{t}</td><td>{n}</td><td>{:.0}</td><td>{:.1}</td></tr>",
                    esc(k),
                    hvac / n,
                    wpk / n
                );
            }
            s.push_str("</table>");
        }
        s
    }

    pub fn markdown(&self) -> String {
        let mut s = String::new();
        if !self.causes.is_empty() {
            s.push_str("\n## Where the energy goes, by cause (Wh/km)\n\n| driver / profile | km | total |");
            for (_, label, _) in CAUSES {
                let _ = write!(s, " {label} |");
            }
            let _ = write!(s, "\n|---|---|---|{}\n", "---|".repeat(CAUSES.len()));
            for (k, c) in &self.causes {
                let per = |x: f64| x / c.km.max(1e-9);
                let _ = write!(s, "| {k} | {:.1} | {:.1} |", c.km, per(c.wh.values().sum()));
                for (key, _, _) in CAUSES {
                    let _ = write!(s, " {:.1} |", per(c.wh.get(key).copied().unwrap_or(0.0)));
                }
                s.push('\n');
            }
        }
        if !self.route_notes.is_empty() {
            s.push_str("\n## Routes: who uses more, and why\n\n");
            for (route, notes) in &self.route_notes {
                for n in notes {
                    let _ = writeln!(s, "- **{route}**: {n}");
                }
            }
        }
        if !self.bands.is_empty() {
            s.push_str("\n## Uncertainty (P10 / P50 / P90 and mean over the draws)\n\n| item / profile | Wh/km | P10 | P50 | P90 | mean | SOC at arrival P10 | P50 | P90 | model s.d. (members) | route error |\n|---|---|---|---|---|---|---|---|---|---|---|\n");
            for (k, x) in &self.bands {
                let _ = writeln!(
                    s,
                    "| {k} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} % | {:.1} % | {:.1} % | {} | {} |",
                    x[0],
                    x[1],
                    x[2],
                    x[3],
                    x[9],
                    100.0 * x[4],
                    100.0 * x[5],
                    100.0 * x[6],
                    model_spread(x),
                    route_error(x)
                );
            }
            if self.bands.iter().any(|(_, x)| x[11] == 1.0) {
                s.push_str(PRIOR_NOTE_MD);
            }
        }
        if !self.climate.is_empty() {
            s.push_str(
                "\n## Climate\n\n| vehicle / profile | ambient °C | items | heating/cooling W | Wh/km mean |\n|---|---|---|---|---|\n",
            );
            for ((k, t), (n, wpk, hvac)) in &self.climate {
                let n = *n as f64;
                let _ = writeln!(s, "| {k} | {t} | {n} | {:.0} | {:.1} |", hvac / n, wpk / n);
            }
        }
        s
    }
}

/// "driver B / predicted uses 18.2 % more than calm / predicted (leaf);
/// 2/3 of the difference at the 14 signals, …".
fn compare(
    vehicle: &str,
    best: &(String, String, f64, f64, BTreeMap<Insight, f64>),
    r: &(String, String, f64, f64, BTreeMap<Insight, f64>),
) -> String {
    let pct = 100.0 * (r.3 - best.3) / best.3.abs().max(1e-9);
    let total = |m: &BTreeMap<Insight, f64>| CAUSES.iter().map(|(k, _, _)| m.get(k).copied().unwrap_or(0.0)).sum::<f64>();
    let diff = total(&r.4) - total(&best.4);
    let mut parts: Vec<(f64, &str, Insight)> = CAUSES
        .iter()
        .map(|(k, label, _)| (r.4.get(k).copied().unwrap_or(0.0) - best.4.get(k).copied().unwrap_or(0.0), *label, *k))
        .filter(|p| p.0 > 0.0)
        .collect();
    parts.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut s = format!("{} uses {pct:.1} % more than {} ({vehicle})", r.0, best.0);
    if diff > 1e-9 {
        let named: Vec<String> = parts
            .iter()
            .take(2)
            .map(|(d, label, k)| {
                let at = match k {
                    Insight::CauseStopSignalWh => {
                        r.4.get(&Insight::SignalsN).map(|n| format!("stops at the {n:.0} signals")).unwrap_or_else(|| label.to_string())
                    }
                    _ => label.to_string(),
                };
                format!("{} of it from {at}", share(d / diff))
            })
            .collect();
        if !named.is_empty() {
            let _ = write!(s, "; {}", named.join(", "));
        }
    }
    s
}

/// A share as a reader says it: "2/3", "1/2", "a quarter", else a percentage.
fn share(x: f64) -> String {
    for (f, name) in
        [(1.0, "all"), (3.0 / 4.0, "3/4"), (2.0 / 3.0, "2/3"), (1.0 / 2.0, "half"), (1.0 / 3.0, "1/3"), (1.0 / 4.0, "a quarter")]
    {
        if (x - f).abs() < 0.03 {
            return name.to_string();
        }
    }
    format!("{:.0} %", 100.0 * x)
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

fn legend() -> String {
    let mut s = String::from("<p>");
    for (_, label, colour) in CAUSES {
        let _ =
            write!(s, "<span style=\"display:inline-block;width:10px;height:10px;background:{colour};margin:0 4px 0 12px\"></span>{label}");
    }
    s.push_str("</p>");
    s
}

/// The parts as a stacked bar: positive to the right of a zero line placed
/// so that the largest negative sum fits, negative to its left.
fn bar_svg(wh: &BTreeMap<Insight, f64>, km: f64, hi: f64) -> String {
    let (w, h, zero) = (360.0, 14.0, 60.0);
    let scale = (w - zero - 4.0) / hi;
    let mut s = format!(r##"<svg class="parts" width="{w}" height="{h}" viewBox="0 0 {w} {h}">"##);
    let (mut right, mut left) = (zero, zero);
    for (k, _, colour) in CAUSES {
        let x = wh.get(k).copied().unwrap_or(0.0) / km.max(1e-9) * scale;
        if x >= 0.0 {
            let _ = write!(s, r##"<rect x="{right:.1}" y="1" width="{x:.1}" height="12" fill="{colour}"/>"##);
            right += x;
        } else {
            left += x;
            let _ = write!(s, r##"<rect x="{:.1}" y="1" width="{:.1}" height="12" fill="{colour}"/>"##, left.max(0.0), -x);
        }
    }
    let _ = write!(s, r##"<line x1="{zero}" y1="0" x2="{zero}" y2="{h}" stroke="#000"/></svg>"##);
    s
}

/// P10–P90 as a bar, P50 as a tick, the point estimate as a dot.
fn band_svg(x: &[f64; 12], lo: f64, hi: f64) -> String {
    let (w, h) = (200.0, 14.0);
    let at = |v: f64| 4.0 + (w - 8.0) * (v - lo) / (hi - lo).max(1e-9);
    format!(
        r##"<svg class="band" width="{w}" height="{h}" viewBox="0 0 {w} {h}"><rect x="{:.1}" y="3" width="{:.1}" height="8" fill="#aec7e8"/><line x1="{2:.1}" y1="1" x2="{2:.1}" y2="13" stroke="#1f77b4" stroke-width="2"/><circle cx="{3:.1}" cy="7" r="3" fill="#d62728"/></svg>"##,
        at(x[1]),
        (at(x[3]) - at(x[1])).max(1.0),
        at(x[2]),
        at(x[0])
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row<'a>(driver: &'a str, wpk: f64, v: &'a BTreeMap<Insight, f64>) -> InsightRow<'a> {
        InsightRow { route: "r1", driver, vehicle: "leaf", profile: "predicted", distance_km: 2.0, wh_per_km: wpk, values: v }
    }

    #[test]
    fn the_route_note_names_the_cause_of_the_difference() {
        let mut a = BTreeMap::new();
        a.insert(Insight::CauseBaseWh, 200.0);
        a.insert(Insight::CauseStopSignalWh, 50.0);
        a.insert(Insight::CauseStyleWh, 10.0);
        let mut b = a.clone();
        b.insert(Insight::CauseStopSignalWh, 90.0);
        b.insert(Insight::CauseStyleWh, 30.0);
        b.insert(Insight::SignalsN, 14.0);
        let mut m = Insights::default();
        m.add(&row("calm", 130.0, &a));
        m.add(&row("brisk", 160.0, &b));
        m.close_route();
        let note = &m.route_notes[0].1[0];
        assert!(note.starts_with("brisk / predicted uses 23.1 % more than calm / predicted (leaf)"), "{note}");
        assert!(note.contains("2/3 of it from stops at the 14 signals") && note.contains("1/3 of it from style"), "{note}");
        let html = m.html();
        assert!(html.contains("Where the energy goes") && html.contains("<svg class=\"parts\""), "{html}");
        assert!(m.markdown().contains("| calm / predicted | 2.0 | 130.0 |"), "{}", m.markdown());
    }
}
