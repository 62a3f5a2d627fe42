//! The route processor (paper module 2): Valhalla responses → features on a
//! 1 m grid, with a content-keyed Parquet cache.

pub mod cache;
pub mod geometry;
pub mod grade;
pub mod grid;
pub mod stitch;

use crate::frames::DType;
pub use crate::frames::GRID;

/// (name, type, unit) of every grid column.
pub const GRID_COLUMNS: &[(&str, DType, &str)] = &[
    ("distance_m", DType::F64, "m"),
    ("lat", DType::F64, "deg"),
    ("lon", DType::F64, "deg"),
    ("elevation_m", DType::F64, "m"),
    ("elevation_raw_m", DType::F64, "m"),
    ("grade", DType::F64, "rise/run"),
    ("grade_raw", DType::F64, "rise/run"),
    ("heading_deg", DType::F64, "deg"),
    ("speed_limit_kph", DType::F64, "km/h"),
    ("speed_limit_inferred", DType::Bool, "-"),
    ("edge_speed_kph", DType::F64, "km/h"),
    ("curvature", DType::F64, "0-15"),
    ("traffic_signal", DType::Bool, "-"),
    ("stop_sign", DType::Bool, "-"),
    ("yield_sign", DType::Bool, "-"),
    ("roundabout", DType::Bool, "-"),
    ("road_class", DType::Str, "-"),
    ("link", DType::Bool, "-"),
    ("intersection", DType::Bool, "-"),
    ("heading_change_deg", DType::F64, "deg"),
    ("edge_position", DType::F64, "0-1"),
    ("edge_index", DType::I64, "-"),
    ("way_id", DType::I64, "-"),
    ("start_stop", DType::Bool, "-"),
    ("elevation_flat", DType::Bool, "-"),
];
