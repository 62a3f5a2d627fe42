//! Stops at traffic signals as what they are: a stop or a pass.
//!
//! A signal's phase is in no model input, so a least-squares driver model
//! predicts the mean of "stop" and "go" there — a rolling slowdown no
//! driver does, and the energy of neither. Instead each driver's stop
//! behaviour is learned from their recorded trips ([`learn`]): the share of
//! signals they stop at, how hard they brake into and pull away from a stop,
//! and how long they stand, in the queue before the line included. A
//! profile then gets, per signal, a seeded draw (stop with that share,
//! spread over the route's signals by the model's own slowdown at each,
//! [`signal_shares`], [`apply_shares`]): at a stop the speed follows the driver's braking and
//! pulling-away envelopes down to 0 and back to the model's profile, and
//! the driver's mean standing time goes into the time base (the auxiliaries
//! run while the car waits).
//!
//! Pure functions of per-metre columns on the 1 m grid (`v` in m/s).

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A signal counts as stopped at when the speed within this many metres of
/// it drops below [`STOPPED_MPS`].
pub const STOP_RADIUS_M: usize = 15;
/// Below this a recorded car is standing, m/s.
pub const STOPPED_MPS: f64 = 1.0;
/// A car standing this many metres before a signal (not past the previous
/// one) is in its queue: it stopped for that signal. On the Helsinki test
/// trips two thirds of the standing away from the ±15 m of a signal stop is
/// 15–40 m before a signal.
pub const QUEUE_M: usize = 40;

/// Distances from the stop metre over which braking and pulling away are
/// measured (v² = 2·a·d), m.
const ENVELOPE_M: std::ops::RangeInclusive<usize> = 5..=30;

/// One driver's behaviour at traffic signals, learned from their trips.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StopBehaviour {
    /// Signals seen in the trips it was learned from.
    pub signals: usize,
    /// Share of them the driver stopped at.
    pub stop_share: f64,
    /// Braking into a stop, m/s² (median of v²/2d over 5–30 m before it):
    /// what a stop's braking comes to over those metres. A drawn stop brakes
    /// at this rate down to 0 only without `brake_peak_mps2`; with it, at
    /// the peak ([`Envelope::of`]).
    pub decel_mps2: f64,
    /// Pulling away from it, m/s² (the same over 5–30 m after it).
    pub accel_mps2: f64,
    /// Mean standing time per stop, s (recorded time beyond what crossing
    /// the metres of the queue and around the stop at 0.5 m/s would take).
    pub dwell_s: f64,
    /// λ: a signal the model's pass profile dips at by `d` ([`dips`]) is
    /// stopped at with probability 1 − exp(−λ·d), fitted on the driver's
    /// validation trips so that the mean over their signals is `stop_share`
    /// (`training::signal_rate`). A route whose signals the model rolls
    /// through then gets fewer stops than the driver's average, one of deep
    /// dips more. `None` (a model written before it, or stops from the
    /// uncertainty stage's parameters): each route's signals get `stop_share`
    /// on average ([`signal_shares`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dip_rate: Option<f64>,
    /// How long the driver's deceleration takes to build up into a stop,
    /// and their pulling away to taper back into cruising, s: the time a
    /// smooth join of the envelopes to the profile turns the acceleration
    /// over ([`apply_shares`]), learned from the trips' 10–90 % times
    /// ([`super::ramps`]). `None` (a model written before them, trips with
    /// no braking to read, the uncertainty stage's `stop_onset_s: 0`):
    /// 0, the envelopes join the profile at a corner.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub brake_onset_s: Option<f64>,
    /// How long pulling away takes to taper into cruising, s (as
    /// `brake_onset_s`, from the 90–10 % fall of the acceleration).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pull_taper_s: Option<f64>,
    /// How much the braking differs from stop to stop: σ of ln(rate) about
    /// the driver's median, each stop's rate the median of its own v²/2d
    /// over 5–30 m before it, σ read off the 5–95 % range ([`spread`]). A
    /// drawn stop's peak ([`Envelope::of`]) is the driver's × exp(σ·z), z a
    /// seeded standard normal ([`rate_factor`]): drivers do not brake alike
    /// at every light (the shipped personas' 5–95 % are ×0.73–1.37 of their
    /// median, σ ≈ 0.19). Alone it hardly moved the drawn drives' p95 |a|
    /// (`brake_peak_mps2` did); it is there because the spread is the
    /// driver's, and the uncertainty stage's draws should have it. `None`
    /// (a model written before it, fewer than [`SPREAD_MIN_STOPS`] stops):
    /// every stop at the driver's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decel_log_sd: Option<f64>,
    /// The same for pulling away (×0.67–1.50, σ ≈ 0.23–0.25, for the shipped
    /// personas).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub accel_log_sd: Option<f64>,
    /// How hard the driver brakes at the height of a stop, m/s²: the
    /// median over their stops of each one's peak deceleration (over 4 m,
    /// within 42 m of it, [`peak_braking`]). The envelope brakes at it ([`Envelope`]) and
    /// the join over `brake_onset_s` builds up to it, so the 5–30 m rate
    /// `decel_mps2` is what the two give, not a rate of its own.
    ///
    /// Why: drivers do not brake at one rate down to 0. On the personas'
    /// training trips each stop peaks at a median 1.3–1.4× its 5–30 m rate,
    /// 7–11 m before the stop, and eases to a third of the peak in the last
    /// metre; at one rate the drawn drives' p95 |a| was that rate, −13 to
    /// −17 % of the true traces' on the Helsinki whole test trips. `None`
    /// (a model written before it, fewer than [`SPREAD_MIN_STOPS`] stops,
    /// the uncertainty stage's `stop_peak_ratio: 0`): `decel_mps2` down
    /// to 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub brake_peak_mps2: Option<f64>,
    /// The speed below which the driver eases off the brake into the stop,
    /// m/s ([`Envelope`]): from there the deceleration falls as v^(2/3),
    /// to none at the standstill. Fitted to the driver's speeds over the
    /// last 10 m of their stops ([`learn`]). `None`, or without a peak:
    /// no easing.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub brake_ease_mps: Option<f64>,
}

/// A stop's braking envelope: the highest speed at `d` m before the stop,
/// √(v_e² + 2·a_p·(d − d_e)) above the easing distance d_e = ¾·v_e²/a_p
/// (a constant peak deceleration a_p) and v_e·(d/d_e)^¾ below it (a
/// deceleration falling as √d, as v^(2/3), to 0 at the stop; the two meet
/// at d_e with the same speed and deceleration). v_e = 0 is √(2·a_p·d).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Envelope {
    /// The peak deceleration, m/s².
    pub peak_mps2: f64,
    /// The speed below which braking eases, m/s.
    pub ease_mps: f64,
}

impl Envelope {
    /// Driver `b`'s envelope at a stop whose braking is drawn `factor`
    /// times theirs ([`rate_factor`]): the peak, else the 5–30 m rate.
    /// Without a peak, `decel_mps2` down to 0 (no easing: an easing speed
    /// belongs to the peak it was fitted with).
    pub fn of(b: &StopBehaviour, factor: f64) -> Self {
        match b.brake_peak_mps2 {
            Some(p) => Envelope { peak_mps2: p * factor, ease_mps: b.brake_ease_mps.unwrap_or(0.0) },
            None => Envelope { peak_mps2: b.decel_mps2 * factor, ease_mps: 0.0 },
        }
    }

    /// The speed cap `d` m before the stop, m/s.
    pub fn speed(&self, d: f64) -> f64 {
        let (a, ve) = (self.peak_mps2, self.ease_mps);
        let de = 0.75 * ve * ve / a;
        if d >= de {
            (ve * ve + 2.0 * a * (d - de)).sqrt()
        } else {
            ve * (d / de).powf(0.75)
        }
    }
}

impl StopBehaviour {
    /// A behaviour from its learned numbers alone: no dip rate, one rate to
    /// 0 at every stop, the envelopes joined at a corner (the tests'
    /// drivers; the uncertainty stage's parameters set the rest).
    pub fn new(signals: usize, stop_share: f64, decel_mps2: f64, accel_mps2: f64, dwell_s: f64) -> Self {
        StopBehaviour {
            signals,
            stop_share,
            decel_mps2,
            accel_mps2,
            dwell_s,
            dip_rate: None,
            brake_onset_s: None,
            pull_taper_s: None,
            decel_log_sd: None,
            accel_log_sd: None,
            brake_peak_mps2: None,
            brake_ease_mps: None,
        }
    }

    /// The envelopes' joins and spreads, for reports ([`Self::ramps`],
    /// [`Self::spreads`]).
    pub fn envelopes(&self) -> String {
        let peak = self.brake_peak_mps2.map_or("braking at one rate".to_string(), |p| format!("braking peaks at {p:.2} m/s²"));
        let ease = self.brake_ease_mps.map_or("to the standstill".to_string(), |v| format!("and eases below {v:.1} m/s"));
        format!("{}; {peak} {ease}; {}", self.ramps(), self.spreads())
    }

    /// How much the rates differ from stop to stop, for reports: "each
    /// stop's braking ×0.72–1.39, pulling away ×0.67–1.49 of it (5–95 %)".
    pub fn spreads(&self) -> String {
        if self.decel_log_sd.is_none() && self.accel_log_sd.is_none() {
            return "every stop at these rates".to_string();
        }
        let part = |sd: Option<f64>, what: &str| match sd {
            Some(sd) => format!("{what} ×{:.2}–{:.2}", (-Z_95 * sd).exp(), (Z_95 * sd).exp()),
            None => format!("{what} the same at every stop"),
        };
        format!("{}, {} of it (5–95 %)", part(self.decel_log_sd, "each stop's braking"), part(self.accel_log_sd, "pulling away"))
    }

    /// How the envelopes join the profile, for reports: "braking builds up
    /// over 2.9 s, pulling away tapers over 9.0 s".
    pub fn ramps(&self) -> String {
        let part = |x: Option<f64>, what: &str| x.map_or(format!("{what} joined at a corner"), |t| format!("{what} over {t:.1} s"));
        format!("{}, {}", part(self.brake_onset_s, "braking builds up"), part(self.pull_taper_s, "pulling away tapers"))
    }

    /// What is out of range, each as a sentence.
    pub fn check(&self) -> Vec<String> {
        let mut e = Vec::new();
        if !(0.0..=1.0).contains(&self.stop_share) {
            e.push(format!("stop_share {} is not a share (0–1)", self.stop_share));
        }
        for (name, x) in [("decel_mps2", self.decel_mps2), ("accel_mps2", self.accel_mps2)] {
            if !(x > 0.0 && x <= 10.0) {
                e.push(format!("{name} {x}: expected 0 < a ≤ 10 m/s²"));
            }
        }
        if !(0.0..=3600.0).contains(&self.dwell_s) {
            e.push(format!("dwell_s {}: expected 0–3600 s", self.dwell_s));
        }
        if let Some(r) = self.dip_rate {
            if !(r.is_finite() && r >= 0.0) {
                e.push(format!("dip_rate {r}: expected a finite rate ≥ 0"));
            }
        }
        for (name, x) in [("brake_onset_s", self.brake_onset_s), ("pull_taper_s", self.pull_taper_s)] {
            if let Some(t) = x {
                if !(0.0..=RAMP_MAX_S).contains(&t) {
                    e.push(format!("{name} {t}: expected 0–{RAMP_MAX_S} s"));
                }
            }
        }
        if let Some(v) = self.brake_ease_mps {
            if !(0.0..=EASE_MAX_MPS).contains(&v) {
                e.push(format!("brake_ease_mps {v}: expected 0–{EASE_MAX_MPS} m/s"));
            }
        }
        if let Some(a) = self.brake_peak_mps2 {
            if !(a > 0.0 && a <= 10.0) {
                e.push(format!("brake_peak_mps2 {a}: expected 0 < a ≤ 10 m/s²"));
            }
        }
        for (name, x) in [("decel_log_sd", self.decel_log_sd), ("accel_log_sd", self.accel_log_sd)] {
            if let Some(sd) = x {
                if !(0.0..=LOG_SD_MAX).contains(&sd) {
                    e.push(format!("{name} {sd}: expected 0–{LOG_SD_MAX} (the spread of ln(rate))"));
                }
            }
        }
        e
    }
}

/// The highest easing speed a model may hold, m/s (and the highest
/// [`learn`] tries).
pub const EASE_MAX_MPS: f64 = 8.0;
/// The last metres before a stop whose speeds say how the driver eases
/// off the brake ([`learn`]).
const EASE_M: std::ops::RangeInclusive<usize> = 1..=10;

/// The widest spread of ln(rate) a model may hold (×0.29–3.4 at 5–95 %).
pub const LOG_SD_MAX: f64 = 0.75;
/// A driver's spread is learned from at least this many stops.
pub const SPREAD_MIN_STOPS: usize = 10;
/// A stop's rate stays within this many standard deviations of the
/// median: a seeded normal's tail (1 in 160 beyond) would otherwise give a
/// calm driver's stop an aggressive one's braking.
const Z_MAX: f64 = 2.5;
/// The standard normal's 95th percentile.
const Z_95: f64 = 1.645;
/// Where in a seed's stream the rates' draws are (the stop-or-pass draws
/// are at the signal's index, the uncertainty stage's own at 1 000 000+).
const RATE_STREAM: u64 = 2_000_000;

/// Signal `k`'s braking and pulling-away factors under `seed`: exp(σ·z),
/// z a standard normal (Box–Muller of the seed's draws, within ±[`Z_MAX`]);
/// 1 without a spread. The same signal and seed give every driver the same
/// z, so two drivers meeting a light red brake relatively alike there, and
/// their paired difference is how they drive.
pub fn rate_factor(b: &StopBehaviour, seed: u64, k: usize) -> (f64, f64) {
    let z =
        |j: u64| normal(draw(seed, RATE_STREAM + 4 * k as u64 + j), draw(seed, RATE_STREAM + 4 * k as u64 + j + 1)).clamp(-Z_MAX, Z_MAX);
    let f = |sd: Option<f64>, j: u64| sd.map_or(1.0, |sd| (sd * z(j)).exp());
    (f(b.decel_log_sd, 0), f(b.accel_log_sd, 2))
}

/// A standard normal number from two uniforms in [0, 1) (Box–Muller).
pub fn normal(u1: f64, u2: f64) -> f64 {
    (-2.0 * (1.0 - u1).ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// The longest braking onset or pulling-away taper a model may hold, s.
pub const RAMP_MAX_S: f64 = 60.0;

/// The first metre of each run of `traffic_signal`.
pub fn signal_metres(signal: &[bool]) -> Vec<usize> {
    (0..signal.len()).filter(|&i| signal[i] && (i == 0 || !signal[i - 1])).collect()
}

/// The signals of `signals` a recorded trace `v` stops at (speed below
/// [`STOPPED_MPS`] in the queue before it or within [`STOP_RADIUS_M`] of
/// it, [`stop_near`]): what the `signal_stop` input is in training.
pub fn stopped_in_trace(v: &[f64], signals: &[usize]) -> Vec<usize> {
    (0..signals.len()).filter(|&k| stop_near(v, signals, k).is_some()).map(|k| signals[k]).collect()
}

/// The signals of `signals` on an `n`-metre route whose seeded draw is a
/// stop with `b`'s share: those [`apply`] stops at (the same draws, and
/// none at the route's first or last metre).
pub fn drawn_stops(signals: &[usize], n: usize, b: &StopBehaviour, seed: u64) -> Vec<usize> {
    signals.iter().enumerate().filter(|&(k, &at)| at != 0 && at + 1 < n && draw(seed, k as u64) < b.stop_share).map(|(_, &at)| at).collect()
}

/// The `signal_stop` input of an `n`-metre route: `value` within
/// [`STOP_RADIUS_M`] of each signal of `stopped`, 0 elsewhere. A model
/// reading it learns a stop and a pass as two behaviours, not their mean.
pub fn stop_input(n: usize, stopped: &[usize], value: f64) -> Vec<f64> {
    let mut x = vec![0.0; n];
    for &at in stopped {
        let (lo, hi) = (at.saturating_sub(STOP_RADIUS_M), (at + STOP_RADIUS_M).min(n.saturating_sub(1)));
        for v in x.iter_mut().take(hi + 1).skip(lo) {
            *v = value;
        }
    }
    x
}

/// The metres signal `k` of `signals` answers for: its queue, from
/// [`QUEUE_M`] before it (but past the previous signal's
/// [`STOP_RADIUS_M`]), to [`STOP_RADIUS_M`] after it.
fn approach(n: usize, signals: &[usize], k: usize) -> (usize, usize) {
    let at = signals[k];
    (
        at.saturating_sub(QUEUE_M).max(past_previous(signals, k)).min(at.saturating_sub(STOP_RADIUS_M)),
        (at + STOP_RADIUS_M).min(n.saturating_sub(1)),
    )
}

/// The first metre past the [`STOP_RADIUS_M`] of the signal before signal
/// `k` (0 for the first).
fn past_previous(signals: &[usize], k: usize) -> usize {
    if k > 0 {
        signals[k - 1] + STOP_RADIUS_M + 1
    } else {
        0
    }
}

/// The metre of least speed in the approach of signal `k` of `signals`
/// ([`approach`]), if the speed there is below [`STOPPED_MPS`].
fn stop_near(v: &[f64], signals: &[usize], k: usize) -> Option<usize> {
    let (lo, hi) = approach(v.len(), signals, k);
    let m = (lo..=hi).min_by(|&a, &b| v[a].total_cmp(&v[b]))?;
    (v[m] < STOPPED_MPS).then_some(m)
}

/// The spread of ln(rate) of one driver's stops about their own median,
/// from the 5–95 % range of `each` (rates by driver) pooled over the
/// drivers with at least [`SPREAD_MIN_STOPS`] stops: (q95 − q5)/(2·1.645),
/// the σ of a normal of that range. `None` without such a driver.
///
/// Why about each driver's median: pooled over the personas, the generic
/// model's σ was 0.40 (each persona's 0.20–0.22), the drivers' differences
/// counted as one driver's, and a driver fine-tuned on few trips inherits
/// it through the prior. Why the range, not the s.d.: a few outlying stops
/// made calm's s.d. 0.21 where the 5–95 % range of its rates is ×0.80–1.28
/// (σ 0.14), and drawn at the s.d. the stops spread wider than the driver's.
fn spread(each: &BTreeMap<&str, Vec<f64>>) -> Option<f64> {
    let mut dev = Vec::new();
    for rates in each.values() {
        let l: Vec<f64> = rates.iter().filter(|v| v.is_finite() && **v > 0.0).map(|v| v.ln()).collect();
        if l.len() < SPREAD_MIN_STOPS {
            continue;
        }
        let m = median(l.clone())?;
        dev.extend(l.iter().map(|x| x - m));
    }
    if dev.is_empty() {
        return None;
    }
    dev.sort_by(f64::total_cmp);
    let q = |p: f64| dev[((p * (dev.len() - 1) as f64).round() as usize).min(dev.len() - 1)];
    Some(((q(0.95) - q(0.05)) / (2.0 * Z_95)).min(LOG_SD_MAX))
}

fn median(mut x: Vec<f64>) -> Option<f64> {
    x.retain(|v| v.is_finite());
    if x.is_empty() {
        return None;
    }
    x.sort_by(f64::total_cmp);
    Some(x[x.len() / 2])
}

/// One recorded trip on the grid: speed (m/s), signal flags, recorded time
/// (s), and whose it is (a model learned from several drivers' trips
/// spreads its stops by how much each driver's differ, not by how much
/// the drivers differ: [`spread`]).
pub struct Recorded<'a> {
    pub v_mps: &'a [f64],
    pub traffic_signal: &'a [bool],
    pub time_s: &'a [f64],
    pub driver: &'a str,
}

/// Whether a signal at metre `at` of a trip of `n` metres counts: not
/// within [`STOP_RADIUS_M`] of its start or end (the car starts or ends its
/// trip there, whatever the light). The share ([`learn`]) and the dip rate
/// (`training::signal_rate`) are over the same signals.
pub fn counts(at: usize, n: usize) -> bool {
    at >= STOP_RADIUS_M && at + STOP_RADIUS_M < n
}

/// Learn a driver's stop behaviour from their trips; `None` when they passed
/// no signal. A signal near a trip's start or end is left out ([`counts`]).
pub fn learn(trips: &[Recorded<'_>]) -> Option<StopBehaviour> {
    let (mut signals, mut stops) = (0usize, 0usize);
    let (mut dec, mut acc, mut dwell) = (Vec::new(), Vec::new(), Vec::new());
    let (mut rise, mut fall) = (Vec::new(), Vec::new());
    // Each stop's own rates (the median over its distances), for their spread.
    let (mut dec_each, mut acc_each) = (BTreeMap::<&str, Vec<f64>>::new(), BTreeMap::<&str, Vec<f64>>::new());
    // Each stop's peak braking, and its speeds over its last metres
    // against braking at that peak to 0, one list per distance of EASE_M.
    let (mut peaks, mut ease) = (Vec::new(), vec![Vec::new(); EASE_M.count()]);
    for t in trips {
        let n = t.v_mps.len();
        let at_all = signal_metres(t.traffic_signal);
        for (k, &at) in at_all.iter().enumerate() {
            if !counts(at, n) {
                continue;
            }
            signals += 1;
            let Some(m) = stop_near(t.v_mps, &at_all, k) else { continue };
            stops += 1;
            rise.extend(super::ramps::brake_rise_s(t.v_mps, t.time_s, m));
            fall.extend(super::ramps::pull_fall_s(t.v_mps, t.time_s, m));
            let (mut dec1, mut acc1) = (Vec::new(), Vec::new());
            for d in ENVELOPE_M {
                if m >= d {
                    dec1.push(t.v_mps[m - d].powi(2) / (2.0 * d as f64));
                }
                if m + d < n {
                    acc1.push(t.v_mps[m + d].powi(2) / (2.0 * d as f64));
                }
            }
            // A stop read over most of the envelope's distances (not one
            // at a trip's end) has a rate of its own.
            let most = ENVELOPE_M.count() / 2;
            if dec1.len() > most {
                dec_each.entry(t.driver).or_default().extend(median(dec1.clone()));
            }
            if let Some(p) = peak_braking(t.v_mps, m) {
                peaks.push(p);
                for (j, d) in EASE_M.enumerate() {
                    ease[j].push(t.v_mps[m - d] / (2.0 * p * d as f64).sqrt());
                }
            }
            if acc1.len() > most {
                acc_each.entry(t.driver).or_default().extend(median(acc1.clone()));
            }
            dec.extend(dec1);
            acc.extend(acc1);
            // The standing in the queue and around the stop (not the
            // previous signal's).
            let (q, _) = approach(n, &at_all, k);
            let lo = q.min(m.saturating_sub(STOP_RADIUS_M)).max(past_previous(&at_all, k)).min(m);
            let hi = (m + STOP_RADIUS_M).max(at + STOP_RADIUS_M).min(n - 1);
            let pace: f64 = (lo + 1..=hi).map(|k| 1.0 / (0.5 * (t.v_mps[k] + t.v_mps[k - 1])).max(0.5)).sum();
            dwell.push((t.time_s[hi] - t.time_s[lo] - pace).max(0.0));
        }
    }
    if signals == 0 {
        return None;
    }
    let peak = (peaks.len() >= SPREAD_MIN_STOPS).then(|| median(peaks)).flatten();
    Some(StopBehaviour {
        signals,
        stop_share: stops as f64 / signals as f64,
        decel_mps2: median(dec).unwrap_or(1.5),
        accel_mps2: median(acc).unwrap_or(1.5),
        dwell_s: if dwell.is_empty() { 0.0 } else { dwell.iter().sum::<f64>() / dwell.len() as f64 },
        dip_rate: None,
        brake_onset_s: median(rise).map(|r| (r / super::ramps::TEN_TO_NINETY).min(RAMP_MAX_S)),
        pull_taper_s: median(fall).map(|f| (f / super::ramps::TEN_TO_NINETY).min(RAMP_MAX_S)),
        decel_log_sd: spread(&dec_each),
        accel_log_sd: spread(&acc_each),
        brake_peak_mps2: peak,
        brake_ease_mps: peak.and_then(|p| ease_speed(&ease, p)),
    })
}

/// Over how many metres a stop's peak braking is read, and how far before
/// it it is looked for ([`peak_braking`]).
const PEAK_OVER_M: usize = 4;
const PEAK_WITHIN_M: usize = 40;

/// The highest deceleration of a trace `v` into its stop at metre `m`,
/// over [`PEAK_OVER_M`] (Δv²/2Δs) within [`PEAK_WITHIN_M`] before it, m/s²;
/// `None` for a stop nearer the trip's start than that, or none braked.
/// (The peak of 39 overlapping windows of a noisy log reads a little high;
/// over 4 m at a 0.5 s log the personas' came to 1.31–1.39× their 5–30 m
/// rate, where the height of their median deceleration curve is
/// 1.27–1.33×.)
fn peak_braking(v: &[f64], m: usize) -> Option<f64> {
    let h = PEAK_OVER_M / 2;
    if m < PEAK_WITHIN_M + h {
        return None;
    }
    let p = (h..=PEAK_WITHIN_M).map(|d| (v[m - d - h].powi(2) - v[m - d + h].powi(2)) / (2.0 * PEAK_OVER_M as f64)).fold(0.0, f64::max);
    (p > 0.0).then_some(p)
}

/// The easing speed whose envelope at the driver's `peak` best follows the
/// median, over the driver's stops, of each stop's speed at the last metres
/// of [`EASE_M`] against braking at its own peak down to 0 (`ratios`, one
/// list per metre), least squares on a 0.05 m/s grid; `None` from fewer
/// than [`SPREAD_MIN_STOPS`] stops.
fn ease_speed(ratios: &[Vec<f64>], peak: f64) -> Option<f64> {
    if ratios.iter().any(|r| r.len() < SPREAD_MIN_STOPS) {
        return None;
    }
    let want: Vec<f64> = ratios.iter().map(|r| median(r.clone()).unwrap_or(1.0)).collect();
    let sse = |ve: f64| {
        let e = Envelope { peak_mps2: peak, ease_mps: ve };
        EASE_M.zip(&want).map(|(d, w)| (e.speed(d as f64) / (2.0 * peak * d as f64).sqrt() - w).powi(2)).sum::<f64>()
    };
    (0..=(EASE_MAX_MPS / 0.05) as usize).map(|k| k as f64 * 0.05).min_by(|a, b| sse(*a).total_cmp(&sse(*b)))
}

/// How many signals' worth of evidence the prior behaviour of
/// [`with_prior`] counts as: about five urban trips. A driver fine-tuned on
/// one trip (8 signals) otherwise gets a share from 8 draws of a coin; one
/// fine-tuned on 1 500 signals moves by under 1 % of its share.
pub const PRIOR_SIGNALS: f64 = 40.0;

/// How many stops' worth of evidence the prior's braking and pulling away
/// (their rates and the braking's peak) count as in [`with_prior`]: the
/// spread of one stop's rate about its driver's (σ_w ≈ 0.2 in ln, the
/// `decel_log_sd` and `accel_log_sd` learned) squared over the spread of
/// the drivers' own rates about each other's (σ_b, 0.41 braking and 0.48
/// pulling away in ln over the seven personas: calm 1.04 to racer 2.73
/// m/s² braking), the empirical-Bayes weight of a mean of stops. Weighed as
/// many stops as the share's [`PRIOR_SIGNALS`] (13.6 at a share of 0.34),
/// the aggressive driver fine-tuned on one trip (3 stops) braked at 1.67
/// m/s², the average driver's 1.49 more than its own 2.5; now at 2.43.
/// Not the onset and taper: one trip's (3.2 and 6.3 s against the same
/// driver's 1.9 and 3.6 s from all trips) are further from the driver than
/// the prior's (2.4 and 5.8 s).
pub const PRIOR_RATE_STOPS: f64 = 0.25;

/// A driver's behaviour learned from few trips, shrunk towards `prior` (the
/// behaviour of the model it is fine-tuned from, the average driver's): the
/// share as (stops + k·p₀)/(signals + k) with k = [`PRIOR_SIGNALS`]; the
/// braking, pulling away and the braking's peak as means weighted by the
/// driver's stops and [`PRIOR_RATE_STOPS`] (how hard a driver brakes shows
/// within a few stops, how often they meet a red light does not); the
/// standing time, the onset, the taper, the easing speed and the spreads,
/// which take many stops to tell apart, weighted by the stops and the
/// prior's k·p₀. A driver
/// whose stops are too few for a peak of their own (`SPREAD_MIN_STOPS`)
/// gets their braking × the prior's peak over its braking, not the prior's
/// peak: the peak is 1.29–1.47× the braking for every persona. Without a
/// prior the driver's own; without signals of their own, the prior's.
pub fn with_prior(own: Option<StopBehaviour>, prior: Option<&StopBehaviour>) -> Option<StopBehaviour> {
    let Some(p) = prior else { return own };
    let b = own.unwrap_or(StopBehaviour { signals: 0, ..p.clone() });
    let (n, k) = (b.signals as f64, PRIOR_SIGNALS);
    let (stops, prior_stops) = (b.stop_share * n, k * p.stop_share);
    let weighed = |k0: f64| move |x: f64, x0: f64| if stops + k0 > 0.0 { (stops * x + k0 * x0) / (stops + k0) } else { x0 };
    // Without a stop of the driver's own, both are the prior's.
    let (w, r) = (weighed(prior_stops), weighed(PRIOR_RATE_STOPS));
    let own_peak = b.brake_peak_mps2.or_else(|| {
        let ratio = p.brake_peak_mps2? / p.decel_mps2;
        (stops > 0.0 && ratio.is_finite()).then_some(b.decel_mps2 * ratio)
    });
    Some(StopBehaviour {
        signals: b.signals,
        stop_share: (stops + prior_stops) / (n + k),
        decel_mps2: r(b.decel_mps2, p.decel_mps2),
        accel_mps2: r(b.accel_mps2, p.accel_mps2),
        dwell_s: w(b.dwell_s, p.dwell_s),
        // Fitted anew on the model it is stored in (`training::signal_rate`):
        // a rate belongs to the profile it was fitted on.
        dip_rate: None,
        brake_onset_s: either(b.brake_onset_s, p.brake_onset_s, &w),
        pull_taper_s: either(b.pull_taper_s, p.pull_taper_s, &w),
        decel_log_sd: either(b.decel_log_sd, p.decel_log_sd, &w),
        accel_log_sd: either(b.accel_log_sd, p.accel_log_sd, &w),
        brake_peak_mps2: either(own_peak, p.brake_peak_mps2, &r),
        brake_ease_mps: either(b.brake_ease_mps, p.brake_ease_mps, &w),
    })
}

/// `w` of the driver's and the prior's value where both have one, else the
/// one there is.
fn either(own: Option<f64>, prior: Option<f64>, w: &dyn Fn(f64, f64) -> f64) -> Option<f64> {
    match (own, prior) {
        (Some(x), Some(x0)) => Some(w(x, x0)),
        (x, x0) => x.or(x0),
    }
}

/// A uniform number in [0, 1) from `seed` and `k` (SplitMix64): the same
/// draw for the same route, driver and signal, whatever the batch or thread.
pub fn draw(seed: u64, k: u64) -> f64 {
    let mut z = seed.wrapping_add(k.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

/// The model's own slowdown at a signal is looked for within this many
/// metres of it, against its fastest within [`DIP_REF_M`], m.
const DIP_NEAR_M: usize = 20;
const DIP_REF_M: usize = 100;
/// Every signal keeps at least this weight, so none is never stopped at.
const DIP_FLOOR: f64 = 0.05;

/// How far a pass profile `v` (m/s, the model's before any stop is drawn,
/// at the reference cutoff: `Prediction::v_ref_mps`) slows at each signal
/// of `signals`: 1 − (its slowest within 20 m) / (its fastest within
/// 100 m), at least [`DIP_FLOOR`] (1 where it does not move).
///
/// The slowest metre, not the mean within 20 m: on 172–174 new routes per
/// persona it followed the recorded drivers' per-trip Wh/km more closely
/// (correlation 0.899 / 0.886 / 0.869 for calm / normal / aggressive,
/// against 0.893 / 0.875 / 0.868). Read off the stage's own profile, a
/// sharp minimum rises with the smoothing, so the stop count followed
/// `cutoff_per_m`; read off the reference profile it does not.
pub fn dips(v: &[f64], signals: &[usize]) -> Vec<f64> {
    let n = v.len();
    signals
        .iter()
        .map(|&at| {
            if n == 0 {
                return 1.0;
            }
            let at = at.min(n - 1);
            let near = |r: usize| at.saturating_sub(r)..=(at + r).min(n - 1);
            let slowest = near(DIP_NEAR_M).map(|i| v[i]).fold(f64::INFINITY, f64::min);
            let fastest = near(DIP_REF_M).map(|i| v[i]).fold(0.0, f64::max);
            if fastest > 0.0 {
                (1.0 - slowest / fastest).clamp(DIP_FLOOR, 1.0)
            } else {
                1.0
            }
        })
        .collect()
}

/// The rate λ at which signals of dips `dips` ([`dips`]) are stopped at
/// (probability 1 − exp(−λ·dip)) by a driver stopping at `share` of them:
/// the mean probability over them is `share`. `None` without a dip or for
/// a share of 0 or 1 (those stay 0 and 1 at every signal).
pub fn dip_rate(dips: &[f64], share: f64) -> Option<f64> {
    if !(share > 0.0 && share < 1.0) || dips.is_empty() {
        return None;
    }
    // λ = −c·ln(1 − share): c = 1 is the share at a full dip.
    let keep = -(1.0 - share).ln();
    let mean = |c: f64| dips.iter().map(|d| 1.0 - (-keep * c * d).exp()).sum::<f64>() / dips.len() as f64;
    // The mean rises with c from 0 towards 1: bisect for `share`.
    let (mut lo, mut hi) = (0.0, 1.0);
    while mean(hi) < share && hi < 1e6 {
        hi *= 2.0;
    }
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if mean(mid) < share {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some(keep * 0.5 * (lo + hi))
}

/// Each signal's probability of a stop on a route whose pass profile is
/// `v` (the model's, before any stop is drawn), for a driver of behaviour
/// `b`: more where the model itself slows down more.
///
/// Why: a least-squares model slows at each signal by how often its
/// drivers stopped there, so its dip says which lights are often red (a
/// queue after a turn, a busy crossing) and which it rolls through (a green
/// wave on an arterial). Drawn at one share everywhere, stops fell as often
/// on fast arterials, where a stop costs most, as in slow streets: on 240
/// routes no model saw every leave-one-out driver came out +1.6 to +3.9 %
/// above the recorded traces, and the model's profile with the traces' own
/// stops put on it was within ±1.2 % (docs/driver-training.md).
///
/// The probability is 1 − exp(−λ·dip) ([`dips`]) with the driver's
/// `dip_rate` λ, fitted on their validation trips: how often a route's lights
/// are red is then the model's to say, as it was the trips'. Without one,
/// λ is [`dip_rate`] of the route's own dips, so that their mean is the
/// driver's share on every route. 0 and 1 stay 0 and 1.
pub fn signal_shares(v: &[f64], signals: &[usize], b: &StopBehaviour) -> Vec<f64> {
    let share = b.stop_share;
    if !(share > 0.0 && share < 1.0) || v.is_empty() {
        return vec![share.clamp(0.0, 1.0); signals.len()];
    }
    let dip = dips(v, signals);
    let Some(rate) = b.dip_rate.or_else(|| dip_rate(&dip, share)) else { return vec![share; signals.len()] };
    dip.iter().map(|d| 1.0 - (-rate * d).exp()).collect()
}

/// Stop at each signal of `signals` whose draw falls below the driver's
/// share ([`apply_shares`] at the driver's share at every signal).
pub fn apply(v: &mut [f64], signals: &[usize], b: &StopBehaviour, seed: u64) -> (Vec<f64>, usize) {
    apply_shares(v, signals, &vec![b.stop_share; signals.len()], b, seed)
}

/// Stop at each signal of `signals` whose draw falls below its own
/// probability of a stop (`shares`, one per signal, [`signal_shares`]; the
/// driver's share where it has none): the speed is capped by the braking
/// [`Envelope`] before the signal (√(2·decel·d) without an easing speed)
/// and √(2·accel·d) after it (0 at the signal; each stop's rates drawn
/// about the driver's, [`rate_factor`]), and the driver's dwell is added
/// as standing time at that metre. Returns the standing time per metre (s)
/// and how many signals were stopped at. Signals within the first or last
/// few metres are left as they are.
///
/// Where an envelope meets the profile, the two join over the driver's
/// braking onset or pulling-away taper τ ([`StopBehaviour::brake_onset_s`],
/// [`super::ramps`]) instead of at a corner: the cap is a smooth minimum
/// ([`smooth_min`]) of width h = a·τ/2 (a: the braking or pulling away),
/// under which the acceleration turns from a cruising profile's to the
/// envelope's at a constant jerk over about τ. The width is the driver's,
/// not the profile's: read off the profile's acceleration where it meets
/// the envelope (ΔA·τ/2, a join of τ whatever the profile does), it
/// followed the profile's ripple, and calm's Wh/km moved by +2.1 % from
/// `cutoff_per_m` 0.05 to 0.1 (+1.2 % at a·τ/2).
pub fn apply_shares(v: &mut [f64], signals: &[usize], shares: &[f64], b: &StopBehaviour, seed: u64) -> (Vec<f64>, usize) {
    let n = v.len();
    let mut standing = vec![0.0; n];
    let mut stopped = 0;
    for (k, &at) in signals.iter().enumerate() {
        if at == 0 || at + 1 >= n || draw(seed, k as u64) >= shares.get(k).copied().unwrap_or(b.stop_share) {
            continue;
        }
        stopped += 1;
        let (fb, fp) = rate_factor(b, seed, k);
        let (env, accel) = (Envelope::of(b, fb), b.accel_mps2 * fp);
        let hb = env.peak_mps2 * b.brake_onset_s.unwrap_or(0.0) / 2.0;
        let hp = accel * b.pull_taper_s.unwrap_or(0.0) / 2.0;
        let brake = |m: usize| env.speed((at - m) as f64);
        let pull = |m: usize| (2.0 * accel * (m - at) as f64).sqrt();
        v[at] = 0.0;
        // Never wider than the envelope itself: beside the stop (the
        // envelope's speed at 1 m against a width of up to a·τ/2, 3.9 m/s
        // for a calm driver's pulling away) there is no corner to round,
        // and a full width took up to h/4 off small speeds there, to 0 at a
        // metre the floored time base then crosses in 10 s.
        for m in (0..at).rev() {
            let cap = brake(m);
            if v[m] <= cap - hb {
                break;
            }
            v[m] = smooth_min(v[m], cap, hb.min(cap));
        }
        for m in at + 1..n {
            let cap = pull(m);
            if v[m] <= cap - hp {
                break;
            }
            v[m] = smooth_min(v[m], cap, hp.min(cap));
        }
        standing[at] += b.dwell_s;
    }
    (standing, stopped)
}

/// The smaller of two speeds, rounded over a width `h` (m/s): min(a, c) −
/// (h − |a − c|)²/(4h) where they are closer than h, never above either and
/// never below 0; `h` = 0 is the plain minimum. Its slope turns from one
/// curve's to the other's while their difference crosses ±h, so where two
/// speed curves meet with accelerations ΔA apart it turns over 2h/ΔA s.
pub fn smooth_min(a: f64, c: f64, h: f64) -> f64 {
    if h <= 0.0 {
        return a.min(c);
    }
    let k = (h - (a - c).abs()).max(0.0);
    (a.min(c) - k * k / (4.0 * h)).max(0.0)
}

/// A seed from a tag (the driver stage's `"signals"`, the uncertainty
/// stage's `"uncertainty"`) and a route's grid (its length and first point),
/// so it does not depend on plan order or the driver.
pub fn seed(tag: &str, n: usize, first: (f64, f64)) -> u64 {
    use sha2::Digest;
    let h = sha2::Sha256::digest(format!("{tag}|{n}|{:.7}|{:.7}", first.0, first.1).as_bytes());
    u64::from_le_bytes(h[..8].try_into().unwrap_or([0; 8]))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 300 m at 12 m/s with a signal at metre 150; `stop`: the car brakes at
    /// 2 m/s² into it, waits 30 s and pulls away at 1 m/s².
    fn trip(stop: bool) -> (Vec<f64>, Vec<bool>, Vec<f64>) {
        let n = 300;
        let v: Vec<f64> = (0..n)
            .map(|m| {
                if !stop {
                    12.0
                } else if m <= 150 {
                    (2.0 * 2.0 * (150 - m) as f64).sqrt().min(12.0)
                } else {
                    (2.0 * 1.0 * (m - 150) as f64).sqrt().min(12.0)
                }
            })
            .collect();
        let sig: Vec<bool> = (0..n).map(|m| (150..153).contains(&m)).collect();
        let mut t = vec![0.0; n];
        for m in 1..n {
            t[m] = t[m - 1] + 1.0 / (0.5 * (v[m] + v[m - 1])).max(0.5) + if m == 151 { 30.0 } else { 0.0 };
        }
        (v, sig, t)
    }

    #[test]
    fn behaviour_is_learned_from_stops_and_passes() {
        let trips: Vec<_> = [true, false, false, true, false].iter().map(|&s| trip(s)).collect();
        let rec: Vec<Recorded> = trips.iter().map(|(v, s, t)| Recorded { v_mps: v, traffic_signal: s, time_s: t, driver: "d" }).collect();
        let b = learn(&rec).unwrap();
        assert_eq!(b.signals, 5);
        assert!((b.stop_share - 0.4).abs() < 1e-12);
        assert!((b.decel_mps2 - 2.0).abs() < 0.05, "{b:?}");
        assert!((b.accel_mps2 - 1.0).abs() < 0.05, "{b:?}");
        assert!((b.dwell_s - 30.0).abs() < 0.5, "{b:?}");
        assert!(learn(&[]).is_none());
    }

    /// Trips braking and pulling away at rates spread about each driver's
    /// median by a normal of ln(rate) with σ 0.2 (braking) and 0.3 (pulling
    /// away): the spread learned is σ, from the 5–95 % range about each
    /// driver's own median, so a second driver braking 1.6× as hard adds
    /// nothing to it (pooled, ln 1.6 apart, it would be far wider) and a few
    /// outlying stops hardly move it; too few stops give none.
    #[test]
    fn the_rates_spread_is_learned_from_stop_to_stop() {
        let stop = |b: f64, a: f64| {
            let n = 300;
            let v: Vec<f64> =
                (0..n)
                    .map(|m| {
                        if m <= 150 {
                            (2.0 * b * (150 - m) as f64).sqrt().min(20.0)
                        } else {
                            (2.0 * a * (m - 150) as f64).sqrt().min(20.0)
                        }
                    })
                    .collect();
            let sig: Vec<bool> = (0..n).map(|m| (150..153).contains(&m)).collect();
            let t: Vec<f64> = (0..n)
                .scan(0.0, |t, m| {
                    *t += if m == 0 { 0.0 } else { 1.0 / (0.5 * (v[m] + v[m - 1])).max(0.5) };
                    Some(*t)
                })
                .collect();
            (v, sig, t)
        };
        let z = |k: u64, j: u64| normal(draw(11, 2 * k + j), draw(12, 2 * k + j));
        let mut trips = Vec::new();
        for (who, scale) in [("one", 1.0), ("two", 1.6)] {
            for k in 0..300u64 {
                trips.push((who, stop(1.5 * scale * (0.2 * z(k, 0)).exp(), 1.0 * scale * (0.3 * z(k, 1)).exp())));
            }
        }
        // Five outlying stops of the first driver, braking at 5× and 0.2×.
        for k in 0..5 {
            trips.push(("one", stop(if k % 2 == 0 { 7.5 } else { 0.3 }, 1.0)));
        }
        let rec: Vec<Recorded> =
            trips.iter().map(|(d, (v, s, t))| Recorded { v_mps: v, traffic_signal: s, time_s: t, driver: d }).collect();
        let b = learn(&rec).unwrap();
        assert!((b.decel_log_sd.unwrap() - 0.2).abs() < 0.03, "{b:?}");
        assert!((b.accel_log_sd.unwrap() - 0.3).abs() < 0.04, "{b:?}");
        // The same stops as one driver's: the two drivers' difference counts.
        let one: Vec<Recorded> =
            trips.iter().map(|(_, (v, s, t))| Recorded { v_mps: v, traffic_signal: s, time_s: t, driver: "all" }).collect();
        assert!(learn(&one).unwrap().decel_log_sd.unwrap() > 0.25, "{:?}", learn(&one));
        // One rate for every stop: no spread; nine stops: too few to say.
        let same: Vec<_> = (0..12).map(|_| trip(true)).collect();
        let rec1: Vec<Recorded> = same.iter().map(|(v, s, t)| Recorded { v_mps: v, traffic_signal: s, time_s: t, driver: "d" }).collect();
        assert!(learn(&rec1).unwrap().decel_log_sd.unwrap() < 0.01);
        assert_eq!(learn(&rec1[..SPREAD_MIN_STOPS - 1]).unwrap().decel_log_sd, None);
    }

    /// The easing envelope: continuous in speed and deceleration at d_e,
    /// at its peak above it, its deceleration falling to 0 at the stop;
    /// without an easing speed, √(2·a·d). Trips braking by one are
    /// learned back, and a drawn stop follows it.
    #[test]
    fn braking_eases_off_into_the_stop() {
        let e = Envelope { peak_mps2: 1.4, ease_mps: 4.0 };
        let de = 0.75 * 16.0 / 1.4;
        let decel = |d: f64| (e.speed(d + 1e-4).powi(2) - e.speed(d - 1e-4).powi(2)) / 4e-4;
        assert!((e.speed(de - 1e-9) - e.speed(de + 1e-9)).abs() < 1e-6 && (e.speed(de) - 4.0).abs() < 1e-9);
        assert!((decel(de - 1e-3) - decel(de + 1e-3)).abs() < 0.01, "{} {}", decel(de - 1e-3), decel(de + 1e-3));
        assert!((decel(20.0) - 1.4).abs() < 1e-6 && decel(0.5) < 0.4 * 1.4 && e.speed(0.0) == 0.0);
        assert_eq!(Envelope { ease_mps: 0.0, ..e }.speed(8.0), (2.0f64 * 1.4 * 8.0).sqrt());
        // Twelve stops braked by it, from 12 m/s.
        let trips: Vec<_> = (0..12)
            .map(|_| {
                let n = 300;
                let v: Vec<f64> = (0..n)
                    .map(|m| if m <= 150 { e.speed((150 - m) as f64).min(12.0) } else { (2.0 * (m - 150) as f64).sqrt().min(12.0) })
                    .collect();
                let sig: Vec<bool> = (0..n).map(|m| (150..153).contains(&m)).collect();
                (v, sig, (0..n).map(|m| m as f64).collect::<Vec<f64>>())
            })
            .collect();
        let rec: Vec<Recorded> = trips.iter().map(|(v, s, t)| Recorded { v_mps: v, traffic_signal: s, time_s: t, driver: "d" }).collect();
        let b = learn(&rec).unwrap();
        assert!((b.brake_peak_mps2.unwrap() - 1.4).abs() < 0.01 && (b.brake_ease_mps.unwrap() - 4.0).abs() < 0.11, "{b:?}");
        assert!(b.decel_mps2 < 1.35, "the 5–30 m rate is below the peak: {b:?}");
        assert_eq!(Envelope::of(&b, 1.0), Envelope { peak_mps2: b.brake_peak_mps2.unwrap(), ease_mps: b.brake_ease_mps.unwrap() });
        // Drawn with it, the stop follows the envelope.
        let mut v = vec![12.0; 300];
        apply(
            &mut v,
            &[150],
            &StopBehaviour { brake_peak_mps2: Some(1.4), brake_ease_mps: Some(4.0), ..StopBehaviour::new(10, 1.0, 1.1, 1.0, 0.0) },
            3,
        );
        assert!((v[147] - e.speed(3.0)).abs() < 1e-12 && (v[140] - e.speed(10.0)).abs() < 1e-12);
        // With a spread and an onset too: the stop's own peak, the driver's
        // × its braking factor, near the line; an easing speed without a
        // peak eases nothing.
        let all = StopBehaviour {
            brake_peak_mps2: Some(1.4),
            brake_ease_mps: Some(4.0),
            decel_log_sd: Some(0.3),
            brake_onset_s: Some(2.0),
            ..StopBehaviour::new(10, 1.0, 1.1, 1.0, 0.0)
        };
        for seed in [3u64, 4, 5] {
            let mut w = vec![12.0; 300];
            apply(&mut w, &[150], &all, seed);
            let own = Envelope { peak_mps2: 1.4 * rate_factor(&all, seed, 0).0, ease_mps: 4.0 };
            assert!((w[147] - own.speed(3.0)).abs() < 1e-12, "seed {seed}: {} against {}", w[147], own.speed(3.0));
        }
        let no_peak = StopBehaviour { brake_ease_mps: Some(4.0), ..StopBehaviour::new(10, 1.0, 1.1, 1.0, 0.0) };
        assert_eq!(Envelope::of(&no_peak, 1.0), Envelope { peak_mps2: 1.1, ease_mps: 0.0 });
        assert!(b.check().is_empty());
        assert_eq!(StopBehaviour { brake_ease_mps: Some(9.0), brake_peak_mps2: Some(0.0), ..b.clone() }.check().len(), 2);
        // Braking at one rate to 0: that rate, no easing.
        let plain: Vec<_> = (0..12).map(|_| trip(true)).collect();
        let rec1: Vec<Recorded> = plain.iter().map(|(v, s, t)| Recorded { v_mps: v, traffic_signal: s, time_s: t, driver: "d" }).collect();
        let p = learn(&rec1).unwrap();
        assert!((p.brake_peak_mps2.unwrap() - 2.0).abs() < 0.01 && p.brake_ease_mps.unwrap() < 0.11, "{p:?}");
        assert_eq!(learn(&rec1[..SPREAD_MIN_STOPS - 1]).unwrap().brake_peak_mps2, None);
    }

    /// Drawn with a spread, a stop's braking and pulling away are the
    /// driver's times exp(σ·z): over many seeds ln(rate) has the spread,
    /// its median is the driver's rate, and none is beyond ±2.5 σ; the same
    /// seed brakes the same; without a spread every stop is at the rate.
    #[test]
    fn each_drawn_stop_brakes_at_its_own_rate() {
        let b = StopBehaviour { decel_log_sd: Some(0.2), accel_log_sd: Some(0.3), ..StopBehaviour::new(10, 1.0, 2.0, 1.0, 0.0) };
        let (mut lb, mut la) = (Vec::new(), Vec::new());
        for seed in 0..3000u64 {
            let mut v = vec![12.0; 300];
            apply(&mut v, &[150], &b, seed);
            // The envelopes' rates back from the speed 8 m either side.
            lb.push((v[142].powi(2) / 16.0 / 2.0).ln());
            la.push((v[158].powi(2) / 16.0 / 1.0).ln());
            assert_eq!(rate_factor(&b, seed, 0), rate_factor(&b, seed, 0));
        }
        for (l, sd) in [(&mut lb, 0.2), (&mut la, 0.3)] {
            let m = l.iter().sum::<f64>() / l.len() as f64;
            let s = (l.iter().map(|x| (x - m).powi(2)).sum::<f64>() / l.len() as f64).sqrt();
            assert!(m.abs() < 0.02 && (s - sd).abs() < 0.02, "mean {m}, sd {s} against {sd}");
            assert!(l.iter().all(|x| x.abs() <= 2.5 * sd + 1e-9));
        }
        assert_ne!(rate_factor(&b, 1, 0), rate_factor(&b, 1, 1), "each signal its own");
        let r = {
            let (x, y): (Vec<f64>, Vec<f64>) = (0..3000u64).map(|k| rate_factor(&b, k, 0)).map(|(p, q)| (p.ln(), q.ln())).unzip();
            let (mx, my) = (x.iter().sum::<f64>() / 3000.0, y.iter().sum::<f64>() / 3000.0);
            let c: f64 = x.iter().zip(&y).map(|(a, b)| (a - mx) * (b - my)).sum();
            c / (x.iter().map(|a| (a - mx).powi(2)).sum::<f64>() * y.iter().map(|b| (b - my).powi(2)).sum::<f64>()).sqrt()
        };
        assert!(r.abs() < 0.06, "braking and pulling away drawn apart: r = {r}");
        assert_eq!(rate_factor(&StopBehaviour::new(10, 1.0, 2.0, 1.0, 0.0), 1, 0), (1.0, 1.0));
        assert!(b.check().is_empty());
        let e = StopBehaviour { decel_log_sd: Some(-0.1), accel_log_sd: Some(2.0), ..b.clone() }.check();
        assert!(e.len() == 2 && e[0].contains("decel_log_sd") && e[1].contains("accel_log_sd"), "{e:?}");
        assert!(b.spreads().contains("×0.72–1.39") && b.spreads().contains("×0.61–1.64"), "{}", b.spreads());
    }

    #[test]
    fn a_drawn_stop_brakes_to_zero_waits_and_pulls_away() {
        let b = StopBehaviour::new(10, 1.0, 2.0, 1.0, 25.0);
        let mut v = vec![12.0; 300];
        let (standing, n) = apply(&mut v, &[150], &b, 7);
        assert_eq!(n, 1);
        assert_eq!(v[150], 0.0);
        assert!((v[142] - (2.0f64 * 2.0 * 8.0).sqrt()).abs() < 1e-12);
        assert!((v[158] - (2.0f64 * 1.0 * 8.0).sqrt()).abs() < 1e-12);
        assert_eq!((v[100], v[250]), (12.0, 12.0), "beyond the envelopes the profile is kept");
        assert_eq!(standing[150], 25.0);
        assert_eq!(standing.iter().sum::<f64>(), 25.0);
        // Never: the profile is untouched.
        let never = StopBehaviour { stop_share: 0.0, ..b.clone() };
        let mut w = vec![12.0; 300];
        assert_eq!(apply(&mut w, &[150], &never, 7).1, 0);
        assert!(w.iter().all(|&x| x == 12.0));
    }

    /// With an onset and a taper the envelopes join the profile at a bounded jerk
    /// (about the braking or pulling away over τ), never above the corner
    /// profile, which still holds away from the joins; without one, the
    /// acceleration turns in a metre.
    #[test]
    fn an_onset_rounds_the_envelopes_corners() {
        let corner = StopBehaviour::new(10, 1.0, 2.0, 1.0, 25.0);
        let rounded = StopBehaviour { brake_onset_s: Some(2.0), pull_taper_s: Some(2.0), ..corner.clone() };
        let drive = |b: &StopBehaviour| {
            let mut v = vec![12.0; 300];
            assert_eq!(apply(&mut v, &[150], b, 7).1, 1);
            v
        };
        // Peak |jerk| per metre over `range` in the floored time base.
        let peak_jerk = |v: &[f64], range: std::ops::Range<usize>| {
            let a: Vec<f64> =
                (0..v.len()).map(|i| if i == 0 || i + 1 == v.len() { 0.0 } else { v[i] * (v[i + 1] - v[i - 1]) / 2.0 }).collect();
            let (_, t) = crate::driver::batch::accel_and_time(&(0..v.len()).map(|m| m as f64).collect::<Vec<_>>(), v, 0.1);
            range.map(|i| ((a[i + 1] - a[i - 1]) / (t[i + 1] - t[i - 1])).abs()).fold(0.0, f64::max)
        };
        let (vc, vr) = (drive(&corner), drive(&rounded));
        assert_eq!(vr[150], 0.0);
        assert!(vr.iter().zip(&vc).all(|(r, c)| r <= c), "never above the corner profile");
        assert_eq!(
            (vr[142], vr[158], vr[100], vr[250]),
            (vc[142], vc[158], 12.0, 12.0),
            "the envelopes and the profile away from the joins"
        );
        assert!(vr[110] < 12.0 && vr[116] < vc[116], "braking starts before the corner, gently");
        let (braking, pulling) = (peak_jerk(&vr, 100..140), peak_jerk(&vr, 160..250));
        assert!(braking < 1.25 * 2.0 / 2.0 && pulling < 1.25 * 1.0 / 2.0, "{braking}, {pulling} m/s³");
        assert!(peak_jerk(&vc, 100..140) > 5.0 * braking && peak_jerk(&vc, 160..250) > 5.0 * pulling);
        // A profile already slow at the signal (a model that reads the
        // stop): beside it the join is no wider than the envelope, so no
        // metre but the stop's is brought to a standstill, and none loses
        // more than a quarter of its speed.
        let slow: Vec<f64> = (0..300).map(|m| (0.8 + 0.1 * (m as f64 - 150.0).abs()).min(12.0)).collect();
        let wide = StopBehaviour { pull_taper_s: Some(9.0), brake_onset_s: Some(3.0), ..rounded.clone() };
        let mut v = slow.clone();
        apply(&mut v, &[150], &wide, 7);
        let mut hard = slow.clone();
        apply(&mut hard, &[150], &corner, 7);
        assert!(v.iter().enumerate().all(|(m, &x)| m == 150 || x > 0.0), "{:?}", &v[140..160]);
        assert!(v.iter().zip(&hard).all(|(&x, &c)| x <= c && x >= 0.75 * c), "{:?} against {:?}", &v[140..160], &hard[140..160]);
        assert_eq!(smooth_min(3.0, 1.0, 0.0), 1.0);
        assert_eq!(smooth_min(3.0, 1.0, 1.0), 1.0, "farther apart than h: the minimum");
        assert!((smooth_min(1.0, 1.0, 1.0) - 0.75).abs() < 1e-12 && smooth_min(0.1, 0.1, 1.0) == 0.0);
    }

    /// A car standing in the queue 30 m before the line stopped for that
    /// signal, and its standing there is its dwell.
    #[test]
    fn a_stop_in_the_queue_counts() {
        let n = 300;
        let v: Vec<f64> = (0..n)
            .map(|m| if m <= 120 { (4.0 * (120 - m) as f64).sqrt().min(12.0) } else { (2.0 * (m - 120) as f64).sqrt().min(12.0) })
            .collect();
        let sig: Vec<bool> = (0..n).map(|m| (150..153).contains(&m)).collect();
        let mut t = vec![0.0; n];
        for m in 1..n {
            t[m] = t[m - 1] + 1.0 / (0.5 * (v[m] + v[m - 1])).max(0.5) + if m == 121 { 20.0 } else { 0.0 };
        }
        assert_eq!(stopped_in_trace(&v, &[150]), vec![150]);
        let b = learn(&[Recorded { v_mps: &v, traffic_signal: &sig, time_s: &t, driver: "d" }]).unwrap();
        assert_eq!(b.stop_share, 1.0);
        assert!((b.dwell_s - 20.0).abs() < 0.5, "{b:?}");
        // Not before the previous signal: that queue is the previous one's.
        assert_eq!(stopped_in_trace(&v, &[110, 150]), vec![110]);
    }

    /// Eight signals say little; fifteen hundred say nearly all.
    /// The driver's share spread over a route's signals by the model's own
    /// slowdown: the mean stays the share, a signal the model brakes hard
    /// for gets more than one it rolls through, a flat profile keeps the
    /// share everywhere, and 0 and 1 stay 0 and 1.
    #[test]
    fn signals_the_model_slows_for_are_stopped_at_more() {
        // 1 km at 14 m/s; the model slows to 2 m/s at 300, to 10 at 600, not at 900.
        let mut v = vec![14.0f64; 1000];
        for (at, low) in [(300usize, 2.0f64), (600, 10.0)] {
            for (i, x) in v.iter_mut().enumerate() {
                let d = (i as f64 - at as f64).abs();
                *x = x.min(low + d * 0.3);
            }
        }
        let signals = [300, 600, 900];
        let b = StopBehaviour::new(0, 0.35, 1.5, 1.2, 20.0);
        let at = |share: f64| StopBehaviour { stop_share: share, ..b.clone() };
        let p = signal_shares(&v, &signals, &b);
        assert!((p.iter().sum::<f64>() / 3.0 - 0.35).abs() < 1e-9, "{p:?}");
        assert!(p[0] > p[1] && p[1] > p[2] && p[2] > 0.0, "{p:?}");
        assert!(signal_shares(&[14.0; 1000], &signals, &b).iter().all(|x| (x - 0.35).abs() < 1e-9));
        assert_eq!(signal_shares(&v, &signals, &at(0.0)), vec![0.0; 3]);
        assert_eq!(signal_shares(&v, &signals, &at(1.0)), vec![1.0; 3]);
        // Drawn with them, over many seeds the deep dip is stopped at most.
        let mut count = [0usize; 3];
        for seed in 0..4000u64 {
            let mut x = v.clone();
            apply_shares(&mut x, &signals, &p, &b, seed);
            for (k, &at) in signals.iter().enumerate() {
                count[k] += (x[at] == 0.0) as usize;
            }
        }
        for k in 0..3 {
            assert!((count[k] as f64 / 4000.0 - p[k]).abs() < 0.03, "{count:?} vs {p:?}");
        }
    }

    /// With the driver's rate fitted on their trips, a route's share is the
    /// model's to say: the trips' dips give back the driver's share, a route
    /// the model rolls through gets fewer stops, one it dips deep at more.
    #[test]
    fn a_fitted_rate_carries_the_share_from_route_to_route() {
        let trips: Vec<f64> = (0..200).map(|k| 0.05 + 0.9 * (k as f64 / 199.0)).collect();
        let rate = dip_rate(&trips, 0.35).unwrap();
        let mean = trips.iter().map(|d| 1.0 - (-rate * d).exp()).sum::<f64>() / trips.len() as f64;
        assert!((mean - 0.35).abs() < 1e-9, "{mean}");
        assert_eq!((dip_rate(&trips, 0.0), dip_rate(&trips, 1.0), dip_rate(&[], 0.35)), (None, None, None));
        // A route of one shallow (rolled through) and one deep dip.
        let mut v = vec![14.0f64; 1000];
        for (at, low) in [(300usize, 12.0f64), (700, 1.0)] {
            for (i, x) in v.iter_mut().enumerate() {
                *x = x.min(low + (i as f64 - at as f64).abs() * 0.3);
            }
        }
        let b = StopBehaviour {
            signals: 200,
            stop_share: 0.35,
            decel_mps2: 1.5,
            accel_mps2: 1.2,
            dwell_s: 20.0,
            dip_rate: Some(rate),
            brake_onset_s: None,
            pull_taper_s: None,
            decel_log_sd: None,
            accel_log_sd: None,
            brake_peak_mps2: None,
            brake_ease_mps: None,
        };
        let d = dips(&v, &[300, 700]);
        let p = signal_shares(&v, &[300], &b);
        assert!((p[0] - (1.0 - (-rate * d[0]).exp())).abs() < 1e-12 && p[0] < 0.35 * 0.5, "{p:?} {d:?}");
        let q = signal_shares(&v, &[700], &b);
        assert!(q[0] > 0.35, "{q:?} {d:?}");
        // Without the rate each of these routes gets the share.
        let free = StopBehaviour { dip_rate: None, ..b.clone() };
        assert!((signal_shares(&v, &[300], &free)[0] - 0.35).abs() < 1e-9);
        assert!(b.check().is_empty());
        assert!(!StopBehaviour { dip_rate: Some(f64::NAN), ..b.clone() }.check().is_empty());
    }

    #[test]
    fn few_signals_lean_on_the_prior() {
        let prior = StopBehaviour { brake_onset_s: Some(2.4), pull_taper_s: Some(6.0), ..StopBehaviour::new(4600, 0.34, 1.5, 1.2, 24.0) };
        let few = StopBehaviour { brake_onset_s: Some(3.2), pull_taper_s: Some(4.0), ..StopBehaviour::new(8, 5.0 / 8.0, 1.6, 2.0, 31.0) };
        let b = with_prior(Some(few.clone()), Some(&prior)).unwrap();
        assert!((b.stop_share - (5.0 + 40.0 * 0.34) / 48.0).abs() < 1e-12, "{b:?}");
        assert!(b.dwell_s > 24.0 && b.dwell_s < 31.0 && b.signals == 8, "{b:?}");
        let many = StopBehaviour { signals: 1500, stop_share: 0.30, ..few.clone() };
        let m = with_prior(Some(many), Some(&prior)).unwrap();
        assert!((m.stop_share - 0.30).abs() < 0.002, "{m:?}");
        assert_eq!(with_prior(Some(few.clone()), None), Some(few.clone()));
        // A peak, easing or spread only the prior has is the prior's; both, a weighted mean.
        let spread = StopBehaviour {
            decel_log_sd: Some(0.3),
            accel_log_sd: Some(0.4),
            brake_peak_mps2: Some(2.0),
            brake_ease_mps: Some(4.0),
            ..prior.clone()
        };
        let inherited = with_prior(Some(few.clone()), Some(&spread)).unwrap();
        assert_eq!((inherited.decel_log_sd, inherited.accel_log_sd, inherited.brake_ease_mps), (Some(0.3), Some(0.4), Some(4.0)));
        // Too few stops for a peak: the driver's braking × the prior's peak ratio (2.0 / 1.5).
        let peak = (5.0 * 1.6 * 2.0 / 1.5 + PRIOR_RATE_STOPS * 2.0) / (5.0 + PRIOR_RATE_STOPS);
        assert!((inherited.brake_peak_mps2.unwrap() - peak).abs() < 1e-9, "{inherited:?}");
        // Five stops tell the braking and pulling away (the prior a quarter
        // of a stop), not the standing: that keeps k·p₀ = 13.6 stops of the prior.
        let own = |x: f64, x0: f64| (5.0 * x + PRIOR_RATE_STOPS * x0) / (5.0 + PRIOR_RATE_STOPS);
        assert!((b.decel_mps2 - own(1.6, 1.5)).abs() < 1e-12 && (b.accel_mps2 - own(2.0, 1.2)).abs() < 1e-12, "{b:?}");
        let slow = |x: f64, x0: f64| (5.0 * x + 13.6 * x0) / 18.6;
        assert!((b.dwell_s - slow(31.0, 24.0)).abs() < 1e-9, "{b:?}");
        assert!(
            (b.brake_onset_s.unwrap() - slow(3.2, 2.4)).abs() < 1e-9 && (b.pull_taper_s.unwrap() - slow(4.0, 6.0)).abs() < 1e-9,
            "{b:?}"
        );
        // No stop of their own: every rate is the prior's.
        let passed = with_prior(Some(StopBehaviour::new(6, 0.0, 2.5, 2.2, 0.0)), Some(&spread)).unwrap();
        assert_eq!((passed.decel_mps2, passed.accel_mps2, passed.brake_peak_mps2), (1.5, 1.2, Some(2.0)));
        let own_peak =
            with_prior(Some(StopBehaviour { brake_peak_mps2: Some(3.0), brake_ease_mps: Some(2.0), ..few.clone() }), Some(&spread))
                .unwrap();
        assert!(own_peak.brake_peak_mps2.unwrap() > 2.0 && own_peak.brake_peak_mps2.unwrap() < 3.0, "{own_peak:?}");
        assert!(own_peak.brake_ease_mps.unwrap() > 2.0 && own_peak.brake_ease_mps.unwrap() < 4.0, "{own_peak:?}");
        let both = with_prior(Some(StopBehaviour { decel_log_sd: Some(0.1), ..few.clone() }), Some(&spread)).unwrap();
        assert!(both.decel_log_sd.unwrap() > 0.1 && both.decel_log_sd.unwrap() < 0.3, "{both:?}");
        let none = with_prior(None, Some(&prior)).unwrap();
        assert_eq!((none.signals, none.stop_share, none.dwell_s), (0, 0.34, 24.0));
        assert!(with_prior(None, None).is_none());
    }

    #[test]
    fn draws_are_seeded_and_stop_at_the_share() {
        let b = StopBehaviour::new(10, 0.38, 2.0, 1.0, 0.0);
        let signals: Vec<usize> = (1..2000).map(|k| k * 50).collect();
        let mut v = vec![10.0; 100_001];
        let (_, n) = apply(&mut v, &signals, &b, 42);
        let share = n as f64 / signals.len() as f64;
        assert!((share - 0.38).abs() < 0.03, "{share}");
        let mut w = vec![10.0; 100_001];
        assert_eq!(apply(&mut w, &signals, &b, 42).1, n, "same seed, same stops");
        assert_eq!(v, w);
        assert_ne!(apply(&mut vec![10.0; 100_001], &signals, &b, 43).1, 0);
        assert!((0..1000).all(|k| (0.0..1.0).contains(&draw(9, k))));
    }

    /// The `signal_stop` input marks the signals the draws stop at (those
    /// where `apply` brakes to 0), or those the trace stopped at.
    #[test]
    fn the_stop_input_marks_the_drawn_or_recorded_stops() {
        let b = StopBehaviour::new(10, 0.4, 2.0, 1.0, 0.0);
        let mut signals: Vec<usize> = (1..60).map(|k| k * 100).collect();
        signals.extend([0, 6_099]); // never stopped at: the route's ends
        let drawn = drawn_stops(&signals, 6_100, &b, 5);
        let mut v = vec![10.0; 6_100];
        apply(&mut v, &signals, &b, 5);
        assert_eq!(drawn, signals.iter().copied().filter(|&at| v[at] == 0.0).collect::<Vec<_>>());
        assert!(!drawn.is_empty() && drawn.len() < signals.len());
        let x = stop_input(6_100, &drawn, 1.0);
        let at = drawn[0];
        assert_eq!((x[at - STOP_RADIUS_M], x[at + STOP_RADIUS_M], x[at - STOP_RADIUS_M - 1]), (1.0, 1.0, 0.0));
        assert_eq!(x.iter().filter(|&&y| y == 1.0).count(), drawn.len() * (2 * STOP_RADIUS_M + 1));
        // From a recorded trace: the stop at 150, not the pass.
        let (stop, _, _) = trip(true);
        let (pass, _, _) = trip(false);
        assert_eq!(stopped_in_trace(&stop, &[150]), vec![150]);
        assert!(stopped_in_trace(&pass, &[150]).is_empty());
    }
}
