//! Each stage against its declarations, on a fixture route: the columns it
//! writes are exactly its declared `writes()` (names and types; units by the
//! naming convention), it runs on an item holding nothing but its declared
//! `reads()`, and each declared read is really read (without it, the stage
//! fails). The route processor runs on a fixture [`FeatureProvider`], so no
//! Valhalla is needed; the driver stage on the shipped generic model through
//! the native kernels (with itself as its ensemble).

use std::collections::BTreeSet;
use std::sync::Arc;

use polars::prelude::*;

use super::features::{FeatureParams, FeatureProvider, GRID_COLUMNS};
use super::*;
use crate::driver::{DriverModel, Runtime};
use crate::dynamics::lut::{RequiredDistance, Tables};
use crate::frames::{Insight, GRID};
use crate::sources::ROUTE_FRAME;

/// Route length of the fixture, m.
const LEN_M: usize = 900;

/// A level-then-hilly residential street: a signal at 300 m, a 90° turn at
/// 600 m, a stop sign at the end; every [`GRID_COLUMNS`] column, in its type.
struct Fixture;

impl FeatureProvider for Fixture {
    fn grid(&self, _: &FeatureParams, pts: &[(f64, f64)]) -> Result<DataFrame, StageError> {
        let n = LEN_M + 1;
        let (lat0, lon0) = pts[0];
        let f = |name: &str, i: usize| -> f64 {
            let s = i as f64;
            match name {
                "distance_m" => s,
                "lat" => lat0 + s * 9e-6,
                "lon" => lon0,
                "elevation_m" | "elevation_raw_m" => 10.0 + 5.0 * (s / 150.0).sin(),
                "grade" | "grade_raw" => 5.0 / 150.0 * (s / 150.0).cos(),
                "heading_deg" => {
                    if i < 600 {
                        0.0
                    } else {
                        90.0
                    }
                }
                "speed_limit_kph" => 40.0,
                "edge_speed_kph" => 32.0,
                "curvature" if (590..610).contains(&i) => 12.0,
                "heading_change_deg" if i == 600 => 90.0,
                "edge_position" => (s % 100.0) / 100.0,
                _ => 0.0,
            }
        };
        let b = |name: &str, i: usize| match name {
            "traffic_signal" => i == 300,
            "stop_sign" => i == LEN_M,
            "intersection" => i == 300 || i == 600,
            "start_stop" => i == 0 || i == LEN_M,
            _ => false,
        };
        let cols = GRID_COLUMNS
            .iter()
            .map(|&(name, dtype, _)| match dtype {
                DType::F64 => Column::new(name.into(), (0..n).map(|i| f(name, i)).collect::<Vec<f64>>()),
                DType::Bool => Column::new(name.into(), (0..n).map(|i| b(name, i)).collect::<Vec<bool>>()),
                DType::I64 => Column::new(name.into(), (0..n).map(|i| (i / 100) as i64).collect::<Vec<i64>>()),
                DType::Str => Column::new(name.into(), vec!["residential"; n]),
            })
            .collect();
        DataFrame::new(n, cols).map_err(|e| StageError::Invalid(e.to_string()))
    }
}

fn stage(yaml: &str, type_name: &str) -> StageConfig {
    let doc = crate::yaml::YamlDoc::parse(std::path::Path::new("conformance.yaml"), yaml).unwrap();
    let root = crate::yaml::NodePath::root();
    StageConfig::parse(type_name, &doc, doc.get(&root).unwrap().clone(), &root).unwrap()
}

fn dtype_of(d: &DataType) -> Option<DType> {
    match d {
        DataType::Float64 => Some(DType::F64),
        DataType::Boolean => Some(DType::Bool),
        DataType::Int64 => Some(DType::I64),
        DataType::String => Some(DType::Str),
        _ => None,
    }
}

/// `(frame.name, type)` of every column of the item.
fn columns(item: &ItemData) -> BTreeSet<(String, Option<DType>)> {
    item.frames.iter().flat_map(|(f, df)| df.columns().iter().map(move |c| (format!("{f}.{}", c.name()), dtype_of(c.dtype())))).collect()
}

/// Only the declared columns of `item` (frames without a declared column
/// dropped), with its summaries.
fn only(item: &ItemData, reads: &[ColumnSpec]) -> ItemData {
    // The energy stages' summaries are rows, not columns: kept.
    let mut out = ItemData { summaries: item.summaries.clone(), ..Default::default() };
    for (f, df) in &item.frames {
        let names: Vec<&str> = reads.iter().filter(|c| &c.frame == f).map(|c| c.name).collect();
        if !names.is_empty() {
            out.frames.insert(f.clone(), df.select(names).unwrap());
        }
    }
    out
}

/// The unit a column's name promises (docs/pipeline.md: unit-suffixed names).
fn unit_of_suffix(name: &str) -> Option<&'static str> {
    const SUFFIXES: &[(&str, &str)] = &[
        ("_mps3", "m/s³"),
        ("_mps2", "m/s²"),
        ("_mps", "m/s"),
        ("_kph", "km/h"),
        ("_wh_per_km", "Wh/km"),
        ("_wh", "Wh"),
        ("_kw", "kW"),
        ("_w", "W"),
        ("_deg", "deg"),
        ("_s", "s"),
        ("_m", "m"),
    ];
    SUFFIXES.iter().find(|(s, _)| name.ends_with(s)).map(|&(_, u)| u)
}

struct Env {
    tables: Tables,
    vehicle: crate::vehicle::Vehicle,
}

impl Env {
    fn new(pid: &StageConfig) -> Env {
        let mut tables = Tables::new();
        if let StageConfig::Pid(p) = pid {
            tables.insert(RequiredDistance::key(&p.pid), Arc::new(RequiredDistance::build(&p.pid)));
        }
        let vehicle = serde_norway::from_str(crate::vehicle::preset_text("nissan_leaf_2016").unwrap()).unwrap();
        Env { tables, vehicle }
    }

    fn ctx(&self, scope: Scope) -> StageContext<'_> {
        StageContext {
            vehicle: (scope == Scope::Item).then_some(&self.vehicle),
            features: Some(&Fixture),
            pid_tables: &self.tables,
            driver_stops: None,
            driver_route_error: None,
        }
    }
}

/// Run `s` on `item` as the engine would (the driver stage batched, on `model`).
fn run(s: &StageConfig, env: &Env, model: &DriverModel, item: &ItemData) -> Result<ItemData, String> {
    match s {
        // Its ensemble: the same model again.
        StageConfig::Driver(p) => super::driver::run_batched_ensemble(p, model, &[model], &[item]).0.remove(0),
        _ => {
            let mut out = item.clone();
            s.run(&env.ctx(s.scope()), &mut out).map_err(|e| e.to_string())?;
            Ok(out)
        }
    }
}

/// The checks of the module doc for stage `s` on `input`; returns its output.
fn conforms(s: &StageConfig, env: &Env, model: &DriverModel, input: &ItemData) -> ItemData {
    let name = s.type_name();
    let (reads, writes) = (s.reads(), s.writes());
    // The driver stage declares every road feature a model may ask for; the
    // model uses its own.
    let used: Vec<&ColumnSpec> = match s {
        StageConfig::Driver(_) => reads
            .iter()
            .filter(|c| {
                ["distance_m", "v_pid_mps", "a_pid_mps2"].contains(&c.name) || model.contract.road_features.iter().any(|f| f == c.name)
            })
            .collect(),
        _ => reads.iter().collect(),
    };
    let stripped = only(input, &reads);
    let out = run(s, env, model, &stripped).unwrap_or_else(|e| panic!("{name} fails on only its declared reads: {e}"));
    let before = columns(&stripped);
    let added: BTreeSet<(String, Option<DType>)> = columns(&out).difference(&before).cloned().collect();
    let declared: BTreeSet<(String, Option<DType>)> = writes.iter().map(|c| (c.key(), Some(c.dtype))).collect();
    assert_eq!(added, declared, "{name}: written columns (left) differ from the declared writes (right)");
    for c in reads.iter().chain(&writes) {
        if let Some(u) = unit_of_suffix(c.name) {
            assert_eq!(c.unit, u, "{name}: {} is declared in {}, its name says {u}", c.key(), c.unit);
        }
    }
    for c in used {
        let rest: Vec<ColumnSpec> = reads.iter().filter(|r| r.key() != c.key()).cloned().collect();
        let without = only(input, &rest);
        assert!(run(s, env, model, &without).is_err(), "{name} declares {} but runs without it", c.key());
    }
    out
}

#[test]
fn every_stage_writes_what_it_declares_and_reads_only_what_it_declares() {
    let features = stage("{}", "features");
    let reference = stage("{}", "reference");
    let pid = stage("{}", "pid");
    let kin_pid = stage("profile: pid", "kinematics");
    let energy_pid = stage("profile: pid", "energy");
    let driver = stage("{runtime: native, ensemble: true}", "driver");
    let kin_pred = stage("profile: predicted", "kinematics");
    let energy_pred = stage("profile: predicted", "energy");
    let eco = stage("{}", "eco");
    let attribution = stage("{}", "attribution");
    let uncertainty = stage("{draws: 8, ensemble: true}", "uncertainty");
    let env = Env::new(&pid);
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let model = DriverModel::load_with(&root.join("models/generic.onnx"), 1, Runtime::Native).unwrap();

    let mut item = ItemData::default();
    let pts: Vec<(f64, f64)> = (0..10).map(|i| (60.17 + i as f64 * 8e-4, 24.94)).collect();
    item.frames.insert(ROUTE_FRAME.into(), crate::sources::route_frame(&pts).unwrap());
    // Each stage's output is the next one's input, as in the demo pipeline.
    for s in [&features, &reference, &pid, &kin_pid, &energy_pid, &driver, &kin_pred, &energy_pred, &eco, &attribution, &uncertainty] {
        let out = conforms(s, &env, &model, &item);
        // Carry everything forward (the checks ran on the stripped item).
        let mut next = item.clone();
        for (f, df) in out.frames {
            match next.frames.get_mut(&f) {
                Some(have) => {
                    for c in df.columns() {
                        have.with_column(c.clone()).unwrap();
                    }
                }
                None => {
                    next.frames.insert(f, df);
                }
            }
        }
        next.summaries.extend(out.summaries);
        item = next;
    }
    assert!(item.frame(GRID).unwrap().height() == LEN_M + 1);
    assert!(item.summaries.contains_key("pid") && item.summaries.contains_key("predicted"));
    assert!(item.summaries["predicted"].eco_delta_wh_per_km.is_some() && item.summaries["pid"].eco_delta_wh_per_km.is_none());
    let s = &item.summaries["predicted"];
    let parts: f64 = s.insights.iter().filter(|(k, _)| k.column().starts_with("cause_")).map(|(_, v)| v).sum();
    assert!((parts - s.energy_wh).abs() < 1e-9, "the causes add up to {parts} Wh, the profile used {} Wh", s.energy_wh);
    let band = |k: Insight| s.insights[&k];
    assert!(band(Insight::WhPerKmP10) <= band(Insight::WhPerKmP50) && band(Insight::WhPerKmP50) <= band(Insight::WhPerKmP90));
    // An ensemble of the model and itself: two members, no spread.
    assert_eq!(item.frame(crate::frames::ENSEMBLE).unwrap().height(), 2 * (LEN_M + 1));
    assert_eq!((band(Insight::ModelMembersN), band(Insight::WhPerKmModelSd)), (2.0, 0.0));
}
