//! Pipeline configuration: raw YAML → validated [`Pipeline`].
//!
//! Loading never stops at the first problem: every section, source, vehicle
//! and stage is checked, and all errors come back together, each with the
//! file, line and column it is about (like `vector validate`).

mod compile;
pub mod yaml;

use std::fmt;
use std::path::{Path, PathBuf};

pub use compile::{
    compile_str,
    DriverSpec, InputFile, OutputSpec, Pipeline, RouteKind, RouteSpec, StageSpec, ValhallaSpec, ValhallaTarget,
    VehicleSpec,
};

/// Where in which file a problem is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Location {
    pub file: PathBuf,
    pub line: Option<usize>,
    pub column: Option<usize>,
}

impl Location {
    pub fn file(file: &Path) -> Self {
        Location { file: file.to_path_buf(), line: None, column: None }
    }
    pub fn at(file: &Path, line: usize, column: usize) -> Self {
        Location { file: file.to_path_buf(), line: Some(line), column: Some(column) }
    }
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(l) = self.line {
            write!(f, ":{l}")?;
            if let Some(c) = self.column {
                write!(f, ":{c}")?;
            }
        }
        Ok(())
    }
}

/// One configuration problem.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConfigError {
    pub location: Location,
    pub message: String,
}

impl ConfigError {
    pub fn new(location: Location, message: impl Into<String>) -> Self {
        ConfigError { location, message: message.into() }
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.location, self.message)
    }
}

/// Every problem found in a pipeline, in file order.
#[derive(Clone, Debug, thiserror::Error)]
pub struct ConfigErrors(pub Vec<ConfigError>);

impl fmt::Display for ConfigErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "error: {e}")?;
        }
        Ok(())
    }
}

impl From<ConfigError> for ConfigErrors {
    fn from(e: ConfigError) -> Self {
        ConfigErrors(vec![e])
    }
}

/// Load and validate a pipeline file.
pub fn load_pipeline(path: &Path) -> Result<Pipeline, ConfigErrors> {
    compile::compile(path)
}
