//! Training data as the trainer sees it: the ingested per-metre rows of
//! each trip, cut into the *same* windows the driver stage feeds ONNX
//! Runtime at inference (`driver::windows::fill_window`), with the driver's
//! recorded speed as the target.
//!
//! Reads the Parquet files `bev-batch ingest` writes (columns: the grid's,
//! `trip_id`, `driver_id`, `split`, `v_true_mps`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::driver::contract::{road_feature, Contract, Scale, CONTRACT, VEHICLE_FEATURES};
use crate::driver::windows::{fill_window, window_starts, RouteInputs};
use crate::features::GRID;
use crate::frames::ItemData;
use crate::stages::driver::route_inputs;

/// The road features of the models `bev-batch train` makes: the paper's
/// (limits, curvature, grade, heading change, distances to stops, the sign
/// and junction flags, the limit type) and the reference speed the PID
/// tracks (`v_track_mps`), which carries the stop points' braking curves.
pub const TRAIN_ROAD: &[&str] = &[
    "speed_limit_kph",
    "edge_speed_kph",
    "curvature",
    "grade",
    "heading_change_deg",
    "v_track_mps",
    "dist_next_stop_m",
    "dist_prev_stop_m",
    "traffic_signal",
    "stop_sign",
    "yield_sign",
    "intersection",
    "roundabout",
    "limit_type",
];
/// The paper's inputs that [`TRAIN_ROAD`] leaves out: elevation, absolute
/// heading, the edge's road class, the link flag and the start-stop
/// indicator (a signal, stop or yield sign at the metre).
pub const PAPER_EXTRA: &[&str] = &["elevation_m", "heading_deg", "road_class", "link", "start_stop"];

/// Which road features `bev-batch train` gives a new model.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum FeatureSet {
    /// [`TRAIN_ROAD`]: what the shipped models take.
    #[default]
    Base,
    /// [`TRAIN_ROAD`] and [`PAPER_EXTRA`]: the paper's full feature set.
    Paper,
    /// [`TRAIN_ROAD`] and `signal_stop`: whether the driver stops at each
    /// signal, so the model learns a stop and a pass instead of their mean
    /// (at inference the driver stage draws it).
    Stops,
}

impl FeatureSet {
    pub fn names(self) -> Vec<String> {
        let extra: &[&str] = match self {
            FeatureSet::Base => &[],
            FeatureSet::Paper => PAPER_EXTRA,
            FeatureSet::Stops => &["signal_stop"],
        };
        TRAIN_ROAD.iter().chain(extra).map(|s| s.to_string()).collect()
    }
    pub fn label(self) -> &'static str {
        match self {
            FeatureSet::Base => "base",
            FeatureSet::Paper => "paper",
            FeatureSet::Stops => "stops",
        }
    }
}

impl std::str::FromStr for FeatureSet {
    type Err = String;
    fn from_str(s: &str) -> Result<FeatureSet, String> {
        match s {
            "base" => Ok(FeatureSet::Base),
            "paper" => Ok(FeatureSet::Paper),
            "stops" => Ok(FeatureSet::Stops),
            _ => Err(format!("feature set `{s}`; expected base, paper or stops")),
        }
    }
}

pub const PAST_M: usize = 50;
pub const FUTURE_M: usize = 100;
pub const STRIDE_M: usize = 10;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Split {
    Train,
    Validation,
    Test,
}

impl Split {
    pub fn parse(s: &str) -> Option<Split> {
        match s {
            "train" => Some(Split::Train),
            "validation" => Some(Split::Validation),
            "test" => Some(Split::Test),
            _ => None,
        }
    }
}

/// One ingested trip.
#[derive(Clone)]
pub struct Trip {
    pub driver: String,
    pub trip: String,
    pub split: Split,
    /// The route phase's `grid` frame of the trip.
    pub item: ItemData,
    pub v_true_mps: Vec<f64>,
}

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{file}: {message}")]
    File { file: String, message: String },
}

/// Every trip of the given dataset files, in file order.
pub fn load(paths: &[PathBuf]) -> Result<Vec<Trip>, DataError> {
    let mut out = Vec::new();
    for p in paths {
        out.extend(load_one(p)?);
    }
    Ok(out)
}

fn load_one(path: &Path) -> Result<Vec<Trip>, DataError> {
    let file = path.display().to_string();
    let err = |message: String| DataError::File { file: file.clone(), message };
    let df = crate::output::read_parquet(path).map_err(|e| err(format!("not a readable dataset: {e}")))?;
    let text = |c: &str| -> Result<Vec<String>, DataError> {
        let col = df.column(c).map_err(|_| err(format!("missing column `{c}`; expected a dataset written by `bev-batch ingest`")))?;
        Ok(col.str().map_err(|e| err(format!("column `{c}`: {e}")))?.iter().map(|x| x.unwrap_or("").to_string()).collect())
    };
    let trips = text("trip_id")?;
    let drivers = text("driver_id")?;
    let splits = text("split")?;
    if df.column("v_true_mps").is_err() {
        return Err(err("missing column `v_true_mps`; expected a dataset written by `bev-batch ingest`".into()));
    }
    let mut out = Vec::new();
    let mut start = 0usize;
    for end in 1..=trips.len() {
        if end < trips.len() && trips[end] == trips[start] && drivers[end] == drivers[start] {
            continue;
        }
        let split = Split::parse(&splits[start])
            .ok_or_else(|| err(format!("row {start}: split `{}`; expected train, validation or test", splits[start])))?;
        let part = df.slice(start as i64, end - start);
        let mut item = ItemData::default();
        item.frames.insert(GRID.into(), part);
        let v = item.f64s(GRID, "v_true_mps").map_err(|e| err(e.to_string()))?;
        if let Some(i) = v.iter().position(|x| !x.is_finite() || *x < 0.0) {
            return Err(err(format!("row {}: v_true_mps is {}", start + i, v[i])));
        }
        out.push(Trip { driver: drivers[start].clone(), trip: trips[start].clone(), split, item, v_true_mps: v });
        start = end;
    }
    Ok(out)
}

/// A trip's unscaled model inputs (PID states + road features) and its target.
pub struct Prepared {
    pub inputs: RouteInputs,
    pub target: Vec<f64>,
}

/// Inputs of every trip under `contract` (its scales are not used here).
pub fn prepare(trips: &[&Trip], contract: &Contract) -> Result<Vec<Prepared>, DataError> {
    trips
        .iter()
        .map(|t| {
            // A model reading `signal_stop` learns from the trace whether
            // the driver stopped at each signal.
            let stop = contract.reads_signal_stop().then(|| {
                let signals = crate::driver::stops::signal_metres(&t.item.bools(GRID, "traffic_signal").unwrap_or_default());
                let stopped = crate::driver::stops::stopped_in_trace(&t.v_true_mps, &signals);
                crate::driver::stops::stop_input(t.v_true_mps.len(), &stopped, 1.0)
            });
            let inputs = route_inputs(&t.item, contract, stop)
                .map_err(|e| DataError::File { file: format!("trip {} of {}", t.trip, t.driver), message: e.to_string() })?;
            Ok(Prepared { inputs, target: t.v_true_mps.clone() })
        })
        .collect()
}

/// A contract for `road` whose scaler is the training set's statistics:
/// `v_mps` from the recorded speed (the output's unit), `a_mps2` from the
/// PID acceleration, road features from their columns; categorical ones as
/// they are.
pub fn fit_contract(driver_id: &str, road: &[String], train: &[Prepared]) -> Contract {
    let n_past = VEHICLE_FEATURES.len() + road.len();
    let mut acc = vec![(0f64, 0f64, 0usize); n_past];
    let mut add = |k: usize, xs: &[f64]| {
        for &x in xs {
            acc[k].0 += x;
            acc[k].1 += x * x;
            acc[k].2 += 1;
        }
    };
    for p in train {
        add(0, &p.target);
        add(1, &p.inputs.a_mps2);
        for (f, col) in p.inputs.road.iter().enumerate() {
            add(2 + f, col);
        }
    }
    let scale = |(s, s2, n): (f64, f64, usize)| {
        let n = n.max(1) as f64;
        let mean = s / n;
        let std = (s2 / n - mean * mean).max(0.0).sqrt();
        Scale { mean, std: if std > 1e-6 { std } else { 1.0 } }
    };
    let mut past_scales: Vec<Option<Scale>> = vec![Some(scale(acc[0])), Some(scale(acc[1]))];
    for (f, name) in road.iter().enumerate() {
        let categorical = road_feature(name).map(|r| r.1).unwrap_or(false);
        past_scales.push(if categorical { None } else { Some(scale(acc[2 + f])) });
    }
    Contract::unannotated(driver_id, (PAST_M, FUTURE_M, STRIDE_M), road.to_vec(), past_scales)
}

/// The contract's metadata keys (`bev_batch.*`), as the engine reads them.
/// Not its `route_error`: that was measured on the model as it was (a
/// model fine-tuned from it with `train --init` is another model, which
/// holds it as its `route_error_prior`; `bev-batch route-error` measures
/// its own).
pub fn contract_metadata(c: &Contract) -> std::collections::BTreeMap<String, String> {
    let mut scaler: std::collections::BTreeMap<String, [f64; 2]> = Default::default();
    let names = VEHICLE_FEATURES.iter().map(|s| s.to_string()).chain(c.road_features.iter().cloned());
    for (name, s) in names.zip(&c.past_scales) {
        if let Some(s) = s {
            scaler.insert(name, [s.mean, s.std]);
        }
    }
    [
        ("contract", CONTRACT.to_string()),
        ("driver_id", c.driver_id.clone()),
        ("past_m", c.past_m.to_string()),
        ("future_m", c.future_m.to_string()),
        ("stride_m", c.stride_m.to_string()),
        ("vehicle_features", VEHICLE_FEATURES.join(",")),
        ("road_features", c.road_features.join(",")),
        ("scaler", serde_json::to_string(&scaler).unwrap_or_default()),
        ("output", "v_mps".to_string()),
        ("kind", c.kind.clone()),
        ("training", c.training.clone()),
    ]
    .into_iter()
    .chain(c.stops.as_ref().map(|b| ("stops", serde_json::to_string(b).unwrap_or_default())))
    .chain(c.cruise_ratio.map(|r| ("cruise_ratio", format!("{r:.4}"))))
    .chain(c.hard_accel.map(|h| ("hard_accel", serde_json::to_string(&h).unwrap_or_default())))
    .chain(c.rollout.as_ref().map(|r| ("rollout", serde_json::to_string(r).unwrap_or_default())))
    .chain(c.route_error_prior.as_ref().map(|p| ("route_error_prior", serde_json::to_string(p).unwrap_or_default())))
    .chain((!c.training_max.is_empty()).then(|| ("training_max", serde_json::to_string(&c.training_max).unwrap_or_default())))
    .map(|(k, v)| (format!("bev_batch.{k}"), v))
    .collect()
}

/// A trip's recorded time at each metre, from its start. Where the
/// interpolation gives two metres the same time (before the first sample's
/// projection) the metre is crossed at its floored-base pace instead.
pub fn recorded_time(t: &Trip, v_floor_mps: f64) -> Result<Vec<f64>, DataError> {
    let bad = |e: crate::frames::FrameError| DataError::File { file: format!("trip {}", t.trip), message: e.to_string() };
    let recorded = t.item.f64s(GRID, "time_true_s").map_err(bad)?;
    let d = t.item.f64s(GRID, "distance_m").map_err(bad)?;
    let (_, floored) = crate::driver::batch::accel_and_time(&d, &t.v_true_mps, v_floor_mps);
    let mut out = vec![0.0; recorded.len()];
    for m in 1..recorded.len() {
        let dt = recorded[m] - recorded[m - 1];
        out[m] = out[m - 1] + if dt > 1e-6 { dt } else { floored[m] - floored[m - 1] };
    }
    Ok(out)
}

/// The stop behaviour of the drivers of `trips` at signals, learned from
/// those trips (`None` when they pass no signal).
pub fn learn_stops(trips: &[&Trip], v_floor_mps: f64) -> Result<Option<crate::driver::stops::StopBehaviour>, DataError> {
    Ok(stops_of(trips, &recorded_times(trips, v_floor_mps)?))
}

/// [`learn_stops`] and [`smoothness::hard_accel`](super::smoothness::hard_accel)
/// of the same trips, their recorded time computed once for both (what
/// `train` and `bev-batch stops` store beside each other).
#[allow(clippy::type_complexity)]
pub fn learn_stops_and_hard_accel(
    trips: &[&Trip],
    v_floor_mps: f64,
) -> Result<(Option<crate::driver::stops::StopBehaviour>, Option<crate::driver::contract::HardAccel>), DataError> {
    let times = recorded_times(trips, v_floor_mps)?;
    let rec: Vec<(&[f64], &[f64])> = trips.iter().zip(&times).map(|(t, time)| (t.v_true_mps.as_slice(), time.as_slice())).collect();
    Ok((stops_of(trips, &times), super::smoothness::hard_accel(&rec)))
}

/// Each trip's [`recorded_time`].
fn recorded_times(trips: &[&Trip], v_floor_mps: f64) -> Result<Vec<Vec<f64>>, DataError> {
    trips.iter().map(|t| recorded_time(t, v_floor_mps)).collect()
}

/// `stops::learn` over `trips` at their recorded `times`.
fn stops_of(trips: &[&Trip], times: &[Vec<f64>]) -> Option<crate::driver::stops::StopBehaviour> {
    let signals: Vec<Vec<bool>> = trips.iter().map(|t| t.item.bools(GRID, "traffic_signal").unwrap_or_default()).collect();
    let rec: Vec<crate::driver::stops::Recorded> = trips
        .iter()
        .zip(&signals)
        .zip(times)
        .map(|((t, s), time)| crate::driver::stops::Recorded { v_mps: &t.v_true_mps, traffic_signal: s, time_s: time, driver: &t.driver })
        .collect();
    crate::driver::stops::learn(&rec)
}

/// The largest value of each of `features` that is a speed-scale input
/// (`driver::domain::SPEED_SCALE_FEATURES`) over the metres of `trips`: the
/// model's training range, `bev_batch.training_max`.
pub fn learn_training_max(trips: &[&Trip], features: &[String]) -> Result<std::collections::BTreeMap<String, f64>, DataError> {
    let mut out = std::collections::BTreeMap::new();
    for f in features.iter().filter(|f| crate::driver::domain::SPEED_SCALE_FEATURES.contains(&f.as_str())) {
        let mut max = f64::NEG_INFINITY;
        for t in trips {
            let col = t
                .item
                .f64s(GRID, f)
                .map_err(|e| DataError::File { file: format!("trip {} of {}", t.trip, t.driver), message: e.to_string() })?;
            max = col.iter().copied().filter(|x| x.is_finite()).fold(max, f64::max);
        }
        if max.is_finite() {
            out.insert(f.clone(), max);
        }
    }
    Ok(out)
}

/// The cruise ratio of the drivers of `trips` (`driver::domain::learn_cruise_ratio`);
/// `None` when they never cruise.
pub fn learn_cruise_ratio(trips: &[&Trip]) -> Result<Option<f64>, DataError> {
    let mut cols = Vec::new();
    for t in trips {
        let bad = |e: crate::frames::FrameError| DataError::File { file: format!("trip {}", t.trip), message: e.to_string() };
        cols.push((t.v_true_mps.clone(), t.item.f64s(GRID, "v_ref_mps").map_err(bad)?, t.item.i64s(GRID, "limit_type").map_err(bad)?));
    }
    let rec: Vec<(&[f64], &[f64], &[i64])> = cols.iter().map(|(v, r, l)| (v.as_slice(), r.as_slice(), l.as_slice())).collect();
    Ok(crate::driver::domain::learn_cruise_ratio(&rec))
}

/// A window: trip index and start metre.
pub type Window = (usize, usize);

/// Every window of the trips, at the contract's stride (as at inference).
pub fn windows(trips: &[Prepared], c: &Contract) -> Vec<Window> {
    let mut w = Vec::new();
    for (k, t) in trips.iter().enumerate() {
        w.extend(window_starts(t.inputs.len(), c).map(|i| (k, i)));
    }
    w
}

/// Scaled inputs and targets of a batch of windows, flat row-major.
pub struct Batch {
    pub n: usize,
    pub past: Vec<f32>,
    pub future: Vec<f32>,
    pub target: Vec<f32>,
}

pub fn batch(trips: &[Prepared], c: &Contract, ws: &[Window]) -> Batch {
    let (pp, fp) = ((c.past_m + 1) * c.n_past(), c.future_m * c.n_road());
    let mut b = Batch {
        n: ws.len(),
        past: vec![0.0; ws.len() * pp],
        future: vec![0.0; ws.len() * fp],
        target: Vec::with_capacity(ws.len() * c.future_m),
    };
    let s = c.speed_scale;
    for (j, &(k, i)) in ws.iter().enumerate() {
        let t = &trips[k];
        fill_window(&t.inputs, c, i, &mut b.past[j * pp..(j + 1) * pp], &mut b.future[j * fp..(j + 1) * fp]);
        let n = t.target.len();
        // Past the trip's end the last metre repeats (the paper's padding).
        b.target.extend((0..c.future_m).map(|r| ((t.target[(i + 1 + r).min(n - 1)] - s.mean) / s.std) as f32));
    }
    b
}

/// Counts per split and driver, for the training summary.
pub fn counts(trips: &[Trip]) -> HashMap<(String, Split), usize> {
    let mut m = HashMap::new();
    for t in trips {
        *m.entry((t.driver.clone(), t.split)).or_insert(0) += 1;
    }
    m
}
