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
use std::path::Path;

use nalgebra::DVector;

use crate::files::{write_atomic, FileError};
use crate::stages::energy::{simulate, EnergyInput, EnergyParams};
use crate::vehicle::Vehicle;
use crate::yaml::ConfigErrors;

mod lm;
mod spec;

pub use lm::{levenberg_marquardt, LmFit, LmOptions, Stop};
pub use spec::*;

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
        let given = match (t.basis, t.from_soc) {
            (_, Some((soc, cap))) => format!(" (= SOC used {soc} × {cap} Wh capacity)"),
            (Basis::Battery, None) => String::new(),
            (Basis::Wall, None) => format!(" (= {} {unit} at the wall × charge_efficiency {:.3})", t.given, t.value / t.given),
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
    use crate::vehicle;
    use crate::yaml::YamlDoc;
    use nalgebra::DMatrix;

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

    /// A logged trip's SOC drop is its energy: the share × the base vehicle's capacity.
    #[test]
    fn a_soc_target_is_the_share_of_the_capacity() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/calibration/test_spec.yaml");
        let parse = |m: &str| {
            let text = format!("vehicle: {{preset: nissan_leaf_2016}}\nfree: [aux_power_w]\nmeasurements:\n  - {m}\n");
            parse_spec(&YamlDoc::parse(&file, &text).unwrap())
        };
        let spec = parse("{trip: ../cycles/udds.csv, soc_used: 0.05}").unwrap();
        let t = spec.measurements[0].target.as_ref().unwrap();
        assert_eq!((t.unit, t.value, t.from_soc), (Unit::Wh, 0.05 * 24_000.0, Some((0.05, 24_000.0))));
        for (m, want) in [
            ("{trip: ../cycles/udds.csv, soc_used: 1.5}", "soc_used: expected the share of the battery used, in (0, 1], found 1.5"),
            ("{trip: ../cycles/udds.csv, soc_used: 0.1, basis: wall}", "basis: a `soc_used:` target is measured in the battery"),
            ("{trip: ../cycles/udds.csv, energy_wh: 900, soc_used: 0.1}", "soc_used: give one target"),
        ] {
            let msgs: Vec<String> = parse(m).unwrap_err().0.iter().map(|e| e.to_string()).collect();
            assert!(msgs.iter().any(|x| x.contains("test_spec.yaml:4:") && x.contains(want)), "{m}: {msgs:#?}");
        }
    }
}
