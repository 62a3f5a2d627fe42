//! A validated route: its id, the source it came from and what it is
//! (parsed and checked in `config`).

use std::path::PathBuf;

#[derive(Clone, Debug)]
pub struct RouteSpec {
    pub id: String,
    pub source_id: String,
    pub kind: RouteKind,
    /// Ambient temperature, °C: the source's `temperature_c:` or the
    /// pipeline's `weather:` table (`None`: the vehicle's, if any).
    pub temperature_c: Option<f64>,
    /// Departure, seconds since 1970-01-01T00:00 of the local calendar (no
    /// time zone): a source's or an O-D pair's `departure:`; what a
    /// time-keyed `weather:` table is looked up at.
    pub departure_s: Option<i64>,
}

#[derive(Clone, Debug, PartialEq)]
pub enum RouteKind {
    DriveCycle {
        path: PathBuf,
    },
    /// Feature `index` of a GeoJSON file (the only one when `None`).
    GeoJson {
        path: PathBuf,
        index: Option<usize>,
    },
    /// An O-D pair routed by Valhalla.
    Od {
        from: (f64, f64),
        to: (f64, f64),
    },
}

impl RouteKind {
    /// Routes of this kind are map routes (need Valhalla features), not drive cycles.
    pub fn is_map_route(&self) -> bool {
        !matches!(self, RouteKind::DriveCycle { .. })
    }
}
