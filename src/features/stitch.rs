//! Long traces: Valhalla map-matches at most `max_shape` points (16 000 in
//! our config) and 200 km per request. A longer trace (a day of 1 Hz
//! logging, a 10 Hz log, a long GPX export) is cut into overlapping chunks,
//! each matched on its own, and the matches are joined at a graph edge both
//! contain, in the middle of their overlap: far from either chunk's ends,
//! where map matching lacks context. Up to the join's node the result is the
//! first match, from it the second, so the grid built from the joined
//! response has no seam (same shape points, same edges, renumbered).
//!
//! Pure functions on responses; the requests are in `stages::features`.

use std::ops::Range;

use crate::features::geometry::{cumulative_m, haversine_m};
use crate::valhalla::api::TraceResponse;
use crate::valhalla::polyline;

/// A chunk ends before this many metres of trace (Valhalla's
/// `service_limits.trace.max_distance` is 200 km).
pub const MAX_CHUNK_M: f64 = 150_000.0;
/// An overlap spans at least this many points and metres (an edge of a
/// motorway can be a kilometre long; the join needs a whole one inside).
const MIN_OVERLAP_POINTS: usize = 200;
const MIN_OVERLAP_M: f64 = 2_000.0;

/// A chunk of the trace and how far (m, along the trace) it overlaps the
/// previous chunk (0 for the first).
#[derive(Clone, Debug, PartialEq)]
pub struct Chunk {
    pub points: Range<usize>,
    pub overlap_m: f64,
}

/// Cut `pts` into chunks of at most `max_points` points and
/// [`MAX_CHUNK_M`] metres, each overlapping the one before by at least
/// [`MIN_OVERLAP_POINTS`] points and [`MIN_OVERLAP_M`] (at most half a chunk).
/// One chunk when the trace fits.
pub fn chunks(pts: &[(f64, f64)], max_points: usize) -> Vec<Chunk> {
    let cum = cumulative_m(pts);
    let n = pts.len();
    let max_points = max_points.max(4);
    let mut out = Vec::new();
    let mut start = 0;
    let mut overlap_m = 0.0;
    loop {
        let mut end = (start + max_points).min(n);
        while end > start + 2 && cum[end - 1] - cum[start] > MAX_CHUNK_M {
            end -= 1;
        }
        out.push(Chunk { points: start..end, overlap_m });
        if end == n {
            return out;
        }
        // Walk back from the chunk's end until the overlap is long enough.
        let half = start + (end - start) / 2;
        let mut next = end - 1;
        while next > half && (end - next < MIN_OVERLAP_POINTS || cum[end - 1] - cum[next] < MIN_OVERLAP_M) {
            next -= 1;
        }
        overlap_m = cum[end - 1] - cum[next];
        start = next;
    }
}

/// Join two consecutive chunks' matches (`b`'s trace starts `overlap_m`
/// before `a`'s ends). The join is an edge (by Valhalla's edge id) whole in
/// both — not the first or last edge of either, whose ends are partial —
/// whose position measured back from `a`'s end and forward from `b`'s start
/// adds up to the overlap (so a lap that passes the same edge again is not
/// taken for it), as far from both ends as possible.
pub fn join(a: &TraceResponse, b: &TraceResponse, overlap_m: f64) -> Result<TraceResponse, String> {
    let pa = polyline::decode(&a.shape).map_err(|e| format!("first match's shape: {e}"))?;
    let pb = polyline::decode(&b.shape).map_err(|e| format!("second match's shape: {e}"))?;
    let (ca, cb) = (cumulative_m(&pa), cumulative_m(&pb));
    let len_a = ca.last().copied().unwrap_or(0.0);
    let inner = |n: usize| 1..n.saturating_sub(1);
    let tol = 0.25 * overlap_m + 100.0;
    let mut best: Option<(f64, usize, usize)> = None;
    for ib in inner(b.edges.len()) {
        let Some(id) = b.edges[ib].id else { continue };
        let from_b_start = cb[b.edges[ib].begin_shape_index.min(cb.len() - 1)];
        if from_b_start > overlap_m + tol {
            break;
        }
        for ia in inner(a.edges.len()) {
            if a.edges[ia].id != Some(id) {
                continue;
            }
            let to_a_end = len_a - ca[a.edges[ia].begin_shape_index.min(ca.len() - 1)];
            if (to_a_end + from_b_start - overlap_m).abs() > tol {
                continue;
            }
            let margin = to_a_end.min(from_b_start);
            if best.is_none_or(|(m, _, _)| margin > m) {
                best = Some((margin, ia, ib));
            }
        }
    }
    let Some((_, ia, ib)) = best else {
        return Err(format!(
            "no road edge is matched in both of two consecutive chunks' overlap ({overlap_m:.0} m of trace): the trace may leave the road network there"
        ));
    };
    let (sa, sb) = (a.edges[ia].begin_shape_index, b.edges[ib].begin_shape_index);
    let gap = haversine_m(pa[sa], pb[sb]);
    if gap > 0.5 {
        return Err(format!("the two matches of edge {} start {gap:.1} m apart", b.edges[ib].id.unwrap_or(0)));
    }
    let mut shape = pa[..=sa].to_vec();
    shape.extend_from_slice(&pb[sb + 1..]);
    let mut edges = a.edges[..ia].to_vec();
    edges.extend(b.edges[ib..].iter().map(|e| {
        let mut e = e.clone();
        e.begin_shape_index = e.begin_shape_index - sb + sa;
        e.end_shape_index = e.end_shape_index - sb + sa;
        e
    }));
    Ok(TraceResponse { shape: polyline::encode(&shape), edges })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points every `step` m going east from (60, 24) for `len` m.
    fn line(len: f64, step: f64) -> Vec<(f64, f64)> {
        let k = 1.0 / (111_195.0 * 60f64.to_radians().cos());
        (0..=((len / step) as usize)).map(|i| (60.0, 24.0 + i as f64 * step * k)).collect()
    }

    #[test]
    fn chunks_cover_the_trace_and_overlap_enough() {
        let pts = line(50_000.0, 1.0);
        let c = chunks(&pts, 16_000);
        assert_eq!(c[0].points, 0..16_000);
        assert_eq!(c.last().unwrap().points.end, pts.len());
        for w in c.windows(2) {
            let shared = w[0].points.end - w[1].points.start;
            assert!(shared >= MIN_OVERLAP_POINTS && w[1].overlap_m >= MIN_OVERLAP_M - 1.0, "{w:?}");
        }
        assert_eq!(chunks(&pts[..16_000], 16_000).len(), 1);
        // Sparse points: the 150 km limit cuts, the overlap is still ≥ 200 points.
        let sparse = line(400_000.0, 100.0);
        let c = chunks(&sparse, 16_000);
        assert!(c.len() >= 3 && c.iter().all(|k| k.points.len() <= 1_501), "{c:?}");
        assert!(c.windows(2).all(|w| w[0].points.end - w[1].points.start >= MIN_OVERLAP_POINTS));
    }

    fn edge(id: u64, b: usize, e: usize) -> serde_json::Value {
        serde_json::json!({"id": id, "speed": 50, "road_class": "primary", "use": "road", "begin_heading": 90,
            "end_heading": 90, "curvature": 0, "length": 0.1, "begin_shape_index": b, "end_shape_index": e})
    }

    /// A match of `pts` with one edge per `per` points, ids from `first_id`.
    fn response(pts: &[(f64, f64)], per: usize, first_id: u64) -> TraceResponse {
        let n = (pts.len() - 1) / per;
        let edges: Vec<_> = (0..n).map(|i| edge(first_id + i as u64, i * per, ((i + 1) * per).min(pts.len() - 1))).collect();
        serde_json::from_value(serde_json::json!({"shape": polyline::encode(pts), "edges": edges})).unwrap()
    }

    #[test]
    fn a_join_is_seamless_and_a_lap_is_not_taken_for_the_overlap() {
        // 1 m points, 100 m edges; a = metres 0..3000, b = metres 2000..5000.
        let pts = line(5_000.0, 1.0);
        let a = response(&pts[..=3000], 100, 0);
        let b = response(&pts[2000..], 100, 20);
        let j = join(&a, &b, 1000.0).unwrap();
        let whole = response(&pts, 100, 0);
        assert_eq!(polyline::decode(&j.shape).unwrap(), polyline::decode(&whole.shape).unwrap());
        let ids: Vec<_> = j.edges.iter().map(|e| (e.id, e.begin_shape_index, e.end_shape_index)).collect();
        let want: Vec<_> = whole.edges.iter().map(|e| (e.id, e.begin_shape_index, e.end_shape_index)).collect();
        assert_eq!(ids, want);

        // The same ids again 2 km further on (a lap): still joined in the overlap.
        let mut lap = response(&pts[2000..], 100, 20);
        for e in lap.edges.iter_mut().skip(20) {
            e.id = e.id.map(|i| i - 20);
        }
        let j = join(&a, &lap, 1000.0).unwrap();
        assert_eq!(j.edges.len(), whole.edges.len());
        // Nothing in common: an error that says where.
        let other = response(&pts[2000..], 100, 1_000);
        assert!(join(&a, &other, 1000.0).unwrap_err().contains("overlap (1000 m of trace)"));
    }
}
