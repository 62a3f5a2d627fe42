//! Batched inference over the windows of many routes.
//!
//! The windows of every route of a chunk are laid end to end and cut into
//! batches of `batch_size`: one ONNX Runtime call per batch, whatever the
//! route lengths, so short routes do not leave calls half empty. Filling a
//! batch's input tensors runs on the rayon pool; the call itself uses ONNX
//! Runtime's intra-op threads (drivers run side by side, each with its own
//! session). A batch that fails is rerun route by route, so one bad route
//! cannot fail the others that shared its batch.

pub use super::rollout::{Rollout, RolloutChoice};
use std::time::Instant;

use rayon::prelude::*;

use super::filter::filtfilt;
use super::windows::{fill_window, stitch, window_starts, RouteInputs};
use super::DriverModel;

/// What the batched stage did, for the manifest and the benchmark.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BatchStats {
    pub windows: u64,
    pub calls: u64,
    /// Filling input tensors and stitching, s (summed over drivers).
    pub prep_s: f64,
    /// Inside ONNX Runtime, s (summed over drivers, which run side by side).
    pub model_s: f64,
    /// Each call's (start, end), s since [`epoch`]: their union is the wall
    /// time during which a model was running.
    pub spans: Vec<(f64, f64)>,
}

/// A fixed instant the call spans are measured from.
pub fn epoch() -> Instant {
    static E: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
    *E.get_or_init(Instant::now)
}

impl BatchStats {
    pub fn add(&mut self, o: &BatchStats) {
        self.windows += o.windows;
        self.calls += o.calls;
        self.prep_s += o.prep_s;
        self.model_s += o.model_s;
        self.spans.extend_from_slice(&o.spans);
    }

    /// Wall seconds during which at least one model call was running.
    pub fn model_wall_s(&self) -> f64 {
        let mut s = self.spans.clone();
        s.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (mut total, mut cur): (f64, Option<(f64, f64)>) = (0.0, None);
        for (a, b) in s {
            cur = match cur {
                Some((ca, cb)) if a <= cb => Some((ca, cb.max(b))),
                Some((ca, cb)) => {
                    total += cb - ca;
                    Some((a, b))
                }
                None => Some((a, b)),
            };
        }
        total + cur.map(|(a, b)| b - a).unwrap_or(0.0)
    }
}

/// A driver's speed on one route's 1 m grid.
#[derive(Clone, Debug, PartialEq)]
pub struct Prediction {
    /// Window predictions stitched (PID for the first s_P metres), m/s.
    pub v_stitched_mps: Vec<f64>,
    /// After the zero-phase low-pass, m/s (≥ 0).
    pub v_pred_mps: Vec<f64>,
    /// The same through the low-pass at [`REFERENCE_CUTOFF_PER_M`] whatever
    /// the stage's cutoff, m/s (≥ 0): the profile a driver's stop
    /// probabilities are read off (`stops::signal_shares`).
    pub v_ref_mps: Vec<f64>,
    /// Per metre: beyond the model's training data (`driver::domain`); set
    /// by the driver stage, empty until then.
    pub beyond_training: Vec<bool>,
}

/// A failed call: the message, and the (window, step) of a non-finite output.
struct CallError {
    message: String,
    window: Option<(usize, usize)>,
}

/// Run `windows` (route index, start metre) as one call.
fn call(
    model: &DriverModel,
    routes: &[Result<RouteInputs, String>],
    windows: &[(usize, usize)],
    stats: &mut BatchStats,
) -> Result<Vec<f32>, CallError> {
    let c = &model.contract;
    let (sp, sf) = ((c.past_m + 1) * c.n_past(), c.future_m * c.n_road());
    let t0 = Instant::now();
    let mut past = vec![0f32; windows.len() * sp];
    let mut future = vec![0f32; windows.len() * sf];
    past.par_chunks_mut(sp).zip(future.par_chunks_mut(sf)).zip(windows.par_iter()).for_each(|((p, f), &(r, i))| {
        if let Ok(inp) = &routes[r] {
            fill_window(inp, c, i, p, f);
        }
    });
    // The epoch is fixed before the call starts: set lazily after it, the
    // first call's span would come out empty (Instant subtraction saturates).
    let e = epoch();
    let t1 = Instant::now();
    stats.prep_s += (t1 - t0).as_secs_f64();
    let out = model.predict(&past, &future, windows.len()).map_err(|e| CallError {
        window: match &e {
            super::DriverError::NonFinite { window, step, .. } => Some((*window, *step)),
            _ => None,
        },
        message: e.to_string(),
    });
    stats.model_s += t1.elapsed().as_secs_f64();
    stats.spans.push(((t1 - e).as_secs_f64(), e.elapsed().as_secs_f64()));
    stats.calls += 1;
    out
}

/// How consecutive windows' predictions are joined.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Seams {
    /// Each window's first `stride` predictions, as the paper does: where
    /// one window ends and the next begins the speed can jump.
    #[default]
    First,
    /// Each window's first 2 × `stride` predictions, weighted by a triangle
    /// (rising over the first `stride` metres, falling over the second) and
    /// normalised: every seam becomes a linear crossfade of two windows
    /// over `stride` metres, so the speed no longer jumps there.
    Crossfade,
    /// Every prediction of every window (its whole s_F horizon), weighted by
    /// a triangle rising over the first half of it and falling over the
    /// second, and normalised: each metre is the weighted mean of the
    /// s_F / stride windows that predict it. Two windows still disagree by
    /// a few km/h; crossfading only two of them leaves that disagreement as
    /// a wobble at the stride's period, which the low-pass then decides the
    /// energy of. Averaging all of them removes it before the filter does
    /// (docs/driver-models.md, "Seams").
    Overlap,
}

impl Seams {
    /// How many of each window's predictions go into the profile: the
    /// triangle's base for the weighted seams.
    pub fn kept_m(self, c: &super::contract::Contract) -> usize {
        match self {
            Seams::First => c.stride_m,
            Seams::Crossfade => 2 * c.stride_m.max(1),
            Seams::Overlap => c.future_m,
        }
    }
}

/// One route's stitched profile, and for the weighted seams the weighted
/// sums it is the ratio of.
struct Stitched {
    v: Vec<f64>,
    sum: Vec<f64>,
    weight: Vec<f64>,
}

impl Stitched {
    fn new(v_pid: &[f64], seams: Seams) -> Stitched {
        let n = if seams == Seams::First { 0 } else { v_pid.len() };
        Stitched { v: v_pid.to_vec(), sum: vec![0.0; n], weight: vec![0.0; n] }
    }

    /// Put window `i`'s standardized predictions in.
    fn put(&mut self, c: &super::contract::Contract, i: usize, pred: &[f32], seams: Seams) {
        if seams == Seams::First {
            return stitch(&mut self.v, c, i, pred);
        }
        // A triangle over the kept predictions, rising from lead 1 and
        // falling to the last (its scale cancels in the ratio).
        let span = seams.kept_m(c);
        let keep = span.min(pred.len()).min(self.v.len() - 1 - i);
        let sc = c.speed_scale;
        for k in 0..keep {
            let w = (k + 1).min(span - k) as f64;
            let m = i + 1 + k;
            self.sum[m] += w * (pred[k] as f64 * sc.std + sc.mean).max(0.0);
            self.weight[m] += w;
            self.v[m] = self.sum[m] / self.weight[m];
        }
    }
}

/// Run `batch` as one call and stitch its predictions into `stitched`; a
/// failed call is rerun route by route, so one bad route fails alone.
fn run_batch(
    model: &DriverModel,
    inputs: &[Result<RouteInputs, String>],
    batch: &[(usize, usize)],
    stats: &mut BatchStats,
    stitched: &mut [Result<Stitched, String>],
    seams: Seams,
) {
    let c = &model.contract;
    let sf = c.future_m;
    match call(model, inputs, batch, stats) {
        Ok(out) => {
            let t = Instant::now();
            for (k, &(r, i)) in batch.iter().enumerate() {
                if let Ok(st) = &mut stitched[r] {
                    st.put(c, i, &out[k * sf..(k + 1) * sf], seams);
                }
            }
            stats.prep_s += t.elapsed().as_secs_f64();
        }
        Err(_) => {
            // Isolate: rerun each route of the batch on its own.
            let mut rs: Vec<usize> = batch.iter().map(|w| w.0).collect();
            rs.dedup();
            for r in rs {
                let own: Vec<(usize, usize)> = batch.iter().copied().filter(|w| w.0 == r).collect();
                match call(model, inputs, &own, stats) {
                    Ok(out) => {
                        if let Ok(st) = &mut stitched[r] {
                            for (k, &(_, i)) in own.iter().enumerate() {
                                st.put(c, i, &out[k * sf..(k + 1) * sf], seams);
                            }
                        }
                    }
                    Err(CallError { message, window: Some((k, step)) }) => {
                        let metre = own[k].1 + 1 + step;
                        stitched[r] = Err(format!("{message} (window at metre {}, predicting metre {metre})", own[k].1))
                    }
                    Err(CallError { message, window: None }) => stitched[r] = Err(message),
                }
            }
        }
    }
}

/// The past states of metres `lo..=hi` of a rolled-out route from its
/// stitched speed: v as predicted, a = v·dv/ds (central differences, one-sided
/// at `hi`, the newest metre, whose successor is not predicted yet).
fn roll(inp: &mut RouteInputs, v: &[f64], lo: usize, hi: usize) {
    inp.v_mps[lo..=hi].copy_from_slice(&v[lo..=hi]);
    for m in lo.max(1)..=hi {
        let up = if m < hi { m + 1 } else { m };
        let ds = (up - (m - 1)) as f64;
        inp.a_mps2[m] = v[m] * (v[up] - v[m - 1]) / ds;
    }
}

/// Predict every route's speed; routes whose inputs are `Err` stay `Err`.
pub fn predict_routes(
    model: &DriverModel,
    routes: &[Result<RouteInputs, String>],
    batch_size: usize,
    cutoff_per_m: f64,
    standstill_radius_m: usize,
    rollout: Rollout,
    seams: Seams,
) -> (Vec<Result<Prediction, String>>, BatchStats) {
    let c = &model.contract;
    let mut stats = BatchStats::default();
    let mut stitched: Vec<Result<Stitched, String>> =
        routes.iter().map(|r| r.as_ref().map(|r| Stitched::new(&r.v_mps, seams)).map_err(|e| e.clone())).collect();
    let starts: Vec<Vec<usize>> =
        routes.iter().map(|r| r.as_ref().map(|r| window_starts(r.len(), c).collect()).unwrap_or_default()).collect();
    stats.windows = starts.iter().map(|s| s.len() as u64).sum();
    match rollout.resolve(c.rollout.as_ref()) {
        Rollout::Pid => {
            let windows: Vec<(usize, usize)> = starts.iter().enumerate().flat_map(|(ri, s)| s.iter().map(move |&i| (ri, i))).collect();
            for batch in windows.chunks(batch_size.max(1)) {
                // Windows of a route that already failed are not sent again.
                let batch: Vec<(usize, usize)> = batch.iter().copied().filter(|w| stitched[w.0].is_ok()).collect();
                if !batch.is_empty() {
                    run_batch(model, routes, &batch, &mut stats, &mut stitched, seams);
                }
            }
        }
        Rollout::Autoregressive | Rollout::Auto => {
            let mut rolled: Vec<Result<RouteInputs, String>> = routes.to_vec();
            let waves = starts.iter().map(Vec::len).max().unwrap_or(0);
            for k in 0..waves {
                let wave: Vec<(usize, usize)> =
                    (0..routes.len()).filter(|&r| k < starts[r].len() && stitched[r].is_ok()).map(|r| (r, starts[r][k])).collect();
                for batch in wave.chunks(batch_size.max(1)) {
                    run_batch(model, &rolled, batch, &mut stats, &mut stitched, seams);
                    let t = Instant::now();
                    for &(r, i) in batch {
                        if let (Ok(inp), Ok(st)) = (&mut rolled[r], &stitched[r]) {
                            let hi = (i + c.stride_m).min(st.v.len() - 1);
                            roll(inp, &st.v, i, hi);
                        }
                    }
                    stats.prep_s += t.elapsed().as_secs_f64();
                }
            }
        }
    }
    let t = Instant::now();
    let preds = stitched
        .into_par_iter()
        .map(|s| {
            s.map(|Stitched { v, .. }| {
                let v_pred_mps = low_pass(&v, cutoff_per_m, standstill_radius_m);
                let v_ref_mps = if cutoff_per_m == REFERENCE_CUTOFF_PER_M {
                    v_pred_mps.clone()
                } else {
                    low_pass(&v, REFERENCE_CUTOFF_PER_M, standstill_radius_m)
                };
                Prediction { v_stitched_mps: v, v_pred_mps, v_ref_mps, beyond_training: Vec::new() }
            })
        })
        .collect();
    stats.prep_s += t.elapsed().as_secs_f64();
    (preds, stats)
}

#[cfg(test)]
mod span_tests {
    use super::*;

    #[test]
    fn model_wall_is_the_union_of_the_call_spans() {
        let s = BatchStats { spans: vec![(0.0, 1.0), (0.5, 2.0), (3.0, 4.0), (3.5, 3.6)], ..Default::default() };
        assert!((s.model_wall_s() - 3.0).abs() < 1e-12);
        assert_eq!(BatchStats::default().model_wall_s(), 0.0);
    }
}

/// Speed below which a stitched metre counts as a predicted standstill, m/s.
pub const STANDSTILL_MPS: f64 = 0.05;

/// A low-pass fills in the cusp of a stop (v ∝ √distance to the stop point):
/// at the 1 m grid a predicted standstill would come out as a rolling stop at
/// 1–4 m/s. Within `radius_m` of a metre where the stitched prediction is a
/// standstill, the filtered speed is therefore capped by the stitched one
/// (the minimum of two aligned signals: still zero-phase, still continuous).
pub fn keep_standstills(stitched: &[f64], filtered: &mut [f64], radius_m: usize) {
    if radius_m == 0 {
        return;
    }
    let n = stitched.len();
    for s in (0..n).filter(|&i| stitched[i] < STANDSTILL_MPS) {
        filtered[s] = filtered[s].min(stitched[s]);
        // Outwards from the standstill, only while the filtered speed is
        // above the stitched one: the cap ends where the two cross, so the
        // result stays continuous even where a window seam meets the radius.
        for i in (s + 1..n).take(radius_m) {
            if filtered[i] <= stitched[i] {
                break;
            }
            filtered[i] = stitched[i];
        }
        for i in (0..s).rev().take(radius_m) {
            if filtered[i] <= stitched[i] {
                break;
            }
            filtered[i] = stitched[i];
        }
    }
}

/// Acceleration `v·dv/ds` (central differences, one-sided at the ends) and
/// the time base `t_i = t_{i−1} + Δs / max(v̄, v_floor)` of a per-metre profile.
/// The floor keeps a predicted standstill from taking forever: a metre at
/// mean speed below `v_floor_mps` is crossed at `v_floor_mps`.
pub fn accel_and_time(distance_m: &[f64], v: &[f64], v_floor_mps: f64) -> (Vec<f64>, Vec<f64>) {
    let n = v.len();
    let mut a = vec![0.0; n];
    let mut t = vec![0.0; n];
    for i in 0..n {
        let (lo, hi) = (i.saturating_sub(1), (i + 1).min(n - 1));
        let ds = distance_m[hi] - distance_m[lo];
        if ds > 0.0 {
            a[i] = v[i] * (v[hi] - v[lo]) / ds;
        }
        if i > 0 {
            let vm = 0.5 * (v[i] + v[i - 1]);
            t[i] = t[i - 1] + (distance_m[i] - distance_m[i - 1]) / vm.max(v_floor_mps);
        }
    }
    (a, t)
}

/// A profile in time: `v` at metres whose time is `t` (non-decreasing),
/// linear in time between metres, every `step_s` from `t0` while at most
/// `t1`, each speed with the metre whose interval holds it (searched from
/// metre `start` on). Both the evaluation's smoothness (at a log's rate)
/// and a trace's braking and pulling away (`driver::ramps`) read it.
pub fn in_time(v: &[f64], t: &[f64], start: usize, t0: f64, t1: f64, step_s: f64) -> Vec<(usize, f64)> {
    let n = v.len().min(t.len());
    let mut out = Vec::new();
    if start + 1 >= n || step_s <= 0.0 {
        return out;
    }
    let (mut i, mut k) = (start, 0usize);
    loop {
        let x = t0 + k as f64 * step_s;
        if x > t1 {
            break;
        }
        while i + 2 < n && t[i + 1] < x {
            i += 1;
        }
        let span = t[i + 1] - t[i];
        let w = if span > 0.0 { ((x - t[i]) / span).clamp(0.0, 1.0) } else { 1.0 };
        out.push((i, v[i] + w * (v[i + 1] - v[i])));
        k += 1;
    }
    out
}

/// The cutoff of the profile stop probabilities are read off, cycles/m
/// (the driver stage's default). A driver's `dip_rate` is fitted on
/// profiles at this cutoff. Read off the stage's own, a smoother profile
/// dipped less at each signal (a sharp minimum rises with the smoothing)
/// and stopped at fewer, so the stop count followed the smoothing
/// constant: the personalized Wh/km's swing from `cutoff_per_m` 0.05 to
/// 0.1 grew from +1.2 / +1.5 / +1.8 % to +1.7 / +2.0 / +2.5 % (calm /
/// normal / aggressive test trips); read off this profile it is +1.2 /
/// +1.5 / +1.9 % (docs/driver-training.md).
pub const REFERENCE_CUTOFF_PER_M: f64 = 0.1;

/// `stitched` through the zero-phase low-pass at `cutoff_per_m`, at least 0,
/// its standstills kept ([`keep_standstills`]).
fn low_pass(stitched: &[f64], cutoff_per_m: f64, standstill_radius_m: usize) -> Vec<f64> {
    let mut v: Vec<f64> = filtfilt(stitched, cutoff_per_m).into_iter().map(|x| x.max(0.0)).collect();
    keep_standstills(stitched, &mut v, standstill_radius_m);
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standstills_are_kept_and_the_cap_ends_where_the_profiles_cross() {
        // A √-shaped stop at metre 40, and a 0.5 m/s seam at metre 54.
        let mut stitched: Vec<f64> = (0..100).map(|i| (2.4 * (i as f64 - 40.0).abs()).sqrt().min(8.0)).collect();
        for v in stitched.iter_mut().skip(54) {
            *v = (*v - 0.5).max(0.0);
        }
        let mut f = filtfilt(&stitched, 0.1);
        let before = f.clone();
        keep_standstills(&stitched, &mut f, 15);
        assert_eq!(f[40], 0.0);
        assert!(before[40] > 0.5, "the filter alone fills the cusp: {}", before[40]);
        for i in 1..100 {
            assert!((f[i] - f[i - 1]).abs() < 1.6, "jump at {i}: {} → {}", f[i - 1], f[i]);
            assert!(f[i] <= before[i] + 1e-12);
        }
        let mut off = before.clone();
        keep_standstills(&stitched, &mut off, 0);
        assert_eq!(off, before);
    }

    /// Window w (starting at metre 4 + 2w) predicts the constant w: where the
    /// windows overlap, each metre is the triangle-weighted mean of every
    /// window that predicts it, and the weights are normalised.
    #[test]
    fn overlap_averages_every_window_that_predicts_a_metre() {
        let c = crate::driver::contract::Contract::for_tests(4, 8, 2);
        assert_eq!((Seams::First.kept_m(&c), Seams::Crossfade.kept_m(&c), Seams::Overlap.kept_m(&c)), (2, 4, 8));
        let n = 40;
        let mut st = Stitched::new(&vec![99.0; n], Seams::Overlap);
        let starts: Vec<usize> = (4..n - 1).step_by(2).collect();
        for (w, &i) in starts.iter().enumerate() {
            st.put(&c, i, &[w as f32; 8], Seams::Overlap);
        }
        // Metre 20: windows at 12, 14, 16, 18 (w = 4…7) reach it at leads
        // 8, 6, 4, 2 (k = 7, 5, 3, 1), weights min(k + 1, 8 − k) / 4.
        let want = (1.0 * 4.0 + 3.0 * 5.0 + 4.0 * 6.0 + 2.0 * 7.0) / (1.0 + 3.0 + 4.0 + 2.0);
        assert!((st.v[20] - want).abs() < 1e-12, "{} against {want}", st.v[20]);
        // Constant predictions give that constant wherever windows reach.
        let mut flat = Stitched::new(&vec![99.0; n], Seams::Overlap);
        for &i in &starts {
            flat.put(&c, i, &[3.0; 8], Seams::Overlap);
        }
        assert_eq!(&flat.v[..5], &[99.0; 5], "the past before the first window stays the PID's");
        assert!(flat.v[5..].iter().all(|&v| (v - 3.0).abs() < 1e-12));
        // Crossfade reaches only two windows: at metre 20, those at 16 and 18.
        let mut xf = Stitched::new(&vec![99.0; n], Seams::Crossfade);
        for (w, &i) in starts.iter().enumerate() {
            xf.put(&c, i, &[w as f32; 8], Seams::Crossfade);
        }
        // k = 3 (weight min(4, 1) / 2) and k = 1 (weight min(2, 3) / 2).
        let want = (0.5 * 6.0 + 1.0 * 7.0) / 1.5;
        assert!((xf.v[20] - want).abs() < 1e-12, "{} against {want}", xf.v[20]);
    }

    #[test]
    fn accel_and_time_of_a_constant_speed() {
        let d: Vec<f64> = (0..5).map(|i| i as f64).collect();
        let (a, t) = accel_and_time(&d, &[2.0; 5], 0.1);
        assert_eq!(a, vec![0.0; 5]);
        assert_eq!(t, vec![0.0, 0.5, 1.0, 1.5, 2.0]);
        let (_, t) = accel_and_time(&d, &[0.0; 5], 0.1);
        assert_eq!(t[4], 40.0, "standstill crossed at the 0.1 m/s floor");
    }
}
