//! Driver models (paper module 5, inference): a per-driver ONNX model turns
//! the PID profile and the road ahead into that driver's speed.
//!
//! - [`contract`]: what a model file must declare (inputs, metadata).
//! - [`model`]: a model on the native kernels or an ONNX Runtime session,
//!   built once per driver and shared.
//! - [`windows`]: stride-s windows on the 1 m grid and stitching.
//! - [`batch`]: windows of many routes gathered into batched calls.
//! - [`filter`]: first-order Butterworth, zero-phase forward–backward.
//! - [`stops`]: a driver's stop/pass behaviour at signals, learned and drawn.

pub mod batch;
pub mod contract;
pub mod filter;
pub mod model;
pub mod stops;
pub mod windows;

use std::path::PathBuf;

pub use model::{DriverModel, Runtime};

#[derive(Debug, thiserror::Error)]
pub enum DriverError {
    #[error("{0}")]
    Runtime(String),
    #[error("driver model {}: {message}", path.display())]
    Load { path: PathBuf, message: String },
    #[error("driver model {}: does not follow the driver-model contract:\n  - {}", path.display(), problems.join("\n  - "))]
    Contract { path: PathBuf, problems: Vec<String> },
    #[error("driver `{driver}`: inference failed: {message}")]
    Inference { driver: String, message: String },
    #[error("driver `{driver}`: the model returned a non-finite speed (window {window} of the call, step {step})")]
    NonFinite { driver: String, window: usize, step: usize },
}

/// Load every driver's model (`None` for drivers without one), each once,
/// on the runtime the `driver` stage names. All problems are reported
/// together, before any route runs.
pub fn load_models(
    p: &crate::config::Pipeline,
    intra_threads: usize,
) -> Result<Vec<Option<std::sync::Arc<DriverModel>>>, Vec<DriverError>> {
    let params = p.stages.iter().find_map(|s| match &s.config {
        crate::stages::StageConfig::Driver(dp) => Some(dp.clone()),
        _ => None,
    });
    let runtime = params.as_ref().map(|dp| dp.runtime).unwrap_or_default();
    let drawn = params.is_some_and(|dp| dp.stops == crate::stages::driver::StopsMode::Drawn);
    let mut out = Vec::new();
    let mut errs = Vec::new();
    for d in &p.drivers {
        match &d.model {
            None => out.push(None),
            Some(path) => match DriverModel::load_with(path, intra_threads, runtime) {
                Ok(m) if drawn && m.contract.stops.is_none() => {
                    out.push(None);
                    errs.push(DriverError::Contract {
                        path: path.clone(),
                        problems: vec!["the driver stage has `stops: drawn`, but the model has no `bev_batch.stops` (for a model `bev-batch train` wrote, learn it from the driver's trips with `bev-batch stops MODEL --data DIR`)".into()],
                    });
                }
                Ok(m) => out.push(Some(std::sync::Arc::new(m))),
                Err(e) => {
                    out.push(None);
                    errs.push(e);
                }
            },
        }
        if matches!(errs.last(), Some(DriverError::Runtime(_))) {
            break; // no library: every model would say the same
        }
    }
    if errs.is_empty() {
        Ok(out)
    } else {
        Err(errs)
    }
}
