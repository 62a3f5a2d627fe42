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

pub fn run(p: &KinematicsParams, item: &mut ItemData) -> Result<(), StageError> {
    let t = item.f64s(&p.profile, "time_s")?;
    let v = item.f64s(&p.profile, "speed_mps")?;
    let k = intervals(&t, &v).map_err(|m| StageError::Invalid(format!("{}: {m}", p.profile)))?;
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
