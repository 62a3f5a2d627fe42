//! Raw pipeline YAML → checked [`Pipeline`], collecting every error: the
//! top level, the `output:` and `cache:` keys and the checks across sections
//! here; each other section in its own file under `compile/`.

mod drivers;
mod sources;
mod stages;
mod valhalla;
mod vehicles;

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_norway::{Mapping, Value};

use super::dag;
use crate::sources::SOURCE_TYPES;
use crate::sources::{RouteKind, RouteSpec};
use crate::stages::StageConfig;
use crate::valhalla::{ValhallaSpec, ValhallaTarget};
use crate::vehicle::{self, Vehicle};
use crate::yaml::{ConfigError, ConfigErrors};
use crate::yaml::{NodePath, YamlDoc};
use drivers::{check_driver_models, check_reference_driver, compile_drivers};
use sources::compile_sources;
mod weather;
use stages::compile_stages;
use valhalla::compile_valhalla;
use vehicles::compile_vehicles;

/// A validated pipeline, ready to plan and run.
#[derive(Clone, Debug)]
pub struct Pipeline {
    pub file: PathBuf,
    pub name: String,
    pub output: OutputSpec,
    pub routes: Vec<RouteSpec>,
    pub drivers: Vec<DriverSpec>,
    pub vehicles: Vec<VehicleSpec>,
    /// In execution (topological) order.
    pub stages: Vec<StageSpec>,
    /// Every file the pipeline reads, for the manifest.
    pub inputs: Vec<InputFile>,
    /// The Valhalla the route sources and the features stage use.
    pub valhalla: Option<ValhallaSpec>,
    /// Feature and route-geometry cache.
    pub cache_dir: PathBuf,
}

#[derive(Clone, Debug)]
pub struct OutputSpec {
    pub dir: PathBuf,
    pub trajectories: bool,
    /// Per-item figures (PNG + SVG) in `figures/`.
    pub figures: bool,
    /// `report.html` + `report.md` at the end of the run.
    pub report: bool,
    /// `recording.rrd` (Rerun).
    pub recording: bool,
}

#[derive(Clone, Debug)]
pub struct DriverSpec {
    pub id: String,
    /// The driver's ONNX model, resolved against the pipeline file.
    pub model: Option<PathBuf>,
    /// More models of the same driver (other training restarts), run beside
    /// `model` by a driver stage with `ensemble: true`: the model's own
    /// uncertainty in the uncertainty stage's draws.
    pub ensemble: Vec<PathBuf>,
}

#[derive(Clone, Debug)]
pub struct VehicleSpec {
    pub id: String,
    /// `preset:NAME` or the file path, for the manifest.
    pub origin: String,
    pub vehicle: Vehicle,
}

#[derive(Clone, Debug)]
pub struct StageSpec {
    pub id: String,
    pub after: Vec<String>,
    pub config: StageConfig,
}

#[derive(Clone, Debug)]
pub struct InputFile {
    pub role: String,
    pub path: PathBuf,
}

impl Pipeline {
    /// The phase of each stage, in execution order (see [`super::dag::phases`]).
    pub fn phases(&self) -> Vec<crate::stages::Scope> {
        super::dag::phases(&self.stages)
    }

    /// The `driver` stage (its index and parameters), if there is one.
    pub fn driver_stage(&self) -> Option<(usize, &crate::stages::driver::DriverParams)> {
        self.stages.iter().enumerate().find_map(|(i, s)| match &s.config {
            StageConfig::Driver(dp) => Some((i, dp)),
            _ => None,
        })
    }

    /// The `features` stage's parameters, if there is one.
    pub fn features_stage(&self) -> Option<&crate::stages::features::FeatureParams> {
        self.stages.iter().find_map(|s| match &s.config {
            StageConfig::Features(f) => Some(f),
            _ => None,
        })
    }
}

/// The driver id of items when the pipeline names no drivers.
pub const NO_DRIVER: &str = "none";

const TOP_KEYS: &[&str] =
    &["name", "description", "output", "sources", "drivers", "vehicles", "stages", "valhalla", "cache", "weather", "temperature_c"];

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawOutput {
    dir: Option<PathBuf>,
    #[serde(default = "yes")]
    trajectories: bool,
    #[serde(default = "yes")]
    figures: bool,
    #[serde(default = "yes")]
    report: bool,
    /// Defaults to `trajectories`: the recording is built from them.
    #[serde(default)]
    recording: Option<bool>,
}

fn yes() -> bool {
    true
}

struct Ctx<'a> {
    doc: &'a YamlDoc,
    dir: PathBuf,
    errors: Vec<ConfigError>,
}

impl Ctx<'_> {
    /// The value, or `None` with its error recorded.
    fn ok<T>(&mut self, r: Result<T, ConfigError>) -> Option<T> {
        r.map_err(|e| self.errors.push(e)).ok()
    }
    fn err(&mut self, path: &NodePath, msg: impl Into<String>) {
        let e = self.doc.error(path, msg);
        self.errors.push(e);
    }
    fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.dir.join(p)
        }
    }
    /// The sequence at `key`, or an error if present and not a sequence.
    fn seq(&mut self, key: &str, required: bool) -> Vec<(NodePath, Value)> {
        let path = NodePath::root().key(key);
        match self.doc.get(&path) {
            None | Some(Value::Null) if !required => Vec::new(),
            None | Some(Value::Null) => {
                self.err(&NodePath::root(), format!("missing required key `{key}` (a list)"));
                Vec::new()
            }
            Some(Value::Sequence(s)) => {
                if s.is_empty() && required {
                    self.err(&path, "expected at least one entry");
                }
                s.iter().enumerate().map(|(i, v)| (path.index(i), v.clone())).collect()
            }
            Some(_) => {
                self.err(&path, "expected a list");
                Vec::new()
            }
        }
    }
    fn check_id(&mut self, path: &NodePath, id: &str, seen: &mut HashSet<String>, what: &str) {
        if !valid_id(id) {
            self.err(path, format!("{what} id `{id}` must be 1–64 characters of A–Z, a–z, 0–9, `_`, `-`, `.`"));
        } else if !seen.insert(id.to_string()) {
            self.err(path, format!("duplicate {what} id `{id}`"));
        }
    }
}

/// Ids become file names, so they are kept to a safe character set.
pub fn valid_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 64
        && !id.starts_with('.')
        && id.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
}

pub fn compile(file: &Path) -> Result<Pipeline, ConfigErrors> {
    compile_doc(file, YamlDoc::load(file)?)
}

/// Compile pipeline text as if read from `file` (relative paths resolve
/// against its directory). The fuzz target's entry point.
pub fn compile_str(file: &Path, text: &str) -> Result<Pipeline, ConfigErrors> {
    compile_doc(file, YamlDoc::parse(file, text)?)
}

fn compile_doc(file: &Path, doc: YamlDoc) -> Result<Pipeline, ConfigErrors> {
    let dir = file.parent().map(Path::to_path_buf).unwrap_or_default();
    let dir = if dir.as_os_str().is_empty() { PathBuf::from(".") } else { dir };
    let mut cx = Ctx { doc: &doc, dir, errors: Vec::new() };
    let root = NodePath::root();

    let Some(top) = doc.value.as_mapping() else {
        return Err(doc.error(&root, "expected a mapping with keys sources, vehicles, stages, output").into());
    };
    for k in top.keys() {
        match k.as_str() {
            Some(s) if TOP_KEYS.contains(&s) => {}
            _ => {
                let name = k.as_str().map(str::to_string).unwrap_or_else(|| format!("{k:?}"));
                let e = doc.key_error(&root.key(&name), format!("unknown key `{name}`; valid keys are: {}", TOP_KEYS.join(", ")));
                cx.errors.push(e);
            }
        }
    }

    let stem = file.file_stem().and_then(|s| s.to_str()).unwrap_or("pipeline").to_string();
    let name = match doc.get(&root.key("name")) {
        None => stem.clone(),
        Some(Value::String(s)) if valid_id(s) => s.clone(),
        Some(v) => {
            cx.err(&root.key("name"), format!("expected an id (A–Z, a–z, 0–9, `_-.`), found {v:?}"));
            stem.clone()
        }
    };
    if let Some(v) = doc.get(&root.key("description")) {
        if !v.is_string() {
            cx.err(&root.key("description"), "expected a string");
        }
    }

    let output = match doc.get(&root.key("output")) {
        None => {
            OutputSpec { dir: cx.resolve(&Path::new("out").join(&name)), trajectories: true, figures: true, report: true, recording: true }
        }
        Some(v) => match doc.deserialize::<RawOutput>(v, &root.key("output")) {
            Ok(o) => {
                if o.recording == Some(true) && !o.trajectories {
                    cx.err(
                        &root.key("output").key("recording"),
                        "the recording is built from the trajectories and route grids: with `trajectories: false`, set `recording: false` (or leave it out)",
                    );
                }
                OutputSpec {
                    dir: cx.resolve(&o.dir.unwrap_or_else(|| Path::new("out").join(&name))),
                    trajectories: o.trajectories,
                    figures: o.figures,
                    report: o.report,
                    recording: o.recording.unwrap_or(o.trajectories),
                }
            }
            Err(e) => {
                cx.errors.push(e);
                OutputSpec { dir: PathBuf::new(), trajectories: true, figures: true, report: true, recording: true }
            }
        },
    };

    let mut inputs = vec![InputFile { role: "pipeline".into(), path: file.to_path_buf() }];
    let mut routes = compile_sources(&mut cx, &mut inputs);
    weather::apply_pipeline_temperature(&mut cx, &mut routes);
    weather::apply_weather(&mut cx, &mut inputs, &mut routes);
    let drivers = compile_drivers(&mut cx, &mut inputs);
    let vehicles = compile_vehicles(&mut cx, &mut inputs);
    let (mut stages, broken) = compile_stages(&mut cx);
    stages::inherit_pid(&mut cx, &mut stages);
    check_reference_driver(&mut cx, &drivers, &stages);
    let stages = dag::check(&mut cx.errors, &doc, stages, &routes, &broken);
    check_driver_models(&mut cx, &drivers, &stages, !broken.is_empty());
    let mut drivers: Vec<DriverSpec> = drivers.into_iter().map(|(_, d)| d).collect();
    if drivers.is_empty() {
        drivers.push(DriverSpec { id: NO_DRIVER.to_string(), model: None, ensemble: Vec::new() });
    }
    let valhalla = compile_valhalla(&mut cx);
    let cache_dir = match doc.get(&root.key("cache")) {
        None => cx.resolve(Path::new("cache")),
        Some(Value::String(s)) => cx.resolve(Path::new(s)),
        Some(_) => {
            cx.err(&root.key("cache"), "expected a directory path");
            PathBuf::new()
        }
    };
    let needs_valhalla = routes
        .iter()
        .find(|r| matches!(r.kind, RouteKind::Od { .. }))
        .map(|r| format!("O-D source `{}`", r.source_id))
        .or_else(|| stages.iter().find(|s| matches!(s.config, StageConfig::Features(_))).map(|s| format!("stage `{}`", s.id)));
    if let (None, None, Some(who)) = (&valhalla, doc.get(&root.key("valhalla")), needs_valhalla) {
        cx.err(&root, format!("{who} needs a `valhalla:` section (tiles: DIR or url: URL)"));
    }

    if !cx.errors.is_empty() {
        let mut errors = cx.errors;
        errors.sort_by(|a, b| {
            (a.location.file != *file, &a.location.file, a.location.line, a.location.column).cmp(&(
                b.location.file != *file,
                &b.location.file,
                b.location.line,
                b.location.column,
            ))
        });
        errors.dedup();
        return Err(ConfigErrors(errors));
    }
    Ok(Pipeline { file: file.to_path_buf(), name, output, routes, drivers, vehicles, stages, inputs, valhalla, cache_dir })
}

/// The `type:` of an entry, or an error naming the valid types.
fn entry_type(cx: &mut Ctx<'_>, at: &NodePath, v: &Value, valid: &[&str], what: &str) -> Option<String> {
    let Some(m) = v.as_mapping() else {
        cx.err(at, format!("expected a mapping with `type:` (one of {})", valid.join(", ")));
        return None;
    };
    match m.get("type") {
        None => {
            cx.err(at, format!("missing `type:`; valid {what} types are: {}", valid.join(", ")));
            None
        }
        Some(Value::String(t)) if valid.contains(&t.as_str()) => Some(t.clone()),
        Some(t) => {
            let shown = t.as_str().map(str::to_string).unwrap_or_else(|| format!("{t:?}"));
            cx.err(&at.key("type"), format!("unknown {what} type `{shown}`; valid types are: {}", valid.join(", ")));
            None
        }
    }
}
