//! `bev-batch calibrate`: the fit recovers parameters that made synthetic
//! targets, the fitted file runs as a vehicle and reproduces what the fit
//! reports, and bad specs are refused naming the file, line and key.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use bev_batch::calibrate::{self, Param};
use bev_batch::output::read_parquet;
use bev_batch::stages::energy::{simulate_trace, EnergyParams};
use bev_batch::vehicle::{preset_text, Vehicle};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn bin(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bev-batch")).args(args).output().unwrap()
}

fn leaf() -> Vehicle {
    serde_norway::from_str(preset_text("nissan_leaf_2016").unwrap()).unwrap()
}

/// (time_s, speed_mps, grade) of a CSV with a `time_s,speed_mps[,grade]` header.
fn read_csv(path: &Path) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let text = std::fs::read_to_string(path).unwrap();
    let (mut t, mut v, mut g) = (Vec::new(), Vec::new(), Vec::new());
    for line in text.lines().skip(1) {
        let f: Vec<f64> = line.split(',').map(|x| x.trim().parse().unwrap()).collect();
        t.push(f[0]);
        v.push(f[1]);
        g.push(f.get(2).copied().unwrap_or(0.0));
    }
    (t, v, g)
}

/// (energy Wh, Wh/km) of a vehicle on a CSV trace, computed here from the engine's pieces.
fn energy_of(v: &Vehicle, path: &Path) -> (f64, f64) {
    let (t, speed, grade) = read_csv(path);
    let (_, _, s) = simulate_trace(v, &EnergyParams::default(), &t, &speed, &grade, None).unwrap();
    (s.energy_wh, s.wh_per_km.unwrap())
}

/// Two logged-trip stand-ins: a hilly drive with grade, and slow stop-and-go.
fn write_trips(dir: &Path) -> [PathBuf; 2] {
    let hilly = dir.join("hilly.csv");
    let mut text = String::from("time_s,speed_mps,grade\n");
    for i in 0..=900 {
        let t = i as f64;
        let v = (14.0 + 6.0 * (t / 60.0).sin()).max(0.0) * (1.0 - (-t / 20.0).exp()) * (1.0 - (-(900.0 - t) / 20.0).exp());
        text += &format!("{t},{v:.4},{:.4}\n", 0.05 * (t / 150.0).sin());
    }
    std::fs::write(&hilly, text).unwrap();
    let stop_go = dir.join("stop_go.csv");
    let mut text = String::from("time_s,speed_mps\n");
    for i in 0..=1200 {
        let t = i as f64 * 0.5;
        let phase = t % 60.0;
        let v = if phase < 40.0 { 9.0 * (std::f64::consts::PI * phase / 40.0).sin() } else { 0.0 };
        text += &format!("{t},{:.4}\n", v.max(0.0));
    }
    std::fs::write(&stop_go, text).unwrap();
    [hilly, stop_go]
}

#[test]
fn recovers_known_parameters_from_synthetic_targets() {
    let dir = tempfile::tempdir().unwrap();
    let mut truth = leaf();
    truth.aux_power_w = 420.0;
    truth.regen_alpha_mps2 = 0.065;
    truth.eta_battery = 0.945;
    truth.drag_coefficient = 0.61 / truth.frontal_area_m2;
    let cycles: Vec<PathBuf> = ["udds", "hwfet", "us06"].iter().map(|c| root().join(format!("data/cycles/{c}.csv"))).collect();
    let trips = write_trips(dir.path());
    let mut spec = String::from(
        "vehicle: {preset: nissan_leaf_2016}\nfree: [aux_power_w, regen_alpha_mps2, eta_battery, drag_area_m2]\nprior_weight: 0\nmeasurements:\n",
    );
    for c in &cycles {
        spec += &format!("  - {{cycle: {}, wh_per_km: {}}}\n", c.display(), energy_of(&truth, c).1);
    }
    for t in &trips {
        spec += &format!("  - {{trip: {}, energy_wh: {}}}\n", t.file_name().unwrap().to_str().unwrap(), energy_of(&truth, t).0);
    }
    let spec_file = dir.path().join("synthetic.yaml");
    std::fs::write(&spec_file, spec).unwrap();

    let (_, c) = calibrate::run(&spec_file, &dir.path().join("fitted.yaml")).unwrap();
    assert!(c.stop.converged(), "{:?}", c.stop);
    let start = leaf();
    for p in &c.params {
        let (want, got) = (p.param.get(&truth), p.after);
        assert!((p.before - want).abs() > 0.03 * want, "{:?} starts at the truth: the test would prove nothing", p.param);
        // The written values are rounded to 6 significant digits.
        assert!((got - want).abs() <= 1e-5 * want, "{:?}: fitted {got}, truth {want} (start {})", p.param, p.param.get(&start));
    }
    assert_eq!(
        c.params.iter().map(|p| p.param).collect::<Vec<_>>(),
        [Param::AuxPowerW, Param::RegenAlphaMps2, Param::EtaBattery, Param::DragAreaM2]
    );
    assert!(c.rms_before > 0.05 && c.rms_after < 1e-5, "RMS {} → {}", c.rms_before, c.rms_after);
    assert_eq!(c.rows.len(), 5);
}

#[test]
fn fitted_file_runs_as_a_vehicle_and_reproduces_the_fit() {
    let dir = tempfile::tempdir().unwrap();
    let spec = root().join("data/calibration/leaf_epa.yaml");
    let fitted = dir.path().join("leaf_calibrated.yaml");
    let out = bin(&["calibrate", spec.to_str().unwrap(), "--out", fitted.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    for frag in ["udds", "hwfet", "us06 (held out)", "aux_power_w", "rolling_cr", "eta_battery", "residual RMS"] {
        assert!(stdout.contains(frag), "table lacks `{frag}`:\n{stdout}");
    }
    let text = std::fs::read_to_string(&fitted).unwrap();
    assert!(text.starts_with("# "), "a header comment with the fit summary:\n{text}");
    let v: Vehicle = serde_norway::from_str(&text).unwrap();
    assert!(v.check().is_empty(), "{:?}", v.check());
    assert!(v.name.contains("calibrated"), "{}", v.name);
    assert!(v.sources.iter().any(|s| s.starts_with("fit target udds")) && v.sources.iter().any(|s| s.starts_with("fit target hwfet")));
    assert_ne!(v.aux_power_w, leaf().aux_power_w);

    // The same fit through the library: its "after" values are what `run` must give.
    let c = calibrate::calibrate(&calibrate::load_spec(&spec).unwrap()).unwrap();
    assert!(c.rms_after < 0.01 && c.rms_after < c.rms_before / 10.0, "RMS {} → {}", c.rms_before, c.rms_after);
    let pipeline = dir.path().join("check.yaml");
    std::fs::write(
        &pipeline,
        format!(
            "name: calibrated\noutput: {{dir: out, trajectories: false, figures: false, report: false}}\n\
             sources:\n  - {{id: epa, type: drive_cycle, path: {}/data/cycles/*.csv}}\n\
             vehicles:\n  - {{id: cal, path: leaf_calibrated.yaml}}\n\
             stages:\n  - {{id: kinematics, type: kinematics}}\n  - {{id: energy, type: energy, after: [kinematics], soc_start: 0.95}}\n",
            root().display()
        ),
    )
    .unwrap();
    let run = bin(&["run", pipeline.to_str().unwrap(), "--quiet"]);
    assert!(run.status.success(), "{}{}", String::from_utf8_lossy(&run.stdout), String::from_utf8_lossy(&run.stderr));
    let agg = read_parquet(&dir.path().join("out/aggregates.parquet")).unwrap();
    let ids = agg.column("route_id").unwrap().str().unwrap().clone();
    let whkm = agg.column("wh_per_km").unwrap().f64().unwrap().clone();
    assert_eq!(agg.height(), 3);
    for row in &c.rows {
        let i = (0..agg.height()).find(|&i| ids.get(i) == Some(row.label.as_str())).unwrap_or_else(|| panic!("no {} row", row.label));
        let got = whkm.get(i).unwrap();
        assert!((got - row.after_wh_per_km).abs() < 1e-9 * got, "{}: run {got}, fit {}", row.label, row.after_wh_per_km);
    }
}

/// Refused with exit 1, no panic, every fragment in the output.
fn refused(spec: &Path, fragments: &[&str]) {
    let out = bin(&["calibrate", spec.to_str().unwrap(), "--out", spec.with_extension("out.yaml").to_str().unwrap()]);
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(!text.contains("panicked"), "panicked:\n{text}");
    assert_eq!(out.status.code(), Some(1), "exit code; output:\n{text}");
    for f in fragments {
        assert!(text.contains(f), "`{f}` missing from:\n{text}");
    }
    assert!(!spec.with_extension("out.yaml").exists(), "a refused spec must write nothing");
}

#[test]
fn bad_specs_name_the_file_line_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let udds = root().join("data/cycles/udds.csv");
    let write = |name: &str, body: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, body).unwrap();
        p
    };
    let head = "vehicle: {preset: nissan_leaf_2016}\n";
    let good_m = format!("measurements:\n  - {{cycle: {}, wh_per_km: 120}}\n", udds.display());

    let p = write("unknown_free.yaml", &format!("{head}free: [aux_power_w, mass_kg]\n{good_m}"));
    refused(&p, &["unknown_free.yaml:2:", "free[1]: unknown variant `mass_kg`", "expected one of", "aux_power_w"]);

    let p = write(
        "missing_cycle.yaml",
        &format!("{head}free: [aux_power_w]\nmeasurements:\n  - {{cycle: nowhere/udds.csv, wh_per_km: 120}}\n"),
    );
    refused(&p, &["missing_cycle.yaml:4:", "measurements[0].cycle:", "nowhere/udds.csv", "cannot read"]);

    let p =
        write("negative.yaml", &format!("{head}free: [aux_power_w]\nmeasurements:\n  - {{cycle: {}, wh_per_km: -120}}\n", udds.display()));
    refused(&p, &["negative.yaml:4:", "measurements[0].wh_per_km: expected a finite number > 0, found -120"]);

    // Every problem at once, and errors inside a vehicle file point into that file.
    write("bad_vehicle.yaml", &preset_text("nissan_leaf_2016").unwrap().replace("eta_motor: 0.91", "eta_motor: 1.3"));
    let p = write(
        "many.yaml",
        &format!(
            "vehicle: {{path: bad_vehicle.yaml}}\nfree: [eta_motr]\nprior_weight: 0.1\nmeasurements:\n  - {{cycle: {}, energy_wh: 0, colour: red}}\n  - {{trip: gone.csv, wh_per_km: 100}}\n  - {{cycle: {}, wh_per_km: 130, basis: wall}}\n",
            udds.display(),
            udds.display()
        ),
    );
    refused(
        &p,
        &[
            "bad_vehicle.yaml:",
            "eta_motor: an efficiency must be in (0, 1], found 1.3",
            "many.yaml:2:",
            "free[0]: unknown variant `eta_motr`",
            "many.yaml:5:",
            "measurements[0].colour: unknown field",
            "many.yaml:6:",
            "measurements[1].trip:",
            "many.yaml:7:",
            "measurements[2].basis: a `wall` target needs the spec's `charge_efficiency:`",
            "many.yaml: 5 error(s)",
        ],
    );
}

/// The calibrated Leaf the demo drives is what `just calibrate` makes today:
/// re-fitting from the committed spec gives the committed file, byte for byte.
#[test]
fn the_shipped_calibrated_leaf_is_reproduced_by_its_spec() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("leaf.yaml");
    let o = Command::new(env!("CARGO_BIN_EXE_bev-batch"))
        .current_dir(root())
        .args(["calibrate", "data/calibration/leaf_epa.yaml", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let shipped = std::fs::read_to_string(root().join("data/vehicles/nissan_leaf_2016_epa.yaml")).unwrap();
    assert_eq!(std::fs::read_to_string(&out).unwrap(), shipped, "run `just calibrate` and commit data/vehicles/nissan_leaf_2016_epa.yaml");
}
