//! Sources: where an item's first frame comes from.
//!
//! A source expands into routes at validation time (a glob can name many
//! files, a generated O-D set many pairs); each route is loaded per work item
//! by [`load_route`].

pub mod drive_cycle;
pub mod geojson;
pub mod od;
pub mod spec;

use polars::prelude::*;

use crate::features::cache;
use crate::frames::ColumnSpec;
use crate::frames::ItemData;
use crate::services::Services;
pub use spec::{RouteKind, RouteSpec};

/// Valid values of a source's `type:`.
pub const SOURCE_TYPES: &[&str] = &["drive_cycle", "geojson", "od_pairs", "od_generate"];

/// Frame written by map-route sources.
pub const ROUTE_FRAME: &str = "route";

#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("{file}:{line}: {message}")]
    AtLine { file: String, line: usize, message: String },
    #[error("{file}: {message}")]
    File { file: String, message: String },
    #[error("{0}")]
    Route(String),
}

/// Columns a route of this kind provides before any stage runs.
pub fn produces(kind: &RouteKind) -> Vec<ColumnSpec> {
    match kind {
        RouteKind::DriveCycle { .. } => drive_cycle::produces(),
        _ => vec![ColumnSpec::f64(ROUTE_FRAME, "lat", "deg"), ColumnSpec::f64(ROUTE_FRAME, "lon", "deg")],
    }
}

/// The kind name used in messages.
pub fn kind_name(kind: &RouteKind) -> &'static str {
    match kind {
        RouteKind::DriveCycle { .. } => "drive_cycle",
        RouteKind::GeoJson { .. } => "geojson",
        RouteKind::Od { .. } => "od",
    }
}

/// The route's geometry for map routes (GeoJSON read, or O-D routed through
/// Valhalla with the geometry cached). `None` for drive cycles.
pub fn geometry(route: &RouteSpec, services: &Services) -> Result<Option<Vec<(f64, f64)>>, SourceError> {
    match &route.kind {
        RouteKind::DriveCycle { .. } => Ok(None),
        RouteKind::GeoJson { path, index } => {
            let mut rs = geojson::read_lines(path)?;
            let r = match index {
                Some(i) if *i < rs.len() => rs.swap_remove(*i).map_err(|b| b.error)?,
                Some(i) => {
                    return Err(SourceError::File {
                        file: path.display().to_string(),
                        message: format!("line {i} is gone (the file changed after validation)"),
                    })
                }
                None if rs.len() == 1 => rs.swap_remove(0).map_err(|b| b.error)?,
                None => {
                    return Err(SourceError::File {
                        file: path.display().to_string(),
                        message: format!("{} lines where one was expected", rs.len()),
                    })
                }
            };
            Ok(Some(r.points))
        }
        RouteKind::Od { from, to } => {
            let v = services.valhalla.as_ref().ok_or_else(|| SourceError::Route("O-D routes need a `valhalla:` section".into()))?;
            let key = od_key(v.dataset(), *from, *to);
            if !services.refresh {
                if let Some(pts) = cached_od_geometry(&services.cache, &key) {
                    return Ok(Some(pts));
                }
            }
            let (a, b) = (crate::valhalla::api::LatLon { lat: from.0, lon: from.1 }, crate::valhalla::api::LatLon { lat: to.0, lon: to.1 });
            // The server this run started may have died: restarted, retried.
            let pts = v.with_client(
                |client| {
                    client.route(a, b).map_err(|e| {
                        let transport = matches!(e, crate::valhalla::ValhallaError::Transport { .. });
                        (SourceError::Route(format!("routing {from:?} → {to:?}: {e}")), transport)
                    })
                },
                |e| SourceError::Route(e.to_string()),
            )?;
            let mut df = route_frame(&pts).map_err(|e| SourceError::Route(e.to_string()))?;
            let k = cache::EntryKey::new("route", v.dataset(), "auto", &[*from, *to]);
            services.cache.put(&k, &route.id, &mut df).map_err(|e| SourceError::Route(e.to_string()))?;
            Ok(Some(pts))
        }
    }
}

/// A routed O-D geometry from the cache, if present and well-formed.
pub fn cached_od_geometry(cache: &cache::FeatureCache, key: &str) -> Option<Vec<(f64, f64)>> {
    let df = cache.get(key)?;
    let col = |n: &str| -> Option<Vec<f64>> { Some(df.column(n).ok()?.f64().ok()?.into_no_null_iter().collect()) };
    let (lat, lon) = (col("lat")?, col("lon")?);
    (lat.len() >= 2 && lat.len() == lon.len()).then(|| lat.into_iter().zip(lon).collect())
}

/// Cache key of a routed O-D pair.
pub fn od_key(dataset: &str, from: (f64, f64), to: (f64, f64)) -> String {
    cache::key("route", dataset, "auto", &[from, to])
}

pub fn route_frame(pts: &[(f64, f64)]) -> PolarsResult<DataFrame> {
    DataFrame::new(
        pts.len(),
        vec![
            Column::new("lat".into(), pts.iter().map(|p| p.0).collect::<Vec<_>>()),
            Column::new("lon".into(), pts.iter().map(|p| p.1).collect::<Vec<_>>()),
        ],
    )
}

/// Load a route's data into a fresh item.
pub fn load_route(route: &RouteSpec, services: &Services) -> Result<ItemData, SourceError> {
    let mut item = ItemData::default();
    match &route.kind {
        RouteKind::DriveCycle { path } => {
            let df = drive_cycle::read(path)?;
            item.frames.insert(drive_cycle::FRAME.to_string(), df);
        }
        _ => {
            let pts = geometry(route, services)?.unwrap_or_default();
            let df = route_frame(&pts).map_err(|e| SourceError::Route(e.to_string()))?;
            item.frames.insert(ROUTE_FRAME.to_string(), df);
        }
    }
    if let Some(t) = route.temperature_c {
        let df = DataFrame::new(1, vec![Column::new("temperature_c".into(), vec![t])]).map_err(|e| SourceError::Route(e.to_string()))?;
        item.frames.insert(crate::frames::AMBIENT.to_string(), df);
    }
    Ok(item)
}
