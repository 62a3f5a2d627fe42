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
use crate::features::grid::{Grid, GridParams};
pub use crate::features::{GRID, GRID_COLUMNS};
use crate::frames::ItemData;
use crate::sources::ROUTE_FRAME;
pub use crate::valhalla::spec::MAX_TRACE_POINTS;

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
#[serde(default, deny_unknown_fields)]
pub struct FeatureParams {
    pub shape_match: ShapeMatch,
    pub height_stride_m: usize,
    pub grade_window_m: usize,
    pub elevation: Elevation,
}

impl Default for FeatureParams {
    fn default() -> Self {
        let g = GridParams::default();
        FeatureParams {
            shape_match: ShapeMatch::WalkOrSnap,
            height_stride_m: g.height_stride_m,
            grade_window_m: g.grade_window_m,
            elevation: Elevation::Dem,
        }
    }
}

impl super::Stage for FeatureParams {
    fn scope(&self) -> super::Scope {
        super::Scope::Route
    }

    fn check(&self) -> Vec<(crate::yaml::NodePath, String)> {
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

    fn reads(&self) -> Vec<ColumnSpec> {
        vec![ColumnSpec::f64(ROUTE_FRAME, "lat", "deg"), ColumnSpec::f64(ROUTE_FRAME, "lon", "deg")]
    }

    fn writes(&self) -> Vec<ColumnSpec> {
        GRID_COLUMNS.iter().map(|&(n, t, u)| ColumnSpec::new(GRID, n, t, u)).collect()
    }

    fn run(&self, ctx: &StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
        run(self, ctx, item)
    }
}

impl FeatureParams {
    pub fn grid_params(&self) -> GridParams {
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
    cache_entry(p, dataset, pts).key()
}

/// The cache entry of a route geometry's features (its key and sidecar).
pub fn cache_entry(p: &FeatureParams, dataset: &str, pts: &[(f64, f64)]) -> cache::EntryKey {
    cache::EntryKey::new("features", dataset, &p.key_params(), pts)
}

/// Where the route processor's answers come from. In a run: Valhalla and
/// the content-keyed feature cache (`resources`, which does the requests,
/// retries and cache writes); in unit tests, a fixture.
pub trait FeatureProvider: Sync {
    /// The 1 m grid (every [`GRID_COLUMNS`] column) of the route through
    /// `pts` (lat, lon), already checked by [`check_route`].
    fn grid(&self, p: &FeatureParams, pts: &[(f64, f64)]) -> Result<DataFrame, StageError>;
}

pub fn run(p: &FeatureParams, ctx: &StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
    let lat = item.f64s(ROUTE_FRAME, "lat")?;
    let lon = item.f64s(ROUTE_FRAME, "lon")?;
    let pts: Vec<(f64, f64)> = lat.into_iter().zip(lon).collect();
    check_route(&pts).map_err(StageError::Invalid)?;
    let provider = ctx.features.ok_or_else(|| StageError::Invalid("no `valhalla:` section".into()))?;
    let df = provider.grid(p, &pts)?;
    if let Some((name, _, _)) = GRID_COLUMNS.iter().find(|(n, _, _)| df.column(n).is_err()) {
        return Err(StageError::Invalid(format!("internal error (please report): the feature grid lacks column `{name}`")));
    }
    item.frames.insert(GRID.into(), df);
    Ok(())
}

/// The grid's columns as the frame [`GRID`].
pub fn to_frame(g: Grid) -> PolarsResult<DataFrame> {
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
