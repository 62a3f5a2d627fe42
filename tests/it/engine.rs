//! End-to-end engine behaviour: outputs, failed items, determinism, the CLI.

use std::path::{Path, PathBuf};
use std::process::Command;

use bev_batch::config::load_pipeline;
use bev_batch::output::read_parquet;
use bev_batch::pipeline::{run, RunOptions};
use polars::prelude::*;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_bev-batch"))
}

fn run_epa(out: &Path, jobs: usize) -> bev_batch::pipeline::RunReport {
    let p = load_pipeline(&root().join("pipelines/epa_cycles.yaml")).unwrap();
    run(&p, &RunOptions { out: Some(out.to_path_buf()), jobs: Some(jobs), ..Default::default() }).unwrap()
}

const AGG_COLUMNS: &[&str] = &[
    "route_id",
    "driver_id",
    "vehicle_id",
    "profile",
    "distance_km",
    "duration_s",
    "energy_wh",
    "wh_per_km",
    "regen_wh",
    "aero_wh",
    "rolling_wh",
    "grade_wh",
    "inertia_wh",
    "aux_wh",
    "soc_start",
    "soc_end",
    "soc_min",
    "soc_hit_min",
    "soc_hit_max",
    "eco_delta_wh_per_km",
    "eco_delta_pct",
    "eco_top_from_m",
    "eco_top_to_m",
    "eco_top_delta_wh",
    "status",
    "error",
    "temperature_c",
    "hvac_w",
    "driver_beyond_training_share",
    "cause_stop_signal_wh",
    "cause_stop_sign_wh",
    "cause_yield_wh",
    "cause_junction_wh",
    "cause_curve_wh",
    "cause_speeding_wh",
    "cause_style_wh",
    "cause_grade_wh",
    "cause_aux_standing_wh",
    "cause_base_wh",
    "grade_recovered_wh",
    "signals_n",
    "stops_n",
    "wh_per_km_p10",
    "wh_per_km_p50",
    "wh_per_km_p90",
    "wh_per_km_mean",
    "soc_end_p10",
    "soc_end_p50",
    "soc_end_p90",
    "soc_end_mean",
    "signal_stop_share",
    "model_members_n",
    "route_error_rel_sd",
    "route_error_prior",
    "wh_per_km_model_sd",
];

#[test]
fn epa_run_writes_aggregates_trajectories_and_manifest() {
    let dir = tempfile::tempdir().unwrap();
    let r = run_epa(dir.path(), 2);
    assert_eq!((r.items_total, r.items_failed), (9, 0));
    let agg = read_parquet(&dir.path().join("aggregates.parquet")).unwrap();
    let names: Vec<String> = agg.get_column_names().iter().map(|s| s.to_string()).collect();
    assert_eq!(names, AGG_COLUMNS);
    assert_eq!(agg.height(), 9);
    let status = agg.column("status").unwrap().str().unwrap();
    assert!(status.iter().all(|s| s == Some("ok")));
    assert_eq!(agg.column("error").unwrap().null_count(), 9);
    for i in 0..9 {
        let get = |c: &str| agg.column(c).unwrap().f64().unwrap().get(i).unwrap();
        let parts = get("aero_wh") + get("rolling_wh") + get("grade_wh") + get("inertia_wh") + get("aux_wh") - get("regen_wh");
        assert!((parts - get("energy_wh")).abs() < 1e-6);
        assert!((get("wh_per_km") * get("distance_km") - get("energy_wh")).abs() < 1e-6);
        assert!(get("soc_end") < get("soc_start") && get("soc_min") <= get("soc_end"));
    }

    let tdir = dir.path().join("trajectories");
    let mut files: Vec<_> = std::fs::read_dir(&tdir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    files.sort();
    assert_eq!(files.len(), 9, "{files:?}");
    assert!(files.contains(&"udds+none+leaf.parquet".to_string()));
    let t = read_parquet(&tdir.join("udds+none+leaf.parquet")).unwrap();
    assert_eq!(t.height(), 1370, "one row per sample of udds.csv");
    for c in ["route_id", "profile", "distance_m", "time_s", "speed_mps", "p_batt_w", "energy_wh", "soc"] {
        assert!(t.column(c).is_ok(), "trajectory lacks {c}");
    }
    let e = t.column("energy_wh").unwrap().f64().unwrap();
    let last = e.get(t.height() - 1).unwrap();
    let row = (0..9)
        .find(|&i| {
            agg.column("route_id").unwrap().str().unwrap().get(i) == Some("udds")
                && agg.column("vehicle_id").unwrap().str().unwrap().get(i) == Some("leaf")
        })
        .unwrap();
    assert!((last - agg.column("energy_wh").unwrap().f64().unwrap().get(row).unwrap()).abs() < 1e-9);

    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["items_total"], 9);
    let inputs = m["inputs"].as_array().unwrap();
    assert_eq!(inputs.len(), 4, "pipeline + 3 cycles");
    let udds = inputs.iter().find(|i| i["path"].as_str().unwrap().ends_with("udds.csv")).unwrap();
    let bytes = std::fs::read(root().join("data/cycles/udds.csv")).unwrap();
    assert_eq!(udds["sha256"], bev_batch::output::manifest::sha256_hex(&bytes));
    assert_eq!(m["stages"].as_array().unwrap().len(), 2);

    // Atomic writes leave no temporary files behind.
    for e in walk(dir.path()) {
        assert!(!e.to_string_lossy().ends_with(".tmp"), "{}", e.display());
    }
}

/// The same Parquet tables (values and nulls) under two output dirs.
fn assert_same_tables(a: &Path, b: &Path, files: &[&str]) {
    for f in files {
        let (ta, tb) = (read_parquet(&a.join(f)).unwrap(), read_parquet(&b.join(f)).unwrap());
        assert!(ta.equals_missing(&tb), "{f} differs");
    }
}

fn walk(d: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(d).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn results_do_not_depend_on_jobs() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    run_epa(a.path(), 1);
    run_epa(b.path(), 2);
    assert_same_tables(a.path(), b.path(), &["aggregates.parquet", "trajectories/us06+none+bolt.parquet"]);
}

/// A pipeline in a temp dir with one good and one broken cycle.
fn mixed_pipeline(dir: &Path) -> PathBuf {
    std::fs::copy(root().join("data/cycles/hwfet.csv"), dir.join("good.csv")).unwrap();
    std::fs::write(dir.join("bad.csv"), "time_s,speed_mps\n0,0\n1,1.5\n2,abc\n3,2\n").unwrap();
    let yaml = r#"
sources:
  - {id: cycles, type: drive_cycle, path: "*.csv"}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
  - {id: leaf_heated, preset: nissan_leaf_2016, set: {aux_power_w: 3000}}
stages:
  - {id: k, type: kinematics}
  - {id: e, type: energy, after: [k]}
output: {dir: out}
"#;
    std::fs::write(dir.join("p.yaml"), yaml).unwrap();
    dir.join("p.yaml")
}

#[test]
fn a_bad_route_is_a_failed_row_and_the_others_complete() {
    let dir = tempfile::tempdir().unwrap();
    let p = load_pipeline(&mixed_pipeline(dir.path())).unwrap();
    let r = run(&p, &RunOptions::default()).unwrap();
    assert_eq!((r.items_total, r.items_failed), (4, 2));
    let agg = read_parquet(&dir.path().join("out/aggregates.parquet")).unwrap();
    assert_eq!(agg.height(), 4);
    for i in 0..4 {
        let route = agg.column("route_id").unwrap().str().unwrap().get(i).unwrap();
        let status = agg.column("status").unwrap().str().unwrap().get(i).unwrap();
        let err = agg.column("error").unwrap().str().unwrap().get(i);
        if route == "bad" {
            assert_eq!(status, "failed");
            let err = err.unwrap();
            assert!(err.contains("bad.csv:4: column `speed_mps`: expected a number, found `abc`"), "{err}");
            assert!(agg.column("wh_per_km").unwrap().f64().unwrap().get(i).is_none());
        } else {
            assert_eq!(status, "ok");
            assert!(err.is_none());
        }
    }
    // The heated Leaf uses more energy: the override reached the model.
    let whkm: Vec<f64> = (0..4)
        .filter(|&i| agg.column("route_id").unwrap().str().unwrap().get(i) == Some("good"))
        .map(|i| agg.column("wh_per_km").unwrap().f64().unwrap().get(i).unwrap())
        .collect();
    assert!(whkm[1] > whkm[0] + 10.0, "{whkm:?}");
    assert!(!dir.path().join("out/trajectories/bad+none+leaf.parquet").exists());

    // The CLI reports the failure through its exit code, after writing everything.
    let out = bin().args(["run", "--quiet"]).arg(dir.path().join("p.yaml")).output().unwrap();
    assert_eq!(out.status.code(), Some(3), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("FAILED") && stdout.contains("failed items (2)"), "{stdout}");
}

#[test]
fn only_restricts_routes_and_rejects_unknown_ids() {
    let dir = tempfile::tempdir().unwrap();
    let p = load_pipeline(&root().join("pipelines/epa_cycles.yaml")).unwrap();
    let opts = RunOptions { out: Some(dir.path().to_path_buf()), only: vec!["us06".into()], ..Default::default() };
    let r = run(&p, &opts).unwrap();
    assert_eq!(r.items_total, 3);
    let agg = read_parquet(&dir.path().join("aggregates.parquet")).unwrap();
    let routes = agg.column("route_id").unwrap().str().unwrap();
    assert!(routes.iter().all(|r| r == Some("us06")));
    let opts = RunOptions { out: Some(dir.path().to_path_buf()), only: vec!["nyc".into()], ..Default::default() };
    let err = run(&p, &opts).unwrap_err().to_string();
    assert!(err.contains("unknown route id `nyc`") && err.contains("udds"), "{err}");
}

#[test]
fn cli_validate_names_the_line_and_plan_shows_the_dag() {
    let bad = root().join("tests/bad_inputs/pipelines/02_unknown_stage_type.yaml");
    let out = bin().arg("validate").arg(&bad).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("02_unknown_stage_type.yaml:8:11:")
            && err.contains("valid types are: features, reference, pid, driver, kinematics, energy, eco, attribution, uncertainty"),
        "{err}"
    );

    let good = root().join("pipelines/epa_cycles.yaml");
    let out = bin().arg("validate").arg(&good).output().unwrap();
    assert!(out.status.success());
    let out = bin().arg("plan").arg(&good).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("work items: 9 = 3 routes × 1 drivers × 3 vehicles"), "{text}");
    assert!(text.contains("energy [energy]  after: kinematics"), "{text}");
}

#[test]
fn cli_out_overrides_the_output_dir() {
    let dir = tempfile::tempdir().unwrap();
    let out = bin()
        .args(["run", "--quiet", "--jobs", "1", "--out"])
        .arg(dir.path())
        .arg(root().join("pipelines/epa_cycles.yaml"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("Wh/km (SOC at arrival) — driver none, profile cycle"), "{stdout}");
    let df = read_parquet(&dir.path().join("aggregates.parquet")).unwrap();
    assert_eq!(df.height(), 9);
    let _ = df.column("wh_per_km").unwrap().f64().unwrap().mean();
    let _: &DataFrame = &df;
}

#[test]
fn the_demo_pipeline_runs_from_the_committed_cache_and_does_not_depend_on_jobs() {
    let p = load_pipeline(&root().join("pipelines/urban_vs_hilly.yaml")).unwrap();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let ra = run(&p, &RunOptions { out: Some(a.path().to_path_buf()), jobs: Some(1), ..Default::default() }).unwrap();
    let rb = run(&p, &RunOptions { out: Some(b.path().to_path_buf()), jobs: Some(2), ..Default::default() }).unwrap();
    assert_eq!((ra.items_failed, rb.items_failed), (0, 0), "{:?}", ra.rows);
    assert_eq!(ra.valhalla_requests + rb.valhalla_requests, 0, "the committed cache covers the demo");
    assert_same_tables(a.path(), b.path(), &["aggregates.parquet", "trajectories/hilly_synthetic+calm+leaf.parquet"]);
    let fa = read_parquet(&a.path().join("aggregates.parquet")).unwrap();
    let ta = read_parquet(&a.path().join("trajectories/hilly_synthetic+calm+leaf.parquet")).unwrap();
    // Three routes × two drivers × three vehicles × two profiles; trajectories carry both profiles.
    assert_eq!(fa.height(), 3 * 2 * 3 * 2);
    let pc = ta.column("profile").unwrap().str().unwrap();
    let profiles: std::collections::BTreeSet<String> = (0..pc.len()).filter_map(|i| pc.get(i).map(String::from)).collect();
    assert_eq!(profiles.into_iter().collect::<Vec<_>>(), vec!["pid", "predicted"]);
    // The per-metre route table carries features, reference velocity and PID.
    let g = read_parquet(&a.path().join("routes/hilly_synthetic.parquet")).unwrap();
    for c in ["distance_m", "grade", "speed_limit_kph", "v_ref_mps", "limit_type", "time_s", "v_pid_mps", "a_pid_mps2", "jerk_pid_mps3"] {
        assert!(g.column(c).is_ok(), "route grid lacks {c}");
    }
    let a_pid = g.column("a_pid_mps2").unwrap().f64().unwrap();
    assert!(a_pid.max().unwrap() <= 2.0 + 1e-9 && a_pid.min().unwrap() >= -4.0 - 1e-9);
    let t = g.column("time_s").unwrap().f64().unwrap();
    assert!(t.get(g.height() - 1).unwrap() > 100.0);
    // The hilly route costs more per km than the flat urban one, for both vehicles.
    let whkm = |route: &str, drv: &str, veh: &str, prof: &str| {
        ra.rows
            .iter()
            .find(|r| r.route_id == route && r.driver_id == drv && r.vehicle_id == veh && r.profile.as_deref() == Some(prof))
            .unwrap()
            .summary
            .as_ref()
            .unwrap()
            .wh_per_km
            .unwrap()
    };
    for v in ["leaf", "model3"] {
        for d in ["calm", "aggressive"] {
            for prof in ["pid", "predicted"] {
                assert!(whkm("hilly_synthetic", d, v, prof) > whkm("urban_helsinki", d, v, prof), "{d} {v} {prof}");
            }
        }
        // The PID profile does not depend on the driver; the predicted one does,
        // and the aggressive persona is expected to spend more on the urban
        // route than the calm one (over the uncertainty stage's drives: one
        // drive each is a sample of which lights were red).
        assert_eq!(whkm("urban_helsinki", "calm", v, "pid"), whkm("urban_helsinki", "aggressive", v, "pid"));
        let mean = |d: &str| {
            let r = ra.rows.iter().find(|r| {
                r.route_id == "urban_helsinki" && r.driver_id == d && r.vehicle_id == v && r.profile.as_deref() == Some("predicted")
            });
            r.unwrap().summary.as_ref().unwrap().insights[&bev_batch::frames::Insight::WhPerKmMean]
        };
        assert!(mean("aggressive") > mean("calm"), "{v}");
    }
    let s = &ra.rows.iter().find(|r| r.route_id == "hilly_synthetic").unwrap().summary.as_ref().unwrap();
    assert!(s.grade_wh.abs() < s.energy_wh && s.soc_end < s.soc_start);
    // Every profile's energy by cause adds up to it (both profiles are
    // attributed), and the predicted one has its uncertainty band.
    use bev_batch::frames::Insight;
    for r in &ra.rows {
        let s = r.summary.as_ref().unwrap();
        let causes: f64 = s.insights.iter().filter(|(k, _)| k.column().starts_with("cause_")).map(|(_, v)| v).sum();
        assert!((causes - s.energy_wh).abs() < 1e-9, "{} {} {}: causes {causes} vs {}", r.route_id, r.driver_id, r.vehicle_id, s.energy_wh);
        assert!(s.insights.get(&Insight::SignalsN).is_some_and(|&n| n >= 0.0));
        if r.profile.as_deref() == Some("predicted") {
            let q = |k: Insight| s.insights[&k];
            assert!(q(Insight::WhPerKmP10) < q(Insight::WhPerKmP50) && q(Insight::WhPerKmP50) < q(Insight::WhPerKmP90), "{s:?}");
            // The expected consumption, within the band.
            assert!(q(Insight::WhPerKmP10) < q(Insight::WhPerKmMean) && q(Insight::WhPerKmMean) < q(Insight::WhPerKmP90), "{s:?}");
            assert!(q(Insight::SocEndP10) <= q(Insight::SocEndMean) && q(Insight::SocEndMean) <= q(Insight::SocEndP90), "{s:?}");
            assert!(q(Insight::SocEndP10) <= q(Insight::SocEndP90));
            // Spread over each driver's three models (the shipped one and two restarts), which differ.
            assert_eq!(q(Insight::ModelMembersN), 3.0);
            assert!(q(Insight::WhPerKmModelSd) > 0.0, "{s:?}");
            // The shipped models' route error, measured on their drivers'
            // validation trips (`bev-batch route-error`), is drawn into the band.
            assert!(q(Insight::RouteErrorRelSd) > 0.01 && q(Insight::RouteErrorRelSd) < 0.2, "{s:?}");
            assert_eq!(q(Insight::RouteErrorPrior), 0.0, "their own, not the generic model's they hold as a prior");
        }
    }
    // `predicted` is one drive with the driver's stops drawn, under the
    // uncertainty stage too: the learned drivers stand at some signals, at
    // the same ones (the draws are the route's), and their profile before
    // the stops (what the uncertainty stage draws on) stands nowhere.
    for route in ["urban_helsinki", "fastest_road"] {
        let mut stood = Vec::new();
        for d in ["calm", "aggressive"] {
            let t = read_parquet(&a.path().join(format!("predictions/{route}+{d}.parquet"))).unwrap();
            let col = |c: &str| t.column(c).unwrap().f64().unwrap().into_no_null_iter().collect::<Vec<_>>();
            let (standing, v, v_pass) = (col("standing_s"), col("v_pred_mps"), col("v_pass_mps"));
            let at: Vec<usize> = (0..standing.len()).filter(|&i| standing[i] > 0.0).collect();
            assert!(!at.is_empty() && at.iter().all(|&i| v[i] == 0.0), "{route} {d}: stands at {at:?}");
            assert!(at.iter().any(|&i| v_pass[i] > 0.0), "{route} {d}: the profile before the stops stands there too");
            stood.push(at);
        }
        // Aggressive stops at fewer signals (30 % against 36 %), at some of calm's.
        assert!(stood[1].iter().all(|i| stood[0].contains(i)), "{route}: calm {:?}, aggressive {:?}", stood[0], stood[1]);
    }
    // The uncertainty draws use each driver's learned stop share (from its model).
    let share = |d: &str| {
        let r = ra.rows.iter().find(|r| r.driver_id == d && r.profile.as_deref() == Some("predicted")).unwrap();
        r.summary.as_ref().unwrap().insights[&Insight::SignalStopShare]
    };
    assert!((0.2..0.5).contains(&share("calm")) && share("calm") != share("aggressive"), "{} {}", share("calm"), share("aggressive"));
    // The urban route has signals, and the PID, which stops at each, pays for them.
    let pid = &ra.rows.iter().find(|r| r.route_id == "urban_helsinki" && r.profile.as_deref() == Some("pid")).unwrap();
    let pid = pid.summary.as_ref().unwrap();
    assert!(pid.insights[&Insight::SignalsN] > 0.0 && pid.insights[&Insight::CauseStopSignalWh] > 0.0, "{pid:?}");
}
