//! The integration tests, one module per subject, in one test binary: each
//! test binary links the whole engine (polars, rerun, ONNX Runtime's
//! bindings), so one binary instead of eleven saves most of the link time of
//! `just test` (docs/architecture.md, "Build"). Run one subject with
//! `cargo test --test it <module>::`, e.g. `cargo test --test it training::`.

mod bad_inputs;
mod calibrate;
mod climate;
mod config_errors;
mod driver_models;
mod energy_physics;
mod engine;
/// The misbehaving Valhalla of the fault tests (`reliability`).
mod fault_proxy;
mod fleet;
mod pid_dynamics;
mod reliability;
mod route_processor;
mod training;
mod visuals;
