//! Pipeline configuration: raw YAML → validated [`Pipeline`].
//!
//! Loading never stops at the first problem: every section, source, vehicle
//! and stage is checked, and all errors come back together, each with the
//! file, line and column it is about (like `vector validate`).

mod compile;
pub mod dag;

use std::path::Path;

/// The YAML reader and the error types live in the bottom layer ([`crate::yaml`]):
/// every section's own parser (sources, stages, vehicles) reports through them.
pub use crate::yaml::{self, ConfigError, ConfigErrors, Location};

pub use compile::{compile_str, DriverSpec, InputFile, OutputSpec, Pipeline, StageSpec, VehicleSpec};
// Each section's validated type lives beside what it configures.
pub use crate::sources::{RouteKind, RouteSpec};
pub use crate::valhalla::{ValhallaSpec, ValhallaTarget};

/// Load and validate a pipeline file.
pub fn load_pipeline(path: &Path) -> Result<Pipeline, ConfigErrors> {
    compile::compile(path)
}
