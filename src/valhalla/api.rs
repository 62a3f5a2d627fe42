//! Typed requests and responses of the Valhalla APIs we call. Fields the
//! route processor depends on are required, so a response that omits them is
//! a parse error for that route rather than a silent zero.

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LatLon {
    pub lat: f64,
    pub lon: f64,
}

/// `edges[i].speed_limit`: km/h, or the string `"unlimited"`.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum SpeedLimit {
    Kph(f64),
    Text(String),
}

#[derive(Clone, Debug, Deserialize)]
pub struct TraceResponse {
    /// Matched path, polyline6.
    pub shape: String,
    pub edges: Vec<TraceEdge>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct TraceEdge {
    #[serde(default)]
    pub speed_limit: Option<SpeedLimit>,
    /// Valhalla's average edge speed, km/h.
    pub speed: f64,
    pub road_class: String,
    #[serde(rename = "use")]
    pub use_: String,
    pub begin_heading: f64,
    pub end_heading: f64,
    #[serde(default)]
    pub roundabout: bool,
    #[serde(default)]
    pub internal_intersection: bool,
    /// A signal on an interior point of the edge.
    #[serde(default)]
    pub traffic_signal: bool,
    /// 0–15, Valhalla's curvature score (present because we filter for it).
    pub curvature: f64,
    /// km (3 decimals).
    pub length: f64,
    pub begin_shape_index: usize,
    pub end_shape_index: usize,
    #[serde(default)]
    pub source_percent_along: Option<f64>,
    #[serde(default)]
    pub target_percent_along: Option<f64>,
    #[serde(default)]
    pub way_id: Option<u64>,
    /// Valhalla's graph edge id (joins the matches of a long trace's chunks).
    #[serde(default)]
    pub id: Option<u64>,
    #[serde(default)]
    pub end_node: Option<EndNode>,
}

#[derive(Clone, Debug, Default, Deserialize)]
pub struct EndNode {
    #[serde(default)]
    pub traffic_signal: bool,
    #[serde(default)]
    pub intersecting_edges: Vec<IntersectingEdge>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct IntersectingEdge {
    #[serde(default)]
    pub begin_heading: Option<f64>,
}

/// The attributes requested from `/trace_attributes`.
pub const TRACE_ATTRIBUTES: &[&str] = &[
    "edge.speed_limit",
    "edge.speed",
    "edge.road_class",
    "edge.use",
    "edge.begin_heading",
    "edge.end_heading",
    "edge.roundabout",
    "edge.internal_intersection",
    "edge.traffic_signal",
    "edge.curvature",
    "edge.length",
    "edge.begin_shape_index",
    "edge.end_shape_index",
    "edge.way_id",
    "edge.id",
    "node.traffic_signal",
    "node.type",
    "node.intersecting_edge.begin_heading",
    "shape",
];

#[derive(Clone, Debug, Deserialize)]
pub struct LocateResult {
    #[serde(default)]
    pub edges: Vec<LocateEdge>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct LocateEdge {
    pub edge: LocateEdgeDetail,
    pub percent_along: f64,
    pub heading: f64,
    pub edge_info: LocateEdgeInfo,
}

#[derive(Clone, Debug, Deserialize)]
pub struct LocateEdgeDetail {
    #[serde(default)]
    pub stop_sign: bool,
    #[serde(default)]
    pub yield_sign: bool,
    #[serde(default)]
    pub traffic_signal: bool,
    #[serde(default)]
    pub forward: bool,
    pub classification: Classification,
}

#[derive(Clone, Debug, Deserialize)]
pub struct Classification {
    #[serde(default)]
    pub link: bool,
    #[serde(default)]
    pub internal: bool,
}

#[derive(Clone, Debug, Deserialize)]
pub struct LocateEdgeInfo {
    #[serde(default)]
    pub way_id: Option<u64>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct HeightResponse {
    pub height: Vec<Option<f64>>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct RouteResponse {
    pub trip: Trip,
}

#[derive(Clone, Debug, Deserialize)]
pub struct Trip {
    pub legs: Vec<Leg>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct Leg {
    pub shape: String,
}

#[derive(Clone, Debug, Deserialize)]
pub struct StatusResponse {
    pub version: String,
    #[serde(default)]
    pub tileset_last_modified: Option<u64>,
}

/// Valhalla's error body.
#[derive(Clone, Debug, Deserialize)]
pub struct ErrorBody {
    #[serde(default)]
    pub error_code: i64,
    #[serde(default)]
    pub error: String,
}
