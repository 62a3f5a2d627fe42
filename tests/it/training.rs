//! Driver training end to end on a small fixture (tests/fixtures/trips: 8
//! SUMO trips × 2 personas at 1 Hz, and a CSV of one good and five broken
//! trips): ingest through a real Valhalla started on a free 127.0.0.1 port,
//! a few training steps on the native kernels, export to ONNX, the trainer
//! against ONNX Runtime on the same windows, the trainer's gradients against
//! the burn trainer it replaced, resume from a checkpoint, restarts,
//! fine-tuning from a base model, and the evaluation report.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use bev_batch::driver::contract::Contract;
use bev_batch::driver::{DriverModel, Runtime};
use bev_batch::training::{dataset, export};
use bev_batch::valhalla::build;
use bev_nn::{Arch, DriverNet};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}
fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_bev-batch"))
}

/// The tiles `just tiles` builds (`just test` makes them first).
fn tiles() -> PathBuf {
    let t = root().join("data/valhalla/helsinki");
    assert!(build::read_dataset(&t).is_ok(), "no tiles in {}: run `just tiles`", t.display());
    t
}

/// A pipeline for ingest / evaluate in `dir` (drivers given as YAML lines).
fn pipeline(dir: &Path, drivers: &str) -> PathBuf {
    std::fs::write(dir.join("r.geojson"), std::fs::read_to_string(root().join("data/routes/urban_helsinki.geojson")).unwrap()).unwrap();
    let yaml = format!(
        r#"
sources:
  - {{id: r, type: geojson, path: r.geojson}}
{drivers}
vehicles:
  - {{id: leaf, preset: nissan_leaf_2016}}
valhalla:
  tiles: {}
  timeout_s: 30
  retries: 1
cache: cache
output: {{dir: out}}
stages:
  - {{id: features, type: features}}
  - {{id: reference, type: reference, after: [features]}}
  - {{id: pid, type: pid, after: [reference], h_s: 0.01}}
  - {{id: kinematics, type: kinematics, after: [pid], profile: pid}}
  - {{id: energy, type: energy, after: [kinematics], profile: pid}}
{}"#,
        tiles().display(),
        if drivers.is_empty() { "" } else { "  - {id: driver, type: driver, after: [pid]}\n" }
    );
    std::fs::write(dir.join("p.yaml"), yaml).unwrap();
    dir.join("p.yaml")
}

fn run(args: &[&str]) -> (bool, String, String) {
    let o = Command::new(bin()).args(args).output().unwrap();
    (o.status.success(), String::from_utf8_lossy(&o.stdout).into(), String::from_utf8_lossy(&o.stderr).into())
}

/// The fixture ingested once (shared by the tests below).
fn ingested() -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("training-ingest");
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let p = pipeline(&dir, "");
        let fx = root().join("tests/fixtures/trips");
        let calm = format!("calm={}", fx.join("calm.fcd.parquet").display());
        let aggr = format!("aggressive={}", fx.join("aggressive.fcd.parquet").display());
        let csv = fx.join("recorded.csv").display().to_string();
        let out = dir.join("data");
        let (ok, so, se) = run(&["ingest", p.to_str().unwrap(), "--trips", &calm, &aggr, &csv, "--out", out.to_str().unwrap()]);
        assert!(ok, "ingest failed:\n{so}\n{se}");
        out
    })
    .clone()
}

#[test]
fn ingest_accepts_sumo_trips_and_rejects_broken_ones_with_reasons() {
    let out = ingested();
    let report = std::fs::read_to_string(out.join("trips.csv")).unwrap();
    let line = |trip: &str| {
        report.lines().find(|l| l.contains(&format!("\"{trip}\""))).unwrap_or_else(|| panic!("{trip} not in\n{report}")).to_string()
    };
    for (trip, why) in [
        ("nan_speed", "speed must be finite"),
        ("too_short", "12 m driven; a trip needs at least 200 m"),
        ("speed_scaled", "the match does not follow the trace"),
        ("off_map", "stage `features`"),
    ] {
        let l = line(trip);
        assert!(l.contains("rejected") && l.contains(why), "{trip}: expected rejection `{why}`:\n{l}");
    }
    assert!(line("good").contains("accepted"), "{}", line("good"));
    // A minute without a sample after 30 s: the trip is split there, the
    // 12 m before it left out, the rest kept as a piece of its own.
    let gap = line("gap");
    assert!(gap.contains(",accepted,") && gap.contains("a piece needs at least 200 m"), "{gap}");
    let accepted = report.lines().filter(|l| l.contains(",accepted,")).count();
    assert!(accepted >= 15, "at least 15 of the 17 good trips should match:\n{report}");
    // Splits are by route: a trip id has one split for every driver.
    let trips = dataset::load(&[out.join("calm.parquet"), out.join("aggressive.parquet")]).unwrap();
    for t in &trips {
        for u in &trips {
            if t.trip == u.trip {
                assert_eq!(t.split, u.split, "{} split differs between drivers", t.trip);
            }
        }
        // The recorded speed sits on the grid: same length, stops at the start and end.
        assert_eq!(t.v_true_mps.len(), t.item.f64s("grid", "distance_m").unwrap().len());
        // (The matched route may begin a few metres after the parked car.)
        // Pieces of a split trip start wherever the split was.
        assert!(t.trip.contains('#') || t.v_true_mps[0] < 3.0, "{}: starts from standstill: {:?}", t.trip, &t.v_true_mps[..5]);
        let vmax = t.v_true_mps.iter().cloned().fold(0.0, f64::max);
        assert!(vmax > 5.0 && vmax < 20.0, "{}: top speed {vmax}", t.trip);
    }
    let alice = dataset::load(&[out.join("alice.parquet")]).unwrap();
    assert!(alice.iter().all(|t| t.trip != "gap"), "the gap trip is not kept whole");
    let gap = alice.iter().find(|t| t.trip == "gap#1").expect("the piece after the gap is kept");
    let t0 = gap.item.f64s("grid", "time_true_s").unwrap()[0];
    assert!(t0 >= 90.0, "the piece starts after the gap (t = 29–90 s): {t0}");
    let splits: std::collections::BTreeSet<_> = trips.iter().map(|t| format!("{:?}", t.split)).collect();
    assert_eq!(splits.len(), 3, "train, validation and test: {splits:?}");
    // The aggressive persona drives faster than the calm one on the same routes.
    let mean = |d: &str| {
        let v: Vec<f64> = trips.iter().filter(|t| t.driver == d).flat_map(|t| t.v_true_mps.clone()).collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    assert!(mean("aggressive") > mean("calm") * 1.1, "calm {} aggressive {}", mean("calm"), mean("aggressive"));
}

/// The trainer's forward pass and ONNX Runtime on the exported file agree,
/// for both feature sets, with and without the cell-state path (c^D).
#[test]
fn exported_model_matches_the_trainer_within_1e_5() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("training-agree");
    std::fs::create_dir_all(&dir).unwrap();
    let mut outputs = Vec::new();
    for (set, cell_path) in [(dataset::FeatureSet::Base, false), (dataset::FeatureSet::Base, true), (dataset::FeatureSet::Paper, true)] {
        let what = format!("{} features, cell path {cell_path}", set.label());
        let road = set.names();
        let net = DriverNet::init(Arch::paper(road.len()).with_cell_path(cell_path), 11);
        assert_eq!(net.arch.cell_path, cell_path);
        let mut c = dataset::fit_contract("agree", &road, &[]);
        c.training = "{}".into();
        let meta = dataset::contract_metadata(&c);
        let path = dir.join(format!("agree-{}-{cell_path}.onnx", set.label()));
        export::write(&path, &export::to_onnx(&net, c.past_m + 1, c.future_m, &meta)).unwrap();
        let ort = DriverModel::load_with(&path, 1, Runtime::Ort).unwrap();
        assert_eq!(Contract::from_metadata(&meta.into_iter().collect()).unwrap().road_features, road);
        // Realistic scaled inputs: 5 windows of random values in [-2, 2].
        let n = 5;
        let (pp, fp) = ((c.past_m + 1) * c.n_past(), c.future_m * c.n_road());
        let mut x = 0x1234_5678u64;
        let mut rnd = || {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((x >> 33) as f64 / (1u64 << 31) as f64 * 4.0 - 2.0) as f32
        };
        let past: Vec<f32> = (0..n * pp).map(|_| rnd()).collect();
        let fut: Vec<f32> = (0..n * fp).map(|_| rnd()).collect();
        let want = ort.predict(&past, &fut, n).unwrap();
        let got = net.predict(&past, &fut, n, c.past_m + 1, c.future_m, 4);
        assert_eq!(got.len(), want.len());
        let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        eprintln!("{what}: trainer vs ONNX Runtime: largest difference {worst:e} over {} outputs", got.len());
        assert!(worst < 1e-5, "{what}: trainer vs ONNX Runtime: largest difference {worst}");
        let spread = want.iter().cloned().fold(f32::MIN, f32::max) - want.iter().cloned().fold(f32::MAX, f32::min);
        assert!(spread > 1e-3, "{what}: outputs should depend on the inputs (spread {spread})");
        // And back: the weights read from the ONNX file give the same bits,
        // on the native engine too (the graph is recognised, c^D included).
        let back = export::from_onnx(&path).unwrap();
        assert_eq!(back.arch.cell_path, cell_path, "{what}");
        assert_eq!(back.predict(&past, &fut, n, c.past_m + 1, c.future_m, 4), got);
        let native = DriverModel::load_with(&path, 1, Runtime::Native).unwrap();
        assert_eq!(native.predict(&past, &fut, n).unwrap(), got, "{what}: native engine");
        outputs.push(got);
    }
    // Same seed, same base features: the c^D path changes the output.
    assert_ne!(outputs[0], outputs[1], "the cell-state path changed nothing");
}

/// The LCG inputs `tests/burn_reference.rs` fed the burn trainer (commit
/// 982e19a, the last with burn in the tree): past, future, target.
fn lcg_inputs(n: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut x = 0x00C0_FFEEu64;
    let mut rnd = || {
        x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((x >> 33) as f64 / (1u64 << 31) as f64 * 4.0 - 2.0) as f32
    };
    let past = (0..n * 51 * 16).map(|_| rnd()).collect();
    let fut = (0..n * 100 * 14).map(|_| rnd()).collect();
    let tgt = (0..n * 100).map(|_| rnd()).collect();
    (past, fut, tgt)
}

/// The native trainer's loss and gradients against the burn trainer's on
/// the same weights (`tests/fixtures/nn/burn_generic.onnx`, the generic model
/// burn trained) and batch, frozen in `tests/fixtures/nn/burn_reference.bin`:
/// within 1e-4.
#[test]
fn gradients_match_the_burn_trainer_within_1e_4() {
    let b = std::fs::read(root().join("tests/fixtures/nn/burn_reference.bin")).unwrap();
    assert_eq!(&b[..8], b"BEVGRAD1");
    let n = u64::from_le_bytes(b[8..16].try_into().unwrap()) as usize;
    let loss_burn = f64::from_le_bytes(b[16..24].try_into().unwrap());
    let len = u64::from_le_bytes(b[24..32].try_into().unwrap()) as usize;
    let g_burn: Vec<f32> = b[32..].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    assert_eq!(g_burn.len(), len);
    let net = export::from_onnx(&root().join("tests/fixtures/nn/burn_generic.onnx")).unwrap();
    assert_eq!(net.p.len(), len, "the same parameter layout");
    let (past, fut, tgt) = lcg_inputs(n);
    let mut tape = net.forward_tape(&past, &fut, n, 51, 100, None);
    let (sum, dout) = bev_nn::net::mse_grad(&tape.out, &tgt, n * 100);
    let loss = sum / (n * 100) as f64;
    let mut g = vec![0f32; len];
    net.backward(&mut tape, &past, &fut, &dout, &mut g);
    assert!((loss - loss_burn).abs() < 1e-4, "loss {loss} vs burn {loss_burn}");
    let worst = g.iter().zip(&g_burn).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    let scale = g_burn.iter().map(|x| x.abs()).fold(0f32, f32::max);
    eprintln!("native vs burn: loss {loss:.6} vs {loss_burn:.6}; largest gradient difference {worst:e} (largest gradient {scale:e})");
    assert!(worst < 1e-4, "gradients differ from burn's by up to {worst}");
    assert!(scale > 1e-3, "the reference gradients are not trivially zero");
}

#[test]
fn tiny_training_exports_a_contract_model_resumes_and_fine_tunes() {
    let data = ingested();
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("training-tiny");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("tiny.onnx");
    let ck = dir.join("ck");
    let common = ["--batch", "8", "--windows-per-epoch", "16", "--val-windows", "16", "--quiet", "--checkpoint-dir", ck.to_str().unwrap()];
    let d = data.to_str().unwrap();
    let mut args = vec!["train", "--data", d, "--out", out.to_str().unwrap(), "--epochs", "2", "--patience", "5"];
    args.extend(common);
    let (ok, so, se) = run(&args);
    assert!(ok, "train failed:\n{so}\n{se}");
    assert!(se.contains("epoch 1/2") && se.contains("epoch 2/2"), "a loss line per epoch:\n{se}");
    // The model is a contract model the engine accepts, with its training summary.
    let (ok, so, se) = run(&["model", out.to_str().unwrap()]);
    assert!(ok, "bev-batch model refused the trained model:\n{so}\n{se}");
    let meta = export::metadata(&out).unwrap();
    // The drivers' cruise ratio, learned from the same training trips.
    let ratio: f64 = meta.get("bev_batch.cruise_ratio").expect("train writes bev_batch.cruise_ratio").parse().unwrap();
    assert!(ratio > 0.7 && ratio < 1.3, "calm and aggressive together cruise near the limit: {ratio}");
    assert!(so.contains(&format!("cruise ratio: {ratio:.3}")), "{so}");
    // The training range of the speed inputs, and `bev-batch model` shows it.
    let range: std::collections::BTreeMap<String, f64> =
        serde_json::from_str(meta.get("bev_batch.training_max").expect("train writes bev_batch.training_max")).unwrap();
    let lim = range["speed_limit_kph"];
    assert!((30.0..=60.0).contains(&lim), "the fixtures' limits: {range:?}");
    assert!(so.contains("training range: ") && so.contains(&format!("speed_limit_kph ≤ {lim:.1}")), "{so}");
    // The rollout chosen on the validation trips, with both errors: the
    // lower one's, and `bev-batch model` says which.
    let r: serde_json::Value = serde_json::from_str(meta.get("bev_batch.rollout").expect("train writes bev_batch.rollout")).unwrap();
    let (pid, ar) = (r["mae_pid_kph"].as_f64().unwrap(), r["mae_autoregressive_kph"].as_f64().unwrap());
    assert!(pid.is_finite() && ar.is_finite() && pid != ar, "{r}");
    let chosen = if ar < pid { "autoregressive" } else { "pid" };
    assert_eq!(r["chosen"], chosen, "{r}");
    assert!(r["trips"].as_u64().unwrap() > 0, "{r}");
    assert!(so.contains(&format!("rollout: `{chosen}` for `rollout: auto`")), "{so}");
    let summary: serde_json::Value = serde_json::from_str(&meta["bev_batch.training"]).unwrap();
    assert_eq!(summary["epochs_run"], 2);
    let drivers = summary["drivers"].as_array().unwrap();
    assert!(drivers.contains(&"calm".into()) && drivers.contains(&"aggressive".into()), "{drivers:?}");
    assert!(summary["best_val_loss"].as_f64().unwrap().is_finite());
    assert_eq!(summary["val_loss"].as_array().unwrap().len(), 2);
    // Resume: 2 more epochs continue from the checkpoint (epoch 3 and 4).
    let mut args = vec!["train", "--data", d, "--out", out.to_str().unwrap(), "--epochs", "4", "--patience", "5", "--resume"];
    args.extend(common);
    let (ok, so, se) = run(&args);
    assert!(ok, "resume failed:\n{so}\n{se}");
    assert!(se.contains("resuming restart 0 after epoch 2") && se.contains("epoch 3/4") && !se.contains("epoch 1/4"), "{se}");
    let summary: serde_json::Value = serde_json::from_str(&export::metadata(&out).unwrap()["bev_batch.training"]).unwrap();
    assert_eq!(summary["epochs_run"], 4);
    assert_eq!(summary["train_loss"].as_array().unwrap().len(), 4, "the resumed run keeps the first epochs' history");
    // A checkpoint of other settings is refused, not silently mixed.
    let mut args = vec!["train", "--data", d, "--out", out.to_str().unwrap(), "--epochs", "5", "--resume", "--lr", "0.01"];
    args.extend(common);
    let (ok, _, se) = run(&args);
    assert!(!ok && se.contains("other data or settings"), "{se}");
    // Restarts: two trainings from two seeds, the better one kept.
    let two = dir.join("two.onnx");
    let mut args = vec!["train", "--data", d, "--out", two.to_str().unwrap(), "--epochs", "1", "--restarts", "2"];
    args.extend(["--batch", "8", "--windows-per-epoch", "16", "--val-windows", "16", "--quiet"]);
    let ck3 = dir.join("ck3");
    args.extend(["--checkpoint-dir", ck3.to_str().unwrap()]);
    let (ok, so, se) = run(&args);
    assert!(ok && se.contains("restart 2/2"), "restarts failed:\n{so}\n{se}");
    let s2: serde_json::Value = serde_json::from_str(&export::metadata(&two).unwrap()["bev_batch.training"]).unwrap();
    let losses: Vec<f64> = s2["restart_val_loss"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!(losses.len(), 2);
    assert_ne!(losses[0], losses[1], "restarts use different seeds");
    let kept = s2["best_restart"].as_u64().unwrap() as usize;
    assert_eq!(s2["best_val_loss"].as_f64().unwrap(), losses[kept]);
    assert!(losses[kept] <= losses[1 - kept]);
    assert!(s2["windows_per_s"].as_f64().unwrap() > 0.0);
    // --lr-decay: every epoch that does not beat the best so far halves the
    // rate of the epochs after it, across a resume too; a factor outside
    // (0, 1] is refused naming the flag.
    let dec = dir.join("decay.onnx");
    let ck4 = dir.join("ck4");
    let decay_run = |epochs: &str, resume: bool| {
        let mut args = vec!["train", "--data", d, "--out", dec.to_str().unwrap(), "--epochs", epochs, "--patience", "9"];
        args.extend(["--lr", "0.05", "--lr-decay", "0.5", "--batch", "8", "--windows-per-epoch", "16", "--val-windows", "16", "--quiet"]);
        args.extend(["--checkpoint-dir", ck4.to_str().unwrap()]);
        if resume {
            args.push("--resume");
        }
        let (ok, so, se) = run(&args);
        assert!(ok, "train --lr-decay failed:\n{so}\n{se}");
        serde_json::from_str::<serde_json::Value>(&export::metadata(&dec).unwrap()["bev_batch.training"]).unwrap()
    };
    decay_run("3", false);
    let sd = decay_run("6", true);
    let vals: Vec<f64> = sd["val_loss"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!(vals.len(), 6);
    let mut best = f64::INFINITY;
    let (mut bad, mut first_bad) = (0, None);
    for (i, &v) in vals.iter().enumerate() {
        if v < best {
            best = v;
        } else {
            bad += 1;
            first_bad = first_bad.or(Some(i));
        }
    }
    assert!(bad > 0, "a rate of 0.05 on 16 windows has epochs that do not improve: {vals:?}");
    assert_eq!(sd["lr_decay"], 0.5);
    let want = 0.05 * 0.5f64.powi(bad);
    assert!((sd["lr_last"].as_f64().unwrap() - want).abs() < 1e-12 * want, "{bad} epochs without improvement: {sd}");
    let (ok, _, se) = run(&["train", "--data", d, "--out", dec.to_str().unwrap(), "--lr-decay", "0", "--quiet"]);
    assert!(!ok && se.contains("--lr-decay 0") && se.contains("(0, 1]"), "{se}");
    // --lr-min: the same run stops at its first epoch without improvement
    // (the halved rate is below the floor), its epochs until then the same.
    let floor = dir.join("floor.onnx");
    let mut args = vec!["train", "--data", d, "--out", floor.to_str().unwrap(), "--epochs", "9", "--patience", "9"];
    args.extend(["--lr", "0.05", "--lr-decay", "0.5", "--lr-min", "0.03", "--batch", "8", "--windows-per-epoch", "16"]);
    let ck5 = dir.join("ck5");
    args.extend(["--val-windows", "16", "--quiet", "--checkpoint-dir", ck5.to_str().unwrap()]);
    let (ok, so, se) = run(&args);
    assert!(ok, "train --lr-min failed:\n{so}\n{se}");
    let sf: serde_json::Value = serde_json::from_str(&export::metadata(&floor).unwrap()["bev_batch.training"]).unwrap();
    let first_bad = first_bad.expect("an epoch without improvement");
    let fv: Vec<f64> = sf["val_loss"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!(fv, vals[..=first_bad], "{sf}");
    assert!(sf["stopped"].as_str().unwrap().contains("below --lr-min"), "{sf}");
    assert_eq!(sf["lr_min"], 0.03);
    for (extra, want) in [(&["--lr-min", "0.01"][..], "--lr-decay below 1"), (&["--lr-decay", "0.5", "--lr-min", "0.2"], "below --lr 0.05")]
    {
        let mut args = vec!["train", "--data", d, "--out", floor.to_str().unwrap(), "--lr", "0.05", "--quiet"];
        args.extend(extra);
        let (ok, _, se) = run(&args);
        assert!(!ok && se.contains("--lr-min") && se.contains(want), "{extra:?}: {se}");
    }
    // Fine-tuning from the model: epoch 0's validation loss is the base model's, not a random one's.
    // One epoch of 16 windows of calm's from `init` into `to`.
    let fine_tune = |init: &Path, to: &Path, ck: &Path| {
        let (init, to, ck) = (init.to_str().unwrap(), to.to_str().unwrap(), ck.to_str().unwrap());
        let mut args = vec!["train", "--data", d, "--drivers", "calm", "--init", init, "--out", to, "--epochs", "1", "--batch", "8"];
        args.extend(["--windows-per-epoch", "16", "--val-windows", "16", "--quiet", "--checkpoint-dir", ck]);
        run(&args)
    };
    let tuned = dir.join("calm_tuned.onnx");
    let (ok, so, se) = fine_tune(&out, &tuned, &dir.join("ck2"));
    assert!(ok, "fine-tuning failed:\n{so}\n{se}");
    let tuned_meta = export::metadata(&tuned).unwrap();
    let scaler = |m: &std::collections::BTreeMap<String, String>| -> std::collections::BTreeMap<String, Vec<f64>> {
        serde_json::from_str(&m["bev_batch.scaler"]).unwrap()
    };
    let (a, b) = (scaler(&tuned_meta), scaler(&meta));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, v) in &a {
        assert!(v.iter().zip(&b[k]).all(|(x, y)| (x - y).abs() < 1e-9), "fine-tuning keeps the base model's scaler: {k}");
    }
    assert!(tuned_meta["bev_batch.kind"].contains("fine-tuned"));
    // Its stops: calm's own, shrunk towards the base model's (few trips,
    // few signals); `bev-batch stops --prior` learns the same into a copy,
    // and without the prior, calm's own.
    let stops_of = |m: &Path| DriverModel::load(m, 1).unwrap().contract.stops.unwrap();
    // Equal but for the last digit the model's JSON keeps.
    let same = |a: &bev_batch::driver::stops::StopBehaviour, b: &bev_batch::driver::stops::StopBehaviour| {
        let ramp = |x: Option<f64>| x.unwrap_or(-1.0);
        a.signals == b.signals
            && [
                (a.stop_share, b.stop_share),
                (a.decel_mps2, b.decel_mps2),
                (a.accel_mps2, b.accel_mps2),
                (a.dwell_s, b.dwell_s),
                (ramp(a.brake_onset_s), ramp(b.brake_onset_s)),
                (ramp(a.pull_taper_s), ramp(b.pull_taper_s)),
                (ramp(a.brake_peak_mps2), ramp(b.brake_peak_mps2)),
                (ramp(a.brake_ease_mps), ramp(b.brake_ease_mps)),
                (ramp(a.decel_log_sd), ramp(b.decel_log_sd)),
                (ramp(a.accel_log_sd), ramp(b.accel_log_sd)),
            ]
            .iter()
            .all(|(x, y)| (x - y).abs() <= 1e-12 * x.abs().max(1.0))
    };
    let calm_train: Vec<dataset::Trip> =
        dataset::load(&[data.join("calm.parquet")]).unwrap().into_iter().filter(|t| t.split == dataset::Split::Train).collect();
    let own = dataset::learn_stops(&calm_train.iter().collect::<Vec<_>>(), 0.1).unwrap().unwrap();
    // How long calm's braking builds up and its pulling away tapers, read
    // off the trips' recorded time (`driver::ramps`); the models hold them.
    let ramps = |b: &bev_batch::driver::stops::StopBehaviour| (b.brake_onset_s.unwrap_or(0.0), b.pull_taper_s.unwrap_or(0.0));
    assert!(ramps(&own).0 > 0.5 && ramps(&own).0 < 10.0 && ramps(&own).1 > 0.5 && ramps(&own).1 < 30.0, "{own:?}");
    let (prior, shrunk) = (stops_of(&out), stops_of(&tuned));
    assert!(ramps(&prior).0 > 0.0 && ramps(&shrunk).0 > 0.0, "{prior:?} {shrunk:?}");
    assert!(same(&shrunk, &bev_batch::driver::stops::with_prior(Some(own.clone()), Some(&prior)).unwrap()), "{shrunk:?}");
    assert!(own.stop_share != prior.stop_share && shrunk.stop_share != own.stop_share, "{own:?} {prior:?}");
    let relearned = dir.join("calm_relearned.onnx");
    std::fs::copy(&tuned, &relearned).unwrap();
    let (ok, so, se) = run(&["stops", relearned.to_str().unwrap(), "--data", d, "--drivers", "calm", "--prior", out.to_str().unwrap()]);
    assert!(ok, "{so}\n{se}");
    assert!(same(&stops_of(&relearned), &shrunk), "{:?}", stops_of(&relearned));
    // The dip rate, fitted on calm's validation trips (not the training
    // trips the model was fitted to) with the tuned model's own pass
    // profile: the mean stop probability over their signals is the share;
    // `bev-batch stops` fits the same, and `bev-batch model` shows it.
    let calm_val: Vec<dataset::Trip> =
        dataset::load(&[data.join("calm.parquet")]).unwrap().into_iter().filter(|t| t.split == dataset::Split::Validation).collect();
    let tuned_model = DriverModel::load(&tuned, 1).unwrap();
    let dips = bev_batch::training::signal_rate::dips_of(&tuned_model, &calm_val.iter().collect::<Vec<_>>());
    let train_dips = bev_batch::training::signal_rate::dips_of(&tuned_model, &calm_train.iter().collect::<Vec<_>>());
    assert!(!train_dips.is_empty() && train_dips != dips, "{} training dips, {} validation dips", train_dips.len(), dips.len());
    let mean_at = |rate: f64| dips.iter().map(|d| 1.0 - (-rate * d).exp()).sum::<f64>() / dips.len() as f64;
    let rate = shrunk.dip_rate.expect("train fits the dip rate");
    assert!(!dips.is_empty() && (mean_at(rate) - shrunk.stop_share).abs() < 1e-6, "{rate} over {} dips: {}", dips.len(), mean_at(rate));
    let again = stops_of(&relearned).dip_rate.expect("`bev-batch stops` fits the dip rate");
    assert!((again - rate).abs() <= 1e-9 * rate, "{again} vs {rate}");
    assert!(so.contains(&format!("dip rate {rate:.3}")), "{so}");
    let (ok, so, se) = run(&["stops", relearned.to_str().unwrap(), "--data", d, "--drivers", "calm"]);
    assert!(ok, "{so}\n{se}");
    assert!(same(&stops_of(&relearned), &own), "{:?}", stops_of(&relearned));
    let own_rate = stops_of(&relearned).dip_rate.unwrap();
    assert!((mean_at(own_rate) - own.stop_share).abs() < 1e-6 && own_rate != rate, "{own_rate} vs {rate}");
    // The restart's best is the base model's loss until an epoch beats it.
    let ts: serde_json::Value = serde_json::from_str(&tuned_meta["bev_batch.training"]).unwrap();
    let r0 = ts["restart_val_loss"][0].as_f64().unwrap();
    assert!(r0 > 0.0 && r0 == ts["best_val_loss"].as_f64().unwrap(), "{ts}");
    // Refusing to fine-tune from a model of another architecture.
    let (ok, _, se) = run(&[
        "train",
        "--data",
        d,
        "--init",
        root().join("models/calm.onnx").to_str().unwrap(),
        "--out",
        dir.join("x.onnx").to_str().unwrap(),
        "--epochs",
        "1",
        "--quiet",
    ]);
    assert!(!ok && se.contains("models/calm.onnx"), "{se}");

    // The paper's full model: its feature set and the cell-state path.
    let paper = dir.join("paper.onnx");
    let ck4 = dir.join("ck4");
    let tiny = ["--epochs", "1", "--batch", "8", "--windows-per-epoch", "16", "--val-windows", "16", "--quiet", "--checkpoint-dir"];
    let mut args = vec!["train", "--data", d, "--out", paper.to_str().unwrap(), "--features", "paper", "--cell-path"];
    args.extend(tiny);
    args.push(ck4.to_str().unwrap());
    let (ok, so, se) = run(&args);
    assert!(ok, "training the paper's model failed:\n{so}\n{se}");
    let pm = export::metadata(&paper).unwrap();
    let ps: serde_json::Value = serde_json::from_str(&pm["bev_batch.training"]).unwrap();
    assert_eq!((ps["features"].as_str(), ps["cell_path"].as_bool()), (Some("paper"), Some(true)), "{ps}");
    let pc = Contract::from_metadata(&pm.clone().into_iter().collect()).unwrap();
    for f in dataset::PAPER_EXTRA {
        assert!(pc.road_features.iter().any(|x| x == f), "{f} is an input of the paper's model: {:?}", pc.road_features);
    }
    assert!(export::from_onnx(&paper).unwrap().arch.cell_path);
    assert_eq!(DriverModel::load(&paper, 1).unwrap().runtime(), Runtime::Native, "the c^D graph runs natively");
    let (ok, so, se) = run(&["model", paper.to_str().unwrap()]);
    assert!(ok && so.contains("with the cell-state path c^D") && so.contains("road_class"), "{so}\n{se}");
    // Fine-tuning it needs the same features and path; else a clear refusal.
    let y = dir.join("y.onnx");
    for (extra, says) in [(&["--features", "paper"][..], "cell-state path"), (&["--cell-path"][..], "--features base")] {
        let mut args = vec!["train", "--data", d, "--init", paper.to_str().unwrap(), "--out", y.to_str().unwrap()];
        args.extend(extra);
        args.extend(["--epochs", "1", "--quiet"]);
        let (ok, _, se) = run(&args);
        assert!(!ok && se.contains("paper.onnx") && se.contains(says), "{extra:?}: {se}");
    }
    let z = dir.join("z.onnx");
    let (ok, _, se) = run(&["train", "--data", d, "--out", z.to_str().unwrap(), "--features", "all"]);
    assert!(!ok && se.contains("expected base, paper or stops"), "{se}");
    // The stop/go input: learned from the traces' stops, drawn at inference.
    let stopsm = dir.join("stops.onnx");
    let mut args = vec!["train", "--data", d, "--out", stopsm.to_str().unwrap(), "--features", "stops", "--drivers", "calm"];
    args.extend(tiny);
    let ck5 = dir.join("ck5");
    args.push(ck5.to_str().unwrap());
    let (ok, so, se) = run(&args);
    assert!(ok, "training with the stop input failed:\n{so}\n{se}");
    let sm = DriverModel::load(&stopsm, 1).unwrap();
    let sc = sm.contract.clone();
    assert!(sc.road_features.iter().any(|f| f == "signal_stop") && sc.stops.is_some(), "{:?}", sc.road_features);
    // At inference the input is 1 exactly near the signals the stage's draws
    // stop at (the stops `draw_stops` brakes the profile to 0 at), and with
    // `stops: model` a pass (0) everywhere.
    use bev_batch::stages::driver::{draw_stops, signal_stop, DriverParams, StopsMode};
    let trips = dataset::load(&[data.join("calm.parquet")]).unwrap();
    let with_signals: Vec<_> = trips.iter().filter(|t| t.item.bools("grid", "traffic_signal").unwrap().iter().any(|&b| b)).collect();
    assert!(!with_signals.is_empty());
    let (mut stopped_somewhere, mut passed_somewhere) = (false, false);
    for t in with_signals {
        let x = signal_stop(&DriverParams::default(), &sm, &t.item).unwrap().unwrap();
        let mut v = vec![10.0; x.len()];
        draw_stops(&t.item, &mut v, sc.stops.as_ref().unwrap(), None).unwrap();
        let signals = bev_batch::driver::stops::signal_metres(&t.item.bools("grid", "traffic_signal").unwrap());
        for at in signals.into_iter().filter(|&at| at > 0 && at + 1 < x.len()) {
            assert_eq!(x[at], if v[at] == 0.0 { 1.0 } else { 0.0 }, "trip {} signal at {at}", t.trip);
            stopped_somewhere |= v[at] == 0.0;
            passed_somewhere |= v[at] > 0.0;
        }
        let model_p = DriverParams { stops: StopsMode::Model, ..DriverParams::default() };
        assert!(signal_stop(&model_p, &sm, &t.item).unwrap().unwrap().iter().all(|&y| y == 0.0));
    }
    assert!(stopped_somewhere && passed_somewhere, "the calm driver stops at some signals and passes others");
    // Its `v_pass_mps` (what an uncertainty stage draws its drives on) is
    // its prediction with a pass at every signal, not the one for the drawn
    // stops: the same as with `stops: model`.
    {
        use bev_batch::stages::driver::{run_batched, PREDICTED};
        let items: Vec<&bev_batch::frames::ItemData> = trips.iter().map(|t| &t.item).collect();
        let drawn = run_batched(&DriverParams::default(), &sm, &items).0;
        let passed = run_batched(&DriverParams { stops: StopsMode::Model, ..DriverParams::default() }, &sm, &items).0;
        let mut differs = false;
        for (a, b) in drawn.iter().zip(&passed) {
            let (a, b) = (a.as_ref().unwrap(), b.as_ref().unwrap());
            assert_eq!(a.f64s(PREDICTED, "v_pass_mps").unwrap(), b.f64s(PREDICTED, "v_pred_mps").unwrap());
            differs |= a.f64s(PREDICTED, "v_pred_mps").unwrap() != b.f64s(PREDICTED, "v_pred_mps").unwrap();
        }
        assert!(differs, "the drawn stops changed no profile");
    }

    // Evaluation on the test split: every driver × profile in the report
    // (the aggressive driver on the paper's model: its features and c^D
    // through the driver stage on real matched routes).
    let edir = dir.join("eval");
    std::fs::create_dir_all(&edir).unwrap();
    let drivers = format!("drivers:\n  - {{id: calm, model: {}}}\n  - {{id: aggressive, model: {}}}", tuned.display(), paper.display());
    let p = pipeline(&edir, &drivers);
    // `evaluate` into <name>.md and <name>.parquet, with `extra` flags.
    let evaluate = |name: &str, extra: &[&str]| {
        let (md, table) = (edir.join(format!("{name}.md")), edir.join(format!("{name}.parquet")));
        let mut args = vec!["evaluate", p.to_str().unwrap(), "--data", d, "--generic", out.to_str().unwrap()];
        args.extend(["--out", md.to_str().unwrap(), "--table", table.to_str().unwrap()]);
        args.extend(extra);
        let (ok, so, se) = run(&args);
        (ok, so, se, md, table)
    };
    let (ok, so, se, md, table) = evaluate("eval", &[]);
    assert!(ok, "evaluate failed:\n{so}\n{se}");
    let text = std::fs::read_to_string(&md).unwrap();
    // The main table, then the energy error by its terms.
    let (main, terms) = text.split_once("Where the Wh/km error comes from").expect("no table of the energy's terms");
    for d in ["calm", "aggressive"] {
        for prof in ["true", "recorded_time", "paper", "autoregressive", "crossfade", "overlap", "personalized", "generic", "pid"] {
            assert!(main.contains(&format!("| {d} | {prof} |")), "{d}/{prof} missing:\n{text}");
        }
        for prof in ["recorded_time", "overlap", "personalized", "generic", "pid"] {
            assert!(terms.contains(&format!("| {d} | {prof} | ")), "{d}/{prof} missing from the terms:\n{terms}");
        }
    }
    assert!(terms.contains("| driver | profile | time on the road s/km | standing s/km | Wh/km error | aero |"), "{terms}");
    assert!(text.contains("Drivers by true Wh/km") && text.contains("p95 \\|jerk\\| m/s³"), "{text}");
    // The stop-input model as calm's: scored on its pass profile (a
    // `signal_stop` of 0) with the drives' stops drawn on it.
    let calm_stops = format!("calm={}", stopsm.display());
    let (ok, so, se, md_stops, _) = evaluate("eval_stops", &["--model", &calm_stops]);
    assert!(ok, "evaluate with the stop-input model failed:\n{so}\n{se}");
    assert!(std::fs::read_to_string(&md_stops).unwrap().contains("| calm | personalized |"));
    // Ranking by paired differences with intervals.
    assert!(text.contains("| aggressive − calm |") && text.contains("- pid: ranks "), "{text}");
    let df = bev_batch::output::read_parquet(&table).unwrap();
    let whk = df.column("wh_per_km").unwrap().f64().unwrap().into_no_null_iter().collect::<Vec<_>>();
    assert!(whk.iter().all(|w| w.is_finite() && *w > 50.0 && *w < 400.0), "{whk:?}");
    // In its recorded time the true trace also waits at red lights: the
    // auxiliaries run meanwhile, so its Wh/km is higher than on the floored base.
    let prof: Vec<String> = df.column("profile").unwrap().str().unwrap().iter().map(|s| s.unwrap_or("").to_string()).collect();
    let mean_of = |name: &str| {
        let v: Vec<f64> = prof.iter().zip(&whk).filter(|(p, _)| p.as_str() == name).map(|(_, w)| *w).collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    assert!(mean_of("recorded_time") > mean_of("true"), "recorded {} vs floored {}", mean_of("recorded_time"), mean_of("true"));
    // Smoothness per trip and profile, at the log period read off the true trace (the fixture logs at 1 Hz).
    let period = df.column("log_period_s").unwrap().f64().unwrap().into_no_null_iter().collect::<Vec<_>>();
    assert!(period.iter().all(|p| (p - 1.0).abs() < 0.005), "{period:?}");
    for c in ["abs_accel_p95_mps2", "abs_jerk_p95_mps3"] {
        let x = df.column(c).unwrap().f64().unwrap().into_no_null_iter().collect::<Vec<_>>();
        assert!(x.len() == whk.len() && x.iter().all(|v| v.is_finite() && *v >= 0.0), "{c}: {x:?}");
    }
    // Each profile's energy in its terms: they add up to its Wh/km, and the
    // recorded trace's standing is what its time holds beyond the floored base.
    let col = |c: &str| df.column(c).unwrap().f64().unwrap().into_no_null_iter().collect::<Vec<_>>();
    let terms: Vec<Vec<f64>> =
        ["aero", "rolling", "grade", "inertia", "aux", "regen"].iter().map(|t| col(&format!("{t}_wh_per_km"))).collect();
    for (i, w) in whk.iter().enumerate() {
        let sum = terms[..5].iter().map(|t| t[i]).sum::<f64>() - terms[5][i];
        assert!((sum - w).abs() < 1e-6 * w, "row {i} ({}): terms {sum} against {w}", prof[i]);
    }
    // The drawn profiles' band over their drives; none for one profile.
    let (p10, p90) = (df.column("drives_p10_wh_per_km").unwrap().f64().unwrap(), df.column("drives_p90_wh_per_km").unwrap().f64().unwrap());
    for (i, p) in prof.iter().enumerate() {
        let (lo, hi) = (p10.get(i).unwrap_or(f64::NAN), p90.get(i).unwrap_or(f64::NAN));
        match p.as_str() {
            "personalized" | "generic" => assert!(lo <= hi && lo > 50.0, "{p}: {lo}–{hi}"),
            _ => assert!(lo.is_nan() && hi.is_nan(), "{p}: {lo}–{hi}"),
        }
    }
    assert!(
        text.contains("| driver | profile | trips | route error | inside P10–P90: drives alone |")
            && text.lines().any(|l| l.starts_with("| calm | personalized | ") && l.contains(" | none | ")),
        "{text}"
    );
    // Without a route error in the model the band is the drives'.
    let band_of = |df: &polars::prelude::DataFrame, c: &str| {
        df.column(c).unwrap().f64().unwrap().iter().map(|x| x.unwrap_or(f64::NAN)).collect::<Vec<_>>()
    };
    let same_nan = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| x == y || (x.is_nan() && y.is_nan()));
    assert!(same_nan(&band_of(&df, "band_p10_wh_per_km"), &band_of(&df, "drives_p10_wh_per_km")));
    assert!(same_nan(&band_of(&df, "band_p90_wh_per_km"), &band_of(&df, "drives_p90_wh_per_km")));
    // `bev-batch route-error` measures it on whole validation trips: the
    // fixture has one per driver, too few by default, and it says so,
    // keeping what the model held.
    let routed = dir.join("calm_route_error.onnx");
    std::fs::copy(&tuned, &routed).unwrap();
    let eight = r#"{"trips":30,"drivers":["calm"],"vehicle":"leaf","wh_per_km_rel_sd":0.08,"km":1.0}"#;
    bev_batch::training::export::set_metadata(&routed, "bev_batch.route_error", eight).unwrap();
    let route_error = |extra: &[&str]| {
        let mut args = vec!["route-error", routed.to_str().unwrap(), "--pipeline", p.to_str().unwrap(), "--data", d];
        args.extend(extra);
        run(&args)
    };
    let (ok, so, se) = route_error(&["--drivers", "calm"]);
    assert!(!ok && se.contains("calm_route_error.onnx") && se.contains("1 trips") && se.contains("at least 5"), "{so}\n{se}");
    assert!(se.contains("--min-trips"), "{se}");
    let kept = DriverModel::load(&routed, 1).unwrap().contract.route_error.unwrap();
    assert_eq!(kept.wh_per_km_rel_sd, 0.08, "a failed measurement keeps the model's");
    let (ok, _, se) = route_error(&["--drivers", "nobody"]);
    assert!(!ok && se.contains("`nobody` has no whole validation trips"), "{se}");
    let (ok, _, se) = route_error(&[]);
    assert!(!ok && se.contains("--drivers"), "whose trips must be said: {se}");
    // With one trip allowed it is measured and stored: whose, on which
    // vehicle, at the trip's length.
    let (ok, so, se) = route_error(&["--drivers", "calm", "--min-trips", "1"]);
    assert!(ok && so.contains("from 1 whole validation trips of calm, vehicle `leaf`"), "{so}\n{se}");
    let measured = DriverModel::load(&routed, 1).unwrap().contract.route_error.unwrap();
    assert_eq!((measured.trips, measured.drivers.clone(), measured.vehicle.as_str()), (1, vec!["calm".to_string()], "leaf"));
    assert!(measured.km > 0.7 && measured.km < 0.9 && measured.wh_per_km_rel_sd < 0.5, "{measured:?}");
    // A model holding one draws it into the band about the same drives: the
    // report names it, every trip's band is wider, and `stops` removes it
    // (it was measured on the drives as they were).
    bev_batch::training::export::set_metadata(&routed, "bev_batch.route_error", eight).unwrap();
    let (ok, so, _) = run(&["model", routed.to_str().unwrap()]);
    assert!(
        ok && so.contains("route error: 8.0 % of Wh/km on 1.0 km routes, 2.9 % on 10 km (s.d., from 30 validation trips of calm on `leaf`"),
        "{so}"
    );
    let calm_routed = format!("calm={}", routed.display());
    let (ok, so, se, md_routed, table_routed) = evaluate("eval_routed", &["--model", &calm_routed]);
    assert!(ok, "{so}\n{se}");
    let routed_md = std::fs::read_to_string(&md_routed).unwrap();
    assert!(routed_md.lines().any(|l| l.starts_with("| calm | personalized | ") && l.contains(" | 8.0 % at 1.0 km | ")), "{routed_md}");
    let dfr = bev_batch::output::read_parquet(&table_routed).unwrap();
    let (lo, hi, dlo, dhi) = (
        band_of(&dfr, "band_p10_wh_per_km"),
        band_of(&dfr, "band_p90_wh_per_km"),
        band_of(&dfr, "drives_p10_wh_per_km"),
        band_of(&dfr, "drives_p90_wh_per_km"),
    );
    let profr: Vec<String> = dfr.column("profile").unwrap().str().unwrap().iter().map(|s| s.unwrap_or("").to_string()).collect();
    let drivr: Vec<String> = dfr.column("driver_id").unwrap().str().unwrap().iter().map(|s| s.unwrap_or("").to_string()).collect();
    let rows: Vec<usize> = (0..profr.len()).filter(|&i| profr[i] == "personalized" && drivr[i] == "calm").collect();
    assert!(!rows.is_empty() && rows.iter().all(|&i| hi[i] - lo[i] > dhi[i] - dlo[i] + 1.0), "{lo:?} {hi:?} {dlo:?} {dhi:?}");
    // A model fine-tuned from it holds it as its prior: drawn (and named)
    // until its own is measured, padding a measurement from too few trips,
    // and kept by `stops` (it is another model's).
    let heir = dir.join("calm_heir.onnx");
    let (ok, so, se) = fine_tune(&routed, &heir, &dir.join("ck_heir"));
    assert!(ok, "fine-tuning from a model with a route error failed:\n{so}\n{se}");
    let c = DriverModel::load(&heir, 1).unwrap().contract;
    let prior = c.route_error_prior.clone().expect("the init model's route error, as the prior");
    assert!(c.route_error.is_none(), "the init model's is not this one's");
    assert_eq!((prior.model.as_str(), prior.route_error.wh_per_km_rel_sd), (routed.to_str().unwrap(), 0.08));
    let (ok, so, _) = run(&["model", heir.to_str().unwrap()]);
    let says = format!("route error: none measured; as a driver's `model:` the uncertainty stage draws its prior, {}'s", routed.display());
    assert!(ok && so.contains(&says), "{so}");
    let calm_heir = format!("calm={}", heir.display());
    let (ok, so, se, md_heir, _) = evaluate("eval_heir", &["--model", &calm_heir]);
    assert!(ok, "{so}\n{se}");
    let heir_md = std::fs::read_to_string(&md_heir).unwrap();
    let drawn = format!(" | 8.0 % at 1.0 km ({}'s) | ", routed.display());
    assert!(heir_md.lines().any(|l| l.starts_with("| calm | personalized | ") && l.contains(&drawn)), "{heir_md}");
    let (ok, _, se) = run(&["route-error", heir.to_str().unwrap(), "--pipeline", p.to_str().unwrap(), "--data", d, "--drivers", "nobody"]);
    assert!(
        !ok && se.contains("`nobody` has no whole validation trips") && se.contains("draws the model's `bev_batch.route_error_prior`"),
        "{se}"
    );
    let (ok, so, se) = run(&["route-error", heir.to_str().unwrap(), "--pipeline", p.to_str().unwrap(), "--data", d, "--drivers", "calm"]);
    assert!(ok && so.contains("from 1 whole validation trips of calm") && so.contains("padded with 4 trips' worth of"), "{so}\n{se}");
    let r = DriverModel::load(&heir, 1).unwrap().contract.route_error.unwrap();
    assert_eq!((r.trips, r.prior_trips), (1, 4));
    let floor = 0.8 * prior.route_error.rel_sd_at(r.km).powi(2);
    assert!(r.wh_per_km_rel_sd.powi(2) >= floor - 1e-12, "{r:?}: four fifths of the prior's variance at least");
    let (ok, so, se) = run(&["stops", heir.to_str().unwrap(), "--data", d, "--drivers", "calm"]);
    assert!(ok, "{so}\n{se}");
    let c = DriverModel::load(&heir, 1).unwrap().contract;
    assert!(c.route_error.is_none() && c.route_error_prior.as_ref() == Some(&prior), "stops keeps the prior");
    // The uncertainty stage draws it at the route's length.
    let udir = dir.join("heir_run");
    std::fs::create_dir_all(&udir).unwrap();
    let up = pipeline(&udir, &format!("drivers:\n  - {{id: calm, model: {}}}", heir.display()));
    let mut yaml = std::fs::read_to_string(&up).unwrap();
    yaml.push_str("  - {id: kinematics_predicted, type: kinematics, after: [driver], profile: predicted}\n");
    yaml.push_str("  - {id: energy_predicted, type: energy, after: [kinematics_predicted], profile: predicted}\n");
    yaml.push_str("  - {id: uncertainty, type: uncertainty, after: [energy_predicted], profile: predicted, draws: 8}\n");
    std::fs::write(&up, yaml).unwrap();
    let (ok, so, se) = run(&["run", up.to_str().unwrap()]);
    assert!(ok, "{so}\n{se}");
    let agg = bev_batch::output::read_parquet(&udir.join("out/aggregates.parquet")).unwrap();
    let profiles: Vec<Option<&str>> = agg.column("profile").unwrap().str().unwrap().iter().collect();
    let row = profiles.iter().position(|p| *p == Some("predicted")).expect("the driver's row");
    let f = |c: &str| agg.column(c).unwrap().f64().unwrap().get(row).unwrap_or(f64::NAN);
    let want = prior.route_error.rel_sd_at(f("distance_km"));
    assert!((f("route_error_rel_sd") - want).abs() < 1e-3 && want > 0.05, "drawn {} against the prior's {want}", f("route_error_rel_sd"));
    assert_eq!(f("route_error_prior"), 1.0, "the row says it is the prior");
    let report = std::fs::read_to_string(udir.join("out/report.md")).unwrap();
    assert!(report.contains(&format!("| ± {:.1} % (prior) |", 100.0 * f("route_error_rel_sd"))), "{report}");
    assert!(report.contains("\n(prior): the route error of the model a fine-tuned model started from"), "{report}");
    // `route-error --prior` gives a model one (a model fine-tuned before
    // `train --init` recorded it), stored even with no trip to measure on.
    let adopted = dir.join("calm_adopted.onnx");
    std::fs::copy(&tuned, &adopted).unwrap();
    let args = ["route-error", adopted.to_str().unwrap(), "--pipeline", p.to_str().unwrap(), "--data", d, "--drivers", "nobody"];
    let (ok, _, se) = run(&[&args[..], &["--prior", routed.to_str().unwrap()]].concat());
    assert!(!ok && se.contains("draws the model's `bev_batch.route_error_prior`"), "{se}");
    let c = DriverModel::load(&adopted, 1).unwrap().contract;
    assert_eq!(c.route_error_prior.map(|p| (p.model, p.route_error.wh_per_km_rel_sd)), Some((routed.display().to_string(), 0.08)));
    assert!(se.contains("--prior: stored as its `bev_batch.route_error_prior`"), "{se}");
    let (ok, _, se) = run(&[&args[..], &["--prior", tuned.to_str().unwrap()]].concat());
    assert!(!ok && se.contains("holds no route error"), "{se}");
    let kept = DriverModel::load(&adopted, 1).unwrap().contract.route_error_prior.map(|p| p.model);
    assert_eq!(kept, Some(routed.display().to_string()), "a refused --prior leaves the one it held");
    let (ok, _, se) = run(&[&args[..], &["--prior", adopted.to_str().unwrap()]].concat());
    assert!(!ok && se.contains("the model itself"), "{se}");
    // With it, calm's one validation trip is measured, padded with 4 trips' worth.
    let padded_args = ["route-error", adopted.to_str().unwrap(), "--pipeline", p.to_str().unwrap(), "--data", d, "--drivers", "calm"];
    let (ok, so, se) = run(&padded_args);
    assert!(ok && so.contains(&format!("padded with 4 trips' worth of {}'s", routed.display())), "{so}\n{se}");
    assert_eq!(DriverModel::load(&adopted, 1).unwrap().contract.route_error.map(|r| (r.trips, r.prior_trips)), Some((1, 4)));
    let (ok, so, se) = run(&["stops", routed.to_str().unwrap(), "--data", d, "--drivers", "calm"]);
    assert!(ok && so.contains("its route error is removed"), "{so}\n{se}");
    assert!(DriverModel::load(&routed, 1).unwrap().contract.route_error.is_none());
    let (duration, standing) = (col("duration_s"), col("standing_s"));
    for (i, p) in prof.iter().enumerate() {
        match p.as_str() {
            "true" | "pid" | "paper" => assert!(standing[i].abs() < 1e-6 && duration[i] > 0.0, "{p}: {}", standing[i]),
            "recorded_time" => assert!(standing[i] > 0.0 && standing[i] < duration[i], "{p}: {} of {}", standing[i], duration[i]),
            _ => {}
        }
    }
    // The drawn profiles are the mean over `--draws` drives (32 by default,
    // in the legend): one drive scores differently, none is refused.
    assert!(text.contains("over 32 seeded drives per trip"), "{text}");
    let (ok, so, se, one, _) = evaluate("one_drive", &["--draws", "1"]);
    assert!(ok && so.contains("over 1 seeded drives per trip"), "{so}\n{se}");
    let personalized = |md: &std::path::Path| -> Vec<String> {
        std::fs::read_to_string(md).unwrap().lines().filter(|l| l.contains("| personalized |")).map(String::from).collect()
    };
    assert_ne!(personalized(&one), personalized(&md), "one drive is the mean of 32?");
    let (ok, _, se, _, _) = evaluate("no_drive", &["--draws", "0"]);
    assert!(!ok && se.contains("--draws") && se.contains("0"), "{se}");
    // Every split, whole trips only: the header says so, no piece is scored.
    let (ok, so, se, _, whole) = evaluate("whole", &["--all-trips", "--whole-trips"]);
    assert!(ok && so.starts_with("Every trip (trips kept whole only, no pieces)"), "{so}\n{se}");
    let df = bev_batch::output::read_parquet(&whole).unwrap();
    let trips: Vec<String> = df.column("trip_id").unwrap().str().unwrap().iter().map(|s| s.unwrap_or("").to_string()).collect();
    assert!(trips.len() > whk.len() && trips.iter().all(|t| !t.contains('#')), "{trips:?}");
}

/// A trip that leaves the road for a while (a parking lot, a private road:
/// positions the car costing cannot follow) keeps its matched pieces on
/// either side; the stretch off the road is left out, and no piece holds
/// any of it. Two forms: positions that jump 120 m away and back (breaks in
/// the log) and positions that drift 80 m away over 60 m and back (no
/// break: the match itself shows where the trace leaves it).
#[test]
fn ingest_keeps_the_matched_pieces_around_a_stretch_off_the_road() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("training-off-road");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let p = pipeline(&dir, "");
    let fx = std::fs::read_to_string(root().join("tests/fixtures/trips/recorded.csv")).unwrap();
    let good: Vec<Vec<f64>> =
        fx.lines().filter(|l| l.starts_with("alice,good,")).map(|l| l.split(',').skip(2).map(|x| x.parse().unwrap()).collect()).collect();
    // Recorded distance of each sample (trapezoidal, as ingest counts it).
    let mut odo = vec![0.0];
    for w in good.windows(2) {
        odo.push(odo.last().unwrap() + 0.5 * (w[0][3] + w[1][3]) * (w[1][0] - w[0][0]));
    }
    let ramp = |x: f64, a: f64, b: f64| ((x - a) / (b - a)).clamp(0.0, 1.0);
    let shifts: [(&str, Box<dyn Fn(f64) -> f64>); 2] = [
        ("jump", Box::new(|s| if (300.0..=400.0).contains(&s) { 120.0 } else { 0.0 })),
        ("drift", Box::new(move |s| 80.0 * (ramp(s, 260.0, 320.0) - ramp(s, 400.0, 460.0)))),
    ];
    let mut csv = String::from("driver_id,trip_id,time_s,lat,lon,speed_mps\n");
    let mut off_times: Vec<(&str, Vec<f64>)> = Vec::new();
    for (name, shift) in &shifts {
        let mut off = Vec::new();
        for (r, s) in good.iter().zip(&odo) {
            let m = shift(*s);
            // Clearly off the road: the whole jump, the middle of the drift.
            if m > 40.0 {
                off.push(r[0]);
            }
            csv.push_str(&format!("bob,{name},{},{:.7},{:.7},{}\n", r[0], r[1] + m / 111_000.0, r[2], r[3]));
        }
        off_times.push((name, off));
    }
    std::fs::write(dir.join("off.csv"), csv).unwrap();
    let out = dir.join("data");
    let (ok, so, se) =
        run(&["ingest", p.to_str().unwrap(), "--trips", dir.join("off.csv").to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok, "ingest failed:\n{so}\n{se}");
    assert!(so.contains("% of 1.4 km recorded kept"), "the kept share is reported:\n{so}");
    let report = std::fs::read_to_string(out.join("trips.csv")).unwrap();
    let header: Vec<&str> = report.lines().next().unwrap().split(',').collect();
    let col = |l: &str, c: &str| -> String {
        let i = header.iter().position(|h| *h == c).unwrap();
        l.split(',').nth(i).unwrap().to_string()
    };
    let trips = dataset::load(&[out.join("bob.parquet")]).unwrap();
    let mut moving_cuts = 0;
    for (name, off) in &off_times {
        let l = report.lines().find(|l| l.contains(&format!("\"{name}\""))).unwrap();
        assert_eq!(col(l, "status"), "accepted", "{l}");
        let kept: f64 = col(l, "kept_m").parse().unwrap();
        assert!(kept > 480.0, "{name}: {kept} m of 722 m kept (the stretch off the road is ~100–200 m):\n{l}");
        assert!(col(l, "pieces").parse::<usize>().unwrap() >= 2, "{name}: a piece on each side:\n{l}");
        let (lo, hi) = (off[0], off[off.len() - 1]);
        let pieces: Vec<&dataset::Trip> = trips.iter().filter(|t| t.trip.starts_with(&format!("{name}#"))).collect();
        assert!(pieces.len() >= 2, "{name}: pieces in the dataset: {:?}", trips.iter().map(|t| &t.trip).collect::<Vec<_>>());
        for t in pieces {
            let times = t.item.f64s("grid", "time_true_s").unwrap();
            assert!(times.iter().all(|x| *x < lo || *x > hi), "{}: holds samples off the road ({lo}–{hi} s)", t.trip);
            assert_eq!(t.v_true_mps.len(), times.len());
            // Where the piece starts or ends moving, so does its PID profile
            // (the models' past states): no start from rest, no halt at a cut.
            let pid = t.item.f64s("grid", "v_pid_mps").unwrap();
            let (v0, v1) = (t.v_true_mps[0], *t.v_true_mps.last().unwrap());
            if v0 > 1.0 {
                assert_eq!(pid[0], v0, "{}: the PID starts at the recorded {v0} m/s", t.trip);
            } else {
                assert_eq!(pid[0], 0.0, "{}", t.trip);
            }
            if v1 > 1.0 {
                assert!(*pid.last().unwrap() > 1.0, "{}: the PID halts at a cut ({v1} m/s recorded)", t.trip);
            } else {
                assert_eq!(*pid.last().unwrap(), 0.0, "{}", t.trip);
            }
            moving_cuts += usize::from(v0 > 1.0) + usize::from(v1 > 1.0);
        }
    }
    assert!(moving_cuts >= 2, "the stretch off the road is cut while moving: {moving_cuts} moving ends");
}
