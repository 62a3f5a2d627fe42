//! Route features (paper module 2): map-match the route with Valhalla and
//! put its attributes on a 1 m grid.
//!
//! Reads  `route.lat, route.lon` (deg).
//! Writes frame `grid`, one row per metre of the matched path (see
//! [`GRID_COLUMNS`] and docs/route-features.md for each column's source and unit).
//!
//! Requests: `/trace_attributes` (one), `/locate` (verbose, one point per
//! matched edge, in batches of 20), `/height` (a point every
//! `height_stride_m`, in batches; none with `elevation: flat`). The result is cached by content; a hit
//! sends no request.

use polars::prelude::*;
use serde::Deserialize;

use super::{ColumnSpec, StageContext, StageError};
use crate::features::cache;
use crate::features::geometry::{check_point, haversine_m};
use crate::features::grid::{self, Grid, GridParams};
pub use crate::features::{GRID, GRID_COLUMNS};
use crate::frames::ItemData;
pub use crate::valhalla::spec::MAX_TRACE_POINTS;
use crate::sources::ROUTE_FRAME;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShapeMatch {
    /// HMM map matching: for GPS-like or hand-drawn shapes.
    MapSnap,
    /// Exact edge walk: for shapes Valhalla produced itself.
    EdgeWalk,
    /// Edge walk, falling back to map snap.
    WalkOrSnap,
}

impl ShapeMatch {
    pub fn as_str(self) -> &'static str {
        match self {
            ShapeMatch::MapSnap => "map_snap",
            ShapeMatch::EdgeWalk => "edge_walk",
            ShapeMatch::WalkOrSnap => "walk_or_snap",
        }
    }
}

/// Where elevations come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Elevation {
    /// Valhalla's `/height` on the dataset's DEM; a route without elevation
    /// data fails, saying how to add a DEM.
    #[default]
    Dem,
    /// No DEM: every metre at elevation 0, grade 0, `elevation_flat` true
    /// (for a region without a DEM yet; the grade's share of the energy is
    /// missing, and the run says so in its log, manifest and report).
    Flat,
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeatureParams {
    #[serde(default = "d_match")]
    pub shape_match: ShapeMatch,
    #[serde(default = "d_stride")]
    pub height_stride_m: usize,
    #[serde(default = "d_window")]
    pub grade_window_m: usize,
    #[serde(default)]
    pub elevation: Elevation,
}

fn d_match() -> ShapeMatch {
    ShapeMatch::WalkOrSnap
}
fn d_stride() -> usize {
    GridParams::default().height_stride_m
}
fn d_window() -> usize {
    GridParams::default().grade_window_m
}

impl FeatureParams {
    pub fn check(&self) -> Vec<(crate::yaml::NodePath, String)> {
        let r = crate::yaml::NodePath::root();
        let mut e = Vec::new();
        if !(1..=100).contains(&self.height_stride_m) {
            e.push((r.key("height_stride_m"), format!("expected 1–100 m, found {}", self.height_stride_m)));
        }
        if !(1..=1000).contains(&self.grade_window_m) {
            e.push((r.key("grade_window_m"), format!("expected 1–1000 m, found {}", self.grade_window_m)));
        }
        e
    }

    pub fn reads(&self) -> Vec<ColumnSpec> {
        vec![ColumnSpec::f64(ROUTE_FRAME, "lat", "deg"), ColumnSpec::f64(ROUTE_FRAME, "lon", "deg")]
    }

    pub fn writes(&self) -> Vec<ColumnSpec> {
        GRID_COLUMNS.iter().map(|&(n, t, u)| ColumnSpec::new(GRID, n, t, u)).collect()
    }

    fn grid_params(&self) -> GridParams {
        GridParams { height_stride_m: self.height_stride_m, grade_window_m: self.grade_window_m }
    }

    /// The parameters that change the result, for the cache key.
    pub fn key_params(&self) -> String {
        let flat = if self.elevation == Elevation::Flat { "|flat" } else { "" };
        format!("{}|{}|{}{flat}", self.shape_match.as_str(), self.height_stride_m, self.grade_window_m)
    }
}

/// Check a route's geometry before asking anyone about it.
pub fn check_route(pts: &[(f64, f64)]) -> Result<(), String> {
    if pts.len() < 2 {
        return Err(format!("a route needs at least 2 points, found {}", pts.len()));
    }
    for (i, p) in pts.iter().enumerate() {
        check_point(*p).map_err(|m| format!("point {i}: {m}"))?;
    }
    let len: f64 = pts.windows(2).map(|w| haversine_m(w[0], w[1])).sum();
    if len < 1.0 {
        return Err(format!("the route is {len:.2} m long (zero-length route)"));
    }
    Ok(())
}

/// Features cache key of a route geometry.
pub fn cache_key(p: &FeatureParams, dataset: &str, pts: &[(f64, f64)]) -> String {
    cache::key("features", dataset, &p.key_params(), pts)
}

pub fn run(p: &FeatureParams, ctx: &StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
    let lat = item.f64s(ROUTE_FRAME, "lat")?;
    let lon = item.f64s(ROUTE_FRAME, "lon")?;
    let pts: Vec<(f64, f64)> = lat.into_iter().zip(lon).collect();
    check_route(&pts).map_err(StageError::Invalid)?;
    let svc = ctx.services.valhalla.as_ref().ok_or_else(|| StageError::Invalid("no `valhalla:` section".into()))?;
    let key = cache_key(p, svc.dataset(), &pts);
    if !ctx.services.refresh {
        if let Some(df) = ctx.services.cache.get(&key) {
            if df.height() > 0 && GRID_COLUMNS.iter().all(|(n, _, _)| df.column(n).is_ok()) {
                item.frames.insert(GRID.into(), df);
                return Ok(());
            }
            tracing::warn!("cache entry {key} lacks grid columns; recomputing");
        }
    }
    // A transport failure may be the server this run started dying; then it
    // is restarted (a bounded number of times) and the route fetched again.
    let mut client = svc.client().map_err(StageError::Invalid)?;
    let g = loop {
        match fetch(p, svc, &client, &pts) {
            Ok(g) => break g,
            Err((e, true)) if svc.recover(&client) => {
                tracing::warn!("refetching a route after the Valhalla failure: {e}");
                client = svc.client().map_err(StageError::Invalid)?;
            }
            Err((e, _)) => return Err(e),
        }
    };
    let mut df = to_frame(g).map_err(|e| StageError::Invalid(e.to_string()))?;
    let k = cache::EntryKey::new("features", svc.dataset(), &p.key_params(), &pts);
    let hint = format!("{} points from ({:.6}, {:.6})", pts.len(), pts[0].0, pts[0].1);
    ctx.services.cache.put(&k, &hint, &mut df).map_err(|e| StageError::Invalid(e.to_string()))?;
    item.frames.insert(GRID.into(), df);
    Ok(())
}

/// The route's grid from Valhalla; an error says whether it was a transport
/// failure (worth a retry on a restarted server).
fn fetch(
    p: &FeatureParams,
    svc: &crate::services::ValhallaService,
    client: &crate::valhalla::Client,
    pts: &[(f64, f64)],
) -> Result<Grid, (StageError, bool)> {
    let v = valhalla_error;
    let invalid = |m: String| (StageError::Invalid(m), false);
    let trace = match_trace(p, svc, client, pts)?;
    let m = grid::matched(&trace).map_err(|e| {
        let message = format!("Valhalla trace_attributes: inconsistent response: {e}");
        match grid::first_gap(&trace) {
            Some((before, after)) => (StageError::Discontinuous { message, before, after }, false),
            None => invalid(message),
        }
    })?;
    let mids = grid::edge_midpoints(&trace, &m);
    let headings = grid::edge_headings(&trace, &m);
    let located = client.locate(&mids).map_err(v)?;
    let signs: Vec<grid::EdgeSigns> = trace
        .edges
        .iter()
        .zip(&headings)
        .zip(&located)
        .map(|((e, h), l)| grid::signs_for(e, *h, l))
        .collect();
    let unmatched = signs.iter().filter(|s| s.unmatched).count();
    if unmatched > 0 {
        tracing::debug!("{unmatched} of {} edges had no matching /locate edge (no sign data for them)", signs.len());
    }
    let heights = match p.elevation {
        Elevation::Dem => Some(client.height(&grid::height_points(&m, p.height_stride_m.max(1))).map_err(v)?),
        Elevation::Flat => None,
    };
    grid::build(&trace, &m, &signs, heights.as_deref(), &p.grid_params()).map_err(|e| invalid(format!("building the feature grid: {e}")))
}

/// A Valhalla failure as the stage's error, and whether it was a transport
/// failure (worth a retry on a restarted server).
fn valhalla_error(e: crate::valhalla::ValhallaError) -> (StageError, bool) {
    let transport = matches!(e, crate::valhalla::ValhallaError::Transport { .. });
    (StageError::Invalid(e.to_string()), transport)
}

/// The trace's match: one `/trace_attributes` request, or for a trace longer
/// than `valhalla.max_trace_points` one per overlapping chunk, joined.
fn match_trace(
    p: &FeatureParams,
    svc: &crate::services::ValhallaService,
    client: &crate::valhalla::Client,
    pts: &[(f64, f64)],
) -> Result<crate::valhalla::api::TraceResponse, (StageError, bool)> {
    use crate::features::stitch;
    use crate::valhalla::ValhallaError;
    let invalid = |m: String| (StageError::Invalid(m), false);
    let one = |pts: &[(f64, f64)]| {
        client.trace_attributes(pts, p.shape_match.as_str()).map_err(|e| {
            // Valhalla's words for "nothing of this map is near these points".
            if matches!(&e, ValhallaError::Api { code: 171 | 442 | 443 | 444, .. }) {
                invalid(format!(
                    "{e} (is the route inside the map data, dataset {}? GeoJSON positions are [lon, lat]; the first point read is lat {:.6}, lon {:.6})",
                    svc.dataset(),
                    pts[0].0,
                    pts[0].1
                ))
            } else {
                valhalla_error(e)
            }
        })
    };
    let chunks = stitch::chunks(pts, svc.spec.max_trace_points);
    let mut joined = one(&pts[chunks[0].points.clone()])?;
    for (k, c) in chunks.iter().enumerate().skip(1) {
        let next = one(&pts[c.points.clone()])?;
        joined = stitch::join(&joined, &next, c.overlap_m).map_err(|e| {
            invalid(format!("joining the matches of points {}–{} and {}–{}: {e}", chunks[k - 1].points.start, chunks[k - 1].points.end - 1, c.points.start, c.points.end - 1))
        })?;
    }
    if chunks.len() > 1 {
        tracing::debug!("{} points matched in {} chunks", pts.len(), chunks.len());
    }
    Ok(joined)
}

fn to_frame(g: Grid) -> PolarsResult<DataFrame> {
    let n = g.distance_m.len();
    DataFrame::new(
        n,
        vec![
            Column::new("distance_m".into(), g.distance_m),
            Column::new("lat".into(), g.lat),
            Column::new("lon".into(), g.lon),
            Column::new("elevation_m".into(), g.elevation_m),
            Column::new("elevation_raw_m".into(), g.elevation_raw_m),
            Column::new("grade".into(), g.grade),
            Column::new("grade_raw".into(), g.grade_raw),
            Column::new("heading_deg".into(), g.heading_deg),
            Column::new("speed_limit_kph".into(), g.speed_limit_kph),
            Column::new("speed_limit_inferred".into(), g.speed_limit_inferred),
            Column::new("edge_speed_kph".into(), g.edge_speed_kph),
            Column::new("curvature".into(), g.curvature),
            Column::new("traffic_signal".into(), g.traffic_signal),
            Column::new("stop_sign".into(), g.stop_sign),
            Column::new("yield_sign".into(), g.yield_sign),
            Column::new("roundabout".into(), g.roundabout),
            Column::new("road_class".into(), g.road_class),
            Column::new("link".into(), g.link),
            Column::new("intersection".into(), g.intersection),
            Column::new("heading_change_deg".into(), g.heading_change_deg),
            Column::new("edge_position".into(), g.edge_position),
            Column::new("edge_index".into(), g.edge_index),
            Column::new("way_id".into(), g.way_id),
            Column::new("start_stop".into(), g.start_stop),
            Column::new("elevation_flat".into(), g.elevation_flat),
        ],
    )
}
