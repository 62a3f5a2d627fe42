//! Eco-delta: how much more (or less) energy a profile used than a reference
//! profile on the same route and vehicle, and where along the route.
//!
//! Reads  `P.distance_m` (m), `P.energy_wh` (Wh, cumulative) of the profile
//!        `P` (default `predicted`, the driver's) and of the reference `R`
//!        (default `pid`, the PID profile), and both profiles' energy
//!        summaries (the `energy` stages upstream).
//! Writes frame `eco`, one row per `segment_m` of the route: `from_m`,
//!        `to_m` (m), `energy_wh`, `reference_wh`, `delta_wh` (Wh used on the
//!        segment by P, by R, and P − R); and on P's summary (its aggregates
//!        row) `eco_delta_wh_per_km` (P − R), `eco_delta_pct` (of R's Wh/km)
//!        and the segment of largest excess, `eco_top_from_m`,
//!        `eco_top_to_m`, `eco_top_delta_wh`.
//!
//! Each segment's energy is the cumulative battery energy at its ends,
//! interpolated linearly in distance, so the segments' deltas add up to the
//! total delta (regeneration counts where it happens).

use polars::prelude::*;
use serde::Deserialize;

use super::{ColumnSpec, Scope, StageContext, StageError};
use crate::frames::ItemData;
use crate::yaml::NodePath;

pub const ECO: &str = "eco";

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EcoParams {
    /// The profile judged (a frame with `distance_m` and `energy_wh`).
    pub profile: String,
    /// The reference it is judged against.
    pub reference: String,
    /// Length of the segments the route is cut into, m.
    pub segment_m: f64,
}

impl Default for EcoParams {
    fn default() -> Self {
        EcoParams { profile: "predicted".into(), reference: "pid".into(), segment_m: 100.0 }
    }
}

impl super::Stage for EcoParams {
    fn scope(&self) -> Scope {
        Scope::Item
    }

    fn check(&self) -> Vec<(NodePath, String)> {
        let r = NodePath::root();
        let mut e = Vec::new();
        if !(self.segment_m.is_finite() && (1.0..=100_000.0).contains(&self.segment_m)) {
            e.push((r.key("segment_m"), format!("expected 1–100000 m, found {}", self.segment_m)));
        }
        if self.profile == self.reference {
            e.push((r.key("reference"), format!("the reference must be another profile than `{}`", self.profile)));
        }
        e
    }

    fn reads(&self) -> Vec<ColumnSpec> {
        [&self.profile, &self.reference]
            .into_iter()
            .flat_map(|p| [ColumnSpec::f64(p, "distance_m", "m"), ColumnSpec::f64(p, "energy_wh", "Wh")])
            .collect()
    }

    fn writes(&self) -> Vec<ColumnSpec> {
        ["from_m", "to_m"]
            .into_iter()
            .map(|n| ColumnSpec::f64(ECO, n, "m"))
            .chain(["energy_wh", "reference_wh", "delta_wh"].into_iter().map(|n| ColumnSpec::f64(ECO, n, "Wh")))
            .collect()
    }

    fn run(&self, _: &StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
        run(self, item)
    }
}

/// Cumulative `e` at distance `x` along the non-decreasing `d` (held at the ends).
fn at(d: &[f64], e: &[f64], x: f64) -> f64 {
    let i = d.partition_point(|&v| v <= x);
    match i {
        0 => e[0],
        i if i >= d.len() => e[d.len() - 1],
        i => {
            let (d0, d1) = (d[i - 1], d[i]);
            let f = if d1 > d0 { (x - d0) / (d1 - d0) } else { 0.0 };
            e[i - 1] + f * (e[i] - e[i - 1])
        }
    }
}

/// Segment bounds `[from, to)` every `seg` m up to `len` (the last one shorter).
fn segments(len: f64, seg: f64) -> Vec<(f64, f64)> {
    let n = (len / seg).ceil().max(1.0) as usize;
    (0..n).map(|k| (k as f64 * seg, ((k + 1) as f64 * seg).min(len))).collect()
}

pub fn run(p: &EcoParams, item: &mut ItemData) -> Result<(), StageError> {
    let (d, e) = (item.f64s(&p.profile, "distance_m")?, item.f64s(&p.profile, "energy_wh")?);
    let (dr, er) = (item.f64s(&p.reference, "distance_m")?, item.f64s(&p.reference, "energy_wh")?);
    if d.is_empty() || dr.is_empty() || d.len() != e.len() || dr.len() != er.len() {
        return Err(StageError::Invalid(format!(
            "the profiles `{}` and `{}` need distance_m and energy_wh of equal, non-zero length",
            p.profile, p.reference
        )));
    }
    let (len, len_r) = (d[d.len() - 1], dr[dr.len() - 1]);
    // Both profiles drive the same route; their odometers differ by the
    // integration only (a few metres in a kilometre).
    let len = len.max(len_r);
    let segs = segments(len, p.segment_m);
    // The cumulative energy at each segment boundary, once; a segment's use
    // is the difference of its two ends.
    let used = |d: &[f64], e: &[f64]| -> Vec<f64> {
        let ends: Vec<f64> = std::iter::once(0.0).chain(segs.iter().map(|s| s.1)).map(|x| at(d, e, x)).collect();
        ends.windows(2).map(|w| w[1] - w[0]).collect()
    };
    let (mine, theirs) = (used(&d, &e), used(&dr, &er));
    let delta: Vec<f64> = mine.iter().zip(&theirs).map(|(a, b)| a - b).collect();
    let top = (0..segs.len()).max_by(|&a, &b| delta[a].total_cmp(&delta[b]));
    let summary = |name: &str| {
        item.summaries.get(name).and_then(|s| s.wh_per_km).ok_or_else(|| {
            StageError::Invalid(format!("no Wh/km of profile `{name}`: the eco stage needs an energy stage for it upstream"))
        })
    };
    let (wpk, wpk_r) = (summary(&p.profile)?, summary(&p.reference)?);
    let df = DataFrame::new(
        segs.len(),
        vec![
            Column::new("from_m".into(), segs.iter().map(|s| s.0).collect::<Vec<f64>>()),
            Column::new("to_m".into(), segs.iter().map(|s| s.1).collect::<Vec<f64>>()),
            Column::new("energy_wh".into(), mine),
            Column::new("reference_wh".into(), theirs),
            Column::new("delta_wh".into(), delta.clone()),
        ],
    )
    .map_err(|e| StageError::Invalid(e.to_string()))?;
    item.frames.insert(ECO.into(), df);
    let s = item.summaries.get_mut(&p.profile).expect("checked above");
    s.eco_delta_wh_per_km = Some(wpk - wpk_r);
    s.eco_delta_pct = (wpk_r.abs() > 1e-12).then(|| 100.0 * (wpk - wpk_r) / wpk_r);
    if let Some(k) = top {
        (s.eco_top_from_m, s.eco_top_to_m, s.eco_top_delta_wh) = (Some(segs[k].0), Some(segs[k].1), Some(delta[k]));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::EnergySummary;

    fn profile(item: &mut ItemData, name: &str, d: Vec<f64>, e: Vec<f64>, wh_per_km: f64) {
        let n = d.len();
        item.frames
            .insert(name.into(), DataFrame::new(n, vec![Column::new("distance_m".into(), d), Column::new("energy_wh".into(), e)]).unwrap());
        item.summaries.insert(name.into(), EnergySummary { wh_per_km: Some(wh_per_km), ..Default::default() });
    }

    #[test]
    fn segment_deltas_add_up_and_the_worst_segment_is_named() {
        let mut item = ItemData::default();
        // Reference: 0.1 Wh/m over 1 km. Profile: the same, plus 5 Wh spent
        // between 300 and 400 m, sampled on another distance grid.
        let dr: Vec<f64> = (0..=100).map(|i| i as f64 * 10.0).collect();
        let er: Vec<f64> = dr.iter().map(|x| 0.1 * x).collect();
        let d: Vec<f64> = (0..=40).map(|i| i as f64 * 25.0).collect();
        let e: Vec<f64> = d.iter().map(|&x| 0.1 * x + 5.0 * ((x - 300.0) / 100.0).clamp(0.0, 1.0)).collect();
        profile(&mut item, "pid", dr, er, 100.0);
        profile(&mut item, "predicted", d, e, 105.0);
        run(&EcoParams::default(), &mut item).unwrap();
        let delta = item.f64s(ECO, "delta_wh").unwrap();
        assert_eq!(delta.len(), 10);
        assert!((delta.iter().sum::<f64>() - 5.0).abs() < 1e-9, "{delta:?}");
        let s = &item.summaries["predicted"];
        assert_eq!((s.eco_top_from_m, s.eco_top_to_m), (Some(300.0), Some(400.0)));
        assert!((s.eco_top_delta_wh.unwrap() - 5.0).abs() < 1e-9);
        assert!((s.eco_delta_wh_per_km.unwrap() - 5.0).abs() < 1e-12 && (s.eco_delta_pct.unwrap() - 5.0).abs() < 1e-12);
        assert_eq!(item.summaries["pid"].eco_delta_pct, None);
    }

    #[test]
    fn without_the_reference_energy_it_says_what_is_missing() {
        let mut item = ItemData::default();
        profile(&mut item, "predicted", vec![0.0, 10.0], vec![0.0, 1.0], 100.0);
        let e = run(&EcoParams::default(), &mut item).unwrap_err().to_string();
        assert!(e.contains("pid"), "{e}");
    }
}
