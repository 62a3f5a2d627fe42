//! Driver stage (paper module 5, inference): each driver's model run on the
//! PID profile and the road features, batched across routes.
//!
//! Reads  `grid.distance_m` (m), `grid.v_pid_mps` (m/s), `grid.a_pid_mps2`
//!        (m/s²) — the past vehicle states — and the road features a model
//!        may ask for ([`ROAD_FEATURES`], each in its grid unit).
//! Writes frame `predicted`, one row per metre: `predicted.v_stitched_mps`
//!        (window predictions before filtering), `predicted.v_pred_mps` and
//!        `predicted.speed_mps` (filtered, m/s, with the drawn stops),
//!        `predicted.v_pass_mps` (m/s: the same before the stops were drawn,
//!        what an uncertainty stage draws its drives on),
//!        `predicted.v_pass_ref_mps` (m/s: that at the reference cutoff
//!        `REFERENCE_CUTOFF_PER_M` whatever the stage's, which the stop
//!        probabilities are read off), `predicted.a_pred_mps2`
//!        (v·dv/ds, m/s²), `predicted.time_s` (s, from Δs/v̄ plus the
//!        standing time), `predicted.standing_s` (s standing at each metre:
//!        0 unless the driver's stops are drawn), `predicted.grade` (rise/run),
//!        `predicted.distance_grid_m` (m), `predicted.beyond_training`
//!        (bool: the metre's prediction depends on a speed input beyond the
//!        model's training data, `driver::domain`; with `beyond_training:
//!        pid` it is the PID's speed there). Unless `stops: model` it also reads
//!        `grid.lat`, `grid.lon` (deg), which seed the draws. With
//!        `reference_driver: D` it also writes frame `reference_driver`
//!        (driver D's `predicted` columns on the same route), and with
//!        `ensemble: true` frame `ensemble`
//!        ([`crate::frames::ENSEMBLE`]: `member`, `distance_m` (m),
//!        `speed_mps`, `speed_ref_mps` (m/s, at the reference cutoff)), every member model's profile of the route
//!        before any stop is drawn (member 0: `predicted.v_pass_mps`).
//!
//! Unlike the other stages it runs on many routes at once (the engine calls
//! [`run_batched`] between the route stages and the per-vehicle stages), so
//! the windows of short routes share model calls.

use polars::prelude::*;
use serde::Deserialize;

use super::features::GRID;
use super::{ColumnSpec, DType, StageError};
use crate::driver::batch::{accel_and_time, predict_routes, BatchStats, Prediction, Rollout, Seams, REFERENCE_CUTOFF_PER_M};
use crate::driver::contract::{Contract, Source, DIST_NEXT_STOP_CAP_M, ROAD_CLASSES, ROAD_FEATURES};
use crate::driver::domain;
use crate::driver::stops::StopBehaviour;
use crate::driver::windows::{dist_next_stop, dist_prev_stop, RouteInputs};
use crate::driver::{DriverModel, Runtime};
use crate::frames::{ItemData, ENSEMBLE};
use crate::yaml::NodePath;

pub const PREDICTED: &str = "predicted";
/// With `reference_driver:`, that driver's `predicted` frame in every
/// driver's item on the same route (a profile for an eco-delta).
pub const REFERENCE_DRIVER: &str = "reference_driver";

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DriverParams {
    /// Cutoff of the first-order Butterworth low-pass, cycles per metre
    /// (Nyquist: 0.5 /m on the 1 m grid).
    pub cutoff_per_m: f64,
    /// Windows per model call.
    pub batch_size: usize,
    /// The engine: `auto` (native kernels for the paper's architecture
    /// family, ONNX Runtime otherwise), `native` or `ort`.
    pub runtime: Runtime,
    /// Speed below which a metre counts as crossed at this speed in the time base, m/s.
    pub v_floor_mps: f64,
    /// Around a predicted standstill the filtered speed is capped by the
    /// stitched one within this many metres (0: filter only); see
    /// `driver::batch::keep_standstills`.
    pub standstill_radius_m: usize,
    /// Past vehicle states of each window: `pid` (the PID profile's, as in
    /// training), `autoregressive` (the model's own prediction) or `auto`
    /// (the one the model's `bev_batch.rollout` names, chosen on its
    /// validation trips with the paper's seams, `first`; `pid` without it).
    pub rollout: Rollout,
    /// How consecutive windows join: `overlap` (the default: each metre the
    /// triangle-weighted mean of every window that predicts it), `first`
    /// (each window's first `stride` predictions, the paper's) or
    /// `crossfade` (a linear crossfade of two windows over each seam). Not
    /// the paper's by default: with `first` the 10 m seams are steps that
    /// the low-pass filter alone smooths, so the energy follows its cutoff
    /// (reports/driver_eval.md, "Smoothing constant").
    pub seams: Seams,
    /// At traffic signals: `auto` (the default: `drawn` for a model holding
    /// `bev_batch.stops`, `model` for one without), `model` (what the model predicts, the paper's: it
    /// passes nearly all signals) or `drawn` (stop or pass per signal,
    /// drawn with the driver's stop share from the model's
    /// `bev_batch.stops`, braking and pulling away as the driver does, the
    /// driver's standing time in the time base).
    pub stops: StopsMode,
    /// Also run each driver's `ensemble:` models (restarts of its training)
    /// and write their profiles as frame `ensemble`, for the uncertainty
    /// stage's model spread. Costs one more inference per member.
    pub ensemble: bool,
    /// One of the pipeline's drivers whose profile every driver's item on a
    /// route also carries, as frame `reference_driver` (the columns of
    /// `predicted`): "the same route driven by the calm driver", for an
    /// `eco` stage with `reference: reference_driver`.
    pub reference_driver: Option<String>,
    /// Where a route's speed limits (or edge, reference, tracked speeds)
    /// are beyond the model's training data (see `domain_z`): `pid`
    /// (that stretch is driven by the PID profile scaled by the driver's
    /// `bev_batch.cruise_ratio`, accelerating and braking no harder than
    /// the driver does, `bev_batch.hard_accel`, its corners turned over the
    /// driver's braking onset and its stops kept, crossfaded in and out
    /// over 50 m: `driver::domain::fallback_target`) or `model`
    /// (the model's prediction, extrapolated). Either
    /// way the metres are marked in `predicted.beyond_training` and their
    /// share is the aggregates' `driver_beyond_training_share`.
    pub beyond_training: BeyondTraining,
    /// Threshold of `beyond_training`: unset, above the model's training
    /// range (`bev_batch.training_max`, + 5 %), or 4 s.d. above its
    /// training mean for a model without one; set, this many training s.d.
    /// above the mean for every model.
    pub domain_z: Option<f64>,
}

/// What the driver stage does beyond a model's training data (see
/// [`DriverParams::beyond_training`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BeyondTraining {
    #[default]
    Pid,
    Model,
}

/// What the driver stage does at traffic signals (see [`DriverParams::stops`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopsMode {
    #[default]
    Auto,
    Model,
    Drawn,
}

impl StopsMode {
    /// Whether a model draws its driver's stops: `has_stops`, whether it
    /// holds `bev_batch.stops` (`drawn` without them is refused when the
    /// models load, `resources::load_models`).
    pub fn draws(self, has_stops: bool) -> bool {
        match self {
            StopsMode::Model => false,
            StopsMode::Drawn => true,
            StopsMode::Auto => has_stops,
        }
    }
}

impl Default for DriverParams {
    fn default() -> Self {
        DriverParams {
            cutoff_per_m: 0.1,
            batch_size: 512,
            runtime: Runtime::Auto,
            v_floor_mps: 0.1,
            standstill_radius_m: 15,
            rollout: Rollout::Pid,
            seams: Seams::Overlap,
            stops: StopsMode::Auto,
            ensemble: false,
            reference_driver: None,
            beyond_training: BeyondTraining::Pid,
            domain_z: None,
        }
    }
}

impl super::Stage for DriverParams {
    fn scope(&self) -> super::Scope {
        super::Scope::RouteDriverBatch
    }

    fn check(&self) -> Vec<(NodePath, String)> {
        let r = NodePath::root();
        let mut e = Vec::new();
        if !(self.cutoff_per_m > 0.0 && self.cutoff_per_m < 0.5) {
            e.push((r.key("cutoff_per_m"), format!("expected 0 < cutoff < 0.5 cycles/m (Nyquist), found {}", self.cutoff_per_m)));
        }
        if !(1..=65_536).contains(&self.batch_size) {
            e.push((r.key("batch_size"), format!("expected 1–65536 windows, found {}", self.batch_size)));
        }
        if !(self.v_floor_mps > 0.0 && self.v_floor_mps <= 5.0) {
            e.push((r.key("v_floor_mps"), format!("expected 0 < v_floor ≤ 5 m/s, found {}", self.v_floor_mps)));
        }
        if let Some(z) = self.domain_z.filter(|z| !(*z >= 1.0 && *z <= 50.0)) {
            e.push((r.key("domain_z"), format!("expected 1–50 training s.d., found {z}")));
        }
        if self.standstill_radius_m > 200 {
            e.push((r.key("standstill_radius_m"), format!("expected 0–200 m, found {}", self.standstill_radius_m)));
        }
        e
    }

    fn reads(&self) -> Vec<ColumnSpec> {
        let mut r = vec![
            ColumnSpec::f64(GRID, "distance_m", "m"),
            ColumnSpec::f64(GRID, "v_pid_mps", "m/s"),
            ColumnSpec::f64(GRID, "a_pid_mps2", "m/s²"),
        ];
        for &(name, src, _, unit) in ROAD_FEATURES {
            match src {
                Source::F64 if name == "grade" => {}
                Source::F64 => r.push(ColumnSpec::f64(GRID, name, unit)),
                Source::Bool => r.push(ColumnSpec::new(GRID, name, DType::Bool, unit)),
                Source::I64 => r.push(ColumnSpec::new(GRID, name, DType::I64, unit)),
                Source::RoadClass => r.push(ColumnSpec::new(GRID, name, DType::Str, "-")),
                Source::DistNextStop | Source::DistPrevStop | Source::SignalStop => {}
            }
        }
        r.push(ColumnSpec::f64(GRID, "grade", "rise/run"));
        if self.stops != StopsMode::Model {
            // The route's first point seeds the draws.
            r.push(ColumnSpec::f64(GRID, "lat", "deg"));
            r.push(ColumnSpec::f64(GRID, "lon", "deg"));
        }
        r
    }

    fn writes(&self) -> Vec<ColumnSpec> {
        let profile = |p: &'static str| {
            [
                ColumnSpec::f64(p, "distance_grid_m", "m"),
                ColumnSpec::f64(p, "v_stitched_mps", "m/s"),
                ColumnSpec::f64(p, "v_pred_mps", "m/s"),
                ColumnSpec::f64(p, "v_pass_mps", "m/s"),
                ColumnSpec::f64(p, "v_pass_ref_mps", "m/s"),
                ColumnSpec::f64(p, "a_pred_mps2", "m/s²"),
                ColumnSpec::f64(p, "time_s", "s"),
                ColumnSpec::f64(p, "standing_s", "s"),
                ColumnSpec::f64(p, "speed_mps", "m/s"),
                ColumnSpec::f64(p, "grade", "rise/run"),
                ColumnSpec::new(p, "beyond_training", DType::Bool, "-"),
            ]
        };
        profile(PREDICTED)
            .into_iter()
            .chain(self.reference_driver.is_some().then(|| profile(REFERENCE_DRIVER)).into_iter().flatten())
            .chain(
                self.ensemble
                    .then(|| {
                        [
                            ColumnSpec::new(ENSEMBLE, "member", DType::I64, "-"),
                            ColumnSpec::f64(ENSEMBLE, "distance_m", "m"),
                            ColumnSpec::f64(ENSEMBLE, "speed_mps", "m/s"),
                            ColumnSpec::f64(ENSEMBLE, "speed_ref_mps", "m/s"),
                        ]
                    })
                    .into_iter()
                    .flatten(),
            )
            .collect()
    }

    /// Scope `RouteDriverBatch`: the runner calls it batched across routes
    /// ([`run_batched`]); here only its output is checked for.
    fn run(&self, _: &super::StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
        item.frame(PREDICTED).map(|_| ()).map_err(StageError::from)
    }
}

/// One route's model inputs in the model's feature order; non-finite values
/// are an error naming the column and metre. `signal_stop` is the route's
/// `signal_stop` column for a model that reads it (per metre: 1 near a
/// signal the driver stops at, `driver::stops::stop_input`), which is not
/// on the grid: the recorded trace's stops in training, the drawn ones at
/// inference ([`signal_stop`]).
pub fn route_inputs(item: &ItemData, c: &Contract, signal_stop: Option<Vec<f64>>) -> Result<RouteInputs, StageError> {
    let mut signal_stop = signal_stop;
    let finite = |name: &str, v: Vec<f64>| -> Result<Vec<f64>, StageError> {
        match v.iter().position(|x| !x.is_finite()) {
            Some(i) => Err(StageError::Invalid(format!("`{GRID}.{name}` is {} at metre {i}", v[i]))),
            None => Ok(v),
        }
    };
    let v_mps = finite("v_pid_mps", item.f64s(GRID, "v_pid_mps")?)?;
    let a_mps2 = finite("a_pid_mps2", item.f64s(GRID, "a_pid_mps2")?)?;
    // Distances and limit types, read once, when a stop-distance feature needs them.
    let needs_stops = c
        .road_features
        .iter()
        .any(|f| matches!(crate::driver::contract::road_feature(f), Some((Source::DistNextStop | Source::DistPrevStop, _))));
    let (dist, limit) =
        if needs_stops { (item.f64s(GRID, "distance_m")?, item.i64s(GRID, "limit_type")?) } else { (Vec::new(), Vec::new()) };
    let mut road = Vec::with_capacity(c.n_road());
    for f in &c.road_features {
        let (src, _) =
            crate::driver::contract::road_feature(f).ok_or_else(|| StageError::Invalid(format!("unknown road feature `{f}`")))?;
        let col = match src {
            Source::F64 => finite(f, item.f64s(GRID, f)?)?,
            Source::Bool => item.bools(GRID, f)?.into_iter().map(|b| b as u8 as f64).collect(),
            Source::I64 => item.i64s(GRID, f)?.into_iter().map(|x| x as f64).collect(),
            Source::DistNextStop => dist_next_stop(&dist, &limit, DIST_NEXT_STOP_CAP_M),
            Source::DistPrevStop => dist_prev_stop(&dist, &limit, DIST_NEXT_STOP_CAP_M),
            Source::RoadClass => road_class_ranks(&item.strs(GRID, f)?)?,
            Source::SignalStop => match signal_stop.take() {
                Some(x) if x.len() == v_mps.len() => x,
                Some(x) => return Err(StageError::Invalid(format!("`signal_stop` has {} metres, the route {}", x.len(), v_mps.len()))),
                None => {
                    return Err(StageError::Invalid(
                        "the model reads `signal_stop` (whether the driver stops at each signal), which this caller does not give".into(),
                    ))
                }
            },
        };
        road.push(col);
    }
    Ok(RouteInputs { v_mps, a_mps2, road })
}

/// Each metre's road class as its rank in [`ROAD_CLASSES`].
fn road_class_ranks(classes: &[String]) -> Result<Vec<f64>, StageError> {
    classes
        .iter()
        .enumerate()
        .map(|(i, c)| match ROAD_CLASSES.iter().position(|k| k == c) {
            Some(r) => Ok(r as f64),
            None => {
                Err(StageError::Invalid(format!("`{GRID}.road_class` is `{c}` at metre {i}; expected one of {}", ROAD_CLASSES.join(", "))))
            }
        })
        .collect()
}

/// The `predicted` frame of one route and driver. With `stops: drawn`, the
/// driver's stops are drawn at the route's signals first (seeded by the
/// route, [`signal_draws`]), and the standing time goes into `time_s`.
/// `pass`: the model's prediction with a pass at every signal where it
/// differs from `pred` (a model reading `signal_stop` whose input the draws
/// set); `None`, `pred` before the stops are drawn.
pub fn apply(
    p: &DriverParams,
    item: &mut ItemData,
    mut pred: Prediction,
    model: &DriverModel,
    pass: Option<Prediction>,
) -> Result<(), StageError> {
    let d = item.f64s(GRID, "distance_m")?;
    let grade = item.f64s(GRID, "grade")?;
    let (v_pass, v_pass_ref) = match pass {
        Some(x) => (x.v_pred_mps, x.v_ref_mps),
        None => (pred.v_pred_mps.clone(), pred.v_ref_mps.clone()),
    };
    let standing = standing(p, item, &mut pred.v_pred_mps, &v_pass_ref, model)?;
    let (a, t) = time_with_standing(&d, &pred.v_pred_mps, &standing, p.v_floor_mps);
    let n = d.len();
    let df = DataFrame::new(
        n,
        vec![
            Column::new("distance_grid_m".into(), d),
            Column::new("v_stitched_mps".into(), pred.v_stitched_mps),
            Column::new("v_pred_mps".into(), pred.v_pred_mps.clone()),
            Column::new("v_pass_mps".into(), v_pass),
            Column::new("v_pass_ref_mps".into(), v_pass_ref),
            Column::new("a_pred_mps2".into(), a),
            Column::new("time_s".into(), t),
            Column::new("standing_s".into(), standing),
            Column::new("speed_mps".into(), pred.v_pred_mps),
            Column::new("grade".into(), grade),
            Column::new("beyond_training".into(), if pred.beyond_training.len() == n { pred.beyond_training } else { vec![false; n] }),
        ],
    )
    .map_err(|e| StageError::Invalid(format!("building `{PREDICTED}`: {e}")))?;
    item.frames.insert(PREDICTED.to_string(), df);
    Ok(())
}

/// Seconds standing at each metre of profile `v`: none, unless the stage
/// draws `model`'s driver's stops (`stops: drawn`, or `auto` with a
/// model that holds them), which it first draws into `v` (their
/// probabilities read off `v_ref`, the pass profile at the reference cutoff).
fn standing(p: &DriverParams, item: &ItemData, v: &mut [f64], v_ref: &[f64], model: &DriverModel) -> Result<Vec<f64>, StageError> {
    if !p.stops.draws(model.contract.stops.is_some()) {
        return Ok(vec![0.0; v.len()]);
    }
    let b = model.contract.stops.as_ref().ok_or_else(|| {
        StageError::Invalid(format!(
            "driver model `{}` has no `bev_batch.stops` (learn it with `bev-batch stops`)",
            model.contract.driver_id
        ))
    })?;
    // A model reading `signal_stop` predicted for the stops its input was
    // drawn with ([`signal_stop`], at the driver's share): the same draws.
    let by_dip = (!model.contract.reads_signal_stop()).then_some(v_ref);
    draw_stops(item, v, b, by_dip)
}

/// The `signal_stop` input of a model that reads it (`None` for one that
/// does not): 1 near each signal where the driver's seeded draw is a stop —
/// the draws [`draw_stops`] makes, so the model predicts the stop or pass
/// that the profile then has — when the stage draws stops; with `stops:
/// model` (or no learned share) 0, a pass at every signal (the input is
/// 0 or 1 in training; `v_pass_mps`, what an uncertainty stage draws its
/// drives on, is then a second prediction with 0, [`run_batched`]).
pub fn signal_stop(p: &DriverParams, model: &DriverModel, item: &ItemData) -> Result<Option<Vec<f64>>, StageError> {
    use crate::driver::stops;
    if !model.contract.reads_signal_stop() {
        return Ok(None);
    }
    let n = item.f64s(GRID, "distance_m")?.len();
    Ok(Some(match model.contract.stops.as_ref() {
        Some(b) if p.stops.draws(true) => {
            let (signals, seed) = signal_draws(item, n)?;
            stops::stop_input(n, &stops::drawn_stops(&signals, n, b, seed), 1.0)
        }
        _ => vec![0.0; n],
    }))
}

/// The route's traffic signals and the seed of the draws at them, shared by
/// the drawn stops and the `signal_stop` input so both see the same draws.
/// From the route's grid only (its length `n` and first point), not the
/// driver: each signal gets one uniform number per route and a driver stops
/// where it falls below their share, so every driver on a route meets the
/// same lights red and a driver who stops more often stops at those and
/// more. Two drivers' Wh/km then differ by how they drive, not by which
/// lights each happened to catch.
fn signal_draws(item: &ItemData, n: usize) -> Result<(Vec<usize>, u64), StageError> {
    let signals = crate::driver::stops::signal_metres(&item.bools(GRID, "traffic_signal")?);
    let first = (item.f64s(GRID, "lat")?.first().copied().unwrap_or(0.0), item.f64s(GRID, "lon")?.first().copied().unwrap_or(0.0));
    Ok((signals, crate::driver::stops::seed("signals", n, first)))
}

/// Draw `b`'s stops at the route's traffic signals on its profile `v` (the
/// draws seeded by the route's grid, [`signal_draws`]); with `by_dip`, the
/// pass profile at the reference cutoff (`Prediction::v_ref_mps`), each
/// signal's probability follows its slowdown there
/// (`stops::signal_shares`), else it is the driver's share at every one.
/// Returns the standing time per metre, s.
pub fn draw_stops(item: &ItemData, v: &mut [f64], b: &StopBehaviour, by_dip: Option<&[f64]>) -> Result<Vec<f64>, StageError> {
    use crate::driver::stops;
    let (signals, seed) = signal_draws(item, v.len())?;
    let shares = match by_dip {
        Some(v_ref) => stops::signal_shares(v_ref, &signals, b),
        None => vec![b.stop_share; signals.len()],
    };
    Ok(stops::apply_shares(v, &signals, &shares, b, seed).0)
}

/// Acceleration and time base of a per-metre profile (as [`accel_and_time`])
/// with `standing` seconds added at each metre.
pub fn time_with_standing(distance_m: &[f64], v: &[f64], standing: &[f64], v_floor_mps: f64) -> (Vec<f64>, Vec<f64>) {
    let (a, mut t) = accel_and_time(distance_m, v, v_floor_mps);
    let mut waited = 0.0;
    for (t, w) in t.iter_mut().zip(standing) {
        waited += w;
        *t += waited;
    }
    (a, t)
}

/// [`run_batched`] with the driver's ensemble `members` run too (when the
/// stage has `ensemble: true`): each route's data also gets frame
/// `ensemble`, the primary model's profile as member 0 and each member's
/// after it. A member failing on a route fails the route.
pub fn run_batched_ensemble(
    p: &DriverParams,
    model: &DriverModel,
    members: &[&DriverModel],
    routes: &[&ItemData],
) -> (Vec<Result<ItemData, String>>, BatchStats) {
    let (mut out, mut stats) = run_batched(p, model, routes);
    if !p.ensemble {
        return (out, stats);
    }
    // A member's profile only (no copy of the route's data, no frame).
    let mut profiles: Vec<Vec<Result<Prediction, String>>> = Vec::with_capacity(members.len());
    for (k, m) in members.iter().enumerate() {
        // Before any stop is drawn, as member 0 (`v_pass_mps`): the
        // uncertainty stage draws its drives on each member.
        let (preds, s) = predict(&DriverParams { stops: StopsMode::Model, ..p.clone() }, m, routes);
        stats.add(&s);
        profiles.push(
            preds.into_iter().map(|v| v.map_err(|e: String| format!("ensemble member {} ({}): {e}", k + 1, m.path.display()))).collect(),
        );
    }
    for (k, slot) in out.iter_mut().enumerate() {
        let Ok(item) = slot else { continue };
        let member_v: Result<Vec<Prediction>, String> = profiles.iter().map(|p| p[k].clone()).collect();
        let frame = member_v.and_then(|mv| ensemble_frame(item, &mv).map_err(|e| e.to_string()));
        match frame {
            Ok(df) => {
                item.frames.insert(ENSEMBLE.to_string(), df);
            }
            Err(e) => *slot = Err(e),
        }
    }
    (out, stats)
}

/// Give `item` the reference driver's profile on the same route (its
/// `predicted` frame) as frame [`REFERENCE_DRIVER`].
pub fn with_reference(item: &mut ItemData, reference: &DataFrame) -> Result<(), StageError> {
    let own = item.frame(PREDICTED)?.height();
    if reference.height() != own {
        return Err(StageError::Invalid(format!("the reference driver's profile has {} metres, this driver's {own}", reference.height())));
    }
    item.frames.insert(REFERENCE_DRIVER.to_string(), reference.clone());
    Ok(())
}

/// Frame `ensemble` of a route: its `predicted.v_pass_mps` and
/// `v_pass_ref_mps` (before the stops were drawn) as member 0, then
/// `members`' predictions (each per metre of the grid, no stop drawn), as
/// `speed_mps` and `speed_ref_mps` (at the reference cutoff, which the
/// stop probabilities are read off).
pub fn ensemble_frame(item: &ItemData, members: &[Prediction]) -> Result<DataFrame, StageError> {
    let d = item.f64s(GRID, "distance_m")?;
    let primary = (item.f64s(PREDICTED, "v_pass_mps")?, item.f64s(PREDICTED, "v_pass_ref_mps")?);
    let n = d.len();
    let (mut member, mut dist, mut speed, mut speed_ref) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let all = std::iter::once((&primary.0, &primary.1)).chain(members.iter().map(|m| (&m.v_pred_mps, &m.v_ref_mps)));
    for (k, (v, v_ref)) in all.enumerate() {
        if v.len() != n || v_ref.len() != n {
            return Err(StageError::Invalid(format!("ensemble member {k} has {} metres, the grid {n}", v.len())));
        }
        member.extend(std::iter::repeat_n(k as i64, n));
        dist.extend_from_slice(&d);
        speed.extend_from_slice(v);
        speed_ref.extend_from_slice(v_ref);
    }
    DataFrame::new(
        member.len(),
        vec![
            Column::new("member".into(), member),
            Column::new("distance_m".into(), dist),
            Column::new("speed_mps".into(), speed),
            Column::new("speed_ref_mps".into(), speed_ref),
        ],
    )
    .map_err(|e| StageError::Invalid(format!("building `{ENSEMBLE}`: {e}")))
}

/// Run one driver's model on a set of routes' route-stage data: returns, per
/// route, that data with the `predicted` frame added (or the route's error).
pub fn run_batched(p: &DriverParams, model: &DriverModel, routes: &[&ItemData]) -> (Vec<Result<ItemData, String>>, BatchStats) {
    let (preds, mut stats) = predict(p, model, routes);
    // A model reading `signal_stop` predicts for the drawn stops: its pass
    // profile (`v_pass_mps`, what an uncertainty stage draws its drives on)
    // is a second prediction with a pass at every signal.
    let mut passes: Vec<Option<Result<Prediction, String>>> =
        if model.contract.reads_signal_stop() && p.stops.draws(model.contract.stops.is_some()) {
            let (pass, s) = predict(&DriverParams { stops: StopsMode::Model, ..p.clone() }, model, routes);
            stats.add(&s);
            pass.into_iter().map(Some).collect()
        } else {
            routes.iter().map(|_| None).collect()
        };
    let out = routes
        .iter()
        .zip(preds)
        .zip(passes.iter_mut())
        .map(|((r, pred), pass)| {
            let pred = pred?;
            let pass = pass.take().transpose()?;
            let mut item = (*r).clone();
            apply(p, &mut item, pred, model, pass).map_err(|e| e.to_string())?;
            Ok(item)
        })
        .collect();
    (out, stats)
}

/// The model's filtered prediction of each route, batched (the stage's
/// settings), with the metres beyond the model's training marked and, with
/// `beyond_training: pid`, driven by the PID profile.
fn predict(p: &DriverParams, model: &DriverModel, routes: &[&ItemData]) -> (Vec<Result<Prediction, String>>, BatchStats) {
    let inputs: Vec<Result<RouteInputs, String>> = routes
        .iter()
        .map(|r| signal_stop(p, model, r).and_then(|stop| route_inputs(r, &model.contract, stop)).map_err(|e| e.to_string()))
        .collect();
    let (mut preds, stats) = predict_routes(model, &inputs, p.batch_size, p.cutoff_per_m, p.standstill_radius_m, p.rollout, p.seams);
    // One warning per call, not per route: a study of 10 000 motorway routes
    // should say it once per chunk, with the worst case.
    let (mut routes_beyond, mut metres_beyond, mut metres) = (0usize, 0usize, 0usize);
    let mut worst: Option<domain::Excess> = None;
    let ratio = model.contract.cruise_ratio.unwrap_or(1.0);
    let (accel, onset) = domain::fallback_limits(&model.contract);
    for (pred, inp) in preds.iter_mut().zip(&inputs) {
        let (Ok(pred), Ok(inp)) = (pred, inp) else { continue };
        let b = domain::beyond_training(inp, &model.contract, p.domain_z, p.seams.kept_m(&model.contract));
        if let Some(w) = &b.worst {
            routes_beyond += 1;
            metres += inp.len();
            metres_beyond += b.metres.iter().filter(|&&m| m).count();
            if worst.as_ref().is_none_or(|x| w.sd_above() > x.sd_above()) {
                worst = Some(w.clone());
            }
            if p.beyond_training == BeyondTraining::Pid {
                let target = domain::fallback_target(&inp.v_mps, ratio, accel, onset, p.cutoff_per_m, p.standstill_radius_m);
                domain::fall_back(&mut pred.v_pred_mps, &target, &b.metres);
                // At the reference cutoff the two profiles are one
                // (`predict_routes`): the same fallback, not made again.
                if p.cutoff_per_m == REFERENCE_CUTOFF_PER_M {
                    pred.v_ref_mps.clone_from(&pred.v_pred_mps);
                } else if onset.is_some() {
                    // Turned over the onset, the target is smoothed in time,
                    // not at a cutoff: the same for both.
                    domain::fall_back(&mut pred.v_ref_mps, &target, &b.metres);
                } else {
                    let reference = domain::fallback_target(&inp.v_mps, ratio, accel, None, REFERENCE_CUTOFF_PER_M, p.standstill_radius_m);
                    domain::fall_back(&mut pred.v_ref_mps, &reference, &b.metres);
                }
            }
        }
        pred.beyond_training = b.metres;
    }
    if let Some(w) = worst {
        tracing::warn!(
            "driver `{}`: {routes_beyond} of {} routes leave the model's training data ({:.0} % of their metres; {} up to {:.1}, {}); {}",
            model.contract.driver_id,
            routes.len(),
            100.0 * metres_beyond as f64 / metres.max(1) as f64,
            w.feature,
            w.max,
            w.trained(),
            match (p.beyond_training, model.contract.cruise_ratio) {
                (BeyondTraining::Pid, Some(r)) => format!(
                    "the PID profile × the driver's cruise ratio {r:.3}{} drives those stretches (beyond_training: pid)",
                    match (accel, onset) {
                        (Some((a, d)), onset) => format!(
                            ", accelerating ≤ {a:.2} and braking ≤ {d:.2} m/s² as the driver does ({}){},",
                            if model.contract.hard_accel.is_some() { "their 95th percentiles" } else { "at stops" },
                            onset.map_or(String::new(), |t| format!(", its corners turned over their {t:.1} s braking onset"))
                        ),
                        (None, _) => String::new(),
                    }
                ),
                (BeyondTraining::Pid, None) =>
                    "the PID profile drives those stretches (beyond_training: pid; the model has no bev_batch.cruise_ratio)".to_string(),
                (BeyondTraining::Model, _) => "the model's extrapolation is kept (beyond_training: model)".to_string(),
            }
        );
    }
    (preds, stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn road_classes_are_ranked_and_an_unknown_one_is_named() {
        let c = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(road_class_ranks(&c(&["motorway", "residential", "service_other"])).unwrap(), vec![0.0, 6.0, 7.0]);
        let e = road_class_ranks(&c(&["primary", "cycleway"])).unwrap_err().to_string();
        assert!(e.contains("`cycleway` at metre 1") && e.contains("motorway"), "{e}");
    }
}
