//! PID vehicle dynamics on synthetic and pathological routes: limits, stops,
//! curves, no NaN or hang. (Real routes: tests/route_processor.rs.)

use bev_batch::dynamics::command::{events, simulate, simulate_with, Ends, PidResult, RouteInput};
use bev_batch::dynamics::PidParams;
use bev_batch::stages::pid::lut_for;

fn kph(v: f64) -> f64 {
    v / 3.6
}

fn run(track: &[f64], stop: &[bool]) -> PidResult {
    let p = PidParams::default();
    let lut = lut_for(&p);
    simulate(&p, &lut, &RouteInput { v_track_mps: track, stop }, 0.1).expect("simulation finishes")
}

/// The bounds every run must respect.
fn check_bounds(r: &PidResult, track: &[f64], p: &PidParams) {
    assert_eq!(r.v_mps.len(), track.len());
    for i in 0..track.len() {
        let (v, a, j) = (r.v_mps[i], r.a_mps2[i], r.jerk_mps3[i]);
        assert!(v.is_finite() && a.is_finite() && j.is_finite() && r.time_s[i].is_finite(), "NaN at {i}");
        assert!(a >= p.a_min_mps2 - 1e-9 && a <= p.a_max_mps2 + 1e-9, "a = {a} at metre {i}");
        assert!(j >= p.j_min_mps3 - 1e-9 && j <= p.j_max_mps3 + 1e-9, "jerk = {j} at metre {i}");
        // Tolerance: the jerk-limited approach overshoots its command by < 0.5 m/s.
        assert!(v <= track[i].max(p.v_min_mps) + 0.5, "v = {v} above tracking speed {} at metre {i}", track[i]);
        assert!(v >= 0.0);
    }
    for w in r.time_s.windows(2) {
        assert!(w[1] >= w[0]);
    }
    for w in r.series.windows(2) {
        assert!(w[1][0] > w[0][0] && w[1][1] >= w[0][1] - 1e-9);
    }
}

#[test]
fn city_route_stops_at_every_stop_and_respects_limits() {
    let n = 1500;
    let mut track = vec![kph(50.0); n];
    for t in track.iter_mut().take(900).skip(600) {
        *t = kph(30.0);
    }
    let mut stop = vec![false; n];
    for s in [200, 450, 700, 1100, 1120] {
        stop[s] = true;
    }
    let r = run(&track, &stop);
    let p = PidParams::default();
    check_bounds(&r, &track, &p);
    // Rest at every stop (and the destination), at or before it within the tolerance.
    let evs = events(&RouteInput { v_track_mps: &track, stop: &stop }, p.v_min_mps);
    let stops: Vec<f64> = evs.iter().filter(|e| e.stop).map(|e| e.s_m).collect();
    assert_eq!(stops, vec![200.0, 450.0, 700.0, 1100.0, 1120.0, (n - 1) as f64]);
    let halted: Vec<f64> = r.halts.iter().map(|h| h.0).collect();
    assert_eq!(halted, stops, "every stop is consumed by a halt");
    for (s, at) in &r.halts {
        assert!(*at <= s + 1e-6 && s - at <= p.stop_tolerance_m, "stop at {s} m: halted at {at} m");
    }
    // The 1 m grid shows the vehicle (nearly) at rest at each stop.
    for s in [200usize, 450, 700, 1100, 1120] {
        assert!(r.v_mps[s] < 1.5, "v = {} at stop {s}", r.v_mps[s]);
    }
}

#[test]
fn curve_speed_is_reached_where_the_curve_starts() {
    let n = 1200;
    let mut track = vec![kph(80.0); n];
    for t in track.iter_mut().take(700).skip(500) {
        *t = kph(35.0);
    }
    let r = run(&track, &vec![false; n]);
    check_bounds(&r, &track, &PidParams::default());
    assert!(r.v_mps[500] <= kph(35.0) + 1e-9, "at the curve: {} m/s", r.v_mps[500]);
    assert!(r.v_mps[450] > kph(45.0), "does not crawl long before the curve: {}", r.v_mps[450]);
    assert!(r.v_mps[1000] > kph(75.0), "speeds up again: {}", r.v_mps[1000]);
}

#[test]
fn pathological_routes_finish_without_nan() {
    let p = PidParams::default();
    // Zero length: one metre row, at rest.
    let r = run(&[kph(30.0)], &[false]);
    assert_eq!((r.v_mps.clone(), r.time_s.clone()), (vec![0.0], vec![0.0]));
    // Empty input.
    assert!(run(&[], &[]).v_mps.is_empty());
    // All stops.
    let n = 60;
    let r = run(&vec![kph(30.0); n], &vec![true; n]);
    check_bounds(&r, &vec![kph(30.0); n], &p);
    // A 0 km/h limit somewhere: the vehicle crawls at v_min instead of stalling.
    let mut track = vec![kph(40.0); 400];
    for t in track.iter_mut().take(250).skip(150) {
        *t = 0.0;
    }
    let r = run(&track, &vec![false; 400]);
    check_bounds(&r, &track, &p);
    assert!(r.time_s[399] > r.time_s[150]);
    // A 130 km/h motorway.
    let n = 5000;
    let r = run(&vec![kph(130.0); n], &vec![false; n]);
    check_bounds(&r, &vec![kph(130.0); n], &p);
    assert!(r.v_mps.iter().cloned().fold(0.0, f64::max) > kph(125.0));
    // A stop 1 m after the start.
    let mut stop = vec![false; 300];
    stop[1] = true;
    let r = run(&vec![kph(50.0); 300], &stop);
    check_bounds(&r, &vec![kph(50.0); 300], &p);
    assert!(r.halts.iter().any(|h| h.0 == 1.0));
    // Bad input is an error, not a panic.
    let lut = lut_for(&p);
    assert!(simulate(&p, &lut, &RouteInput { v_track_mps: &[1.0, f64::NAN], stop: &[false, false] }, 0.1).is_err());
}

#[test]
fn a_smaller_euler_step_changes_little() {
    let n = 800;
    let mut stop = vec![false; n];
    stop[400] = true;
    let track = vec![kph(50.0); n];
    let p1 = PidParams::default();
    let p2 = PidParams { h_s: p1.h_s / 10.0, ..p1.clone() };
    let r1 = simulate(&p1, &lut_for(&p1), &RouteInput { v_track_mps: &track, stop: &stop }, 0.1).unwrap();
    let r2 = simulate(&p2, &lut_for(&p2), &RouteInput { v_track_mps: &track, stop: &stop }, 0.1).unwrap();
    let (t1, t2) = (r1.time_s[n - 1], r2.time_s[n - 1]);
    assert!((t1 - t2).abs() / t2 < 0.01, "trip time {t1} vs {t2}");
}

#[test]
fn a_stop_right_after_a_speed_drop_is_not_run_through() {
    let p = PidParams::default();
    for (from, to, drop_at, stop_at) in
        [(80.0, 50.0, 300, 302), (80.0, 50.0, 300, 300), (50.0, 30.0, 300, 300), (50.0, 40.0, 300, 301), (50.0, 30.0, 300, 290)]
    {
        let n = 600;
        let track: Vec<f64> = (0..n).map(|i| kph(if i < drop_at { from } else { to })).collect();
        let mut stop = vec![false; n];
        stop[stop_at] = true;
        let r = run(&track, &stop);
        check_bounds(&r, &track, &p);
        let (s, at) = *r.halts.iter().find(|h| h.0 == stop_at as f64).expect("the stop is consumed");
        assert!(at <= s + 1e-6 && s - at <= p.stop_tolerance_m, "{from}→{to} at {drop_at}, stop {stop_at}: halted at {at}");
    }
}

/// A piece cut out of a longer drive starts and ends moving: the PID starts
/// at the recorded speed, still stops at a stop inside the piece, and ends
/// moving at the tracking speed instead of braking to a halt.
#[test]
fn a_piece_that_starts_and_ends_moving_is_driven_so() {
    let p = PidParams::default();
    let lut = lut_for(&p);
    let n = 800;
    let track = vec![kph(50.0); n];
    let mut stop = vec![false; n];
    stop[400] = true;
    let r = RouteInput { v_track_mps: &track, stop: &stop };
    let rest = simulate(&p, &lut, &r, 0.1).unwrap();
    let open = simulate_with(&p, &lut, &r, Ends { v_start_mps: kph(40.0), stop_at_end: false }, 0.1).unwrap();
    check_bounds(&open, &track, &p);
    assert_eq!((rest.v_mps[0], open.v_mps[0]), (0.0, kph(40.0)));
    assert!(open.v_mps[1] > kph(39.0), "starts at speed: {}", open.v_mps[1]);
    assert_eq!(open.halts.iter().map(|h| h.0).collect::<Vec<_>>(), vec![400.0], "the stop inside, not the end");
    let at = open.halts[0].1;
    assert!(at <= 400.0 + 1e-6 && 400.0 - at <= p.stop_tolerance_m, "halted at {at} m");
    assert!(open.v_mps[200] > kph(45.0), "at 200 m {} km/h", open.v_mps[200] * 3.6);
    assert_eq!(rest.v_mps[n - 1], 0.0);
    assert!((open.v_mps[n - 1] - kph(50.0)).abs() < 0.5, "ends moving at the limit: {} km/h", open.v_mps[n - 1] * 3.6);
    // The time runs on past the halt and the end is crossed, not waited at.
    assert!(open.time_s[n - 1] < rest.time_s[n - 1]);
    // A stop flag on the last metre of a route that ends moving is passed
    // through; the same flag on a route that ends at rest is its destination.
    let mut stop_last = stop.clone();
    stop_last[n - 1] = true;
    let r_last = RouteInput { v_track_mps: &track, stop: &stop_last };
    let cut = simulate_with(&p, &lut, &r_last, Ends { v_start_mps: kph(40.0), stop_at_end: false }, 0.1).unwrap();
    assert!((cut.v_mps[n - 1] - kph(50.0)).abs() < 0.5, "passed through: {} km/h", cut.v_mps[n - 1] * 3.6);
    assert_eq!(cut.halts.len(), 1, "only the stop inside");
    // A bad start speed is refused, not simulated.
    assert!(simulate_with(&p, &lut, &r, Ends { v_start_mps: f64::NAN, stop_at_end: true }, 0.1).is_err());
    assert!(simulate_with(&p, &lut, &r, Ends { v_start_mps: -1.0, stop_at_end: true }, 0.1).is_err());
    // From a recorded profile: ends at walking pace count as rests.
    assert_eq!(Ends::of_recorded(&[0.4, 8.0, 0.9], 1.0), Ends::AT_REST);
    assert_eq!(Ends::of_recorded(&[6.0, 8.0, 3.0], 1.0), Ends { v_start_mps: 6.0, stop_at_end: false });
}
