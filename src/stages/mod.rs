//! Stages: pure computations on an item's columns.
//!
//! The engine knows stages only through the closed [`StageConfig`] enum: each
//! variant declares the columns it reads and writes (frame, name, type, unit)
//! so the pipeline compiler can check that every read has a producer before
//! anything runs, and its [`Scope`], which the runner schedules by. Stages
//! never call the engine and do no I/O: what they need beyond the item's
//! columns comes read-only through the [`StageContext`] (built once per run by
//! `resources::Resources`). A test below checks the stage files for I/O, and
//! `conformance` runs each stage on a fixture against its declarations.

pub mod attribution;
pub mod driver;
pub mod eco;
pub mod energy;
pub mod features;
pub mod kinematics;
pub mod pid;
pub mod reference;
pub mod uncertainty;

#[cfg(test)]
mod conformance;

use serde_norway::Value;

/// The column vocabulary is the bottom layer's ([`crate::frames`]); stages declare with it.
pub use crate::frames::{ColumnSpec, DType};
use crate::frames::{FrameError, ItemData};
use crate::vehicle::Vehicle;
use crate::yaml::ConfigError;
use crate::yaml::{NodePath, YamlDoc};

/// What every stage type is: its scope, its parameters' range check, the
/// columns it reads and writes (frame, name, type, unit), and the
/// computation. Implemented in each stage's file by its parameter type.
pub trait Stage {
    fn scope(&self) -> Scope;
    /// Parameter range problems, by key path relative to the stage.
    fn check(&self) -> Vec<(NodePath, String)> {
        Vec::new()
    }
    fn reads(&self) -> Vec<ColumnSpec>;
    fn writes(&self) -> Vec<ColumnSpec>;
    fn run(&self, ctx: &StageContext<'_>, item: &mut ItemData) -> Result<(), StageError>;
}

/// The stage types, each named once: `Variant(parameters) = "type name"`,
/// in the order `type:` errors list them. The parameters are deserialized
/// from the keys of the stage mapping other than `id`, `type` and `after`
/// (unknown keys refused), or parsed by the function after `by`.
macro_rules! stage_types {
    (@parse $doc:ident $params:ident $at:ident) => { $doc.deserialize(&$params, $at) };
    (@parse $doc:ident $params:ident $at:ident $by:path) => { $by($doc, $params, $at) };
    ($($variant:ident($params:ty) = $name:literal $(by $by:path)?),* $(,)?) => {
        /// The valid values of a stage's `type:`.
        pub const STAGE_TYPES: &[&str] = &[$($name),*];

        /// A stage's typed configuration.
        #[derive(Clone, Debug, PartialEq)]
        pub enum StageConfig {
            $($variant($params)),*
        }

        impl StageConfig {
            /// Parse the parameters of a stage of type `type_name`.
            pub fn parse(type_name: &str, doc: &YamlDoc, params: Value, at: &NodePath) -> Result<StageConfig, ConfigError> {
                match type_name {
                    $($name => Ok(StageConfig::$variant(stage_types!(@parse doc params at $($by)?)?)),)*
                    other => Err(doc.error(&at.key("type"), format!("unknown stage type `{other}`; valid types are: {}", STAGE_TYPES.join(", ")))),
                }
            }

            pub fn type_name(&self) -> &'static str {
                match self {
                    $(StageConfig::$variant(_) => $name),*
                }
            }

            fn stage(&self) -> &dyn Stage {
                match self {
                    $(StageConfig::$variant(p) => p),*
                }
            }
        }
    };
}

stage_types! {
    Features(features::FeatureParams) = "features",
    Reference(reference::ReferenceParams) = "reference",
    Pid(pid::PidStageParams) = "pid" by pid::PidStageParams::parse,
    Driver(driver::DriverParams) = "driver",
    Kinematics(kinematics::KinematicsParams) = "kinematics",
    Energy(energy::EnergyParams) = "energy",
    Eco(eco::EcoParams) = "eco",
    Attribution(attribution::AttributionParams) = "attribution",
    Uncertainty(uncertainty::UncertaintyParams) = "uncertainty",
}

/// What a stage's output is shared by, finest last: the runner runs a
/// pipeline's stages in three phases, `Route` stages once per route (for all
/// its drivers and vehicles), `RouteDriverBatch` stages once per route and
/// driver with many routes in one batch (the driver models), `Item` stages
/// once per route × driver × vehicle. A stage runs in the finest phase of
/// its own scope and its upstream stages' (`config::dag::phases`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Scope {
    Route,
    RouteDriverBatch,
    Item,
}

/// What a stage may look at besides the item's columns: read-only resources
/// built once per run.
#[derive(Clone, Copy)]
pub struct StageContext<'a> {
    /// `None` in the route phase (once per route, for all vehicles).
    pub vehicle: Option<&'a Vehicle>,
    /// Where the route processor's grid comes from (Valhalla and the feature
    /// cache in a run, a fixture in unit tests); `None` without `valhalla:`.
    pub features: Option<&'a dyn features::FeatureProvider>,
    /// The PID's required-distance tables, one per parameter set of the
    /// pipeline's `pid` stages.
    pub pid_tables: &'a crate::dynamics::lut::Tables,
    /// The item's driver's stop behaviour at signals, learned from their
    /// trips (`bev-batch stops`), when the driver has a model that holds it;
    /// `None` in the route phase.
    pub driver_stops: Option<&'a crate::driver::stops::StopBehaviour>,
    /// The item's driver model's own error on a route, learned on their
    /// validation trips (`bev-batch route-error`), when its model holds it,
    /// else its prior's (`Contract::drawn_route_error`: then with the name of
    /// the model it was measured on); `None` in the route phase.
    pub driver_route_error: Option<(&'a crate::driver::contract::RouteError, Option<&'a str>)>,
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
    /// What the stage's output depends on (see [`Scope`]).
    pub fn scope(&self) -> Scope {
        self.stage().scope()
    }

    /// Parameter range problems, by key path relative to the stage.
    pub fn check(&self) -> Vec<(NodePath, String)> {
        self.stage().check()
    }

    pub fn reads(&self) -> Vec<ColumnSpec> {
        self.stage().reads()
    }

    pub fn writes(&self) -> Vec<ColumnSpec> {
        self.stage().writes()
    }

    pub fn run(&self, ctx: &StageContext<'_>, item: &mut ItemData) -> Result<(), StageError> {
        self.stage().run(ctx, item)
    }
}

#[cfg(test)]
mod tests {
    /// What a stage file must not contain: file, network and process I/O,
    /// model sessions, the engine's writers, the resources' builders.
    const IO: &[&str] = &[
        "std::fs",
        "fs::",
        "File::",
        "OpenOptions",
        "std::io::Write",
        "std::net",
        "TcpStream",
        "reqwest",
        "Command::new",
        "std::env",
        "Session::builder",
        "commit_from",
        "write_atomic",
        "write_parquet",
        "read_parquet",
        "crate::output",
        "crate::services",
        "crate::resources",
        "crate::valhalla::Client",
        "println!",
        "eprintln!",
        "static ",
    ];

    /// A stage written as `{}` gets its parameters' one `Default` (serde's
    /// container default), for every stage type.
    #[test]
    fn omitted_parameters_are_the_defaults() {
        use super::*;
        let doc = crate::yaml::YamlDoc::parse(std::path::Path::new("t.yaml"), "{}").unwrap();
        let root = crate::yaml::NodePath::root();
        for ty in STAGE_TYPES {
            let parsed = StageConfig::parse(ty, &doc, doc.get(&root).unwrap().clone(), &root).unwrap();
            let default = match parsed {
                StageConfig::Features(_) => StageConfig::Features(Default::default()),
                StageConfig::Reference(_) => StageConfig::Reference(Default::default()),
                StageConfig::Pid(_) => StageConfig::Pid(Default::default()),
                StageConfig::Driver(_) => StageConfig::Driver(Default::default()),
                StageConfig::Kinematics(_) => StageConfig::Kinematics(Default::default()),
                StageConfig::Energy(_) => StageConfig::Energy(Default::default()),
                StageConfig::Eco(_) => StageConfig::Eco(Default::default()),
                StageConfig::Attribution(_) => StageConfig::Attribution(Default::default()),
                StageConfig::Uncertainty(_) => StageConfig::Uncertainty(Default::default()),
            };
            assert_eq!(parsed.type_name(), *ty);
            assert_eq!(parsed, default, "{ty}");
        }
    }

    /// The stages are pure: every `src/stages/*.rs` file, its unit tests
    /// aside, names none of [`IO`] (this is the check docs/architecture.md
    /// refers to). `conformance.rs` is a test module as a whole.
    #[test]
    fn stage_modules_do_no_io() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/stages");
        let mut files: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
        files.sort();
        let mut found = Vec::new();
        for f in files.iter().filter(|f| f.file_name().is_some_and(|n| n != "conformance.rs")) {
            let text = std::fs::read_to_string(f).unwrap();
            let code = text.split("#[cfg(test)]\nmod tests").next().unwrap_or("");
            for (n, line) in code.lines().enumerate() {
                // (`'static` is a lifetime, not a static.)
                let line = line.split("//").next().unwrap_or("").replace("'static", "");
                for t in IO.iter().filter(|t| line.contains(**t)) {
                    found.push(format!("{}:{}: `{t}`", f.display(), n + 1));
                }
            }
        }
        assert!(files.len() >= 7, "the stage files were not found in {}", dir.display());
        assert!(found.is_empty(), "I/O in a stage module:\n{}", found.join("\n"));
    }
}
