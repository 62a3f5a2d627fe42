//! Stages: pure computations on an item's columns.
//!
//! The engine knows stages only through the closed [`StageConfig`] enum: each
//! variant declares the columns it reads and writes (frame, name, type, unit)
//! so the pipeline compiler can check that every read has a producer before
//! anything runs. Stages never call the engine and do no I/O.

pub mod driver;
pub mod energy;
pub mod features;
pub mod kinematics;
pub mod pid;
pub mod reference;

use serde_norway::Value;

use crate::yaml::{NodePath, YamlDoc};
use crate::yaml::ConfigError;
/// The column vocabulary is the bottom layer's ([`crate::frames`]); stages declare with it.
pub use crate::frames::{ColumnSpec, DType};
use crate::frames::{FrameError, ItemData};
use crate::vehicle::Vehicle;

/// The valid values of a stage's `type:`.
pub const STAGE_TYPES: &[&str] = &["features", "reference", "pid", "driver", "kinematics", "energy"];

/// A stage's typed configuration.
#[derive(Clone, Debug, PartialEq)]
pub enum StageConfig {
    Reference(reference::ReferenceParams),
    Pid(pid::PidStageParams),
    Features(features::FeatureParams),
    Kinematics(kinematics::KinematicsParams),
    Energy(energy::EnergyParams),
    Driver(driver::DriverParams),
}

/// What a stage may look at besides the item's columns.
pub struct StageContext<'a> {
    /// `None` while the route-phase stages run (once per route, for all vehicles).
    pub vehicle: Option<&'a Vehicle>,
    pub services: &'a crate::services::Services,
}

/// A stage failed on one item.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error(transparent)]
    Frame(#[from] FrameError),
    #[error("{0}")]
    Invalid(String),
    /// The map match broke off between two points of the matched path (part
    /// of the trace could not be matched). Where, so that `ingest` can split
    /// a recorded trip there and keep both sides.
    #[error("{message}")]
    Discontinuous { message: String, before: (f64, f64), after: (f64, f64) },
}

impl StageConfig {
    /// Parse the parameters of a stage of type `type_name` (the keys of the
    /// stage mapping other than `id`, `type` and `after`).
    pub fn parse(
        type_name: &str,
        doc: &YamlDoc,
        params: Value,
        at: &NodePath,
    ) -> Result<StageConfig, ConfigError> {
        match type_name {
            "features" => Ok(StageConfig::Features(doc.deserialize(&params, at)?)),
            "reference" => Ok(StageConfig::Reference(doc.deserialize(&params, at)?)),
            "pid" => Ok(StageConfig::Pid(pid::PidStageParams::parse(doc, params, at)?)),
            "kinematics" => Ok(StageConfig::Kinematics(doc.deserialize(&params, at)?)),
            "energy" => Ok(StageConfig::Energy(doc.deserialize(&params, at)?)),
            "driver" => Ok(StageConfig::Driver(doc.deserialize(&params, at)?)),
            other => Err(doc.error(
                &at.key("type"),
                format!(
                    "unknown stage type `{other}`; valid types are: {}",
                    STAGE_TYPES.join(", ")
                ),
            )),
        }
    }

    /// Does the stage depend only on the route (not on the driver or vehicle)?
    /// Such stages run once per route and their columns are shared.
    pub fn per_route(&self) -> bool {
        !matches!(self, StageConfig::Energy(_) | StageConfig::Driver(_))
    }

    pub fn type_name(&self) -> &'static str {
        match self {
            StageConfig::Features(_) => "features",
            StageConfig::Reference(_) => "reference",
            StageConfig::Pid(_) => "pid",
            StageConfig::Kinematics(_) => "kinematics",
            StageConfig::Energy(_) => "energy",
            StageConfig::Driver(_) => "driver",
        }
    }

    /// Parameter range problems, by key path relative to the stage.
    pub fn check(&self) -> Vec<(NodePath, String)> {
        match self {
            StageConfig::Features(p) => p.check(),
            StageConfig::Reference(p) => p.check(),
            StageConfig::Pid(p) => p.check(),
            StageConfig::Kinematics(_) => Vec::new(),
            StageConfig::Energy(p) => p.check(),
            StageConfig::Driver(p) => p.check(),
        }
    }

    pub fn reads(&self) -> Vec<ColumnSpec> {
        match self {
            StageConfig::Features(p) => p.reads(),
            StageConfig::Reference(p) => p.reads(),
            StageConfig::Pid(p) => p.reads(),
            StageConfig::Kinematics(p) => p.reads(),
            StageConfig::Energy(p) => p.reads(),
            StageConfig::Driver(p) => p.reads(),
        }
    }

    pub fn writes(&self) -> Vec<ColumnSpec> {
        match self {
            StageConfig::Features(p) => p.writes(),
            StageConfig::Reference(p) => p.writes(),
            StageConfig::Pid(p) => p.writes(),
            StageConfig::Kinematics(p) => p.writes(),
            StageConfig::Energy(p) => p.writes(),
            StageConfig::Driver(p) => p.writes(),
        }
    }

    pub fn run(&self, ctx: &StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
        match self {
            StageConfig::Features(p) => features::run(p, ctx, item),
            StageConfig::Reference(p) => reference::run(p, item),
            StageConfig::Pid(p) => pid::run(p, item),
            StageConfig::Kinematics(p) => kinematics::run(p, item),
            StageConfig::Energy(p) => energy::run(p, ctx, item),
            // Runs batched across routes in the engine (`driver::run_batched`);
            // here only its output is checked for.
            StageConfig::Driver(_) => item.frame(driver::PREDICTED).map(|_| ()).map_err(StageError::from),
        }
    }
}
