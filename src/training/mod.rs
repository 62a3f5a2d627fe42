//! Driver-model training (paper module 5, training): recorded trips →
//! map-matched training data on the 1 m grid (`recorded`, `ingest`), the
//! trainer's windows (`dataset`), training with checkpoints and restarts on
//! the native kernels of `bev-nn` (`train`), ONNX export in the driver-model
//! contract (`export`), the rollout chosen on validation trips (`rollout`),
//! the rate at which stops follow the model's slowdown (`signal_rate`) and
//! held-out evaluation (`evaluate`, measuring smoothness with `smoothness`
//! taking the energy error apart by its terms with `error_terms`, and the
//! drives' spread against the true trips with `bands`), and the model's
//! own error on a route, measured on validation trips (`route_error`).

pub mod bands;
pub mod dataset;
pub mod error_terms;
pub mod evaluate;
pub mod export;
pub mod ingest;
pub mod recorded;
pub mod rollout;
pub mod route_error;
pub mod signal_rate;
pub mod smoothness;
pub mod train;
