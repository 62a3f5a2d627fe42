//! The command-velocity generator and the simulation of a whole route.
//!
//! Three states, as in the paper:
//! * **speed-limit tracking** — `v_c` is the tracking speed at the current
//!   metre (type 1 limit or type 2 curve speed, at least `v_min`);
//! * **curve tracking** — a lower speed `v_t` begins at `s_f` (a curve or a
//!   lower limit): `v_c = v_f − |(v_f − v_aim)·tanh(k·s_r/(s_f − s))|`, with
//!   `v_f` the speed and `s_r` the remaining distance when the state was
//!   entered (with v_t = 0 this is the paper's law `v_f − |v_f·tanh(…)|`);
//! * **stop tracking** — the same law toward 0 at the stop, then `v_c = 0`
//!   until the vehicle halts. A halt within `stop_tolerance_m` before the stop
//!   consumes it; a vehicle that halted short drives on and stops again.
//!
//! An event is entered when its remaining distance falls to the required
//! distance from the look-up table (`lut`); events are looked for within the
//! worst-case stopping horizon. The destination is a stop, and the vehicle
//! starts at rest, unless [`Ends`] say otherwise: a piece cut out of a
//! longer recorded drive starts and ends moving, and a PID that starts from
//! rest and brakes to a stop there adds energy no driver spent.

use super::controller::{step, State};
use super::lut::{aim, law, RequiredDistance, AIM_MARGIN_MPS};
use super::PidParams;

/// Something ahead that needs a lower speed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Event {
    /// Metre where the lower speed must hold.
    pub s_m: f64,
    /// Target speed there (0 for a stop).
    pub v_t: f64,
    pub stop: bool,
}

/// Per-metre route input of the simulation.
pub struct RouteInput<'a> {
    /// Tracking speed per metre (type 1/2 speed, m/s).
    pub v_track_mps: &'a [f64],
    /// Type-3 (stop) flag per metre.
    pub stop: &'a [bool],
}

/// How a route begins and ends.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ends {
    /// Speed at metre 0, m/s (0: from rest).
    pub v_start_mps: f64,
    /// `true`: the destination is a stop. `false`: the route ends moving,
    /// at the tracking speed there, and the simulation ends when the vehicle
    /// passes the last metre. Not at a recorded end speed: that is the
    /// driver's, and the PID is the profile that does not depend on one.
    pub stop_at_end: bool,
}

impl Ends {
    /// A route driven from rest to a stop at its destination.
    pub const AT_REST: Ends = Ends { v_start_mps: 0.0, stop_at_end: true };

    /// The ends of a recorded drive with speed `v` on the grid: a moving end
    /// (above `moving_mps`) is kept as it is, a slower one is a rest.
    pub fn of_recorded(v: &[f64], moving_mps: f64) -> Ends {
        let (first, last) = (v.first().copied().unwrap_or(0.0), v.last().copied().unwrap_or(0.0));
        // NaN counts as a rest at either end.
        Ends { v_start_mps: if first > moving_mps { first } else { 0.0 }, stop_at_end: last.is_nan() || last <= moving_mps }
    }
}

/// The simulation on the 1 m grid, plus a fixed-step time series.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PidResult {
    pub time_s: Vec<f64>,
    pub v_mps: Vec<f64>,
    pub a_mps2: Vec<f64>,
    pub jerk_mps3: Vec<f64>,
    /// Time series sampled every `sample_dt_s`: (t, s, v, a).
    pub series: Vec<[f64; 4]>,
    /// Where each stop event was consumed: (stop metre, halt position).
    pub halts: Vec<(f64, f64)>,
    pub steps: u64,
}

/// Events from the per-metre tracking speeds and stop flags; the
/// destination is a stop.
pub fn events(r: &RouteInput<'_>, v_min: f64) -> Vec<Event> {
    events_with(r, v_min, Ends::AT_REST)
}

/// Events from the per-metre tracking speeds and stop flags, and the
/// destination a stop if `ends` has it so.
pub fn events_with(r: &RouteInput<'_>, v_min: f64, ends: Ends) -> Vec<Event> {
    let n = r.v_track_mps.len();
    let mut ev = Vec::new();
    for i in 1..n {
        // A stop flag at the last metre of a route that ends moving (a cut
        // at a junction) is not a stop: the recording went on through it.
        if r.stop[i] && !r.stop[i - 1] && (ends.stop_at_end || i < n - 1) {
            ev.push(Event { s_m: i as f64, v_t: 0.0, stop: true });
        }
        let (a, b) = (r.v_track_mps[i - 1].max(v_min), r.v_track_mps[i].max(v_min));
        if b < a - 1e-9 {
            ev.push(Event { s_m: i as f64, v_t: b, stop: false });
        }
    }
    if n > 1 && ends.stop_at_end {
        ev.push(Event { s_m: (n - 1) as f64, v_t: 0.0, stop: true });
    }
    ev
}

/// Extra distance before a stop at which stop tracking starts, m.
pub const STOP_MARGIN_M: f64 = 0.5;

/// An event being tracked (curve or stop tracking); with none active the
/// vehicle is in speed-limit tracking.
#[derive(Clone, Copy, Debug)]
struct Active {
    ev: usize,
    v_f: f64,
    s_r: f64,
    /// A stop's law has fallen below the margin: the command stays at zero until the halt.
    latched: bool,
}

/// Simulate the route from rest to a stop at its destination. Fails
/// (instead of hanging) if the vehicle does not arrive within a generous
/// time bound.
pub fn simulate(p: &PidParams, lut: &RequiredDistance, r: &RouteInput<'_>, sample_dt_s: f64) -> Result<PidResult, String> {
    simulate_with(p, lut, r, Ends::AT_REST, sample_dt_s)
}

/// [`simulate`] with the route's [`Ends`].
pub fn simulate_with(p: &PidParams, lut: &RequiredDistance, r: &RouteInput<'_>, ends: Ends, sample_dt_s: f64) -> Result<PidResult, String> {
    let n = r.v_track_mps.len();
    if r.stop.len() != n {
        return Err(format!("{} tracking speeds but {} stop flags", n, r.stop.len()));
    }
    if let Some(i) = r.v_track_mps.iter().position(|v| !v.is_finite() || *v < 0.0) {
        return Err(format!("metre {i}: tracking speed must be finite and ≥ 0, found {}", r.v_track_mps[i]));
    }
    if !ends.v_start_mps.is_finite() || ends.v_start_mps < 0.0 {
        return Err(format!("the route's start speed must be finite and ≥ 0, found {}", ends.v_start_mps));
    }
    let mut out = PidResult::default();
    if n == 0 {
        return Ok(out);
    }
    let end = (n - 1) as f64;
    let track = |s: f64| r.v_track_mps[(s.floor() as usize).min(n - 1)].max(p.v_min_mps);
    let evs = events_with(r, p.v_min_mps, ends);
    let mut consumed = vec![false; evs.len()];
    let mut x = State { v: ends.v_start_mps, ..State::default() };
    let mut active: Vec<Active> = Vec::new();
    let t_max = 120.0 + 20.0 * end / p.v_min_mps;
    let mut next_metre = 1usize;
    let mut next_sample = 0.0;
    out.time_s.push(0.0);
    out.v_mps.push(x.v);
    out.a_mps2.push(0.0);
    out.jerk_mps3.push(0.0);
    let mut first_open = 0usize;

    // Until the destination stop is consumed (the vehicle is at rest there),
    // or for a moving end until the vehicle is past the last metre.
    let arrived = |consumed: &[bool], x: &State| {
        if ends.stop_at_end {
            consumed.last().copied().unwrap_or(true)
        } else {
            n == 1 || x.s >= end
        }
    };
    while !arrived(&consumed, &x) {
        // Events behind the vehicle are done (a passed slowdown, a stop overrun and then halted).
        while first_open < evs.len() && (consumed[first_open] || (!evs[first_open].stop && evs[first_open].s_m <= x.s)) {
            first_open += 1;
        }
        // Enter every event within the horizon whose required distance is reached.
        let horizon = lut.horizon(x.v);
        for (k, e) in evs.iter().enumerate().skip(first_open) {
            if e.s_m - x.s > horizon {
                break;
            }
            if consumed[k] || (!e.stop && e.s_m <= x.s) || active.iter().any(|a| a.ev == k) {
                continue;
            }
            // Stops are entered half a metre early: the table is interpolated
            // and the halt lands within one Euler step, so this keeps it at or
            // before the line.
            let early = if e.stop { STOP_MARGIN_M } else { 0.0 };
            if (e.s_m - x.s) - lut.required(x.v, x.a, e.v_t) - early <= 0.0 {
                active.push(Active { ev: k, v_f: x.v.max(e.v_t), s_r: (e.s_m - x.s).max(1e-3), latched: false });
            }
        }

        // The command is the lowest of the tracking speed and every active law,
        // so a stop just after a slowdown (or the reverse) is never lost.
        let mut v_c = track(x.s);
        for a in active.iter_mut() {
            let e = evs[a.ev];
            let v_aim = aim(a.v_f, e.v_t);
            let vc = if a.latched { v_aim } else { law(p, a.v_f, v_aim, a.s_r, e.s_m - x.s) };
            a.latched |= e.stop && vc <= AIM_MARGIN_MPS;
            v_c = v_c.min(vc);
        }
        let prev = x;
        x = step(p, &x, v_c);
        out.steps += 1;

        // State transitions after the step.
        active.retain(|a| {
            let e = evs[a.ev];
            if e.stop {
                if x.v <= 0.0 && (e.s_m - x.s) <= p.stop_tolerance_m {
                    // At rest at (or, if it could not stop in time, past) the stop.
                    consumed[a.ev] = true;
                    out.halts.push((e.s_m, x.s));
                    false
                } else {
                    // Halted short of the stop: drive on and stop again.
                    x.v > 0.0
                }
            } else if x.s >= e.s_m {
                consumed[a.ev] = true;
                false
            } else {
                true
            }
        });

        // Resample onto the metre grid and the time series.
        while next_metre < n && x.s >= next_metre as f64 && x.s > prev.s {
            let f = (next_metre as f64 - prev.s) / (x.s - prev.s);
            let lerp = |a: f64, b: f64| a + f * (b - a);
            out.time_s.push(lerp(prev.t, x.t));
            out.v_mps.push(lerp(prev.v, x.v));
            out.a_mps2.push(lerp(prev.a, x.a));
            out.jerk_mps3.push(lerp(prev.j, x.j));
            next_metre += 1;
        }
        while next_sample <= x.t + 1e-12 {
            let f = if x.t > prev.t { ((next_sample - prev.t) / (x.t - prev.t)).clamp(0.0, 1.0) } else { 1.0 };
            let lerp = |a: f64, b: f64| a + f * (b - a);
            out.series.push([next_sample, lerp(prev.s, x.s), lerp(prev.v, x.v), lerp(prev.a, x.a)]);
            next_sample += sample_dt_s;
        }
        if x.t > t_max {
            return Err(format!("the vehicle did not reach the end of the route (at {:.1} of {end} m after {:.0} s)", x.s, x.t));
        }
    }
    // Halted at the destination within the tolerance: the last metres are at
    // rest (a moving end has them all, but for a one-metre route).
    while out.time_s.len() < n {
        out.time_s.push(x.t);
        out.v_mps.push(if ends.stop_at_end { 0.0 } else { x.v });
        out.a_mps2.push(0.0);
        out.jerk_mps3.push(0.0);
    }
    if out.series.last().is_none_or(|l| l[0] < x.t) {
        out.series.push([x.t, x.s, x.v, x.a]);
    }
    Ok(out)
}
