//! bev-batch: a batch dataflow engine estimating the energy a particular
//! driver uses in a battery electric vehicle, over many routes at once.
//!
//! Layout: `config` (YAML → validated pipeline), `pipeline` (DAG, work items,
//! rayon execution), `sources` (where an item's first columns come from),
//! `stages` (pure columnar computations), `output` (Parquet, manifest),
//! `vehicle` (VT-CPEM parameters), `report` (terminal tables), `driver`
//! (ONNX driver models: contract, sessions, windows, filtering).

/// This build: the crate version and a digest of the sources it was built
/// from (`build.rs`). The run journal keys items by it, so a rerun after
/// the engine changed computes them again; `manifest.json` records it.
pub const BUILD: &str = concat!(env!("CARGO_PKG_VERSION"), "+", env!("BEV_BATCH_SOURCE_DIGEST"));

pub mod calibrate;
pub mod config;
pub mod digest;
pub mod driver;
pub mod dynamics;
pub mod features;
pub mod files;
pub mod frames;
pub mod output;
pub mod pipeline;
pub mod report;
pub mod resources;
pub mod services;
pub mod sources;
pub mod stages;
pub mod training;
pub mod valhalla;
pub mod vehicle;
pub mod yaml;
