//! The validated `valhalla:` section of a pipeline: which server, which map
//! data, and how to talk to it (parsed and checked in `config`).

use std::path::PathBuf;

#[derive(Clone, Debug)]
pub struct ValhallaSpec {
    pub target: ValhallaTarget,
    /// Identity of the map data; part of every cache key.
    pub dataset: String,
    pub client: super::ClientOptions,
    pub server_threads: usize,
    /// Points per `/trace_attributes` request (the server's
    /// `service_limits.trace.max_shape`); longer traces are matched in chunks.
    pub max_trace_points: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub enum ValhallaTarget {
    Url(String),
    /// A dir made by `bev-batch valhalla build` (tiles/ + dataset.json).
    Tiles {
        dir: PathBuf,
        dem: Option<PathBuf>,
    },
}

/// `service_limits.trace.max_shape` of the shipped Valhalla config: points
/// per `/trace_attributes` request unless `valhalla.max_trace_points` says
/// otherwise; a longer route is matched in overlapping chunks
/// (`features::stitch`).
pub const MAX_TRACE_POINTS: usize = 16_000;
