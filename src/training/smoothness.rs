//! How smooth a speed profile is, measured as a log would show it: |a| and
//! |jerk| sampled at the log's own rate in the profile's own time base,
//! over its moving time (`evaluate`'s p95 columns).

/// Below this speed a sample counts as standing, m/s: standing has no
/// acceleration, and how long it lasts is the time base's business (drawn
/// dwell, recorded, or the floor), not the profile's smoothness. So does a
/// sample in a metre its time base crosses slower than this (its pace,
/// Δs/Δt): a log is put on the grid linearly in distance, so a car that
/// stood *between* two metres leaves both their speeds above 0.5 m/s while
/// its recorded time stretches between them, and read by its speed alone
/// the stand is slow, smooth driving (calm's 40 test trips: 3 700 samples,
/// 31 min, below 3 m/s that are not; the recorded trace's p95 |jerk| 0.56
/// m/s³ with them, 0.61 without, 0.66 on the floored base).
pub const MOVING_MPS: f64 = 0.5;

/// |a| (m/s²) and |jerk| (m/s³) at the logs' rate: `v` at the grid's
/// metres `d` sampled every `period_s` of its time base `t` from metre
/// `from` on, linear in time between metres; a = Δv/period, jerk =
/// Δa/period; an |a| or |jerk| whose samples all stand (below
/// [`MOVING_MPS`], or in a metre crossed slower than it) is left out.
///
/// Why not per metre: a true trace is a log put on the metre grid linearly
/// in distance, so between two samples its acceleration is constant and at
/// every sample it jumps. Differenced over a metre, that jump is a jerk of
/// v·Δa/2 m: spikes set by the logger's rate and the speed, not the driver.
/// A profile compared with a log can only be compared at the log's rate
/// ([`log_period_s`]).
pub fn sampled(v: &[f64], d: &[f64], t: &[f64], from: usize, period_s: f64) -> (Vec<f64>, Vec<f64>) {
    let (a, moves) = accel_at_rate(v, d, t, from, period_s);
    let moving = |k: usize| moves[k];
    let abs_a = moving_accels(&a, &moves).map(f64::abs).collect();
    let abs_jerk =
        (1..a.len()).filter(|&k| moving(k - 1) || moving(k) || moving(k + 1)).map(|k| ((a[k] - a[k - 1]) / period_s).abs()).collect();
    (abs_a, abs_jerk)
}

/// The accelerations between the samples of [`sampled`] (m/s², one fewer
/// than the samples) and whether each sample moves.
fn accel_at_rate(v: &[f64], d: &[f64], t: &[f64], from: usize, period_s: f64) -> (Vec<f64>, Vec<bool>) {
    let n = v.len().min(t.len()).min(d.len());
    if from + 1 >= n || period_s <= 0.0 {
        return (Vec::new(), Vec::new());
    }
    // Each sample's speed, and whether it moves: at 0.5 m/s or more, in a
    // metre crossed at that pace or faster.
    let samples = crate::driver::batch::in_time(&v[..n], &t[..n], from, t[from], t[n - 1], period_s);
    let s: Vec<f64> = samples.iter().map(|&(_, x)| x).collect();
    let moves: Vec<bool> = samples.iter().map(|&(i, x)| x >= MOVING_MPS && d[i + 1] - d[i] >= MOVING_MPS * (t[i + 1] - t[i])).collect();
    let a: Vec<f64> = s.windows(2).map(|w| (w[1] - w[0]) / period_s).collect();
    (a, moves)
}

/// The accelerations of [`accel_at_rate`] between two samples of which
/// one moves.
fn moving_accels<'a>(a: &'a [f64], moves: &'a [bool]) -> impl Iterator<Item = f64> + 'a {
    a.iter().enumerate().filter(|&(k, _)| moves[k] || moves[k + 1]).map(|(_, &x)| x)
}

/// The quantile the PID fallback's limits are read at ([`hard_accel`]).
const HARD_Q: f64 = 0.95;

/// How hard a driver speeds up and brakes: the 95th percentile of their
/// acceleration over the samples that speed up, and of their deceleration
/// over those that slow down, moving (as [`sampled`]: each trip (`v` on the
/// metre grid, its recorded time `t`) at its own log's rate). What the
/// driver stage's PID fallback is limited to (`driver::contract::HardAccel`).
///
/// Why not the braking and pulling away at stops (`bev_batch.stops`, what
/// the fallback was limited to before): those are each stop's mean rate
/// over its last and first 20–40 m, below what the same driver does at the
/// 95th percentile (calm 1.05 against 1.33 m/s² braking), so a fallback
/// held to them never braked as hard as the driver (Kotka's calm trips:
/// p95 |a| 22 % under the true traces').
pub fn hard_accel(trips: &[(&[f64], &[f64])]) -> Option<crate::driver::contract::HardAccel> {
    let (mut up, mut down) = (Vec::new(), Vec::new());
    for &(v, t) in trips {
        let d: Vec<f64> = (0..v.len()).map(|m| m as f64).collect();
        let period_s = log_period_s(v, t).unwrap_or(1.0);
        let (a, moves) = accel_at_rate(v, &d, t, 0, period_s);
        for x in moving_accels(&a, &moves) {
            if x > 0.0 {
                up.push(x);
            } else if x < 0.0 {
                down.push(-x);
            }
        }
    }
    (up.len() >= 20 && down.len() >= 20)
        .then(|| crate::driver::contract::HardAccel { accel_mps2: quantile(up, HARD_Q), decel_mps2: quantile(down, HARD_Q) })
}

/// The sample period of a log put on the grid (`v` linear in distance between
/// samples, `t` its recorded time), s: the median time between the samples
/// where v bends (each placed where the lines on either side of it meet),
/// over metres moving fast enough (7 m/s) that samples of a
/// log at 2 Hz or slower lie more than 3 m apart, so that the two metres one
/// sample bends never touch the next one's (a denser log reads as slower
/// than it is). `None` with fewer than 10 gaps between bends (a log as
/// dense as the grid: every metre bends).
pub fn log_period_s(v: &[f64], t: &[f64]) -> Option<f64> {
    let n = v.len().min(t.len());
    let bent = |m: usize| m >= 1 && m + 1 < n && v[m] >= 7.0 && (v[m + 1] - 2.0 * v[m] + v[m - 1]).abs() > 1e-9;
    // Each run of bent metres: one sample (a run of one: at that metre; of
    // two, m and m+1: where the line through m−1, m meets the one through
    // m+1, m+2), at the time interpolated there; a longer run (samples
    // closer than the grid) is no sample to time, and breaks the sequence.
    let mut bends: Vec<Option<f64>> = Vec::new();
    let mut m = 1;
    while m + 1 < n {
        if !bent(m) {
            m += 1;
            continue;
        }
        let len = (m..n).take_while(|&k| bent(k)).count();
        bends.push(match len {
            1 => Some(t[m]),
            2 if m >= 2 && m + 2 < n => {
                let (s1, s2) = (v[m] - v[m - 1], v[m + 2] - v[m + 1]);
                // v[m] + s1·x = v[m+1] + s2·(x − 1), x metres past m.
                let x = if (s1 - s2).abs() > 1e-12 { ((v[m + 1] - s2 - v[m]) / (s1 - s2)).clamp(0.0, 1.0) } else { 0.5 };
                Some(t[m] + x * (t[m + 1] - t[m]))
            }
            _ => None,
        });
        m += len;
    }
    let mut gaps: Vec<f64> = bends.windows(2).filter_map(|w| Some(w[1]? - w[0]?)).filter(|g| *g > 0.0).collect();
    if gaps.len() < 10 {
        return None;
    }
    gaps.sort_by(f64::total_cmp);
    gaps.get(gaps.len() / 2).copied()
}

/// The `q` quantile (0–1) of `xs` (nearest rank); NaN when empty.
pub fn quantile(mut xs: Vec<f64>, q: f64) -> f64 {
    if xs.is_empty() {
        return f64::NAN;
    }
    xs.sort_by(f64::total_cmp);
    xs[((q * xs.len() as f64).ceil() as usize).clamp(1, xs.len()) - 1]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A drive at distances `s` with speeds `v` at times `t` put on the
    /// metre grid linearly in distance (as `ingest` does): speed and time
    /// per metre.
    fn on_grid(s: &[f64], v: &[f64], t: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let metres = s.last().unwrap().floor() as usize;
        let (mut vo, mut to, mut k) = (vec![], vec![], 0usize);
        for m in 0..=metres {
            let x = m as f64;
            while k + 2 < s.len() && s[k + 1] < x {
                k += 1;
            }
            let w = ((x - s[k]) / (s[k + 1] - s[k])).clamp(0.0, 1.0);
            vo.push(v[k] + w * (v[k + 1] - v[k]));
            to.push(t[k] + w * (t[k + 1] - t[k]));
        }
        (vo, to)
    }

    /// A drive logged at 1 Hz that speeds up at 0.1, 0.2, … 2.0 m/s², 8 s
    /// each, and brakes at twice the rate, 4 s each: its hard acceleration
    /// is the 95th percentile of each, 1.9 and 3.8 m/s² (the median would be
    /// 1.0 and 2.0); a drive that only speeds up at 1 and brakes at 2 m/s²
    /// has those; one that never changes speed has none.
    #[test]
    fn hard_accel_is_the_drive_s_95th_percentile() {
        // Logged at 1 Hz from `v0`: each phase (acceleration m/s², seconds).
        let logged = |v0: f64, phases: &[(f64, usize)]| {
            let (mut t, mut s, mut v) = (vec![0.0], vec![0.0], vec![v0]);
            for &(a, secs) in phases {
                for _ in 0..secs {
                    let v0 = *v.last().unwrap();
                    s.push(s.last().unwrap() + v0 + 0.5 * a);
                    v.push(v0 + a);
                    t.push(t.last().unwrap() + 1.0);
                }
            }
            on_grid(&s, &v, &t)
        };
        let spread: Vec<(f64, usize)> = (1..=20).flat_map(|i| [(0.1 * i as f64, 8), (0.0, 3), (-0.2 * i as f64, 4), (0.0, 3)]).collect();
        let (vg, tg) = logged(10.0, &spread);
        let h = hard_accel(&[(&vg, &tg)]).unwrap();
        assert!((h.accel_mps2 - 1.9).abs() < 0.05 && (h.decel_mps2 - 3.8).abs() < 0.1, "{h:?}");
        // 5 → 20 m/s at 1, down to 6 at 2 and 5 at 1 m/s², four times.
        let (vg, tg) = logged(5.0, &[(1.0, 15), (0.0, 20), (-2.0, 7), (-1.0, 1), (0.0, 10)].repeat(4));
        let h = hard_accel(&[(&vg, &tg)]).unwrap();
        assert!((h.accel_mps2 - 1.0).abs() < 0.05 && (h.decel_mps2 - 2.0).abs() < 0.05, "{h:?}");
        let flat: Vec<f64> = (0..500).map(|m| m as f64 / 10.0).collect();
        assert_eq!(hard_accel(&[(&[10.0; 500], &flat)]), None);
    }

    /// A smooth drive logged at 1 Hz and put on the metre grid linearly in
    /// distance (as `ingest` does) is, sampled at the log's rate, the drive
    /// it was; on the grid its kinks at every sample are a jerk several times
    /// the drive's. The log's period is read off the bends. Standing counts
    /// for neither.
    #[test]
    fn a_log_has_the_drive_s_jerk_at_the_log_s_rate() {
        // v(t) = 15 + 3 sin(2πt/12) m/s, integrated finely, then on the grid.
        let (mut tt, mut ss, mut vv) = (vec![0.0], vec![0.0], vec![15.0]);
        let speed = |t: f64| 15.0 + 3.0 * (2.0 * std::f64::consts::PI * t / 12.0).sin();
        while tt.len() < 300_000 {
            let t = tt.last().unwrap() + 0.001;
            ss.push(ss.last().unwrap() + speed(t - 0.0005) * 0.001);
            tt.push(t);
            vv.push(speed(t));
        }
        let (v_drive, t_drive) = on_grid(&ss, &vv, &tt);
        let log = |every: usize| {
            let pick = |x: &[f64]| (0..tt.len()).step_by(every).map(|k| x[k]).collect::<Vec<_>>();
            on_grid(&pick(&ss), &pick(&vv), &pick(&tt))
        };
        let (v_log, t_log) = log(1000);
        let period = log_period_s(&v_log, &t_log).unwrap();
        assert!((period - 1.0).abs() < 0.005, "{period}");
        let (v2, t2) = log(500);
        assert!((log_period_s(&v2, &t2).unwrap() - 0.5).abs() < 0.005);
        assert_eq!(log_period_s(&v_drive[..5], &t_drive[..5]), None);
        let p95 = |x: Vec<f64>| quantile(x, 0.95);
        let metres = |v: &[f64]| (0..v.len()).map(|m| m as f64).collect::<Vec<_>>();
        let (d_drive, d_log) = (metres(&v_drive), metres(&v_log));
        let (drive, logged) = (sampled(&v_drive, &d_drive, &t_drive, 0, period), sampled(&v_log, &d_log, &t_log, 0, period));
        // The drive's jerk, d²v/dt², peaks at 3·(2π/12)² = 0.82 m/s³; a
        // second difference over 1 s, at 3·4·sin²(π/12) = 0.80.
        let (jd, jl) = (p95(drive.1), p95(logged.1.clone()));
        assert!((jd - 0.80).abs() < 0.04 && (jl / jd - 1.0).abs() < 0.05, "at the log's rate: drive {jd}, log {jl}");
        assert!((p95(logged.0) / p95(drive.0) - 1.0).abs() < 0.05);
        // Per metre, as `evaluate` once took it: a = v·dv/ds, jerk = v·da/ds.
        let grid = |v: &[f64]| {
            let d = |x: &[f64], i: usize| v[i] * (x[i + 1] - x[i - 1]) / 2.0;
            let a: Vec<f64> = (0..v.len()).map(|i| if i == 0 || i + 1 == v.len() { 0.0 } else { d(v, i) }).collect();
            p95((2..v.len() - 2).map(|i| d(&a, i).abs()).collect())
        };
        let (gd, gl) = (grid(&v_drive), grid(&v_log));
        assert!((gd / 0.82 - 1.0).abs() < 0.05 && gl > 3.0 * gd, "on the grid: drive {gd}, log {gl}");
        // Standing 30 s on metres 500–502 (a hard stop, then the time base
        // holds still): a few samples more, not thirty.
        let mut t_stand = t_log.clone();
        let mut v_stand = v_log.clone();
        t_stand.iter_mut().skip(502).for_each(|t| *t += 30.0);
        v_stand[500..=502].fill(0.0);
        let n_stand = sampled(&v_stand, &d_log, &t_stand, 0, period).1.len();
        assert!(n_stand >= logged.1.len() && n_stand < logged.1.len() + 6, "standing left out: {n_stand} against {}", logged.1.len());
        // Standing 30 s between metres 800 and 801 (the car stopped at
        // 800.4: both metres' speeds are the log's, above 0.5 m/s, and the
        // recorded time stretches between them): read by its speed the stand
        // would be 30 samples of slow, smooth driving; its pace leaves it out.
        let mut t_between = t_log.clone();
        t_between.iter_mut().skip(801).for_each(|t| *t += 30.0);
        assert!(v_log[800] > 10.0 && v_log[801] > 10.0);
        let between = sampled(&v_log, &d_log, &t_between, 0, period);
        assert!(between.1.len() < logged.1.len() + 3, "stand between metres left out: {} against {}", between.1.len(), logged.1.len());
        assert!((p95(between.1) / jl - 1.0).abs() < 0.02, "its jerk is the drive's");
    }
}
