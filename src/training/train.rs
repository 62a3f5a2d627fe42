//! `bev-batch train`: the paper's recipe — Adam (lr 1e-4, Keras' ε 1e-7),
//! MSE on the standardized speed, up to 30 epochs with early stopping on
//! the validation loss (the best epoch's weights are kept), stride-10
//! windows with end padding, continuous features standardized with the
//! training set's statistics, categorical ones as they are — and the
//! paper's "multiple retraining iterations" as `--restarts N` (each from
//! its own seed; the best validation loss is kept).
//!
//! The network runs on `bev-nn`'s native kernels: each batch is cut into
//! sub-batches of [`SUB_BATCH`] windows whose forward + backward run in
//! parallel on the rayon pool; their gradients are added in a fixed order,
//! so a run gives the same weights whatever the thread count.
//!
//! After every epoch the trainer writes a checkpoint (`model.onnx`,
//! `adam.bin`, `state.json`) into `<checkpoint dir>/r<restart>/`;
//! `--resume` continues from it when the data and settings are the same.
//! The best model so far is exported to `--out` as it happens, so a
//! stopped run still leaves its best model.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use bev_nn::adam::Adam;
use bev_nn::{Arch, DriverNet, Dropout};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::dataset::{self, Batch, Prepared, Split, Window};
use super::export;
use crate::driver::contract::Contract;
use crate::sources::od::SplitMix64;

/// Windows per parallel forward + backward task (fixed: it sets the order
/// in which gradients are added, not the thread count). 8 rather than 16:
/// a task's tape then stays in a core's L2, +10 % windows/s on one thread
/// and +18 % on two (`cargo bench -p bev-nn --bench lstm -- training`).
pub const SUB_BATCH: usize = 8;
/// Dropout after the fusion layer (the paper's 0.25).
pub const DROPOUT: f32 = 0.25;

#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub data: Vec<PathBuf>,
    pub out: PathBuf,
    /// `bev_batch.driver_id` of the model.
    pub driver_id: String,
    /// Train on these drivers' trips only (empty: every driver in the data).
    pub drivers: Vec<String>,
    /// Start from this model's weights (and keep its scaler).
    pub init: Option<PathBuf>,
    /// The road features of a new model (a base model must have the same).
    pub features: dataset::FeatureSet,
    /// The paper's cell-state path (c^D; a base model must match).
    pub cell_path: bool,
    pub epochs: usize,
    pub patience: usize,
    pub batch: usize,
    pub lr: f64,
    /// After an epoch that does not improve the validation loss, the
    /// learning rate is multiplied by this for the epochs after it (1: the
    /// paper's constant rate). A high rate gets near a minimum in few
    /// windows, then its steps are too large to settle there.
    pub lr_decay: f64,
    /// Stop once a decay takes the rate below this: the epochs after it
    /// move the weights too little to pay for their time (the simulated
    /// floors on `just train`'s models are in docs/driver-training.md).
    pub lr_min: Option<f64>,
    /// Windows drawn (without replacement) per epoch; `None`: all.
    pub windows_per_epoch: Option<usize>,
    /// Validation windows (a fixed, seeded subset); `None`: all.
    pub val_windows: Option<usize>,
    /// Use only the first N training trips of each driver (fine-tuning studies).
    pub max_train_trips: Option<usize>,
    pub seed: u64,
    /// Independent trainings (seeds `seed`, `seed + 1`, …); the best
    /// validation loss is kept.
    pub restarts: usize,
    pub resume: bool,
    pub checkpoint_dir: PathBuf,
    /// Stop after the epoch that crosses this many minutes (checkpoint kept).
    pub time_budget_min: Option<f64>,
    pub progress: bool,
}

impl TrainOptions {
    pub fn new(data: Vec<PathBuf>, out: PathBuf) -> TrainOptions {
        let checkpoint_dir = out.with_extension("ckpt");
        let driver_id = out.file_stem().and_then(|s| s.to_str()).unwrap_or("driver").to_string();
        TrainOptions {
            data,
            out,
            driver_id,
            drivers: Vec::new(),
            init: None,
            features: dataset::FeatureSet::Base,
            cell_path: false,
            epochs: 30,
            patience: 3,
            batch: 64,
            lr: 1e-4,
            lr_decay: 1.0,
            lr_min: None,
            windows_per_epoch: None,
            val_windows: None,
            max_train_trips: None,
            seed: 7,
            restarts: 1,
            resume: false,
            checkpoint_dir,
            time_budget_min: None,
            progress: true,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Data(#[from] dataset::DataError),
    #[error(transparent)]
    Export(#[from] export::ExportError),
    #[error("{0}")]
    Invalid(String),
}

/// The summary stored in the model's `bev_batch.training` metadata.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct TrainSummary {
    pub data: Vec<String>,
    pub data_sha256: String,
    pub drivers: Vec<String>,
    pub trips: BTreeMap<String, usize>,
    pub windows_train: usize,
    pub windows_validation: usize,
    pub init: Option<String>,
    /// The feature set (`base`, `paper`) and whether the c^D path is on.
    #[serde(default)]
    pub features: String,
    #[serde(default)]
    pub cell_path: bool,
    pub epochs_run: usize,
    pub best_epoch: usize,
    /// MSE on the standardized speed.
    pub best_val_loss: f64,
    pub best_val_rmse_kph: f64,
    pub train_loss: Vec<f64>,
    pub val_loss: Vec<f64>,
    pub stopped: String,
    pub lr: f64,
    /// `--lr-decay` when it was below 1, and the rate the last epoch ran at.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lr_decay: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lr_last: Option<f64>,
    /// `--lr-min`, when set.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lr_min: Option<f64>,
    pub batch: usize,
    pub windows_per_epoch: Option<usize>,
    pub seed: u64,
    /// Best validation loss of each restart, and the restart kept.
    #[serde(default)]
    pub restart_val_loss: Vec<f64>,
    #[serde(default)]
    pub best_restart: usize,
    /// Training windows per second (forward + backward + Adam), over the run.
    #[serde(default)]
    pub windows_per_s: f64,
    pub wall_s: f64,
}

/// Checkpoint bookkeeping of one restart (`r<k>/state.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
struct State {
    fingerprint: String,
    epoch: usize,
    best: f64,
    bad_epochs: usize,
    /// The restart ended by early stopping or its time budget: nothing to
    /// resume (one that reached `--epochs` continues under a higher one).
    finished: bool,
    /// The learning rate of the next epoch (`--lr-decay`; absent: `--lr`).
    #[serde(default)]
    lr: Option<f64>,
    summary: TrainSummary,
}

/// Mean squared error and its gradient over one batch (sub-batches of
/// [`SUB_BATCH`] in parallel, added in a fixed order).
fn loss_and_grad(net: &DriverNet, b: &Batch, c: &Contract, dropout: Dropout) -> (f64, Vec<f32>) {
    net.loss_and_grad(&b.past, &b.future, &b.target, b.n, c.past_m + 1, c.future_m, Some(dropout), SUB_BATCH)
}

fn shuffle<T>(v: &mut [T], rng: &mut SplitMix64) {
    for i in (1..v.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        v.swap(i, j);
    }
}

/// Mean loss of `net` (no dropout) over `ws`.
pub fn evaluate_loss(net: &DriverNet, trips: &[Prepared], c: &Contract, ws: &[Window], batch: usize) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for chunk in ws.chunks(batch.max(1)) {
        let b = dataset::batch(trips, c, chunk);
        let out = net.predict(&b.past, &b.future, b.n, c.past_m + 1, c.future_m, bev_nn::net::PREDICT_CHUNK);
        sum += out.iter().zip(&b.target).map(|(o, t)| ((o - t) as f64).powi(2)).sum::<f64>();
        n += b.target.len();
    }
    sum / n.max(1) as f64
}

/// Everything a restart trains on (shared by all restarts).
struct Data {
    contract: Contract,
    base: Option<DriverNet>,
    train_p: Vec<Prepared>,
    val_p: Vec<Prepared>,
    train_w: Vec<Window>,
    val_w: Vec<Window>,
    arch: Arch,
    fingerprint: String,
}

/// The best of all restarts so far, written to `--out` whenever it improves.
struct Best {
    val: f64,
    net: Option<DriverNet>,
}

/// Train one model; returns its summary (also written into the model).
pub fn train(o: &TrainOptions) -> Result<TrainSummary, TrainError> {
    let all = dataset::load(&o.data)?;
    let wanted = |d: &str| o.drivers.is_empty() || o.drivers.iter().any(|x| x == d);
    let mut per_driver: BTreeMap<String, usize> = BTreeMap::new();
    let pick = |s: Split, per: &mut BTreeMap<String, usize>| -> Vec<&dataset::Trip> {
        all.iter()
            .filter(|t| t.split == s && wanted(&t.driver))
            .filter(|t| {
                if s != Split::Train {
                    return true;
                }
                let k = per.entry(t.driver.clone()).or_insert(0);
                *k += 1;
                o.max_train_trips.is_none_or(|m| *k <= m)
            })
            .collect()
    };
    let train_trips = pick(Split::Train, &mut per_driver);
    let val_trips = pick(Split::Validation, &mut per_driver);
    if train_trips.is_empty() || val_trips.is_empty() {
        return Err(TrainError::Invalid(format!(
            "{} training and {} validation trips{}: both are needed (see `bev-batch ingest`)",
            train_trips.len(),
            val_trips.len(),
            if o.drivers.is_empty() { String::new() } else { format!(" for drivers {}", o.drivers.join(", ")) }
        )));
    }
    if o.restarts == 0 {
        return Err(TrainError::Invalid("--restarts must be at least 1".into()));
    }
    let road = o.features.names();
    // The contract: a base model's when fine-tuning (its scaler, so the
    // weights keep meaning what they meant), else fitted to this data.
    let provisional = dataset::fit_contract(&o.driver_id, &road, &[]);
    let train_p = dataset::prepare(&train_trips, &provisional)?;
    let val_p = dataset::prepare(&val_trips, &provisional)?;
    let (mut contract, base) = match &o.init {
        Some(base) => {
            let meta = export::metadata(base)?;
            let c = Contract::from_metadata(&meta.into_iter().collect())
                .map_err(|e| TrainError::Invalid(format!("{}: {}", base.display(), e.join("; "))))?;
            if c.road_features != road || (c.past_m, c.future_m) != (dataset::PAST_M, dataset::FUTURE_M) {
                return Err(TrainError::Invalid(format!(
                    "{}: its features or window ({} m / {} m, {}) differ from the trainer's with --features {}; cannot fine-tune from it",
                    base.display(),
                    c.past_m,
                    c.future_m,
                    c.road_features.join(","),
                    o.features.label()
                )));
            }
            let net = export::from_onnx(base)?;
            if net.arch.cell_path != o.cell_path {
                return Err(TrainError::Invalid(format!(
                    "{}: it was trained {} the cell-state path; fine-tune it {}",
                    base.display(),
                    if net.arch.cell_path { "with" } else { "without" },
                    if net.arch.cell_path { "with --cell-path" } else { "without --cell-path" }
                )));
            }
            (c, Some(net))
        }
        None => (dataset::fit_contract(&o.driver_id, &road, &train_p), None),
    };
    contract.driver_id = o.driver_id.clone();
    contract.stride_m = dataset::STRIDE_M;
    // The init model's route error was measured on it, not on this one: it
    // becomes this one's prior (`bev_batch.route_error_prior`), drawn until
    // `route-error` measures its own; an init model not measured passes on
    // its own prior.
    contract.route_error_prior = o.init.as_ref().and_then(|base| contract.prior_for_fine_tune(&base.display().to_string()));
    contract.route_error = None;
    // The drivers' behaviour at signals, from the same training trips (what
    // the driver stage's `stops: drawn` draws from); fine-tuned, shrunk
    // towards the behaviour of the model it starts from (few trips give few
    // signals).
    // The init model's (none from scratch). How hard they speed up and
    // brake (below) is read off the same recorded time.
    let prior = contract.stops.take();
    let (own, hard) = dataset::learn_stops_and_hard_accel(&train_trips, crate::stages::driver::DriverParams::default().v_floor_mps)?;
    contract.stops = crate::driver::stops::with_prior(own, prior.as_ref());
    // And their speed over the reference while cruising (what the driver
    // stage scales the PID profile by beyond the model's training data).
    contract.cruise_ratio = dataset::learn_cruise_ratio(&train_trips)?;
    // And how hard they speed up and brake (what that PID profile is held to).
    contract.hard_accel = hard;
    contract.training_max = dataset::learn_training_max(&train_trips, &contract.road_features)?;
    let train_w = dataset::windows(&train_p, &contract);
    let mut val_w = dataset::windows(&val_p, &contract);
    let mut rng = SplitMix64::new(o.seed ^ 0x5EED);
    if let Some(k) = o.val_windows {
        shuffle(&mut val_w, &mut rng);
        val_w.truncate(k);
        val_w.sort_unstable();
    }
    let mut drivers: Vec<String> = train_trips.iter().map(|t| t.driver.clone()).collect();
    drivers.sort();
    drivers.dedup();
    let mut trips = BTreeMap::new();
    for t in train_trips.iter().chain(&val_trips) {
        *trips.entry(format!("{}/{}", t.driver, if t.split == Split::Train { "train" } else { "validation" })).or_insert(0) += 1;
    }
    let template = TrainSummary {
        data: o.data.iter().map(|p| p.display().to_string()).collect(),
        data_sha256: files_sha(&o.data)?,
        drivers,
        trips,
        windows_train: train_w.len(),
        windows_validation: val_w.len(),
        init: o.init.as_ref().map(|p| p.display().to_string()),
        features: o.features.label().to_string(),
        cell_path: o.cell_path,
        lr: o.lr,
        lr_decay: (o.lr_decay < 1.0).then_some(o.lr_decay),
        lr_min: o.lr_min,
        batch: o.batch,
        windows_per_epoch: o.windows_per_epoch,
        seed: o.seed,
        ..Default::default()
    };
    let mut fp = format!(
        "native-1|{}|{:?}|{:?}|{}|{}|{:?}|{:?}|{}|{}|{}",
        template.data_sha256,
        o.drivers,
        o.init,
        o.batch,
        o.lr,
        o.windows_per_epoch,
        o.max_train_trips,
        o.seed,
        o.features.label(),
        o.cell_path
    );
    // A decaying rate is another run (old checkpoints keep their fingerprint).
    if o.lr_decay < 1.0 {
        fp += &format!("|decay {}", o.lr_decay);
    }
    let fingerprint = hex(&Sha256::digest(fp.as_bytes()));
    let data =
        Data { contract, base, train_p, val_p, train_w, val_w, arch: Arch::paper(road.len()).with_cell_path(o.cell_path), fingerprint };
    std::fs::create_dir_all(&o.checkpoint_dir).map_err(|e| TrainError::Invalid(format!("{}: {e}", o.checkpoint_dir.display())))?;
    let mut best = Best { val: f64::INFINITY, net: None };
    if let Some(b) = &data.base {
        // Fine-tuning: the base model is the one to beat; if no epoch of any
        // restart does, the result is the base model (with this summary).
        let v0 = evaluate_loss(b, &data.val_p, &data.contract, &data.val_w, 256);
        eprintln!("epoch 0: validation loss {v0:.4} (the base model)");
        best.val = v0;
        let s = TrainSummary { best_val_loss: v0, best_val_rmse_kph: v0.sqrt() * data.contract.speed_scale.std * 3.6, ..template.clone() };
        write_model(b, &data.contract, &s, o)?;
        best.net = Some(b.clone());
    }
    let mut results = Vec::new();
    for r in 0..o.restarts {
        if o.restarts > 1 {
            eprintln!("restart {}/{}", r + 1, o.restarts);
        }
        results.push(fit(o, &data, r, &template, &mut best)?);
    }
    let (k, kept) = results
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.best_val_loss.total_cmp(&b.1.best_val_loss))
        .map(|(k, s)| (k, s.clone()))
        .ok_or_else(|| TrainError::Invalid("no restart ran".into()))?;
    let mut summary = kept;
    summary.restart_val_loss = results.iter().map(|s| s.best_val_loss).collect();
    summary.best_restart = k;
    summary.wall_s = results.iter().map(|s| s.wall_s).sum();
    let windows: f64 = results.iter().map(|s| s.windows_per_s * s.wall_s).sum();
    summary.windows_per_s = if summary.wall_s > 0.0 { windows / summary.wall_s } else { 0.0 };
    if summary.epochs_run == 0 {
        return Err(TrainError::Invalid("no epoch was trained (is --epochs above the checkpoint's epoch?)".into()));
    }
    if summary.best_epoch == 0 || best.val < summary.best_val_loss {
        eprintln!("no epoch beat the base model's validation loss {:.4}: {} is the base model", best.val, o.out.display());
        summary.best_epoch = 0;
        summary.best_val_loss = best.val;
        summary.best_val_rmse_kph = best.val.sqrt() * data.contract.speed_scale.std * 3.6;
    }
    // Rewrite the best model with the final summary (how training ended).
    let net = best.net.ok_or_else(|| TrainError::Invalid("no model was written".into()))?;
    write_model(&net, &data.contract, &summary, o)?;
    // How often its drivers' stops follow this model's slowdown, on trips
    // it was not fitted to (`signal_rate::fit`).
    super::signal_rate::store(&o.out, &train_trips, &val_trips)
        .map_err(|e| TrainError::Invalid(format!("{}: dip rate: {e}", o.out.display())))?;
    Ok(summary)
}

/// One restart: epochs until early stopping (or the epoch limit / budget),
/// checkpointed after each; returns its summary.
fn fit(o: &TrainOptions, d: &Data, restart: usize, template: &TrainSummary, best: &mut Best) -> Result<TrainSummary, TrainError> {
    let dir = o.checkpoint_dir.join(format!("r{restart}"));
    let ck = |e: String| TrainError::Invalid(format!("checkpoint in {}: {e}", dir.display()));
    std::fs::create_dir_all(&dir).map_err(|e| ck(e.to_string()))?;
    let state_path = dir.join("state.json");
    let seed = o.seed.wrapping_add(restart as u64);
    let mut net = d.base.clone().unwrap_or_else(|| DriverNet::init(d.arch.clone(), seed));
    let mut adam = Adam::new(net.p.len(), o.lr, 1e-7);
    let (mut start, mut best_r, mut bad) = (0usize, f64::INFINITY, 0usize);
    let mut summary = TrainSummary { seed, ..template.clone() };
    if d.base.is_some() {
        // The base model is this restart's best until an epoch beats it.
        best_r = best.val;
        summary.best_val_loss = best_r;
        summary.best_val_rmse_kph = best_r.sqrt() * d.contract.speed_scale.std * 3.6;
    }
    if o.resume {
        if let Some(s) = std::fs::read_to_string(&state_path).ok().and_then(|t| serde_json::from_str::<State>(&t).ok()) {
            if s.fingerprint != d.fingerprint {
                return Err(TrainError::Invalid(format!(
                    "--resume: the checkpoint in {} was made with other data or settings; start without --resume (or delete it)",
                    o.checkpoint_dir.display()
                )));
            }
            net = export::from_onnx(&dir.join("model.onnx"))?;
            adam = read_adam(&dir.join("adam.bin"), s.lr.unwrap_or(o.lr)).map_err(ck)?;
            (start, best_r, bad) = (s.epoch, s.best, s.bad_epochs);
            summary = s.summary;
            if let Ok(b) = export::from_onnx(&dir.join("best.onnx")) {
                if best_r < best.val {
                    best.val = best_r;
                    best.net = Some(b);
                }
            }
            if s.finished {
                eprintln!("restart {restart}: finished before (best validation loss {best_r:.4})");
                return Ok(summary);
            }
            eprintln!("resuming restart {restart} after epoch {start} (best validation loss {best_r:.4})");
        } else if restart == 0 {
            return Err(TrainError::Invalid(format!("--resume: no readable checkpoint at {}", state_path.display())));
        }
    }
    let c = &d.contract;
    let s = c.speed_scale.std * 3.6;
    if start == 0 && d.base.is_none() {
        let v0 = evaluate_loss(&net, &d.val_p, c, &d.val_w, 256);
        eprintln!("epoch 0: validation loss {v0:.4} (before training)");
    }
    let mut train_w = d.train_w.clone();
    let mut stopped = "max_epochs".to_string();
    let run_start = Instant::now();
    let mut finished = false;
    for epoch in start + 1..=o.epochs {
        let te = Instant::now();
        let mut erng = SplitMix64::new(seed.wrapping_mul(31).wrapping_add(epoch as u64));
        train_w.clone_from(&d.train_w);
        shuffle(&mut train_w, &mut erng);
        let ws: &[Window] = match o.windows_per_epoch {
            Some(k) => &train_w[..k.min(train_w.len())],
            None => &train_w,
        };
        let steps = ws.len().div_ceil(o.batch.max(1));
        let bar = crate::output::progress_bar(steps as u64, o.progress, &format!("steps, epoch {epoch}/{}", o.epochs));
        let (mut sum, mut n) = (0.0, 0usize);
        for (step, chunk) in ws.chunks(o.batch.max(1)).enumerate() {
            let b = dataset::batch(&d.train_p, c, chunk);
            let dropout = Dropout { rate: DROPOUT, seed: erng.next_u64() ^ step as u64 };
            let (l, g) = loss_and_grad(&net, &b, c, dropout);
            adam.step(&mut net.p, &g);
            sum += l * chunk.len() as f64;
            n += chunk.len();
            bar.set_message(format!("loss {:.4}", sum / n as f64));
            bar.inc(1);
        }
        bar.finish_and_clear();
        let train_loss = sum / n.max(1) as f64;
        let val = evaluate_loss(&net, &d.val_p, c, &d.val_w, 256);
        summary.train_loss.push(train_loss);
        summary.val_loss.push(val);
        summary.epochs_run = epoch;
        let improved = val < best_r;
        let secs = te.elapsed().as_secs_f64();
        eprintln!(
            "epoch {epoch}/{}: train loss {train_loss:.4}, validation loss {val:.4} (RMSE {:.2} km/h){}  [{secs:.1} s, {:.0} windows/s]",
            o.epochs,
            val.sqrt() * s,
            if improved { ", best so far" } else { "" },
            ws.len() as f64 / secs
        );
        let done = summary.windows_per_s * summary.wall_s + ws.len() as f64;
        summary.wall_s += secs;
        summary.windows_per_s = done / summary.wall_s;
        if improved {
            best_r = val;
            bad = 0;
            summary.best_epoch = epoch;
            summary.best_val_loss = val;
            summary.best_val_rmse_kph = val.sqrt() * s;
            export::write(&dir.join("best.onnx"), &export::to_onnx(&net, c.past_m + 1, c.future_m, &BTreeMap::new()))?;
            if val < best.val {
                best.val = val;
                best.net = Some(net.clone());
                write_model(&net, c, &summary, o)?;
            }
        } else {
            bad += 1;
            adam.lr *= o.lr_decay;
        }
        if o.lr_decay < 1.0 {
            summary.lr_last = Some(adam.lr);
        }
        if bad >= o.patience {
            stopped = format!("early stopping: no improvement in {} epochs", o.patience);
            finished = true;
        } else if let Some(m) = o.lr_min.filter(|&m| adam.lr < m) {
            stopped = format!("learning rate {:.3e} below --lr-min {m:e}", adam.lr);
            finished = true;
        } else if o.time_budget_min.is_some_and(|m| run_start.elapsed().as_secs_f64() > m * 60.0) {
            stopped = format!("time budget of {} min reached", o.time_budget_min.unwrap_or(0.0));
            finished = true;
        }
        summary.stopped = stopped.clone();
        // Checkpoint after the epoch (model, optimizer, bookkeeping).
        export::write(&dir.join("model.onnx"), &export::to_onnx(&net, c.past_m + 1, c.future_m, &BTreeMap::new()))?;
        write_adam(&dir.join("adam.bin"), &adam).map_err(ck)?;
        let st = State {
            fingerprint: d.fingerprint.clone(),
            epoch,
            best: best_r,
            bad_epochs: bad,
            finished,
            lr: Some(adam.lr),
            summary: summary.clone(),
        };
        crate::output::write_atomic(&state_path, |f| {
            use std::io::Write;
            f.write_all(serde_json::to_string_pretty(&st).unwrap_or_default().as_bytes())
                .map_err(|e| crate::output::OutputError::Io { path: state_path.clone(), source: e })
        })
        .map_err(|e| ck(e.to_string()))?;
        if finished {
            break;
        }
    }
    summary.stopped = stopped;
    Ok(summary)
}

/// Adam's state as `BEVADAM1`, step count, length, then m and v (f32 LE).
fn write_adam(path: &Path, a: &Adam) -> Result<(), String> {
    let mut b = Vec::with_capacity(24 + 8 * a.m.len());
    b.extend_from_slice(b"BEVADAM1");
    b.extend_from_slice(&a.t.to_le_bytes());
    b.extend_from_slice(&(a.m.len() as u64).to_le_bytes());
    for x in a.m.iter().chain(&a.v) {
        b.extend_from_slice(&x.to_le_bytes());
    }
    crate::output::write_atomic(path, |f| {
        use std::io::Write;
        f.write_all(&b).map_err(|e| crate::output::OutputError::Io { path: path.into(), source: e })
    })
    .map_err(|e| e.to_string())
}

fn read_adam(path: &Path, lr: f64) -> Result<Adam, String> {
    let b = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let bad = || format!("{}: not an optimizer state written by `bev-batch train`", path.display());
    if b.len() < 24 || &b[..8] != b"BEVADAM1" {
        return Err(bad());
    }
    let t = u64::from_le_bytes(b[8..16].try_into().map_err(|_| bad())?);
    let n = u64::from_le_bytes(b[16..24].try_into().map_err(|_| bad())?) as usize;
    if b.len() != 24 + 8 * n {
        return Err(bad());
    }
    let f: Vec<f32> = b[24..].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let mut a = Adam::new(n, lr, 1e-7);
    a.t = t;
    a.m.copy_from_slice(&f[..n]);
    a.v.copy_from_slice(&f[n..]);
    Ok(a)
}

fn write_model(net: &DriverNet, c: &Contract, summary: &TrainSummary, o: &TrainOptions) -> Result<(), TrainError> {
    let mut c = c.clone();
    c.kind = format!("learned (bev-batch train, {})", if o.init.is_some() { "fine-tuned" } else { "from scratch" });
    c.training = serde_json::to_string(summary).unwrap_or_default();
    let mut meta = dataset::contract_metadata(&c);
    meta.insert("bev_batch.flops_per_window".into(), format!("{:.0}", net.flops_per_window(c.past_m + 1, c.future_m)));
    let m = export::to_onnx(net, c.past_m + 1, c.future_m, &meta);
    export::write(&o.out, &m)?;
    Ok(())
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn files_sha(paths: &[PathBuf]) -> Result<String, TrainError> {
    let mut h = Sha256::new();
    for p in paths {
        let bytes = std::fs::read(p).map_err(|e| TrainError::Invalid(format!("{}: {e}", p.display())))?;
        h.update(Sha256::digest(&bytes));
    }
    Ok(hex(&h.finalize()))
}
