//! Driver models through a real ONNX Runtime (the library `just setup`
//! fetches) and the native kernels: the contract checks at load time, window
//! stitching, batching across routes, the paper's architecture end to end,
//! and native against ONNX Runtime on the shipped models and the fixtures.

use std::path::{Path, PathBuf};

use bev_batch::driver::batch::{predict_routes, Rollout, Seams, STANDSTILL_MPS};
use bev_batch::driver::windows::RouteInputs;
use bev_batch::driver::{DriverError, DriverModel, Runtime};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/models").join(name)
}

fn load(name: &str) -> DriverModel {
    DriverModel::load(&fixture(name), 1).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// A route of `n` metres with a speed profile and every road feature `model` asks for.
fn route(model: &DriverModel, v: impl Fn(usize) -> f64, n: usize) -> RouteInputs {
    let road = model
        .contract
        .road_features
        .iter()
        .map(|f| {
            (0..n)
                .map(|i| match f.as_str() {
                    "speed_limit_kph" | "edge_speed_kph" => 50.0,
                    "grade" => 0.02 * ((i as f64) / 80.0).sin(),
                    "curvature" => (i % 7) as f64,
                    "dist_next_stop_m" | "dist_prev_stop_m" => ((i * 13) % 400) as f64,
                    "limit_type" => 1.0,
                    "traffic_signal" => (i % 97 == 0) as u8 as f64,
                    _ => 0.0,
                })
                .collect()
        })
        .collect();
    RouteInputs { v_mps: (0..n).map(&v).collect(), a_mps2: vec![0.0; n], road }
}

#[test]
fn contract_violations_are_refused_at_load_time_with_the_file_named() {
    let cases = [
        ("bad_no_metadata.onnx", "metadata key `bev_batch.contract` is missing"),
        ("bad_unknown_feature.onnx", "unknown road feature `warp_factor`"),
        ("bad_scaler.onnx", "`bev_batch.scaler.v_track_mps`: expected [mean, std] with finite mean and std > 0"),
        ("bad_past_shape.onnx", "input `past`: expected shape (N, 51, 4)"),
        ("sgemm_1024.onnx", "metadata key `bev_batch.driver_id` is missing"),
    ];
    for (file, want) in cases {
        let err = DriverModel::load(&fixture(file), 1).expect_err(file).to_string();
        assert!(err.contains(file), "{file}: the error must name the file: {err}");
        assert!(err.contains(want), "{file}: expected `{want}` in:\n{err}");
    }
    let err = DriverModel::load(&fixture("no_such_model.onnx"), 1).unwrap_err().to_string();
    assert!(err.contains("no_such_model.onnx") && err.contains("cannot read"), "{err}");
    // Not an ONNX file at all.
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.onnx");
    std::fs::write(&junk, b"this is not a protobuf").unwrap();
    let err = DriverModel::load(&junk, 1).unwrap_err();
    assert!(matches!(err, DriverError::Load { .. }) && err.to_string().contains("junk.onnx"), "{err}");
}

#[test]
fn hold_last_reproduces_a_constant_profile_exactly() {
    let m = load("hold_last.onnx");
    let v0 = 13.25; // exact in f32
    let inputs = vec![Ok(route(&m, |_| v0, 777))];
    let (out, stats) = predict_routes(&m, &inputs, 64, 0.1, 15, Rollout::Pid, Seams::First);
    let p = out.into_iter().next().unwrap().unwrap();
    assert!(p.v_stitched_mps.iter().all(|&v| v == v0), "stitched not constant");
    assert!(p.v_pred_mps.iter().all(|&v| (v - v0).abs() < 1e-12), "filtered not constant");
    // windows at 50, 60, …, 770: 73 windows, in ⌈73/64⌉ = 2 calls
    assert_eq!((stats.windows, stats.calls), (73, 2));
}

#[test]
fn windows_keep_their_first_stride_predictions() {
    // hold_last predicts the speed at the window start for the next 100 m:
    // metre j > 50 must get the speed at the last window start before it.
    let m = load("hold_last.onnx");
    let v = |i: usize| (i as f64 * 0.25).floor();
    let inputs = vec![Ok(route(&m, v, 305))];
    let (out, _) = predict_routes(&m, &inputs, 8, 0.1, 0, Rollout::Pid, Seams::First);
    let p = out.into_iter().next().unwrap().unwrap();
    for j in 0..305 {
        let want = if j <= 50 { v(j) } else { v(50 + (j - 51) / 10 * 10) };
        assert!((p.v_stitched_mps[j] - want).abs() < 1e-5, "metre {j}: {} vs {want}", p.v_stitched_mps[j]);
    }
}

#[test]
fn batching_across_routes_does_not_change_predictions_and_bad_routes_stay_alone() {
    let m = load("paper_arch.onnx");
    let inputs = vec![
        Ok(route(&m, |i| 8.0 + 3.0 * (i as f64 / 40.0).sin(), 420)),
        Err("route b: features missing".to_string()),
        Ok(route(&m, |i| (i as f64 / 10.0).min(14.0), 1234)),
        Ok(route(&m, |_| 5.0, 40)), // shorter than the past window: PID only
    ];
    let (one_call, s1) = predict_routes(&m, &inputs, 4096, 0.1, 15, Rollout::Pid, Seams::First);
    let (small, s2) = predict_routes(&m, &inputs, 7, 0.1, 15, Rollout::Pid, Seams::First);
    assert_eq!(s1.calls, 1);
    assert_eq!(s1.windows, s2.windows);
    assert!(s2.calls > 20);
    assert_eq!(one_call[1].as_ref().unwrap_err(), "route b: features missing");
    for (a, b) in one_call.iter().zip(&small) {
        if let (Ok(a), Ok(b)) = (a, b) {
            assert_eq!(a.v_pred_mps.len(), b.v_pred_mps.len());
            for (x, y) in a.v_pred_mps.iter().zip(&b.v_pred_mps) {
                assert_eq!(x, y, "batch composition changed a prediction");
            }
        }
    }
    let short = one_call[3].as_ref().unwrap();
    assert!(short.v_pred_mps.iter().all(|&v| (v - 5.0).abs() < 1e-12));
}

/// `seams: crossfade` and `seams: overlap` join windows without the jump at each seam, and
/// `rollout: autoregressive` feeds each window the model's own earlier
/// prediction; both keep predictions independent of how routes are batched.
#[test]
fn crossfaded_seams_do_not_jump_and_the_autoregressive_rollout_feeds_back_its_prediction() {
    let m = DriverModel::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("models/sumo_calm.onnx"), 1).unwrap();
    let c = m.contract.clone();
    let n = 900;
    let inputs = vec![Ok(route(&m, |i| 9.0 + 3.0 * (i as f64 / 60.0).sin(), n)), Ok(route(&m, |i| (i as f64 / 12.0).min(13.0), 640))];
    let run = |batch, rollout, seams| predict_routes(&m, &inputs, batch, 0.1, 15, rollout, seams).0;
    let first = run(512, Rollout::Pid, Seams::First);
    let fade = run(512, Rollout::Pid, Seams::Crossfade);
    let overlap = run(512, Rollout::Pid, Seams::Overlap);
    // The largest step from one metre to the next: at the seams for `first`.
    let steps = |v: &[f64], seam: bool| -> f64 {
        (c.past_m + 2..v.len() - 1)
            .filter(|&m| (m - 1 - c.past_m).is_multiple_of(c.stride_m) == seam)
            .map(|m| (v[m] - v[m - 1]).abs())
            .fold(0.0, f64::max)
    };
    for (a, b) in first.iter().zip(&fade) {
        let (a, b) = (&a.as_ref().unwrap().v_stitched_mps, &b.as_ref().unwrap().v_stitched_mps);
        let (seam_a, inner_a, seam_b) = (steps(a, true), steps(a, false), steps(b, true));
        assert!(seam_a > 2.0 * inner_a, "the paper's stitching jumps at its seams: {seam_a} vs {inner_a} inside");
        assert!(seam_b < 0.5 * seam_a, "crossfaded seams: {seam_b} against {seam_a}");
        // Before the first window and inside the first stride, both agree.
        assert!(a[..=c.past_m + c.stride_m].iter().zip(&b[..]).all(|(x, y)| (x - y).abs() < 1e-9));
    }
    // `overlap` averages every window's whole horizon: no jump at the seams
    // either, and the same first stride (only the first window reaches it).
    for (a, o) in first.iter().zip(&overlap) {
        let (a, o) = (&a.as_ref().unwrap().v_stitched_mps, &o.as_ref().unwrap().v_stitched_mps);
        let (seam_a, seam_o) = (steps(a, true), steps(o, true));
        assert!(seam_o < 0.5 * seam_a, "overlap seams: {seam_o} against {seam_a}");
        assert!(a[..=c.past_m + c.stride_m].iter().zip(&o[..]).all(|(x, y)| (x - y).abs() < 1e-9));
        let moved = a.iter().zip(o).filter(|(x, y)| (*x - *y).abs() > 1e-3).count();
        assert!(moved > 100, "overlap changed only {moved} metres");
    }
    let ar = run(512, Rollout::Autoregressive, Seams::First);
    let ar_small = run(3, Rollout::Autoregressive, Seams::First);
    // `auto` runs what the model's `bev_batch.rollout` names: the shipped
    // model chose `pid` on its validation trips; a copy told otherwise runs
    // the autoregressive rollout.
    assert_eq!(m.contract.rollout.as_ref().map(|r| r.chosen), Some(Rollout::Pid));
    let auto = run(512, Rollout::Auto, Seams::First);
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("rollout-auto");
    std::fs::create_dir_all(&dir).unwrap();
    let told = dir.join("ar.onnx");
    std::fs::copy(Path::new(env!("CARGO_MANIFEST_DIR")).join("models/sumo_calm.onnx"), &told).unwrap();
    bev_batch::training::export::set_metadata(
        &told,
        "bev_batch.rollout",
        r#"{"chosen":"autoregressive","mae_pid_kph":2.2,"mae_autoregressive_kph":2.1,"trips":40}"#,
    )
    .unwrap();
    let m_ar = DriverModel::load(&told, 1).unwrap();
    let auto_ar = predict_routes(&m_ar, &inputs, 512, 0.1, 15, Rollout::Auto, Seams::First).0;
    for (((a, f), x), y) in auto.iter().zip(&first).zip(&auto_ar).zip(&ar) {
        assert_eq!(a.as_ref().unwrap().v_pred_mps, f.as_ref().unwrap().v_pred_mps, "auto with `pid` chosen");
        assert_eq!(x.as_ref().unwrap().v_pred_mps, y.as_ref().unwrap().v_pred_mps, "auto with `autoregressive` chosen");
    }
    for ((a, b), f) in ar.iter().zip(&ar_small).zip(&first) {
        let (a, b, f) = (a.as_ref().unwrap(), b.as_ref().unwrap(), f.as_ref().unwrap());
        assert_eq!(a.v_pred_mps, b.v_pred_mps, "batch size changed an autoregressive prediction");
        // The first window sees the PID past either way; later ones see the
        // model's own speeds, so the profiles part.
        let w = c.past_m + c.stride_m;
        assert_eq!(&a.v_stitched_mps[..=w], &f.v_stitched_mps[..=w]);
        let moved = a.v_stitched_mps[w + 1..].iter().zip(&f.v_stitched_mps[w + 1..]).filter(|(x, y)| (*x - *y).abs() > 1e-3).count();
        assert!(moved > 100, "the rolled-out past changed only {moved} metres");
    }
}

#[test]
fn the_papers_architecture_runs_end_to_end() {
    let m = load("paper_arch.onnx");
    let c = &m.contract;
    assert_eq!((c.past_m, c.future_m, c.stride_m), (50, 100, 10));
    assert!(c.n_road() >= 10, "{:?}", c.road_features);
    assert!(c.flops_per_window.unwrap() > 1e7);
    let inputs = vec![Ok(route(&m, |i| 10.0 + (i as f64 / 30.0).cos(), 600))];
    let (out, stats) = predict_routes(&m, &inputs, 256, 0.1, 15, Rollout::Pid, Seams::First);
    let p = out.into_iter().next().unwrap().unwrap();
    assert_eq!(stats.windows, 55);
    assert!(p.v_pred_mps.iter().all(|v| v.is_finite() && *v >= 0.0));
    // Untrained weights: the prediction differs from the PID input after 50 m.
    let moved = p.v_stitched_mps[51..].iter().zip(&inputs[0].as_ref().unwrap().v_mps[51..]).filter(|(a, b)| (*a - *b).abs() > 1e-3).count();
    assert!(moved > 400, "{moved}");
}

#[test]
fn persona_models_stop_at_stop_points() {
    let calm = DriverModel::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("models/calm.onnx"), 1).unwrap();
    assert_eq!(calm.contract.kind, "analytic");
    // A 600 m road at 12 m/s tracked speed with a stop at metre 300.
    let n = 600;
    let d_next: Vec<f64> = (0..n).map(|i| if i <= 300 { (300 - i) as f64 } else { 500.0 }).collect();
    let d_prev: Vec<f64> = (0..n).map(|i| if i >= 300 { (i - 300) as f64 } else { i as f64 }).collect();
    let pid: Vec<f64> = (0..n).map(|i| (2.0 * 1.5 * (i as f64 - 300.0).abs()).sqrt().min(12.0)).collect();
    let inp = RouteInputs { v_mps: pid, a_mps2: vec![0.0; n], road: vec![vec![12.0; n], d_next, d_prev] };
    let (out, _) = predict_routes(&calm, &[Ok(inp)], 512, 0.1, 15, Rollout::Pid, Seams::First);
    let p = out.into_iter().next().unwrap().unwrap();
    assert!(p.v_pred_mps[300] < STANDSTILL_MPS, "no standstill at the stop: {}", p.v_pred_mps[300]);
    // Each window starts from the PID speed (12 m/s here) and relaxes towards
    // 0.92 × 12 m/s over the 10 m it keeps: the cruise lies between the two.
    let cruise = p.v_pred_mps[150];
    assert!(cruise > 0.92 * 12.0 && cruise < 11.9, "calm cruise {cruise}");
}

/// The demo's stages with two drivers, on the committed feature cache.
fn pipeline(dir: &Path) -> PathBuf {
    pipeline_with(dir, "tests/fixtures/models/paper_arch.onnx")
}

/// The same with driver `paper`'s model at `model` (relative to the repository).
fn pipeline_with(dir: &Path, model: &str) -> PathBuf {
    let r = Path::new(env!("CARGO_MANIFEST_DIR")).display().to_string();
    let drivers = format!("  - {{id: paper, model: {r}/{model}}}\n  - {{id: hold, model: {r}/tests/fixtures/models/hold_last.onnx}}");
    // The paper's seams: the stitched profile is checked against them.
    pipeline_yaml(dir, &drivers, "batch_size: 100, seams: first")
}

/// The demo's stages on its urban route with `drivers` (YAML list lines)
/// and `driver` (the driver stage's settings).
fn pipeline_yaml(dir: &Path, drivers: &str, driver: &str) -> PathBuf {
    let r = Path::new(env!("CARGO_MANIFEST_DIR")).display();
    let text = format!(
        r#"name: drivers_e2e
output: {{dir: {out}}}
valhalla: {{tiles: {r}/data/valhalla/helsinki, dataset: 0154bf4c968ebf07}}
cache: {r}/data/cache
sources:
  - {{id: demo, type: geojson, path: "{r}/data/routes/urban_helsinki.geojson"}}
drivers:
{drivers}
vehicles:
  - {{id: leaf, preset: nissan_leaf_2016}}
stages:
  - {{id: features, type: features}}
  - {{id: reference, type: reference, after: [features]}}
  - {{id: pid, type: pid, after: [reference]}}
  - {{id: k_pid, type: kinematics, after: [pid], profile: pid}}
  - {{id: e_pid, type: energy, after: [k_pid], profile: pid}}
  - {{id: driver, type: driver, after: [pid], {driver}}}
  - {{id: k_pred, type: kinematics, after: [driver], profile: predicted}}
  - {{id: e_pred, type: energy, after: [k_pred], profile: predicted}}
"#,
        out = dir.join("out").display()
    );
    let path = dir.join("p.yaml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn drawn_stops_stop_at_signals_stand_there_and_are_refused_without_a_learned_behaviour() {
    use polars::prelude::*;
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).display().to_string();
    let write = |dir: &Path, model: &str, stops: &str| -> PathBuf {
        pipeline_yaml(dir, &format!("  - {{id: calm, model: {root}/{model}}}"), &format!("seams: crossfade, stops: {stops}"))
    };
    let run = |model: &str, stops: &str, jobs: usize| {
        let dir = tempfile::tempdir().unwrap();
        let p = bev_batch::config::load_pipeline(&write(dir.path(), model, stops)).unwrap();
        let opts = bev_batch::pipeline::RunOptions { jobs: Some(jobs), ..Default::default() };
        let rep = bev_batch::pipeline::run(&p, &opts);
        let pred = rep.as_ref().ok().map(|_| {
            let f = std::fs::File::open(dir.path().join("out/predictions/urban_helsinki+calm.parquet")).unwrap();
            ParquetReader::new(f).finish().unwrap()
        });
        (rep, pred, dir)
    };
    let col = |df: &DataFrame, c: &str| df.column(c).unwrap().f64().unwrap().into_no_null_iter().collect::<Vec<f64>>();
    let (plain, plain_pred, _d1) = run("models/sumo_calm.onnx", "model", 2);
    let (drawn, drawn_pred, _d2) = run("models/sumo_calm.onnx", "drawn", 2);
    let (again, again_pred, _d3) = run("models/sumo_calm.onnx", "drawn", 1);
    let (plain, drawn, again) = (plain.unwrap(), drawn.unwrap(), again.unwrap());
    let (plain_pred, drawn_pred, again_pred) = (plain_pred.unwrap(), drawn_pred.unwrap(), again_pred.unwrap());
    assert_eq!(col(&drawn_pred, "v_pred_mps"), col(&again_pred, "v_pred_mps"), "seeded: the same stops whatever the workers");
    let standing = col(&drawn_pred, "standing_s");
    let stops = standing.iter().filter(|&&w| w > 0.0).count();
    assert!(stops >= 1, "the calm driver stops at some of the demo route's signals");
    assert!(col(&plain_pred, "standing_s").iter().all(|&w| w == 0.0));
    let v = col(&drawn_pred, "v_pred_mps");
    let dwell = DriverModel::load(&Path::new(&root).join("models/sumo_calm.onnx"), 1).unwrap().contract.stops.unwrap().dwell_s;
    assert!(dwell > 10.0 && dwell < 40.0, "the calm persona's learned standing time: {dwell}");
    for (m, w) in standing.iter().enumerate() {
        if *w > 0.0 {
            assert_eq!(v[m], 0.0, "a drawn stop is a standstill at metre {m}");
            assert!((w - dwell).abs() < 1e-9, "the calm driver's learned standing time: {w}");
        }
    }
    let (t_plain, t_drawn) = (col(&plain_pred, "time_s"), col(&drawn_pred, "time_s"));
    assert!(t_drawn.last().unwrap() - t_plain.last().unwrap() > standing.iter().sum::<f64>(), "standing time is in the time base");
    let whkm = |r: &bev_batch::pipeline::RunReport| {
        r.rows.iter().filter(|x| x.profile.as_deref() == Some("predicted")).find_map(|x| x.summary.as_ref()?.wh_per_km).unwrap()
    };
    assert!(whkm(&drawn) > whkm(&plain), "stopping and waiting cost energy: {} vs {}", whkm(&drawn), whkm(&plain));
    assert_eq!(whkm(&drawn), whkm(&again));
    // The analytic persona has learned no stops: refused, naming the file.
    let (refused, _, _d4) = run("models/calm.onnx", "drawn", 1);
    let e = format!("{:?}", refused.expect_err("refused"));
    assert!(e.contains("calm.onnx") && e.contains("bev_batch.stops") && e.contains("bev-batch stops"), "{e}");
    // `stops: auto` (the default) draws them for a model that learned them,
    // and leaves a model without them to its own signals.
    let (auto, auto_pred, _d5) = run("models/sumo_calm.onnx", "auto", 1);
    assert_eq!(whkm(&auto.unwrap()), whkm(&drawn));
    assert_eq!(col(&auto_pred.unwrap(), "v_pred_mps"), v, "auto draws the learned stops");
    let (none, none_pred, _d6) = run("models/calm.onnx", "auto", 1);
    assert_eq!(none.expect("auto runs a model without stops").items_failed, 0);
    assert!(col(&none_pred.unwrap(), "standing_s").iter().all(|&w| w == 0.0));
}

#[test]
fn a_route_beyond_the_models_training_is_marked_and_driven_by_the_pid_there() {
    use bev_batch::frames::Insight;
    use polars::prelude::*;
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).display().to_string();
    // The demo's urban route has 40 km/h stretches; the calm model's training
    // limits are 33.5 ± 4.8 km/h: beyond 1 s.d. they are out, within 4 none is.
    let run = |driver: &str| {
        let dir = tempfile::tempdir().unwrap();
        let path = pipeline_yaml(dir.path(), &format!("  - {{id: calm, model: {root}/models/sumo_calm.onnx}}"), driver);
        let p = bev_batch::config::load_pipeline(&path).unwrap();
        let rep = bev_batch::pipeline::run(&p, &bev_batch::pipeline::RunOptions::default()).unwrap();
        assert_eq!(rep.items_failed, 0, "{:?}", rep.rows);
        let f = std::fs::File::open(dir.path().join("out/predictions/urban_helsinki+calm.parquet")).unwrap();
        let pred = ParquetReader::new(f).finish().unwrap();
        let summary = rep.rows.iter().find(|r| r.profile.as_deref() == Some("predicted")).unwrap().summary.clone().unwrap();
        (pred, summary)
    };
    let col = |df: &DataFrame, c: &str| df.column(c).unwrap().f64().unwrap().into_no_null_iter().collect::<Vec<f64>>();
    let marks = |df: &DataFrame| df.column("beyond_training").unwrap().bool().unwrap().iter().map(|b| b.unwrap()).collect::<Vec<bool>>();
    // The model's own signals: a drawn stop would cap the fallback there.
    let (inside, s_inside) = run("batch_size: 100, stops: model");
    let (kept, s_kept) = run("batch_size: 100, stops: model, domain_z: 1.0, beyond_training: model");
    let (guarded, s_guarded) = run("batch_size: 100, stops: model, domain_z: 1.0");
    assert!(marks(&inside).iter().all(|&b| !b));
    assert_eq!(s_inside.insights[&Insight::DriverBeyondTrainingShare], 0.0);
    let m = marks(&guarded);
    let share = m.iter().filter(|&&b| b).count() as f64 / m.len() as f64;
    assert!(share > 0.05 && share < 1.0, "some of the route is beyond 1 s.d.: {share}");
    assert_eq!(s_guarded.insights[&Insight::DriverBeyondTrainingShare], share);
    assert_eq!(s_kept.insights[&Insight::DriverBeyondTrainingShare], share);
    assert_eq!(marks(&kept), m);
    // `model` keeps the extrapolation: the profile is the in-domain run's.
    assert_eq!(col(&kept, "v_pred_mps"), col(&inside, "v_pred_mps"));
    // `pid` drives the marked metres with the PID's speed × the driver's
    // cruise ratio, accelerating and braking no harder than the driver does
    // at the 95th percentile (harder than their mean into and out of a
    // stop), and blends only near them.
    let c = DriverModel::load(&Path::new(&root).join("models/sumo_calm.onnx"), 1).unwrap().contract;
    let (ratio, stops, hard) = (c.cruise_ratio.unwrap(), c.stops.clone().unwrap(), c.hard_accel.unwrap());
    assert!(ratio > 0.8 && ratio < 1.0, "the calm persona cruises below the limit: {ratio}");
    assert!(hard.decel_mps2 > stops.decel_mps2 && hard.accel_mps2 > stops.accel_mps2, "{hard:?} against {stops:?}");
    let (accel, onset) = bev_batch::driver::domain::fallback_limits(&c);
    assert_eq!((accel, onset), (Some((hard.accel_mps2, hard.decel_mps2)), stops.brake_onset_s));
    let (v, v_pid, v_model) = (col(&guarded, "v_pred_mps"), col(&guarded, "v_pid_mps"), col(&inside, "v_pred_mps"));
    let scaled: Vec<f64> = v_pid.iter().map(|x| x * ratio).collect();
    let mut limited = scaled.clone();
    bev_batch::driver::domain::limit_accel(&mut limited, hard.accel_mps2, hard.decel_mps2);
    assert!(limited.iter().zip(&scaled).filter(|(a, b)| a < b).count() > 50, "the calm driver pulls away more gently than the PID");
    // … with its corners turned over the driver's braking onset, in time
    // (not at the stage's cutoff: the same at any).
    let params = bev_batch::stages::driver::DriverParams::default();
    let (cutoff, radius) = (params.cutoff_per_m, params.standstill_radius_m);
    let v_pid = bev_batch::driver::domain::fallback_target(&v_pid, ratio, accel, onset, cutoff, radius);
    assert_eq!(v_pid, bev_batch::driver::domain::fallback_target(&col(&guarded, "v_pid_mps"), ratio, accel, onset, 0.05, radius));
    let mut replaced = 0;
    for k in 0..v.len() {
        let near = (k.saturating_sub(60)..(k + 60).min(v.len())).any(|j| m[j]);
        if m[k] {
            assert!((v[k] - v_pid[k]).abs() < 1e-12, "metre {k} is beyond: the PID's speed × the cruise ratio, the driver's acceleration");
            replaced += (v_model[k] != v_pid[k]) as usize;
        } else if !near {
            assert_eq!(v[k], v_model[k], "metre {k} is far from the marked stretches: the model's");
        }
    }
    assert!(replaced > 0, "the PID's speed differs from the model's somewhere it was replaced");
    assert_ne!(s_guarded.wh_per_km, s_kept.wh_per_km);
}

#[test]
fn an_ensemble_runs_its_members_beside_the_model_and_refuses_another_drivers_model() {
    use bev_batch::frames::Insight;
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).display().to_string();
    let run = |ensemble: &str, runs_it: bool| {
        let dir = tempfile::tempdir().unwrap();
        let drivers = format!("  - {{id: calm, model: {root}/models/sumo_calm.onnx, ensemble: [{ensemble}]}}");
        let path = pipeline_yaml(dir.path(), &drivers, &format!("ensemble: {runs_it}"));
        let mut text = std::fs::read_to_string(&path).unwrap();
        text.push_str(&format!("  - {{id: unc, type: uncertainty, after: [e_pred], draws: 20, ensemble: {runs_it}}}\n"));
        std::fs::write(&path, text).unwrap();
        let p = bev_batch::config::load_pipeline(&path).unwrap();
        (bev_batch::pipeline::run(&p, &bev_batch::pipeline::RunOptions { jobs: Some(2), ..Default::default() }), dir)
    };
    let summary = |r: &bev_batch::pipeline::RunReport| {
        r.rows.iter().find(|x| x.profile.as_deref() == Some("predicted")).and_then(|x| x.summary.clone()).unwrap()
    };
    let member = format!("{root}/models/sumo_calm.r1.onnx");
    let (with, _d1) = run(&member, true);
    let with = summary(&with.unwrap());
    // The model's own profile is the point estimate; the members only spread the draws.
    let (own, _d2) = run(&format!("{root}/models/sumo_calm.onnx"), true);
    let own = summary(&own.unwrap());
    assert_eq!(with.wh_per_km, own.wh_per_km);
    assert_eq!(with.insights[&Insight::ModelMembersN], 2.0);
    assert_eq!(own.insights[&Insight::WhPerKmModelSd], 0.0, "a model and itself do not differ");
    let sd = with.insights[&Insight::WhPerKmModelSd];
    assert!(sd > 0.01 && sd < 20.0, "two restarts of the calm driver differ a little: s.d. {sd} Wh/km");
    // A model of another driver is not an ensemble member: refused before any route runs, naming it.
    let (wrong, _d3) = run(&format!("{root}/models/sumo_aggressive.onnx"), true);
    let e = format!("{:?}", wrong.expect_err("refused"));
    assert!(e.contains("sumo_aggressive.onnx") && e.contains("driver `aggressive`"), "{e}");
}

#[test]
fn an_eco_delta_against_a_reference_driver_is_the_difference_of_their_profiles() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).display().to_string();
    let dir = tempfile::tempdir().unwrap();
    let drivers =
        format!("  - {{id: calm, model: {root}/models/sumo_calm.onnx}}\n  - {{id: aggressive, model: {root}/models/sumo_aggressive.onnx}}");
    // The models' own signals: with drawn stops one route is one draw per
    // signal, and calm may meet more red lights than aggressive there.
    let path = pipeline_yaml(dir.path(), &drivers, "reference_driver: calm, stops: model");
    let mut text = std::fs::read_to_string(&path).unwrap();
    text.push_str("  - {id: k_ref, type: kinematics, after: [driver], profile: reference_driver}\n");
    text.push_str("  - {id: e_ref, type: energy, after: [k_ref], profile: reference_driver}\n");
    text.push_str("  - {id: eco, type: eco, after: [e_pred, e_ref], reference: reference_driver}\n");
    std::fs::write(&path, text).unwrap();
    let p = bev_batch::config::load_pipeline(&path).unwrap();
    let rep = bev_batch::pipeline::run(&p, &bev_batch::pipeline::RunOptions::default()).unwrap();
    assert_eq!(rep.items_failed, 0, "{:?}", rep.rows);
    let row = |d: &str, prof: &str| {
        rep.rows.iter().find(|r| r.driver_id == d && r.profile.as_deref() == Some(prof)).and_then(|r| r.summary.clone()).unwrap()
    };
    let (calm, aggressive) = (row("calm", "predicted"), row("aggressive", "predicted"));
    // Every driver's item carries the calm driver's profile, evaluated on its vehicle.
    assert_eq!(row("aggressive", "reference_driver").wh_per_km, calm.wh_per_km);
    assert_eq!(calm.eco_delta_wh_per_km, Some(0.0), "the reference driver against itself");
    let delta = aggressive.eco_delta_wh_per_km.unwrap();
    assert!((delta - (aggressive.wh_per_km.unwrap() - calm.wh_per_km.unwrap())).abs() < 1e-9, "{delta}");
    assert!(delta > 0.0, "the aggressive driver uses more than the calm one: {delta} Wh/km");
}

#[test]
fn the_engine_runs_both_profiles_for_each_driver_and_writes_predictions() {
    use polars::prelude::*;
    let dir = tempfile::tempdir().unwrap();
    let p = bev_batch::config::load_pipeline(&pipeline(dir.path())).unwrap();
    let rep = bev_batch::pipeline::run(&p, &bev_batch::pipeline::RunOptions::default()).unwrap();
    assert_eq!(rep.items_failed, 0, "{:?}", rep.rows);
    assert_eq!(rep.valhalla_requests, 0);
    assert_eq!(rep.rows.len(), 4, "2 drivers × (pid, predicted)");
    let out = dir.path().join("out");
    let read = |f: &str| ParquetReader::new(std::fs::File::open(out.join(f)).unwrap()).finish().unwrap();
    let col = |df: &DataFrame, c: &str| df.column(c).unwrap().f64().unwrap().into_no_null_iter().collect::<Vec<f64>>();
    let hold = read("predictions/urban_helsinki+hold.parquet");
    let (v_pid, v_st) = (col(&hold, "v_pid_mps"), col(&hold, "v_stitched_mps"));
    for j in 51..v_pid.len() {
        let start = 50 + (j - 51) / 10 * 10;
        assert!((v_st[j] - v_pid[start]).abs() < 1e-5, "metre {j}");
    }
    let paper = read("predictions/urban_helsinki+paper.parquet");
    for c in ["v_pred_mps", "a_pred_mps2", "time_s"] {
        assert!(col(&paper, c).iter().all(|v| v.is_finite()), "{c}");
    }
    let t = col(&paper, "time_s");
    assert!(t.windows(2).all(|w| w[1] > w[0]), "time base strictly increases");
    // The trajectory carries both profiles, and the predicted one is the model's.
    let traj = read("trajectories/urban_helsinki+paper+leaf.parquet");
    let prof = traj.column("profile").unwrap().str().unwrap().clone();
    let n_pred = (0..prof.len()).filter(|&i| prof.get(i) == Some("predicted")).count();
    assert_eq!(n_pred, paper.height());
    let whkm = |d: &str, prof: &str| {
        rep.rows
            .iter()
            .find(|r| r.driver_id == d && r.profile.as_deref() == Some(prof))
            .unwrap()
            .summary
            .as_ref()
            .unwrap()
            .wh_per_km
            .unwrap()
    };
    assert_eq!(whkm("paper", "pid"), whkm("hold", "pid"));
    assert_ne!(whkm("paper", "predicted"), whkm("hold", "predicted"));
}

#[test]
fn cli_model_prints_the_contract_or_why_not() {
    let bin = env!("CARGO_BIN_EXE_bev-batch");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let ok = std::process::Command::new(bin).arg("model").arg(root.join("models/brisk.onnx")).output().unwrap();
    let text = String::from_utf8_lossy(&ok.stdout);
    assert!(ok.status.success() && text.contains("driver `brisk` (analytic)") && text.contains("stride 10 m"), "{text}");
    let bad = std::process::Command::new(bin).arg("model").arg(fixture("bad_past_shape.onnx")).output().unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert_eq!(bad.status.code(), Some(1));
    assert!(err.contains("bad_past_shape.onnx") && err.contains("input `past`"), "{err}");
}

#[test]
fn predictions_do_not_depend_on_the_intra_op_thread_count() {
    let m1 = DriverModel::load(&fixture("paper_arch.onnx"), 1).unwrap();
    let m2 = DriverModel::load(&fixture("paper_arch.onnx"), 2).unwrap();
    let inputs = vec![Ok(route(&m1, |i| 9.0 + 2.0 * (i as f64 / 25.0).sin(), 900))];
    let (a, _) = predict_routes(&m1, &inputs, 256, 0.1, 15, Rollout::Pid, Seams::First);
    let (b, _) = predict_routes(&m2, &inputs, 256, 0.1, 15, Rollout::Pid, Seams::First);
    let (a, b) = (a[0].as_ref().unwrap(), b[0].as_ref().unwrap());
    let worst = a.v_pred_mps.iter().zip(&b.v_pred_mps).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    assert!(worst == 0.0, "1 vs 2 intra-op threads differ by {worst} m/s");
}

#[test]
fn a_model_failing_on_one_route_fails_that_route_alone() {
    // nan_probe returns NaN where a future grade is negative: only route 1 has one.
    let m = load("nan_probe.onnx");
    assert_eq!(m.contract.road_features, vec!["v_track_mps", "grade"]);
    let mk = |n: usize, bad_from: Option<usize>| RouteInputs {
        v_mps: (0..n).map(|i| 5.0 + (i % 40) as f64 * 0.1).collect(),
        a_mps2: vec![0.0; n],
        road: vec![vec![10.0; n], (0..n).map(|i| if bad_from.is_some_and(|b| i >= b) { -0.01 } else { 0.01 }).collect()],
    };
    let inputs = vec![Ok(mk(700, None)), Ok(mk(2500, Some(300))), Ok(mk(900, None))];
    let (out, stats) = predict_routes(&m, &inputs, 64, 0.1, 15, Rollout::Pid, Seams::First);
    let err = out[1].as_ref().unwrap_err();
    assert!(err.contains("non-finite") && err.contains("window at metre 200"), "{err}");
    // The others equal a run without the bad route.
    let clean = vec![inputs[0].clone(), inputs[2].clone()];
    let (ref_out, _) = predict_routes(&m, &clean, 64, 0.1, 15, Rollout::Pid, Seams::First);
    assert_eq!(out[0].as_ref().unwrap(), ref_out[0].as_ref().unwrap());
    assert_eq!(out[2].as_ref().unwrap(), ref_out[1].as_ref().unwrap());
    // Route 1's 245 windows after the failing batch are not sent again.
    assert!(stats.windows == 65 + 245 + 85 && stats.calls < 12, "{stats:?}");
}

#[test]
fn a_bad_model_stops_the_run_before_any_route_runs() {
    let dir = tempfile::tempdir().unwrap();
    let p = bev_batch::config::load_pipeline(&pipeline_with(dir.path(), "tests/fixtures/models/bad_scaler.onnx")).unwrap();
    let err = bev_batch::pipeline::run(&p, &bev_batch::pipeline::RunOptions::default()).unwrap_err().to_string();
    assert!(err.contains("bad_scaler.onnx") && err.contains("bev_batch.scaler.v_track_mps"), "{err}");
    let out = dir.path().join("out");
    assert!(!out.join("aggregates.parquet").exists() && !out.join("routes").exists(), "nothing may run");
}

/// Seeded inputs in [-2, 2] (standardized units) for `n` windows of `m`.
fn scaled_inputs(m: &DriverModel, n: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let c = &m.contract;
    let mut x = seed;
    let mut rnd = || {
        x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((x >> 33) as f64 / (1u64 << 31) as f64 * 4.0 - 2.0) as f32
    };
    let past = (0..n * (c.past_m + 1) * c.n_past()).map(|_| rnd()).collect();
    let fut = (0..n * c.future_m * c.n_road()).map(|_| rnd()).collect();
    (past, fut)
}

fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(f)
}

/// The native kernels against ONNX Runtime (the reference) on every shipped
/// learned model and the paper-architecture fixture: within 1e-5 in the
/// standardized output, or twice what moving every input by one ulp does
/// to ONNX Runtime's own output where a model is that sensitive, for
/// batches of 1, 7, 512 and 4096 windows on 1 and 2 threads; and the native
/// bits independent of the batch and the threads.
#[test]
fn native_kernels_match_onnx_runtime_on_the_shipped_models() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let files = [
        root.join("models/generic.onnx"),
        root.join("models/sumo_calm.onnx"),
        root.join("models/sumo_normal.onnx"),
        root.join("models/sumo_aggressive.onnx"),
        fixture("paper_arch.onnx"),
    ];
    for f in &files {
        let native = DriverModel::load_with(f, 1, Runtime::Native).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        let ort = DriverModel::load_with(f, 2, Runtime::Ort).unwrap();
        assert_eq!(native.runtime(), Runtime::Native);
        assert_eq!(ort.runtime(), Runtime::Ort);
        assert_eq!(DriverModel::load(f, 1).unwrap().runtime(), Runtime::Native, "auto picks native for {}", f.display());
        let (past, fut) = scaled_inputs(&native, 4096, 0xBEEF);
        let want = ort.predict(&past, &fut, 4096).unwrap();
        let all = in_pool(2, || native.predict(&past, &fut, 4096).unwrap());
        let worst = all.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        // What f32 rounding alone does to this model: ONNX Runtime on the
        // inputs moved by one unit in the last place. Through 151 LSTM steps
        // that grows with how sensitive the trained weights are.
        let ulp = |x: &[f32]| x.iter().map(|v| v * (1.0 + f32::EPSILON)).collect::<Vec<f32>>();
        let moved = ort.predict(&ulp(&past), &ulp(&fut), 4096).unwrap();
        let rounding = moved.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        eprintln!(
            "{}: native vs ONNX Runtime, largest difference {worst:e} over {} outputs (ONNX Runtime against itself on inputs 1 ulp away: {rounding:e})",
            f.display(),
            all.len()
        );
        let bound = 1e-5f32.max(2.0 * rounding);
        assert!(worst < bound, "{}: native vs ONNX Runtime differ by {worst} (1 ulp of input: {rounding})", f.display());
        let spread = want.iter().cloned().fold(f32::MIN, f32::max) - want.iter().cloned().fold(f32::MAX, f32::min);
        assert!(spread > 1e-2, "outputs should depend on the inputs (spread {spread})");
        let c = &native.contract;
        let (sp, sf, t) = ((c.past_m + 1) * c.n_past(), c.future_m * c.n_road(), c.future_m);
        for threads in [1, 2] {
            for (start, n) in [(0usize, 1usize), (1000, 7), (3000, 512), (0, 4096)] {
                let got = in_pool(threads, || {
                    native.predict(&past[start * sp..(start + n) * sp], &fut[start * sf..(start + n) * sf], n).unwrap()
                });
                assert_eq!(got, all[start * t..(start + n) * t], "{}: {n} windows from {start} on {threads} threads", f.display());
                if threads == 1 {
                    let o = ort.predict(&past[start * sp..(start + n) * sp], &fut[start * sf..(start + n) * sf], n).unwrap();
                    let w = got.iter().zip(&o).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                    assert!(w < bound, "{}: batch {n}: native vs ONNX Runtime differ by {w} (bound {bound})", f.display());
                }
            }
        }
    }
}

#[test]
fn runtime_choice_auto_native_ort() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // An analytic persona is not of the family: auto runs it on ONNX Runtime,
    // native refuses it and says why.
    let calm = root.join("models/calm.onnx");
    assert_eq!(DriverModel::load(&calm, 1).unwrap().runtime(), Runtime::Ort);
    let err = DriverModel::load_with(&calm, 1, Runtime::Native).unwrap_err().to_string();
    assert!(
        err.contains("calm.onnx") && err.contains("runtime `native` cannot run it") && err.contains("not the paper's architecture family"),
        "{err}"
    );
    assert_eq!(DriverModel::load_with(&fixture("paper_arch.onnx"), 1, Runtime::Ort).unwrap().runtime(), Runtime::Ort);
    // A contract violation in a model of the family is still a contract error.
    assert_eq!(load("hold_last.onnx").runtime(), Runtime::Ort);
}

/// The same route through the driver stage's batching on both runtimes.
#[test]
fn native_and_ort_give_the_same_route_profile() {
    let f = fixture("paper_arch.onnx");
    let native = DriverModel::load_with(&f, 1, Runtime::Native).unwrap();
    let ort = DriverModel::load_with(&f, 1, Runtime::Ort).unwrap();
    let inputs = vec![Ok(route(&native, |i| 9.0 + 2.0 * (i as f64 / 25.0).sin(), 1500)), Ok(route(&native, |_| 12.0, 333))];
    let (a, sa) = predict_routes(&native, &inputs, 100, 0.1, 15, Rollout::Pid, Seams::First);
    let (b, _) = predict_routes(&ort, &inputs, 100, 0.1, 15, Rollout::Pid, Seams::First);
    for (x, y) in a.iter().zip(&b) {
        let (x, y) = (x.as_ref().unwrap(), y.as_ref().unwrap());
        let worst = x.v_pred_mps.iter().zip(&y.v_pred_mps).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-4, "native vs ORT profile differ by {worst} m/s");
    }
    assert!(sa.windows > 0 && sa.calls >= 2);
}
