//! `bev-batch evaluate`: driver models against the drivers' own held-out
//! trips (the `test` split, routes never seen in training).
//!
//! Per driver and profile (the driver's personalized model, the generic
//! model, the PID profile; the true trace as reference): speed MAE and RMSE
//! in km/h over the metres a model predicts (from metre s_P on), Wh/km of the
//! profile through the *same* kinematics and VT-CPEM stages and vehicle, the
//! minimum speed within 20 m of each traffic signal, the 95th percentiles of
//! |a| and |jerk| (how smooth the profile is: the window sawtooth shows
//! there), and whether the drivers' predicted Wh/km rank as their true Wh/km
//! do. The personalized model runs twice: with the PID's past states (as in
//! training) and rolled out on its own prediction (`autoregressive`). The
//! engine's estimate (`personalized`, and `generic` the same way) is the
//! expected drive: the mean over seeded drives of the driver's stops drawn
//! at the signals, the uncertainty stage's drives with nothing else drawn.
//! One drive is a sample of which lights were red; scored against one true
//! trip it adds its own noise to the trip's.
//!
//! Every profile, the true one included, gets its time base from its speed
//! on the grid (Δs / v̄ with the driver stage's floor), so Wh/km differences
//! come from the speed profiles alone, not from how long a car stood at a
//! red light (which no speed-over-distance model predicts). The true trace
//! is also evaluated in its own recorded time (`recorded_time`): the
//! difference is the auxiliaries' energy while standing, which the floored
//! base leaves out.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use polars::prelude::*;

use super::dataset::{self, Split, Trip};
use super::smoothness::{log_period_s, quantile, sampled};
use crate::config::Pipeline;
use crate::driver::batch::accel_and_time;
use crate::driver::contract::RouteError;
use crate::driver::{stops, DriverModel};
use crate::features::GRID;
use crate::frames::ItemData;
use crate::stages::driver::{run_batched, DriverParams, PREDICTED};
use crate::stages::uncertainty::{self, route_seed, Base, UncertaintyParams};
use crate::stages::{StageConfig, StageContext};

/// Radius around a signal in which the minimum speed is taken, m.
pub const SIGNAL_RADIUS_M: usize = 20;
/// A signal counts as stopped at when the speed near it drops below this, km/h
/// (the PID's stop, sampled on the 1 m grid, bottoms out at a few km/h).
pub const STOPPED_KPH: f64 = 5.0;

/// Metrics of one profile on one trip.
#[derive(Clone, Debug, Default)]
pub struct ProfileMetrics {
    pub mae_kph: f64,
    pub rmse_kph: f64,
    pub wh_per_km: f64,
    /// The energy's terms per km, in the order of [`TERMS`] (the energy
    /// stage's attribution over the trip's distance): `wh_per_km` is the
    /// first five less the last, regeneration's recovered energy.
    pub terms_wh_per_km: [f64; 6],
    /// The time on the road, s: what the auxiliaries' energy follows.
    pub duration_s: f64,
    /// The part of it beyond the profile's own speeds timed on the floored
    /// base (Δs/v̄ with the driver stage's floor), s: a drawn drive's dwell
    /// at its stops exactly; for the recorded trace its waiting at red
    /// lights and wherever it stood, and with it what its recorded pace
    /// differs from Δs/v̄ while moving (small: on the Kotka trips, which
    /// have no signals, the recorded time is 0.2–0.9 % shorter than Δs/v̄);
    /// 0 on the floored base.
    pub standing_s: f64,
    /// Each drive's Wh/km, for a profile with drawn stops (`personalized`,
    /// `generic`): the spread the uncertainty stage's band is read off
    /// ([`super::bands`]). Empty otherwise.
    pub drives_wh_per_km: Vec<f64>,
    /// The same drives with the model's route error drawn (each × its
    /// `uncertainty::route_error_scaled`, at the model's
    /// `bev_batch.route_error`; the drives as they are without one): the
    /// uncertainty stage's band, as it draws it.
    pub banded_wh_per_km: Vec<f64>,
    /// The model's route error those were drawn with (`None`: it holds none).
    pub route_error: Option<RouteError>,
    /// The model it was measured on when not this one (the one a fine-tuned
    /// model started from: `Contract::drawn_route_error`).
    pub route_error_of: Option<String>,
    /// Minimum speed near each signal, km/h.
    pub signal_min_kph: Vec<f64>,
    pub metres: usize,
    /// |a| (m/s²) and |jerk| (m/s³) at the trip's log period, in the
    /// profile's own time base, moving samples from metre s_P on
    /// ([`sampled`]): what the 95th percentiles are taken of.
    pub abs_a: Vec<f64>,
    pub abs_jerk: Vec<f64>,
    /// Whether the profile's time base has standing time in it (drawn
    /// stops): its Wh/km is then compared with the trace in its recorded
    /// time ([`reference_of`]).
    pub recorded_base: bool,
}

/// One row of the per-trip table.
#[derive(Clone, Debug)]
pub struct TripEval {
    pub driver: String,
    pub trip: String,
    /// The trip's length on its grid, km: the weight of its Wh/km in the
    /// pooled error (every trip's energy over every trip's distance).
    pub distance_km: f64,
    /// The sample period of the trip's log ([`log_period_s`]; 1 s where it
    /// cannot tell), s: every profile's |a| and |jerk| are sampled at it.
    pub log_period_s: f64,
    /// One of [`PROFILES`].
    pub profiles: BTreeMap<&'static str, ProfileMetrics>,
    /// Drives per trip of the profiles with drawn stops (`personalized`,
    /// `generic`): their metrics are over these.
    pub draws: usize,
    /// The driver's stop behaviour, learned from their training trips (the
    /// same for each of their rows; `None`: no signal in them).
    pub stops: Option<stops::StopBehaviour>,
}

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{0}")]
    Invalid(String),
}

/// The profiles compared: the recorded trace (on the floored time base like
/// every other profile, and in its own recorded time, standing at red
/// lights included: `recorded_time`); the driver's model with the paper's
/// inference (`paper`: `seams: first`, the model's own signals, the PID's
/// past states), then with `rollout: autoregressive` (past states from its
/// own prediction), with `seams: crossfade` (windows crossfaded at their
/// seams) and with `seams: overlap` (every window's whole horizon
/// averaged); the driver stage as the pipeline sets it with the driver's
/// stops drawn (`personalized`: by default `seams: overlap`, `stops: auto`,
/// the engine's estimate); the generic model; the PID profile.
pub const PROFILES: [&str; 9] =
    ["true", "recorded_time", "paper", "autoregressive", "crossfade", "overlap", "personalized", "generic", "pid"];

/// The terms of [`ProfileMetrics::terms_wh_per_km`]: the energy stage's
/// attribution (`energy.rs`): aerodynamic drag, rolling resistance, grade,
/// inertia (accelerating), auxiliaries, and the energy regeneration
/// recovers (≥ 0, subtracted).
pub const TERMS: [&str; 6] = ["aero", "rolling", "grade", "inertia", "aux", "regen"];

/// Energy of a speed profile on a trip's grid with its time base `time_s`,
/// through the pipeline's `kinematics` and `energy` stages with `profile:
/// predicted`: Wh/km, its terms per km ([`TERMS`]) and the time on the road (s).
fn energy_of(p: &Pipeline, item: &ItemData, v: &[f64], time_s: Vec<f64>, ctx: &StageContext<'_>) -> Result<(f64, [f64; 6], f64), String> {
    let mut it = ItemData::default();
    let d = item.f64s(GRID, "distance_m").map_err(|e| e.to_string())?;
    let grade = item.f64s(GRID, "grade").map_err(|e| e.to_string())?;
    let df = DataFrame::new(
        d.len(),
        vec![
            Column::new("time_s".into(), time_s),
            Column::new("speed_mps".into(), v.to_vec()),
            Column::new("grade".into(), grade),
            Column::new("distance_grid_m".into(), d),
        ],
    )
    .map_err(|e| e.to_string())?;
    it.frames.insert(PREDICTED.into(), df);
    let kin = StageConfig::Kinematics(serde_json::from_value(serde_json::json!({"profile": PREDICTED})).map_err(|e| e.to_string())?);
    let energy = p
        .stages
        .iter()
        .find_map(|s| match &s.config {
            StageConfig::Energy(e) => {
                let mut e = e.clone();
                e.profile = PREDICTED.into();
                Some(StageConfig::Energy(e))
            }
            _ => None,
        })
        .ok_or("the pipeline has no energy stage")?;
    kin.run(ctx, &mut it).map_err(|e| e.to_string())?;
    energy.run(ctx, &mut it).map_err(|e| e.to_string())?;
    let s = it.summaries.get(PREDICTED).ok_or("the energy stage wrote no summary")?;
    let whk = s.wh_per_km.ok_or("no Wh/km (zero distance?)")?;
    let km = s.distance_km;
    Ok((whk, [s.aero_wh, s.rolling_wh, s.grade_wh, s.inertia_wh, s.aux_wh, s.regen_wh].map(|x| x / km), s.duration_s))
}

/// What every profile of a trip is scored against: its grid `d` (m), the
/// true trace, the first metre a model predicts (s_P), the signals, the
/// trip's log period ([`sampled`]) and the floor of the base standing time
/// is read against.
struct Scoring<'a> {
    d: &'a [f64],
    truth: &'a [f64],
    from: usize,
    signals: &'a [usize],
    period_s: f64,
    v_floor_mps: f64,
}

impl Scoring<'_> {
    /// The time base `t` holds beyond the speeds `v` timed on the floored
    /// base (Δs/v̄ with the driver stage's floor), s.
    fn standing_s(&self, v: &[f64], t: &[f64]) -> f64 {
        let span = |t: &[f64]| t.last().copied().unwrap_or(0.0) - t.first().copied().unwrap_or(0.0);
        span(t) - span(&accel_and_time(self.d, v, self.v_floor_mps).1)
    }

    /// A profile's metrics against the true trace; `t` its time base (s at
    /// each metre). Its energy is set by the caller ([`energy_of`]), and so
    /// is its standing where its base has any (a drive's own, the recorded
    /// trace's [`Scoring::standing_s`]): 0 on the floored base.
    fn metrics(&self, v: &[f64], t: &[f64]) -> ProfileMetrics {
        let (mut ae, mut se, mut n) = (0.0, 0.0, 0usize);
        for i in self.from..v.len().min(self.truth.len()) {
            let e = (v[i] - self.truth[i]) * 3.6;
            ae += e.abs();
            se += e * e;
            n += 1;
        }
        let near = |i: usize| {
            let (lo, hi) = (i.saturating_sub(SIGNAL_RADIUS_M), (i + SIGNAL_RADIUS_M).min(v.len() - 1));
            v[lo..=hi].iter().cloned().fold(f64::INFINITY, f64::min) * 3.6
        };
        let (abs_a, abs_jerk) = sampled(v, self.d, t, self.from, self.period_s);
        ProfileMetrics {
            standing_s: 0.0,
            drives_wh_per_km: Vec::new(),
            banded_wh_per_km: Vec::new(),
            route_error: None,
            route_error_of: None,
            abs_a,
            abs_jerk,
            mae_kph: ae / n.max(1) as f64,
            rmse_kph: (se / n.max(1) as f64).sqrt(),
            wh_per_km: f64::NAN,
            terms_wh_per_km: [f64::NAN; 6],
            duration_s: f64::NAN,
            signal_min_kph: self.signals.iter().map(|&i| near(i)).collect(),
            metres: n,
            recorded_base: false,
        }
    }
}

/// Signal positions: the first metre of each run of `traffic_signal`.
fn signals(item: &ItemData) -> Vec<usize> {
    stops::signal_metres(&item.bools(GRID, "traffic_signal").unwrap_or_default())
}

fn recorded_time(t: &Trip, v_floor_mps: f64) -> Result<Vec<f64>, EvalError> {
    dataset::recorded_time(t, v_floor_mps).map_err(|e| EvalError::Invalid(e.to_string()))
}

/// Which trips [`evaluate`] scores.
#[derive(Clone, Copy, Debug, Default)]
pub struct Selection {
    /// Every trip whatever its split (data from a region no model was
    /// trained on), not only the test split.
    pub all_splits: bool,
    /// Only trips `ingest` kept whole, not the pieces of a split one
    /// (`<trip>#k`): a piece starts and ends where the log broke, moving,
    /// while every profile but the true one starts from and brakes to a
    /// standstill there, as at a trip's real ends.
    pub whole_trips: bool,
    /// The validation split instead of the test split (what `bev-batch
    /// route-error` measures a model's error on; no effect with
    /// `all_splits`).
    pub validation: bool,
}

impl Selection {
    /// Whether trip `t` is one this selection scores.
    pub fn takes(&self, t: &Trip) -> bool {
        let split = if self.validation { Split::Validation } else { Split::Test };
        (self.all_splits || t.split == split) && !(self.whole_trips && t.trip.contains('#'))
    }
}

/// Evaluate the trips `sel` takes (by default every test trip) of the
/// drivers the pipeline names. `models` maps driver id → personalized
/// model; `generic` runs for all.
pub fn evaluate(
    p: &Pipeline,
    trips: &[Trip],
    models: &BTreeMap<String, DriverModel>,
    generic: &DriverModel,
    params: &DriverParams,
    sel: Selection,
    draws: usize,
) -> Result<Vec<TripEval>, EvalError> {
    if draws == 0 {
        return Err(EvalError::Invalid("draws: expected at least 1 drive per trip".into()));
    }
    let vehicle = &p.vehicles.first().ok_or_else(|| EvalError::Invalid("the pipeline names no vehicle".into()))?.vehicle;
    // Only the kinematics and energy stages run here, on recorded and
    // predicted profiles: no features, no PID.
    let no_tables = crate::dynamics::lut::Tables::new();
    let ctx = StageContext { vehicle: Some(vehicle), features: None, pid_tables: &no_tables, driver_stops: None, driver_route_error: None };
    let mut out = Vec::new();
    for (driver, model) in models {
        let test: Vec<&Trip> = trips.iter().filter(|t| &t.driver == driver && sel.takes(t)).collect();
        if test.is_empty() {
            tracing::warn!("no test trips of driver `{driver}` in the data; not evaluated");
            continue;
        }
        // The driver's stop behaviour: the model's own (`bev_batch.stops`, as
        // the driver stage's `stops: drawn` uses it), else learned from the
        // driver's training trips in the data. Never from the test trips.
        let behaviour = match &model.contract.stops {
            Some(b) => Some(b.clone()),
            None => {
                let train: Vec<&Trip> = trips.iter().filter(|t| &t.driver == driver && t.split == Split::Train).collect();
                dataset::learn_stops(&train, params.v_floor_mps).map_err(|e| EvalError::Invalid(e.to_string()))?
            }
        };
        let items: Vec<&ItemData> = test.iter().map(|t| &t.item).collect();
        use crate::driver::batch::{Rollout, Seams};
        use crate::stages::driver::StopsMode;
        // The model's own signals in every model profile; `personalized`
        // draws the driver's stops on the pipeline's seams below.
        let own_signals = DriverParams { stops: StopsMode::Model, ..params.clone() };
        let run = |seams: Seams, rollout: Rollout| run_batched(&DriverParams { seams, rollout, ..own_signals.clone() }, model, &items).0;
        let paper = run(Seams::First, Rollout::Pid);
        let own_ar = run(Seams::First, Rollout::Autoregressive);
        let own_xf = run(Seams::Crossfade, Rollout::Pid);
        let own_ov = run(Seams::Overlap, Rollout::Pid);
        // The pipeline's settings with the model's own signals (a pass at each
        // signal, the driver stage's `v_pass_mps` that the uncertainty stage
        // reads): the drives below draw the stops on it. With the stage's
        // default seams and rollout that is `overlap`'s run, not run again.
        let own = if own_signals == (DriverParams { seams: Seams::Overlap, rollout: Rollout::Pid, ..own_signals.clone() }) {
            own_ov.clone()
        } else {
            run_batched(&own_signals, model, &items).0
        };
        let (gen, _) = run_batched(&own_signals, generic, &items);
        let from = model.contract.past_m;
        for (k, t) in test.iter().enumerate() {
            let sig = signals(&t.item);
            let mut profiles = BTreeMap::new();
            let pid = t.item.f64s(GRID, "v_pid_mps").map_err(|e| EvalError::Invalid(e.to_string()))?;
            let column = |r: &Result<ItemData, String>, c: &str| -> Result<Vec<f64>, EvalError> {
                let it = r.as_ref().map_err(|e| EvalError::Invalid(format!("trip {}: {e}", t.trip)))?;
                it.f64s(PREDICTED, c).map_err(|e| EvalError::Invalid(e.to_string()))
            };
            let pred = |r: &Result<ItemData, String>| column(r, "speed_mps");
            let recorded = recorded_time(t, params.v_floor_mps)?;
            let period_s = log_period_s(&t.v_true_mps, &recorded).unwrap_or(1.0);
            let d = t.item.f64s(GRID, "distance_m").map_err(|e| EvalError::Invalid(e.to_string()))?;
            let grade = t.item.f64s(GRID, "grade").map_err(|e| EvalError::Invalid(e.to_string()))?;
            let first = (
                t.item.f64s(GRID, "lat").ok().and_then(|x| x.first().copied()).unwrap_or(0.0),
                t.item.f64s(GRID, "lon").ok().and_then(|x| x.first().copied()).unwrap_or(0.0),
            );
            let trip_err = |e: String| EvalError::Invalid(format!("trip {}: {e}", t.trip));
            let score = Scoring { d: &d, truth: &t.v_true_mps, from, signals: &sig, period_s, v_floor_mps: params.v_floor_mps };
            // The engine's estimate: the mean over `draws` drives of the
            // pipeline's profile with the driver's stops drawn per signal and
            // their standing time in the time base (the uncertainty stage's
            // drives and `wh_per_km_mean`, with nothing else drawn): the
            // driver's behaviour (the model's, else the training trips') and,
            // for the generic model, its own average driver's. Seeded by the
            // route only, so every model on a trip meets the same signals red.
            let expected = |(v, v_ref): (Vec<f64>, Vec<f64>),
                            b: Option<&stops::StopBehaviour>,
                            route: Option<(&RouteError, Option<&str>)>|
             -> Result<ProfileMetrics, EvalError> {
                let Some(b) = b else {
                    let base = accel_and_time(&d, &v, params.v_floor_mps).1;
                    let mut m = score.metrics(&v, &base);
                    (m.wh_per_km, m.terms_wh_per_km, m.duration_s) = energy_of(p, &t.item, &v, base, &ctx).map_err(trip_err)?;
                    return Ok(m);
                };
                let (profiles, refs) = ([v], [v_ref]);
                let base = Base { distance_m: &d, v_mps: &profiles, v_ref_mps: &refs, signals: &sig, grade: &grade };
                let seed = route_seed(UncertaintyParams::default().seed, d.len(), first);
                let shares = uncertainty::member_shares(&base, b);
                let mut all = Vec::with_capacity(draws);
                for k in 0..draws {
                    let drive = uncertainty::drive_only(b, &base, &shares, seed, k, params.v_floor_mps);
                    let mut m = score.metrics(&drive.v_mps, &drive.time_s);
                    m.standing_s = drive.standing_s;
                    (m.wh_per_km, m.terms_wh_per_km, m.duration_s) =
                        energy_of(p, &t.item, &drive.v_mps, drive.time_s, &ctx).map_err(trip_err)?;
                    all.push(m);
                }
                let mut m = ProfileMetrics {
                    recorded_base: true,
                    route_error: route.map(|r| r.0.clone()),
                    route_error_of: route.and_then(|r| r.1).map(str::to_string),
                    ..mean_of(all)
                };
                let sd = route.map_or(0.0, |r| r.0.rel_sd_at(d.last().copied().unwrap_or(0.0) / 1000.0));
                let f = uncertainty::route_error_scaled(&m.drives_wh_per_km, sd, seed);
                m.banded_wh_per_km = m.drives_wh_per_km.iter().zip(f).map(|(w, f)| w * f).collect();
                Ok(m)
            };
            // The pass profile and the one its stop probabilities are read
            // off (at the reference cutoff, whatever the stage's).
            let pass =
                |r: &Result<ItemData, String>| -> Result<(Vec<f64>, Vec<f64>), EvalError> { Ok((pred(r)?, column(r, "v_pass_ref_mps")?)) };
            let personalized = expected(pass(&own[k])?, behaviour.as_ref(), model.contract.drawn_route_error())?;
            let generic_m = expected(pass(&gen[k])?, generic.contract.stops.as_ref(), generic.contract.drawn_route_error())?;
            let series: [(&'static str, Vec<f64>, Option<Vec<f64>>); 7] = [
                ("true", t.v_true_mps.clone(), None),
                ("recorded_time", t.v_true_mps.clone(), Some(recorded)),
                ("paper", pred(&paper[k])?, None),
                ("autoregressive", pred(&own_ar[k])?, None),
                ("crossfade", pred(&own_xf[k])?, None),
                ("overlap", pred(&own_ov[k])?, None),
                ("pid", pid, None),
            ];
            profiles.insert("personalized", personalized);
            profiles.insert("generic", generic_m);
            for (name, v, time) in series {
                // One time base per profile, for its smoothness and its energy:
                // its own (standing or recorded) or Δs/v̄ with the stage's floor.
                let (own_base, recorded_base) = (time.is_some(), time.is_some() && name != "recorded_time");
                let base = time.unwrap_or_else(|| accel_and_time(&d, &v, params.v_floor_mps).1);
                let mut m = score.metrics(&v, &base);
                m.recorded_base = recorded_base;
                if own_base {
                    m.standing_s = score.standing_s(&v, &base);
                }
                (m.wh_per_km, m.terms_wh_per_km, m.duration_s) =
                    energy_of(p, &t.item, &v, base, &ctx).map_err(|e| EvalError::Invalid(format!("trip {}: {e}", t.trip)))?;
                profiles.insert(name, m);
            }
            let distance_km = d.last().copied().unwrap_or(0.0) / 1000.0;
            out.push(TripEval {
                driver: driver.clone(),
                trip: t.trip.clone(),
                distance_km,
                log_period_s: period_s,
                profiles,
                draws,
                stops: behaviour.clone(),
            });
        }
    }
    if out.is_empty() {
        let known: std::collections::BTreeSet<&str> = trips.iter().map(|t| t.driver.as_str()).collect();
        return Err(EvalError::Invalid(format!(
            "none of the pipeline's drivers ({}) has test trips in the data (drivers there: {})",
            models.keys().cloned().collect::<Vec<_>>().join(", "),
            known.into_iter().collect::<Vec<_>>().join(", ")
        )));
    }
    Ok(out)
}

/// One profile's metrics over several drives of a trip (its drawn stops):
/// MAE and Wh/km their means (an expectation, not one drive), RMSE the root
/// of their mean square error (over every drive's metres), |a|, |jerk| and
/// the speeds near signals pooled.
fn mean_of(drives: Vec<ProfileMetrics>) -> ProfileMetrics {
    let n = drives.len().max(1) as f64;
    let mut m = ProfileMetrics { wh_per_km: 0.0, ..ProfileMetrics::default() };
    for x in drives {
        m.mae_kph += x.mae_kph / n;
        m.rmse_kph += x.rmse_kph.powi(2) / n;
        m.wh_per_km += x.wh_per_km / n;
        m.drives_wh_per_km.push(x.wh_per_km);
        m.duration_s += x.duration_s / n;
        m.standing_s += x.standing_s / n;
        for (a, b) in m.terms_wh_per_km.iter_mut().zip(x.terms_wh_per_km) {
            *a += b / n;
        }
        m.metres = x.metres;
        m.signal_min_kph.extend(x.signal_min_kph);
        m.abs_a.extend(x.abs_a);
        m.abs_jerk.extend(x.abs_jerk);
    }
    m.rmse_kph = m.rmse_kph.sqrt();
    m
}

pub(crate) fn mean(xs: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for x in xs {
        s += x;
        n += 1;
    }
    if n == 0 {
        f64::NAN
    } else {
        s / n as f64
    }
}

/// What a profile's Wh/km is compared with: the true trace on the same time
/// base — its recorded time for a profile whose time base has standing time
/// in it (drawn stops: `personalized`, and `generic` for a generic model
/// holding stops), the floored base for the others.
pub fn reference_of(m: &ProfileMetrics) -> &'static str {
    if m.recorded_base {
        "recorded_time"
    } else {
        "true"
    }
}

/// Per driver and profile: (MAE, RMSE, Wh/km, Wh/km error %, mean signal
/// min, share of signals stopped at, p95 |a|, p95 |jerk| over all metres,
/// pooled Wh/km error %). The Wh/km error is the mean of the trips' errors;
/// the pooled one that of all trips' energy over all their distance, what a
/// fleet's total would be off by (short trips weigh less).
pub fn summarize(rows: &[TripEval]) -> BTreeMap<String, BTreeMap<&'static str, [f64; 9]>> {
    let mut out: BTreeMap<String, BTreeMap<&'static str, [f64; 9]>> = BTreeMap::new();
    let drivers: Vec<String> = rows.iter().map(|r| r.driver.clone()).collect::<std::collections::BTreeSet<_>>().into_iter().collect();
    for d in drivers {
        let rs: Vec<&TripEval> = rows.iter().filter(|r| r.driver == d).collect();
        for name in PROFILES {
            let ms: Vec<&ProfileMetrics> = rs.iter().map(|r| &r.profiles[name]).collect();
            let whk = mean(ms.iter().map(|m| m.wh_per_km));
            let sig: Vec<f64> = ms.iter().flat_map(|m| m.signal_min_kph.iter().cloned()).collect();
            out.entry(d.clone()).or_default().insert(
                name,
                [
                    mean(ms.iter().map(|m| m.mae_kph)),
                    // RMSE over all metres of all trips.
                    (ms.iter().map(|m| m.rmse_kph.powi(2) * m.metres as f64).sum::<f64>()
                        / ms.iter().map(|m| m.metres as f64).sum::<f64>().max(1.0))
                    .sqrt(),
                    whk,
                    mean(rs.iter().map(|r| {
                        let reference = r.profiles[reference_of(&r.profiles[name])].wh_per_km;
                        (r.profiles[name].wh_per_km - reference) / reference * 100.0
                    })),
                    mean(sig.iter().cloned()),
                    if sig.is_empty() { f64::NAN } else { sig.iter().filter(|&&x| x < STOPPED_KPH).count() as f64 / sig.len() as f64 },
                    quantile(ms.iter().flat_map(|m| m.abs_a.iter().copied()).collect(), 0.95),
                    quantile(ms.iter().flat_map(|m| m.abs_jerk.iter().copied()).collect(), 0.95),
                    {
                        let pooled = |of: &dyn Fn(&TripEval) -> f64| rs.iter().map(|r| of(r) * r.distance_km).sum::<f64>();
                        let own = pooled(&|r| r.profiles[name].wh_per_km);
                        let reference = pooled(&|r| r.profiles[reference_of(&r.profiles[name])].wh_per_km);
                        (own - reference) / reference * 100.0
                    },
                ],
            );
        }
    }
    out
}

/// Order of drivers by a profile's mean Wh/km (lowest first).
pub fn ranking(s: &BTreeMap<String, BTreeMap<&'static str, [f64; 9]>>, profile: &str) -> Vec<String> {
    let mut v: Vec<(String, f64)> = s.iter().map(|(d, m)| (d.clone(), m[profile][2])).collect();
    v.sort_by(|a, b| a.1.total_cmp(&b.1));
    v.into_iter().map(|x| x.0).collect()
}

/// The Markdown report.
pub fn report(rows: &[TripEval], header: &str) -> String {
    let s = summarize(rows);
    let mut md = String::new();
    let _ = writeln!(md, "{header}");
    let _ = writeln!(md, "| driver | profile | test trips | speed MAE km/h | speed RMSE km/h | Wh/km | Wh/km vs true | min speed near signals km/h | signals passed below 5 km/h | p95 \\|a\\| m/s² | p95 \\|jerk\\| m/s³ | Wh/km vs true, pooled |");
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (d, m) in &s {
        let n = rows.iter().filter(|r| &r.driver == d).count();
        for name in PROFILES {
            let x = m[name];
            let (mae, rmse, err, pooled) = if name == "true" {
                ("–".into(), "–".into(), "–".into(), "–".into())
            } else if name == "recorded_time" {
                ("–".into(), "–".into(), format!("{:+.1} %", x[3]), format!("{:+.1} %", x[8]))
            } else {
                (format!("{:.2}", x[0]), format!("{:.2}", x[1]), format!("{:+.1} %", x[3]), format!("{:+.1} %", x[8]))
            };
            let vs = |k: usize| {
                if name == "true" || name == "recorded_time" {
                    String::new()
                } else {
                    // Against the trace as the profiles are timed (Δs/v̄), and
                    // in its recorded time, which is smoother at slow metres.
                    let rel = |of: &str| (x[k] / m[of][k] - 1.0) * 100.0;
                    format!(" ({:+.0} %; recorded {:+.0} %)", rel("true"), rel("recorded_time"))
                }
            };
            let _ = writeln!(
                md,
                "| {d} | {name} | {n} | {mae} | {rmse} | {:.1} | {err} | {} | {} | {:.2}{} | {:.2}{} | {pooled} |",
                x[2],
                // No signal on the trips: nothing to show.
                if x[4].is_finite() { format!("{:.1}", x[4]) } else { "no signals".into() },
                if x[5].is_finite() { format!("{:.0} %", x[5] * 100.0) } else { "–".into() },
                x[6],
                vs(6),
                x[7],
                vs(7)
            );
        }
    }
    let _ = writeln!(md);
    let _ = writeln!(
        md,
        "`recorded_time`: the true trace in its own recorded time (standing at red lights included; `Wh/km vs true`: what the floored time base leaves out). \
         `paper`: the driver's model with the paper's inference (`seams: first`, each window's first 10 m; the model's own signals; the PID's past states); \
         `autoregressive`: the same with `rollout: autoregressive` (past states from its own prediction); \
         `crossfade`: with `seams: crossfade` (windows crossfaded at their seams); \
         `overlap`: with `seams: overlap` (each metre the weighted mean of every window that predicts it). \
         `personalized`: the engine's estimate, the expected drive: the driver stage as the pipeline sets it (by default `seams: overlap`) on the model's own signals, with the driver's stops drawn at each signal over {} seeded drives per trip \
         (the stop share, braking, pulling away and standing time from the model's `bev_batch.stops`, else learned from the driver's training trips in the data; the standing in each drive's time base), \
         its MAE and Wh/km the means over the drives (the uncertainty stage's `wh_per_km_mean`), its p95 and signal columns over all of them; `generic`: the generic model the same way, with its own `bev_batch.stops` (the average driver's) where it holds them. \
         A profile with drawn stops has its `Wh/km vs true` against `recorded_time`; `Wh/km vs true` is the mean of the trips' errors, \
         `pooled` the error of all trips' energy over all their distance (what a fleet's total is off by; a short trip weighs less). \
         p95 |a| and |jerk|: over each profile's moving time in its own time base, sampled at the trip's log period \
         (read off the true trace, median {:.2} s here); in brackets against the `true` row's (the trace timed as every profile is, Δs/v̄), \
         then against `recorded_time`'s (the same trace in its recorded time, smoother at slow metres such as queues).\n",
        rows.first().map_or(0, |r| r.draws),
        {
            let mut p: Vec<f64> = rows.iter().map(|r| r.log_period_s).collect();
            p.sort_by(f64::total_cmp);
            p.get(p.len() / 2).copied().unwrap_or(f64::NAN)
        }
    );
    for (d, b) in rows.iter().map(|r| (&r.driver, &r.stops)).collect::<BTreeMap<_, _>>() {
        match b {
            Some(b) => {
                let _ = writeln!(
                    md,
                    "- {d} (the model's `bev_batch.stops`, or learned from the data's training trips): stops at {:.0} % of {} signals ({}), brakes into a stop at {:.2} m/s² over its last 5–30 m, pulls away at {:.2} m/s² over its first ({}), stands {:.1} s per stop.",
                    b.stop_share * 100.0,
                    b.signals,
                    b.dip_rate.map_or("that share on every route".to_string(), |r| format!("as often as the model slows there, dip rate {r:.3}")),
                    b.decel_mps2,
                    b.accel_mps2,
                    b.envelopes(),
                    b.dwell_s
                );
            }
            None => {
                let _ = writeln!(
                    md,
                    "- {d}: no signal in the training trips; `personalized` is the pipeline's profile as the model predicts it."
                );
            }
        }
    }
    let _ = writeln!(md);
    let truth = ranking(&s, "true");
    let _ = writeln!(md, "Drivers by true Wh/km (lowest first): {}.", truth.join(" < "));
    // Every profile but the true trace's two.
    for name in &PROFILES[2..] {
        let r = ranking(&s, name);
        let _ = writeln!(
            md,
            "- {name}: {} — {}",
            r.join(" < "),
            if r == truth { "same order as the true traces" } else { "**differs** from the true order" }
        );
    }
    md.push_str(&paired_report(rows));
    md.push_str(&super::error_terms::report(rows));
    md.push_str(&super::bands::report(rows));
    md
}

/// Two-sided 95 % quantile of Student's t with `df` degrees of freedom.
fn t95(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101,
        2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::INFINITY,
        1..=30 => T[df - 1],
        _ => 1.96 + 2.4 / df as f64,
    }
}

/// A paired difference of Wh/km: mean over the trips both drivers drove, and
/// the half-width of its 95 % interval (Student's t over the per-trip
/// differences).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Paired {
    pub mean: f64,
    pub half_width: f64,
    pub trips: usize,
    /// The two drivers' mean Wh/km over those trips.
    pub level: f64,
}

/// Smallest difference that counts, as a share of the pair's Wh/km: below
/// it two drivers use the same energy for any purpose (a profile that does
/// not depend on the driver differs by less, from how each driver's trips
/// were map-matched).
pub const MIN_DIFFERENCE: f64 = 0.01;

impl Paired {
    /// −1 / +1 when the interval excludes 0 and the difference is at least
    /// [`MIN_DIFFERENCE`] of the level, else 0 (no difference beyond the
    /// trip-to-trip noise).
    pub fn sign(&self) -> i32 {
        if self.trips < 2 || self.mean.abs() <= self.half_width || self.mean.abs() < MIN_DIFFERENCE * self.level {
            0
        } else if self.mean > 0.0 {
            1
        } else {
            -1
        }
    }
}

/// Wh/km of driver `a` minus driver `b` under `profile`, paired over the
/// trips (routes) both drove; `None` without a common trip.
pub fn paired(rows: &[TripEval], a: &str, b: &str, profile: &str) -> Option<Paired> {
    let of = |d: &str| -> BTreeMap<&str, f64> {
        rows.iter().filter(|r| r.driver == d).filter_map(|r| Some((r.trip.as_str(), r.profiles.get(profile)?.wh_per_km))).collect()
    };
    let (ma, mb) = (of(a), of(b));
    let pairs: Vec<(f64, f64)> = ma.iter().filter_map(|(t, x)| mb.get(t).map(|y| (*x, *y))).filter(|(x, y)| (x - y).is_finite()).collect();
    let diffs: Vec<f64> = pairs.iter().map(|(x, y)| x - y).collect();
    let n = diffs.len();
    if n == 0 {
        return None;
    }
    let mean = diffs.iter().sum::<f64>() / n as f64;
    let var = if n > 1 { diffs.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / (n - 1) as f64 } else { f64::INFINITY };
    let level = pairs.iter().map(|(x, y)| 0.5 * (x + y)).sum::<f64>() / n as f64;
    Some(Paired { mean, half_width: t95(n - 1) * (var / n as f64).sqrt(), trips: n, level })
}

/// Every pair of drivers: the true paired difference and each profile's,
/// with intervals, and whether the profile ranks the pair right. A pair
/// counts only when the true difference is beyond the noise; a profile ranks
/// it right when its own interval excludes 0 on the same side. A profile
/// that does not depend on the driver (the PID's) has no difference, so it
/// never ranks a pair right.
fn paired_report(rows: &[TripEval]) -> String {
    let drivers: Vec<&str> = rows.iter().map(|r| r.driver.as_str()).collect::<std::collections::BTreeSet<_>>().into_iter().collect();
    let profiles = &PROFILES[2..];
    let mut md = String::from("\nPaired over the test trips both drivers drove: Wh/km of the first minus the second, mean and 95 % interval (Student's t over the per-trip differences). ");
    md.push_str("A difference counts when its interval excludes 0 and it is at least 1 % of the pair's Wh/km. ");
    md.push_str("A pair counts when the true difference does; a profile ranks it right when its own does, on the same side.\n\n");
    let _ = writeln!(md, "| pair | trips | true | {} |", profiles.join(" | "));
    let _ = writeln!(md, "|---|---|---|{}", "---|".repeat(profiles.len()));
    let mut right = vec![0usize; profiles.len()];
    let mut decisive = 0usize;
    for (i, a) in drivers.iter().enumerate() {
        for b in &drivers[i + 1..] {
            let Some(t) = paired(rows, a, b, "true") else { continue };
            let fmt = |p: &Paired| format!("{:+.1} ± {:.1}", p.mean, p.half_width);
            let mut line = format!("| {a} − {b} | {} | {}{} |", t.trips, fmt(&t), if t.sign() == 0 { " (no difference)" } else { "" });
            decisive += usize::from(t.sign() != 0);
            for (k, prof) in profiles.iter().enumerate() {
                let Some(q) = paired(rows, a, b, prof) else {
                    line.push_str(" – |");
                    continue;
                };
                let verdict = match (t.sign(), q.sign()) {
                    (0, _) => "",
                    (x, y) if x == y => {
                        right[k] += 1;
                        " right"
                    }
                    (_, 0) => " no difference",
                    _ => " **wrong**",
                };
                let _ = write!(line, " {}{verdict} |", fmt(&q));
            }
            let _ = writeln!(md, "{line}");
        }
    }
    let _ = writeln!(md);
    for (k, prof) in profiles.iter().enumerate() {
        let _ = writeln!(md, "- {prof}: ranks {} of {decisive} pairs right", right[k]);
    }
    md
}

/// The per-trip table (one row per trip and profile).
pub fn table(rows: &[TripEval]) -> PolarsResult<DataFrame> {
    let (mut d, mut t, mut p, mut mae, mut rmse, mut whk, mut sig) = (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
    let (mut a95, mut j95, mut km, mut period) = (vec![], vec![], vec![], vec![]);
    let mut terms: [Vec<f64>; 6] = Default::default();
    let (mut duration, mut standing) = (vec![], vec![]);
    let (mut p10, mut p90, mut b10, mut b90) = (vec![], vec![], vec![], vec![]);
    for r in rows {
        for name in PROFILES {
            let m = &r.profiles[name];
            km.push(r.distance_km);
            period.push(r.log_period_s);
            d.push(r.driver.clone());
            t.push(r.trip.clone());
            p.push(name.to_string());
            mae.push(m.mae_kph);
            rmse.push(m.rmse_kph);
            whk.push(m.wh_per_km);
            duration.push(m.duration_s);
            standing.push(m.standing_s);
            let band = super::bands::band(&m.drives_wh_per_km);
            p10.push(band.map_or(f64::NAN, |b| b[0]));
            p90.push(band.map_or(f64::NAN, |b| b[2]));
            let band = super::bands::band(&m.banded_wh_per_km);
            b10.push(band.map_or(f64::NAN, |b| b[0]));
            b90.push(band.map_or(f64::NAN, |b| b[2]));
            for (col, x) in terms.iter_mut().zip(m.terms_wh_per_km) {
                col.push(x);
            }
            sig.push(mean(m.signal_min_kph.iter().cloned()));
            a95.push(quantile(m.abs_a.clone(), 0.95));
            j95.push(quantile(m.abs_jerk.clone(), 0.95));
        }
    }
    let n = d.len();
    let mut columns = vec![
        Column::new("driver_id".into(), d),
        Column::new("trip_id".into(), t),
        Column::new("profile".into(), p),
        Column::new("distance_km".into(), km),
        Column::new("speed_mae_kph".into(), mae),
        Column::new("speed_rmse_kph".into(), rmse),
        Column::new("wh_per_km".into(), whk),
        Column::new("signal_min_speed_kph".into(), sig),
        Column::new("abs_accel_p95_mps2".into(), a95),
        Column::new("abs_jerk_p95_mps3".into(), j95),
        Column::new("log_period_s".into(), period),
        Column::new("duration_s".into(), duration),
        Column::new("standing_s".into(), standing),
        Column::new("drives_p10_wh_per_km".into(), p10),
        Column::new("drives_p90_wh_per_km".into(), p90),
        Column::new("band_p10_wh_per_km".into(), b10),
        Column::new("band_p90_wh_per_km".into(), b90),
    ];
    columns.extend(TERMS.iter().zip(terms).map(|(t, col)| Column::new(format!("{t}_wh_per_km").into(), col)));
    DataFrame::new(n, columns)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_selection_takes_test_trips_and_with_whole_trips_no_pieces() {
        let trip = |name: &str, split| Trip { driver: "d".into(), trip: name.into(), split, item: ItemData::default(), v_true_mps: vec![] };
        let (whole, piece, train) = (trip("t1", Split::Test), trip("t2#1", Split::Test), trip("t3", Split::Train));
        let takes = |sel: Selection| [&whole, &piece, &train].map(|t| sel.takes(t));
        assert_eq!(takes(Selection::default()), [true, true, false]);
        assert_eq!(takes(Selection { whole_trips: true, ..Default::default() }), [true, false, false]);
        assert_eq!(takes(Selection { all_splits: true, ..Default::default() }), [true, true, true]);
        assert_eq!(takes(Selection { all_splits: true, whole_trips: true, ..Default::default() }), [true, false, true]);
        // The validation split instead (what `route-error` measures on): no test trip leaks in.
        let (val, val_piece) = (trip("v1", Split::Validation), trip("v2#1", Split::Validation));
        let val_sel = Selection { validation: true, whole_trips: true, ..Default::default() };
        assert_eq!([&whole, &piece, &train, &val, &val_piece].map(|t| val_sel.takes(t)), [false, false, false, true, false]);
    }

    fn row(driver: &str, trip: &str, true_whk: f64, flat_whk: f64) -> TripEval {
        let m = |w: f64| ProfileMetrics { wh_per_km: w, ..Default::default() };
        let mut profiles = BTreeMap::new();
        profiles.insert("true", m(true_whk));
        profiles.insert("pid", m(flat_whk));
        TripEval { driver: driver.into(), trip: trip.into(), distance_km: 1.0, log_period_s: 1.0, profiles, draws: 1, stops: None }
    }

    /// The mean of the trips' errors weighs a 1 km trip as much as a 9 km
    /// one; the pooled error is the fleet's total energy over its distance.
    /// Over several drives of a trip the errors and the energy are means
    /// (the expected drive), the samples of |a|, |jerk| and the speeds near
    /// signals are pooled: a drive that stopped at a signal and one that
    /// passed it both count.
    #[test]
    fn drives_are_averaged_and_their_samples_pooled() {
        let drive = |mae: f64, wh: f64, near: f64| ProfileMetrics {
            mae_kph: mae,
            rmse_kph: 2.0 * mae,
            wh_per_km: wh,
            terms_wh_per_km: [wh, 0.0, 0.0, 0.0, near, 1.0],
            duration_s: 10.0 * mae,
            standing_s: near,
            drives_wh_per_km: vec![],
            banded_wh_per_km: vec![],
            route_error: None,
            route_error_of: None,
            signal_min_kph: vec![near],
            metres: 100,
            abs_a: vec![mae],
            abs_jerk: vec![wh],
            recorded_base: false,
        };
        let m = mean_of(vec![drive(1.0, 150.0, 0.0), drive(3.0, 170.0, 30.0)]);
        // RMSE over both drives' metres: √((2² + 6²)/2), not the mean of 2 and 6.
        assert_eq!((m.mae_kph, m.wh_per_km, m.metres), (2.0, 160.0, 100));
        assert_eq!((m.terms_wh_per_km, m.duration_s, m.standing_s), ([160.0, 0.0, 0.0, 0.0, 15.0, 1.0], 20.0, 15.0));
        assert_eq!(m.drives_wh_per_km, vec![150.0, 170.0]);
        assert!((m.rmse_kph - 20f64.sqrt()).abs() < 1e-12, "{}", m.rmse_kph);
        assert_eq!((m.signal_min_kph, m.abs_a, m.abs_jerk), (vec![0.0, 30.0], vec![1.0, 3.0], vec![150.0, 170.0]));
        let one = mean_of(vec![drive(1.0, 150.0, 0.0)]);
        assert_eq!((one.mae_kph, one.wh_per_km), (1.0, 150.0));
    }

    /// Standing time is what a time base holds beyond the profile's own
    /// speeds on the floored base: a stop's dwell, none on that base.
    #[test]
    fn standing_is_the_time_beyond_the_floored_base() {
        let d: Vec<f64> = (0..=100).map(f64::from).collect();
        let v: Vec<f64> = d.iter().map(|&x| 5.0 + 0.05 * x).collect();
        let floored = accel_and_time(&d, &v, 0.1).1;
        let mut stood = floored.clone();
        for t in &mut stood[40..] {
            *t += 20.0;
        }
        let score = Scoring { d: &d, truth: &v, from: 0, signals: &[], period_s: 1.0, v_floor_mps: 0.1 };
        assert!(score.standing_s(&v, &floored).abs() < 1e-9);
        assert!((score.standing_s(&v, &stood) - 20.0).abs() < 1e-9);
    }

    #[test]
    fn the_pooled_error_weighs_trips_by_their_distance() {
        let trip = |name: &str, km: f64, true_whk: f64, pid_whk: f64| {
            let profiles = PROFILES
                .iter()
                .map(|&p| (p, ProfileMetrics { wh_per_km: if p == "pid" { pid_whk } else { true_whk }, ..Default::default() }))
                .collect();
            TripEval { driver: "a".into(), trip: name.into(), distance_km: km, log_period_s: 1.0, profiles, draws: 1, stops: None }
        };
        let rows = [trip("short", 1.0, 200.0, 220.0), trip("long", 9.0, 100.0, 100.0)];
        let pid = summarize(&rows)["a"]["pid"];
        assert!((pid[3] - 5.0).abs() < 1e-9, "mean of +10 % and 0 %: {}", pid[3]);
        assert!((pid[8] - (1120.0 / 1100.0 - 1.0) * 100.0).abs() < 1e-9, "pooled: {}", pid[8]);
        let md = report(&rows, "");
        assert!(md.contains("| a | pid | 2 |") && md.contains("| +5.0 % |") && md.contains("| +1.8 % |"), "{md}");
    }

    #[test]
    fn differences_are_paired_over_common_trips_and_must_clear_the_noise() {
        // Driver a uses 5 Wh/km more than b on each of 12 common routes,
        // with ±1 of trip-to-trip wobble; routes vary by ±40 between them.
        let mut rows = Vec::new();
        for t in 0..12 {
            let base = 150.0 + 40.0 * ((t * 7 % 5) as f64 - 2.0);
            let wobble = if t % 2 == 0 { 1.0 } else { -1.0 };
            rows.push(row("a", &format!("t{t}"), base + 5.0 + wobble, base));
            rows.push(row("b", &format!("t{t}"), base, base));
        }
        // A trip only a drove does not count.
        rows.push(row("a", "solo", 900.0, 900.0));
        let d = paired(&rows, "a", "b", "true").unwrap();
        assert_eq!(d.trips, 12);
        assert!((d.mean - 5.0).abs() < 1e-9, "{d:?}");
        assert!(d.half_width > 0.3 && d.half_width < 1.0, "{d:?}");
        assert_eq!(d.sign(), 1);
        assert_eq!(paired(&rows, "b", "a", "true").unwrap().sign(), -1);
        // The same profile for both drivers: no difference, so it cannot rank.
        let flat = paired(&rows, "a", "b", "pid").unwrap();
        assert_eq!((flat.mean, flat.sign()), (0.0, 0));
        // Unpaired, the route-to-route spread (±40) would swamp the 5.
        assert!(paired(&rows, "a", "nobody", "true").is_none());
        let md = paired_report(&rows);
        assert!(md.contains("| a − b | 12 | +5.0 ±"), "{md}");
        assert!(md.contains("- pid: ranks 0 of 1 pairs right"), "{md}");
        // Noise larger than the difference: no decisive pair.
        let noisy: Vec<TripEval> = (0..6)
            .flat_map(|t| {
                let w = if t % 2 == 0 { 30.0 } else { -28.0 };
                [row("a", &format!("t{t}"), 150.0 + w, 0.0), row("b", &format!("t{t}"), 150.0, 0.0)]
            })
            .collect();
        assert_eq!(paired(&noisy, "a", "b", "true").unwrap().sign(), 0);
        // A steady difference below 1 % of the level does not count either.
        let tiny: Vec<TripEval> = (0..8)
            .flat_map(|t| [row("a", &format!("t{t}"), 150.9 + 0.01 * t as f64, 0.0), row("b", &format!("t{t}"), 150.0, 0.0)])
            .collect();
        let d = paired(&tiny, "a", "b", "true").unwrap();
        assert!(d.half_width < 0.1 && d.mean > 0.9, "{d:?}");
        assert_eq!(d.sign(), 0);
    }
}
