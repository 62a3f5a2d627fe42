//! Uncertainty bands: an interval on a profile's Wh/km and SOC at arrival
//! from what actually varies between two drives of the same route — whether
//! the driver stops at each traffic signal, how long they stand, the
//! auxiliary load and the payload — instead of one number.
//!
//! Reads  `grid.distance_m` (m), `grid.traffic_signal` (bool), `grid.lat`,
//!        `grid.lon` (deg, they seed the draws), `grid.grade` (rise/run),
//!        and the judged profile: for `profile: pid` the grid's
//!        `v_track_mps` (m/s) and `limit_type` (the PID is rerun without its
//!        signal stops), otherwise `P.v_pass_mps` (m/s, per metre: the
//!        driver stage's profile before it drew the driver's stops; the
//!        draws place them, so `P` itself stays one drive with its own)
//!        and `P.v_pass_ref_mps` (m/s: the same at the reference cutoff,
//!        which the stop probabilities are read off).
//! Writes frame `soc_band`, one row per `band_m` of the route: `distance_m`
//!        (m, the end of the stretch), `soc_p10, soc_p50, soc_p90` (0–1);
//!        and on P's summary `wh_per_km_p10/p50/p90`, `soc_end_p10/p50/p90`
//!        and their means `wh_per_km_mean`, `soc_end_mean` (the expected
//!        consumption; each draw's energy on the grid, its standing adding
//!        time, not distance: [`on_grid`]).
//!
//! Each of `draws` draws: every signal is a stop with probability
//! `signal_stop_share` spread over the route's signals by the profile's own
//! slowdown at each (`stops::signal_shares`; the mean is the share, or, for a
//! driver with a fitted `dip_rate`, as often as the model's dips there say), braking into it (at `stop_peak_ratio` ×
//! `stop_decel_mps2` at its height, easing off below `stop_ease_mps`), pulling away
//! at `stop_accel_mps2`, each stop's rates spread by `stop_decel_log_sd` and `stop_accel_log_sd`, standing a uniform 0–2× `dwell_s`) — with
//! `stops: driver` (the default) the item's driver's own share, braking,
//! pulling away and standing time as learned from their trips (`bev-batch
//! stops`, in the model) where the model holds them — the auxiliary
//! load is normal about the vehicle's with s.d. `aux_sd_w` (≥ 0), the
//! payload uniform in 0–`payload_max_kg`. The draws are seeded by `seed`
//! and the route's grid (length and first point) only, so the bands do not
//! depend on `--jobs` or plan order, and every driver and vehicle on a route
//! meets the same signals red (paired comparisons).
//!
//! With `route_error: driver` (the default) each draw also draws the
//! driver model's own error on a route: its Wh/km (and the energy behind
//! its SOC) × a log-normal factor of s.d. the model's
//! `bev_batch.route_error` at the route's length (`bev-batch route-error`:
//! how far the driver's validation trips landed from the expected drive
//! beyond the drives' own spread; a fine-tuned model not measured yet
//! draws the one of the model it started from,
//! `bev_batch.route_error_prior`; none for `profile: pid` or a model
//! without either), the factors scaled so that the draws' mean Wh/km is the
//! drives' (`wh_per_km_mean` does not move). The stops alone
//! say how much which lights are red moves a trip; the route error is what
//! the model does not know about the route. The summary's
//! `route_error_rel_sd` says which was drawn. Every driver on a route
//! draws the same z's, as they meet the same lights: the models' per-trip
//! errors on a route move together (r 0.50–0.87 with the other personas'
//! mean, docs/driver-training.md, "Whose error it is"). With `ensemble:
//! true` the route error, measured on the model alone, already holds what
//! the members disagree on: only the rest of it is drawn, σ² less the
//! members' (s.d. / mean)².
//!
//! With `ensemble: true` the model's own uncertainty is drawn too: the
//! stage reads the driver stage's frame `ensemble` (`member`, `speed_mps`
//! and `speed_ref_mps` m/s per metre; the driver stage needs `ensemble: true` and each driver
//! `ensemble:` models, other restarts of its training) and draw k starts
//! from member k mod M's profile instead of P's, so every member weighs the
//! same. It also writes `model_members_n` and `wh_per_km_model_sd`, the
//! spread of the members' own Wh/km with nothing else drawn.

use polars::prelude::*;
use serde::Deserialize;

use super::driver::time_with_standing;
use super::energy::{route_temperature, EnergyParams};
use super::energy::{simulate_on_grid, EnergyTrace};
use super::features::GRID;
use super::kinematics::Intervals;
use super::pid::PidStageParams;
use super::{ColumnSpec, DType, Scope, StageContext, StageError};
use crate::driver::stops::{apply_shares, draw, normal, signal_metres, signal_shares, StopBehaviour};
use crate::dynamics::lut::RequiredDistance;
use crate::frames::EnergySummary;
use crate::frames::{Insight, ItemData, ENSEMBLE};
use crate::vehicle::Vehicle;
use crate::yaml::NodePath;

pub use crate::frames::SOC_BAND;
/// Per-metre profiles cross a standing metre at this speed (the driver stage's floor), m/s.
const V_FLOOR_MPS: f64 = 0.1;

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UncertaintyParams {
    /// `predicted` (the driver's per-metre profile) or `pid`.
    pub profile: String,
    pub draws: usize,
    pub seed: u64,
    /// Where the stop behaviour comes from: the driver's model (learned),
    /// else these parameters; or always these parameters.
    pub stops: StopSource,
    /// Probability of stopping at a traffic signal (0–1). The recorded
    /// SUMO drivers stop at 30–41 % of them (docs/driver-models.md).
    pub signal_stop_share: f64,
    pub stop_decel_mps2: f64,
    pub stop_accel_mps2: f64,
    /// Mean standing time per stop, s.
    pub dwell_s: f64,
    /// How long braking takes to build up into a stop, and pulling away to
    /// taper out of it, s (a learned driver's `brake_onset_s` and
    /// `pull_taper_s`; the defaults are the generic model's, the average
    /// of the shipped personas'). 0: the envelopes meet the profile at a
    /// corner, their acceleration turning in one sample.
    pub stop_onset_s: f64,
    pub stop_taper_s: f64,
    /// How a parameter stop brakes (a learned driver's `brake_peak_mps2`
    /// and `brake_ease_mps`, `stops::Envelope`): at `stop_peak_ratio` ×
    /// `stop_decel_mps2` at its height, easing off below `stop_ease_mps` to
    /// 0 at the line (1.35 and 4.0 m/s by default: the shipped personas'
    /// peaks are 1.34–1.36× their 5–30 m rates, their easing speeds 3.8–4.1
    /// m/s). 0 (either): braking at `stop_decel_mps2` down to 0.
    pub stop_peak_ratio: f64,
    pub stop_ease_mps: f64,
    /// How much a parameter stop's braking and pulling away differ from
    /// stop to stop, σ of ln(rate) (a learned driver's `decel_log_sd`,
    /// `accel_log_sd`; the defaults, 0.19 and 0.24, are the shipped
    /// personas', one driver's spread). 0: every stop alike.
    pub stop_decel_log_sd: f64,
    pub stop_accel_log_sd: f64,
    /// Standard deviation of the auxiliary load, W.
    pub aux_sd_w: f64,
    /// Payload beyond the vehicle's mass, drawn uniformly in 0–this, kg.
    pub payload_max_kg: f64,
    /// Length of the stretches of the SOC band, m.
    pub band_m: f64,
    /// Spread the draws over the driver model's ensemble (frame `ensemble`).
    pub ensemble: bool,
    /// Draw the driver model's route error too (`driver`: the model's
    /// `bev_batch.route_error`, else its `bev_batch.route_error_prior`, none
    /// without either) or not (`none`).
    pub route_error: RouteErrorSource,
    /// The pipeline's `pid` stage (copied in by the config compiler).
    #[serde(skip)]
    pub pid: PidStageParams,
}

impl Default for UncertaintyParams {
    fn default() -> Self {
        UncertaintyParams {
            profile: "predicted".into(),
            draws: 100,
            seed: 0,
            stops: StopSource::Driver,
            signal_stop_share: 0.4,
            stop_decel_mps2: 1.5,
            stop_accel_mps2: 1.2,
            dwell_s: 20.0,
            stop_onset_s: 2.4,
            stop_taper_s: 5.8,
            stop_peak_ratio: 1.35,
            stop_ease_mps: 4.0,
            stop_decel_log_sd: 0.19,
            stop_accel_log_sd: 0.24,
            aux_sd_w: 150.0,
            payload_max_kg: 300.0,
            band_m: 100.0,
            ensemble: false,
            route_error: RouteErrorSource::Driver,
            pid: PidStageParams::default(),
        }
    }
}

/// `stops:` of the uncertainty stage.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StopSource {
    /// The item's driver's learned stops where its model has them, else the parameters.
    Driver,
    /// The stage's parameters for every driver.
    Parameters,
}

/// `route_error:` of the uncertainty stage.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RouteErrorSource {
    /// The item's driver model's, where it holds one (`bev_batch.route_error`,
    /// else the prior it was fine-tuned with: `Contract::drawn_route_error`).
    Driver,
    /// None: the band is the drives' alone.
    None,
}

impl UncertaintyParams {
    /// The relative s.d. of the route error the draws multiply Wh/km by
    /// ([`route_error_factors`]) on a route of `km`: the driver model's
    /// `learned` one at that length (`RouteError::rel_sd_at`) for a model's
    /// profile, 0 for the PID's, with `route_error: none` or without one.
    pub fn route_sd(&self, learned: Option<&crate::driver::contract::RouteError>, km: f64) -> f64 {
        match (self.route_error, learned) {
            (RouteErrorSource::Driver, Some(r)) if self.profile != "pid" => r.rel_sd_at(km),
            _ => 0.0,
        }
    }

    /// The stop behaviour the draws use for a driver with `learned` stops.
    pub fn behaviour(&self, learned: Option<&StopBehaviour>) -> StopBehaviour {
        match (self.stops, learned) {
            (StopSource::Driver, Some(b)) => b.clone(),
            _ => StopBehaviour {
                brake_onset_s: Some(self.stop_onset_s).filter(|&t| t > 0.0),
                pull_taper_s: Some(self.stop_taper_s).filter(|&t| t > 0.0),
                brake_peak_mps2: Some(self.stop_peak_ratio * self.stop_decel_mps2)
                    .filter(|_| self.stop_peak_ratio > 0.0 && self.stop_ease_mps > 0.0),
                brake_ease_mps: Some(self.stop_ease_mps).filter(|&v| v > 0.0 && self.stop_peak_ratio > 0.0),
                decel_log_sd: Some(self.stop_decel_log_sd).filter(|&x| x > 0.0),
                accel_log_sd: Some(self.stop_accel_log_sd).filter(|&x| x > 0.0),
                ..StopBehaviour::new(0, self.signal_stop_share, self.stop_decel_mps2, self.stop_accel_mps2, self.dwell_s)
            },
        }
    }
}

impl super::Stage for UncertaintyParams {
    fn scope(&self) -> Scope {
        Scope::Item
    }

    fn check(&self) -> Vec<(NodePath, String)> {
        let r = NodePath::root();
        let mut e = Vec::new();
        if !(2..=100_000).contains(&self.draws) {
            e.push((r.key("draws"), format!("expected 2–100000 draws, found {}", self.draws)));
        }
        if !(0.0..=1.0).contains(&self.signal_stop_share) {
            e.push((r.key("signal_stop_share"), format!("expected a share in [0, 1], found {}", self.signal_stop_share)));
        }
        for (k, v, lo, hi) in [
            ("stop_decel_mps2", self.stop_decel_mps2, 0.1, 10.0),
            ("stop_accel_mps2", self.stop_accel_mps2, 0.1, 10.0),
            ("dwell_s", self.dwell_s, 0.0, 600.0),
            ("stop_onset_s", self.stop_onset_s, 0.0, crate::driver::stops::RAMP_MAX_S),
            ("stop_taper_s", self.stop_taper_s, 0.0, crate::driver::stops::RAMP_MAX_S),
            ("stop_peak_ratio", self.stop_peak_ratio, 0.0, 3.0),
            ("stop_ease_mps", self.stop_ease_mps, 0.0, crate::driver::stops::EASE_MAX_MPS),
            ("stop_decel_log_sd", self.stop_decel_log_sd, 0.0, crate::driver::stops::LOG_SD_MAX),
            ("stop_accel_log_sd", self.stop_accel_log_sd, 0.0, crate::driver::stops::LOG_SD_MAX),
            ("aux_sd_w", self.aux_sd_w, 0.0, 10_000.0),
            ("payload_max_kg", self.payload_max_kg, 0.0, 50_000.0),
            ("band_m", self.band_m, 1.0, 100_000.0),
        ] {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                e.push((r.key(k), format!("expected {lo}–{hi}, found {v}")));
            }
        }
        if self.ensemble && self.profile == "pid" {
            e.push((r.key("ensemble"), "the PID profile has no model ensemble: `ensemble: true` needs `profile: predicted`".into()));
        }
        e
    }

    fn reads(&self) -> Vec<ColumnSpec> {
        let mut r = vec![
            ColumnSpec::f64(GRID, "distance_m", "m"),
            ColumnSpec::new(GRID, "traffic_signal", DType::Bool, "-"),
            ColumnSpec::f64(GRID, "lat", "deg"),
            ColumnSpec::f64(GRID, "lon", "deg"),
            ColumnSpec::f64(GRID, "grade", "rise/run"),
        ];
        if self.profile == "pid" {
            r.push(ColumnSpec::f64(GRID, "v_track_mps", "m/s"));
            r.push(ColumnSpec::new(GRID, "limit_type", DType::I64, "1-3"));
        } else {
            r.push(ColumnSpec::f64(&self.profile, "v_pass_mps", "m/s"));
            r.push(ColumnSpec::f64(&self.profile, "v_pass_ref_mps", "m/s"));
        }
        if self.ensemble {
            r.push(ColumnSpec::new(ENSEMBLE, "member", DType::I64, "-"));
            r.push(ColumnSpec::f64(ENSEMBLE, "speed_mps", "m/s"));
            r.push(ColumnSpec::f64(ENSEMBLE, "speed_ref_mps", "m/s"));
        }
        r
    }

    fn writes(&self) -> Vec<ColumnSpec> {
        let mut w = vec![ColumnSpec::f64(SOC_BAND, "distance_m", "m")];
        w.extend(["soc_p10", "soc_p50", "soc_p90"].map(|n| ColumnSpec::f64(SOC_BAND, n, "1")));
        w
    }

    fn run(&self, ctx: &StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
        run(self, ctx, item)
    }
}

/// The `q`-quantile of sorted `v` (linear between order statistics).
pub fn quantile(v: &[f64], q: f64) -> f64 {
    let x = q * (v.len() - 1) as f64;
    let (i, f) = (x.floor() as usize, x - x.floor());
    if i + 1 < v.len() {
        v[i] + f * (v[i + 1] - v[i])
    } else {
        v[v.len() - 1]
    }
}

/// One route's inputs to the draws: the per-metre profiles without signal
/// stops (one, or one per ensemble member: draw k starts from profile
/// k mod their number), the metres of the signals, grade per metre.
pub struct Base<'a> {
    pub distance_m: &'a [f64],
    pub v_mps: &'a [Vec<f64>],
    /// Per profile of `v_mps`, the one its stop probabilities are read off:
    /// the model's pass profile at the reference cutoff
    /// (`Prediction::v_ref_mps`), so how often the driver stops does not
    /// follow the driver stage's `cutoff_per_m`; the PID's is its own.
    pub v_ref_mps: &'a [Vec<f64>],
    pub signals: &'a [usize],
    pub grade: &'a [f64],
}

/// One drawn drive of a route: the speed per metre (m/s) with the draw's
/// signal stops in it and its time base (s), standing included.
pub struct Drive {
    pub v_mps: Vec<f64>,
    pub time_s: Vec<f64>,
    /// The standing in that time base, s: the draw's dwells at its stops.
    pub standing_s: f64,
}

/// Draw `k` of the stage's draws seeded by `seed`: the drive (the signals
/// stopped at with `stops`' share, braking and pulling away, each stop
/// standing a uniform 0–2× its dwell) and the vehicle it is driven with
/// (the auxiliary load and payload drawn); the time base from Δs / v̄
/// floored at `v_floor_mps` (the driver stage's). `shares`: each profile's
/// per-signal stop probabilities ([`member_shares`], made once for all the
/// draws). `evaluate` scores the same drives, without the vehicle
/// ([`drive_only`]).
#[allow(clippy::too_many_arguments)]
pub fn drive(
    p: &UncertaintyParams,
    stops: &StopBehaviour,
    veh: &Vehicle,
    b: &Base<'_>,
    shares: &[Vec<f64>],
    seed: u64,
    k: usize,
    v_floor_mps: f64,
) -> (Drive, Vehicle) {
    let (_, u) = streams(seed, k);
    let mut car = veh.clone();
    car.aux_power_w = (car.aux_power_w + p.aux_sd_w * normal(u(1), u(2))).max(0.0);
    car.mass_kg += p.payload_max_kg * u(3);
    (drive_only(stops, b, shares, seed, k, v_floor_mps), car)
}

/// The `n` draws' factors on Wh/km for a model whose route error is
/// `rel_sd` (relative s.d., `bev_batch.route_error`): draw k's exp(σ·z_k),
/// z_k a standard normal of its streams (within ±4), all divided by their
/// mean, so that the draws' expected consumption is the drives' whatever
/// the draws (100 factors' own mean strays by σ/10, which moved a route's
/// `wh_per_km_mean` by up to a point); all 1 for σ = 0. Log-normal, not
/// 1 + σ·z: never negative, and a trip's error is relative.
fn route_error_factors(rel_sd: f64, seed: u64, n: usize) -> Vec<f64> {
    if rel_sd.is_nan() || rel_sd <= 0.0 || n == 0 {
        return vec![1.0; n];
    }
    let f: Vec<f64> = (0..n)
        .map(|k| {
            let (_, u) = streams(seed, k);
            (rel_sd * normal(u(4), u(5)).clamp(-4.0, 4.0)).exp()
        })
        .collect();
    let mean = f.iter().sum::<f64>() / n as f64;
    f.iter().map(|x| x / mean).collect()
}

/// Draw `k`'s seed and its uniform streams: the signals' draws (the seed),
/// then 6 more (the dwell, the auxiliaries' two normals, the payload, the
/// route error's two).
fn streams(seed: u64, k: usize) -> (u64, impl Fn(u64) -> f64) {
    let s = seed ^ (k as u64).wrapping_mul(0xA24B_AED4_963E_E407);
    (s, move |j: u64| draw(s, 1_000_000 + j))
}

/// Draw `k`'s drive alone ([`drive`] without the vehicle): what `evaluate`
/// scores.
pub fn drive_only(stops: &StopBehaviour, b: &Base<'_>, shares: &[Vec<f64>], seed: u64, k: usize, v_floor_mps: f64) -> Drive {
    let (s, u) = streams(seed, k);
    let this = StopBehaviour { signals: b.signals.len(), dwell_s: stops.dwell_s * 2.0 * u(0), ..stops.clone() };
    let m = k % b.v_mps.len();
    let mut v = b.v_mps[m].clone();
    let (standing, _) = apply_shares(&mut v, b.signals, &shares[m], &this, s);
    let (_, time_s) = time_with_standing(b.distance_m, &v, &standing, v_floor_mps);
    Drive { v_mps: v, time_s, standing_s: standing.iter().sum() }
}

/// Each of `b`'s profiles' per-signal stop probabilities for a driver
/// of behaviour `stops` (`stops::signal_shares`): the same for every draw
/// on that profile.
pub fn member_shares(b: &Base<'_>, stops: &StopBehaviour) -> Vec<Vec<f64>> {
    b.v_ref_mps.iter().map(|v| signal_shares(v, b.signals, stops)).collect()
}

/// Energy of a drive on the route's grid: its standing adds time, not
/// distance (as the `kinematics` stage evaluates a profile on the grid).
/// Integrating v̄·dt instead drives on at half the speed of the metre
/// before each stop for the whole dwell, ~17 m per 20 s stop, which
/// lowered every draw's Wh/km by that distance.
pub fn on_grid(veh: &Vehicle, d: &Drive, b: &Base<'_>, p: &EnergyParams) -> Result<(Intervals, EnergyTrace, EnergySummary), String> {
    simulate_on_grid(veh, p, &d.time_s, &d.v_mps, b.grade, Some(b.distance_m), None)
}

/// The seed of a route's draws: the stage's `seed` and the route's grid
/// (its length `n` and first point) only, not the driver, so every driver
/// and vehicle on a route meets the same signals red.
pub fn route_seed(seed: u64, n: usize, first: (f64, f64)) -> u64 {
    seed ^ crate::driver::stops::seed("uncertainty", n, first)
}

/// Per draw: (Wh/km, SOC at arrival, SOC at the end of each band), with
/// the signals stopped at as `stops` does, at `shares` ([`member_shares`]),
/// and the model's route error of relative s.d. `route_sd` drawn
/// ([`route_error_scaled`]: the draw's energy, and so the SOC it takes,
/// × its factor).
#[allow(clippy::too_many_arguments)]
pub fn draws(
    p: &UncertaintyParams,
    stops: &StopBehaviour,
    veh: &Vehicle,
    b: &Base<'_>,
    shares: &[Vec<f64>],
    seed: u64,
    soc_start: f64,
    route_sd: f64,
) -> Result<Vec<(f64, f64, Vec<f64>)>, String> {
    let energy = EnergyParams { soc_start, ..EnergyParams::default() };
    let len = b.distance_m.last().copied().unwrap_or(0.0);
    let bands = (len / p.band_m).ceil().max(1.0) as usize;
    let mut out = Vec::with_capacity(p.draws);
    for k in 0..p.draws {
        let (drive, car) = drive(p, stops, veh, b, shares, seed, k, V_FLOOR_MPS);
        let (_, trace, summary) = on_grid(&car, &drive, b, &energy)?;
        // SOC at the end of each band, by the grid's distance (per-metre rows).
        let soc_at: Vec<f64> = (1..=bands)
            .map(|j| {
                let d = (j as f64 * p.band_m).min(len);
                let i = b.distance_m.partition_point(|&x| x < d).min(trace.soc.len() - 1);
                trace.soc[i]
            })
            .collect();
        out.push((summary.wh_per_km.unwrap_or(f64::NAN), summary.soc_end, soc_at));
    }
    let wh: Vec<f64> = out.iter().map(|o| o.0).collect();
    let factors = route_error_scaled(&wh, route_sd, seed);
    for (o, f) in out.iter_mut().zip(factors) {
        // The SOC the draw's energy takes, × the route error's factor,
        // within the battery's window as the energy stage keeps it.
        let soc = |s: f64| (soc_start - (soc_start - s) * f).clamp(energy.soc_min, energy.soc_max);
        o.0 *= f;
        o.1 = soc(o.1);
        o.2.iter_mut().for_each(|s| *s = soc(*s));
    }
    Ok(out)
}

/// The route error's factors for draws of Wh/km `wh` ([`route_error_factors`]),
/// scaled so that Σ w·f = Σ w: the draws' expected consumption is the
/// drives' exactly. With factors of mean 1 alone it moved by how they
/// happened to pair with the drives (up to 0.23 % on the demo's 0.9 km
/// urban route, whose drives spread by 12 %).
pub fn route_error_scaled(wh: &[f64], rel_sd: f64, seed: u64) -> Vec<f64> {
    let f = route_error_factors(rel_sd, seed, wh.len());
    let (sum, weighed) = wh.iter().zip(&f).fold((0.0, 0.0), |(s, t), (w, f)| (s + w, t + w * f));
    let c = sum / weighed;
    if c.is_finite() && c > 0.0 {
        f.iter().map(|x| x * c).collect()
    } else {
        f
    }
}

/// The members' per-metre profiles (`column` of frame `ensemble`, member 0
/// first), each checked to cover the grid's `n` metres.
fn members(item: &ItemData, column: &str, n: usize) -> Result<Vec<Vec<f64>>, StageError> {
    let (member, speed) = (item.i64s(ENSEMBLE, "member")?, item.f64s(ENSEMBLE, column)?);
    let mut out: Vec<Vec<f64>> = Vec::new();
    for (&m, &v) in member.iter().zip(&speed) {
        let m = usize::try_from(m).map_err(|_| StageError::Invalid(format!("`{ENSEMBLE}.member` is {m}")))?;
        if m >= out.len() {
            out.resize_with(m + 1, Vec::new);
        }
        out[m].push(v);
    }
    match out.iter().enumerate().find(|(_, v)| v.len() != n) {
        _ if out.is_empty() => Err(StageError::Invalid(format!("frame `{ENSEMBLE}` is empty"))),
        Some((k, v)) => Err(StageError::Invalid(format!("ensemble member {k} has {} metres, the grid {n}", v.len()))),
        None => Ok(out),
    }
}

/// The route error (relative s.d.) left to draw beside an ensemble whose
/// members' Wh/km have mean and s.d. `spread`: √(σ² − (s.d./mean)²), at
/// least 0; σ itself without an ensemble. The route error was measured on
/// the model alone, so it already holds what the members disagree on.
fn beyond_members(route_sd: f64, spread: Option<(f64, f64)>) -> f64 {
    match spread {
        Some((mean, sd)) if mean > 0.0 && sd.is_finite() => (route_sd * route_sd - (sd / mean).powi(2)).max(0.0).sqrt(),
        _ => route_sd,
    }
}

/// The members' mean Wh/km on the vehicle as it is, with no stops drawn,
/// and its standard deviation (n − 1; 0 for one member): the model
/// ensemble's spread alone.
fn model_spread(veh: &Vehicle, b: &Base<'_>, soc_start: f64) -> Result<(f64, f64), String> {
    let energy = EnergyParams { soc_start, ..EnergyParams::default() };
    let none = vec![0.0; b.distance_m.len()];
    let mut w = Vec::with_capacity(b.v_mps.len());
    for v in b.v_mps {
        let (_, t) = time_with_standing(b.distance_m, v, &none, V_FLOOR_MPS);
        let drive = Drive { v_mps: v.clone(), time_s: t, standing_s: 0.0 };
        w.push(on_grid(veh, &drive, b, &energy)?.2.wh_per_km.unwrap_or(f64::NAN));
    }
    if w.len() < 2 {
        return Ok((w.first().copied().unwrap_or(f64::NAN), 0.0));
    }
    Ok(mean_sd(&w))
}

/// The mean of `v` and its standard deviation (n − 1; NaN below two).
pub fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    (mean, (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt())
}

pub fn run(p: &UncertaintyParams, ctx: &StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
    let d = item.f64s(GRID, "distance_m")?;
    let grade = item.f64s(GRID, "grade")?;
    let signals = signal_metres(&item.bools(GRID, "traffic_signal")?);
    let (lat, lon) = (item.f64s(GRID, "lat")?, item.f64s(GRID, "lon")?);
    let (v, v_ref) = if p.profile == "pid" {
        let (track, ty) = (item.f64s(GRID, "v_track_mps")?, item.i64s(GRID, "limit_type")?);
        let sig = item.bools(GRID, "traffic_signal")?;
        // The PID without its signal stops: the draws put them back.
        let stop: Vec<bool> = ty.iter().zip(&sig).map(|(&t, &s)| t == 3 && !s).collect();
        let lut = ctx.pid_tables.get(&RequiredDistance::key(&p.pid.pid)).ok_or_else(|| {
            StageError::Invalid("internal error (please report): no required-distance table was built for the uncertainty's PID".into())
        })?;
        let r = crate::dynamics::command::simulate(
            &p.pid.pid,
            lut,
            &crate::dynamics::command::RouteInput { v_track_mps: &track, stop: &stop },
            p.pid.sample_dt_s,
        )
        .map_err(|m| StageError::Invalid(format!("PID: {m}")))?;
        (r.v_mps.clone(), r.v_mps)
    } else {
        (item.f64s(&p.profile, "v_pass_mps")?, item.f64s(&p.profile, "v_pass_ref_mps")?)
    };
    if v.len() != d.len() || v_ref.len() != d.len() {
        return Err(StageError::Invalid(format!(
            "profile `{}` has {} rows, the grid {}: the uncertainty stage needs a per-metre profile (`predicted` or `pid`)",
            p.profile,
            v.len(),
            d.len()
        )));
    }
    let veh = ctx
        .vehicle
        .ok_or_else(|| StageError::Invalid("the uncertainty stage needs a vehicle".into()))?
        .at_ambient(route_temperature(item)?);
    let soc_start = item.summaries.get(&p.profile).map_or(EnergyParams::default().soc_start, |s| s.soc_start);
    let seed = route_seed(p.seed, d.len(), (lat.first().copied().unwrap_or(0.0), lon.first().copied().unwrap_or(0.0)));
    let (profiles, refs) =
        if p.ensemble { (members(item, "speed_mps", d.len())?, members(item, "speed_ref_mps", d.len())?) } else { (vec![v], vec![v_ref]) };
    let base = Base { distance_m: &d, v_mps: &profiles, v_ref_mps: &refs, signals: &signals, grade: &grade };
    let stops = p.behaviour(ctx.driver_stops);
    let shares = member_shares(&base, &stops);
    let spread = if p.ensemble {
        Some(model_spread(&veh, &base, soc_start).map_err(|m| StageError::Invalid(format!("ensemble of `{}`: {m}", p.profile)))?)
    } else {
        None
    };
    let learned = ctx.driver_route_error.map(|r| r.0);
    let route_sd = beyond_members(p.route_sd(learned, d.last().copied().unwrap_or(0.0) / 1000.0), spread);
    let of_prior = route_sd > 0.0 && ctx.driver_route_error.is_some_and(|r| r.1.is_some());
    let out = draws(p, &stops, &veh, &base, &shares, seed, soc_start, route_sd)
        .map_err(|m| StageError::Invalid(format!("uncertainty of `{}`: {m}", p.profile)))?;
    let sorted = |mut x: Vec<f64>| {
        x.sort_by(f64::total_cmp);
        x
    };
    let wpk = sorted(out.iter().map(|o| o.0).collect());
    let soc = sorted(out.iter().map(|o| o.1).collect());
    let bands = out[0].2.len();
    let len = d.last().copied().unwrap_or(0.0);
    let mut cols: [Vec<f64>; 4] = Default::default();
    for j in 0..bands {
        let at = sorted(out.iter().map(|o| o.2[j]).collect());
        cols[0].push(((j + 1) as f64 * p.band_m).min(len));
        cols[1].push(quantile(&at, 0.1));
        cols[2].push(quantile(&at, 0.5));
        cols[3].push(quantile(&at, 0.9));
    }
    let [dist, p10, p50, p90] = cols;
    let df = DataFrame::new(
        bands,
        vec![
            Column::new("distance_m".into(), dist),
            Column::new("soc_p10".into(), p10),
            Column::new("soc_p50".into(), p50),
            Column::new("soc_p90".into(), p90),
        ],
    )
    .map_err(|e| StageError::Invalid(e.to_string()))?;
    item.frames.insert(SOC_BAND.into(), df);
    if let Some(s) = item.summaries.get_mut(&p.profile) {
        for (k, q) in [(Insight::WhPerKmP10, 0.1), (Insight::WhPerKmP50, 0.5), (Insight::WhPerKmP90, 0.9)] {
            s.insights.insert(k, quantile(&wpk, q));
        }
        for (k, q) in [(Insight::SocEndP10, 0.1), (Insight::SocEndP50, 0.5), (Insight::SocEndP90, 0.9)] {
            s.insights.insert(k, quantile(&soc, q));
        }
        // The expectation beside the percentiles: what a route costs on
        // average over what varies (a fleet's total is the sum of these).
        let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
        s.insights.insert(Insight::WhPerKmMean, mean(&wpk));
        s.insights.insert(Insight::SocEndMean, mean(&soc));
        // The share this route's draws stop at on average: the driver's,
        // or, with a fitted dip rate, what the model's dips here give.
        let probs: Vec<f64> = shares.concat();
        let route_share = if probs.is_empty() { stops.stop_share } else { probs.iter().sum::<f64>() / probs.len() as f64 };
        s.insights.insert(Insight::SignalStopShare, route_share);
        s.insights.insert(Insight::ModelMembersN, profiles.len() as f64);
        s.insights.insert(Insight::RouteErrorRelSd, route_sd);
        s.insights.insert(Insight::RouteErrorPrior, if of_prior { 1.0 } else { 0.0 });
        if let Some((_, sd)) = spread {
            s.insights.insert(Insight::WhPerKmModelSd, sd);
        }
    } else {
        return Err(StageError::Invalid(format!(
            "no energy summary of profile `{}`: the uncertainty stage needs an energy stage for it upstream",
            p.profile
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vehicle::preset_text;

    fn leaf() -> Vehicle {
        serde_norway::from_str(preset_text("nissan_leaf_2016").unwrap()).unwrap()
    }

    /// 2 km at 13 m/s with a signal every 250 m.
    fn run_with(p: &UncertaintyParams, seed: u64) -> Vec<(f64, f64, Vec<f64>)> {
        let d: Vec<f64> = (0..2000).map(|i| i as f64).collect();
        let mut v = vec![13.0; 2000];
        v[0] = 0.0;
        let signals: Vec<usize> = (250..1900).step_by(250).collect();
        let grade = vec![0.0; 2000];
        let (b, vs) = (p.behaviour(None), [v]);
        let base = Base { distance_m: &d, v_mps: &vs, v_ref_mps: &vs, signals: &signals, grade: &grade };
        draws(p, &b, &leaf(), &base, &member_shares(&base, &b), seed, 0.95, 0.0).unwrap()
    }

    fn wpk(o: &[(f64, f64, Vec<f64>)]) -> Vec<f64> {
        let mut w: Vec<f64> = o.iter().map(|x| x.0).collect();
        w.sort_by(f64::total_cmp);
        w
    }

    #[test]
    fn the_route_error_widens_the_band_about_the_same_mean() {
        // Nothing but the route error varies: 2 000 draws of one drive.
        let fixed = UncertaintyParams { signal_stop_share: 0.0, aux_sd_w: 0.0, payload_max_kg: 0.0, draws: 2000, ..Default::default() };
        let d: Vec<f64> = (0..2000).map(|i| i as f64).collect();
        let (vs, grade) = ([vec![13.0; 2000]], vec![0.0; 2000]);
        let base = Base { distance_m: &d, v_mps: &vs, v_ref_mps: &vs, signals: &[], grade: &grade };
        let b = fixed.behaviour(None);
        let at = |sd: f64| draws(&fixed, &b, &leaf(), &base, &member_shares(&base, &b), 3, 0.95, sd).unwrap();
        let at_soc = |soc: f64| draws(&fixed, &b, &leaf(), &base, &member_shares(&base, &b), 3, soc, 0.3).unwrap();
        let (none, some) = (at(0.0), at(0.08));
        let w0 = none[0].0;
        assert!(none.iter().all(|o| (o.0 - w0).abs() < 1e-9), "no route error, no spread");
        let w: Vec<f64> = some.iter().map(|o| o.0 / w0).collect();
        let (mean, sd) = mean_sd(&w);
        // Drives that differ: the expected consumption is still theirs exactly.
        let wh: Vec<f64> = (0..100).map(|k| 150.0 + (k % 7) as f64 * 5.0).collect();
        let f = route_error_scaled(&wh, 0.08, 3);
        let (plain, scaled) = (wh.iter().sum::<f64>(), wh.iter().zip(&f).map(|(w, f)| w * f).sum::<f64>());
        assert!((scaled - plain).abs() < 1e-9 * plain && f != vec![1.0; 100], "{scaled} vs {plain}");
        assert!((mean - 1.0).abs() < 1e-12, "the factors' mean is 1: {mean}");
        assert!((sd - 0.08).abs() < 0.01, "their s.d. is the route error's: {sd}");
        // The SOC a draw takes follows its energy: soc0 − SOC ∝ the factor.
        for (o, o0) in some.iter().zip(&none).take(50) {
            let f = o.0 / w0;
            assert!(((0.95 - o.1) - f * (0.95 - o0.1)).abs() < 1e-9);
            assert!(((0.95 - o.2[3]) - f * (0.95 - o0.2[3])).abs() < 1e-9);
        }
        assert_eq!(at(0.08), some, "seeded");
        // Drawn with an ensemble, only what its members' spread leaves.
        assert!((beyond_members(0.05, Some((200.0, 6.0))) - 0.04).abs() < 1e-12);
        assert_eq!(beyond_members(0.05, Some((200.0, 20.0))), 0.0);
        assert_eq!(beyond_members(0.05, None), 0.05);
        // A SOC the energy stage held at its floor stays there, whatever the factor.
        let low = at_soc(0.205);
        assert!(low.iter().all(|o| o.1 >= 0.2 - 1e-12 && o.2.iter().all(|s| *s >= 0.2 - 1e-12)), "below soc_min");
        // The PID's profile and `route_error: none` draw none.
        let r = crate::driver::contract::RouteError {
            trips: 20,
            drivers: vec!["d".into()],
            vehicle: "leaf".into(),
            wh_per_km_rel_sd: 0.08,
            km: 2.0,
            prior_trips: 0,
        };
        assert_eq!(fixed.route_sd(Some(&r), 2.0), 0.08);
        assert_eq!(fixed.route_sd(Some(&r), 8.0), r.rel_sd_at(8.0), "at the route's length");
        assert_eq!(fixed.route_sd(None, 2.0), 0.0);
        assert_eq!(UncertaintyParams { profile: "pid".into(), ..fixed.clone() }.route_sd(Some(&r), 2.0), 0.0);
        assert_eq!(UncertaintyParams { route_error: RouteErrorSource::None, ..fixed.clone() }.route_sd(Some(&r), 2.0), 0.0);
    }

    #[test]
    fn the_band_is_seeded_and_widens_with_what_varies() {
        let p = UncertaintyParams::default();
        let a = run_with(&p, 7);
        assert_eq!(a, run_with(&p, 7), "the same seed gives the same draws");
        assert_ne!(wpk(&a), wpk(&run_with(&p, 8)));
        let w = wpk(&a);
        let (p10, p50, p90) = (quantile(&w, 0.1), quantile(&w, 0.5), quantile(&w, 0.9));
        assert!(p10 < p50 && p50 < p90, "{p10} {p50} {p90}");
        // Nothing varies: no band.
        let fixed = UncertaintyParams { signal_stop_share: 0.0, aux_sd_w: 0.0, payload_max_kg: 0.0, ..p.clone() };
        let w0 = wpk(&run_with(&fixed, 7));
        assert!((w0[w0.len() - 1] - w0[0]).abs() < 1e-9, "{w0:?}");
        // Always stopping costs more than never.
        let always = UncertaintyParams { signal_stop_share: 1.0, ..fixed.clone() };
        assert!(wpk(&run_with(&always, 7))[0] > w0[0] + 1.0);
        // A driver's learned stops are used unless told otherwise.
        let learned = StopBehaviour::new(50, 0.9, 2.0, 2.0, 5.0);
        assert_eq!(p.behaviour(Some(&learned)), learned);
        let own = UncertaintyParams { stops: StopSource::Parameters, ..p.clone() }.behaviour(Some(&learned));
        assert_eq!((own.stop_share, own.brake_onset_s, own.pull_taper_s), (0.4, Some(2.4), Some(5.8)));
        assert_eq!((own.brake_ease_mps, own.decel_log_sd, own.accel_log_sd), (Some(4.0), Some(0.19), Some(0.24)));
        assert!((own.brake_peak_mps2.unwrap() - 1.35 * 1.5).abs() < 1e-12, "the peak follows stop_decel_mps2: {own:?}");
        let harder = UncertaintyParams { stops: StopSource::Parameters, stop_decel_mps2: 3.0, ..p.clone() }.behaviour(None);
        assert!((harder.brake_peak_mps2.unwrap() - 1.35 * 3.0).abs() < 1e-12);
        let corner = UncertaintyParams { stop_onset_s: 0.0, stop_taper_s: 0.0, ..p.clone() }.behaviour(None);
        assert_eq!((corner.brake_onset_s, corner.pull_taper_s), (None, None), "0 s: joined at a corner");
        let plain = UncertaintyParams { stop_peak_ratio: 0.0, stop_decel_log_sd: 0.0, stop_accel_log_sd: 0.0, ..p.clone() };
        let b = plain.behaviour(None);
        assert_eq!((b.brake_peak_mps2, b.brake_ease_mps, b.decel_log_sd, b.accel_log_sd), (None, None, None, None), "0: one rate to 0");
        let bad = crate::stages::Stage::check(&UncertaintyParams { stop_ease_mps: 9.0, stop_decel_log_sd: -0.1, ..p.clone() });
        assert!(
            bad.len() == 2 && bad[0].0.to_string().contains("stop_ease_mps") && bad[1].0.to_string().contains("stop_decel_log_sd"),
            "{bad:?}"
        );
        let bad = crate::stages::Stage::check(&UncertaintyParams { stop_onset_s: -1.0, stop_taper_s: 90.0, ..p.clone() });
        let bad: Vec<String> = bad.into_iter().map(|(k, e)| format!("{k}: {e}")).collect();
        assert!(bad.len() == 2 && bad[0].contains("stop_onset_s") && bad[1].contains("expected 0–60, found 90"), "{bad:?}");
        // SOC bands end at the arrival SOC, below the start.
        let o = &a[0];
        assert_eq!(o.2.len(), 20);
        assert!((o.2.last().unwrap() - o.1).abs() < 1e-12 && o.2[0] < 0.95 && o.1 < o.2[0], "{o:?}");
    }

    /// The mean over many drives is the route's expected consumption: with
    /// stops far enough apart not to touch, the energy with no stop plus,
    /// per signal, the stop share times what stopping there (braking, the
    /// mean standing, pulling away) adds. A draw that stopped at a wrong
    /// share, or stood on average other than the dwell, misses it.
    #[test]
    fn the_mean_of_the_drives_is_the_expected_consumption() {
        let p = UncertaintyParams { draws: 4000, aux_sd_w: 0.0, payload_max_kg: 0.0, ..Default::default() };
        let d: Vec<f64> = (0..2000).map(|i| i as f64).collect();
        let mut v = vec![13.0; 2000];
        v[0] = 0.0;
        let signals: Vec<usize> = (250..1900).step_by(250).collect();
        let grade = vec![0.0; 2000];
        let b = p.behaviour(None);
        let km = 1999.0 / 1000.0;
        let base = Base { distance_m: &d, v_mps: &[v.clone()], v_ref_mps: &[v.clone()], signals: &signals, grade: &grade };
        let soc = EnergyParams { soc_start: 0.95, ..EnergyParams::default() };
        let energy = |v: &[f64], standing: &[f64]| {
            let (_, time_s) = time_with_standing(&d, v, standing, V_FLOOR_MPS);
            let e = on_grid(&leaf(), &Drive { v_mps: v.to_vec(), time_s, standing_s: standing.iter().sum() }, &base, &soc).unwrap().2;
            // Standing adds time, not distance.
            assert!((e.distance_km - km).abs() < 1e-9, "{}", e.distance_km);
            e.energy_wh
        };
        let none = energy(&v, &vec![0.0; 2000]);
        let mut expected = none;
        for &at in &signals {
            let mut one = v.clone();
            let (standing, n) = crate::driver::stops::apply(&mut one, &[at], &StopBehaviour { stop_share: 1.0, ..b.clone() }, 0);
            assert_eq!(n, 1);
            expected += b.stop_share * (energy(&one, &standing) - none);
        }
        let w: Vec<f64> = draws(&p, &b, &leaf(), &base, &member_shares(&base, &b), 11, 0.95, 0.0).unwrap().iter().map(|o| o.0).collect();
        let mean = w.iter().sum::<f64>() / w.len() as f64;
        assert!((mean / (expected / km) - 1.0).abs() < 0.005, "mean {mean} vs expected {} Wh/km", expected / km);
        // One drive is not it: the drives spread well beyond that.
        let (lo, hi) = w.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
        assert!(hi - lo > 0.05 * mean, "{lo} {hi}");
        // `drive` is the draws' drive: its Wh/km is the draw's.
        let (k3, _) = drive(&p, &b, &leaf(), &base, &member_shares(&base, &b), 11, 3, V_FLOOR_MPS);
        let e3 = on_grid(&leaf(), &k3, &base, &soc).unwrap().2;
        assert!((e3.wh_per_km.unwrap() - w[3]).abs() < 1e-9, "{e3:?} vs {}", w[3]);
    }

    #[test]
    fn an_ensemble_spreads_the_draws_over_its_members() {
        let p = UncertaintyParams { signal_stop_share: 0.0, aux_sd_w: 0.0, payload_max_kg: 0.0, ensemble: true, ..Default::default() };
        let d: Vec<f64> = (0..2000).map(|i| i as f64).collect();
        let member = |v: f64| {
            let mut x = vec![v; 2000];
            x[0] = 0.0;
            x
        };
        let grade = vec![0.0; 2000];
        let run = |vs: &[Vec<f64>]| {
            let b = Base { distance_m: &d, v_mps: vs, v_ref_mps: vs, signals: &[], grade: &grade };
            let stops = p.behaviour(None);
            (draws(&p, &stops, &leaf(), &b, &member_shares(&b, &stops), 7, 0.95, 0.0).unwrap(), model_spread(&leaf(), &b, 0.95).unwrap().1)
        };
        // One member, nothing drawn: no spread at all.
        let (one, sd1) = run(&[member(13.0)]);
        assert_eq!(sd1, 0.0);
        assert!(wpk(&one).windows(2).all(|w| (w[1] - w[0]).abs() < 1e-9));
        // Two members that differ: the draws alternate between them, half each.
        let (two, sd2) = run(&[member(13.0), member(20.0)]);
        let w = wpk(&two);
        let (lo, hi) = (w[0], w[w.len() - 1]);
        assert!(hi > lo + 1.0, "{lo} {hi}");
        assert_eq!(w.iter().filter(|&&x| (x - lo).abs() < 1e-9).count(), p.draws / 2);
        assert!((sd2 - (hi - lo) / 2f64.sqrt()).abs() < 1e-9, "{sd2}");
    }
}
