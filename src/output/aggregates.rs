//! `aggregates.parquet`: one row per work item and speed profile.
//!
//! Columns: `route_id, driver_id, vehicle_id, profile` (str; `profile` null for
//! a failed item), `distance_km, duration_s, energy_wh, wh_per_km, regen_wh,
//! aero_wh, rolling_wh, grade_wh, inertia_wh, aux_wh` (f64),
//! `soc_start, soc_end, soc_min` (f64, 0–1), `soc_hit_min, soc_hit_max` (bool),
//! `eco_delta_wh_per_km, eco_delta_pct, eco_top_from_m, eco_top_to_m,
//! eco_top_delta_wh` (f64, null unless an `eco` stage judged the profile),
//! `status` (`ok` | `failed`), `error` (str, null when ok), then one f64
//! column per [`Insight`] (`temperature_c`, `cause_*_wh`, `wh_per_km_p10`, …;
//! null unless a stage set it).

use polars::prelude::*;

use crate::frames::{EnergySummary, Insight};

/// One row of the aggregates table.
#[derive(Clone, Debug, PartialEq)]
pub struct AggregateRow {
    pub route_id: String,
    pub driver_id: String,
    pub vehicle_id: String,
    pub profile: Option<String>,
    pub summary: Option<EnergySummary>,
    pub error: Option<String>,
}

/// Build the table; rows keep the order given (the plan's item order).
pub fn to_frame(rows: &[AggregateRow]) -> PolarsResult<DataFrame> {
    let s = |f: fn(&AggregateRow) -> Option<String>| -> Vec<Option<String>> { rows.iter().map(f).collect() };
    let num = |f: fn(&EnergySummary) -> f64| -> Vec<Option<f64>> { rows.iter().map(|r| r.summary.as_ref().map(f)).collect() };
    let flag = |f: fn(&EnergySummary) -> bool| -> Vec<Option<bool>> { rows.iter().map(|r| r.summary.as_ref().map(f)).collect() };
    let opt = |f: fn(&EnergySummary) -> Option<f64>| -> Vec<Option<f64>> { rows.iter().map(|r| r.summary.as_ref().and_then(f)).collect() };
    let mut columns = vec![
        Column::new("route_id".into(), s(|r| Some(r.route_id.clone()))),
        Column::new("driver_id".into(), s(|r| Some(r.driver_id.clone()))),
        Column::new("vehicle_id".into(), s(|r| Some(r.vehicle_id.clone()))),
        Column::new("profile".into(), s(|r| r.profile.clone())),
        Column::new("distance_km".into(), num(|x| x.distance_km)),
        Column::new("duration_s".into(), num(|x| x.duration_s)),
        Column::new("energy_wh".into(), num(|x| x.energy_wh)),
        Column::new("wh_per_km".into(), rows.iter().map(|r| r.summary.as_ref().and_then(|x| x.wh_per_km)).collect::<Vec<_>>()),
        Column::new("regen_wh".into(), num(|x| x.regen_wh)),
        Column::new("aero_wh".into(), num(|x| x.aero_wh)),
        Column::new("rolling_wh".into(), num(|x| x.rolling_wh)),
        Column::new("grade_wh".into(), num(|x| x.grade_wh)),
        Column::new("inertia_wh".into(), num(|x| x.inertia_wh)),
        Column::new("aux_wh".into(), num(|x| x.aux_wh)),
        Column::new("soc_start".into(), num(|x| x.soc_start)),
        Column::new("soc_end".into(), num(|x| x.soc_end)),
        Column::new("soc_min".into(), num(|x| x.soc_min)),
        Column::new("soc_hit_min".into(), flag(|x| x.soc_hit_min)),
        Column::new("soc_hit_max".into(), flag(|x| x.soc_hit_max)),
        Column::new("eco_delta_wh_per_km".into(), opt(|x| x.eco_delta_wh_per_km)),
        Column::new("eco_delta_pct".into(), opt(|x| x.eco_delta_pct)),
        Column::new("eco_top_from_m".into(), opt(|x| x.eco_top_from_m)),
        Column::new("eco_top_to_m".into(), opt(|x| x.eco_top_to_m)),
        Column::new("eco_top_delta_wh".into(), opt(|x| x.eco_top_delta_wh)),
        Column::new("status".into(), s(|r| Some(if r.error.is_some() { "failed" } else { "ok" }.to_string()))),
        Column::new("error".into(), s(|r| r.error.clone())),
    ];
    for &k in Insight::ALL {
        let v: Vec<Option<f64>> = rows.iter().map(|r| r.summary.as_ref().and_then(|x| x.insights.get(&k).copied())).collect();
        columns.push(Column::new(k.column().into(), v));
    }
    DataFrame::new(rows.len(), columns)
}

/// Read rows back from a table written by [`to_frame`] (journal parts,
/// `bev-batch merge`). Extra columns are ignored; a missing or mistyped one
/// is an error naming it.
pub fn from_frame(df: &DataFrame) -> Result<Vec<AggregateRow>, String> {
    let strs = |n: &str| -> Result<Vec<Option<String>>, String> {
        let c = df.column(n).map_err(|_| format!("no column `{n}`"))?;
        let c = c.str().map_err(|_| format!("column `{n}`: expected strings"))?;
        Ok(c.iter().map(|v| v.map(str::to_string)).collect())
    };
    let nums = |n: &str| -> Result<Vec<Option<f64>>, String> {
        let c = df.column(n).map_err(|_| format!("no column `{n}`"))?;
        Ok(c.f64().map_err(|_| format!("column `{n}`: expected f64"))?.iter().collect())
    };
    let flags = |n: &str| -> Result<Vec<Option<bool>>, String> {
        let c = df.column(n).map_err(|_| format!("no column `{n}`"))?;
        Ok(c.bool().map_err(|_| format!("column `{n}`: expected booleans"))?.iter().collect())
    };
    let (route, driver, vehicle, profile, error) =
        (strs("route_id")?, strs("driver_id")?, strs("vehicle_id")?, strs("profile")?, strs("error")?);
    let f: Vec<Vec<Option<f64>>> = [
        "distance_km",
        "duration_s",
        "energy_wh",
        "wh_per_km",
        "regen_wh",
        "aero_wh",
        "rolling_wh",
        "grade_wh",
        "inertia_wh",
        "aux_wh",
        "soc_start",
        "soc_end",
        "soc_min",
    ]
    .iter()
    .map(|n| nums(n))
    .collect::<Result<_, _>>()?;
    let (hit_min, hit_max) = (flags("soc_hit_min")?, flags("soc_hit_max")?);
    // Absent in tables written before the eco columns existed: nulls.
    let eco: Vec<Vec<Option<f64>>> = ["eco_delta_wh_per_km", "eco_delta_pct", "eco_top_from_m", "eco_top_to_m", "eco_top_delta_wh"]
        .iter()
        .map(|n| if df.column(n).is_ok() { nums(n) } else { Ok(vec![None; df.height()]) })
        .collect::<Result<_, _>>()?;
    let insights: Vec<(Insight, Vec<Option<f64>>)> = Insight::ALL
        .iter()
        .filter(|k| df.column(k.column()).is_ok())
        .map(|&k| nums(k.column()).map(|v| (k, v)))
        .collect::<Result<_, _>>()?;
    let mut rows = Vec::with_capacity(df.height());
    for i in 0..df.height() {
        let id = |v: &[Option<String>], n: &str| v[i].clone().ok_or_else(|| format!("row {i}: `{n}` is null"));
        let summary = match (profile[i].is_some() && error[i].is_none(), f[0][i]) {
            (true, Some(distance_km)) => {
                let g = |k: usize, n: &str| f[k][i].ok_or_else(|| format!("row {i}: `{n}` is null"));
                Some(EnergySummary {
                    distance_km,
                    duration_s: g(1, "duration_s")?,
                    energy_wh: g(2, "energy_wh")?,
                    wh_per_km: f[3][i],
                    regen_wh: g(4, "regen_wh")?,
                    aero_wh: g(5, "aero_wh")?,
                    rolling_wh: g(6, "rolling_wh")?,
                    grade_wh: g(7, "grade_wh")?,
                    inertia_wh: g(8, "inertia_wh")?,
                    aux_wh: g(9, "aux_wh")?,
                    soc_start: g(10, "soc_start")?,
                    soc_end: g(11, "soc_end")?,
                    soc_min: g(12, "soc_min")?,
                    soc_hit_min: hit_min[i].ok_or_else(|| format!("row {i}: `soc_hit_min` is null"))?,
                    soc_hit_max: hit_max[i].ok_or_else(|| format!("row {i}: `soc_hit_max` is null"))?,
                    eco_delta_wh_per_km: eco[0][i],
                    eco_delta_pct: eco[1][i],
                    eco_top_from_m: eco[2][i],
                    eco_top_to_m: eco[3][i],
                    eco_top_delta_wh: eco[4][i],
                    insights: insights.iter().filter_map(|(k, v)| v[i].map(|x| (*k, x))).collect(),
                })
            }
            _ => None,
        };
        rows.push(AggregateRow {
            route_id: id(&route, "route_id")?,
            driver_id: id(&driver, "driver_id")?,
            vehicle_id: id(&vehicle, "vehicle_id")?,
            profile: profile[i].clone(),
            summary,
            error: error[i].clone(),
        });
    }
    Ok(rows)
}
