//! Recorded trips → training data on the 1 m feature grid.
//!
//! Each trip's GPS points are map-matched by the pipeline's own route-phase
//! stages (features → reference → PID), so a training row holds exactly the
//! columns the driver stage reads at inference, plus the driver's recorded
//! speed aligned to the grid:
//!
//! Writes `<out>/<driver>.parquet`, one row per metre of each accepted trip:
//! every `grid` column of the route phase (`distance_m` m, `v_pid_mps` m/s,
//! `a_pid_mps2` m/s², the road features …) and `trip_id`, `driver_id`,
//! `split` (`train` / `validation` / `test`), `v_true_mps` (m/s),
//! `a_true_mps2` (v·dv/ds, m/s²), `time_true_s` (s); and `<out>/trips.csv`,
//! one line per trip read, accepted or rejected with the reason.
//!
//! Each recorded sample is placed on the grid where its position projects
//! onto the matched route (searched forward from the previous sample, and
//! never backwards, so a standstill stays at one metre); its speed is the
//! recorded one, never a difference of positions, so GPS noise moves a
//! sample by metres but cannot make the speed jump. The integral of the
//! recorded speed (odometer) checks the match: its total against the
//! matched length, and its course against the projections.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use polars::prelude::*;
use rayon::prelude::*;
use sha2::{Digest, Sha256};

use super::recorded::{RecordedTrip, MAX_GAP_S};
use crate::config::Pipeline;
use crate::driver::batch::accel_and_time;
use crate::dynamics::command::Ends;
use crate::features::geometry::haversine_m;
use crate::features::GRID;
use crate::frames::ItemData;
use crate::resources::{Needs, Resources};
use crate::stages::{Scope, StageConfig, StageError};

/// Acceptance thresholds of a match.
#[derive(Clone, Debug)]
pub struct MatchLimits {
    /// Largest median distance of the points from the matched route, m.
    pub median_offset_m: f64,
    /// Largest distance of any point from the matched route, m.
    pub max_offset_m: f64,
    /// Largest relative difference of recorded and matched length.
    pub length_tolerance: f64,
    /// … plus this much, m: the match starts and ends a few metres from the
    /// first and last sample, which weighs on short pieces.
    pub length_slack_m: f64,
    /// A piece that fails a check is cut where its samples lie farther than
    /// this from its matched route, m (then each side is matched again).
    pub off_route_m: f64,
    /// Largest disagreement of projected and integrated distance, m.
    pub max_slip_m: f64,
    /// Shortest usable trip, m (a window needs past + future metres).
    pub min_length_m: f64,
    /// Spacing of the points handed to map matching, m.
    pub point_spacing_m: f64,
}

impl Default for MatchLimits {
    fn default() -> Self {
        MatchLimits {
            median_offset_m: 8.0,
            max_offset_m: 50.0,
            length_tolerance: 0.08,
            length_slack_m: 30.0,
            off_route_m: 25.0,
            max_slip_m: 100.0,
            min_length_m: 200.0,
            point_spacing_m: 5.0,
        }
    }
}

/// What happened to one trip.
#[derive(Clone, Debug, Default)]
pub struct TripOutcome {
    pub driver: String,
    pub trip: String,
    pub file: String,
    pub split: String,
    pub samples: usize,
    pub duration_s: f64,
    pub recorded_m: f64,
    pub matched_m: f64,
    pub median_offset_m: f64,
    pub max_offset_m: f64,
    /// Breaks in the log (gaps of more than `MAX_GAP_S`, position jumps).
    pub breaks: usize,
    /// Pieces kept (1 for a trip kept whole).
    pub pieces: usize,
    /// Recorded distance of the kept pieces, m.
    pub kept_m: f64,
    /// What was left out and why (`;`-separated, with each part's times).
    pub dropped: String,
    /// `None` when some of the trip is kept.
    pub rejected: Option<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("{0}")]
    Input(String),
    #[error("{path}: {message}")]
    Write { path: PathBuf, message: String },
}

/// Train / validation / test by route: the distinct trip ids, ordered by a
/// seeded hash, split 70 / 15 / 15. Every driver who drove a trip gets the
/// same split for it, so test routes are never seen in training.
pub fn splits(trips: &[RecordedTrip], seed: u64) -> BTreeMap<String, &'static str> {
    let mut ids: Vec<&str> = trips.iter().map(|t| t.trip.as_str()).collect();
    ids.sort_unstable();
    ids.dedup();
    let h = |id: &str| Sha256::digest(format!("bev-batch split {seed} {id}").as_bytes());
    ids.sort_by_cached_key(|id| h(id));
    let n = ids.len();
    let n_train = (n as f64 * 0.70).round() as usize;
    let n_val = (n as f64 * 0.15).round() as usize;
    ids.iter()
        .enumerate()
        .map(|(k, id)| {
            (
                id.to_string(),
                if k < n_train {
                    "train"
                } else if k < n_train + n_val {
                    "validation"
                } else {
                    "test"
                },
            )
        })
        .collect()
}

/// Points handed to map matching: one every `spacing_m` of travel.
fn match_points(t: &RecordedTrip, spacing_m: f64) -> Vec<(f64, f64)> {
    let mut pts: Vec<(f64, f64)> = Vec::new();
    for i in 0..t.lat.len() {
        let p = (t.lat[i], t.lon[i]);
        match pts.last() {
            Some(&q) if haversine_m(q, p) < spacing_m => {}
            _ => pts.push(p),
        }
    }
    pts
}

/// Trapezoidal distance of the recorded speed, m, per sample.
fn odometer(t: &RecordedTrip) -> Vec<f64> {
    let mut s = vec![0.0; t.time_s.len()];
    for i in 1..s.len() {
        s[i] = s[i - 1] + 0.5 * (t.speed_mps[i] + t.speed_mps[i - 1]) * (t.time_s[i] - t.time_s[i - 1]);
    }
    s
}

/// Distance along the grid of each point, searched forward from the last
/// one (a route may pass a place twice), and the point's offset, m.
fn project(lat: &[f64], lon: &[f64], pts: &[(f64, f64)], window_m: usize) -> Vec<(f64, f64)> {
    let mut from = 0usize;
    pts.iter()
        .map(|&p| {
            let to = (from + window_m).min(lat.len());
            let (mut best, mut bd) = (from, f64::INFINITY);
            for k in from..to {
                let d = haversine_m(p, (lat[k], lon[k]));
                if d < bd {
                    bd = d;
                    best = k;
                }
            }
            from = best;
            (best as f64 + refine(lat, lon, best, p), bd)
        })
        .collect()
}

/// Sub-metre offset of `p` from grid point `k` along the route: its
/// projection onto the neighbouring segments, in a local flat frame.
fn refine(lat: &[f64], lon: &[f64], k: usize, p: (f64, f64)) -> f64 {
    let kx = (p.0.to_radians().cos()) * 111_320.0;
    let xy = |i: usize| ((lon[i] - p.1) * kx, (lat[i] - p.0) * 110_540.0);
    let along = |a: usize, b: usize| {
        let ((ax, ay), (bx, by)) = (xy(a), xy(b));
        let (dx, dy) = (bx - ax, by - ay);
        let l2 = dx * dx + dy * dy;
        if l2 > 0.0 {
            (-(ax * dx + ay * dy) / l2).clamp(0.0, 1.0)
        } else {
            0.0
        }
    };
    if k + 1 < lat.len() && along(k, k + 1) > 0.0 {
        along(k, k + 1)
    } else if k > 0 {
        along(k - 1, k) - 1.0
    } else {
        0.0
    }
}

/// Why one piece of a trip could not be used, and what is tried next.
enum Failure {
    /// Unusable as it is, and no split would help (off the map, …).
    Drop(String),
    /// The match broke off between these two points: split the piece there.
    Gap(String, (f64, f64), (f64, f64)),
    /// These samples of the piece lie off the matched route (a parking lot,
    /// a private road, a road the car costing does not take): split around them.
    OffRoute(String, Vec<bool>),
    /// The match as a whole disagrees with the trace (its length, the
    /// integrated speed): halve the piece and try each half.
    Disagrees(String),
}

/// Recorded speed above which a piece's first or last metre counts as
/// moving (a rest below it: a log's first sample at walking pace).
const MOVING_END_MPS: f64 = 1.0;

/// A matched piece: its grid with the recorded speed on it.
struct Matched {
    df: DataFrame,
    recorded_m: f64,
    matched_m: f64,
    median_offset_m: f64,
    max_offset_m: f64,
}

/// Samples `r` of `t` as a trip of their own.
fn slice(t: &RecordedTrip, r: &Range<usize>) -> RecordedTrip {
    RecordedTrip {
        driver: t.driver.clone(),
        trip: t.trip.clone(),
        file: t.file.clone(),
        time_s: t.time_s[r.clone()].to_vec(),
        lat: t.lat[r.clone()].to_vec(),
        lon: t.lon[r.clone()].to_vec(),
        speed_mps: t.speed_mps[r.clone()].to_vec(),
        problem: None,
    }
}

/// Where the log breaks: sample indices that start a new piece, after more
/// than [`MAX_GAP_S`] without a sample or a jump of position no recorded
/// speed explains (2 × the faster of the two speeds × the time, + 50 m).
fn breaks(t: &RecordedTrip) -> Vec<usize> {
    (1..t.time_s.len())
        .filter(|&i| {
            let dt = t.time_s[i] - t.time_s[i - 1];
            let jump = haversine_m((t.lat[i - 1], t.lon[i - 1]), (t.lat[i], t.lon[i]));
            dt > MAX_GAP_S || jump > 2.0 * t.speed_mps[i].max(t.speed_mps[i - 1]) * dt + 50.0
        })
        .collect()
}

/// Run the pipeline's route-phase stages on one piece of a trip and align
/// its speed; or say why it cannot be used as it is.
fn match_piece(p: &Pipeline, res: &Resources, lim: &MatchLimits, trip: &RecordedTrip) -> Result<Matched, Failure> {
    let odo = odometer(trip);
    let recorded_m = *odo.last().unwrap_or(&0.0);
    let pts = match_points(trip, lim.point_spacing_m);
    let mut item = ItemData::default();
    match crate::sources::route_frame(&pts) {
        Ok(df) => item.frames.insert(crate::sources::ROUTE_FRAME.into(), df),
        Err(e) => return Err(Failure::Drop(e.to_string())),
    };
    match crate::pipeline::run_phase(p, &p.phases(), Scope::Route, &res.context(None), &mut item, None) {
        Ok(()) => {}
        Err((i, StageError::Discontinuous { message, before, after })) => {
            return Err(Failure::Gap(format!("stage `{}`: {message}", p.stages[i].id), before, after))
        }
        Err((i, e)) => return Err(Failure::Drop(format!("stage `{}`: {e}", p.stages[i].id))),
    }
    let grid = |c: &str| item.f64s(GRID, c);
    let (Ok(d), Ok(glat), Ok(glon)) = (grid("distance_m"), grid("lat"), grid("lon")) else {
        return Err(Failure::Drop("the route phase wrote no grid with distance_m, lat, lon".into()));
    };
    let matched_m = *d.last().unwrap_or(&0.0);
    let all: Vec<(f64, f64)> = trip.lat.iter().zip(&trip.lon).map(|(a, b)| (*a, *b)).collect();
    let proj = project(&glat, &glon, &all, 100);
    // Where the trace leaves the matched route: what a failed piece is cut at.
    let off_route: Vec<bool> = proj.iter().map(|x| x.1 > lim.off_route_m).collect();
    let cut_or = |why: String| {
        if off_route.iter().any(|&o| o) && !off_route.iter().all(|&o| o) {
            Failure::OffRoute(why, off_route.clone())
        } else {
            Failure::Disagrees(why)
        }
    };
    if (recorded_m - matched_m).abs() > lim.length_tolerance * matched_m.max(1.0) + lim.length_slack_m {
        return Err(cut_or(format!(
                "recorded {recorded_m:.0} m, matched route {matched_m:.0} m (more than {:.0} % + {:.0} m apart): the match does not follow the trace",
                lim.length_tolerance * 100.0,
                lim.length_slack_m
        )));
    }
    let mut off: Vec<f64> = proj.iter().map(|x| x.1).collect();
    off.sort_by(f64::total_cmp);
    let (median_offset_m, max_offset_m) = (off[off.len() / 2], *off.last().unwrap());
    if median_offset_m > lim.median_offset_m || max_offset_m > lim.max_offset_m {
        let why = format!(
            "points lie {median_offset_m:.1} m (median) and up to {max_offset_m:.1} m from the matched route (limits {} / {} m)",
            lim.median_offset_m, lim.max_offset_m
        );
        return Err(cut_or(why));
    }
    let scale = matched_m / recorded_m;
    let odo_s: Vec<f64> = odo.iter().map(|x| x * scale).collect();
    if let Some((k, slip)) = proj.iter().zip(&odo_s).map(|(p, s)| (p.0 - s).abs()).enumerate().max_by(|a, b| a.1.total_cmp(&b.1)) {
        if slip > lim.max_slip_m {
            return Err(cut_or(format!(
                "at t = {:.1} s the trace is {slip:.0} m from where its integrated speed puts it on the matched route (limit {} m)",
                trip.time_s[k], lim.max_slip_m
            )));
        }
    }
    let mut s: Vec<f64> = Vec::with_capacity(proj.len());
    for p in &proj {
        s.push(p.0.max(s.last().copied().unwrap_or(0.0)));
    }
    let (v, t) = on_grid(&d, &s, &trip.speed_mps, &trip.time_s);
    let (a, _) = accel_and_time(&d, &v, 0.1);
    // A piece that starts or ends moving (cut out of a longer drive, or a
    // log that begins in traffic): the PID starts and ends as the driver did.
    let ends = Ends::of_recorded(&v, MOVING_END_MPS);
    // The PID stage and the route-phase stages after it run again.
    if ends != Ends::AT_REST {
        let ctx = res.context(None);
        let from = p.stages.iter().position(|s| matches!(s.config, StageConfig::Pid(_))).unwrap_or(p.stages.len());
        for (st, phase) in p.stages.iter().zip(p.phases()).skip(from) {
            let ran = match &st.config {
                StageConfig::Pid(pp) => crate::stages::pid::run_with(pp, &ctx, &mut item, ends),
                c if phase == Scope::Route => c.run(&ctx, &mut item),
                _ => Ok(()),
            };
            ran.map_err(|e| Failure::Drop(format!("stage `{}` with the recorded ends ({ends:?}): {e}", st.id)))?;
        }
    }
    let mut df = item.frames.shift_remove(GRID).unwrap();
    for c in [Column::new("v_true_mps".into(), v), Column::new("a_true_mps2".into(), a), Column::new("time_true_s".into(), t)] {
        df.with_column(c).map_err(|e| Failure::Drop(e.to_string()))?;
    }
    Ok(Matched { df, recorded_m, matched_m, median_offset_m, max_offset_m })
}

/// Deepest halving of a piece whose match disagrees with it as a whole.
const MAX_HALVINGS: usize = 4;
/// Most matches tried for one trip (its pieces and their parts).
const MAX_ATTEMPTS: usize = 48;
/// Travel left out on each side of a break in the matched path, m.
const GAP_MARGIN_M: f64 = 15.0;

/// The usable pieces of the sample ranges `todo` of `trip`: each matched as
/// a whole if it can be, else split where the match says it failed (a
/// break in the matched path, a stretch off the route) or halved, and each
/// part tried again. Parts shorter than `lim.min_length_m` are dropped;
/// every part left out adds a reason to `dropped`. Kept pieces come back in
/// trip order.
fn pieces(
    p: &Pipeline,
    res: &Resources,
    lim: &MatchLimits,
    trip: &RecordedTrip,
    odometer: &[f64],
    todo: Vec<Range<usize>>,
    dropped: &mut Vec<String>,
) -> Vec<Matched> {
    let span = |r: &Range<usize>| format!("t = {:.0}–{:.0} s", trip.time_s[r.start], trip.time_s[r.end - 1]);
    let mut kept: Vec<(usize, Matched)> = Vec::new();
    // A stack, earliest part on top: (samples, halvings so far).
    let mut work: Vec<(Range<usize>, usize)> = todo.into_iter().rev().map(|r| (r, 0)).collect();
    let mut attempts = 0;
    while let Some((r, halvings)) = work.pop() {
        if r.len() < 2 {
            continue;
        }
        let len = odometer[r.end - 1] - odometer[r.start];
        if len < lim.min_length_m {
            dropped.push(format!("{}: {len:.0} m driven; a piece needs at least {:.0} m", span(&r), lim.min_length_m));
            continue;
        }
        if attempts == MAX_ATTEMPTS {
            dropped.push(format!("{}: not tried (more than {MAX_ATTEMPTS} matches for one trip)", span(&r)));
            continue;
        }
        attempts += 1;
        // Sub-ranges to try next, in trip order.
        let mut next: Vec<(Range<usize>, usize)> = Vec::new();
        match match_piece(p, res, lim, &slice(trip, &r)) {
            Ok(m) => kept.push((r.start, m)),
            Err(Failure::Drop(why)) => dropped.push(format!("{}: {why}", span(&r))),
            Err(Failure::Gap(why, before, after)) => {
                // The samples nearest the two ends of the break, and
                // GAP_MARGIN_M of travel either side, are left out.
                let near = |q: (f64, f64)| {
                    r.clone()
                        .min_by(|&i, &j| haversine_m(q, (trip.lat[i], trip.lon[i])).total_cmp(&haversine_m(q, (trip.lat[j], trip.lon[j]))))
                };
                let (Some(kb), Some(ka)) = (near(before), near(after)) else {
                    continue;
                };
                let (mut lo, mut hi) = (kb.min(ka), kb.max(ka));
                while lo > r.start && odometer[kb.min(ka)] - odometer[lo] < GAP_MARGIN_M {
                    lo -= 1;
                }
                while hi + 1 < r.end && odometer[hi] - odometer[kb.max(ka)] < GAP_MARGIN_M {
                    hi += 1;
                }
                dropped.push(format!("{}: left out where {why}", span(&(lo..hi + 1))));
                next.push((r.start..lo, halvings));
                next.push((hi + 1..r.end, halvings));
            }
            Err(Failure::OffRoute(why, off)) => {
                dropped.push(format!("{}: {why}; the samples off the route are left out", span(&r)));
                let mut k = 0;
                while k < off.len() {
                    let end = (k..off.len()).find(|&j| off[j]).unwrap_or(off.len());
                    next.push((r.start + k..r.start + end, halvings));
                    k = (end..off.len()).find(|&j| !off[j]).unwrap_or(off.len());
                }
            }
            Err(Failure::Disagrees(why)) => {
                if halvings >= MAX_HALVINGS || len < 2.0 * lim.min_length_m {
                    dropped.push(format!("{}: {why}", span(&r)));
                    continue;
                }
                let half = odometer[r.start] + 0.5 * len;
                let mid = (r.start + 1..r.end - 1).find(|&i| odometer[i] >= half).unwrap_or(r.start + r.len() / 2);
                next.push((r.start..mid, halvings + 1));
                next.push((mid..r.end, halvings + 1));
            }
        }
        work.extend(next.into_iter().rev());
    }
    kept.sort_by_key(|(start, _)| *start);
    kept.into_iter().map(|(_, m)| m).collect()
}

/// One trip: split at its breaks, each part matched (or split further), the
/// kept pieces tagged with their trip id (`<trip>` when the trip is kept
/// whole, `<trip>#1`, `<trip>#2`, … for its pieces), driver and split.
fn one_trip(p: &Pipeline, res: &Resources, lim: &MatchLimits, trip: &RecordedTrip, split: &str) -> (TripOutcome, Option<DataFrame>) {
    let mut o = TripOutcome {
        driver: trip.driver.clone(),
        trip: trip.trip.clone(),
        file: trip.file.clone(),
        split: split.to_string(),
        samples: trip.time_s.len(),
        duration_s: trip.time_s.last().copied().unwrap_or(0.0) - trip.time_s.first().copied().unwrap_or(0.0),
        ..Default::default()
    };
    if let Some(pr) = &trip.problem {
        o.rejected = Some(pr.clone());
        return (o, None);
    }
    let odo = odometer(trip);
    o.recorded_m = *odo.last().unwrap_or(&0.0);
    if o.recorded_m < lim.min_length_m {
        o.rejected = Some(format!("{:.0} m driven; a trip needs at least {:.0} m", o.recorded_m, lim.min_length_m));
        return (o, None);
    }
    let mut dropped = Vec::new();
    let cuts: Vec<usize> = std::iter::once(0).chain(breaks(trip)).chain(std::iter::once(trip.time_s.len())).collect();
    o.breaks = cuts.len() - 2;
    let kept = pieces(p, res, lim, trip, &odo, cuts.windows(2).map(|w| w[0]..w[1]).collect(), &mut dropped);
    o.pieces = kept.len();
    o.kept_m = kept.iter().map(|m| m.recorded_m).sum();
    o.matched_m = kept.iter().map(|m| m.matched_m).sum();
    o.median_offset_m = kept.iter().map(|m| m.median_offset_m).fold(0.0, f64::max);
    o.max_offset_m = kept.iter().map(|m| m.max_offset_m).fold(0.0, f64::max);
    o.dropped = dropped.join("; ");
    if kept.is_empty() {
        // The first reason is the whole trip's (or its first part's).
        o.rejected = Some(
            dropped.first().map(|d| d.split_once(": ").map_or(d.as_str(), |x| x.1).to_string()).unwrap_or_else(|| "no usable piece".into()),
        );
        return (o, None);
    }
    let whole = kept.len() == 1 && o.breaks == 0 && dropped.is_empty();
    let mut frames = Vec::with_capacity(kept.len());
    for (k, m) in kept.into_iter().enumerate() {
        let id = if whole { trip.trip.clone() } else { format!("{}#{}", trip.trip, k + 1) };
        let mut df = m.df;
        let n = df.height();
        for c in [
            Column::new("trip_id".into(), vec![id; n]),
            Column::new("driver_id".into(), vec![trip.driver.clone(); n]),
            Column::new("split".into(), vec![split.to_string(); n]),
        ] {
            if let Err(e) = df.with_column(c) {
                o.rejected = Some(e.to_string());
                return (o, None);
            }
        }
        frames.push(df);
    }
    (o, crate::pipeline::journal::concat(frames))
}

/// Speed and time at each grid metre, linear in distance between samples.
/// Standing samples (no distance) keep their speed, 0, at that metre.
fn on_grid(d: &[f64], s: &[f64], v: &[f64], t: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let (mut vo, mut to) = (Vec::with_capacity(d.len()), Vec::with_capacity(d.len()));
    let mut k = 0usize;
    for &x in d {
        while k + 1 < s.len() && s[k + 1] < x {
            k += 1;
        }
        if k + 1 >= s.len() {
            vo.push(*v.last().unwrap());
            to.push(*t.last().unwrap());
            continue;
        }
        // The first sample at or past x, and the last one before it.
        let (s0, s1) = (s[k], s[k + 1]);
        let w = if s1 > s0 { ((x - s0) / (s1 - s0)).clamp(0.0, 1.0) } else { 1.0 };
        vo.push(v[k] + w * (v[k + 1] - v[k]));
        to.push(t[k] + w * (t[k + 1] - t[k]));
    }
    (vo, to)
}

/// Ingest every trip: returns the outcomes in input order, and writes the
/// per-driver datasets and `trips.csv` into `out`.
pub fn ingest(
    p: &Pipeline,
    trips: &[RecordedTrip],
    lim: &MatchLimits,
    seed: u64,
    out: &Path,
    progress: bool,
) -> Result<Vec<TripOutcome>, IngestError> {
    std::fs::create_dir_all(out).map_err(|e| IngestError::Write { path: out.into(), message: e.to_string() })?;
    // The route phase's resources (the PID tables when the pipeline's route
    // phase has a `pid` stage; no driver models: the route phase runs alone).
    let res = Resources::build(p, Needs { pid_tables: true, models: None, refresh: false })
        .map_err(|e| IngestError::Input(e.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("; ")))?;
    // Start (or reach) the server before the workers need it.
    if let Some(v) = &res.services.valhalla {
        v.client().map_err(|e| IngestError::Input(e.to_string()))?;
    }
    let split = splits(trips, seed);
    let bar = crate::output::progress_bar(trips.len() as u64, progress, "trips");
    // In chunks, as `run` does: a worker waiting on polars' own pool (a
    // cache read) takes other trips of ours meanwhile, each of which can wait
    // the same way; over every trip at once that nests until the stack runs
    // out. A chunk bounds the nesting.
    let chunk = 8 * rayon::current_num_threads().max(1);
    let mut results: Vec<(TripOutcome, Option<DataFrame>)> = Vec::with_capacity(trips.len());
    for part in trips.chunks(chunk) {
        results.par_extend(part.par_iter().map(|t| {
            let r = one_trip(p, &res, lim, t, split.get(&t.trip).copied().unwrap_or("train"));
            bar.inc(1);
            r
        }));
    }
    bar.finish_and_clear();
    res.services.shutdown();
    let mut by_driver: BTreeMap<String, Vec<DataFrame>> = BTreeMap::new();
    let mut outcomes = Vec::with_capacity(results.len());
    for (o, df) in results {
        if let Some(df) = df {
            by_driver.entry(o.driver.clone()).or_default().push(df);
        }
        outcomes.push(o);
    }
    for (driver, frames) in by_driver {
        let path = out.join(format!("{driver}.parquet"));
        let mut df = crate::pipeline::journal::concat(frames).unwrap_or_default();
        crate::output::write_parquet(&path, &mut df).map_err(|e| IngestError::Write { path: path.clone(), message: e.to_string() })?;
    }
    write_report(&out.join("trips.csv"), &outcomes)?;
    Ok(outcomes)
}

fn write_report(path: &Path, outcomes: &[TripOutcome]) -> Result<(), IngestError> {
    let mut s = String::from("driver_id,trip_id,split,status,samples,duration_s,recorded_m,kept_m,pieces,breaks,matched_m,median_offset_m,max_offset_m,file,reason,dropped\n");
    for o in outcomes {
        let q = |x: &str| format!("\"{}\"", x.replace('"', "\"\""));
        s.push_str(&format!(
            "{},{},{},{},{},{:.1},{:.1},{:.1},{},{},{:.1},{:.2},{:.2},{},{},{}\n",
            q(&o.driver),
            q(&o.trip),
            o.split,
            if o.rejected.is_some() { "rejected" } else { "accepted" },
            o.samples,
            o.duration_s,
            o.recorded_m,
            o.kept_m,
            o.pieces,
            o.breaks,
            o.matched_m,
            o.median_offset_m,
            o.max_offset_m,
            q(&o.file),
            q(o.rejected.as_deref().unwrap_or("")),
            q(&o.dropped)
        ));
    }
    crate::output::write_atomic(path, |f| {
        use std::io::Write;
        f.write_all(s.as_bytes()).map_err(|e| crate::output::OutputError::Io { path: path.to_path_buf(), source: e })
    })
    .map_err(|e| IngestError::Write { path: path.into(), message: e.to_string() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_are_by_route_and_70_15_15() {
        let trips: Vec<RecordedTrip> = ["calm", "brisk"]
            .iter()
            .flat_map(|d| (0..100).map(move |k| RecordedTrip { driver: d.to_string(), trip: format!("t{k}"), ..Default::default() }))
            .collect();
        let s = splits(&trips, 7);
        assert_eq!(s.len(), 100);
        let count = |w: &str| s.values().filter(|v| **v == w).count();
        assert_eq!((count("train"), count("validation"), count("test")), (70, 15, 15));
        assert_ne!(splits(&trips, 8), s, "the seed changes the split");
    }

    #[test]
    fn a_log_breaks_at_gaps_and_at_jumps_no_speed_explains() {
        // 1 Hz along a meridian at 10 m/s (~9e-5° a second); a 12 s gap
        // after sample 4, a 300 m jump at sample 8, a stop at 10–11.
        let mut t = RecordedTrip::default();
        let mut lat = 60.0;
        for i in 0..14 {
            let dt = if i == 5 { 12.0 } else { 1.0 };
            let time = t.time_s.last().map_or(0.0, |x| x + dt);
            lat += if i == 8 {
                300.0 / 111_000.0
            } else if i == 0 || i == 11 {
                0.0
            } else {
                10.0 / 111_000.0
            };
            t.time_s.push(time);
            t.lat.push(lat);
            t.lon.push(25.0);
            t.speed_mps.push(if i == 11 { 0.0 } else { 10.0 });
        }
        // The 12 s gap (even with the right distance for it) and the jump.
        assert_eq!(breaks(&t), vec![5, 8]);
        let piece = slice(&t, &(5..8));
        assert_eq!((piece.time_s.len(), piece.time_s[0], piece.lat[0]), (3, t.time_s[5], t.lat[5]));
    }

    #[test]
    fn speed_goes_on_the_grid_by_distance_and_keeps_stops() {
        // 0 → 10 m/s over 50 m, a stop at 50 m, then on to 100 m.
        let s = [0.0, 50.0, 50.0, 50.0, 100.0];
        let v = [0.0, 10.0, 0.0, 0.0, 10.0];
        let t = [0.0, 10.0, 12.0, 20.0, 30.0];
        let d: Vec<f64> = (0..=100).map(|i| i as f64).collect();
        let (vg, tg) = on_grid(&d, &s, &v, &t);
        assert!((vg[25] - 5.0).abs() < 1e-9);
        assert_eq!(vg[50], 10.0, "arriving at the stop metre");
        assert!(vg[51] < 1.0, "leaving from standstill: {}", vg[51]);
        assert!(tg[100] == 30.0 && tg[25] == 5.0);
    }
}
