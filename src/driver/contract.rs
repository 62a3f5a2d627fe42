//! The driver-model contract: what an ONNX file must declare to be a complete
//! driver model (docs/driver-models.md).
//!
//! Inputs `past` (N, s_P + 1, 2 + n_r) — vehicle states `v_mps, a_mps2` then
//! the road features, metres i − s_P … i — and `future` (N, s_F, n_r), the
//! road features of metres i + 1 … i + s_F; output (N, s_F, 1): the future
//! speed in the standardized units of the `v_mps` scaler. Everything else is
//! in the model's metadata (`bev_batch.*` keys), so one file carries its own
//! feature order, scaler and window geometry and cannot be run with another
//! model's preprocessing by mistake.

use std::collections::HashMap;

/// The contract version this engine implements.
pub const CONTRACT: &str = "driver-v1";

/// Vehicle states at the front of `past`, in this order.
pub const VEHICLE_FEATURES: [&str; 2] = ["v_mps", "a_mps2"];

/// Where a road feature comes from on the 1 m grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    F64,
    Bool,
    I64,
    /// Distance to the next stop point (limit type 3), capped at
    /// [`DIST_NEXT_STOP_CAP_M`]; computed by the driver stage.
    DistNextStop,
    /// Distance since the previous stop point (or the route start), capped.
    DistPrevStop,
    /// Valhalla's road class (a string on the grid) as its rank in
    /// [`ROAD_CLASSES`]: 0 motorway … 7 service_other.
    RoadClass,
    /// Whether the driver stops at the traffic signal within
    /// `stops::STOP_RADIUS_M` (1) or passes it (0): in training from the
    /// recorded trace, at inference from the driver stage's draws
    /// (`driver::stops::stop_input`).
    SignalStop,
}

/// Valhalla's road classes, most important first: `road_class` is fed to a
/// model as the index here.
pub const ROAD_CLASSES: [&str; 8] =
    ["motorway", "trunk", "primary", "secondary", "tertiary", "unclassified", "residential", "service_other"];

/// Cap of `dist_next_stop_m` and `dist_prev_stop_m`: beyond it a stop does
/// not shape the speed.
pub const DIST_NEXT_STOP_CAP_M: f64 = 500.0;

/// The road features a model may ask for: (name, source, categorical).
/// Categorical features are passed as they are (0/1 flags, limit type);
/// continuous ones are standardized with the model's scaler.
pub const ROAD_FEATURES: &[(&str, Source, bool, &str)] = &[
    ("speed_limit_kph", Source::F64, false, "km/h"),
    ("edge_speed_kph", Source::F64, false, "km/h"),
    ("curvature", Source::F64, false, "0-15"),
    ("grade", Source::F64, false, "rise/run"),
    ("elevation_m", Source::F64, false, "m"),
    ("heading_deg", Source::F64, false, "deg"),
    ("heading_change_deg", Source::F64, false, "deg"),
    ("v_ref_mps", Source::F64, false, "m/s"),
    ("v_track_mps", Source::F64, false, "m/s"),
    ("dist_next_stop_m", Source::DistNextStop, false, "m"),
    ("dist_prev_stop_m", Source::DistPrevStop, false, "m"),
    ("traffic_signal", Source::Bool, true, "-"),
    ("stop_sign", Source::Bool, true, "-"),
    ("yield_sign", Source::Bool, true, "-"),
    ("intersection", Source::Bool, true, "-"),
    ("roundabout", Source::Bool, true, "-"),
    ("link", Source::Bool, true, "-"),
    ("start_stop", Source::Bool, true, "-"),
    ("road_class", Source::RoadClass, true, "0-7"),
    ("limit_type", Source::I64, true, "1-3"),
    ("signal_stop", Source::SignalStop, true, "-"),
];

pub fn road_feature(name: &str) -> Option<(Source, bool)> {
    ROAD_FEATURES.iter().find(|r| r.0 == name).map(|r| (r.1, r.2))
}

/// Mean and standard deviation of a continuous feature.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scale {
    pub mean: f64,
    pub std: f64,
}

/// A model's declared preprocessing and window geometry.
#[derive(Clone, Debug, PartialEq)]
pub struct Contract {
    pub driver_id: String,
    /// s_P: metres of history; `past` has s_P + 1 rows (the current metre last).
    pub past_m: usize,
    /// s_F: metres predicted per window.
    pub future_m: usize,
    /// Window stride; the first `stride_m` predictions of each window are kept.
    pub stride_m: usize,
    pub road_features: Vec<String>,
    /// Per `past` column (vehicle states then road features): `None` = categorical.
    pub past_scales: Vec<Option<Scale>>,
    /// The `v_mps` scale, used to undo the output's standardization.
    pub speed_scale: Scale,
    /// `bev_batch.kind` / `bev_batch.training`, for the manifest.
    pub kind: String,
    pub training: String,
    /// Informational: multiply-adds × 2 per window, when the builder declared it.
    pub flops_per_window: Option<f64>,
    /// `bev_batch.stops`: the driver's behaviour at signals, learned from
    /// their trips (what the driver stage's `stops: drawn` draws from).
    pub stops: Option<crate::driver::stops::StopBehaviour>,
    /// `bev_batch.cruise_ratio`: the driver's speed over the reference speed
    /// while cruising, learned from their trips (`driver::domain`); what the
    /// driver stage scales the PID profile by beyond the model's training.
    pub cruise_ratio: Option<f64>,
    /// `bev_batch.hard_accel`: how hard the driver speeds up and brakes
    /// (the 95th percentiles, learned from their trips; `driver::domain`),
    /// what the PID profile is limited to beyond the model's training.
    pub hard_accel: Option<HardAccel>,
    /// `bev_batch.rollout`: the rollout chosen on the driver's validation
    /// trips, for the driver stage's `rollout: auto`.
    pub rollout: Option<crate::driver::rollout::RolloutChoice>,
    /// `bev_batch.training_max`: the largest value of each speed-scale input
    /// in the model's training trips (`driver::domain`: beyond it, the
    /// driver stage's guard takes over).
    pub training_max: std::collections::BTreeMap<String, f64>,
    /// `bev_batch.route_error`: how far the driver's trips land from the
    /// model's expected drive beyond what its drawn drives spread, learned
    /// on their validation trips (`bev-batch route-error`); what the
    /// uncertainty stage draws into its band beside the stops.
    pub route_error: Option<RouteError>,
    /// `bev_batch.route_error_prior`: the route error of the model this one
    /// was fine-tuned from (`train --init`), drawn until its own is measured
    /// ([`Contract::drawn_route_error`]) and padding a measurement from
    /// fewer than `route-error --min-trips` trips.
    pub route_error_prior: Option<RouteErrorPrior>,
}

/// `bev_batch.route_error_prior`: `route_error`, measured on `model` (the
/// one a fine-tuned model started from).
///
/// Why: a model fine-tuned on a new driver's few trips has too few
/// validation trips to measure its own error on a route (none at all for a
/// driver with three trips), and without one its band was the drives'
/// alone: a model fine-tuned on one trip held 48 % (aggressive) and 64 %
/// (normal) of its driver's whole test trips in its P10–P90. The model it
/// started from knows at least how far a model of its kind lands off; its
/// error is the fine-tuned model's until there are trips to measure it on.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouteErrorPrior {
    /// The model it was measured on, as `train --init` was given it.
    pub model: String,
    pub route_error: RouteError,
}

impl RouteErrorPrior {
    /// What is wrong with it: a model named, and its route error's.
    pub fn check(&self) -> Vec<String> {
        let mut e = Vec::new();
        if self.model.trim().is_empty() {
            e.push("`model` must name the model it was measured on".to_string());
        }
        e.extend(self.route_error.check());
        e
    }
}

/// `bev_batch.route_error`: the model's own error on a route, as a
/// relative s.d. of Wh/km on routes of `km`, measured on `trips`
/// validation trips of its driver(s) (`training::route_error::fit`), and
/// on a route of another length as [`RouteError::rel_sd_at`] says.
///
/// Why: the drawn drives spread by which lights are red and how long they
/// last, but a recorded trip also lands off the model's expected drive by
/// what the model gets wrong on that route (the signals it expects red
/// that are not, its speed between them). Without it the band's P10–P90
/// held 56–68 % of the learned drivers' whole test trips, not 80 %.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouteError {
    /// Validation trips it was measured on.
    pub trips: usize,
    /// Whose trips they were, and the vehicle their energy was taken on
    /// (`bev-batch model` shows them: a route error is the model's on those
    /// drivers).
    pub drivers: Vec<String>,
    pub vehicle: String,
    /// The s.d. of a trip's Wh/km about the drives' mean beyond their own
    /// spread, relative to that mean (0.05: 5 %), on routes of `km`.
    pub wh_per_km_rel_sd: f64,
    /// The length it holds at: the harmonic mean of the trips' lengths, km
    /// (with a variance ∝ 1/length, the mean over the trips is the
    /// variance at their harmonic mean length).
    pub km: f64,
    /// How many trips' worth of the prior's route error (the model's
    /// `bev_batch.route_error_prior`) pad `trips` up to `route-error
    /// --min-trips` (0: measured on the trips alone).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub prior_trips: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

impl RouteError {
    /// The most a model may hold: beyond it the band says nothing.
    pub const MAX_REL_SD: f64 = 0.5;

    /// The part of the error that no route's length averages away, relative
    /// s.d.: the spread of the leave-one-out models' mean errors over their
    /// held-out drivers (rms 1.4 % over the seven personas on 171–174 new
    /// routes each, 1.6 % on their whole test trips; docs/driver-training.md).
    pub const SYSTEMATIC_REL_SD: f64 = 0.015;

    /// The relative s.d. on a route of `km`: σ² = σ_s² + (σ² − σ_s²)·km₀/km
    /// beyond the systematic part σ_s ([`Self::SYSTEMATIC_REL_SD`]; all of
    /// it when the measured σ is below), km₀/km at most
    /// [`Self::SHORTER_MAX`], σ at most [`Self::MAX_REL_SD`].
    ///
    /// Why ∝ 1/length: what the model gets wrong is mostly per signal (which
    /// ones are red, how long they last: the inertia and auxiliaries of the
    /// error) and averages over a route's signals as a route's own stops do.
    /// On 172–174 new routes per persona (0.6–2.7 km) a fit of the spread
    /// beyond the drives' as a + b/length gave a ≤ 0 for all three; the
    /// longest third's was a third to half the shortest third's. Constant,
    /// a 40 km route's band would be as wide as a 1.4 km trip's.
    pub fn rel_sd_at(&self, km: f64) -> f64 {
        let s = self.wh_per_km_rel_sd;
        if km.is_nan() || km <= 0.0 || s <= Self::SYSTEMATIC_REL_SD {
            return s;
        }
        self.var_at(km, Self::SHORTER_MAX).sqrt().min(Self::MAX_REL_SD)
    }

    /// σ² on a route of `km` by the law of [`Self::rel_sd_at`], km₀/km at
    /// most `shorter_max` and σ not capped: what `route-error` pads a
    /// measurement with (uncapped, as the padded σ is scaled from its own
    /// length again, and a cap there would be applied twice). The price: on
    /// routes shorter than a quarter of the prior's length (0.3 km for the
    /// generic model's), a model padded from trips that short draws a wider
    /// band than the prior alone would.
    pub fn var_at(&self, km: f64, shorter_max: f64) -> f64 {
        let (s, sys) = (self.wh_per_km_rel_sd, Self::SYSTEMATIC_REL_SD);
        if km.is_nan() || km <= 0.0 || s <= sys {
            return s * s;
        }
        sys * sys + (s * s - sys * sys) * (self.km / km).min(shorter_max)
    }

    /// How far below its length [`Self::rel_sd_at`] follows 1/length: a
    /// quarter of it (σ about ×2). The trips it was measured on span
    /// 0.6–2.7 km for the shipped models; on a 100 m route 1/length
    /// would give a third of the energy as its s.d.
    pub const SHORTER_MAX: f64 = 4.0;

    /// What is wrong with it: at least one trip, a spread in [0, 0.5].
    pub fn check(&self) -> Vec<String> {
        let mut e = Vec::new();
        if self.trips == 0 {
            e.push("`trips` must be at least 1".to_string());
        }
        if self.drivers.is_empty() {
            e.push("`drivers` must name whose trips it was measured on".to_string());
        }
        if !(self.wh_per_km_rel_sd.is_finite() && (0.0..=Self::MAX_REL_SD).contains(&self.wh_per_km_rel_sd)) {
            e.push(format!("`wh_per_km_rel_sd` must be a relative spread in [0, {}], found {}", Self::MAX_REL_SD, self.wh_per_km_rel_sd));
        }
        if !(self.km.is_finite() && self.km > 0.0) {
            e.push(format!("`km` must be a length > 0 km, found {}", self.km));
        }
        e
    }
}

/// `bev_batch.hard_accel`: how hard the driver speeds up and brakes, the
/// 95th percentile of each over their moving time in their training trips'
/// recorded time (`training::smoothness::hard_accel`); what the PID
/// fallback is limited to (`driver::domain::fallback_limits`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HardAccel {
    pub accel_mps2: f64,
    pub decel_mps2: f64,
}

impl HardAccel {
    /// What is wrong with it: each rate must lie in (0, 10] m/s².
    pub fn check(&self) -> Vec<String> {
        [("accel_mps2", self.accel_mps2), ("decel_mps2", self.decel_mps2)]
            .into_iter()
            .filter(|(_, x)| !(x.is_finite() && *x > 0.0 && *x <= 10.0))
            .map(|(k, x)| format!("`{k}` must be a rate in (0, 10] m/s², found {x}"))
            .collect()
    }
}

/// Metadata `key` as JSON of a `T` (`expected` names its fields), and what
/// `check` finds wrong with it, into `errs` with the key named; `None`
/// without the key or with an error.
fn json_key<T: serde::de::DeserializeOwned>(
    meta: &HashMap<String, String>,
    key: &str,
    expected: &str,
    check: impl Fn(&T) -> Vec<String>,
    errs: &mut Vec<String>,
) -> Option<T> {
    match serde_json::from_str::<T>(meta.get(key)?) {
        Ok(v) => {
            let bad = check(&v);
            let ok = bad.is_empty();
            errs.extend(bad.into_iter().map(|e| format!("`{key}`: {e}")));
            ok.then_some(v)
        }
        Err(e) => {
            errs.push(format!("`{key}`: expected JSON {expected}: {e}"));
            None
        }
    }
}

impl Contract {
    /// Whether the model reads `signal_stop` (whether the driver stops at
    /// each signal): its input must then be drawn before it predicts.
    pub fn reads_signal_stop(&self) -> bool {
        self.road_features.iter().any(|f| f == "signal_stop")
    }

    /// A contract with these windows, road features and scalers and nothing
    /// learned beside them (no stops, cruise ratio, rollout or training
    /// range): what `train` fits before it learns those.
    pub fn unannotated(
        driver_id: &str,
        windows: (usize, usize, usize),
        road_features: Vec<String>,
        past_scales: Vec<Option<Scale>>,
    ) -> Contract {
        let (past_m, future_m, stride_m) = windows;
        Contract {
            driver_id: driver_id.into(),
            past_m,
            future_m,
            stride_m,
            road_features,
            speed_scale: past_scales.first().copied().flatten().unwrap_or(Scale { mean: 0.0, std: 1.0 }),
            past_scales,
            kind: "learned".into(),
            training: String::new(),
            flops_per_window: None,
            stops: None,
            cruise_ratio: None,
            hard_accel: None,
            rollout: None,
            training_max: Default::default(),
            route_error: None,
            route_error_prior: None,
        }
    }

    /// The route error the uncertainty stage draws for this model: its own
    /// (`bev_batch.route_error`), else the one of the model it was
    /// fine-tuned from (`bev_batch.route_error_prior`, with that model's
    /// name). A fine-tuned model's own error is expected to be smaller, so
    /// until it is measured its band is rather too wide than too narrow.
    pub fn drawn_route_error(&self) -> Option<(&RouteError, Option<&str>)> {
        match (&self.route_error, &self.route_error_prior) {
            (Some(r), _) => Some((r, None)),
            (None, Some(p)) => Some((&p.route_error, Some(p.model.as_str()))),
            (None, None) => None,
        }
    }

    /// The prior a model fine-tuned from this one (stored at `path`) holds:
    /// what this one draws, under the name of the model it was measured on
    /// (this one's own, else the prior it passes on). `train --init` and
    /// `route-error --prior` both give it.
    pub fn prior_for_fine_tune(&self, path: &str) -> Option<RouteErrorPrior> {
        self.drawn_route_error().map(|(r, of)| RouteErrorPrior { model: of.unwrap_or(path).to_string(), route_error: r.clone() })
    }

    /// A contract for unit tests: these window sizes, no road features, unit
    /// scales; tests override the fields they need.
    #[cfg(test)]
    pub fn for_tests(past_m: usize, future_m: usize, stride_m: usize) -> Contract {
        Contract {
            driver_id: "t".into(),
            kind: String::new(),
            ..Contract::unannotated("t", (past_m, future_m, stride_m), Vec::new(), Vec::new())
        }
    }
}

impl Contract {
    pub fn n_road(&self) -> usize {
        self.road_features.len()
    }
    pub fn n_past(&self) -> usize {
        VEHICLE_FEATURES.len() + self.n_road()
    }
    /// Scales of the `future` columns (the road-feature part of `past_scales`).
    pub fn road_scales(&self) -> &[Option<Scale>] {
        &self.past_scales[VEHICLE_FEATURES.len()..]
    }

    /// Read the contract from a model's custom metadata; every problem is listed.
    pub fn from_metadata(meta: &HashMap<String, String>) -> Result<Contract, Vec<String>> {
        let mut errs = Vec::new();
        let get = |k: &str, errs: &mut Vec<String>| -> Option<String> {
            let v = meta.get(&format!("bev_batch.{k}")).cloned();
            if v.is_none() {
                errs.push(format!("metadata key `bev_batch.{k}` is missing"));
            }
            v
        };
        let contract = get("contract", &mut errs);
        if let Some(c) = &contract {
            if c != CONTRACT {
                errs.push(format!("`bev_batch.contract` is `{c}`, this engine reads `{CONTRACT}`"));
            }
        }
        let driver_id = get("driver_id", &mut errs).unwrap_or_default();
        let int = |k: &str, range: std::ops::RangeInclusive<usize>, errs: &mut Vec<String>| -> usize {
            match get(k, errs).map(|s| s.trim().parse::<usize>()) {
                Some(Ok(n)) if range.contains(&n) => n,
                Some(Ok(n)) => {
                    errs.push(format!("`bev_batch.{k}` = {n}: expected {}–{}", range.start(), range.end()));
                    0
                }
                Some(Err(_)) => {
                    errs.push(format!("`bev_batch.{k}`: expected an integer number of metres"));
                    0
                }
                None => 0,
            }
        };
        let past_m = int("past_m", 1..=1000, &mut errs);
        let future_m = int("future_m", 1..=1000, &mut errs);
        let stride_m = int("stride_m", 1..=1000, &mut errs);
        if stride_m > future_m && future_m > 0 {
            errs.push(format!("`bev_batch.stride_m` = {stride_m} exceeds `future_m` = {future_m}: metres would go unpredicted"));
        }
        if let Some(v) = get("vehicle_features", &mut errs) {
            let want = VEHICLE_FEATURES.join(",");
            if v.replace(' ', "") != want {
                errs.push(format!("`bev_batch.vehicle_features` is `{v}`, expected `{want}`"));
            }
        }
        if let Some(o) = get("output", &mut errs) {
            if o != "v_mps" {
                errs.push(format!("`bev_batch.output` is `{o}`, expected `v_mps`"));
            }
        }
        let road_features: Vec<String> = get("road_features", &mut errs)
            .map(|s| s.split(',').map(|f| f.trim().to_string()).filter(|f| !f.is_empty()).collect())
            .unwrap_or_default();
        for f in &road_features {
            if road_feature(f).is_none() {
                let known: Vec<&str> = ROAD_FEATURES.iter().map(|r| r.0).collect();
                errs.push(format!("unknown road feature `{f}`; known: {}", known.join(", ")));
            }
        }
        if road_features.is_empty() && meta.contains_key("bev_batch.road_features") {
            errs.push("`bev_batch.road_features` lists no feature".into());
        }
        let scaler: HashMap<String, Vec<f64>> = match get("scaler", &mut errs).map(|s| serde_json::from_str(&s)) {
            Some(Ok(m)) => m,
            Some(Err(e)) => {
                errs.push(format!("`bev_batch.scaler`: expected JSON {{\"feature\": [mean, std], …}}: {e}"));
                HashMap::new()
            }
            None => HashMap::new(),
        };
        let scale_of = |name: &str, categorical: bool, errs: &mut Vec<String>| -> Option<Scale> {
            match (scaler.get(name), categorical) {
                (Some(_), true) => {
                    errs.push(format!("`bev_batch.scaler` has `{name}`, a categorical feature (passed as it is)"));
                    None
                }
                (None, true) => None,
                (None, false) => {
                    errs.push(format!("`bev_batch.scaler` has no entry for continuous feature `{name}`"));
                    Some(Scale { mean: 0.0, std: 1.0 })
                }
                (Some(v), false) => match v.as_slice() {
                    [m, s] if m.is_finite() && s.is_finite() && *s > 0.0 => Some(Scale { mean: *m, std: *s }),
                    _ => {
                        errs.push(format!("`bev_batch.scaler.{name}`: expected [mean, std] with finite mean and std > 0, found {v:?}"));
                        Some(Scale { mean: 0.0, std: 1.0 })
                    }
                },
            }
        };
        let mut past_scales = Vec::new();
        for v in VEHICLE_FEATURES {
            past_scales.push(scale_of(v, false, &mut errs));
        }
        for f in &road_features {
            let cat = road_feature(f).map(|r| r.1).unwrap_or(false);
            past_scales.push(scale_of(f, cat, &mut errs));
        }
        let speed_scale = past_scales[0].unwrap_or(Scale { mean: 0.0, std: 1.0 });
        let flops_per_window = meta.get("bev_batch.flops_per_window").and_then(|s| s.parse().ok());
        let stops = json_key(
            meta,
            "bev_batch.stops",
            r#"{"signals", "stop_share", "decel_mps2", "accel_mps2", "dwell_s"[, "dip_rate", "brake_onset_s", "pull_taper_s"]}"#,
            crate::driver::stops::StopBehaviour::check,
            &mut errs,
        );
        let cruise_ratio = match meta.get("bev_batch.cruise_ratio").map(|s| (s, s.trim().parse::<f64>())) {
            None => None,
            Some((_, Ok(r))) if r > 0.3 && r < 2.0 => Some(r),
            Some((s, _)) => {
                errs.push(format!("`bev_batch.cruise_ratio`: expected a ratio between 0.3 and 2, found `{s}`"));
                None
            }
        };
        let hard_accel = json_key(meta, "bev_batch.hard_accel", r#"{"accel_mps2", "decel_mps2"}"#, HardAccel::check, &mut errs);
        let rollout = json_key(
            meta,
            "bev_batch.rollout",
            r#"{"chosen", "mae_pid_kph", "mae_autoregressive_kph", "trips"}"#,
            crate::driver::rollout::RolloutChoice::check,
            &mut errs,
        );
        let training_max = json_key(
            meta,
            "bev_batch.training_max",
            r#"{"<feature>": <largest training value>, …}"#,
            |m: &std::collections::BTreeMap<String, f64>| {
                m.iter().filter(|(_, v)| !v.is_finite()).map(|(k, v)| format!("`{k}` must be finite, found {v}")).collect()
            },
            &mut errs,
        )
        .unwrap_or_default();
        let route_error = json_key(
            meta,
            "bev_batch.route_error",
            r#"{"trips", "drivers", "vehicle", "wh_per_km_rel_sd", "km"[, "prior_trips"]}"#,
            RouteError::check,
            &mut errs,
        );
        let route_error_prior = json_key(
            meta,
            "bev_batch.route_error_prior",
            r#"{"model", "route_error": {"trips", "drivers", "vehicle", "wh_per_km_rel_sd", "km"[, "prior_trips"]}}"#,
            RouteErrorPrior::check,
            &mut errs,
        );
        if !errs.is_empty() {
            return Err(errs);
        }
        Ok(Contract {
            driver_id,
            past_m,
            future_m,
            stride_m,
            road_features,
            past_scales,
            speed_scale,
            kind: meta.get("bev_batch.kind").cloned().unwrap_or_else(|| "learned".into()),
            training: meta.get("bev_batch.training").cloned().unwrap_or_default(),
            flops_per_window,
            stops,
            cruise_ratio,
            hard_accel,
            rollout,
            training_max,
            route_error,
            route_error_prior,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta() -> HashMap<String, String> {
        [
            ("contract", CONTRACT),
            ("driver_id", "d1"),
            ("past_m", "50"),
            ("future_m", "100"),
            ("stride_m", "10"),
            ("vehicle_features", "v_mps,a_mps2"),
            ("road_features", "grade,traffic_signal"),
            ("scaler", r#"{"v_mps":[8,4],"a_mps2":[0,1],"grade":[0,0.05]}"#),
            ("output", "v_mps"),
        ]
        .into_iter()
        .map(|(k, v)| (format!("bev_batch.{k}"), v.to_string()))
        .collect()
    }

    #[test]
    fn reads_a_complete_contract() {
        let c = Contract::from_metadata(&meta()).unwrap();
        assert_eq!((c.past_m, c.future_m, c.stride_m, c.n_past()), (50, 100, 10, 4));
        assert_eq!(c.past_scales[3], None, "traffic_signal is categorical");
        assert_eq!(c.speed_scale, Scale { mean: 8.0, std: 4.0 });
    }

    #[test]
    fn reads_the_route_error_and_refuses_a_bad_one() {
        let mut m = meta();
        assert_eq!(Contract::from_metadata(&m).unwrap().route_error, None);
        m.insert(
            "bev_batch.route_error".into(),
            r#"{"trips":30,"drivers":["calm"],"vehicle":"leaf","wh_per_km_rel_sd":0.072,"km":1.4}"#.into(),
        );
        let r = RouteError {
            trips: 30,
            drivers: vec!["calm".into()],
            vehicle: "leaf".into(),
            wh_per_km_rel_sd: 0.072,
            km: 1.4,
            prior_trips: 0,
        };
        assert_eq!(Contract::from_metadata(&m).unwrap().route_error, Some(r.clone()));
        assert_eq!(Contract::from_metadata(&m).unwrap().drawn_route_error(), Some((&r, None)));
        assert!(!serde_json::to_string(&r).unwrap().contains("prior_trips"), "measured on the trips alone, written as before");
        // The fine-tuned model's prior: drawn until its own is measured.
        let prior =
            RouteErrorPrior { model: "models/generic.onnx".into(), route_error: RouteError { wh_per_km_rel_sd: 0.113, ..r.clone() } };
        m.insert("bev_batch.route_error_prior".into(), serde_json::to_string(&prior).unwrap());
        let c = Contract::from_metadata(&m).unwrap();
        assert_eq!((c.route_error_prior.as_ref(), c.drawn_route_error()), (Some(&prior), Some((&r, None))));
        let mut own = m.clone();
        own.remove("bev_batch.route_error");
        let c = Contract::from_metadata(&own).unwrap();
        assert_eq!(c.drawn_route_error(), Some((&prior.route_error, Some("models/generic.onnx"))));
        own.insert(
            "bev_batch.route_error_prior".into(),
            r#"{"model":"g.onnx","route_error":{"trips":0,"drivers":["a"],"vehicle":"leaf","wh_per_km_rel_sd":0.1,"km":1}}"#.into(),
        );
        let e = Contract::from_metadata(&own).unwrap_err().join("\n");
        assert!(e.contains("`bev_batch.route_error_prior`: `trips` must be at least 1"), "{e}");
        own.insert(
            "bev_batch.route_error_prior".into(),
            r#"{"model":" ","route_error":{"trips":3,"drivers":["a"],"vehicle":"leaf","wh_per_km_rel_sd":0.1,"km":1}}"#.into(),
        );
        let e = Contract::from_metadata(&own).unwrap_err().join("\n");
        assert!(e.contains("`bev_batch.route_error_prior`: `model` must name"), "{e}");
        own.insert("bev_batch.route_error_prior".into(), r#"{"trips":30}"#.into());
        let e = Contract::from_metadata(&own).unwrap_err().join("\n");
        assert!(e.contains(r#"`bev_batch.route_error_prior`: expected JSON {"model", "route_error""#), "{e}");
        // Padded with the prior: says how many trips' worth.
        let padded = RouteError { trips: 2, prior_trips: 3, ..r.clone() };
        m.insert("bev_batch.route_error".into(), serde_json::to_string(&padded).unwrap());
        assert_eq!(Contract::from_metadata(&m).unwrap().route_error, Some(padded));
        m.insert("bev_batch.route_error".into(), r#"{"trips":0,"drivers":[],"vehicle":"","wh_per_km_rel_sd":0.9,"km":0}"#.into());
        let e = Contract::from_metadata(&m).unwrap_err().join("\n");
        assert!(e.contains("`bev_batch.route_error`: `trips` must be at least 1") && e.contains("found 0.9"), "{e}");
        assert!(e.contains("`drivers` must name"), "{e}");
        assert!(e.contains("`km` must be a length > 0 km, found 0"), "{e}");
        m.insert("bev_batch.route_error".into(), r#"{"trips":30,"sd":0.1}"#.into());
        let e = Contract::from_metadata(&m).unwrap_err().join("\n");
        assert!(
            e.contains(
                r#"`bev_batch.route_error`: expected JSON {"trips", "drivers", "vehicle", "wh_per_km_rel_sd", "km"[, "prior_trips"]}"#
            ),
            "{e}"
        );
        // At its own length the measured spread; 4× as long, the part beyond
        // the systematic 1.5 % at half its s.d.; shorter, wider.
        let s = RouteError::SYSTEMATIC_REL_SD;
        assert!((r.rel_sd_at(1.4) - 0.072).abs() < 1e-12);
        assert!((r.rel_sd_at(5.6) - (s * s + (0.072f64.powi(2) - s * s) / 4.0).sqrt()).abs() < 1e-12);
        assert!(r.rel_sd_at(0.7) > 0.072 && r.rel_sd_at(1000.0) > s && r.rel_sd_at(1000.0) < s + 0.002);
        assert_eq!(r.rel_sd_at(0.01), r.rel_sd_at(1.4 / RouteError::SHORTER_MAX), "no further than a quarter of its length");
        let small = RouteError { wh_per_km_rel_sd: 0.01, ..r.clone() };
        assert_eq!(small.rel_sd_at(100.0), 0.01, "below the systematic part it does not fall");
    }

    #[test]
    fn reads_the_stop_behaviour_and_refuses_a_bad_one() {
        let mut m = meta();
        assert_eq!(Contract::from_metadata(&m).unwrap().stops, None);
        m.insert("bev_batch.stops".into(), r#"{"signals":40,"stop_share":0.35,"decel_mps2":1.6,"accel_mps2":1.3,"dwell_s":24.0}"#.into());
        let b = Contract::from_metadata(&m).unwrap().stops.unwrap();
        assert_eq!((b.signals, b.stop_share, b.dwell_s), (40, 0.35, 24.0));
        assert_eq!((b.brake_peak_mps2, b.brake_ease_mps, b.decel_log_sd), (None, None, None), "a model written before them");
        m.insert(
            "bev_batch.stops".into(),
            r#"{"signals":40,"stop_share":0.35,"decel_mps2":1.6,"accel_mps2":1.3,"dwell_s":24.0,"brake_peak_mps2":2.1,"brake_ease_mps":4.0,"decel_log_sd":0.2,"accel_log_sd":0.3}"#.into(),
        );
        let b = Contract::from_metadata(&m).unwrap().stops.unwrap();
        assert_eq!((b.brake_peak_mps2, b.brake_ease_mps, b.decel_log_sd, b.accel_log_sd), (Some(2.1), Some(4.0), Some(0.2), Some(0.3)));
        m.insert(
            "bev_batch.stops".into(),
            r#"{"signals":40,"stop_share":0.35,"decel_mps2":1.6,"accel_mps2":1.3,"dwell_s":24.0,"brake_peak_mps2":-1,"decel_log_sd":3}"#
                .into(),
        );
        let e = Contract::from_metadata(&m).unwrap_err().join("\n");
        assert!(e.contains("brake_peak_mps2 -1") && e.contains("decel_log_sd 3"), "{e}");
        m.insert("bev_batch.stops".into(), r#"{"signals":40,"stop_share":1.35,"decel_mps2":0,"accel_mps2":1.3,"dwell_s":24.0}"#.into());
        let e = Contract::from_metadata(&m).unwrap_err().join("\n");
        assert!(e.contains("`bev_batch.stops`: stop_share") && e.contains("decel_mps2"), "{e}");
        m.insert("bev_batch.stops".into(), "{\"share\": 1}".into());
        let e = Contract::from_metadata(&m).unwrap_err().join("\n");
        assert!(e.contains("`bev_batch.stops`: expected JSON"), "{e}");
    }

    #[test]
    fn reads_the_training_range_and_refuses_a_bad_one() {
        let mut m = meta();
        assert!(Contract::from_metadata(&m).unwrap().training_max.is_empty());
        m.insert("bev_batch.training_max".into(), r#"{"speed_limit_kph": 40.0, "v_ref_mps": 11.1}"#.into());
        assert_eq!(Contract::from_metadata(&m).unwrap().training_max["speed_limit_kph"], 40.0);
        m.insert("bev_batch.training_max".into(), r#"{"speed_limit_kph": "fast"}"#.into());
        let e = Contract::from_metadata(&m).unwrap_err().join("; ");
        assert!(e.contains("`bev_batch.training_max`: expected JSON"), "{e}");
    }

    #[test]
    fn reads_the_rollout_choice_and_refuses_a_bad_one() {
        let mut m = meta();
        assert_eq!(Contract::from_metadata(&m).unwrap().rollout, None);
        m.insert(
            "bev_batch.rollout".into(),
            r#"{"chosen":"autoregressive","mae_pid_kph":2.5,"mae_autoregressive_kph":2.4,"trips":12}"#.into(),
        );
        let c = Contract::from_metadata(&m).unwrap();
        assert_eq!(c.rollout.as_ref().unwrap().chosen, crate::driver::rollout::Rollout::Autoregressive);
        assert_eq!(crate::driver::rollout::Rollout::Auto.resolve(c.rollout.as_ref()), crate::driver::rollout::Rollout::Autoregressive);
        assert_eq!(crate::driver::rollout::Rollout::Pid.resolve(c.rollout.as_ref()), crate::driver::rollout::Rollout::Pid);
        for (bad, why) in [
            (r#"{"chosen":"auto","mae_pid_kph":2.5,"mae_autoregressive_kph":2.4,"trips":12}"#, "not `auto`"),
            (r#"{"chosen":"pid","mae_pid_kph":-1,"mae_autoregressive_kph":2.4,"trips":12}"#, "`mae_pid_kph` must be a finite error"),
            (r#"{"chosen":"sideways"}"#, "expected JSON"),
        ] {
            m.insert("bev_batch.rollout".into(), bad.into());
            let e = Contract::from_metadata(&m).unwrap_err().join("; ");
            assert!(e.contains("`bev_batch.rollout`") && e.contains(why), "{e}");
        }
        m.remove("bev_batch.rollout");
        assert_eq!(
            crate::driver::rollout::Rollout::Auto.resolve(Contract::from_metadata(&m).unwrap().rollout.as_ref()),
            crate::driver::rollout::Rollout::Pid
        );
    }

    #[test]
    fn reads_the_cruise_ratio_and_refuses_one_out_of_range() {
        let mut m = meta();
        assert_eq!(Contract::from_metadata(&m).unwrap().cruise_ratio, None);
        m.insert("bev_batch.cruise_ratio".into(), "1.12".into());
        assert_eq!(Contract::from_metadata(&m).unwrap().cruise_ratio, Some(1.12));
        for bad in ["7", "fast"] {
            m.insert("bev_batch.cruise_ratio".into(), bad.into());
            let e = Contract::from_metadata(&m).unwrap_err().join("\n");
            assert!(e.contains("`bev_batch.cruise_ratio`: expected a ratio between 0.3 and 2"), "{e}");
        }
    }

    #[test]
    fn reads_the_hard_accel_and_names_a_bad_rate() {
        let mut m = meta();
        assert_eq!(Contract::from_metadata(&m).unwrap().hard_accel, None);
        m.insert("bev_batch.hard_accel".into(), r#"{"accel_mps2":1.05,"decel_mps2":1.32}"#.into());
        let h = Contract::from_metadata(&m).unwrap().hard_accel.unwrap();
        assert_eq!((h.accel_mps2, h.decel_mps2), (1.05, 1.32));
        for (bad, why) in [
            (r#"{"accel_mps2":1.05,"decel_mps2":0}"#, "`decel_mps2` must be a rate in (0, 10] m/s², found 0"),
            (r#"{"accel_mps2":1.05}"#, "expected JSON {\"accel_mps2\", \"decel_mps2\"}"),
            (r#"{"accel_mps2":1,"decel_mps2":1,"jerk":2}"#, "unknown field `jerk`"),
        ] {
            m.insert("bev_batch.hard_accel".into(), bad.into());
            let e = Contract::from_metadata(&m).unwrap_err().join("; ");
            assert!(e.contains("`bev_batch.hard_accel`") && e.contains(why), "{e}");
        }
    }

    #[test]
    fn lists_every_problem() {
        let mut m = meta();
        m.remove("bev_batch.stride_m");
        m.insert("bev_batch.road_features".into(), "grade,warp,traffic_signal".into());
        m.insert("bev_batch.scaler".into(), r#"{"v_mps":[8,0],"a_mps2":[0,1],"traffic_signal":[0,1]}"#.into());
        let e = Contract::from_metadata(&m).unwrap_err().join("\n");
        for want in [
            "`bev_batch.stride_m` is missing",
            "unknown road feature `warp`",
            "v_mps",
            "no entry for continuous feature `grade`",
            "categorical feature",
        ] {
            assert!(e.contains(want), "{want} not in:\n{e}");
        }
    }
}
