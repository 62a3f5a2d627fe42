//! `bev-batch calibrate`: fit a vehicle's free parameters to measured energy.
//!
//! A calibration spec (YAML) names a base vehicle, which of its parameters are
//! free, and measurements: drive cycles or logged trips, each with the energy
//! (or Wh/km) measured on it. The fit runs the engine's own VT-CPEM stage
//! ([`simulate`]) on each trace, so the fitted vehicle reproduces its targets
//! in `bev-batch run`, not in a look-alike model.
//!
//! **Objective.** With θ the free parameters, θ₀ their starting (base
//! vehicle) values, E_i(θ) the model's value of measurement i (in the unit of
//! its target T_i) and w_i its weight:
//!
//! ```text
//! S(θ) = Σ_i (w_i·(E_i(θ) − T_i)/T_i)²  +  prior_weight² · Σ_j ((θ_j − θ₀_j)/s_j)²
//! ```
//!
//! Both terms are relative, so parameters of different units and targets of
//! different sizes weigh alike. The second is a ridge pull toward the base
//! vehicle, with s_j = |θ₀_j| (for `aux_power_w` at least 100 W, so a base of
//! 0 W has a scale). It keeps an underdetermined fit (more free parameters
//! than the measurements pin down) at the nearest sane vehicle instead of
//! anywhere along a valley: with `prior_weight: 0.1`, moving a parameter by
//! 10 % costs as much as missing a target by 1 %. `prior_weight: 0` is the
//! plain least-squares fit (for well-determined problems and synthetic tests).
//!
//! **Solver.** Levenberg–Marquardt ([`levenberg_marquardt`]) on a
//! central-difference Jacobian; each step solves the damped problem
//! `[J; √λ·D] δ = [−r; 0]` by nalgebra's SVD (D: Marquardt's column scaling),
//! which stays defined when J is rank deficient. **Bounds** hold by fitting in
//! a transformed space: efficiencies as logit(η) ∈ ℝ (so η ∈ (0, 1)), the
//! positive parameters (α, P_aux, C_D·A, C_r) as ln θ. A parameter that the
//! data push to its bound approaches it; the report says so.
//!
//! The output is a vehicle file with the keys of `data/vehicles/*.yaml` (the
//! base vehicle, serialized, with the fitted values), loadable with `path:` in
//! a pipeline's `vehicles:`; its `sources` say what it was fitted to, and its
//! header comment holds the fit summary.

use std::fmt::Write as _;
use std::path::{Component, Path, PathBuf};

use nalgebra::{DMatrix, DVector};
use polars::prelude::DataFrame;
use serde::Deserialize;
use serde_norway::Value;

use crate::files::{write_atomic, FileError};
use crate::sources::drive_cycle;
use crate::stages::energy::{simulate, EnergyInput, EnergyParams};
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

    fn is_efficiency(self) -> bool {
        matches!(self, Param::EtaBattery | Param::EtaMotor | Param::EtaDriveline)
    }

    /// Physical value → the unconstrained fit variable (logit or ln). A start
    /// on the bound (η = 1, P_aux = 0) is moved just inside it.
    fn fit_var(self, x: f64) -> f64 {
        if self.is_efficiency() {
            let x = x.clamp(1e-9, 1.0 - 1e-9);
            (x / (1.0 - x)).ln()
        } else {
            x.max(if self == Param::AuxPowerW { 1.0 } else { 1e-12 }).ln()
        }
    }

    /// The fit variable → physical value, inside the bounds for every finite u.
    fn physical(self, u: f64) -> f64 {
        if self.is_efficiency() {
            1.0 / (1.0 + (-u).exp())
        } else {
            u.exp()
        }
    }

    /// s_j of the prior term (see the module doc): an efficiency's room is
    /// its loss 1 − η₀ (0.90 → 0.95 halves the loss: a large change, not 5.6 %).
    fn prior_scale(self, x0: f64) -> f64 {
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
    trace: Trace,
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
struct Trace {
    time_s: Vec<f64>,
    grade: Vec<f64>,
    k: Intervals,
}

impl Trace {
    fn distance_km(&self) -> f64 {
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
            if let Some(m) = measurement(doc, v, &at, &dir, fitted, charge_efficiency, &mut errs) {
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
    charge_efficiency: Option<f64>,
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
    let target = match (raw.wh_per_km, raw.energy_wh) {
        (Some(x), None) => Some((Unit::WhPerKm, "wh_per_km", x)),
        (None, Some(x)) => Some((Unit::Wh, "energy_wh", x)),
        (None, None) if !fitted => None,
        (None, None) => {
            errs.push(doc.error(at, "a fitted measurement needs its target: `wh_per_km:` or `energy_wh:`"));
            None
        }
        (Some(_), Some(_)) => {
            errs.push(doc.error(&at.key("energy_wh"), "give one target, `wh_per_km:` or `energy_wh:`, not both"));
            None
        }
    };
    let target = target.and_then(|(unit, key, given)| {
        if !(given.is_finite() && given > 0.0) {
            errs.push(doc.error(&at.key(key), format!("expected a finite number > 0, found {given}")));
            return None;
        }
        let value = match (raw.basis, charge_efficiency) {
            (Basis::Battery, _) => given,
            (Basis::Wall, Some(c)) => given * c,
            (Basis::Wall, None) => {
                errs.push(doc.error(&at.key("basis"), "a `wall` target needs the spec's `charge_efficiency:` (wall → battery)"));
                return None;
            }
        };
        Some(Target { unit, value, given, basis: raw.basis })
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

/// Stopping options of [`levenberg_marquardt`].
#[derive(Clone, Debug)]
pub struct LmOptions {
    pub max_iterations: usize,
    /// Stop when ‖δ‖ ≤ xtol·(xtol + ‖u‖).
    pub xtol: f64,
    /// Stop when an accepted step lowers the cost by ≤ ftol·cost.
    pub ftol: f64,
    /// Stop when ‖Jᵀr‖∞ ≤ gtol.
    pub gtol: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        LmOptions { max_iterations: 200, xtol: 1e-12, ftol: 1e-15, gtol: 1e-15 }
    }
}

/// Why the solver stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stop {
    ZeroResidual,
    SmallStep,
    SmallDecrease,
    SmallGradient,
    /// Even a heavily damped step does not lower the cost: a minimum to the
    /// precision of the finite-difference Jacobian.
    NoDescent,
    MaxIterations,
}

impl Stop {
    pub fn converged(self) -> bool {
        self != Stop::MaxIterations
    }
    pub fn describe(self) -> &'static str {
        match self {
            Stop::ZeroResidual => "converged (zero residual)",
            Stop::SmallStep => "converged (step below tolerance)",
            Stop::SmallDecrease => "converged (cost decrease below tolerance)",
            Stop::SmallGradient => "converged (gradient below tolerance)",
            Stop::NoDescent => "converged (no step lowers the cost further)",
            Stop::MaxIterations => "NOT converged (iteration limit)",
        }
    }
}

/// The result of [`levenberg_marquardt`].
#[derive(Clone, Debug)]
pub struct LmFit {
    pub u: DVector<f64>,
    pub residuals: DVector<f64>,
    pub iterations: usize,
    pub stop: Stop,
}

/// Minimize ½‖r(u)‖² by Levenberg–Marquardt with a central-difference
/// Jacobian. Each trial step solves the damped linear least-squares problem
/// `[J; √λ·D] δ ≈ [−r; 0]` by SVD; λ shrinks after an accepted step and
/// grows after a rejected one.
pub fn levenberg_marquardt<F>(f: F, u0: DVector<f64>, o: &LmOptions) -> Result<LmFit, String>
where
    F: Fn(&DVector<f64>) -> Result<DVector<f64>, String>,
{
    let n = u0.len();
    let mut u = u0;
    let mut r = f(&u)?;
    let mut cost = 0.5 * r.norm_squared();
    if !cost.is_finite() {
        return Err(format!("the residuals at the start are not finite: {r}"));
    }
    let m = r.len();
    let mut lambda: f64 = 1e-3;
    for it in 1..=o.max_iterations {
        if cost <= 1e-30 {
            return Ok(LmFit { u, residuals: r, iterations: it - 1, stop: Stop::ZeroResidual });
        }
        let j = jacobian(&f, &u, m)?;
        if (j.transpose() * &r).amax() <= o.gtol {
            return Ok(LmFit { u, residuals: r, iterations: it - 1, stop: Stop::SmallGradient });
        }
        let scale: Vec<f64> = (0..n).map(|c| j.column(c).norm().max(1e-12)).collect();
        loop {
            let mut a = DMatrix::zeros(m + n, n);
            a.view_mut((0, 0), (m, n)).copy_from(&j);
            for c in 0..n {
                a[(m + c, c)] = lambda.sqrt() * scale[c];
            }
            let mut b = DVector::zeros(m + n);
            b.rows_mut(0, m).copy_from(&(-&r));
            let delta = a.svd(true, true).solve(&b, 1e-15).map_err(|e| format!("SVD solve: {e}"))?;
            let u_new = &u + &delta;
            let r_new = f(&u_new)?;
            let cost_new = 0.5 * r_new.norm_squared();
            if cost_new.is_finite() && cost_new < cost {
                let small_step = delta.norm() <= o.xtol * (o.xtol + u.norm());
                let small_decrease = cost - cost_new <= o.ftol * cost;
                (u, r, cost) = (u_new, r_new, cost_new);
                lambda = (lambda / 3.0).max(1e-12);
                if small_step {
                    return Ok(LmFit { u, residuals: r, iterations: it, stop: Stop::SmallStep });
                }
                if small_decrease {
                    return Ok(LmFit { u, residuals: r, iterations: it, stop: Stop::SmallDecrease });
                }
                break;
            }
            lambda *= 4.0;
            if lambda > 1e16 {
                return Ok(LmFit { u, residuals: r, iterations: it, stop: Stop::NoDescent });
            }
        }
    }
    Ok(LmFit { u, residuals: r, iterations: o.max_iterations, stop: Stop::MaxIterations })
}

/// ∂r/∂u by central differences (step 1e-6·max(1, |u_j|)).
fn jacobian<F>(f: &F, u: &DVector<f64>, m: usize) -> Result<DMatrix<f64>, String>
where
    F: Fn(&DVector<f64>) -> Result<DVector<f64>, String>,
{
    let mut j = DMatrix::zeros(m, u.len());
    for c in 0..u.len() {
        let h = 1e-6 * u[c].abs().max(1.0);
        let (mut up, mut dn) = (u.clone(), u.clone());
        up[c] += h;
        dn[c] -= h;
        j.set_column(c, &((f(&up)? - f(&dn)?) / (2.0 * h)));
    }
    Ok(j)
}

/// One parameter before and after.
#[derive(Clone, Debug)]
pub struct ParamResult {
    pub param: Param,
    pub before: f64,
    pub after: f64,
}

/// One trace before and after (Wh/km, battery side).
#[derive(Clone, Debug)]
pub struct Row {
    pub label: String,
    pub fitted: bool,
    pub distance_km: f64,
    /// The battery-side target in Wh/km (an `energy_wh` target ÷ the trace's km).
    pub target_wh_per_km: Option<f64>,
    pub before_wh_per_km: f64,
    pub after_wh_per_km: f64,
    pub after_energy_wh: f64,
}

/// A finished calibration.
#[derive(Clone, Debug)]
pub struct Calibration {
    pub base: Vehicle,
    pub fitted: Vehicle,
    pub params: Vec<ParamResult>,
    /// The fitted measurements, then the held-out ones.
    pub rows: Vec<Row>,
    pub iterations: usize,
    pub stop: Stop,
    /// RMS of the relative misfit (model − target)/target of the fitted measurements.
    pub rms_before: f64,
    pub rms_after: f64,
}

/// (Wh/km, Wh) of a vehicle on a trace, evaluated as the energy stage does on
/// a route without its own temperature (a vehicle file's
/// `ambient_temperature_c` adds its cabin climate to the auxiliaries).
fn evaluate(v: &Vehicle, energy: &EnergyParams, t: &Trace) -> Result<(f64, f64), String> {
    let v = &v.at_ambient(None);
    let input = EnergyInput {
        time_s: &t.time_s,
        dt_s: &t.k.dt_s,
        speed_mean_mps: &t.k.speed_mean_mps,
        accel_mps2: &t.k.accel_mps2,
        distance_m: &t.k.distance_m,
        grade: &t.grade,
    };
    let (_, s) = simulate(v, energy, &input)?;
    Ok((s.energy_wh / s.distance_km, s.energy_wh))
}

/// The model's value of a measurement in its target's unit.
fn model_value(v: &Vehicle, spec: &Spec, m: &Measurement, unit: Unit) -> Result<f64, String> {
    let (whkm, wh) = evaluate(v, &spec.energy, &m.trace).map_err(|e| format!("{}: {e}", m.path.display()))?;
    Ok(if unit == Unit::WhPerKm { whkm } else { wh })
}

/// The vehicle with the free parameters set from physical values `x`.
fn with_params(base: &Vehicle, free: &[Param], x: &[f64]) -> Vehicle {
    let mut v = base.clone();
    for (p, &xi) in free.iter().zip(x) {
        p.set(&mut v, xi);
    }
    v
}

/// Relative measurement residuals of a vehicle (the first terms of S).
fn misfits(v: &Vehicle, spec: &Spec) -> Result<Vec<f64>, String> {
    let mut out = Vec::new();
    for m in &spec.measurements {
        let t = m.target.as_ref().ok_or_else(|| format!("{}: a fitted measurement without a target", m.label))?;
        out.push(m.weight * (model_value(v, spec, m, t.unit)? - t.value) / t.value);
    }
    Ok(out)
}

fn rms(x: &[f64]) -> f64 {
    (x.iter().map(|r| r * r).sum::<f64>() / x.len().max(1) as f64).sqrt()
}

/// Rounded to 6 significant digits, so the written file reads well; the
/// reported "after" values are computed from the rounded vehicle.
fn round6(x: f64) -> f64 {
    format!("{x:.5e}").parse().unwrap_or(x)
}

/// Fit the spec's free parameters (see the module doc for the objective).
pub fn calibrate(spec: &Spec) -> Result<Calibration, String> {
    let base = &spec.vehicle;
    let x0: Vec<f64> = spec.free.iter().map(|p| p.get(base)).collect();
    let u0 = DVector::from_iterator(x0.len(), spec.free.iter().zip(&x0).map(|(p, &x)| p.fit_var(x)));
    let residuals = |u: &DVector<f64>| -> Result<DVector<f64>, String> {
        let x: Vec<f64> = spec.free.iter().zip(u.iter()).map(|(p, &ui)| p.physical(ui)).collect();
        let mut r = misfits(&with_params(base, &spec.free, &x), spec)?;
        for ((p, &xi), &x0i) in spec.free.iter().zip(&x).zip(&x0) {
            r.push(spec.prior_weight * (xi - x0i) / p.prior_scale(x0i));
        }
        Ok(DVector::from_vec(r))
    };
    let fit = levenberg_marquardt(residuals, u0, &LmOptions::default())?;
    let x: Vec<f64> = spec.free.iter().zip(fit.u.iter()).map(|(p, &ui)| round6(p.physical(ui))).collect();
    let mut fitted = with_params(base, &spec.free, &x);
    fitted.name = spec.name.clone();
    if spec.free.contains(&Param::DragAreaM2) {
        fitted.drag_coefficient = round6(fitted.drag_coefficient);
    }
    if let Some((p, msg)) = fitted.check().into_iter().next() {
        return Err(format!("the fit left the vehicle out of range: {p}: {msg}"));
    }
    let params = spec.free.iter().zip(&x0).map(|(&param, &before)| ParamResult { param, before, after: param.get(&fitted) }).collect();
    let mut rows = Vec::new();
    for (fitted_row, list) in [(true, &spec.measurements), (false, &spec.check)] {
        for m in list {
            let km = m.trace.distance_km();
            let (before, _) = evaluate(base, &spec.energy, &m.trace)?;
            let (after, after_wh) = evaluate(&fitted, &spec.energy, &m.trace)?;
            let target = m.target.as_ref().map(|t| if t.unit == Unit::Wh { t.value / km } else { t.value });
            rows.push(Row {
                label: m.label.clone(),
                fitted: fitted_row,
                distance_km: km,
                target_wh_per_km: target,
                before_wh_per_km: before,
                after_wh_per_km: after,
                after_energy_wh: after_wh,
            });
        }
    }
    let unweighted = |v: &Vehicle| -> Result<Vec<f64>, String> {
        let w: Vec<f64> = spec.measurements.iter().map(|m| m.weight).collect();
        Ok(misfits(v, spec)?.iter().zip(&w).map(|(r, w)| r / w).collect())
    };
    let rms_before = rms(&unweighted(base)?);
    let rms_after = rms(&unweighted(&fitted)?);
    let mut fitted_sources = fitted.sources.clone();
    fitted_sources.extend(source_lines(spec, &rows));
    fitted.sources = fitted_sources;
    Ok(Calibration { base: base.clone(), fitted, params, rows, iterations: fit.iterations, stop: fit.stop, rms_before, rms_after })
}

/// The `sources` entries recording what the vehicle was fitted to.
fn source_lines(spec: &Spec, rows: &[Row]) -> Vec<String> {
    let free: Vec<&str> = spec.free.iter().map(|p| p.key()).collect();
    let mut out = vec![format!(
        "Calibrated from {} by `bev-batch calibrate {}` (free: {}; prior_weight {})",
        spec.vehicle_origin,
        spec.file.display(),
        free.join(", "),
        spec.prior_weight
    )];
    for (m, row) in spec.measurements.iter().zip(rows) {
        let Some(t) = &m.target else { continue };
        let (unit, after) = match t.unit {
            Unit::WhPerKm => ("Wh/km", row.after_wh_per_km),
            Unit::Wh => ("Wh", row.after_energy_wh),
        };
        let given = match t.basis {
            Basis::Battery => String::new(),
            Basis::Wall => format!(" (= {} {unit} at the wall × charge_efficiency {:.3})", t.given, t.value / t.given),
        };
        let source = m.source.as_ref().map(|s| format!(" — {s}")).unwrap_or_default();
        out.push(format!(
            "fit target {} ({}): {:.2} {unit} battery side{given}; fitted {after:.2}; residual {:+.2} %{source}",
            m.label,
            m.path.display(),
            t.value,
            100.0 * (after - t.value) / t.value
        ));
    }
    out
}

// ────────────────────────────────── output ─────────────────────────────────

fn fmt_param(x: f64) -> String {
    format!("{}", round6(x))
}

/// The unit, and "(at its bound)" when the data pushed the parameter there
/// (η → 1, or a positive one → 0).
fn unit_note(p: &ParamResult) -> String {
    let at = if p.param.is_efficiency() { p.after > 1.0 - 1e-5 } else { p.after < 1e-6 * p.before.abs().max(1e-12) };
    let note = if at { " (at its bound)" } else { "" };
    format!("{}{note}", p.param.unit()).trim().to_string()
}

/// The terminal table: each trace's target / before / after Wh/km, then the parameters.
pub fn table(c: &Calibration) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "{:<16} {:>8} {:>9} {:>9} {:>9} {:>9}", "measurement", "km", "target", "before", "after", "residual");
    for r in &c.rows {
        let label = if r.fitted { r.label.clone() } else { format!("{} (held out)", r.label) };
        let (target, resid) = match r.target_wh_per_km {
            Some(t) => (format!("{t:.1}"), format!("{:+.2} %", 100.0 * (r.after_wh_per_km - t) / t)),
            None => ("-".into(), "-".into()),
        };
        let _ =
            writeln!(s, "{label:<16} {:>8.2} {target:>9} {:>9.1} {:>9.1} {resid:>9}", r.distance_km, r.before_wh_per_km, r.after_wh_per_km);
    }
    let _ = writeln!(s, "(Wh/km, battery side)\n\n{:<18} {:>12} {:>12}", "parameter", "before", "after");
    for p in &c.params {
        let line = format!("{:<18} {:>12} {:>12} {}", p.param.key(), fmt_param(p.before), fmt_param(p.after), unit_note(p));
        let _ = writeln!(s, "{}", line.trim_end());
    }
    let _ = writeln!(
        s,
        "\n{} after {} iterations; residual RMS {:.2} % → {:.2} %",
        c.stop.describe(),
        c.iterations,
        100.0 * c.rms_before,
        100.0 * c.rms_after
    );
    s
}

/// The fitted vehicle as a vehicle file: a header comment with the fit
/// summary, then the base vehicle's keys with the fitted values.
pub fn vehicle_yaml(spec: &Spec, c: &Calibration) -> Result<String, String> {
    let mut s = String::new();
    let _ = writeln!(s, "# {}: written by `bev-batch calibrate {}`.", c.fitted.name, spec.file.display());
    let _ = writeln!(s, "# Base: {}. Least squares (Levenberg–Marquardt) over the VT-CPEM energy stage;", spec.vehicle_origin);
    let _ = writeln!(s, "# {} after {} iterations; prior_weight {}.", c.stop.describe(), c.iterations, spec.prior_weight);
    let _ = writeln!(s, "# Parameters, before → after:");
    for p in &c.params {
        let line = format!("#   {:<18} {} → {} {}", p.param.key(), fmt_param(p.before), fmt_param(p.after), unit_note(p));
        let _ = writeln!(s, "{}", line.trim_end());
    }
    let _ = writeln!(s, "# Wh/km (battery side): target / before / after:");
    for r in &c.rows {
        let t = r.target_wh_per_km.map(|t| format!("{t:.1}")).unwrap_or_else(|| "-".into());
        let held = if r.fitted { "" } else { " (held out)" };
        let _ = writeln!(s, "#   {:<12} {t} / {:.1} / {:.1}{held}", r.label, r.before_wh_per_km, r.after_wh_per_km);
    }
    let _ = writeln!(s, "# Residual RMS (relative): {:.2} % → {:.2} %.", 100.0 * c.rms_before, 100.0 * c.rms_after);
    s.push_str(&serde_norway::to_string(&c.fitted).map_err(|e| e.to_string())?);
    Ok(s)
}

/// What can go wrong in [`run`].
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error("{0}")]
    Spec(ConfigErrors),
    #[error("{0}")]
    Fit(String),
    #[error(transparent)]
    Write(#[from] FileError),
}

/// `bev-batch calibrate SPEC --out FILE`: load, fit, write (atomically).
pub fn run(spec_file: &Path, out: &Path) -> Result<(Spec, Calibration), CalibrateError> {
    let spec = load_spec(spec_file).map_err(CalibrateError::Spec)?;
    let c = calibrate(&spec).map_err(CalibrateError::Fit)?;
    let text = vehicle_yaml(&spec, &c).map_err(CalibrateError::Fit)?;
    write_atomic(out, |f| std::io::Write::write_all(f, text.as_bytes()).map_err(|source| FileError { path: out.to_path_buf(), source }))?;
    Ok((spec, c))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts() -> LmOptions {
        LmOptions::default()
    }

    #[test]
    fn linear_least_squares_matches_the_normal_equations() {
        // Fit y = a + b·t + c·t² to noisy points; the answer is (AᵀA)⁻¹Aᵀy.
        let t: Vec<f64> = (0..9).map(|i| i as f64 * 0.5).collect();
        let noise = [0.03, -0.02, 0.05, -0.04, 0.01, 0.02, -0.05, 0.04, -0.01];
        let y: Vec<f64> = t.iter().zip(noise).map(|(t, e)| 1.5 - 0.7 * t + 0.2 * t * t + e).collect();
        let a = DMatrix::from_fn(9, 3, |i, j| t[i].powi(j as i32));
        let yv = DVector::from_vec(y.clone());
        let exact = (a.transpose() * &a).cholesky().unwrap().solve(&(a.transpose() * &yv));
        let fit = levenberg_marquardt(|u: &DVector<f64>| Ok(&a * u - &yv), DVector::zeros(3), &opts()).unwrap();
        assert!(fit.stop.converged(), "{:?}", fit.stop);
        assert!((&fit.u - &exact).amax() < 1e-8, "{} vs {exact}", fit.u);
        // Not the noise-free coefficients: the residual is the data's, not zero.
        assert!(fit.residuals.norm() > 0.01);
    }

    #[test]
    fn rosenbrock_reaches_its_minimum() {
        let f = |u: &DVector<f64>| Ok(DVector::from_vec(vec![10.0 * (u[1] - u[0] * u[0]), 1.0 - u[0]]));
        let fit = levenberg_marquardt(f, DVector::from_vec(vec![-1.2, 1.0]), &opts()).unwrap();
        assert!((fit.u[0] - 1.0).abs() < 1e-9 && (fit.u[1] - 1.0).abs() < 1e-9, "{}", fit.u);
        assert!(fit.iterations < 100);
    }

    #[test]
    fn underdetermined_problem_is_solved_by_the_damped_svd() {
        // One equation, two unknowns: the solver must not fail on a rank-deficient J.
        let fit =
            levenberg_marquardt(|u: &DVector<f64>| Ok(DVector::from_vec(vec![u[0] + u[1] - 2.0])), DVector::zeros(2), &opts()).unwrap();
        assert!((fit.u[0] + fit.u[1] - 2.0).abs() < 1e-9, "{}", fit.u);
    }

    #[test]
    fn transforms_keep_every_value_in_bounds() {
        for p in Param::ALL {
            for u in [-50.0, -3.0, 0.0, 3.0, 50.0] {
                let x = p.physical(u);
                assert!(x.is_finite() && x >= 0.0, "{p:?} {u} → {x}");
                if p.is_efficiency() {
                    assert!(x <= 1.0, "{p:?} {u} → {x}");
                }
            }
            let x = if p.is_efficiency() { 0.9 } else { 3.7 };
            assert!((p.physical(p.fit_var(x)) - x).abs() < 1e-12, "{p:?}");
        }
    }

    #[test]
    fn every_param_reads_what_it_writes() {
        let base: Vehicle = serde_norway::from_str(vehicle::preset_text("nissan_leaf_2016").unwrap()).unwrap();
        for p in Param::ALL {
            let mut v = base.clone();
            p.set(&mut v, 0.5);
            assert!((p.get(&v) - 0.5).abs() < 1e-12, "{p:?}");
            assert_ne!(v, base, "{p:?} changed nothing");
        }
    }

    #[test]
    fn spec_errors_are_all_reported_with_their_keys() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/calibration/test_spec.yaml");
        let text = "vehicle: {preset: nissan_leaf_2016}\nfree: [aux_power_w, mass_kg]\nprior_weight: -1\nsurprise: 1\nmeasurements:\n  - {cycle: ../cycles/udds.csv, wh_per_km: -5}\n  - {cycle: ../cycles/none.csv, energy_wh: 10}\n  - {trip: ../cycles/hwfet.csv, wh_per_km: 150, colour: red}\n";
        let doc = YamlDoc::parse(&file, text).unwrap();
        let errs = parse_spec(&doc).unwrap_err().0;
        let msgs: Vec<String> = errs.iter().map(|e| e.to_string()).collect();
        let has = |frag: &str| msgs.iter().any(|m| m.contains(frag));
        assert!(has("test_spec.yaml:2:") && has("free[1]: unknown variant `mass_kg`"), "{msgs:#?}");
        assert!(has("test_spec.yaml:3:") && has("prior_weight: expected a finite number ≥ 0"), "{msgs:#?}");
        assert!(has("test_spec.yaml:4:") && has("surprise: unknown key"), "{msgs:#?}");
        assert!(has("test_spec.yaml:6:") && has("measurements[0].wh_per_km: expected a finite number > 0, found -5"), "{msgs:#?}");
        assert!(has("test_spec.yaml:7:") && has("measurements[1].cycle:") && has("none.csv"), "{msgs:#?}");
        assert!(has("test_spec.yaml:8:") && has("measurements[2].colour: unknown field"), "{msgs:#?}");
        assert_eq!(errs.len(), 6, "{msgs:#?}");
    }
}
