//! Valhalla responses → one row per metre of the matched route.
//!
//! Pure computation: the I/O lives in the `features` stage. Columns and how
//! each is derived are documented in docs/route-features.md.

use crate::valhalla::api::{LocateResult, SpeedLimit, TraceEdge, TraceResponse};
use crate::valhalla::polyline;

use super::geometry::{bearing_deg, cumulative_m, heading_diff};
use super::grade;

/// Speed assumed for `maxspeed=unlimited`, km/h (the German advisory speed).
pub const UNLIMITED_KPH: f64 = 130.0;

#[derive(Clone, Debug, PartialEq)]
pub struct GridParams {
    /// Metres between the points sent to `/height`.
    pub height_stride_m: usize,
    /// Window of the elevation moving average, m.
    pub grade_window_m: usize,
}

impl Default for GridParams {
    fn default() -> Self {
        GridParams { height_stride_m: 5, grade_window_m: 40 }
    }
}

/// Signs found by `/locate` for one matched edge.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EdgeSigns {
    pub stop_sign: bool,
    pub yield_sign: bool,
    pub link: bool,
    /// No located edge matched this one (flags default to false).
    pub unmatched: bool,
}

/// The matched path: decoded shape and cumulative distances.
#[derive(Debug)]
pub struct Matched {
    pub pts: Vec<(f64, f64)>,
    pub cum: Vec<f64>,
}

/// The per-metre table, column by column.
#[derive(Clone, Debug, Default)]
pub struct Grid {
    pub distance_m: Vec<f64>,
    pub lat: Vec<f64>,
    pub lon: Vec<f64>,
    pub heading_deg: Vec<f64>,
    pub speed_limit_kph: Vec<f64>,
    pub speed_limit_inferred: Vec<bool>,
    pub edge_speed_kph: Vec<f64>,
    pub curvature: Vec<f64>,
    pub traffic_signal: Vec<bool>,
    pub stop_sign: Vec<bool>,
    pub yield_sign: Vec<bool>,
    pub roundabout: Vec<bool>,
    pub road_class: Vec<String>,
    pub link: Vec<bool>,
    pub intersection: Vec<bool>,
    pub heading_change_deg: Vec<f64>,
    pub edge_position: Vec<f64>,
    pub edge_index: Vec<i64>,
    pub way_id: Vec<i64>,
    pub start_stop: Vec<bool>,
    pub elevation_raw_m: Vec<f64>,
    pub elevation_m: Vec<f64>,
    pub grade_raw: Vec<f64>,
    pub grade: Vec<f64>,
    /// No elevation data: elevations and grades are 0 (`elevation: flat`).
    pub elevation_flat: Vec<bool>,
}

/// Decode and check the trace response: edges contiguous, indices in range,
/// reported lengths consistent with the geometry.
pub fn matched(t: &TraceResponse) -> Result<Matched, String> {
    let pts = polyline::decode(&t.shape).map_err(|e| format!("matched shape: {e}"))?;
    if pts.len() < 2 {
        return Err(format!("matched shape has {} point(s); the route is too short to match", pts.len()));
    }
    if t.edges.is_empty() {
        return Err("map matching returned no edges".into());
    }
    let last = pts.len() - 1;
    for (i, e) in t.edges.iter().enumerate() {
        if e.begin_shape_index > e.end_shape_index || e.end_shape_index > last {
            return Err(format!(
                "edge {i}: shape indices {}..{} outside the matched shape (0..{last})",
                e.begin_shape_index, e.end_shape_index
            ));
        }
        if i > 0 && e.begin_shape_index != t.edges[i - 1].end_shape_index {
            return Err(format!(
                "edge {i} starts at shape point {} but edge {} ends at {}: the matched path is discontinuous (part of the trace could not be matched, e.g. against a one-way street or across a gap in the map)",
                e.begin_shape_index,
                i - 1,
                t.edges[i - 1].end_shape_index
            ));
        }
    }
    if t.edges[0].begin_shape_index != 0 || t.edges[t.edges.len() - 1].end_shape_index != last {
        return Err("edges do not cover the matched shape".into());
    }
    let cum = cumulative_m(&pts);
    let geo = cum[last];
    let reported: f64 = t.edges.iter().map(|e| e.length * 1000.0).sum();
    let tol = 20.0 + 0.05 * geo + 0.5 * t.edges.len() as f64;
    if (reported - geo).abs() > tol {
        return Err(format!("edge lengths add up to {reported:.0} m but the matched shape is {geo:.0} m"));
    }
    Ok(Matched { pts, cum })
}

/// Where the matched path of `t` breaks off: the last point of the edge
/// before the first gap between consecutive edges and the first point of
/// the edge after it (lat, lon), if the shape decodes and there is a gap.
pub fn first_gap(t: &TraceResponse) -> Option<((f64, f64), (f64, f64))> {
    let pts = polyline::decode(&t.shape).ok()?;
    let i = (1..t.edges.len()).find(|&i| t.edges[i].begin_shape_index != t.edges[i - 1].end_shape_index)?;
    Some((*pts.get(t.edges[i - 1].end_shape_index)?, *pts.get(t.edges[i].begin_shape_index)?))
}

/// The point half way along each edge, where `/locate` is asked about it.
pub fn edge_midpoints(t: &TraceResponse, m: &Matched) -> Vec<(f64, f64)> {
    t.edges
        .iter()
        .map(|e| {
            let target = 0.5 * (m.cum[e.begin_shape_index] + m.cum[e.end_shape_index]);
            point_at(m, target, e.begin_shape_index).0
        })
        .collect()
}

/// (point, segment index) at distance `d` along the path, searching from segment `from`.
fn point_at(m: &Matched, d: f64, from: usize) -> ((f64, f64), usize) {
    let mut k = from.min(m.pts.len() - 2);
    while k + 1 < m.pts.len() - 1 && m.cum[k + 1] < d {
        k += 1;
    }
    let seg = m.cum[k + 1] - m.cum[k];
    let f = if seg > 0.0 { ((d - m.cum[k]) / seg).clamp(0.0, 1.0) } else { 0.0 };
    let (a, b) = (m.pts[k], m.pts[k + 1]);
    ((a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1)), k)
}

/// Which located edge is ours: same OSM way, heading within 60° of travel.
pub fn signs_for(edge: &TraceEdge, travel_heading: f64, r: &LocateResult) -> EdgeSigns {
    let same_way = |w: Option<u64>| edge.way_id.is_some() && w == edge.way_id;
    let best = r
        .edges
        .iter()
        .filter(|l| same_way(l.edge_info.way_id) && heading_diff(l.heading, travel_heading).abs() < 60.0)
        .min_by(|a, b| heading_diff(a.heading, travel_heading).abs().total_cmp(&heading_diff(b.heading, travel_heading).abs()));
    match best {
        Some(l) => {
            EdgeSigns { stop_sign: l.edge.stop_sign, yield_sign: l.edge.yield_sign, link: l.edge.classification.link, unmatched: false }
        }
        None => EdgeSigns { unmatched: true, ..Default::default() },
    }
}

/// Travel heading at the middle of each edge.
pub fn edge_headings(t: &TraceResponse, m: &Matched) -> Vec<f64> {
    t.edges
        .iter()
        .map(|e| {
            let target = 0.5 * (m.cum[e.begin_shape_index] + m.cum[e.end_shape_index]);
            let (_, k) = point_at(m, target, e.begin_shape_index);
            bearing_deg(m.pts[k], m.pts[k + 1])
        })
        .collect()
}

/// Number of metre rows for a matched path (metres 0..=floor(length)).
pub fn rows(m: &Matched) -> usize {
    m.cum[m.cum.len() - 1].floor() as usize + 1
}

/// Points every `stride` metres (and the last metre), where heights are asked.
pub fn height_points(m: &Matched, stride: usize) -> Vec<(f64, f64)> {
    let n = rows(m);
    let mut out = Vec::new();
    let mut d = 0;
    let mut k = 0;
    loop {
        let (p, kk) = point_at(m, d as f64, k);
        k = kk;
        out.push(p);
        if d + stride >= n {
            break;
        }
        d += stride;
    }
    let (p, _) = point_at(m, (n - 1) as f64, k);
    out.push(p);
    out
}

/// Build the grid. `signs[i]` belongs to `t.edges[i]`; `heights` to `height_points`.
pub fn build(t: &TraceResponse, m: &Matched, signs: &[EdgeSigns], heights: Option<&[Option<f64>]>, p: &GridParams) -> Result<Grid, String> {
    if signs.len() != t.edges.len() {
        return Err(format!("{} locate results for {} edges", signs.len(), t.edges.len()));
    }
    let n = rows(m);
    let mut g = Grid::default();
    let (mut k, mut e) = (0usize, 0usize);
    let ne = t.edges.len();
    let edge_start = |i: usize| m.cum[t.edges[i].begin_shape_index];
    let edge_end = |i: usize| m.cum[t.edges[i].end_shape_index];
    for metre in 0..n {
        let d = metre as f64;
        let (pt, kk) = point_at(m, d, k);
        k = kk;
        // Advance past edges that end at or before this metre (zero-length ones included).
        while e + 1 < ne && edge_end(e) <= d {
            e += 1;
        }
        let ed = &t.edges[e];
        let (lo, hi) = (edge_start(e), edge_end(e));
        let frac = if hi > lo { ((d - lo) / (hi - lo)).clamp(0.0, 1.0) } else { 1.0 };
        let spa = if e == 0 { ed.source_percent_along.unwrap_or(0.0) } else { 0.0 };
        let tpa = if e == ne - 1 { ed.target_percent_along.unwrap_or(1.0) } else { 1.0 };
        let (limit, inferred) = match &ed.speed_limit {
            Some(SpeedLimit::Kph(x)) if *x > 0.0 && x.is_finite() => (*x, false),
            Some(SpeedLimit::Text(s)) if s == "unlimited" => (UNLIMITED_KPH, true),
            _ => (ed.speed, true),
        };
        g.distance_m.push(d);
        g.lat.push(pt.0);
        g.lon.push(pt.1);
        g.heading_deg.push(bearing_deg(m.pts[k], m.pts[k + 1]));
        g.speed_limit_kph.push(limit);
        g.speed_limit_inferred.push(inferred);
        g.edge_speed_kph.push(ed.speed);
        g.curvature.push(ed.curvature);
        g.roundabout.push(ed.roundabout);
        g.road_class.push(ed.road_class.clone());
        g.link.push(signs[e].link);
        g.edge_position.push(spa + frac * (tpa - spa));
        g.edge_index.push(e as i64);
        g.way_id.push(ed.way_id.map(|w| w as i64).unwrap_or(-1));
    }
    g.traffic_signal = vec![false; n];
    g.stop_sign = vec![false; n];
    g.yield_sign = vec![false; n];
    g.intersection = vec![false; n];
    g.heading_change_deg = vec![0.0; n];
    // Nodes between edges: intersections, heading changes, node signals; the
    // edge flags (interior signal, stop and yield signs) act at the edge's end.
    for i in 0..ne {
        let ed = &t.edges[i];
        let at = (edge_end(i).round() as usize).min(n - 1);
        let node = ed.end_node.clone().unwrap_or_default();
        if ed.traffic_signal || node.traffic_signal {
            g.traffic_signal[at] = true;
        }
        if signs[i].stop_sign {
            g.stop_sign[at] = true;
        }
        if signs[i].yield_sign {
            g.yield_sign[at] = true;
        }
        if i + 1 < ne {
            let turn = heading_diff(ed.end_heading, t.edges[i + 1].begin_heading);
            if !node.intersecting_edges.is_empty() {
                g.intersection[at] = true;
                if turn.abs() > g.heading_change_deg[at].abs() {
                    g.heading_change_deg[at] = turn;
                }
            }
        }
    }
    g.start_stop = (0..n).map(|i| g.traffic_signal[i] || g.stop_sign[i] || g.yield_sign[i]).collect();

    // Elevation and grade: none in flat mode (a level road everywhere).
    let Some(heights) = heights else {
        g.elevation_raw_m = vec![0.0; n];
        g.elevation_m = vec![0.0; n];
        g.grade = vec![0.0; n];
        g.grade_raw = vec![0.0; n];
        g.elevation_flat = vec![true; n];
        return Ok(g);
    };
    g.elevation_flat = vec![false; n];
    let stride = p.height_stride_m.max(1);
    let want = height_points(m, stride).len();
    if heights.len() != want {
        return Err(format!("{} heights for {want} points", heights.len()));
    }
    let missing = heights.iter().filter(|h| h.is_none_or(|x| !x.is_finite())).count();
    if missing == want {
        return Err(format!(
            "/height has no elevation for any of the route's {want} points: the map dataset has no DEM here (built without \
             `--dem`, or its tiles do not cover the route). Rebuild with `bev-batch valhalla build --pbf … --dem DIR` \
             (SRTM or Copernicus 1° `.hgt` tiles, see docs/route-features.md, \"Elevation\"), or set `elevation: flat` on the \
             features stage to run with grade 0"
        ));
    }
    if missing > 0 {
        return Err(format!(
            "/height has no elevation for {missing} of {want} points: the DEM does not cover the whole route (add the \
             missing 1° `.hgt` tiles and rebuild, or set `elevation: flat` on the features stage)"
        ));
    }
    let hs: Vec<f64> = heights.iter().map(|h| h.unwrap_or(0.0)).collect();
    // The last sample is at metre n−1, possibly closer than `stride` to the one before.
    let mut raw = grade::to_metres(&hs[..hs.len() - 1], stride, n);
    if let (Some(&last), Some(r)) = (hs.last(), raw.last_mut()) {
        *r = last;
    }
    let (z, gr) = grade::smooth(&raw, p.grade_window_m);
    let raw_grade = grade::slope(&raw);
    g.elevation_raw_m = raw;
    g.elevation_m = z;
    g.grade = gr;
    g.grade_raw = raw_grade;
    Ok(g)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn edge(limit: u32, b: usize, e: usize, len_km: f64) -> serde_json::Value {
        serde_json::json!({"speed_limit": limit, "speed": limit, "road_class": "primary", "use": "road",
            "begin_heading": 0, "end_heading": 0, "curvature": 0, "length": len_km,
            "begin_shape_index": b, "end_shape_index": e, "way_id": limit,
            "end_node": {"intersecting_edges": [{"begin_heading": 90}], "traffic_signal": limit == 40}})
    }

    #[test]
    fn a_zero_length_edge_does_not_freeze_the_attributes() {
        // Three points 100 m apart going north; edge B has zero length at 100 m.
        let pts = [(60.0, 24.0), (60.0 + 100.0 / 111_195.0, 24.0), (60.0 + 200.0 / 111_195.0, 24.0)];
        let t: TraceResponse = serde_json::from_value(serde_json::json!({
            "shape": polyline::encode(&pts),
            "edges": [edge(30, 0, 1, 0.1), edge(40, 1, 1, 0.0), edge(50, 1, 2, 0.1)],
        }))
        .unwrap();
        let m = matched(&t).unwrap();
        let n = rows(&m);
        let signs = vec![EdgeSigns::default(); 3];
        let heights = vec![Some(10.0); height_points(&m, 5).len()];
        let g = build(&t, &m, &signs, Some(&heights), &GridParams::default()).unwrap();
        assert!(n >= 199);
        assert_eq!(g.speed_limit_kph[50], 30.0);
        assert_eq!(g.speed_limit_kph[150], 50.0, "the edge after the zero-length one applies");
        assert_eq!(g.edge_index[150], 2);
        assert!(g.traffic_signal[100], "the zero-length edge's end-node signal is kept");
        assert!((g.edge_position[150] - 0.5).abs() < 0.02);
    }

    #[test]
    fn inconsistent_responses_are_errors() {
        let pts = [(60.0, 24.0), (60.001, 24.0)];
        let mut bad: TraceResponse = serde_json::from_value(serde_json::json!({
            "shape": polyline::encode(&pts), "edges": [edge(30, 0, 1, 0.5)]}))
        .unwrap();
        assert!(matched(&bad).unwrap_err().contains("edge lengths add up to 500 m"));
        bad.edges[0].end_shape_index = 5;
        assert!(matched(&bad).unwrap_err().contains("outside the matched shape"));
        let missing: Result<TraceResponse, _> = serde_json::from_value(serde_json::json!({
            "shape": polyline::encode(&pts), "edges": [{"speed": 30}]}));
        assert!(missing.unwrap_err().to_string().contains("missing field"));
    }
}
