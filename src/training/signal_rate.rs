//! How often a driver's stops follow the model's own slowdown, fitted on
//! their validation trips: the `dip_rate` of `bev_batch.stops`.
//!
//! The driver stage draws a stop at each signal with probability
//! 1 − exp(−λ·dip), the dip being how far the model's pass profile slows
//! there (`driver::stops::signal_shares`). Without a fitted λ, every route's
//! signals get the driver's share on average — a route of green waves as
//! many stops as one of queues after turns. On 240 routes no model saw, the
//! recorded drivers stopped at 32–36 % of signals where they had stopped at
//! 32–39 % on their training routes, and the leave-one-out drivers whose
//! drawn share came out above the recorded one were as much too high in
//! Wh/km (docs/driver-training.md). So λ is fitted once, here (the mean
//! probability over the signals of the driver's trips is their share), and
//! then carried to every route: how often a route's lights are red is the
//! model's dips' to say.
//!
//! On the validation trips, not the training trips ([`fit`]): a
//! model dips deeper at the signals of trips it was fitted to, where it has
//! learned which lights were red, so a rate fitted there drew too few stops
//! on every other route. Fine-tuned on 5 trips, the aggressive model
//! stopped at 25 % of its test trips' signals for a learned 29 %, and its
//! Wh/km fell from −3.1 % (before the rate) to −5.7 % of the recorded
//! (`just few-trips`); fitted on its validation trips, −3.4 %, and the
//! study's eight rows' mean |error| 2.0 % (2.4 before the rate, 3.6 on the
//! training trips).
//!
//! Measured with the driver stage's defaults (`seams: overlap`, the PID's
//! past, the model's own signals) on the profile the stage reads the
//! probabilities off (`v_pass_ref_mps`: the pass profile at the reference
//! cutoff, whatever the stage's), at the signals `stops::learn` counts
//! (none within `STOP_RADIUS_M` of a trip's ends).

use super::dataset::Trip;
use super::export;
use crate::driver::model::DriverModel;
use crate::driver::stops::{self, StopBehaviour};
use crate::stages::driver::{run_batched, DriverParams, StopsMode, PREDICTED};
use std::path::Path;

/// The dips ([`stops::dips`]) of `model`'s pass profile at the signals of
/// `trips` (those `stops::counts`); a trip the driver stage fails on is left out (with a warning).
pub fn dips_of(model: &DriverModel, trips: &[&Trip]) -> Vec<f64> {
    let p = DriverParams { stops: StopsMode::Model, ..DriverParams::default() };
    let items: Vec<_> = trips.iter().map(|t| &t.item).collect();
    let (out, _) = run_batched(&p, model, &items);
    let mut dips = Vec::new();
    for (t, r) in trips.iter().zip(&out) {
        let Some(v) = r.as_ref().ok().and_then(|item| item.f64s(PREDICTED, "v_pass_ref_mps").ok()) else {
            tracing::warn!("trip {}: the driver stage failed on it; left out of the dip rate", t.trip);
            continue;
        };
        let Ok(signal) = t.item.bools(crate::frames::GRID, "traffic_signal") else { continue };
        let n = v.len();
        let at: Vec<usize> = stops::signal_metres(&signal).into_iter().filter(|&a| stops::counts(a, n)).collect();
        dips.extend(stops::dips(&v, &at));
    }
    dips
}

/// `b` with its `dip_rate` fitted for `model`: on the dips at the signals
/// of `validation` (trips it was not fitted to, as a new route; early
/// stopping picks among epochs, not which lights are red), or of `train`
/// where those pass none. Without a signal in either (or at a share of 0
/// or 1) it has none.
pub fn fit(model: &DriverModel, train: &[&Trip], validation: &[&Trip], b: &StopBehaviour) -> StopBehaviour {
    let mut dips = dips_of(model, validation);
    if dips.is_empty() {
        dips = dips_of(model, train);
    }
    StopBehaviour { dip_rate: stops::dip_rate(&dips, b.stop_share), ..b.clone() }
}

/// Fit the dip rate of the model at `path` ([`fit`]) and store it in its
/// `bev_batch.stops`; returns the behaviour stored (`None`: the model holds
/// no stops, and nothing is written).
pub fn store(path: &Path, train: &[&Trip], validation: &[&Trip]) -> Result<Option<StopBehaviour>, String> {
    let model = DriverModel::load(path, 1).map_err(|e| e.to_string())?;
    let Some(b) = model.contract.stops.clone() else { return Ok(None) };
    let fitted = fit(&model, train, validation, &b);
    let json = serde_json::to_string(&fitted).map_err(|e| e.to_string())?;
    export::set_metadata(path, "bev_batch.stops", &json).map_err(|e| e.to_string())?;
    Ok(Some(fitted))
}
