//! Batched inference over the windows of many routes.
//!
//! The windows of every route of a chunk are laid end to end and cut into
//! batches of `batch_size`: one ONNX Runtime call per batch, whatever the
//! route lengths, so short routes do not leave calls half empty. Filling a
//! batch's input tensors runs on the rayon pool; the call itself uses ONNX
//! Runtime's intra-op threads while the pool waits, so the two never compete
//! for the cores. A batch that fails is rerun route by route, so one bad
//! route cannot fail the others that shared its batch.

use std::time::Instant;

use rayon::prelude::*;

use super::filter::filtfilt;
use super::windows::{fill_window, stitch, window_starts, RouteInputs};
use super::DriverModel;

/// What the batched stage did, for the manifest and the benchmark.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BatchStats {
    pub windows: u64,
    pub calls: u64,
    /// Filling input tensors and stitching, s.
    pub prep_s: f64,
    /// Inside ONNX Runtime, s.
    pub model_s: f64,
}

impl BatchStats {
    pub fn add(&mut self, o: &BatchStats) {
        self.windows += o.windows;
        self.calls += o.calls;
        self.prep_s += o.prep_s;
        self.model_s += o.model_s;
    }
}

/// A driver's speed on one route's 1 m grid.
#[derive(Clone, Debug, PartialEq)]
pub struct Prediction {
    /// Window predictions stitched (PID for the first s_P metres), m/s.
    pub v_stitched_mps: Vec<f64>,
    /// After the zero-phase low-pass, m/s (≥ 0).
    pub v_pred_mps: Vec<f64>,
}

/// Run `windows` (route index, start metre) as one call; `Err` keeps the message.
fn call(
    model: &DriverModel,
    routes: &[Result<RouteInputs, String>],
    windows: &[(usize, usize)],
    stats: &mut BatchStats,
) -> Result<Vec<f32>, String> {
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
    let t1 = Instant::now();
    stats.prep_s += (t1 - t0).as_secs_f64();
    let out = model.predict(&past, &future, windows.len()).map_err(|e| e.to_string());
    stats.model_s += t1.elapsed().as_secs_f64();
    stats.calls += 1;
    out
}

/// Predict every route's speed; routes whose inputs are `Err` stay `Err`.
pub fn predict_routes(
    model: &DriverModel,
    routes: &[Result<RouteInputs, String>],
    batch_size: usize,
    cutoff_per_m: f64,
    standstill_radius_m: usize,
) -> (Vec<Result<Prediction, String>>, BatchStats) {
    let c = &model.contract;
    let mut stats = BatchStats::default();
    let mut stitched: Vec<Result<Vec<f64>, String>> =
        routes.iter().map(|r| r.as_ref().map(|r| r.v_mps.clone()).map_err(|e| e.clone())).collect();
    let windows: Vec<(usize, usize)> = routes
        .iter()
        .enumerate()
        .filter_map(|(ri, r)| r.as_ref().ok().map(|r| (ri, r.len())))
        .flat_map(|(ri, n)| window_starts(n, c).map(move |i| (ri, i)))
        .collect();
    stats.windows = windows.len() as u64;
    let sf = c.future_m;
    for batch in windows.chunks(batch_size.max(1)) {
        match call(model, routes, batch, &mut stats) {
            Ok(out) => {
                let t = Instant::now();
                for (k, &(r, i)) in batch.iter().enumerate() {
                    if let Ok(v) = &mut stitched[r] {
                        stitch(v, c, i, &out[k * sf..(k + 1) * sf]);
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
                    match call(model, routes, &own, &mut stats) {
                        Ok(out) => {
                            if let Ok(v) = &mut stitched[r] {
                                for (k, &(_, i)) in own.iter().enumerate() {
                                    stitch(v, c, i, &out[k * sf..(k + 1) * sf]);
                                }
                            }
                        }
                        Err(e) => stitched[r] = Err(e),
                    }
                }
            }
        }
    }
    let t = Instant::now();
    let preds = stitched
        .into_par_iter()
        .map(|s| {
            s.map(|v| {
                let mut v_pred_mps: Vec<f64> = filtfilt(&v, cutoff_per_m).into_iter().map(|x| x.max(0.0)).collect();
                keep_standstills(&v, &mut v_pred_mps, standstill_radius_m);
                Prediction { v_stitched_mps: v, v_pred_mps }
            })
        })
        .collect();
    stats.prep_s += t.elapsed().as_secs_f64();
    (preds, stats)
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
    let mut last_stop: Option<usize> = None;
    let mut next_stop = vec![usize::MAX; n];
    let mut nxt = usize::MAX;
    for i in (0..n).rev() {
        if stitched[i] < STANDSTILL_MPS {
            nxt = i;
        }
        next_stop[i] = nxt;
    }
    for i in 0..n {
        if stitched[i] < STANDSTILL_MPS {
            last_stop = Some(i);
        }
        let near = last_stop.is_some_and(|s| i - s <= radius_m) || (next_stop[i] != usize::MAX && next_stop[i] - i <= radius_m);
        if near {
            filtered[i] = filtered[i].min(stitched[i]);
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
