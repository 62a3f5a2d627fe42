//! Raw pipeline YAML → checked [`Pipeline`], collecting every error.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_norway::{Mapping, Value};

use crate::yaml::{NodePath, YamlDoc};
use crate::yaml::{ConfigError, ConfigErrors};
use super::dag;
use crate::sources::SOURCE_TYPES;
use crate::stages::StageConfig;
use crate::vehicle::{self, Vehicle};
use crate::sources::{RouteKind, RouteSpec};
use crate::valhalla::{ValhallaSpec, ValhallaTarget};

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
    &["name", "description", "output", "sources", "drivers", "vehicles", "stages", "valhalla", "cache"];

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawValhalla {
    tiles: Option<PathBuf>,
    url: Option<String>,
    dataset: Option<String>,
    #[serde(default = "d_timeout")]
    timeout_s: f64,
    #[serde(default = "d_retries")]
    retries: u32,
    #[serde(default = "d_conc")]
    concurrency: usize,
    #[serde(default = "d_threads")]
    server_threads: usize,
    #[serde(default = "d_trace_points")]
    max_trace_points: usize,
}
fn d_trace_points() -> usize {
    crate::valhalla::spec::MAX_TRACE_POINTS
}
fn d_timeout() -> f64 {
    30.0
}
fn d_retries() -> u32 {
    3
}
fn d_conc() -> usize {
    4
}
fn d_threads() -> usize {
    2
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGeoJson {
    id: String,
    #[serde(rename = "type")]
    _type: String,
    path: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawOdPair {
    id: String,
    from: [f64; 2],
    to: [f64; 2],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawOdPairs {
    id: String,
    #[serde(rename = "type")]
    _type: String,
    pairs: Vec<RawOdPair>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawOdGenerate {
    id: String,
    #[serde(rename = "type")]
    _type: String,
    n: usize,
    /// [min_lat, min_lon, max_lat, max_lon]
    bbox: [f64; 4],
    min_km: f64,
    max_km: f64,
    #[serde(default)]
    seed: u64,
}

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

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDriveCycle {
    id: String,
    #[serde(rename = "type")]
    _type: String,
    /// A file, or a glob of files (`data/cycles/*.csv`).
    path: String,
    /// Route id for a single file (default: the file stem).
    name: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDriver {
    id: String,
    /// ONNX driver model (the driver-model contract); run by a `driver` stage.
    model: Option<PathBuf>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawVehicle {
    id: String,
    preset: Option<String>,
    path: Option<PathBuf>,
    /// Overrides merged into the vehicle file before it is checked.
    #[serde(default)]
    set: Mapping,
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
        None => OutputSpec { dir: cx.resolve(&Path::new("out").join(&name)), trajectories: true, figures: true, report: true, recording: true },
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
    let routes = compile_sources(&mut cx, &mut inputs);
    let drivers = compile_drivers(&mut cx, &mut inputs);
    let vehicles = compile_vehicles(&mut cx, &mut inputs);
    let (stages, broken) = compile_stages(&mut cx);
    let stages = dag::check(&mut cx.errors, &doc, stages, &routes, &broken);
    check_driver_models(&mut cx, &drivers, &stages, !broken.is_empty());
    let mut drivers: Vec<DriverSpec> = drivers.into_iter().map(|(_, d)| d).collect();
    if drivers.is_empty() {
        drivers.push(DriverSpec { id: NO_DRIVER.to_string(), model: None });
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
    let needs_valhalla = routes.iter().find(|r| matches!(r.kind, RouteKind::Od { .. })).map(|r| format!("O-D source `{}`", r.source_id))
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

fn compile_valhalla(cx: &mut Ctx<'_>) -> Option<ValhallaSpec> {
    let at = NodePath::root().key("valhalla");
    let v = cx.doc.get(&at)?.clone();
    let Some(raw) = cx.ok(cx.doc.deserialize::<RawValhalla>(&v, &at)) else { return None };
    let client = crate::valhalla::ClientOptions {
        timeout_s: raw.timeout_s,
        retries: raw.retries,
        concurrency: raw.concurrency.max(1),
        ..Default::default()
    };
    if !(raw.timeout_s.is_finite() && raw.timeout_s > 0.0 && raw.timeout_s <= 3600.0) {
        cx.err(&at.key("timeout_s"), format!("expected 0 < seconds ≤ 3600, found {}", raw.timeout_s));
    }
    if !(1..=64).contains(&raw.concurrency) {
        cx.err(&at.key("concurrency"), format!("expected 1 to 64 requests in flight, found {}", raw.concurrency));
    }
    if !(1..=64).contains(&raw.server_threads) {
        cx.err(&at.key("server_threads"), format!("expected 1 to 64 server threads, found {}", raw.server_threads));
    }
    if !(100..=1_000_000).contains(&raw.max_trace_points) {
        cx.err(&at.key("max_trace_points"), format!("expected 100 to 1000000 points per request, found {}", raw.max_trace_points));
    }
    if raw.retries > 10 {
        cx.err(&at.key("retries"), format!("expected at most 10 retries, found {}", raw.retries));
    }
    let (target, dataset) = match (raw.tiles, raw.url) {
        (Some(t), None) => {
            let dir = cx.resolve(&t);
            match crate::valhalla::build::read_dataset(&dir) {
                Ok(ds) => {
                    if let Some(want) = &raw.dataset {
                        if *want != ds.dataset_id {
                            cx.err(
                                &at.key("dataset"),
                                format!("the tiles in {} are dataset {} but the pipeline expects {want}; rebuild them or update `dataset:`", dir.display(), ds.dataset_id),
                            );
                        }
                    }
                    (ValhallaTarget::Tiles { dir, dem: ds.dem.clone() }, ds.dataset_id)
                }
                Err(_) => match raw.dataset {
                    // No tiles yet: fine as long as every route is cached.
                    Some(d) => (ValhallaTarget::Tiles { dir, dem: None }, d),
                    None => {
                        cx.err(
                            &at.key("tiles"),
                            format!("no {} in {}: build the tiles with `bev-batch valhalla build`, or name the dataset with `dataset:`", crate::valhalla::build::DATASET_FILE, dir.display()),
                        );
                        return None;
                    }
                },
            }
        }
        (None, Some(u)) => {
            if !u.starts_with("http://") {
                cx.err(&at.key("url"), format!("expected an http:// URL (TLS is not built in), found `{u}`"));
                return None;
            }
            match raw.dataset {
                Some(d) => (ValhallaTarget::Url(u), d),
                None => {
                    cx.err(&at, "with `url:` name the map data with `dataset:` (it is part of every cache key)");
                    return None;
                }
            }
        }
        _ => {
            cx.err(&at, "give exactly one of `tiles:` (a dir made by `bev-batch valhalla build`) or `url:`");
            return None;
        }
    };
    Some(ValhallaSpec { target, dataset, client, server_threads: raw.server_threads.max(1), max_trace_points: raw.max_trace_points })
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

fn compile_sources(cx: &mut Ctx<'_>, inputs: &mut Vec<InputFile>) -> Vec<RouteSpec> {
    let mut routes: Vec<RouteSpec> = Vec::new();
    let mut source_ids = HashSet::new();
    let mut route_at: HashMap<String, NodePath> = HashMap::new();
    for (at, v) in cx.seq("sources", true) {
        let Some(ty) = entry_type(cx, &at, &v, SOURCE_TYPES, "source") else { continue };
        let mut add = |cx: &mut Ctx<'_>, id: String, source: &str, kind: RouteKind, path: &NodePath| {
            if let Some(prev) = route_at.get(&id) {
                let prev = cx.doc.locate(prev);
                cx.err(path, format!("route id `{id}` is already given by the source at {prev}"));
                return;
            }
            if !valid_id(&id) {
                cx.err(path, format!("route id `{id}` must be 1–64 characters of A–Z, a–z, 0–9, `_-.`"));
                return;
            }
            route_at.insert(id.clone(), path.clone());
            routes.push(RouteSpec { id, source_id: source.to_string(), kind });
        };
        match ty.as_str() {
            "geojson" => {
                let Some(raw) = cx.ok(cx.doc.deserialize::<RawGeoJson>(&v, &at)) else { continue };
                cx.check_id(&at.key("id"), &raw.id, &mut source_ids, "source");
                let files = match expand(&cx.resolve(Path::new(&raw.path))) {
                    Ok(f) => f,
                    Err(m) => {
                        cx.err(&at.key("path"), m);
                        continue;
                    }
                };
                for f in files {
                    inputs.push(InputFile { role: format!("source:{}", raw.id), path: f.clone() });
                    let stem = f.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_string();
                    // A readable file with several lines gives one route each; an
                    // unreadable one stays one route that fails when it runs.
                    match crate::sources::geojson::read_lines(&f) {
                        Ok(rs) if rs.len() > 1 => {
                            for (i, r) in rs.iter().enumerate() {
                                let named = match r {
                                    Ok(r) => r.id.clone(),
                                    Err(b) => b.id.clone(),
                                };
                                let id = named.filter(|x| valid_id(x)).unwrap_or_else(|| format!("{stem}-{i}"));
                                add(cx, id, &raw.id, RouteKind::GeoJson { path: f.clone(), index: Some(i) }, &at.key("path"));
                            }
                        }
                        _ => add(cx, stem, &raw.id, RouteKind::GeoJson { path: f.clone(), index: None }, &at.key("path")),
                    }
                }
                continue;
            }
            "od_pairs" => {
                let Some(raw) = cx.ok(cx.doc.deserialize::<RawOdPairs>(&v, &at)) else { continue };
                cx.check_id(&at.key("id"), &raw.id, &mut source_ids, "source");
                for (i, pr) in raw.pairs.iter().enumerate() {
                    let pat = at.key("pairs").index(i);
                    let mut ok = true;
                    for (k, pt) in [("from", pr.from), ("to", pr.to)] {
                        if let Err(m) = crate::features::geometry::check_point((pt[0], pt[1])) {
                            cx.err(&pat.key(k), format!("{m}; expected [lat, lon]"));
                            ok = false;
                        }
                    }
                    if ok {
                        add(cx, pr.id.clone(), &raw.id, RouteKind::Od { from: (pr.from[0], pr.from[1]), to: (pr.to[0], pr.to[1]) }, &pat.key("id"));
                    }
                }
                continue;
            }
            "od_generate" => {
                let Some(raw) = cx.ok(cx.doc.deserialize::<RawOdGenerate>(&v, &at)) else { continue };
                cx.check_id(&at.key("id"), &raw.id, &mut source_ids, "source");
                let b = raw.bbox;
                if crate::features::geometry::check_point((b[0], b[1])).is_err()
                    || crate::features::geometry::check_point((b[2], b[3])).is_err()
                    || b[0] >= b[2]
                    || b[1] >= b[3]
                {
                    cx.err(&at.key("bbox"), format!("expected [min_lat, min_lon, max_lat, max_lon] with min < max, found {b:?}"));
                    continue;
                }
                if !(raw.min_km >= 0.0 && raw.min_km <= raw.max_km && raw.max_km.is_finite()) {
                    cx.err(&at.key("min_km"), format!("need 0 ≤ min_km ≤ max_km, found {} and {}", raw.min_km, raw.max_km));
                    continue;
                }
                if raw.n == 0 || raw.n > 1_000_000 {
                    cx.err(&at.key("n"), format!("expected 1 to 1000000 pairs, found {}", raw.n));
                    continue;
                }
                match crate::sources::od::generate(raw.n, b, raw.min_km, raw.max_km, raw.seed) {
                    Ok(pairs) => {
                        let w = raw.n.to_string().len().max(4);
                        for (i, (o, d)) in pairs.into_iter().enumerate() {
                            add(cx, format!("{}-{:0w$}", raw.id, i + 1), &raw.id, RouteKind::Od { from: o, to: d }, &at.key("n"));
                        }
                    }
                    Err(m) => cx.err(&at.key("n"), m),
                }
                continue;
            }
            _ => {}
        }
        let Some(raw) = cx.ok(cx.doc.deserialize::<RawDriveCycle>(&v, &at)) else { continue };
        cx.check_id(&at.key("id"), &raw.id, &mut source_ids, "source");
        let pattern = cx.resolve(Path::new(&raw.path));
        let files = match expand(&pattern) {
            Ok(f) => f,
            Err(m) => {
                cx.err(&at.key("path"), m);
                continue;
            }
        };
        if raw.name.is_some() && files.len() != 1 {
            cx.err(&at.key("name"), format!("`name` needs `path` to match one file; it matches {}", files.len()));
            continue;
        }
        for f in files {
            let id = raw.name.clone().unwrap_or_else(|| {
                f.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_string()
            });
            if !valid_id(&id) {
                cx.err(&at.key("path"), format!("route id `{id}` (from {}) must be 1–64 characters of A–Z, a–z, 0–9, `_-.`", f.display()));
                continue;
            }
            if let Some(prev) = route_at.get(&id) {
                let prev = cx.doc.locate(prev);
                cx.err(&at.key("path"), format!("route id `{id}` is already given by the source at {prev}"));
                continue;
            }
            route_at.insert(id.clone(), at.key("path"));
            inputs.push(InputFile { role: format!("source:{}", raw.id), path: f.clone() });
            routes.push(RouteSpec { id, source_id: raw.id.clone(), kind: RouteKind::DriveCycle { path: f } });
        }
    }
    routes
}

/// A path, or a glob when it has `*`, `?` or `[`. Zero matches is an error.
fn expand(pattern: &Path) -> Result<Vec<PathBuf>, String> {
    let s = pattern.to_string_lossy();
    if !s.contains(['*', '?', '[']) {
        return if pattern.is_file() {
            Ok(vec![pattern.to_path_buf()])
        } else {
            Err(format!("file not found: {}", pattern.display()))
        };
    }
    let mut files: Vec<PathBuf> = glob::glob(&s)
        .map_err(|e| format!("bad glob `{s}`: {e}"))?
        .filter_map(Result::ok)
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(format!("glob `{s}` matches no file"));
    }
    Ok(files)
}

fn compile_drivers(cx: &mut Ctx<'_>, inputs: &mut Vec<InputFile>) -> Vec<(NodePath, DriverSpec)> {
    let mut seen = HashSet::new();
    let mut out = Vec::new();
    for (at, v) in cx.seq("drivers", false) {
        let Some(d) = cx.ok(cx.doc.deserialize::<RawDriver>(&v, &at)) else { continue };
        cx.check_id(&at.key("id"), &d.id, &mut seen, "driver");
        let model = d.model.as_ref().map(|m| cx.resolve(m));
        if let (Some(raw), Some(m)) = (&d.model, &model) {
            if m.is_file() {
                inputs.push(InputFile { role: format!("driver_model:{}", d.id), path: m.clone() });
            } else {
                cx.err(&at.key("model"), format!("driver model file `{}` not found (at {})", raw.display(), m.display()));
            }
        }
        out.push((at, DriverSpec { id: d.id, model }));
    }
    out
}

/// A `driver` stage needs a model for every driver; a model needs a `driver`
/// stage (not said when a stage failed to parse: it may be that one).
fn check_driver_models(cx: &mut Ctx<'_>, drivers: &[(NodePath, DriverSpec)], stages: &[StageSpec], some_unparsed: bool) {
    let stage = stages.iter().find(|s| matches!(s.config, StageConfig::Driver(_)));
    match stage {
        Some(st) if drivers.is_empty() => cx.err(
            &NodePath::root(),
            format!("stage `{}` (type driver) needs `drivers:`, each with a `model:`", st.id),
        ),
        Some(st) => {
            for (at, d) in drivers.iter().filter(|(_, d)| d.model.is_none()) {
                cx.err(at, format!("driver `{}` has no `model:`; stage `{}` (type driver) needs one per driver", d.id, st.id));
            }
        }
        None if some_unparsed => {}
        None => {
            for (at, d) in drivers.iter().filter(|(_, d)| d.model.is_some()) {
                cx.err(
                    &at.key("model"),
                    format!("driver `{}` has a model but no stage of type `driver` runs it (add one after `pid`)", d.id),
                );
            }
        }
    }
}

fn compile_vehicles(cx: &mut Ctx<'_>, inputs: &mut Vec<InputFile>) -> Vec<VehicleSpec> {
    let mut seen = HashSet::new();
    let mut out = Vec::new();
    for (at, v) in cx.seq("vehicles", true) {
        let Some(raw) = cx.ok(cx.doc.deserialize::<RawVehicle>(&v, &at)) else { continue };
        cx.check_id(&at.key("id"), &raw.id, &mut seen, "vehicle");
        let (vdoc, origin) = match (&raw.preset, &raw.path) {
            (Some(p), None) => match vehicle::preset_text(p) {
                Some(text) => {
                    let origin = format!("preset:{p}");
                    (YamlDoc::parse(Path::new(&origin), text), origin)
                }
                None => {
                    let names: Vec<&str> = vehicle::PRESETS.iter().map(|(n, _)| *n).collect();
                    cx.err(&at.key("preset"), format!("unknown vehicle preset `{p}`; presets are: {}", names.join(", ")));
                    continue;
                }
            },
            (None, Some(p)) => {
                let f = cx.resolve(p);
                inputs.push(InputFile { role: format!("vehicle:{}", raw.id), path: f.clone() });
                (YamlDoc::load(&f), f.display().to_string())
            }
            _ => {
                cx.err(&at, "a vehicle needs exactly one of `preset:` or `path:`");
                continue;
            }
        };
        let mut vdoc = match vdoc {
            Ok(d) => d,
            Err(e) => {
                cx.errors.push(e);
                continue;
            }
        };
        if !vdoc.value.is_mapping() {
            let what = if vdoc.value.is_null() { "the file is empty" } else { "this is not a mapping" };
            let e = vdoc.error(&NodePath::root(), format!("{what}; expected vehicle parameters (name, mass_kg, drag_coefficient, …, battery_capacity_wh)"));
            cx.errors.push(e);
            continue;
        }
        // Overrides: each key must exist in the file; errors about it point at `set:`.
        let mut overridden: Vec<String> = Vec::new();
        if let Some(base) = vdoc.value.as_mapping_mut() {
            for (k, val) in &raw.set {
                let key = k.as_str().unwrap_or_default().to_string();
                if !base.contains_key(k) && !matches!(key.as_str(), "regen_eta_max" | "sources") {
                    let e = cx.doc.key_error(&at.key("set").key(&key), format!("`{key}` is not a vehicle parameter of {origin}"));
                    cx.errors.push(e);
                    continue;
                }
                merge(base, k.clone(), val.clone());
                overridden.push(key);
            }
        }
        let relocate = |cx: &mut Ctx<'_>, path: &NodePath, msg: String, vdoc: &YamlDoc| match path.0.first() {
            Some(crate::yaml::Seg::Key(k)) if overridden.contains(k) => {
                let mut p = at.key("set");
                p.0.extend(path.0.iter().cloned());
                cx.err(&p, msg);
            }
            _ => cx.errors.push(vdoc.error(path, msg)),
        };
        let veh: Vehicle = match crate::yaml::deserialize_with_path(&vdoc, vdoc.value.clone(), &NodePath::root()) {
            Ok(v) => v,
            Err((p, msg)) => {
                relocate(cx, &p, msg, &vdoc);
                continue;
            }
        };
        for (p, msg) in veh.check() {
            relocate(cx, &p, msg, &vdoc);
        }
        vdoc.value = Value::Null;
        out.push(VehicleSpec { id: raw.id, origin, vehicle: veh });
    }
    out
}

/// Merge `val` into `base[k]`, recursing into mappings so `rolling: {c1: …}` keeps `cr`.
fn merge(base: &mut Mapping, k: Value, val: Value) {
    match (base.get_mut(&k), val) {
        (Some(Value::Mapping(b)), Value::Mapping(o)) => {
            for (kk, vv) in o {
                merge(b, kk, vv);
            }
        }
        (_, val) => {
            base.insert(k, val);
        }
    }
}

/// The stages that parsed, and the ids of those that did not (so the DAG
/// check does not report follow-on errors about them).
fn compile_stages(cx: &mut Ctx<'_>) -> (Vec<(NodePath, StageSpec)>, HashSet<String>) {
    let mut seen = HashSet::new();
    let mut out = Vec::new();
    let mut broken = HashSet::new();
    let valid: Vec<&str> = crate::stages::STAGE_TYPES.to_vec();
    for (at, v) in cx.seq("stages", true) {
        let errors_before = cx.errors.len();
        let id_hint = v.get("id").and_then(Value::as_str).map(str::to_string);
        let parsed = compile_stage(cx, &at, &v, &valid, &mut seen);
        match parsed {
            Some(s) if cx.errors.len() == errors_before => out.push((at, s)),
            Some(s) => {
                broken.insert(s.id.clone());
                out.push((at, s));
            }
            None => {
                broken.extend(id_hint);
            }
        }
    }
    (out, broken)
}

fn compile_stage(cx: &mut Ctx<'_>, at: &NodePath, v: &Value, valid: &[&str], seen: &mut HashSet<String>) -> Option<StageSpec> {
    let at = at.clone();
    let v = v.clone();
    {
        let Some(ty) = entry_type(cx, &at, &v, valid, "stage") else { return None };
        let mut m = v.as_mapping().cloned().unwrap_or_default();
        let id = match m.remove("id") {
            Some(Value::String(s)) => s,
            Some(_) => {
                cx.err(&at.key("id"), "expected a string id");
                return None;
            }
            None => {
                cx.err(&at, "missing `id:`");
                return None;
            }
        };
        cx.check_id(&at.key("id"), &id, seen, "stage");
        m.remove("type");
        let after: Vec<String> = match m.remove("after") {
            None => Vec::new(),
            Some(a) => match cx.doc.deserialize(&a, &at.key("after")) {
                Ok(a) => a,
                Err(e) => {
                    cx.errors.push(e);
                    return None;
                }
            },
        };
        let config = match StageConfig::parse(&ty, cx.doc, Value::Mapping(m), &at) {
            Ok(c) => c,
            Err(e) => {
                cx.errors.push(e);
                return None;
            }
        };
        for (p, msg) in config.check() {
            let mut full = at.clone();
            full.0.extend(p.0);
            cx.err(&full, msg);
        }
        Some(StageSpec { id, after, config })
    }
}
