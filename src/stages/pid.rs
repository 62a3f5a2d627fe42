//! PID vehicle dynamics (paper module 4) on the reference velocity.
//!
//! Reads  `grid.v_track_mps` (m/s), `grid.limit_type` (type 3 = stop),
//!        `grid.grade` (rise/run), all on the 1 m grid.
//! Writes on the 1 m grid `grid.time_s` (s), `grid.v_pid_mps` (m/s),
//!        `grid.a_pid_mps2` (m/s²), `grid.jerk_pid_mps3` (m/s³); and the
//!        time-series view as frame `pid`, sampled every `sample_dt_s`:
//!        `pid.time_s, pid.speed_mps, pid.accel_sim_mps2, pid.distance_sim_m,
//!        pid.grade` — the speed profile the energy stage evaluates.
//!
//! The required-distance table of the stage's parameters comes from the
//! context (built once per run, before any route).

use std::sync::Arc;

use crate::yaml::ConfigError;
use crate::yaml::YamlDoc;
use polars::prelude::*;

use super::features::GRID;
use super::{ColumnSpec, DType, StageContext, StageError};
use crate::dynamics::command::{simulate_with, Ends, RouteInput};
use crate::dynamics::lut::RequiredDistance;
use crate::dynamics::PidParams;
use crate::frames::ItemData;
use crate::yaml::NodePath;

pub const PID_FRAME: &str = "pid";

/// `pid` stage keys: those of [`PidParams`] plus `sample_dt_s`. Parsed in two
/// parts (not with `serde(flatten)`, which loses the path of a bad value).
#[derive(Clone, Debug, PartialEq)]
pub struct PidStageParams {
    pub pid: PidParams,
    /// Step of the time-series view, s.
    pub sample_dt_s: f64,
}

impl PidStageParams {
    /// Parsed in two parts (see the type).
    pub fn parse(doc: &YamlDoc, params: serde_norway::Value, at: &NodePath) -> Result<Self, ConfigError> {
        let mut m = params.as_mapping().cloned().unwrap_or_default();
        let sample_dt_s = match m.remove("sample_dt_s") {
            None => Self::default().sample_dt_s,
            Some(v) => doc.deserialize::<f64>(&v, &at.key("sample_dt_s"))?,
        };
        let pid: PidParams = doc.deserialize(&serde_norway::Value::Mapping(m), at)?;
        Ok(PidStageParams { pid, sample_dt_s })
    }
}

impl Default for PidStageParams {
    fn default() -> Self {
        PidStageParams { pid: PidParams::default(), sample_dt_s: 0.1 }
    }
}

/// A table for `p`, built now (seconds): for tests and benchmarks. A run
/// builds its tables once, before any route (`resources::Resources`).
pub fn lut_for(p: &PidParams) -> Arc<RequiredDistance> {
    Arc::new(RequiredDistance::build(p))
}

impl super::Stage for PidStageParams {
    fn scope(&self) -> super::Scope {
        super::Scope::Route
    }

    fn check(&self) -> Vec<(NodePath, String)> {
        let mut e: Vec<(NodePath, String)> = self.pid.check().into_iter().map(|(k, m)| (NodePath::root().key(k), m)).collect();
        if !(self.sample_dt_s.is_finite() && self.sample_dt_s >= self.pid.h_s && self.sample_dt_s <= 10.0) {
            e.push((NodePath::root().key("sample_dt_s"), format!("expected h_s ≤ sample_dt_s ≤ 10 s, found {}", self.sample_dt_s)));
        }
        e
    }

    fn reads(&self) -> Vec<ColumnSpec> {
        vec![
            ColumnSpec::f64(GRID, "v_track_mps", "m/s"),
            ColumnSpec::new(GRID, "limit_type", DType::I64, "1-3"),
            ColumnSpec::f64(GRID, "grade", "rise/run"),
        ]
    }

    fn writes(&self) -> Vec<ColumnSpec> {
        vec![
            ColumnSpec::f64(GRID, "time_s", "s"),
            ColumnSpec::f64(GRID, "v_pid_mps", "m/s"),
            ColumnSpec::f64(GRID, "a_pid_mps2", "m/s²"),
            ColumnSpec::f64(GRID, "jerk_pid_mps3", "m/s³"),
            ColumnSpec::f64(PID_FRAME, "time_s", "s"),
            ColumnSpec::f64(PID_FRAME, "speed_mps", "m/s"),
            ColumnSpec::f64(PID_FRAME, "accel_sim_mps2", "m/s²"),
            ColumnSpec::f64(PID_FRAME, "distance_sim_m", "m"),
            ColumnSpec::f64(PID_FRAME, "grade", "rise/run"),
        ]
    }

    fn run(&self, ctx: &super::StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
        run(self, ctx, item)
    }
}

/// The per-metre `grade` at position `s` (m), linear between metres, held at the ends.
pub fn grade_at(grade: &[f64], s: f64) -> f64 {
    if grade.is_empty() {
        return 0.0;
    }
    let i = (s.floor().max(0.0) as usize).min(grade.len() - 1);
    let f = (s - i as f64).clamp(0.0, 1.0);
    let j = (i + 1).min(grade.len() - 1);
    grade[i] + f * (grade[j] - grade[i])
}

pub fn run(p: &PidStageParams, ctx: &StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
    run_with(p, ctx, item, Ends::AT_REST)
}

/// The stage on a route with these [`Ends`]: `ingest` reruns it on a
/// recorded piece that starts or ends moving, so the PID profile (and the
/// models' past states, which are the PID's) start and end as the driver did.
pub fn run_with(p: &PidStageParams, ctx: &StageContext<'_>, item: &mut ItemData, ends: Ends) -> Result<(), StageError> {
    let track = item.f64s(GRID, "v_track_mps")?;
    let ty = item.i64s(GRID, "limit_type")?;
    let grade = item.f64s(GRID, "grade")?;
    let stop: Vec<bool> = ty.iter().map(|&t| t == 3).collect();
    let lut = ctx.pid_tables.get(&RequiredDistance::key(&p.pid)).ok_or_else(|| {
        StageError::Invalid("internal error (please report): no required-distance table was built for this stage's parameters".into())
    })?;
    let r = simulate_with(&p.pid, lut, &RouteInput { v_track_mps: &track, stop: &stop }, ends, p.sample_dt_s)
        .map_err(|m| StageError::Invalid(format!("PID: {m}")))?;
    item.set_columns(
        GRID,
        vec![
            Column::new("time_s".into(), r.time_s),
            Column::new("v_pid_mps".into(), r.v_mps),
            Column::new("a_pid_mps2".into(), r.a_mps2),
            Column::new("jerk_pid_mps3".into(), r.jerk_mps3),
        ],
    )?;
    let n = r.series.len();
    let g_at = |s: f64| grade_at(&grade, s);
    let df = DataFrame::new(
        n,
        vec![
            Column::new("time_s".into(), r.series.iter().map(|x| x[0]).collect::<Vec<_>>()),
            Column::new("speed_mps".into(), r.series.iter().map(|x| x[2]).collect::<Vec<_>>()),
            Column::new("accel_sim_mps2".into(), r.series.iter().map(|x| x[3]).collect::<Vec<_>>()),
            Column::new("distance_sim_m".into(), r.series.iter().map(|x| x[1]).collect::<Vec<_>>()),
            Column::new("grade".into(), r.series.iter().map(|x| g_at(x[1])).collect::<Vec<_>>()),
        ],
    )
    .map_err(|e| StageError::Invalid(e.to_string()))?;
    item.frames.insert(PID_FRAME.into(), df);
    Ok(())
}
