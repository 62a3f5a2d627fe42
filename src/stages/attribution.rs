//! Energy attribution by cause: what a profile's energy is spent on, in the
//! terms a driver or planner acts on — stops (by what caused them), curves,
//! speeding, driving style, grade, auxiliaries while standing — each defined
//! against a counterfactual profile the engine computes itself.
//!
//! Reads  `P.time_s` (s), `P.speed_mps` (m/s), `P.grade` (rise/run) of the
//!        judged profile `P` (default `predicted`; a profile on the grid
//!        also `P.distance_grid_m`, m, where it has it: see
//!        [`Trace::grid_m`]), and on the 1 m grid
//!        `grid.v_track_mps` (m/s), `grid.limit_type` (1–3),
//!        `grid.speed_limit_kph` (km/h), `grid.grade` (rise/run),
//!        `grid.traffic_signal, stop_sign, yield_sign` (bool).
//! Writes no column: on P's summary (its aggregates row) the `cause_*_wh`
//!        columns, `signals_n` and `stops_n` ([`Insight`]).
//!
//! The chain. Each step removes one cause from the profile and evaluates
//! the energy again with the item's vehicle (at the route's temperature, as
//! the energy stage does); a cause's energy is the difference before and
//! after its removal, so the parts add up to P's energy exactly:
//!
//! | step | profile                                                | cause                  |
//! |------|--------------------------------------------------------|------------------------|
//! | E0   | P                                                      |                        |
//! | E1   | P with the auxiliaries off while standing              | aux_standing = E0 − E1 |
//! | E2   | E1's profile capped at the posted limit                | speeding = E1 − E2     |
//! | E3   | … its slowdowns at traffic signals filled              | stop_signal = E2 − E3  |
//! | E4   | … at stop signs                                        | stop_sign = E3 − E4    |
//! | E5   | … at yield signs                                       | yield = E4 − E5        |
//! | E6   | … at sharp junction turns                              | junction = E5 − E6     |
//! | E7   | … in curves                                            | curve = E6 − E7        |
//! | E8   | the PID at the posted limits, no stops, no curves      | style = E7 − E8        |
//! | E9   | E8's profile on a flat road                            | grade = E8 − E9        |
//! |      | what is left: cruising at the limits, flat             | base = E9              |
//!
//! Beside the parts (not in the sum): `grade_recovered_wh`, how much of the
//! energy E8 spends climbing (the grade force's share of its traction, see
//! [`climb_of`]) the descents give back, so that net grade = climbing −
//! recovered.
//!
//! *Filling a slowdown* ([`fill_dips`]): around the metre of a cause, the
//! profile's dip — from the speed peak before it to the peak after it,
//! within [`DIP_REACH_M`] — is raised to the lower of the two peaks and the
//! time base rebuilt over the same distances (standing time there goes). So
//! a stop costs what the driver actually did there: a learned driver who
//! rolls through a green signal costs little, one who brakes to 0 and waits
//! costs the braking loss, the pull-away and the waiting auxiliaries; a
//! signal the profile passes at speed costs nothing. Style is what is left
//! of the driver's dynamics against the reference driver (the PID) cruising
//! at the limits; for the PID profile itself it is the small residue of
//! filling against the PID rerun without stops.
//!
//! From E1 on, every profile runs with the auxiliaries off while standing
//! (interval mean speed below [`STANDING_MPS`]), so that share is counted
//! once. A part can be negative: a driver smoother than the PID has a
//! negative style; a descent recovers energy (negative grade). The removal
//! order is fixed (signals first), so a slowdown two causes share is the
//! first's. The reference run is the pipeline's own `pid` stage's
//! parameters and tables (copied in by the config compiler).

use serde::Deserialize;

use super::energy::{route_temperature, simulate_on_grid, EnergyParams, EnergySummary, EnergyTrace};
use super::features::GRID;
use super::kinematics::Intervals;
use super::pid::{grade_at, PidStageParams};
use super::reference::KPH;
use super::{ColumnSpec, DType, Scope, StageContext, StageError};
use crate::dynamics::command::{simulate as pid_simulate, RouteInput};
use crate::dynamics::lut::RequiredDistance;
use crate::frames::{Insight, ItemData};
use crate::vehicle::Vehicle;

/// Below this interval mean speed a car is standing, m/s.
pub const STANDING_MPS: f64 = 0.5;
/// A profile on the grid covers a metre at no less than this (the driver
/// stage's default `v_floor_mps`): what [`retimed`] takes as the time of
/// covering it, the rest of an interval being standing, m/s.
const GRID_FLOOR_MPS: f64 = 0.1;
/// How far before and after a cause's metre its slowdown is looked for, m.
pub const DIP_REACH_M: f64 = 250.0;
/// A speed rise smaller than this inside a slowdown (the model's ripple)
/// does not end it, m/s.
const DIP_RIPPLE_MPS: f64 = 0.5;

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AttributionParams {
    /// The profile whose energy is attributed (a frame with `time_s`,
    /// `speed_mps`, `grade`, evaluated by an `energy` stage upstream).
    pub profile: String,
    /// The pipeline's `pid` stage parameters (not a key: the config compiler
    /// copies them in, so the counterfactuals are the pipeline's own PID).
    #[serde(skip)]
    pub pid: PidStageParams,
}

impl Default for AttributionParams {
    fn default() -> Self {
        AttributionParams { profile: "predicted".into(), pid: PidStageParams::default() }
    }
}

impl super::Stage for AttributionParams {
    fn scope(&self) -> Scope {
        Scope::Item
    }

    fn reads(&self) -> Vec<ColumnSpec> {
        let p = &self.profile;
        vec![
            ColumnSpec::f64(p, "time_s", "s"),
            ColumnSpec::f64(p, "speed_mps", "m/s"),
            ColumnSpec::f64(p, "grade", "rise/run"),
            ColumnSpec::f64(GRID, "v_track_mps", "m/s"),
            ColumnSpec::new(GRID, "limit_type", DType::I64, "1-3"),
            ColumnSpec::f64(GRID, "speed_limit_kph", "km/h"),
            ColumnSpec::f64(GRID, "grade", "rise/run"),
            ColumnSpec::new(GRID, "traffic_signal", DType::Bool, "-"),
            ColumnSpec::new(GRID, "stop_sign", DType::Bool, "-"),
            ColumnSpec::new(GRID, "yield_sign", DType::Bool, "-"),
        ]
    }

    fn writes(&self) -> Vec<ColumnSpec> {
        Vec::new()
    }

    fn run(&self, ctx: &StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
        run(self, ctx, item)
    }
}

/// A speed–time profile with its grade per sample.
#[derive(Clone, Debug, Default)]
pub struct Trace {
    pub time_s: Vec<f64>,
    pub speed_mps: Vec<f64>,
    pub grade: Vec<f64>,
    /// Each sample's distance on the route's 1 m grid, m, for a profile on
    /// the grid (`P.distance_grid_m`), whose time base may hold standing
    /// (the driver's drawn stops): its distances are the grid's, as the
    /// `kinematics` stage takes them. Integrating v̄·dt instead drives on at
    /// half the speed of the metre before a stop for the whole wait, ~17 m
    /// per 20 s stop, so every later metre's limit and cause were looked up
    /// that far ahead and the wait was not standing. `None` for a trace
    /// sampled in time (the PID's).
    pub grid_m: Option<Vec<f64>>,
}

/// Battery energy of `t`, Wh; with `aux_standing` false the auxiliaries are
/// off in the intervals where the car stands.
pub fn energy_of(veh: &Vehicle, t: &Trace, aux_standing: bool) -> Result<f64, String> {
    Ok(evaluate(veh, t, &EnergyParams::default(), aux_standing)?.2.energy_wh)
}

/// VT-CPEM on `t` as the kinematics and energy stages evaluate a profile;
/// with `aux_standing` false the auxiliaries are off while standing.
pub fn evaluate(veh: &Vehicle, t: &Trace, p: &EnergyParams, aux_standing: bool) -> Result<(Intervals, EnergyTrace, EnergySummary), String> {
    simulate_on_grid(veh, p, &t.time_s, &t.speed_mps, &t.grade, t.grid_m.as_deref(), (!aux_standing).then_some(STANDING_MPS))
}

/// The battery energy spent lifting the car on the climbs of `t`, Wh: the
/// grade force's share of the traction intervals where it opposes motion
/// (the energy stage's `grade_wh` split, its positive part). With the net
/// grade energy it gives what the descents give back.
pub fn climb_of(veh: &Vehicle, t: &Trace) -> Result<f64, String> {
    let (k, tr, _) = evaluate(veh, t, &EnergyParams::default(), false)?;
    let f_m = 1.0 / (veh.eta_driveline * veh.eta_motor);
    let mut j = 0.0;
    for i in 0..k.dt_s.len() {
        if tr.p_wheel_w[i] >= 0.0 && tr.f_grade_n[i] > 0.0 {
            let f_b = if tr.p_batt_w[i] >= 0.0 { 1.0 / veh.eta_battery } else { veh.eta_battery };
            j += f_b * f_m * tr.f_grade_n[i] * k.speed_mean_mps[i] * k.dt_s[i];
        }
    }
    Ok(j / 3600.0)
}

/// `t` with new speeds `v` on the same samples: each interval covers the
/// distance it covered before at its new mean speed, so the time base is
/// rebuilt (an interval that stood still keeps its time). On the grid an
/// interval whose speeds did not change keeps its time exactly, and one
/// that changed covers its metre at the new mean speed, keeping the
/// standing in it only while the car still stops there.
pub fn retimed(t: &Trace, v: Vec<f64>) -> Trace {
    let n = t.time_s.len();
    let mut time_s = Vec::with_capacity(n);
    for i in 0..n {
        if i == 0 {
            time_s.push(t.time_s[0]);
            continue;
        }
        let dt = t.time_s[i] - t.time_s[i - 1];
        let vm = 0.5 * (t.speed_mps[i - 1] + t.speed_mps[i]);
        let vm_new = 0.5 * (v[i - 1] + v[i]);
        let dt_new = match &t.grid_m {
            Some(_) if v[i - 1] == t.speed_mps[i - 1] && v[i] == t.speed_mps[i] => dt,
            Some(g) => {
                // Covering the metre takes Δs / v̄ at the floor the driver
                // stage's time base has; the rest of the interval stood.
                let ds = g[i] - g[i - 1];
                let standing = (dt - ds / vm.max(GRID_FLOOR_MPS)).max(0.0);
                ds / vm_new.max(GRID_FLOOR_MPS) + if v[i - 1].min(v[i]) < STANDING_MPS { standing } else { 0.0 }
            }
            None if vm_new > 1e-9 && vm * dt > 1e-9 => vm * dt / vm_new,
            None => dt,
        };
        time_s.push(time_s[i - 1] + dt_new);
    }
    Trace { time_s, speed_mps: v, grade: t.grade.clone(), grid_m: t.grid_m.clone() }
}

/// Distance travelled at each sample of `t`, m (on the grid, the grid's).
fn odometer(t: &Trace) -> Vec<f64> {
    if let Some(g) = &t.grid_m {
        return g.clone();
    }
    let mut d = vec![0.0; t.time_s.len()];
    for i in 1..d.len() {
        d[i] = d[i - 1] + 0.5 * (t.speed_mps[i - 1] + t.speed_mps[i]) * (t.time_s[i] - t.time_s[i - 1]);
    }
    d
}

/// `t` with its speed capped at `limit_mps` (per metre of distance).
pub fn capped(t: &Trace, limit_mps: &[f64]) -> Trace {
    let d = odometer(t);
    let lim = |d: f64| limit_mps.get(d.max(0.0) as usize).or(limit_mps.last()).copied().unwrap_or(f64::INFINITY);
    let v = t.speed_mps.iter().zip(&d).map(|(&v, &d)| v.min(lim(d))).collect();
    retimed(t, v)
}

/// `t` with the slowdown around each of `metres` filled (see the module
/// doc): from the sample nearest the metre, outwards while the speed keeps
/// rising (ripples below [`DIP_RIPPLE_MPS`] aside) up to [`DIP_REACH_M`],
/// to the peak on each side; inside, the speed is raised to the lower peak.
pub fn fill_dips(t: &Trace, metres: &[usize]) -> Trace {
    let d = odometer(t);
    let v = &t.speed_mps;
    let n = v.len();
    let mut out = v.clone();
    for &m in metres {
        let m = m as f64;
        if n < 3 || m <= d[0] || m >= d[n - 1] {
            continue;
        }
        let c = d.partition_point(|&x| x < m).min(n - 1);
        // The slowest sample near the metre, then the peaks either side of it.
        let near = |i: usize| (d[i] - m).abs() <= 30.0;
        let lo = (0..n).filter(|&i| near(i)).min_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap_or(c);
        let peak = |step: isize| {
            let (mut i, mut best) = (lo, lo);
            loop {
                let j = i as isize + step;
                if j < 0 || j as usize >= n || (d[j as usize] - d[lo]).abs() > DIP_REACH_M {
                    break;
                }
                let j = j as usize;
                if v[j] + DIP_RIPPLE_MPS < v[best] {
                    break;
                }
                if v[j] >= v[best] {
                    best = j;
                }
                i = j;
            }
            best
        };
        let (a, b) = (peak(-1), peak(1));
        let level = v[a].min(v[b]);
        for x in &mut out[a..=b] {
            *x = x.max(level);
        }
    }
    retimed(t, out)
}

/// The PID on tracking speeds `track` with stops at `stop`, as the `pid`
/// stage samples it (grade interpolated at the simulated position).
pub fn pid_trace(p: &PidStageParams, lut: &RequiredDistance, track: &[f64], stop: &[bool], grade: &[f64]) -> Result<Trace, String> {
    let r = pid_simulate(&p.pid, lut, &RouteInput { v_track_mps: track, stop }, p.sample_dt_s)?;
    Ok(Trace {
        time_s: r.series.iter().map(|x| x[0]).collect(),
        speed_mps: r.series.iter().map(|x| x[2]).collect(),
        grade: r.series.iter().map(|x| grade_at(grade, x[1])).collect(),
        grid_m: None,
    })
}

/// The route's stops by cause: masks over the metres of limit type 3.
pub struct StopCauses {
    pub signal: Vec<bool>,
    pub stop_sign: Vec<bool>,
    pub yield_sign: Vec<bool>,
    pub junction: Vec<bool>,
}

pub fn stop_causes(limit_type: &[i64], signal: &[bool], stop_sign: &[bool], yield_sign: &[bool]) -> StopCauses {
    let n = limit_type.len();
    let mut c = StopCauses { signal: vec![false; n], stop_sign: vec![false; n], yield_sign: vec![false; n], junction: vec![false; n] };
    for i in 0..n {
        if limit_type[i] != 3 {
            continue;
        }
        if signal[i] {
            c.signal[i] = true;
        } else if stop_sign[i] {
            c.stop_sign[i] = true;
        } else if yield_sign[i] {
            c.yield_sign[i] = true;
        } else {
            c.junction[i] = true;
        }
    }
    c
}

/// Times the speed falls below [`STANDING_MPS`] from above.
fn stops_in(v: &[f64]) -> usize {
    v.windows(2).filter(|w| w[0] >= STANDING_MPS && w[1] < STANDING_MPS).count()
}

/// Metres where each run of `mask` starts.
fn starts(mask: &[bool]) -> Vec<usize> {
    (0..mask.len()).filter(|&i| mask[i] && (i == 0 || !mask[i - 1])).collect()
}

/// The metre of lowest tracking speed of each curve stretch (limit type 2).
fn curve_metres(limit_type: &[i64], track: &[f64]) -> Vec<usize> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < limit_type.len() {
        if limit_type[i] != 2 {
            i += 1;
            continue;
        }
        let s = i;
        while i < limit_type.len() && limit_type[i] == 2 {
            i += 1;
        }
        out.push((s..i).min_by(|&a, &b| track[a].total_cmp(&track[b])).unwrap_or(s));
    }
    out
}

/// The attribution of one profile: `(cause, Wh)` in the chain's order, and
/// the total they add up to.
pub fn attribute(
    veh: &Vehicle,
    p: &PidStageParams,
    lut: &RequiredDistance,
    judged: &Trace,
    grid: &GridRules<'_>,
) -> Result<(Vec<(Insight, f64)>, f64), String> {
    let e0 = energy_of(veh, judged, true)?;
    let e1 = energy_of(veh, judged, false)?;
    let limit: Vec<f64> = grid.speed_limit_kph.iter().map(|&k| k.max(0.0) * KPH).collect();
    let mut tr = capped(judged, &limit);
    let mut e = energy_of(veh, &tr, false)?;
    let mut parts = vec![(Insight::CauseAuxStandingWh, e0 - e1), (Insight::CauseSpeedingWh, e1 - e)];
    let causes = stop_causes(grid.limit_type, grid.signal, grid.stop_sign, grid.yield_sign);
    for (cause, metres) in [
        (Insight::CauseStopSignalWh, starts(&causes.signal)),
        (Insight::CauseStopSignWh, starts(&causes.stop_sign)),
        (Insight::CauseYieldWh, starts(&causes.yield_sign)),
        (Insight::CauseJunctionWh, starts(&causes.junction)),
        (Insight::CauseCurveWh, curve_metres(grid.limit_type, grid.v_track_mps)),
    ] {
        if metres.is_empty() {
            parts.push((cause, 0.0));
            continue;
        }
        tr = fill_dips(&tr, &metres);
        let next = energy_of(veh, &tr, false)?;
        parts.push((cause, e - next));
        e = next;
    }
    // The reference driver at the limits, with no stop but the destination.
    let track: Vec<f64> = grid.v_track_mps.iter().zip(&limit).map(|(t, l)| t.max(*l)).collect();
    let mut cruise = pid_trace(p, lut, &track, &vec![false; track.len()], grid.grade)?;
    let e_ref = energy_of(veh, &cruise, false)?;
    let climb = climb_of(veh, &cruise)?;
    parts.push((Insight::CauseStyleWh, e - e_ref));
    cruise.grade.iter_mut().for_each(|g| *g = 0.0);
    let base = energy_of(veh, &cruise, false)?;
    parts.push((Insight::CauseGradeWh, e_ref - base));
    parts.push((Insight::CauseBaseWh, base));
    // Not a part (the sum holds without it): of the climbing energy, what
    // the descents gave back — climbing minus the net grade energy.
    parts.push((Insight::GradeRecoveredWh, climb - (e_ref - base)));
    Ok((parts, e0))
}

/// The grid columns the counterfactuals are built from.
pub struct GridRules<'a> {
    pub v_track_mps: &'a [f64],
    pub limit_type: &'a [i64],
    pub speed_limit_kph: &'a [f64],
    pub grade: &'a [f64],
    pub signal: &'a [bool],
    pub stop_sign: &'a [bool],
    pub yield_sign: &'a [bool],
}

pub fn run(p: &AttributionParams, ctx: &StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
    let f = &p.profile;
    // A profile on the grid (the driver stage's) keeps the grid's distances.
    let judged = Trace {
        time_s: item.f64s(f, "time_s")?,
        speed_mps: item.f64s(f, "speed_mps")?,
        grade: item.f64s(f, "grade")?,
        grid_m: item.f64s(f, "distance_grid_m").ok(),
    };
    let (track, ty, limit, grade) =
        (item.f64s(GRID, "v_track_mps")?, item.i64s(GRID, "limit_type")?, item.f64s(GRID, "speed_limit_kph")?, item.f64s(GRID, "grade")?);
    let (signal, stop_sign, yield_sign) =
        (item.bools(GRID, "traffic_signal")?, item.bools(GRID, "stop_sign")?, item.bools(GRID, "yield_sign")?);
    let grid = GridRules {
        v_track_mps: &track,
        limit_type: &ty,
        speed_limit_kph: &limit,
        grade: &grade,
        signal: &signal,
        stop_sign: &stop_sign,
        yield_sign: &yield_sign,
    };
    let veh = ctx
        .vehicle
        .ok_or_else(|| StageError::Invalid("the attribution stage needs a vehicle".into()))?
        .at_ambient(route_temperature(item)?);
    let lut = ctx.pid_tables.get(&RequiredDistance::key(&p.pid.pid)).ok_or_else(|| {
        StageError::Invalid("internal error (please report): no required-distance table was built for the attribution's PID".into())
    })?;
    let (parts, _) = attribute(&veh, &p.pid, lut, &judged, &grid).map_err(|m| StageError::Invalid(format!("attribution of `{f}`: {m}")))?;
    let signals_n = crate::driver::stops::signal_metres(&signal).len() as f64;
    let stops_n = stops_in(&judged.speed_mps) as f64;
    let s = item.summaries.get_mut(f).ok_or_else(|| {
        StageError::Invalid(format!("no energy summary of profile `{f}`: the attribution stage needs an energy stage for it upstream"))
    })?;
    s.insights.extend(parts);
    s.insights.insert(Insight::SignalsN, signals_n);
    s.insights.insert(Insight::StopsN, stops_n);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vehicle::preset_text;

    fn leaf() -> Vehicle {
        serde_norway::from_str(preset_text("nissan_leaf_2016").unwrap()).unwrap()
    }

    /// A 2 km flat road at 50 km/h with a signal every `every` m, a curve
    /// (30 km/h) over 1200–1300 m and a 2 % climb over 1500–1800 m.
    fn road(every: usize) -> (Vec<f64>, Vec<i64>, Vec<f64>, Vec<f64>, Vec<bool>) {
        let n = 2000;
        let limit = vec![50.0; n];
        let mut track = vec![50.0 * KPH; n];
        let mut ty = vec![1i64; n];
        let mut grade = vec![0.0; n];
        let mut signal = vec![false; n];
        for i in 1200..1300 {
            track[i] = 30.0 * KPH;
            ty[i] = 2;
        }
        for g in &mut grade[1500..1800] {
            *g = 0.02;
        }
        for i in (every..n - 100).step_by(every) {
            signal[i] = true;
            ty[i] = 3;
        }
        (track, ty, limit, grade, signal)
    }

    fn run_on(every: usize, judged: Option<Trace>) -> (Vec<(Insight, f64)>, f64) {
        let (track, ty, limit, grade, signal) = road(every);
        let none = vec![false; track.len()];
        let grid = GridRules {
            v_track_mps: &track,
            limit_type: &ty,
            speed_limit_kph: &limit,
            grade: &grade,
            signal: &signal,
            stop_sign: &none,
            yield_sign: &none,
        };
        let p = PidStageParams::default();
        let lut = RequiredDistance::build(&p.pid);
        let stop: Vec<bool> = ty.iter().map(|&t| t == 3).collect();
        let judged = judged.unwrap_or_else(|| pid_trace(&p, &lut, &track, &stop, &grade).unwrap());
        attribute(&leaf(), &p, &lut, &judged, &grid).unwrap()
    }

    fn part(parts: &[(Insight, f64)], k: Insight) -> f64 {
        parts.iter().find(|p| p.0 == k).unwrap().1
    }

    #[test]
    fn the_parts_add_up_to_the_profile_energy() {
        let (parts, total) = run_on(400, None);
        let sum: f64 = parts.iter().filter(|p| p.0.column().starts_with("cause_")).map(|p| p.1).sum();
        assert!((sum - total).abs() < 1e-9, "{sum} vs {total}: {parts:?}");
        // The PID judged against itself: no speeding, and a style that is
        // only the residue of filling its stops against rerunning it without.
        let stops = part(&parts, Insight::CauseStopSignalWh);
        assert!(part(&parts, Insight::CauseSpeedingWh).abs() < 1e-3, "{parts:?}");
        assert!(part(&parts, Insight::CauseStyleWh).abs() < 0.2 * stops, "{parts:?}");
        // The climb over 1500–1800 m is not given back (no descent).
        assert!(part(&parts, Insight::GradeRecoveredWh).abs() < 0.02 * part(&parts, Insight::CauseGradeWh), "{parts:?}");
        for k in [Insight::CauseStopSignalWh, Insight::CauseCurveWh, Insight::CauseGradeWh, Insight::CauseBaseWh] {
            assert!(part(&parts, k) > 0.0, "{k:?}: {parts:?}");
        }
        assert_eq!(part(&parts, Insight::CauseStopSignWh), 0.0);
    }

    #[test]
    fn more_stops_cost_more_stop_energy() {
        let few = part(&run_on(600, None).0, Insight::CauseStopSignalWh);
        let many = part(&run_on(200, None).0, Insight::CauseStopSignalWh);
        assert!(many > 2.0 * few && few > 0.0, "{few} Wh with 3 signals, {many} Wh with 9");
    }

    #[test]
    fn speeding_is_the_energy_above_the_limit() {
        // A driver at 60 km/h on a 50 km/h road, no stops.
        let n = 400;
        let t: Vec<f64> = (0..n).map(|i| i as f64 * 0.5).collect();
        let v: Vec<f64> = (0..n).map(|i| (i as f64 * 0.5 * 2.0).min(60.0 * KPH)).collect();
        let judged = Trace { time_s: t, speed_mps: v, grade: vec![0.0; n], grid_m: None };
        let (parts, total) = run_on(400, Some(judged));
        assert!(part(&parts, Insight::CauseSpeedingWh) > 0.0, "{parts:?}");
        assert!((parts.iter().filter(|p| p.0.column().starts_with("cause_")).map(|p| p.1).sum::<f64>() - total).abs() < 1e-9);
    }

    #[test]
    fn a_signal_passed_at_speed_costs_nothing_and_a_stop_there_does() {
        // 1 km at 12 m/s, with or without a stop at metre 500.
        let trip = |stop: bool| {
            let v: Vec<f64> = (0..=1000)
                .map(|m| if stop { (2.0 * 1.5 * (m as f64 - 500.0).abs()).sqrt().min(12.0) } else { 12.0 })
                .map(|x: f64| x.max(0.1))
                .collect();
            let d: Vec<f64> = (0..=1000).map(|m| m as f64).collect();
            let (_, t) = crate::stages::driver::time_with_standing(&d, &v, &vec![0.0; 1001], 0.1);
            Trace { time_s: t, speed_mps: v, grade: vec![0.0; 1001], grid_m: None }
        };
        let veh = leaf();
        for stop in [false, true] {
            let tr = trip(stop);
            let filled = fill_dips(&tr, &[500]);
            assert!(filled.speed_mps.iter().all(|&x| (x - 12.0).abs() < 1e-9), "stop {stop}: not filled to the peaks");
            let cost = energy_of(&veh, &tr, false).unwrap() - energy_of(&veh, &filled, false).unwrap();
            if stop {
                assert!(cost > 5.0 && filled.time_s[1000] < tr.time_s[1000], "a stop costs {cost} Wh");
            } else {
                assert!(cost.abs() < 1e-9, "a pass costs {cost} Wh");
            }
        }
    }

    #[test]
    fn a_descent_gives_back_part_of_the_climb() {
        // 12 m/s over 1 km up at 3 % then 1 km down at 3 %.
        let n = 170;
        let t: Vec<f64> = (0..n).map(|i| i as f64).collect();
        let mut v = vec![12.0; n];
        v[0] = 0.0;
        v[1] = 6.0;
        let grade: Vec<f64> = (0..n).map(|i| if (i as f64) * 12.0 < 1000.0 { 0.03 } else { -0.03 }).collect();
        let hill = Trace { time_s: t.clone(), speed_mps: v.clone(), grade, grid_m: None };
        let flat = Trace { time_s: t, speed_mps: v, grade: vec![0.0; n], grid_m: None };
        let veh = leaf();
        let climb = climb_of(&veh, &hill).unwrap();
        let net = energy_of(&veh, &hill, false).unwrap() - energy_of(&veh, &flat, false).unwrap();
        let recovered = climb - net;
        // Lifting 1521 kg by 30 m is 124 Wh at the wheels, more at the battery.
        assert!(climb > 124.0 && recovered > 0.3 * climb && recovered < climb, "climb {climb}, net {net}");
    }

    /// A profile on the grid with drawn stops (the driver stage's): each
    /// stop stands 20 s at the signal. On the grid that wait is standing —
    /// the auxiliaries' share is the waits' — and the parts still add up to
    /// the energy the kinematics and energy stages give it; without the
    /// grid, v̄·dt had the car creep ~20 m through each wait at 1 m/s, not
    /// standing at all, and every later metre out of place.
    #[test]
    fn drawn_stops_on_the_grid_stand_and_add_up() {
        use crate::driver::stops::{apply, StopBehaviour};
        let (track, _, _, grade, signal) = road(400);
        let n = track.len();
        let grid_m: Vec<f64> = (0..n).map(|i| i as f64).collect();
        let mut v: Vec<f64> =
            (0..n).map(|i| (track[i]).min((2.0 * 1.5 * i as f64).sqrt()).min((2.0 * 1.5 * (n - 1 - i) as f64).sqrt())).collect();
        let signals = crate::driver::stops::signal_metres(&signal);
        let b = StopBehaviour::new(0, 1.0, 1.5, 1.2, 20.0);
        let (standing, stopped) = apply(&mut v, &signals, &b, 1);
        assert_eq!(stopped, signals.len());
        let (_, time_s) = crate::stages::driver::time_with_standing(&grid_m, &v, &standing, 0.1);
        let judged = Trace { time_s, speed_mps: v, grade: grade.clone(), grid_m: Some(grid_m) };
        let veh = leaf();
        let (parts, total) = run_on(400, Some(judged.clone()));
        let sum: f64 = parts.iter().filter(|p| p.0.column().starts_with("cause_")).map(|p| p.1).sum();
        assert!((sum - total).abs() < 1e-9, "{sum} vs {total}");
        // The distance is the grid's (the demo test checks the parts against
        // the energy stage's energy itself).
        let stage =
            simulate_on_grid(&veh, &EnergyParams::default(), &judged.time_s, &judged.speed_mps, &grade, judged.grid_m.as_deref(), None)
                .unwrap()
                .2;
        assert!((stage.energy_wh - total).abs() < 1e-9 && (stage.distance_km - 1.999).abs() < 1e-9, "{stage:?} vs {total}");
        // The waits' auxiliaries, at the battery.
        let waits = signals.len() as f64 * 20.0 * veh.aux_power_w / veh.eta_battery / 3600.0;
        let aux = part(&parts, Insight::CauseAuxStandingWh);
        assert!(aux > waits && aux < 1.1 * waits, "aux while standing {aux} Wh, the waits' {waits} Wh");
        // The stops themselves (braking, pulling away) are the signals'.
        assert!(part(&parts, Insight::CauseStopSignalWh) > 0.0, "{parts:?}");
        // Retimed on the grid: capping above every speed changes nothing,
        // the waits included; filling the slowdowns at the signals takes
        // the waits out of the time base with the braking.
        let c = capped(&judged, &vec![100.0; n]);
        assert_eq!(c.time_s, judged.time_s);
        let f = fill_dips(&judged, &signals);
        let lost = judged.time_s[n - 1] - f.time_s[n - 1];
        assert!(lost > 20.0 * signals.len() as f64 && lost < 40.0 * signals.len() as f64, "{lost} s");
        // Without the grid the waits are a crawl, not standing.
        let (parts, _) = run_on(400, Some(Trace { grid_m: None, ..judged }));
        assert!(part(&parts, Insight::CauseAuxStandingWh) < 0.5 * waits, "{parts:?}");
    }

    #[test]
    fn capping_keeps_the_distance() {
        let t: Vec<f64> = (0..11).map(|i| i as f64).collect();
        let tr = Trace { time_s: t, speed_mps: vec![20.0; 11], grade: vec![0.0; 11], grid_m: None };
        let c = capped(&tr, &vec![10.0; 1000]);
        let k = crate::stages::kinematics::intervals(&c.time_s, &c.speed_mps).unwrap();
        // 200 m at 20 m/s → the first sample at 20, then 10 m/s: ~200 m.
        assert!((k.distance_m.last().unwrap() - 200.0).abs() < 6.0, "{:?}", k.distance_m.last());
        assert!(c.time_s.last().unwrap() > &19.0);
    }
}
