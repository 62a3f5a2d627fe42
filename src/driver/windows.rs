//! Inference windows on the 1 m grid, and stitching their predictions.
//!
//! A window at metre *i* (i = s_P, s_P + stride, …, while i < n − 1) sees the
//! vehicle states and road features of metres i − s_P … i (`past`) and the road
//! features of metres i + 1 … i + s_F (`future`; past the route's end the last
//! metre is repeated — the padding of the paper's sequences). Its first
//! `stride` predictions become the speed of metres i + 1 … i + stride; the
//! first s_P metres keep the PID profile, since no window has a full past there.

use super::contract::{Contract, Scale};

/// One route's per-metre model inputs (unscaled): the PID states and the road
/// features in the model's order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RouteInputs {
    pub v_mps: Vec<f64>,
    pub a_mps2: Vec<f64>,
    /// One column per road feature, each of length n.
    pub road: Vec<Vec<f64>>,
}

impl RouteInputs {
    pub fn len(&self) -> usize {
        self.v_mps.len()
    }
    pub fn is_empty(&self) -> bool {
        self.v_mps.is_empty()
    }
}

/// The metres at which windows start.
pub fn window_starts(n: usize, c: &Contract) -> impl Iterator<Item = usize> {
    let last = n.saturating_sub(1);
    (c.past_m..last).step_by(c.stride_m.max(1))
}

fn scale(x: f64, s: &Option<Scale>) -> f32 {
    match s {
        Some(s) => ((x - s.mean) / s.std) as f32,
        None => x as f32,
    }
}

/// Write window `i`'s scaled `past` (s_P+1 × n_past) and `future` (s_F × n_road) rows.
pub fn fill_window(inp: &RouteInputs, c: &Contract, i: usize, past: &mut [f32], future: &mut [f32]) {
    let (np, nr) = (c.n_past(), c.n_road());
    let n = inp.len();
    let scales = &c.past_scales;
    for (row, m) in (i - c.past_m..=i).enumerate() {
        let out = &mut past[row * np..(row + 1) * np];
        out[0] = scale(inp.v_mps[m], &scales[0]);
        out[1] = scale(inp.a_mps2[m], &scales[1]);
        for (f, col) in inp.road.iter().enumerate() {
            out[2 + f] = scale(col[m], &scales[2 + f]);
        }
    }
    let rs = c.road_scales();
    for row in 0..c.future_m {
        let m = (i + 1 + row).min(n - 1);
        let out = &mut future[row * nr..(row + 1) * nr];
        for (f, col) in inp.road.iter().enumerate() {
            out[f] = scale(col[m], &rs[f]);
        }
    }
}

/// Put one window's predictions (s_F standardized speeds) into `v` (the
/// stitched profile, initialised with the PID speed). Negative speeds are 0.
pub fn stitch(v: &mut [f64], c: &Contract, i: usize, pred: &[f32]) {
    let keep = c.stride_m.min(v.len() - 1 - i);
    for k in 0..keep {
        let s = c.speed_scale;
        v[i + 1 + k] = (pred[k] as f64 * s.std + s.mean).max(0.0);
    }
}

/// Distance to the next stop point (limit type 3) at each metre, capped.
pub fn dist_next_stop(distance_m: &[f64], limit_type: &[i64], cap_m: f64) -> Vec<f64> {
    let mut out = vec![cap_m; distance_m.len()];
    let mut next: Option<f64> = None;
    for i in (0..distance_m.len()).rev() {
        if limit_type[i] == 3 {
            next = Some(distance_m[i]);
        }
        if let Some(d) = next {
            out[i] = (d - distance_m[i]).min(cap_m);
        }
    }
    out
}

/// Distance since the previous stop point (limit type 3; the route start
/// counts as one: the vehicle starts from rest), capped.
pub fn dist_prev_stop(distance_m: &[f64], limit_type: &[i64], cap_m: f64) -> Vec<f64> {
    let mut prev = distance_m.first().copied().unwrap_or(0.0);
    distance_m
        .iter()
        .zip(limit_type)
        .map(|(&d, &t)| {
            if t == 3 {
                prev = d;
            }
            (d - prev).min(cap_m)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::driver::contract::Scale;

    fn contract() -> Contract {
        Contract {
            road_features: vec!["grade".into()],
            past_scales: vec![Some(Scale { mean: 1.0, std: 2.0 }), Some(Scale { mean: 0.0, std: 1.0 }), None],
            speed_scale: Scale { mean: 1.0, std: 2.0 },
            ..Contract::for_tests(5, 4, 2)
        }
    }

    #[test]
    fn windows_cover_every_metre_after_the_past() {
        let c = contract();
        let starts: Vec<usize> = window_starts(12, &c).collect();
        assert_eq!(starts, vec![5, 7, 9]);
        let mut v = vec![-1.0; 12];
        for &i in &starts {
            stitch(&mut v, &c, i, &[0.5, 0.5, 9.0, 9.0]);
        }
        // metres 0..=5 untouched (PID), 6..=11 predicted: 0.5·2 + 1 = 2.
        assert_eq!(&v[..6], &[-1.0; 6]);
        assert_eq!(&v[6..], &[2.0; 6]);
    }

    #[test]
    fn future_is_padded_with_the_last_metre() {
        let c = contract();
        let inp = RouteInputs {
            v_mps: (0..8).map(|i| i as f64).collect(),
            a_mps2: vec![0.0; 8],
            road: vec![(0..8).map(|i| 10.0 * i as f64).collect()],
        };
        let (mut p, mut f) = (vec![0f32; 6 * 3], vec![0f32; 4]);
        fill_window(&inp, &c, 5, &mut p, &mut f);
        assert_eq!(f, vec![60.0, 70.0, 70.0, 70.0]);
        assert_eq!(p[0], -0.5, "v=0 scaled by (0-1)/2");
        assert_eq!(p[5 * 3 + 2], 50.0, "categorical left as is");
    }

    #[test]
    fn next_stop_distance() {
        let d: Vec<f64> = (0..6).map(|i| i as f64).collect();
        assert_eq!(dist_next_stop(&d, &[1, 1, 3, 1, 1, 1], 2.5), vec![2.0, 1.0, 0.0, 2.5, 2.5, 2.5]);
        assert_eq!(dist_prev_stop(&d, &[1, 1, 3, 1, 1, 1], 2.5), vec![0.0, 1.0, 0.0, 1.0, 2.0, 2.5]);
    }
}
