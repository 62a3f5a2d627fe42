//! Kinematics: interval speed, acceleration and distance from a speed–time trace.
//!
//! Reads  `{profile}.time_s` (s), `{profile}.speed_mps` (m/s).
//! Writes `{profile}.dt_s` (s), `{profile}.speed_mean_mps` (m/s),
//!        `{profile}.accel_mps2` (m/s²), `{profile}.distance_m` (m).
//!
//! Scheme: row *i* ≥ 1 describes the interval (t_{i−1}, t_i]: `dt = t_i − t_{i−1}`,
//! `v̄ = (v_{i−1} + v_i)/2`, `a = (v_i − v_{i−1})/dt`; row 0 is the zero-length
//! interval before the first sample. With this pairing the inertial work
//! `m·a·v̄·dt = ½·m·(v_i² − v_{i−1}²)` telescopes, so a closed cycle's inertial
//! energy is exactly zero before efficiencies — a forward or backward
//! difference at the sample speed would leave a spurious residue.
//!
//! A profile on the route's 1 m grid (with `{profile}.distance_grid_m`)
//! whose time base holds standing keeps the grid's distance on the
//! intervals where the car stands ([`stand_on_grid`]).

use polars::prelude::*;
use serde::Deserialize;

use super::{ColumnSpec, StageError};
use crate::frames::ItemData;

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KinematicsParams {
    /// The speed profile (frame) to differentiate.
    pub profile: String,
}

/// The frame of a drive cycle, which the kinematics and energy stages
/// evaluate unless told another profile.
pub(crate) fn default_profile() -> String {
    "cycle".to_string()
}

impl Default for KinematicsParams {
    fn default() -> Self {
        KinematicsParams { profile: default_profile() }
    }
}

impl super::Stage for KinematicsParams {
    fn scope(&self) -> super::Scope {
        super::Scope::Route
    }

    fn reads(&self) -> Vec<ColumnSpec> {
        let p = &self.profile;
        vec![ColumnSpec::f64(p, "time_s", "s"), ColumnSpec::f64(p, "speed_mps", "m/s")]
    }
    fn writes(&self) -> Vec<ColumnSpec> {
        let p = &self.profile;
        vec![
            ColumnSpec::f64(p, "dt_s", "s"),
            ColumnSpec::f64(p, "speed_mean_mps", "m/s"),
            ColumnSpec::f64(p, "accel_mps2", "m/s²"),
            ColumnSpec::f64(p, "distance_m", "m"),
        ]
    }

    fn run(&self, _: &super::StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
        run(self, item)
    }
}

/// Interval kinematics of a sampled trace (see the module doc for the scheme).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Intervals {
    pub dt_s: Vec<f64>,
    pub speed_mean_mps: Vec<f64>,
    pub accel_mps2: Vec<f64>,
    pub distance_m: Vec<f64>,
}

/// Compute [`Intervals`]; times must strictly increase and speeds be finite and ≥ 0.
pub fn intervals(time_s: &[f64], speed_mps: &[f64]) -> Result<Intervals, String> {
    if time_s.len() != speed_mps.len() {
        return Err(format!("{} times but {} speeds", time_s.len(), speed_mps.len()));
    }
    let n = time_s.len();
    let mut out = Intervals {
        dt_s: Vec::with_capacity(n),
        speed_mean_mps: Vec::with_capacity(n),
        accel_mps2: Vec::with_capacity(n),
        distance_m: Vec::with_capacity(n),
    };
    let mut dist = 0.0;
    for i in 0..n {
        let v = speed_mps[i];
        if !(v.is_finite() && v >= 0.0) {
            return Err(format!("sample {i}: speed must be finite and ≥ 0, found {v}"));
        }
        if i == 0 {
            out.dt_s.push(0.0);
            out.speed_mean_mps.push(v);
            out.accel_mps2.push(0.0);
            out.distance_m.push(0.0);
            continue;
        }
        let dt = time_s[i] - time_s[i - 1];
        if !(dt.is_finite() && dt > 0.0) {
            return Err(format!("sample {i}: time must strictly increase, found {} after {}", time_s[i], time_s[i - 1]));
        }
        let vm = 0.5 * (speed_mps[i - 1] + v);
        dist += vm * dt;
        out.dt_s.push(dt);
        out.speed_mean_mps.push(vm);
        out.accel_mps2.push((v - speed_mps[i - 1]) / dt);
        out.distance_m.push(dist);
    }
    Ok(out)
}

/// A profile on the 1 m grid whose time base holds standing (the driver
/// stage's drawn stops, a recorded trace in its own time) has intervals that
/// last longer than covering their metre at the mean of their end speeds
/// would: the car covers the metre, then stands. Integrating v̄·dt there
/// drives on while it stands — 20–30 m per red light, 4–6 % of a recorded
/// urban trip — and Wh/km is divided by that distance. On such an interval
/// the distance is the grid's Δs (v̄ = Δs/dt) and the acceleration the one
/// over the metre covered, (v₁² − v₀²)/2Δs, so the inertial work is still
/// ½m(v₁² − v₀²) and regeneration sees the braking, not a crawl; every
/// other interval is left exactly as it is.
pub fn stand_on_grid(k: &mut Intervals, speed_mps: &[f64], distance_grid_m: &[f64]) {
    let mut dist = 0.0;
    for i in 1..k.dt_s.len().min(distance_grid_m.len()).min(speed_mps.len()) {
        let ds = distance_grid_m[i] - distance_grid_m[i - 1];
        let (v0, v1) = (speed_mps[i - 1], speed_mps[i]);
        if ds > 0.0 && k.speed_mean_mps[i] * k.dt_s[i] > ds * (1.0 + 1e-9) {
            k.speed_mean_mps[i] = ds / k.dt_s[i];
            k.accel_mps2[i] = (v1 * v1 - v0 * v0) / (2.0 * ds);
        }
        dist += k.speed_mean_mps[i] * k.dt_s[i];
        k.distance_m[i] = dist;
    }
}

pub fn run(p: &KinematicsParams, item: &mut ItemData) -> Result<(), StageError> {
    let t = item.f64s(&p.profile, "time_s")?;
    let v = item.f64s(&p.profile, "speed_mps")?;
    let mut k = intervals(&t, &v).map_err(|m| StageError::Invalid(format!("{}: {m}", p.profile)))?;
    // Only profiles on the route's grid carry it (a drive cycle has no grid).
    if let Ok(grid) = item.f64s(&p.profile, "distance_grid_m") {
        stand_on_grid(&mut k, &v, &grid);
    }
    item.set_columns(
        &p.profile,
        vec![
            Column::new("dt_s".into(), k.dt_s),
            Column::new("speed_mean_mps".into(), k.speed_mean_mps),
            Column::new("accel_mps2".into(), k.accel_mps2),
            Column::new("distance_m".into(), k.distance_m),
        ],
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closed_cycle_kinetic_energy_telescopes() {
        let t: Vec<f64> = (0..50).map(|i| i as f64 * 0.7).collect();
        let v: Vec<f64> = (0..50).map(|i| (i as f64 * 0.3).sin().abs() * 20.0).collect();
        let mut v = v;
        v[49] = v[0];
        let k = intervals(&t, &v).unwrap();
        let work: f64 = (0..50).map(|i| k.accel_mps2[i] * k.speed_mean_mps[i] * k.dt_s[i]).sum();
        assert!(work.abs() < 1e-9, "{work}");
    }

    /// A metre braked into a stop, 25 s standing, a metre pulling away: on
    /// the grid the distance is the 2 m driven, not 2 m plus v̄ × 25 s, the
    /// inertial work still telescopes, and the braking metre's deceleration
    /// is the one of covering it; intervals without standing do not move.
    #[test]
    fn standing_on_the_grid_adds_time_not_distance() {
        let v = [2.0, 0.0, 2.0, 2.0];
        let d = [0.0, 1.0, 2.0, 3.0];
        let t = [0.0, 1.0 + 25.0, 27.0, 27.5];
        let mut k = intervals(&t, &v).unwrap();
        let plain = k.clone();
        assert!(plain.distance_m[3] > 20.0, "v̄·dt drives on while standing: {:?}", plain.distance_m);
        stand_on_grid(&mut k, &v, &d);
        assert!((k.distance_m[3] - 3.0).abs() < 1e-12, "{:?}", k.distance_m);
        assert_eq!(k.dt_s, plain.dt_s, "the standing time stays");
        assert!((k.accel_mps2[1] + 2.0).abs() < 1e-12, "braking 2 m/s over 1 m: {}", k.accel_mps2[1]);
        assert_eq!((k.speed_mean_mps[2], k.accel_mps2[2]), (plain.speed_mean_mps[2], plain.accel_mps2[2]));
        assert_eq!((k.speed_mean_mps[3], k.accel_mps2[3]), (plain.speed_mean_mps[3], plain.accel_mps2[3]));
        let work: f64 = (1..4).map(|i| k.accel_mps2[i] * k.speed_mean_mps[i] * k.dt_s[i]).sum();
        assert!(work.abs() < 1e-12, "½(v₃² − v₀²) = 0: {work}");
    }

    #[test]
    fn rejects_non_increasing_time() {
        let err = intervals(&[0.0, 1.0, 1.0], &[0.0, 1.0, 2.0]).unwrap_err();
        assert!(err.contains("sample 2"), "{err}");
    }

    #[test]
    fn distance_is_trapezoidal() {
        let k = intervals(&[0.0, 2.0, 4.0], &[0.0, 10.0, 10.0]).unwrap();
        assert_eq!(k.distance_m, vec![0.0, 10.0, 30.0]);
        assert_eq!(k.accel_mps2, vec![0.0, 5.0, 0.0]);
    }
}
