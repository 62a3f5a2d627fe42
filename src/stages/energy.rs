//! VT-CPEM backward energy model (Fiori, Ahn & Rakha 2016), paper module 6.
//!
//! Reads  `{profile}.dt_s` (s), `.speed_mean_mps` (m/s), `.accel_mps2` (m/s²),
//!        `.grade` (rise/run, per sample), `.distance_m` (m), `.time_s` (s).
//! Writes `{profile}.f_inertia_n, f_grade_n, f_aero_n, f_rolling_n` (N),
//!        `.p_wheel_w, p_motor_w, p_batt_w` (W), `.energy_wh` (Wh, cumulative),
//!        `.soc` (0–1), `.soc_clamped` (bool), and an [`EnergySummary`].
//!
//! Per interval (row *i* covers (t_{i−1}, t_i], see `kinematics`), with v the
//! interval mean speed and θ = atan of the mean grade of its two samples:
//!
//! ```text
//! F       = m·a + m·g·sinθ + ½·ρ·A_f·C_D·v² + m·g·cosθ·(C2 + C1·v_u)·C_r/1000
//! P_wheel = F·v
//! P_motor = P_wheel / (η_dl·η_m)            if P_wheel ≥ 0  (traction)
//!         = P_wheel · η_rb·η_dl·η_m         if P_wheel < 0  (braking)
//! η_rb    = clamp(exp(−α/|a|), 0, η_rb,max)  for a < 0, and 0 for a ≥ 0
//! P_batt  = (P_motor + P_aux) / η_b          if P_motor + P_aux ≥ 0 (discharge)
//!         = (P_motor + P_aux) · η_b          otherwise (charge)
//! SOC_i   = clamp(SOC_{i−1} − P_batt·dt/(3600·C_Wh), soc_min, soc_max)
//! ```
//!
//! v_u is v in the vehicle file's `c1_speed_unit`. η_rb = 0 for a ≥ 0 follows
//! the paper: regeneration is a function of deceleration only, so a descent at
//! constant speed recovers nothing.
//!
//! Attribution (`aero_wh, rolling_wh, grade_wh, inertia_wh, aux_wh, regen_wh`):
//! in an interval the battery power is linear in the force components once the
//! two efficiency factors f_m (motor branch) and f_b (battery branch) of that
//! interval are fixed: `P_batt = f_b·(f_m·Σ F_k·v + P_aux)`. In traction
//! intervals each force gets `f_b·f_m·F_k·v·dt` (a helping force, e.g. a
//! downhill grade, is negative). In braking intervals the net wheel energy is
//! what regeneration puts back: `regen_wh` = −Σ f_b·f_m·P_wheel·dt ≥ 0. The
//! auxiliary load gets `f_b·P_aux·dt` in every interval. Hence exactly
//! `energy_wh = aero + rolling + grade + inertia + aux − regen`.
//!
//! Climate: with an ambient temperature — the route's (frame `ambient`,
//! optional: from a source's `temperature_c:` or the `weather:` table) or
//! else the vehicle's `ambient_temperature_c` — the vehicle is evaluated as
//! [`Vehicle::at_ambient`] gives it (auxiliaries plus cabin heating or
//! cooling, air density at that temperature), and the summary records
//! `temperature_c` and `hvac_w`.

use polars::prelude::*;
use serde::Deserialize;

use super::kinematics::{default_profile, intervals, Intervals};
use super::{ColumnSpec, DType, StageContext, StageError};
use crate::frames::{Insight, ItemData, AMBIENT};
use crate::vehicle::Vehicle;
use crate::yaml::NodePath;

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnergyParams {
    /// The speed profile (frame) to evaluate; also the `profile` of its output rows.
    pub profile: String,
    /// SOC at departure (0–1).
    pub soc_start: f64,
    /// Lower SOC bound (0–1): SOC is kept at or above it and the hit is reported.
    pub soc_min: f64,
    /// Upper SOC bound (0–1).
    pub soc_max: f64,
}

impl Default for EnergyParams {
    fn default() -> Self {
        EnergyParams { profile: default_profile(), soc_start: 0.95, soc_min: 0.20, soc_max: 0.95 }
    }
}

impl super::Stage for EnergyParams {
    fn scope(&self) -> super::Scope {
        super::Scope::Item
    }

    fn check(&self) -> Vec<(NodePath, String)> {
        let mut errs = Vec::new();
        let r = NodePath::root();
        for (k, v) in [("soc_min", self.soc_min), ("soc_max", self.soc_max), ("soc_start", self.soc_start)] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                errs.push((r.key(k), format!("expected a fraction in [0, 1], found {v}")));
            }
        }
        if !errs.is_empty() {
            return errs;
        }
        if self.soc_min >= self.soc_max {
            errs.push((r.key("soc_min"), format!("soc_min {} must be below soc_max {}", self.soc_min, self.soc_max)));
        } else if !(self.soc_min..=self.soc_max).contains(&self.soc_start) {
            errs.push((
                r.key("soc_start"),
                format!("soc_start {} is outside [soc_min, soc_max] = [{}, {}]", self.soc_start, self.soc_min, self.soc_max),
            ));
        }
        errs
    }

    fn reads(&self) -> Vec<ColumnSpec> {
        let p = &self.profile;
        vec![
            ColumnSpec::f64(p, "time_s", "s"),
            ColumnSpec::f64(p, "dt_s", "s"),
            ColumnSpec::f64(p, "speed_mean_mps", "m/s"),
            ColumnSpec::f64(p, "accel_mps2", "m/s²"),
            ColumnSpec::f64(p, "distance_m", "m"),
            ColumnSpec::f64(p, "grade", "rise/run"),
        ]
    }

    fn writes(&self) -> Vec<ColumnSpec> {
        let p = &self.profile;
        vec![
            ColumnSpec::f64(p, "f_inertia_n", "N"),
            ColumnSpec::f64(p, "f_grade_n", "N"),
            ColumnSpec::f64(p, "f_aero_n", "N"),
            ColumnSpec::f64(p, "f_rolling_n", "N"),
            ColumnSpec::f64(p, "p_wheel_w", "W"),
            ColumnSpec::f64(p, "p_motor_w", "W"),
            ColumnSpec::f64(p, "p_batt_w", "W"),
            ColumnSpec::f64(p, "energy_wh", "Wh"),
            ColumnSpec::f64(p, "soc", "1"),
            ColumnSpec::new(p, "soc_clamped", DType::Bool, "-"),
        ]
    }

    fn run(&self, ctx: &super::StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
        run(self, ctx, item)
    }
}

/// Per-profile totals (defined with the item's frames, which hold them).
pub use crate::frames::EnergySummary;

/// Input slices of one profile, one value per row.
pub struct EnergyInput<'a> {
    pub time_s: &'a [f64],
    pub dt_s: &'a [f64],
    pub speed_mean_mps: &'a [f64],
    pub accel_mps2: &'a [f64],
    pub distance_m: &'a [f64],
    pub grade: &'a [f64],
}

/// Per-row results of [`simulate`].
#[derive(Clone, Debug, Default)]
pub struct EnergyTrace {
    pub f_inertia_n: Vec<f64>,
    pub f_grade_n: Vec<f64>,
    pub f_aero_n: Vec<f64>,
    pub f_rolling_n: Vec<f64>,
    pub p_wheel_w: Vec<f64>,
    pub p_motor_w: Vec<f64>,
    pub p_batt_w: Vec<f64>,
    pub energy_wh: Vec<f64>,
    pub soc: Vec<f64>,
    pub soc_clamped: Vec<bool>,
}

/// The regenerative braking efficiency η_rb for acceleration `a`.
pub fn regen_efficiency(v: &Vehicle, a: f64) -> f64 {
    if a < 0.0 {
        (-v.regen_alpha_mps2 / a.abs()).exp().clamp(0.0, v.regen_eta_max)
    } else {
        0.0
    }
}

/// Run VT-CPEM over one profile.
pub fn simulate(veh: &Vehicle, p: &EnergyParams, x: &EnergyInput<'_>) -> Result<(EnergyTrace, EnergySummary), String> {
    simulate_with(veh, p, x, None)
}

/// Kinematics then VT-CPEM on a speed–time trace, as a `kinematics` and an
/// `energy` stage evaluate a profile; with `aux_off_below_mps`, the
/// auxiliaries are off in the intervals slower than it (standing).
pub fn simulate_trace(
    veh: &Vehicle,
    p: &EnergyParams,
    time_s: &[f64],
    speed_mps: &[f64],
    grade: &[f64],
    aux_off_below_mps: Option<f64>,
) -> Result<(Intervals, EnergyTrace, EnergySummary), String> {
    simulate_on_grid(veh, p, time_s, speed_mps, grade, None, aux_off_below_mps)
}

/// [`simulate_trace`] of a profile on the route's grid (`distance_grid_m`,
/// m, per sample) when given: as the `kinematics` stage does for one, the
/// intervals where the car stands keep the grid's distance
/// ([`super::kinematics::stand_on_grid`]), so standing time (drawn stops)
/// adds time, not distance.
pub fn simulate_on_grid(
    veh: &Vehicle,
    p: &EnergyParams,
    time_s: &[f64],
    speed_mps: &[f64],
    grade: &[f64],
    distance_grid_m: Option<&[f64]>,
    aux_off_below_mps: Option<f64>,
) -> Result<(Intervals, EnergyTrace, EnergySummary), String> {
    let mut k = intervals(time_s, speed_mps)?;
    if let Some(grid) = distance_grid_m {
        super::kinematics::stand_on_grid(&mut k, speed_mps, grid);
    }
    let aux_on: Option<Vec<bool>> = aux_off_below_mps.map(|lim| k.speed_mean_mps.iter().map(|&v| v >= lim).collect());
    let x = EnergyInput {
        time_s,
        dt_s: &k.dt_s,
        speed_mean_mps: &k.speed_mean_mps,
        accel_mps2: &k.accel_mps2,
        distance_m: &k.distance_m,
        grade,
    };
    let (tr, s) = simulate_with(veh, p, &x, aux_on.as_deref())?;
    Ok((k, tr, s))
}

/// [`simulate`] with the auxiliaries switched per interval: off where
/// `aux_on` is false (the attribution's "auxiliaries while standing").
pub fn simulate_with(
    veh: &Vehicle,
    p: &EnergyParams,
    x: &EnergyInput<'_>,
    aux_on: Option<&[bool]>,
) -> Result<(EnergyTrace, EnergySummary), String> {
    let n = x.dt_s.len();
    if aux_on.is_some_and(|m| m.len() != n) {
        return Err(format!("the auxiliary mask has {} rows, dt_s has {n}", aux_on.map_or(0, <[bool]>::len)));
    }
    for (name, len) in [
        ("time_s", x.time_s.len()),
        ("speed_mean_mps", x.speed_mean_mps.len()),
        ("accel_mps2", x.accel_mps2.len()),
        ("distance_m", x.distance_m.len()),
        ("grade", x.grade.len()),
    ] {
        if len != n {
            return Err(format!("column {name} has {len} rows, dt_s has {n}"));
        }
    }
    let m = veh.mass_kg;
    let g = veh.gravity_mps2;
    let aero_k = 0.5 * veh.air_density_kg_m3 * veh.frontal_area_m2 * veh.drag_coefficient;
    let vu = veh.rolling.c1_speed_unit.from_mps();
    let eta_tr = veh.eta_driveline * veh.eta_motor;
    let eta_b = veh.eta_battery;

    let mut tr = EnergyTrace {
        f_inertia_n: Vec::with_capacity(n),
        f_grade_n: Vec::with_capacity(n),
        f_aero_n: Vec::with_capacity(n),
        f_rolling_n: Vec::with_capacity(n),
        p_wheel_w: Vec::with_capacity(n),
        p_motor_w: Vec::with_capacity(n),
        p_batt_w: Vec::with_capacity(n),
        energy_wh: Vec::with_capacity(n),
        soc: Vec::with_capacity(n),
        soc_clamped: Vec::with_capacity(n),
    };
    let mut s = EnergySummary { soc_start: p.soc_start, soc_min: p.soc_start, ..Default::default() };
    let (mut e_j, mut aero_j, mut roll_j, mut grade_j, mut inert_j, mut aux_j, mut regen_j) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    let mut soc = p.soc_start;
    for i in 0..n {
        let (dt, v, a) = (x.dt_s[i], x.speed_mean_mps[i], x.accel_mps2[i]);
        let grade = if i == 0 { x.grade[0] } else { 0.5 * (x.grade[i - 1] + x.grade[i]) };
        if !(dt.is_finite() && v.is_finite() && a.is_finite() && grade.is_finite()) {
            return Err(format!("row {i}: non-finite input (dt {dt}, v {v}, a {a}, grade {grade})"));
        }
        let theta = grade.atan();
        let f_i = m * a;
        let f_g = m * g * theta.sin();
        let f_a = aero_k * v * v;
        let f_r = m * g * theta.cos() * (veh.rolling.c2 + veh.rolling.c1 * v * vu) * veh.rolling.cr / 1000.0;
        let p_wheel = (f_i + f_g + f_a + f_r) * v;
        let f_m = if p_wheel >= 0.0 { 1.0 / eta_tr } else { regen_efficiency(veh, a) * eta_tr };
        let p_motor = p_wheel * f_m;
        let aux_w = if aux_on.is_none_or(|m| m[i]) { veh.aux_power_w } else { 0.0 };
        let p_net = p_motor + aux_w;
        let f_b = if p_net >= 0.0 { 1.0 / eta_b } else { eta_b };
        let p_batt = p_net * f_b;

        e_j += p_batt * dt;
        aux_j += f_b * aux_w * dt;
        if p_wheel >= 0.0 {
            let k = f_b * f_m * v * dt;
            inert_j += k * f_i;
            grade_j += k * f_g;
            aero_j += k * f_a;
            roll_j += k * f_r;
        } else {
            regen_j -= f_b * p_motor * dt;
        }
        let raw = soc - p_batt * dt / (3600.0 * veh.battery_capacity_wh);
        let clamped = raw < p.soc_min || raw > p.soc_max;
        s.soc_hit_min |= raw < p.soc_min;
        s.soc_hit_max |= raw > p.soc_max;
        soc = raw.clamp(p.soc_min, p.soc_max);
        s.soc_min = s.soc_min.min(soc);

        tr.f_inertia_n.push(f_i);
        tr.f_grade_n.push(f_g);
        tr.f_aero_n.push(f_a);
        tr.f_rolling_n.push(f_r);
        tr.p_wheel_w.push(p_wheel);
        tr.p_motor_w.push(p_motor);
        tr.p_batt_w.push(p_batt);
        tr.energy_wh.push(e_j / 3600.0);
        tr.soc.push(soc);
        tr.soc_clamped.push(clamped);
    }
    let wh = |j: f64| j / 3600.0;
    s.distance_km = x.distance_m.last().copied().unwrap_or(0.0) / 1000.0;
    s.duration_s = match (x.time_s.first(), x.time_s.last()) {
        (Some(a), Some(b)) => b - a,
        _ => 0.0,
    };
    s.energy_wh = wh(e_j);
    s.wh_per_km = (s.distance_km > 0.0).then(|| s.energy_wh / s.distance_km);
    s.aero_wh = wh(aero_j);
    s.rolling_wh = wh(roll_j);
    s.grade_wh = wh(grade_j);
    s.inertia_wh = wh(inert_j);
    s.aux_wh = wh(aux_j);
    s.regen_wh = wh(regen_j);
    s.soc_end = soc;
    Ok((tr, s))
}

/// The route's ambient temperature, if it has one (frame [`AMBIENT`]).
pub fn route_temperature(item: &ItemData) -> Result<Option<f64>, StageError> {
    if !item.frames.contains_key(AMBIENT) {
        return Ok(None);
    }
    Ok(item.f64s(AMBIENT, "temperature_c")?.first().copied())
}

pub fn run(p: &EnergyParams, ctx: &StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
    let f = &p.profile;
    let time_s = item.f64s(f, "time_s")?;
    let dt_s = item.f64s(f, "dt_s")?;
    let speed = item.f64s(f, "speed_mean_mps")?;
    let accel = item.f64s(f, "accel_mps2")?;
    let dist = item.f64s(f, "distance_m")?;
    let grade = item.f64s(f, "grade")?;
    let input = EnergyInput { time_s: &time_s, dt_s: &dt_s, speed_mean_mps: &speed, accel_mps2: &accel, distance_m: &dist, grade: &grade };
    let base = ctx.vehicle.ok_or_else(|| StageError::Invalid("the energy stage needs a vehicle".into()))?;
    let vehicle = base.at_ambient(route_temperature(item)?);
    let (tr, mut summary) = simulate(&vehicle, p, &input).map_err(|m| StageError::Invalid(format!("{f}: {m}")))?;
    if let Some(t) = vehicle.ambient_temperature_c {
        summary.insights.insert(Insight::TemperatureC, t);
        summary.insights.insert(Insight::HvacW, vehicle.aux_power_w - base.aux_power_w);
    }
    // A driver stage's profile marks the metres beyond its model's training
    // data (optional column: the PID and recorded profiles have none).
    if let Ok(b) = item.bools(f, "beyond_training") {
        if !b.is_empty() {
            summary.insights.insert(Insight::DriverBeyondTrainingShare, b.iter().filter(|&&x| x).count() as f64 / b.len() as f64);
        }
    }
    item.set_columns(
        f,
        vec![
            Column::new("f_inertia_n".into(), tr.f_inertia_n),
            Column::new("f_grade_n".into(), tr.f_grade_n),
            Column::new("f_aero_n".into(), tr.f_aero_n),
            Column::new("f_rolling_n".into(), tr.f_rolling_n),
            Column::new("p_wheel_w".into(), tr.p_wheel_w),
            Column::new("p_motor_w".into(), tr.p_motor_w),
            Column::new("p_batt_w".into(), tr.p_batt_w),
            Column::new("energy_wh".into(), tr.energy_wh),
            Column::new("soc".into(), tr.soc),
            Column::new("soc_clamped".into(), tr.soc_clamped),
        ],
    )?;
    item.summaries.insert(f.clone(), summary);
    Ok(())
}
