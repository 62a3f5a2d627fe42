//! Where a route leaves a driver model's training data, and what the driver
//! stage does there (`beyond_training:`).
//!
//! A model only knows the speeds it was trained on. The shipped models saw
//! central Helsinki, speed limits 10–40 km/h; on a 105 km/h motorway their
//! standardized `speed_limit_kph` input is 15 s.d. above the training mean,
//! the LSTM's gates saturate and the profile is noise (on the Kotka extract:
//! speed MAE 11–16 km/h where the PID has 4–10). The stage therefore marks every
//! metre whose prediction depends on such an input, and by default drives
//! those metres with the (scaled) PID profile instead, crossfaded in and out.
//!
//! Beyond means above the largest value of the input in the model's
//! training trips (`bev_batch.training_max`, learned by `train`) by more
//! than [`RANGE_MARGIN`]; for a model without that range, or with the
//! stage's `domain_z` set, more than z s.d. above the training mean. The
//! range is the stricter test where it matters: the Helsinki trips saw limits
//! up to 40 km/h, 1.4 s.d. above their mean, so a 50 km/h road is outside
//! what the models saw but only 3.4 s.d. above it; at 4 s.d. the models
//! drove such roads (Kotka's 45–50 km/h trips) 7–16 % short in energy.
//!
//! Only the inputs that set the profile's speed scale are checked
//! ([`SPEED_SCALE_FEATURES`]), and only upwards: a low limit or a standstill
//! is in every training set, and the heavy-tailed features (curvature,
//! heading change, grade) have metres beyond 4 s.d. in the training data
//! itself, so a threshold in s.d. would flag what the model did see.
//!
//! The PID profile alone would drive every driver alike there. What does
//! carry over from one road to a faster one is how far above or below the
//! reference speed a driver cruises ([`learn_cruise_ratio`], stored in the
//! model as `bev_batch.cruise_ratio`): beyond the training data the stage
//! drives the PID profile scaled by it.

use super::contract::Contract;
use super::windows::RouteInputs;

/// The road features that set the speed scale of a profile.
pub const SPEED_SCALE_FEATURES: [&str; 4] = ["speed_limit_kph", "edge_speed_kph", "v_ref_mps", "v_track_mps"];

/// How far above the training range an input may go before it counts as
/// beyond it (a fraction of the largest training value).
pub const RANGE_MARGIN: f64 = 0.05;

/// The threshold in training s.d. above the mean, for a model without a
/// stored training range.
pub const DEFAULT_Z: f64 = 4.0;

/// Metres over which the PID profile is crossfaded in before, and out after,
/// a stretch beyond the training data.
pub const RAMP_M: usize = 50;

/// What a route's speed-scale inputs did beyond the training data.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Beyond {
    /// Per metre: its prediction depends on an input more than `z` s.d.
    /// above the model's training mean (the window reach included).
    pub metres: Vec<bool>,
    /// The feature furthest beyond the training, for the warning.
    pub worst: Option<Excess>,
}

/// A feature's largest value on a route against the model's training mean
/// and s.d. of it, and its training range when the model has one.
#[derive(Clone, Debug, PartialEq)]
pub struct Excess {
    pub feature: String,
    pub max: f64,
    pub mean: f64,
    pub sd: f64,
    pub trained_max: Option<f64>,
}

impl Excess {
    /// Training s.d. above the training mean (features differ in units).
    pub fn sd_above(&self) -> f64 {
        (self.max - self.mean) / self.sd
    }

    /// What the model was trained on, for the warning.
    pub fn trained(&self) -> String {
        match self.trained_max {
            Some(m) => format!("trained up to {m:.1}"),
            None => format!("trained on {:.1} ± {:.1}", self.mean, self.sd),
        }
    }
}

impl Beyond {
    pub fn share(&self) -> f64 {
        if self.metres.is_empty() {
            return 0.0;
        }
        self.metres.iter().filter(|&&b| b).count() as f64 / self.metres.len() as f64
    }
}

/// Which metres of `inp` are beyond `c`'s training data: above its training
/// range by more than [`RANGE_MARGIN`], or, with `z` given (or without a
/// stored range), more than `z` ([`DEFAULT_Z`]) s.d. above the training mean.
///
/// A window starting at metre i reads inputs i − s_P … i + s_F and keeps its
/// predictions for i + 1 … i + `kept_m` (stride, 2 × stride or s_F by the
/// seams, `Seams::kept_m`): an input at metre k reaches the predictions of
/// k − s_F … k + s_P + `kept_m`, and all of them are marked.
pub fn beyond_training(inp: &RouteInputs, c: &Contract, z: Option<f64>, kept_m: usize) -> Beyond {
    let n = inp.len();
    let mut out = vec![false; n];
    let mut worst: Option<Excess> = None;
    for (j, name) in c.road_features.iter().enumerate() {
        let Some(scale) = c.road_scales()[j].filter(|_| SPEED_SCALE_FEATURES.contains(&name.as_str())) else { continue };
        let trained_max = if z.is_none() { c.training_max.get(name).copied() } else { None };
        let limit = match trained_max {
            Some(m) => m + RANGE_MARGIN * m.abs(),
            None => scale.mean + z.unwrap_or(DEFAULT_Z) * scale.std,
        };
        let col = &inp.road[j];
        if col.iter().any(|&x| x > limit) {
            out.iter_mut().zip(col).for_each(|(o, &x)| *o |= x > limit);
            let max = col.iter().copied().fold(f64::MIN, f64::max);
            let e = Excess { feature: name.clone(), max, mean: scale.mean, sd: scale.std, trained_max };
            if worst.as_ref().is_none_or(|w| e.sd_above() > w.sd_above()) {
                worst = Some(e);
            }
        }
    }
    Beyond { metres: dilate(&out, c.future_m, c.past_m + kept_m), worst }
}

/// `b` with every marked metre's mark spread `back` metres back and `ahead`
/// metres ahead.
fn dilate(b: &[bool], back: usize, ahead: usize) -> Vec<bool> {
    let n = b.len();
    let mut out = vec![false; n];
    for (k, _) in b.iter().enumerate().filter(|(_, &x)| x) {
        let lo = k.saturating_sub(back);
        let hi = (k + ahead).min(n.saturating_sub(1));
        out[lo..=hi].iter_mut().for_each(|o| *o = true);
    }
    out
}

/// Metres kept clear of any curve or stop point (limit type 2 or 3) for a
/// metre to count as cruising: before it (pulling away) and after it (braking).
const CRUISE_CLEAR_BEHIND_M: usize = 100;
const CRUISE_CLEAR_AHEAD_M: usize = 150;

/// A driver's cruise ratio from their recorded trips, each (recorded speed
/// m/s, reference speed `v_ref_mps` m/s, `limit_type`) per metre: the median
/// of speed / reference over the metres of limit type 1 (the speed limit
/// rules) with no other limit type within 100 m behind or 150 m ahead and a
/// reference above 3 m/s. `None` when no metre cruises.
pub fn learn_cruise_ratio(trips: &[(&[f64], &[f64], &[i64])]) -> Option<f64> {
    let mut ratios = Vec::new();
    for &(v, v_ref, limit) in trips {
        let n = v.len().min(v_ref.len()).min(limit.len());
        // Distance since the last, and to the next, metre that is not type 1.
        let mut since = vec![usize::MAX; n];
        let mut last = None;
        for m in 0..n {
            if limit[m] != 1 {
                last = Some(m);
            }
            since[m] = last.map_or(usize::MAX, |l| m - l);
        }
        let mut next = None;
        for m in (0..n).rev() {
            if limit[m] != 1 {
                next = Some(m);
            }
            let until = next.map_or(usize::MAX, |x| x - m);
            if since[m] > CRUISE_CLEAR_BEHIND_M && until > CRUISE_CLEAR_AHEAD_M && v_ref[m] > 3.0 && v[m].is_finite() {
                ratios.push(v[m] / v_ref[m]);
            }
        }
    }
    if ratios.is_empty() {
        return None;
    }
    ratios.sort_by(f64::total_cmp);
    Some(ratios[ratios.len() / 2])
}

/// `v` (m/s on the 1 m grid) capped so that it never speeds up faster than
/// `accel_mps2` nor slows down faster than `decel_mps2` (v² changes by at
/// most 2·a per metre): a forward pass, then a backward one. Only lowers.
pub fn limit_accel(v: &mut [f64], accel_mps2: f64, decel_mps2: f64) {
    for m in 1..v.len() {
        v[m] = v[m].min((v[m - 1] * v[m - 1] + 2.0 * accel_mps2).sqrt());
    }
    for m in (0..v.len().saturating_sub(1)).rev() {
        v[m] = v[m].min((v[m + 1] * v[m + 1] + 2.0 * decel_mps2).sqrt());
    }
}

/// What the PID fallback is held to: its acceleration and braking limits
/// (m/s²; the driver's `bev_batch.hard_accel`, else, for a model from before it,
/// their pulling away and braking at stops) and the time over which its
/// corners turn (the driver's braking onset, s, `bev_batch.stops`; without
/// one the fallback is low-passed per metre, at `cutoff_per_m`). A model
/// with an onset but no `hard_accel` (stopped after the onset was added,
/// before the percentiles) is held to its stops' rates, turned in time.
pub fn fallback_limits(c: &Contract) -> (Option<(f64, f64)>, Option<f64>) {
    let accel = c.hard_accel.map(|h| (h.accel_mps2, h.decel_mps2)).or_else(|| c.stops.as_ref().map(|s| (s.accel_mps2, s.decel_mps2)));
    (accel, c.stops.as_ref().and_then(|s| s.brake_onset_s).filter(|&t| t > 0.0))
}

/// The driver's version of the PID profile, what the marked metres are
/// driven by: `ratio` × `v_pid`; with `accel` (m/s², [`fallback_limits`])
/// no harder than the driver accelerates and brakes; then smoothed so that
/// its corners are as round as the driver's: with `onset_s`, in time, each
/// change of acceleration spread over the driver's braking onset
/// ([`in_time_low_pass`]); without it, through the same zero-phase
/// low-pass (`cutoff_per_m`) as the model's prediction it replaces. Either
/// way within `standstill_radius_m` of a standstill (a stop sign, the
/// destination) the smoothed speed is capped by the limited one, as the
/// model's own profile is (`batch::keep_standstills`): the low-pass alone
/// rolled through the unit test's stop at 0.7 m/s.
///
/// Why limited: the PID's own limits are the same for every driver (3.6
/// m/s² at the 95th percentile on the Helsinki trips, where the calm
/// persona stays under 1.2): scaled but not limited, the fallback drove
/// Kotka's calm trips 4 % over their recorded energy. Why in time: a
/// cutoff per second is the cutoff per metre times the speed, so at
/// motorway speeds (25 m/s: 2.5 Hz at 0.1 /m) it left the limited
/// profile's corners nearly sharp; with limits at the driver's 95th
/// percentile that put Kotka's p95 |jerk| 27–31 % over the true traces',
/// turned over the onset it is 3–11 % under (docs/driver-models.md).
pub fn fallback_target(
    v_pid: &[f64],
    ratio: f64,
    accel: Option<(f64, f64)>,
    onset_s: Option<f64>,
    cutoff_per_m: f64,
    standstill_radius_m: usize,
) -> Vec<f64> {
    let mut target: Vec<f64> = v_pid.iter().map(|x| ratio * x).collect();
    if let Some((a, d)) = accel {
        limit_accel(&mut target, a, d);
        let mut smooth: Vec<f64> = match onset_s.filter(|&t| t > 0.0) {
            Some(tau) => in_time_low_pass(&target, tau),
            None => super::filter::filtfilt(&target, cutoff_per_m),
        }
        .into_iter()
        .map(|x| x.max(0.0))
        .collect();
        // A stop sign stays a stop, as in the model's own profile.
        super::batch::keep_standstills(&target, &mut smooth, standstill_radius_m);
        target = smooth;
    }
    target
}

/// The step of the time series [`in_time_low_pass`] filters, s.
const TIME_STEP_S: f64 = 0.1;

/// The speed a metre's time is floored at in [`in_time_low_pass`], m/s
/// (the driver stage's `v_floor_mps`): a standstill is crossed in 10 s.
const TIME_FLOOR_MPS: f64 = 0.1;

/// `v` (m/s per metre) through a zero-phase first-order low-pass in its own
/// time, sampled every [`TIME_STEP_S`]: a step in acceleration turns from
/// 10 to 90 % of its new value in 0.8·`tau_s` (how `driver::ramps` measures
/// a driver's braking onset; forward–backward, the filter's impulse response
/// is a two-sided exponential of scale T, whose step response rises 10 → 90
/// % in 2·ln 5·T). Each metre takes the filtered speed at its time in `v`
/// (the limited profile's: the filter only rounds its corners, so the two
/// time bases differ by a fraction of the onset). A cutoff above a quarter
/// of the step (an onset under 0.26 s) is held there: beyond it the
/// bilinear pole turns negative and the output rings.
pub fn in_time_low_pass(v: &[f64], tau_s: f64) -> Vec<f64> {
    let n = v.len();
    if n < 2 || tau_s <= 0.0 {
        return v.to_vec();
    }
    let d: Vec<f64> = (0..n).map(|m| m as f64).collect();
    let (_, t) = super::batch::accel_and_time(&d, v, TIME_FLOOR_MPS);
    let xs: Vec<f64> = super::batch::in_time(v, &t, 0, 0.0, t[n - 1], TIME_STEP_S).into_iter().map(|(_, x)| x).collect();
    if xs.len() < 2 {
        return v.to_vec();
    }
    let scale_s = super::ramps::TEN_TO_NINETY * tau_s / (2.0 * 5f64.ln());
    let fc_per_step = TIME_STEP_S / (2.0 * std::f64::consts::PI * scale_s);
    let ys = super::filter::filtfilt(&xs, fc_per_step.min(0.25));
    t.iter()
        .map(|&tm| {
            let x = tm / TIME_STEP_S;
            let i = (x.floor() as usize).min(ys.len() - 2);
            let w = (x - i as f64).clamp(0.0, 1.0);
            ys[i] + w * (ys[i + 1] - ys[i])
        })
        .collect()
}

/// Replace `v` by `target` on the marked metres, with a linear crossfade
/// over [`RAMP_M`] metres on either side of each marked stretch.
pub fn fall_back(v: &mut [f64], target: &[f64], marked: &[bool]) {
    let n = v.len().min(target.len()).min(marked.len());
    // Distance to the nearest marked metre, capped beyond the ramp.
    let far = RAMP_M + 1;
    let mut d = vec![far; n];
    let mut last = None;
    for m in 0..n {
        if marked[m] {
            last = Some(m);
        }
        if let Some(l) = last {
            d[m] = (m - l).min(far);
        }
    }
    last = None;
    for m in (0..n).rev() {
        if marked[m] {
            last = Some(m);
        }
        if let Some(l) = last {
            d[m] = d[m].min((l - m).min(far));
        }
    }
    for m in 0..n {
        let w = 1.0 - (d[m] as f64 / far as f64);
        if w > 0.0 {
            v[m] = (1.0 - w) * v[m] + w * target[m];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::driver::contract::Scale;

    fn contract(features: &[&str]) -> Contract {
        let mut scales = vec![Some(Scale { mean: 8.0, std: 2.0 }), Some(Scale { mean: 0.0, std: 1.0 })];
        scales.extend(features.iter().map(|f| if *f == "traffic_signal" { None } else { Some(Scale { mean: 30.0, std: 5.0 }) }));
        Contract {
            driver_id: "d".into(),
            road_features: features.iter().map(|s| s.to_string()).collect(),
            past_scales: scales,
            speed_scale: Scale { mean: 8.0, std: 2.0 },
            ..Contract::for_tests(5, 10, 2)
        }
    }

    fn inputs(road: Vec<Vec<f64>>) -> RouteInputs {
        let n = road[0].len();
        RouteInputs { v_mps: vec![5.0; n], a_mps2: vec![0.0; n], road }
    }

    #[test]
    fn a_limit_above_the_training_marks_its_reach_and_names_the_feature() {
        let c = contract(&["curvature", "speed_limit_kph"]);
        let mut limit = vec![30.0; 100];
        limit[50] = 60.0; // (60 − 30) / 5 = 6 s.d.
        let curvature = vec![99.0; 100]; // far out, but not a speed-scale feature
        let b = beyond_training(&inputs(vec![curvature, limit]), &c, Some(4.0), 2 * c.stride_m);
        let marked: Vec<usize> = (0..100).filter(|&m| b.metres[m]).collect();
        // Metre 50 reaches predictions 50 − s_F … 50 + s_P + 2 × stride.
        assert_eq!(marked, (40..=59).collect::<Vec<_>>());
        assert_eq!(b.worst, Some(Excess { feature: "speed_limit_kph".into(), max: 60.0, mean: 30.0, sd: 5.0, trained_max: None }));
        assert!((b.share() - 0.20).abs() < 1e-12);
        // At 7 s.d. nothing is beyond; low values never are.
        assert!(beyond_training(&inputs(vec![vec![0.0; 100], vec![0.0; 100]]), &c, Some(4.0), 2 * c.stride_m).metres.iter().all(|&m| !m));
        assert_eq!(beyond_training(&inputs(vec![vec![0.0; 100], vec![60.0; 100]]), &c, Some(7.0), 2 * c.stride_m).share(), 0.0);
    }

    /// With a stored training range, beyond is above it (+ 5 %), however few
    /// s.d. that is; `z` set overrides the range; no range falls back to 4 s.d.
    #[test]
    fn the_training_range_decides_unless_z_is_set() {
        let mut c = contract(&["speed_limit_kph"]);
        c.training_max.insert("speed_limit_kph".into(), 40.0);
        let mut limit = vec![30.0; 100];
        limit[50] = 45.0; // 3 s.d. above the mean, 12.5 % above the range
        limit[70] = 41.0; // within the margin
        let inp = inputs(vec![limit]);
        let b = beyond_training(&inp, &c, None, 2 * c.stride_m);
        assert_eq!((0..100).filter(|&m| b.metres[m]).collect::<Vec<_>>(), (40..=59).collect::<Vec<_>>());
        let w = b.worst.unwrap();
        assert_eq!((w.trained_max, w.trained()), (Some(40.0), "trained up to 40.0".to_string()));
        assert_eq!(beyond_training(&inp, &c, Some(4.0), 2 * c.stride_m).share(), 0.0, "z set: 3 s.d. is within 4");
        c.training_max.clear();
        assert_eq!(beyond_training(&inp, &c, None, 2 * c.stride_m).share(), 0.0, "no range: 4 s.d.");
    }

    #[test]
    fn the_cruise_ratio_is_the_median_over_metres_clear_of_curves_and_stops() {
        let n = 1000;
        // A stop point at metre 500: braking before it, pulling away after it.
        let limit: Vec<i64> = (0..n).map(|m| if m == 500 { 3 } else { 1 }).collect();
        let v_ref = vec![10.0; n];
        let v: Vec<f64> = (0..n).map(|m| if (350..=600).contains(&m) { 2.0 } else { 11.5 }).collect();
        let r = learn_cruise_ratio(&[(&v, &v_ref, &limit)]).unwrap();
        assert!((r - 1.15).abs() < 1e-12, "the slow metres around the stop are not cruising: {r}");
        // Only curves and stops: nothing cruises.
        assert_eq!(learn_cruise_ratio(&[(&v, &v_ref, &vec![2; n])]), None);
    }

    #[test]
    fn the_pid_profile_is_crossfaded_in_over_the_ramp() {
        let n = 400;
        let mut marked = vec![false; n];
        marked[200..250].iter_mut().for_each(|m| *m = true);
        let mut v = vec![10.0; n];
        fall_back(&mut v, &vec![20.0; n], &marked);
        assert_eq!(v[100], 10.0, "beyond the ramp the model's profile stays");
        assert_eq!(v[220], 20.0, "on a marked metre the PID's");
        assert!(v[175] > 10.0 && v[175] < 20.0 && v[190] > v[175], "rising across the ramp: {} {}", v[175], v[190]);
        assert!(v[260] > v[280] && v[280] > 10.0 && v[310] == 10.0);
        // Nothing marked: nothing changes.
        let mut u = vec![10.0; n];
        fall_back(&mut u, &vec![20.0; n], &vec![false; n]);
        let mut w = vec![10.0; n];
        fall_back(&mut w, &fallback_target(&vec![20.0; n], 1.1, None, None, 0.1, 30), &marked);
        assert!((w[220] - 22.0).abs() < 1e-12, "scaled by the driver's cruise ratio: {}", w[220]);
        assert!(u.iter().all(|&x| x == 10.0));
    }

    /// The driver's acceleration and braking cap the PID's: from rest at
    /// metre 0 to 20 m/s and back to rest at the end, v² grows by at most
    /// 2·a per metre and falls by at most 2·d.
    #[test]
    fn the_fallback_accelerates_and_brakes_as_the_driver_does() {
        let n = 600;
        let pid: Vec<f64> = (0..n).map(|m| if m == 0 || m == n - 1 { 0.0 } else { 20.0 }).collect();
        let mut v = pid.clone();
        limit_accel(&mut v, 1.0, 2.0);
        assert!((v[50] - 10.0).abs() < 1e-9, "√(2 · 1 · 50) = 10: {}", v[50]);
        assert_eq!(v[300], 20.0);
        assert!((v[n - 1 - 25] - 10.0).abs() < 1e-9, "√(2 · 2 · 25) = 10: {}", v[n - 26]);
        assert!(v.iter().zip(&pid).all(|(a, b)| a <= b), "only lowers");
        // The target: scaled, limited, then low-passed like a prediction
        // (the cruise in the middle stays, the ramps' corners are rounded).
        let t = fallback_target(&pid, 1.1, Some((1.0, 2.0)), None, 0.1, 30);
        assert!((t[300] - 22.0).abs() < 1e-9, "{}", t[300]);
        assert!((t[50] - 10.0).abs() < 0.2, "on the ramp, near √(2 · 1 · 50): {}", t[50]);
        assert!(t.iter().all(|&x| x >= 0.0));
        let mut limited = pid.iter().map(|x| 1.1 * x).collect::<Vec<_>>();
        limit_accel(&mut limited, 1.0, 2.0);
        // Where the limited ramp meets the cruise (22² / 2 = 242 m) the
        // corner is rounded.
        assert!(t[242] < limited[242], "the corner is rounded: {} vs {}", t[242], limited[242]);
        let mut w = vec![5.0; n];
        fall_back(&mut w, &t, &vec![true; n]);
        assert_eq!(w, t);
    }

    /// Over a braking onset τ, a limited profile's corner turns in time:
    /// its acceleration, sampled in its own time, rises from 10 to 90 % in
    /// 0.8·τ (however fast the car goes, where a cutoff per metre turns it
    /// in a distance), and its jerk stays near a/(0.8·τ) where the corner
    /// was a step; a cruise stays, a stop stays near rest.
    #[test]
    fn an_onset_turns_the_fallback_s_corners_in_time() {
        // 30 m/s down to 10 at 2 m/s² (200 m), then 10 m/s.
        let n = 2000;
        let pid: Vec<f64> = (0..n).map(|m| if m < 1000 { 30.0 } else { 10.0 }).collect();
        let tau = 2.0;
        let t = fallback_target(&pid, 1.0, Some((1.0, 2.0)), Some(tau), 0.1, 30);
        assert_eq!(t, fallback_target(&pid, 1.0, Some((1.0, 2.0)), Some(tau), 0.02, 30), "the cutoff plays no part");
        assert!((t[300] - 30.0).abs() < 1e-6 && (t[1600] - 10.0).abs() < 1e-6, "{} {}", t[300], t[1600]);
        let d: Vec<f64> = (0..n).map(|m| m as f64).collect();
        // In time, every `dt` (a log's rate: finer, the metre grid's kinks
        // show as jerk).
        let accel = |v: &[f64], dt: f64| {
            let (_, time) = super::super::batch::accel_and_time(&d, v, 0.1);
            let xs: Vec<f64> = super::super::batch::in_time(v, &time, 0, 0.0, time[n - 1], dt).into_iter().map(|(_, x)| x).collect();
            xs.windows(2).map(|w| (w[1] - w[0]) / dt).collect::<Vec<f64>>()
        };
        let peak_jerk = |a: &[f64], dt: f64| a.windows(2).map(|w| ((w[1] - w[0]) / dt).abs()).fold(0.0, f64::max);
        let a = accel(&t, 0.05);
        // The braking's onset: from 10 % to 90 % of −2 m/s².
        let first = |frac: f64| a.iter().position(|&x| x < -2.0 * frac).unwrap() as f64 * 0.05;
        let rise = first(0.9) - first(0.1);
        assert!((rise - 0.8 * tau).abs() < 0.15, "10 → 90 % in {rise} s");
        // The kernel's peak: Δa / (2T), T = 0.8·τ / (2 ln 5).
        let kernel = 2.0 / (2.0 * 0.8 * tau / (2.0 * 5f64.ln()));
        let jerk = peak_jerk(&accel(&t, 0.5), 0.5);
        assert!(jerk < 1.05 * kernel, "peak jerk {jerk} against {kernel}");
        let mut limited = pid.clone();
        limit_accel(&mut limited, 1.0, 2.0);
        let sharp = peak_jerk(&accel(&limited, 0.5), 0.5);
        assert!(sharp > 1.8 * jerk, "without the onset the corner is a step: {sharp} against {jerk}");
        // A stop sign in a 20 m/s stretch: the car still comes nearly to rest.
        let mut stop: Vec<f64> = vec![20.0; n];
        stop[1000] = 0.0;
        let s = fallback_target(&stop, 1.0, Some((1.0, 2.0)), Some(tau), 0.1, 30);
        assert!(s.iter().all(|&x| x >= 0.0));
        assert_eq!(s[1000], 0.0, "a stop stays a stop");
        let rolling = fallback_target(&stop, 1.0, Some((1.0, 2.0)), Some(tau), 0.1, 0);
        assert!(rolling[1000] > 0.5, "without the standstill radius the low-pass rolls through it: {}", rolling[1000]);
    }
}
