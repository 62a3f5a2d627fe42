//! Energy attribution by cause: what a profile's energy is spent on, in the
//! terms a driver or planner acts on — stops (by what caused them), curves,
//! speeding, driving style, grade, auxiliaries while standing — each defined
//! against a counterfactual profile the engine computes itself.
//!
//! Reads  `P.time_s` (s), `P.speed_mps` (m/s), `P.grade` (rise/run) of the
//!        judged profile `P` (default `predicted`), and on the 1 m grid
//!        `grid.v_track_mps` (m/s), `grid.limit_type` (1–3),
//!        `grid.speed_limit_kph` (km/h), `grid.grade` (rise/run),
//!        `grid.traffic_signal, stop_sign, yield_sign` (bool).
//! Writes no column: on P's summary (its aggregates row) the `cause_*_wh`
//!        columns, `signals_n` and `stops_n` ([`Insight`]).
//!
//! The chain. Each step removes one cause and re-evaluates the energy with
//! the item's vehicle (at the route's temperature, as the energy stage
//! does); a cause's energy is the difference between the profiles before and
//! after its removal, so the parts add up to P's energy exactly:
//!
//! | step | profile                                          | cause            |
//! |------|--------------------------------------------------|------------------|
//! | E0   | P                                                |                  |
//! | E1   | P with the auxiliaries off while standing        | aux_standing = E0 − E1 |
//! | E2   | E1's profile capped at the posted limit          | speeding = E1 − E2 |
//! | E3   | the PID (reference driver) on the same rules     | style = E2 − E3  |
//! | E4   | the PID without the stops at traffic signals     | stop_signal = E3 − E4 |
//! | E5   | … nor at stop signs                              | stop_sign = E4 − E5 |
//! | E6   | … nor at yield signs                             | yield = E5 − E6  |
//! | E7   | … nor at sharp turns at junctions                | junction = E6 − E7 |
//! | E8   | … at the posted limit through curves             | curve = E7 − E8  |
//! | E9   | E8's profile on a flat road                      | grade = E8 − E9  |
//! |      | what is left: cruising at the limits, flat       | base = E9        |
//!
//! From E1 on, every profile runs with the auxiliaries off while standing
//! (interval mean speed below [`STANDING_MPS`]), so that share is counted
//! once. A part can be negative: a driver calmer than the PID has a negative
//! style; a descent recovers energy (negative grade). The removal order is
//! fixed (signals first), so a stop that two causes share is the first's.
//! The PID runs are the pipeline's own `pid` stage's parameters and tables
//! (copied in by the config compiler); the destination stop stays (it is no
//! cause anyone can remove).

use serde::Deserialize;

use super::energy::{route_temperature, simulate_with, EnergyInput, EnergyParams};
use super::features::GRID;
use super::kinematics::intervals;
use super::pid::PidStageParams;
use super::reference::KPH;
use super::{ColumnSpec, DType, Scope, StageContext, StageError};
use crate::dynamics::command::{simulate as pid_simulate, RouteInput};
use crate::dynamics::lut::RequiredDistance;
use crate::frames::{Insight, ItemData};
use crate::vehicle::Vehicle;

/// Below this interval mean speed a car is standing, m/s.
pub const STANDING_MPS: f64 = 0.5;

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
}

/// Battery energy of `t`, Wh; with `aux_standing` false the auxiliaries are
/// off in the intervals where the car stands.
pub fn energy_of(veh: &Vehicle, t: &Trace, aux_standing: bool) -> Result<f64, String> {
    let k = intervals(&t.time_s, &t.speed_mps)?;
    let aux_on: Vec<bool> = k.speed_mean_mps.iter().map(|&v| aux_standing || v >= STANDING_MPS).collect();
    let x = EnergyInput {
        time_s: &t.time_s,
        dt_s: &k.dt_s,
        speed_mean_mps: &k.speed_mean_mps,
        accel_mps2: &k.accel_mps2,
        distance_m: &k.distance_m,
        grade: &t.grade,
    };
    Ok(simulate_with(veh, &EnergyParams::default(), &x, Some(&aux_on))?.1.energy_wh)
}

/// `t` with its speed capped at `limit_mps` (per metre of distance): where
/// it is capped the car covers the same distance slower, so the time base
/// is rebuilt from the distance each interval covers.
pub fn capped(t: &Trace, limit_mps: &[f64]) -> Trace {
    let n = t.time_s.len();
    let lim = |d: f64| limit_mps.get(d.max(0.0) as usize).or(limit_mps.last()).copied().unwrap_or(f64::INFINITY);
    let mut out = Trace { time_s: Vec::with_capacity(n), speed_mps: Vec::with_capacity(n), grade: t.grade.clone() };
    let mut d = 0.0;
    for i in 0..n {
        let v = t.speed_mps[i].min(lim(d));
        if i == 0 {
            out.time_s.push(t.time_s[0]);
        } else {
            let dt = t.time_s[i] - t.time_s[i - 1];
            let vm = 0.5 * (t.speed_mps[i - 1] + t.speed_mps[i]);
            let vm_c = 0.5 * (out.speed_mps[i - 1] + v);
            // The same distance at the capped mean speed; a standing interval keeps its time.
            let dt_c = if vm_c > 1e-9 && vm > 1e-9 { dt * vm / vm_c } else { dt };
            d += vm * dt;
            out.time_s.push(out.time_s[i - 1] + dt_c);
        }
        out.speed_mps.push(v);
    }
    out
}

/// The PID on tracking speeds `track` with stops at `stop`, as the `pid`
/// stage samples it (grade interpolated at the simulated position).
pub fn pid_trace(p: &PidStageParams, lut: &RequiredDistance, track: &[f64], stop: &[bool], grade: &[f64]) -> Result<Trace, String> {
    let r = pid_simulate(&p.pid, lut, &RouteInput { v_track_mps: track, stop }, p.sample_dt_s)?;
    let g_at = |s: f64| {
        if grade.is_empty() {
            return 0.0;
        }
        let i = (s.floor().max(0.0) as usize).min(grade.len() - 1);
        let f = (s - i as f64).clamp(0.0, 1.0);
        let j = (i + 1).min(grade.len() - 1);
        grade[i] + f * (grade[j] - grade[i])
    };
    Ok(Trace {
        time_s: r.series.iter().map(|x| x[0]).collect(),
        speed_mps: r.series.iter().map(|x| x[2]).collect(),
        grade: r.series.iter().map(|x| g_at(x[1])).collect(),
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
    let e2 = energy_of(veh, &capped(judged, &limit), false)?;
    let causes = stop_causes(grid.limit_type, grid.signal, grid.stop_sign, grid.yield_sign);
    let mut stop: Vec<bool> = grid.limit_type.iter().map(|&t| t == 3).collect();
    let mut track = grid.v_track_mps.to_vec();
    let pid_e =
        |track: &[f64], stop: &[bool]| -> Result<f64, String> { energy_of(veh, &pid_trace(p, lut, track, stop, grid.grade)?, false) };
    let mut e = pid_e(&track, &stop)?;
    let mut parts = vec![(Insight::CauseAuxStandingWh, e0 - e1), (Insight::CauseSpeedingWh, e1 - e2), (Insight::CauseStyleWh, e2 - e)];
    for (cause, mask) in [
        (Insight::CauseStopSignalWh, &causes.signal),
        (Insight::CauseStopSignWh, &causes.stop_sign),
        (Insight::CauseYieldWh, &causes.yield_sign),
        (Insight::CauseJunctionWh, &causes.junction),
    ] {
        if !mask.iter().any(|&m| m) {
            parts.push((cause, 0.0));
            continue;
        }
        for (s, &m) in stop.iter_mut().zip(mask) {
            *s &= !m;
        }
        let next = pid_e(&track, &stop)?;
        parts.push((cause, e - next));
        e = next;
    }
    // Curves: track the posted limit where the reference slowed for a curve.
    if track.iter().zip(&limit).any(|(t, l)| t < l) {
        for (t, &l) in track.iter_mut().zip(&limit) {
            *t = t.max(l);
        }
        let next = pid_e(&track, &stop)?;
        parts.push((Insight::CauseCurveWh, e - next));
        e = next;
    } else {
        parts.push((Insight::CauseCurveWh, 0.0));
    }
    let mut flat = pid_trace(p, lut, &track, &stop, grid.grade)?;
    flat.grade.iter_mut().for_each(|g| *g = 0.0);
    let base = energy_of(veh, &flat, false)?;
    parts.push((Insight::CauseGradeWh, e - base));
    parts.push((Insight::CauseBaseWh, base));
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
    let judged = Trace { time_s: item.f64s(f, "time_s")?, speed_mps: item.f64s(f, "speed_mps")?, grade: item.f64s(f, "grade")? };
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
        let sum: f64 = parts.iter().map(|p| p.1).sum();
        assert!((sum - total).abs() < 1e-9, "{sum} vs {total}: {parts:?}");
        // The PID judged against itself has no style and no speeding.
        assert!(part(&parts, Insight::CauseStyleWh).abs() < 1e-3 && part(&parts, Insight::CauseSpeedingWh).abs() < 1e-3, "{parts:?}");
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
        let judged = Trace { time_s: t, speed_mps: v, grade: vec![0.0; n] };
        let (parts, total) = run_on(400, Some(judged));
        assert!(part(&parts, Insight::CauseSpeedingWh) > 0.0, "{parts:?}");
        assert!((parts.iter().map(|p| p.1).sum::<f64>() - total).abs() < 1e-9);
    }

    #[test]
    fn capping_keeps_the_distance() {
        let t: Vec<f64> = (0..11).map(|i| i as f64).collect();
        let tr = Trace { time_s: t, speed_mps: vec![20.0; 11], grade: vec![0.0; 11] };
        let c = capped(&tr, &vec![10.0; 1000]);
        let k = intervals(&c.time_s, &c.speed_mps).unwrap();
        // 200 m at 20 m/s → the first sample at 20, then 10 m/s: ~200 m.
        assert!((k.distance_m.last().unwrap() - 200.0).abs() < 6.0, "{:?}", k.distance_m.last());
        assert!(c.time_s.last().unwrap() > &19.0);
    }
}
