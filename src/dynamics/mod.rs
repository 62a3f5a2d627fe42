//! PID vehicle dynamics (paper module 4): a cascaded jerk/acceleration-limited
//! speed tracker driven by a three-state command-velocity generator.
//!
//! * [`controller`] — the plant and controller, one Euler step at a time.
//! * [`lut`] — required-distance look-up tables, built once per parameter set.
//! * [`command`] — the state machine (speed limit / curve / stop tracking) and
//!   the simulation of a whole route, resampled onto the 1 m grid.

pub mod command;
pub mod controller;
pub mod lut;

use serde::{Deserialize, Serialize};

/// Controller and simulation parameters (YAML keys of the `pid` stage).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PidParams {
    /// Euler step, s.
    pub h_s: f64,
    /// Speed-error gain, 1/s (k1 < k2 < k3).
    pub k1: f64,
    /// Acceleration-error gain, 1/s.
    pub k2: f64,
    /// Jerk-error gain, 1/s.
    pub k3: f64,
    pub a_min_mps2: f64,
    pub a_max_mps2: f64,
    pub j_min_mps3: f64,
    pub j_max_mps3: f64,
    /// Shape gain `k` of the curve law v_c = v_f − |Δv·tanh(k·s_r/(s_f − s))|.
    pub k_curve: f64,
    /// A halt this close before a stop counts as stopping at it, m.
    pub stop_tolerance_m: f64,
    /// Lowest tracking speed, so a 0 km/h limit cannot stall the simulation, m/s.
    pub v_min_mps: f64,
}

impl Default for PidParams {
    fn default() -> Self {
        PidParams {
            h_s: 0.01,
            k1: 0.8,
            k2: 3.0,
            k3: 12.0,
            a_min_mps2: -4.0,
            a_max_mps2: 2.0,
            j_min_mps3: -10.0,
            j_max_mps3: 10.0,
            k_curve: 0.5,
            stop_tolerance_m: 3.0,
            v_min_mps: 1.5,
        }
    }
}

impl PidParams {
    /// Range checks, by key.
    pub fn check(&self) -> Vec<(&'static str, String)> {
        let mut e = Vec::new();
        let fin = |x: f64| x.is_finite();
        if !(fin(self.h_s) && self.h_s > 0.0 && self.h_s <= 0.1) {
            e.push(("h_s", format!("Euler step must be in (0, 0.1] s, found {}", self.h_s)));
        }
        if !(fin(self.k1) && self.k1 > 0.0 && self.k1 < self.k2 && self.k2 < self.k3 && fin(self.k3)) {
            e.push(("k1", format!("gains must satisfy 0 < k1 < k2 < k3, found {}, {}, {}", self.k1, self.k2, self.k3)));
        }
        if fin(self.k3) && fin(self.h_s) && self.k3 * self.h_s >= 1.0 {
            e.push(("k3", format!("k3·h_s = {} must be < 1 for a stable Euler step", self.k3 * self.h_s)));
        }
        if !(fin(self.a_min_mps2) && fin(self.a_max_mps2) && self.a_min_mps2 < 0.0 && self.a_max_mps2 > 0.0) {
            e.push(("a_min_mps2", format!("need a_min < 0 < a_max, found [{}, {}]", self.a_min_mps2, self.a_max_mps2)));
        }
        if !(fin(self.j_min_mps3) && fin(self.j_max_mps3) && self.j_min_mps3 < 0.0 && self.j_max_mps3 > 0.0) {
            e.push(("j_min_mps3", format!("need j_min < 0 < j_max, found [{}, {}]", self.j_min_mps3, self.j_max_mps3)));
        }
        if !(fin(self.k_curve) && self.k_curve > 0.0) {
            e.push(("k_curve", format!("must be > 0, found {}", self.k_curve)));
        }
        if !(fin(self.stop_tolerance_m) && self.stop_tolerance_m >= 0.0) {
            e.push(("stop_tolerance_m", format!("must be ≥ 0, found {}", self.stop_tolerance_m)));
        }
        if !(fin(self.v_min_mps) && (0.1..=10.0).contains(&self.v_min_mps)) {
            e.push(("v_min_mps", format!("must be in [0.1, 10] m/s, found {}", self.v_min_mps)));
        }
        e
    }
}
