//! How long a driver's acceleration takes to turn at a stop, read off a
//! recorded trace in its recorded time: the build-up of braking into it
//! and the taper of pulling away back into cruising (`brake_onset_s` and
//! `pull_taper_s` of `stops::StopBehaviour`, learned with the rest of it).
//!
//! A drawn stop caps the model's profile by the driver's constant-rate
//! braking and pulling-away envelopes (`stops::apply_shares`). Joined at a
//! corner, the acceleration turned from the profile's to the envelope's in
//! one log sample, twice per stop: on the Helsinki whole test trips the
//! drawn drives' p95 |jerk| was +20 / +23 / +15 % of the true traces'
//! (calm / normal / aggressive), where the same profile without stops was
//! at +5 / +2 / −6 %. Drivers do not brake like that: on their training
//! trips the calm persona's deceleration builds up over a median 2.3 s
//! from 10 to 90 % of its peak (normal 1.7 s, aggressive 1.5 s), and its
//! pulling away tapers from 90 to 10 % over 7.2 s (4.1 s, 3.0 s): the
//! car-following model approaches its desired speed gradually.
//!
//! The envelopes are joined by a smooth minimum (`stops::smooth_min`) of
//! width a·τ/2, under which the acceleration turns linearly over τ; its 10
//! to 90 % take 0.8·τ. So τ is the median 10–90 % time over the driver's
//! stops / [`TEN_TO_NINETY`].

/// The step the trace is read at, s. On the grid a log's speed is linear
/// in distance and its recorded time too between two samples, so v is
/// linear in time there and the acceleration constant: read finer than
/// the log, the turn times are multiples of its period.
const STEP_S: f64 = 0.1;
/// Braking into a stop is looked for this long before it, s.
const BRAKE_WINDOW_S: f64 = 30.0;
/// Pulling away is looked for this long after the car moves again, s.
const PULL_WINDOW_S: f64 = 40.0;
/// A stop whose peak braking or pulling away is below this is not read, m/s².
const MIN_PEAK_MPS2: f64 = 0.3;
/// The share of a linear turn between its 10 % and 90 % points.
pub const TEN_TO_NINETY: f64 = 0.8;

/// Speed every [`STEP_S`] from `t0` to `t1` (within the trace), off `v` at
/// metres whose recorded time is `t` (non-decreasing), linear in time
/// between metres.
fn series(v: &[f64], t: &[f64], t0: f64, t1: f64) -> Vec<f64> {
    let n = v.len().min(t.len());
    if n < 2 {
        return Vec::new();
    }
    let (t0, t1) = (t0.max(t[0]), t1.min(t[n - 1]));
    if t1 <= t0 {
        return Vec::new();
    }
    let start = t[..n].partition_point(|&x| x <= t0).saturating_sub(1).min(n - 2);
    super::batch::in_time(&v[..n], &t[..n], start, t0, t1, STEP_S).into_iter().map(|(_, x)| x).collect()
}

fn accelerations(s: &[f64]) -> Vec<f64> {
    s.windows(2).map(|w| (w[1] - w[0]) / STEP_S).collect()
}

/// Where a trace stood at the stop at metre `m`: the metre before the
/// longest time between two metres within [`SEARCH_M`] of it. A car stops
/// between two metres, so the standing is in the time between them; the
/// metre's own time may be after it.
fn standing(t: &[f64], m: usize) -> Option<usize> {
    let (lo, hi) = (m.saturating_sub(SEARCH_M), (m + SEARCH_M).min(t.len().checked_sub(2)?));
    // The first of equal gaps (a crawl with no clear stand), as
    // `stops::stop_near` takes the first slowest metre.
    (lo..=hi).fold(None, |best: Option<usize>, i| match best {
        Some(b) if t[b + 1] - t[b] >= t[i + 1] - t[i] => Some(b),
        _ => Some(i),
    })
}

/// How far from a stop's metre its standing is looked for, m (`stops`'
/// radius).
const SEARCH_M: usize = super::stops::STOP_RADIUS_M;

/// The build-up of braking into the stop at metre `m` of a trace (`v` m/s,
/// `t` its recorded time, s): the time its deceleration takes from 10 to
/// 90 % of its peak within [`BRAKE_WINDOW_S`] before the car stood, s.
/// `None` without a braking to read (peak below [`MIN_PEAK_MPS2`], or one
/// that began before the window).
pub fn brake_rise_s(v: &[f64], t: &[f64], m: usize) -> Option<f64> {
    let arrived = t[standing(t, m)?];
    let a = accelerations(&series(v, t, arrived - BRAKE_WINDOW_S, arrived));
    let (k, peak) = a.iter().enumerate().map(|(k, &x)| (k, -x)).max_by(|x, y| x.1.total_cmp(&y.1))?;
    if peak < MIN_PEAK_MPS2 {
        return None;
    }
    let mut lo = k;
    while lo > 0 && -a[lo - 1] >= 0.1 * peak {
        lo -= 1;
    }
    if lo == 0 {
        return None;
    }
    let hi = (lo..=k).find(|&j| -a[j] >= 0.9 * peak)?;
    Some((hi - lo) as f64 * STEP_S)
}

/// The taper of pulling away from the stop at metre `m`: the time the
/// acceleration takes from 90 down to 10 % of its peak within
/// [`PULL_WINDOW_S`] after the car stood, s. `None` without one to read
/// (peak below [`MIN_PEAK_MPS2`], or no taper to 10 % within the window).
pub fn pull_fall_s(v: &[f64], t: &[f64], m: usize) -> Option<f64> {
    // From the first metre past the standing (between the two, the grid
    // knows only that it took that long).
    let left = t[standing(t, m)? + 1];
    let a = accelerations(&series(v, t, left, left + PULL_WINDOW_S));
    let (k, peak) = a.iter().enumerate().max_by(|x, y| x.1.total_cmp(y.1)).map(|(k, &x)| (k, x))?;
    if peak < MIN_PEAK_MPS2 {
        return None;
    }
    let hi = (k..a.len()).find(|&j| a[j] < 0.9 * peak)?;
    let lo = (hi..a.len()).find(|&j| a[j] < 0.1 * peak)?;
    Some((lo - hi) as f64 * STEP_S)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A drive in time, put on the metre grid with its time: braking from
    /// 12 m/s with a deceleration ramped up linearly over `rise` s to 2
    /// m/s² (a 10–90 % time of 0.8·rise), standing 20 s, then pulling away
    /// at 1.5 m/s² tapering linearly to 0 over `fall` s.
    fn drive(rise: f64, fall: f64) -> (Vec<f64>, Vec<f64>, usize) {
        let dt = 0.001;
        let (mut tt, mut ss, mut vv) = (vec![0.0], vec![0.0], vec![12.0]);
        fn push(a: f64, dt: f64, tt: &mut Vec<f64>, ss: &mut Vec<f64>, vv: &mut Vec<f64>) {
            let (t, s, v) = (*tt.last().unwrap(), *ss.last().unwrap(), *vv.last().unwrap());
            let nv = (v + a * dt).max(0.0);
            tt.push(t + dt);
            ss.push(s + 0.5 * (v + nv) * dt);
            vv.push(nv);
        }
        for k in 0..(40.0 / dt) as usize {
            let x = k as f64 * dt;
            push(if x < 20.0 { 0.0 } else { -2.0 * ((x - 20.0) / rise).min(1.0) }, dt, &mut tt, &mut ss, &mut vv);
        }
        while *vv.last().unwrap() > 0.0 {
            push(-2.0, dt, &mut tt, &mut ss, &mut vv);
        }
        let stop_s = *ss.last().unwrap();
        for _ in 0..(20.0 / dt) as usize {
            push(0.0, dt, &mut tt, &mut ss, &mut vv);
        }
        for k in 0..((1.0 + fall + 20.0) / dt) as usize {
            let x = k as f64 * dt;
            push(if x < 1.0 { 1.5 } else { 1.5 * (1.0 - (x - 1.0) / fall).max(0.0) }, dt, &mut tt, &mut ss, &mut vv);
        }
        // On the grid: at each metre, v and t where the drive first reaches it.
        let (mut v, mut t, mut j) = (vec![], vec![], 0usize);
        for m in 0..ss.last().unwrap().floor() as usize {
            while ss[j] < m as f64 {
                j += 1;
            }
            v.push(vv[j]);
            t.push(tt[j]);
        }
        // The stop's metre: the first at or past where the car stood.
        (v, t, stop_s.ceil() as usize)
    }

    #[test]
    fn turns_are_read_off_the_recorded_time() {
        for (rise, fall) in [(2.0, 6.0), (4.0, 3.0)] {
            let (v, t, m) = drive(rise, fall);
            let r = brake_rise_s(&v, &t, m).unwrap();
            assert!((r - TEN_TO_NINETY * rise).abs() < 0.25, "rise {rise}: {r}");
            let f = pull_fall_s(&v, &t, m).unwrap();
            assert!((f - TEN_TO_NINETY * fall).abs() < 0.35, "fall {fall}: {f}");
        }
        // Too near the trace's start to see the braking begin; no stop to pull away from.
        let (v, t, m) = drive(2.0, 6.0);
        assert_eq!(brake_rise_s(&v[m - 40..], &t[m - 40..], 40), None);
        let cruise = vec![12.0; 500];
        let time: Vec<f64> = (0..500).map(|k| k as f64 / 12.0).collect();
        assert_eq!((brake_rise_s(&cruise, &time, 400), pull_fall_s(&cruise, &time, 100)), (None, None));
    }
}
