//! The calibration spec: the free parameters (closed, each with its bound
//! and transform), the measurements and their targets, and the spec's
//! parser (every problem collected, by key path).

use std::path::{Component, Path, PathBuf};

use polars::prelude::DataFrame;
use serde::Deserialize;
use serde_norway::Value;

use crate::sources::drive_cycle;
use crate::stages::energy::EnergyParams;
use crate::stages::kinematics::{intervals, Intervals};
use crate::stages::Stage as _;
use crate::vehicle::{self, Vehicle};
use crate::yaml::{ConfigError, ConfigErrors, NodePath, YamlDoc};

// ───────────────────────────── free parameters ─────────────────────────────

/// The parameters a calibration may free (a closed set: each has a bound and a transform).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Param {
    /// Auxiliary load, W (≥ 0; fitted as ln P, so > 0).
    AuxPowerW,
    /// α of the regenerative efficiency exp(−α/|a|), m/s² (> 0).
    RegenAlphaMps2,
    /// Battery efficiency η_b (in (0, 1]).
    EtaBattery,
    /// Motor efficiency η_m (in (0, 1]).
    EtaMotor,
    /// Driveline efficiency η_dl (in (0, 1]).
    EtaDriveline,
    /// C_D·A_f, m²: fitted as one product (the two only ever appear together);
    /// written back as `drag_coefficient` with the frontal area kept.
    DragAreaM2,
    /// Rolling constant C_r (> 0).
    RollingCr,
}

impl Param {
    pub const ALL: [Param; 7] = [
        Param::AuxPowerW,
        Param::RegenAlphaMps2,
        Param::EtaBattery,
        Param::EtaMotor,
        Param::EtaDriveline,
        Param::DragAreaM2,
        Param::RollingCr,
    ];

    /// The key in a spec's `free:` list.
    pub fn key(self) -> &'static str {
        match self {
            Param::AuxPowerW => "aux_power_w",
            Param::RegenAlphaMps2 => "regen_alpha_mps2",
            Param::EtaBattery => "eta_battery",
            Param::EtaMotor => "eta_motor",
            Param::EtaDriveline => "eta_driveline",
            Param::DragAreaM2 => "drag_area_m2",
            Param::RollingCr => "rolling_cr",
        }
    }

    pub fn unit(self) -> &'static str {
        match self {
            Param::AuxPowerW => "W",
            Param::RegenAlphaMps2 => "m/s²",
            Param::DragAreaM2 => "m²",
            _ => "",
        }
    }

    pub fn get(self, v: &Vehicle) -> f64 {
        match self {
            Param::AuxPowerW => v.aux_power_w,
            Param::RegenAlphaMps2 => v.regen_alpha_mps2,
            Param::EtaBattery => v.eta_battery,
            Param::EtaMotor => v.eta_motor,
            Param::EtaDriveline => v.eta_driveline,
            Param::DragAreaM2 => v.drag_coefficient * v.frontal_area_m2,
            Param::RollingCr => v.rolling.cr,
        }
    }

    pub fn set(self, v: &mut Vehicle, x: f64) {
        match self {
            Param::AuxPowerW => v.aux_power_w = x,
            Param::RegenAlphaMps2 => v.regen_alpha_mps2 = x,
            Param::EtaBattery => v.eta_battery = x,
            Param::EtaMotor => v.eta_motor = x,
            Param::EtaDriveline => v.eta_driveline = x,
            Param::DragAreaM2 => v.drag_coefficient = x / v.frontal_area_m2,
            Param::RollingCr => v.rolling.cr = x,
        }
    }

    pub(super) fn is_efficiency(self) -> bool {
        matches!(self, Param::EtaBattery | Param::EtaMotor | Param::EtaDriveline)
    }

    /// Physical value → the unconstrained fit variable (logit or ln). A start
    /// on the bound (η = 1, P_aux = 0) is moved just inside it.
    pub(super) fn fit_var(self, x: f64) -> f64 {
        if self.is_efficiency() {
            let x = x.clamp(1e-9, 1.0 - 1e-9);
            (x / (1.0 - x)).ln()
        } else {
            x.max(if self == Param::AuxPowerW { 1.0 } else { 1e-12 }).ln()
        }
    }

    /// The fit variable → physical value, inside the bounds for every finite u.
    pub(super) fn physical(self, u: f64) -> f64 {
        if self.is_efficiency() {
            1.0 / (1.0 + (-u).exp())
        } else {
            u.exp()
        }
    }

    /// s_j of the prior term (see the module doc): an efficiency's room is
    /// its loss 1 − η₀ (0.90 → 0.95 halves the loss: a large change, not 5.6 %).
    pub(super) fn prior_scale(self, x0: f64) -> f64 {
        match self {
            Param::AuxPowerW => x0.abs().max(100.0),
            p if p.is_efficiency() => (1.0 - x0).max(0.01),
            _ => x0.abs().max(1e-12),
        }
    }
}

// ─────────────────────────────────── spec ──────────────────────────────────

/// A checked calibration spec.
#[derive(Clone, Debug)]
pub struct Spec {
    pub file: PathBuf,
    /// `preset:NAME` or the vehicle file's path.
    pub vehicle_origin: String,
    pub vehicle: Vehicle,
    /// The fitted vehicle's `name` (default: the base's name + " (calibrated)").
    pub name: String,
    pub free: Vec<Param>,
    pub prior_weight: f64,
    pub energy: EnergyParams,
    /// The fitted measurements.
    pub measurements: Vec<Measurement>,
    /// Held-out traces: evaluated before and after, not fitted.
    pub check: Vec<Measurement>,
}

/// One trace and, for a fitted measurement, its target.
#[derive(Clone, Debug)]
pub struct Measurement {
    /// `name:`, or the file stem.
    pub label: String,
    /// `cycle` or `trip` (the key it was given under).
    pub kind: &'static str,
    pub path: PathBuf,
    pub target: Option<Target>,
    pub source: Option<String>,
    pub weight: f64,
    pub(super) trace: Trace,
}

/// What was measured on a trace, as the model computes it (battery side).
#[derive(Clone, Debug, PartialEq)]
pub struct Target {
    pub unit: Unit,
    /// Battery-side value the model is fitted to.
    pub value: f64,
    /// The value as given, and on which basis (`wall` values are × `charge_efficiency`).
    pub given: f64,
    pub basis: Basis,
    /// For a `soc_used:` target: the SOC drop and the capacity (Wh) it was taken of.
    pub from_soc: Option<(f64, f64)>,
}

/// What converts a measurement's target to battery-side Wh or Wh/km.
#[derive(Clone, Copy, Debug)]
struct Conversions {
    /// Wall → battery (`charge_efficiency:`).
    charge_efficiency: Option<f64>,
    /// The base vehicle's `battery_capacity_wh` (for `soc_used:`).
    capacity_wh: Option<f64>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Unit {
    WhPerKm,
    Wh,
}

/// Where a measured energy was metered.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Basis {
    /// Drawn from the battery, what VT-CPEM computes (the default).
    #[default]
    Battery,
    /// From the wall socket on recharge (EPA dyno figures): charger and
    /// charging losses included; multiplied by `charge_efficiency` to compare.
    Wall,
}

/// A trace's interval kinematics, computed once.
#[derive(Clone, Debug)]
pub(super) struct Trace {
    pub(super) time_s: Vec<f64>,
    pub(super) grade: Vec<f64>,
    pub(super) k: Intervals,
}

impl Trace {
    pub(super) fn distance_km(&self) -> f64 {
        self.k.distance_m.last().copied().unwrap_or(0.0) / 1000.0
    }
}

const TOP_KEYS: &[&str] = &["vehicle", "name", "free", "prior_weight", "soc_start", "charge_efficiency", "measurements", "check"];
const DEFAULT_PRIOR_WEIGHT: f64 = 0.1;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawVehicle {
    preset: Option<String>,
    #[serde(alias = "file")]
    path: Option<PathBuf>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMeasurement {
    cycle: Option<PathBuf>,
    trip: Option<PathBuf>,
    name: Option<String>,
    wh_per_km: Option<f64>,
    energy_wh: Option<f64>,
    /// Share of the battery's capacity the trip used (a logged SOC drop, 0–1].
    soc_used: Option<f64>,
    #[serde(default)]
    basis: Basis,
    source: Option<String>,
    weight: Option<f64>,
}

/// Read and check a spec, reporting every problem (file, line, key) at once.
pub fn load_spec(file: &Path) -> Result<Spec, ConfigErrors> {
    let doc = YamlDoc::load(file)?;
    parse_spec(&doc)
}

/// Check a parsed spec (see [`load_spec`]).
pub fn parse_spec(doc: &YamlDoc) -> Result<Spec, ConfigErrors> {
    let root = NodePath::root();
    let mut errs: Vec<ConfigError> = Vec::new();
    let Some(map) = doc.value.as_mapping() else {
        return Err(doc.error(&root, "expected a mapping with `vehicle`, `free` and `measurements`").into());
    };
    for k in map.keys() {
        let key = k.as_str().unwrap_or_default();
        if !TOP_KEYS.contains(&key) {
            errs.push(doc.key_error(&root.key(key), format!("unknown key; expected one of {}", TOP_KEYS.join(", "))));
        }
    }
    let get = |key: &str| map.get(key).filter(|v| !v.is_null());
    let number = |key: &str, errs: &mut Vec<ConfigError>| -> Option<f64> {
        get(key).and_then(|v| doc.deserialize::<f64>(v, &root.key(key)).map_err(|e| errs.push(e)).ok())
    };

    let vehicle = match get("vehicle") {
        None => {
            errs.push(doc.error(&root, "missing `vehicle:` ({preset: NAME} or {path: FILE})"));
            None
        }
        Some(v) => load_vehicle(doc, v, &root.key("vehicle"), &mut errs),
    };

    let mut free = Vec::new();
    match get("free").map(|v| (v, v.as_sequence())) {
        None => errs.push(doc.error(&root, format!("missing `free:`, a list of: {}", param_keys()))),
        Some((_, None)) => errs.push(doc.error(&root.key("free"), format!("expected a list of: {}", param_keys()))),
        Some((_, Some(seq))) => {
            for (i, v) in seq.iter().enumerate() {
                let at = root.key("free").index(i);
                match doc.deserialize::<Param>(v, &at) {
                    Ok(p) if free.contains(&p) => errs.push(doc.error(&at, format!("`{}` is listed twice", p.key()))),
                    Ok(p) => free.push(p),
                    Err(e) => errs.push(e),
                }
            }
            if seq.is_empty() {
                errs.push(doc.error(&root.key("free"), format!("the list is empty; free at least one of: {}", param_keys())));
            }
        }
    }

    let prior_weight = number("prior_weight", &mut errs).unwrap_or(DEFAULT_PRIOR_WEIGHT);
    if !(prior_weight.is_finite() && prior_weight >= 0.0) {
        errs.push(doc.error(&root.key("prior_weight"), format!("expected a finite number ≥ 0, found {prior_weight}")));
    }
    let mut energy = EnergyParams::default();
    if let Some(s) = number("soc_start", &mut errs) {
        energy.soc_start = s;
    }
    // Its paths are the spec's keys (`soc_start`; soc_min and soc_max keep their defaults).
    errs.extend(energy.check().into_iter().map(|(p, msg)| doc.error(&p, msg)));
    let charge_efficiency = number("charge_efficiency", &mut errs);
    if let Some(c) = charge_efficiency.filter(|c| !(c.is_finite() && *c > 0.0 && *c <= 1.0)) {
        errs.push(doc.error(&root.key("charge_efficiency"), format!("an efficiency must be in (0, 1], found {c}")));
    }

    let dir = doc.file.parent().unwrap_or(Path::new(".")).to_path_buf();
    let mut lists = [Vec::new(), Vec::new()];
    for (li, key) in ["measurements", "check"].into_iter().enumerate() {
        let fitted = li == 0;
        let seq = match get(key).map(|v| v.as_sequence()) {
            None if fitted => {
                errs.push(doc.error(&root, "missing `measurements:`, a list of {cycle|trip: FILE, wh_per_km|energy_wh: N}"));
                continue;
            }
            None => continue,
            Some(None) => {
                errs.push(doc.error(&root.key(key), "expected a list of {cycle|trip: FILE, wh_per_km|energy_wh: N}"));
                continue;
            }
            Some(Some(s)) => s,
        };
        if fitted && seq.is_empty() {
            errs.push(doc.error(&root.key(key), "the list is empty; a fit needs at least one measurement"));
        }
        for (i, v) in seq.iter().enumerate() {
            let at = root.key(key).index(i);
            let conv = Conversions { charge_efficiency, capacity_wh: vehicle.as_ref().map(|(_, v)| v.battery_capacity_wh) };
            if let Some(m) = measurement(doc, v, &at, &dir, fitted, conv, &mut errs) {
                lists[li].push(m);
            }
        }
    }
    let [measurements, check] = lists;

    let name = match get("name") {
        Some(v) => doc.deserialize::<String>(v, &root.key("name")).map_err(|e| errs.push(e)).ok(),
        None => None,
    };
    let (true, Some((vehicle_origin, vehicle))) = (errs.is_empty(), vehicle) else {
        errs.sort_by_key(|e| (e.location.file.clone(), e.location.line, e.location.column));
        return Err(ConfigErrors(errs));
    };
    let name = name.unwrap_or_else(|| format!("{} (calibrated)", vehicle.name));
    Ok(Spec { file: doc.file.clone(), vehicle_origin, vehicle, name, free, prior_weight, energy, measurements, check })
}

fn param_keys() -> String {
    Param::ALL.iter().map(|p| p.key()).collect::<Vec<_>>().join(", ")
}

/// The base vehicle, from a preset or a file (errors in the file point into it).
fn load_vehicle(doc: &YamlDoc, v: &Value, at: &NodePath, errs: &mut Vec<ConfigError>) -> Option<(String, Vehicle)> {
    let raw: RawVehicle = doc.deserialize(v, at).map_err(|e| errs.push(e)).ok()?;
    let (vdoc, origin) = match (raw.preset, raw.path) {
        (Some(p), None) => {
            let Some(text) = vehicle::preset_text(&p) else {
                let names: Vec<&str> = vehicle::PRESETS.iter().map(|(n, _)| *n).collect();
                errs.push(doc.error(&at.key("preset"), format!("unknown vehicle preset `{p}`; presets are: {}", names.join(", "))));
                return None;
            };
            let origin = format!("preset:{p}");
            (YamlDoc::parse(Path::new(&origin), text), origin)
        }
        (None, Some(p)) => {
            let f = tidy(&doc.file.parent().unwrap_or(Path::new(".")).join(&p));
            if !f.is_file() {
                errs.push(doc.error(&at.key("path"), format!("no such vehicle file: {}", f.display())));
                return None;
            }
            (YamlDoc::load(&f), f.display().to_string())
        }
        _ => {
            errs.push(doc.error(at, "a vehicle needs exactly one of `preset:` or `path:`"));
            return None;
        }
    };
    let vdoc = vdoc.map_err(|e| errs.push(e)).ok()?;
    let veh: Vehicle = crate::yaml::deserialize_at(&vdoc, vdoc.value.clone(), &NodePath::root()).map_err(|e| errs.push(e)).ok()?;
    let problems = veh.check();
    let ok = problems.is_empty();
    errs.extend(problems.into_iter().map(|(p, m)| vdoc.error(&p, m)));
    ok.then_some((origin, veh))
}

/// One entry of `measurements:` (fitted: a target is required) or `check:`.
fn measurement(
    doc: &YamlDoc,
    v: &Value,
    at: &NodePath,
    dir: &Path,
    fitted: bool,
    conv: Conversions,
    errs: &mut Vec<ConfigError>,
) -> Option<Measurement> {
    let raw: RawMeasurement = doc.deserialize(v, at).map_err(|e| errs.push(e)).ok()?;
    let n0 = errs.len();
    let (kind, path) = match (raw.cycle, raw.trip) {
        (Some(p), None) => ("cycle", p),
        (None, Some(p)) => ("trip", p),
        _ => {
            errs.push(doc.error(at, "give exactly one of `cycle:` (a drive-cycle file) or `trip:` (a logged trip file)"));
            return None;
        }
    };
    let given: Vec<(Unit, &str, f64)> =
        [(Unit::WhPerKm, "wh_per_km", raw.wh_per_km), (Unit::Wh, "energy_wh", raw.energy_wh), (Unit::Wh, "soc_used", raw.soc_used)]
            .into_iter()
            .filter_map(|(u, k, x)| x.map(|x| (u, k, x)))
            .collect();
    let target = match given.as_slice() {
        [one] => Some(*one),
        [] if !fitted => None,
        [] => {
            errs.push(doc.error(at, "a fitted measurement needs its target: `wh_per_km:`, `energy_wh:` or `soc_used:`"));
            None
        }
        [_, (_, second, _), ..] => {
            errs.push(doc.error(&at.key(second), "give one target, `wh_per_km:`, `energy_wh:` or `soc_used:`, not two"));
            None
        }
    };
    let target = target.and_then(|(unit, key, given)| {
        if !(given.is_finite() && given > 0.0) {
            errs.push(doc.error(&at.key(key), format!("expected a finite number > 0, found {given}")));
            return None;
        }
        if key == "soc_used" {
            if given > 1.0 {
                errs.push(doc.error(&at.key(key), format!("expected the share of the battery used, in (0, 1], found {given}")));
                return None;
            }
            if raw.basis == Basis::Wall {
                errs.push(doc.error(&at.key("basis"), "a `soc_used:` target is measured in the battery: `basis: wall` does not apply"));
                return None;
            }
            let cap = conv.capacity_wh?;
            return Some(Target { unit, value: given * cap, given, basis: Basis::Battery, from_soc: Some((given, cap)) });
        }
        let value = match (raw.basis, conv.charge_efficiency) {
            (Basis::Battery, _) => given,
            (Basis::Wall, Some(c)) => given * c,
            (Basis::Wall, None) => {
                errs.push(doc.error(&at.key("basis"), "a `wall` target needs the spec's `charge_efficiency:` (wall → battery)"));
                return None;
            }
        };
        Some(Target { unit, value, given, basis: raw.basis, from_soc: None })
    });
    let weight = raw.weight.unwrap_or(1.0);
    if !(weight.is_finite() && weight > 0.0) {
        errs.push(doc.error(&at.key("weight"), format!("expected a finite number > 0, found {weight}")));
    }
    let file = tidy(&dir.join(&path));
    let trace = match read_trace(&file) {
        Ok(t) if t.distance_km() > 0.0 => Some(t),
        Ok(_) => {
            errs.push(doc.error(&at.key(kind), format!("{}: the trace covers no distance", file.display())));
            None
        }
        Err(e) => {
            errs.push(doc.error(&at.key(kind), e));
            None
        }
    };
    if errs.len() > n0 {
        return None;
    }
    let label = raw.name.unwrap_or_else(|| path.file_stem().and_then(|s| s.to_str()).unwrap_or("trace").to_string());
    Some(Measurement { label, kind, path: file, target, source: raw.source, weight, trace: trace? })
}

/// `a/b/../c` → `a/c` (lexically, for the paths the report and `sources` name).
fn tidy(p: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir if matches!(out.components().next_back(), Some(Component::Normal(_))) => {
                out.pop();
            }
            c => out.push(c),
        }
    }
    out
}

/// A cycle or trip file through the drive-cycle source's reader (CSV or
/// Parquet: time_s, speed_mps, optional grade; every value checked), then
/// the kinematics stage's interval scheme.
fn read_trace(file: &Path) -> Result<Trace, String> {
    let df = drive_cycle::read(file).map_err(|e| e.to_string())?;
    let col = |df: &DataFrame, name: &str| -> Result<Vec<f64>, String> {
        let c = df.column(name).map_err(|e| format!("{}: {e}", file.display()))?;
        let ca = c.f64().map_err(|e| format!("{}: {e}", file.display()))?;
        Ok(ca.into_no_null_iter().collect())
    };
    let (time_s, speed, grade) = (col(&df, "time_s")?, col(&df, "speed_mps")?, col(&df, "grade")?);
    let k = intervals(&time_s, &speed).map_err(|e| format!("{}: {e}", file.display()))?;
    Ok(Trace { time_s, grade, k })
}

// ─────────────────────────────────── fit ───────────────────────────────────
