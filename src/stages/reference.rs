//! Reference velocity (paper module 3): the rule hierarchy per metre.
//!
//! Reads  `grid.speed_limit_kph, edge_speed_kph` (km/h), `grid.curvature`
//!        (0–15), `grid.traffic_signal, stop_sign, yield_sign, intersection`
//!        (bool), `grid.heading_change_deg` (deg).
//! Writes `grid.v_ref_mps` (m/s), `grid.limit_type` (1, 2, 3) and
//!        `grid.v_track_mps` (m/s): the type 1/2 speed the vehicle tracks
//!        between stops (v_ref without the type-3 zeros).
//!
//! Rules, highest priority first:
//! 1. a traffic signal, stop or yield sign → 0 (type 3);
//! 2. an intersection (the metre of a node joining edges, i.e. edge position
//!    1 of one edge and 0 of the next) whose heading change exceeds
//!    `turn_angle_deg` → 0 (type 3);
//! 3. curvature above `curvature_threshold` → the average edge speed, never
//!    above the limit (type 2);
//! 4. otherwise the posted limit (type 1).

use polars::prelude::*;
use serde::Deserialize;

use super::features::GRID;
use super::{ColumnSpec, DType, StageError};
use crate::frames::ItemData;
use crate::yaml::NodePath;

pub const KPH: f64 = 1.0 / 3.6;

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReferenceParams {
    /// Heading change at an intersection above which the vehicle stops, deg.
    pub turn_angle_deg: f64,
    /// Valhalla curvature score (0–15) above which the edge speed applies.
    /// Calibrated on the Helsinki network (docs/reference-and-pid.md, "Curvature threshold").
    pub curvature_threshold: f64,
}

impl Default for ReferenceParams {
    fn default() -> Self {
        ReferenceParams { turn_angle_deg: 60.0, curvature_threshold: 11.0 }
    }
}

/// Per-metre inputs.
pub struct RefInput<'a> {
    pub speed_limit_kph: &'a [f64],
    pub edge_speed_kph: &'a [f64],
    pub curvature: &'a [f64],
    pub stop_point: &'a [bool],
    pub intersection: &'a [bool],
    pub heading_change_deg: &'a [f64],
}

/// (v_ref_mps, limit_type, v_track_mps)
pub fn reference(p: &ReferenceParams, x: &RefInput<'_>) -> (Vec<f64>, Vec<i64>, Vec<f64>) {
    let n = x.speed_limit_kph.len();
    let (mut v_ref, mut ty, mut track) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
    for i in 0..n {
        let limit = x.speed_limit_kph[i].max(0.0) * KPH;
        let (v12, t12) = if x.curvature[i] > p.curvature_threshold { (x.edge_speed_kph[i].max(0.0) * KPH, 2) } else { (limit, 1) };
        let v12 = if limit > 0.0 { v12.min(limit) } else { v12 };
        let stop = x.stop_point[i] || (x.intersection[i] && x.heading_change_deg[i].abs() > p.turn_angle_deg);
        track.push(v12);
        if stop {
            v_ref.push(0.0);
            ty.push(3);
        } else {
            v_ref.push(v12);
            ty.push(t12);
        }
    }
    (v_ref, ty, track)
}

impl super::Stage for ReferenceParams {
    fn scope(&self) -> super::Scope {
        super::Scope::Route
    }

    fn check(&self) -> Vec<(NodePath, String)> {
        let r = NodePath::root();
        let mut e = Vec::new();
        if !(self.turn_angle_deg.is_finite() && (0.0..=180.0).contains(&self.turn_angle_deg)) {
            e.push((r.key("turn_angle_deg"), format!("expected 0–180°, found {}", self.turn_angle_deg)));
        }
        if !(self.curvature_threshold.is_finite() && (0.0..=15.0).contains(&self.curvature_threshold)) {
            e.push((r.key("curvature_threshold"), format!("expected 0–15, found {}", self.curvature_threshold)));
        }
        e
    }

    fn reads(&self) -> Vec<ColumnSpec> {
        vec![
            ColumnSpec::f64(GRID, "speed_limit_kph", "km/h"),
            ColumnSpec::f64(GRID, "edge_speed_kph", "km/h"),
            ColumnSpec::f64(GRID, "curvature", "0-15"),
            ColumnSpec::new(GRID, "traffic_signal", DType::Bool, "-"),
            ColumnSpec::new(GRID, "stop_sign", DType::Bool, "-"),
            ColumnSpec::new(GRID, "yield_sign", DType::Bool, "-"),
            ColumnSpec::new(GRID, "intersection", DType::Bool, "-"),
            ColumnSpec::f64(GRID, "heading_change_deg", "deg"),
        ]
    }

    fn writes(&self) -> Vec<ColumnSpec> {
        vec![
            ColumnSpec::f64(GRID, "v_ref_mps", "m/s"),
            ColumnSpec::new(GRID, "limit_type", DType::I64, "1-3"),
            ColumnSpec::f64(GRID, "v_track_mps", "m/s"),
        ]
    }

    fn run(&self, _: &super::StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
        run(self, item)
    }
}

pub fn run(p: &ReferenceParams, item: &mut ItemData) -> Result<(), StageError> {
    let b = |c: &str| item.bools(GRID, c);
    let (sig, stop, yld, inter) = (b("traffic_signal")?, b("stop_sign")?, b("yield_sign")?, b("intersection")?);
    let stop_point: Vec<bool> = (0..sig.len()).map(|i| sig[i] || stop[i] || yld[i]).collect();
    let (lim, es, cu, hc) = (
        item.f64s(GRID, "speed_limit_kph")?,
        item.f64s(GRID, "edge_speed_kph")?,
        item.f64s(GRID, "curvature")?,
        item.f64s(GRID, "heading_change_deg")?,
    );
    let x = RefInput {
        speed_limit_kph: &lim,
        edge_speed_kph: &es,
        curvature: &cu,
        stop_point: &stop_point,
        intersection: &inter,
        heading_change_deg: &hc,
    };
    let (v, t, tr) = reference(p, &x);
    item.set_columns(
        GRID,
        vec![Column::new("v_ref_mps".into(), v), Column::new("limit_type".into(), t), Column::new("v_track_mps".into(), tr)],
    )?;
    Ok(())
}
