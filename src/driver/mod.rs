//! Driver models (paper module 5, inference): a per-driver ONNX model turns
//! the PID profile and the road ahead into that driver's speed.
//!
//! - [`contract`]: what a model file must declare (inputs, metadata).
//! - [`model`]: a model on the native kernels or an ONNX Runtime session,
//!   built once per driver and shared.
//! - [`windows`]: stride-s windows on the 1 m grid and stitching.
//! - [`batch`]: windows of many routes gathered into batched calls.
//! - [`rollout`]: where a window's past states come from, and a model's choice of it.
//! - [`filter`]: first-order Butterworth, zero-phase forward–backward.
//! - [`stops`]: a driver's stop/pass behaviour at signals, learned and drawn.
//! - [`ramps`]: how long their braking builds up and their pulling away tapers.
//! - [`domain`]: where a route leaves a model's training data.

pub mod batch;
pub mod contract;
pub mod domain;
pub mod filter;
pub mod model;
pub mod ramps;
pub mod rollout;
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
