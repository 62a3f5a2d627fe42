//! Terminal summaries of a run.

use std::collections::BTreeMap;
use std::fmt::Write;

use indexmap::IndexMap;

use crate::output::aggregates::AggregateRow;

/// A Wh/km table per (driver, profile): routes down, vehicles across.
pub fn wh_per_km_table(rows: &[AggregateRow]) -> String {
    let mut vehicles: Vec<&str> = Vec::new();
    let mut groups: IndexMap<(String, String), BTreeMap<(usize, &str), IndexMap<&str, String>>> = IndexMap::new();
    let mut route_order: IndexMap<&str, usize> = IndexMap::new();
    let mut failed = Vec::new();
    for r in rows {
        if !vehicles.contains(&r.vehicle_id.as_str()) {
            vehicles.push(&r.vehicle_id);
        }
        let n = route_order.len();
        let ri = *route_order.entry(r.route_id.as_str()).or_insert(n);
        let cell = match (&r.summary, &r.error) {
            (_, Some(e)) => {
                failed.push(format!("  {} / {} / {}: {e}", r.route_id, r.driver_id, r.vehicle_id));
                "FAILED".to_string()
            }
            (Some(s), None) => match s.wh_per_km {
                Some(x) => format!("{x:.1} ({:.1}%)", 100.0 * s.soc_end),
                None => "-".into(),
            },
            (None, None) => "-".into(),
        };
        let profile = r.profile.clone().unwrap_or_else(|| "-".into());
        let keys: Vec<(String, String)> = if r.error.is_some() {
            // A failed item has no profile; show it in every table of its driver.
            let mut k: Vec<(String, String)> = groups.keys().filter(|(d, _)| *d == r.driver_id).cloned().collect();
            if k.is_empty() {
                k.push((r.driver_id.clone(), profile));
            }
            k
        } else {
            vec![(r.driver_id.clone(), profile)]
        };
        for key in keys {
            groups.entry(key).or_default().entry((ri, r.route_id.as_str())).or_default().insert(&r.vehicle_id, cell.clone());
        }
    }
    let mut s = String::new();
    for ((driver, profile), table) in &groups {
        let _ = writeln!(s, "Wh/km (SOC at arrival) — driver {driver}, profile {profile}");
        let w = 15usize;
        let _ = write!(s, "  {:<16}", "route");
        for v in &vehicles {
            let _ = write!(s, " {:>w$}", truncate(v, w));
        }
        let _ = writeln!(s);
        for ((_, route), cells) in table {
            let _ = write!(s, "  {:<16}", truncate(route, 16));
            for v in &vehicles {
                let _ = write!(s, " {:>w$}", cells.get(v).map(String::as_str).unwrap_or("-"));
            }
            let _ = writeln!(s);
        }
        let _ = writeln!(s);
    }
    if !failed.is_empty() {
        let _ = writeln!(s, "failed items ({}):", failed.len());
        for f in failed {
            let _ = writeln!(s, "{f}");
        }
    }
    s
}

fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        s.chars().take(n - 1).chain(std::iter::once('…')).collect()
    }
}
