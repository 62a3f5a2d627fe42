//! `bev-batch train`: the paper's recipe — Adam (lr 1e-4, Keras' ε 1e-7),
//! MSE on the standardized speed, up to 30 epochs with early stopping on
//! the validation loss (the best epoch's weights are kept), stride-10
//! windows with end padding, continuous features standardized with the
//! training set's statistics, categorical ones as they are.
//!
//! After every epoch the trainer writes a checkpoint (`model.bpk`,
//! `optim.bpk`, `state.json`) into the checkpoint directory; `--resume`
//! continues from it when the data and settings are the same. The best
//! epoch is exported to `--out` as it happens, so a stopped run still
//! leaves its best model.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::dataset::{self, Batch, Prepared, Split, Window};
use super::export;
use super::model::DriverNet;
use crate::driver::contract::Contract;
use crate::sources::od::SplitMix64;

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
    pub epochs: usize,
    pub patience: usize,
    pub batch: usize,
    pub lr: f64,
    /// Windows drawn (without replacement) per epoch; `None`: all.
    pub windows_per_epoch: Option<usize>,
    /// Validation windows (a fixed, seeded subset); `None`: all.
    pub val_windows: Option<usize>,
    /// Use only the first N training trips of each driver (fine-tuning studies).
    pub max_train_trips: Option<usize>,
    pub seed: u64,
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
            epochs: 30,
            patience: 3,
            batch: 64,
            lr: 1e-4,
            windows_per_epoch: None,
            val_windows: None,
            max_train_trips: None,
            seed: 7,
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
    pub epochs_run: usize,
    pub best_epoch: usize,
    /// MSE on the standardized speed.
    pub best_val_loss: f64,
    pub best_val_rmse_kph: f64,
    pub train_loss: Vec<f64>,
    pub val_loss: Vec<f64>,
    pub stopped: String,
    pub lr: f64,
    pub batch: usize,
    pub windows_per_epoch: Option<usize>,
    pub seed: u64,
    pub wall_s: f64,
}

/// Checkpoint bookkeeping (`state.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
struct State {
    fingerprint: String,
    epoch: usize,
    best: f64,
    bad_epochs: usize,
    summary: TrainSummary,
}

fn mse(pred: Tensor<3>, target: Tensor<2>) -> Tensor<1> {
    let [n, t, _] = pred.dims();
    (pred.reshape([n, t]) - target).powi_scalar(2).mean()
}

fn tensors(b: &Batch, c: &Contract, device: &Device) -> (Tensor<3>, Tensor<3>, Tensor<2>) {
    let past = Tensor::from_data(TensorData::new(b.past.clone(), [b.n, c.past_m + 1, c.n_past()]), device);
    let fut = Tensor::from_data(TensorData::new(b.future.clone(), [b.n, c.future_m, c.n_road()]), device);
    let tgt = Tensor::from_data(TensorData::new(b.target.clone(), [b.n, c.future_m]), device);
    (past, fut, tgt)
}

fn shuffle<T>(v: &mut [T], rng: &mut SplitMix64) {
    for i in (1..v.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        v.swap(i, j);
    }
}

/// Mean loss of `net` (no dropout) over `ws`.
pub fn evaluate_loss(net: &DriverNet, trips: &[Prepared], c: &Contract, ws: &[Window], batch: usize, device: &Device) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for chunk in ws.chunks(batch.max(1)) {
        let b = dataset::batch(trips, c, chunk);
        let (p, f, t) = tensors(&b, c, device);
        let l: f32 = mse(net.forward(p, f), t).into_scalar();
        sum += l as f64 * chunk.len() as f64;
        n += chunk.len();
    }
    sum / n.max(1) as f64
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
    let road: Vec<String> = dataset::TRAIN_ROAD.iter().map(|s| s.to_string()).collect();
    let device = Device::flex();
    let ad = device.clone().autodiff();
    // The contract: a base model's when fine-tuning (its scaler, so the
    // weights keep meaning what they meant), else fitted to this data.
    let provisional = dataset::fit_contract(&o.driver_id, &road, &[]);
    let train_p = dataset::prepare(&train_trips, &provisional)?;
    let val_p = dataset::prepare(&val_trips, &provisional)?;
    let (mut contract, mut net) = match &o.init {
        Some(base) => {
            let meta = export::metadata(base)?;
            let c = Contract::from_metadata(&meta.into_iter().collect())
                .map_err(|e| TrainError::Invalid(format!("{}: {}", base.display(), e.join("; "))))?;
            if c.road_features != road || (c.past_m, c.future_m) != (dataset::PAST_M, dataset::FUTURE_M) {
                return Err(TrainError::Invalid(format!(
                    "{}: its features or window ({} m / {} m, {}) differ from the trainer's; cannot fine-tune from it",
                    base.display(), c.past_m, c.future_m, c.road_features.join(",")
                )));
            }
            (c, export::from_onnx(base, &ad)?)
        }
        None => {
            ad.seed(o.seed);
            (dataset::fit_contract(&o.driver_id, &road, &train_p), DriverNet::new(road.len(), &ad))
        }
    };
    contract.driver_id = o.driver_id.clone();
    contract.stride_m = dataset::STRIDE_M;
    let mut train_w = dataset::windows(&train_p, &contract);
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
    let mut summary = TrainSummary {
        data: o.data.iter().map(|p| p.display().to_string()).collect(),
        data_sha256: files_sha(&o.data)?,
        drivers,
        trips,
        windows_train: train_w.len(),
        windows_validation: val_w.len(),
        init: o.init.as_ref().map(|p| p.display().to_string()),
        lr: o.lr,
        batch: o.batch,
        windows_per_epoch: o.windows_per_epoch,
        seed: o.seed,
        ..Default::default()
    };
    let fingerprint = hex(&Sha256::digest(
        format!("{}|{:?}|{:?}|{}|{}|{:?}|{:?}|{}", summary.data_sha256, o.drivers, o.init, o.batch, o.lr, o.windows_per_epoch, o.max_train_trips, o.seed)
            .as_bytes(),
    ));
    let mut optim = AdamConfig::new().with_epsilon(1e-7).init();
    let (mut start, mut best, mut bad) = (0usize, f64::INFINITY, 0usize);
    std::fs::create_dir_all(&o.checkpoint_dir).map_err(|e| TrainError::Invalid(format!("{}: {e}", o.checkpoint_dir.display())))?;
    let state_path = o.checkpoint_dir.join("state.json");
    if o.resume {
        let s: State = std::fs::read_to_string(&state_path)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .ok_or_else(|| TrainError::Invalid(format!("--resume: no readable checkpoint at {}", state_path.display())))?;
        if s.fingerprint != fingerprint {
            return Err(TrainError::Invalid(format!(
                "--resume: the checkpoint in {} was made with other data or settings; start without --resume (or delete it)",
                o.checkpoint_dir.display()
            )));
        }
        net = net
            .try_load_file(o.checkpoint_dir.join("model.bpk"))
            .map_err(|e| TrainError::Invalid(format!("--resume: {}: {e:?}", o.checkpoint_dir.join("model.bpk").display())))?;
        optim = optim
            .load(o.checkpoint_dir.join("optim.bpk"))
            .map_err(|e| TrainError::Invalid(format!("--resume: {}: {e:?}", o.checkpoint_dir.join("optim.bpk").display())))?;
        (start, best, bad) = (s.epoch, s.best, s.bad_epochs);
        let wall = s.summary.wall_s;
        summary = TrainSummary { wall_s: wall, ..s.summary };
        eprintln!("resuming after epoch {start} (best validation loss {best:.4})");
    }
    let s = contract.speed_scale.std * 3.6;
    if start == 0 {
        let v0 = evaluate_loss(&net.valid(), &val_p, &contract, &val_w, 256, &device);
        eprintln!("epoch 0: validation loss {v0:.4} (before training)");
        // Fine-tuning: the base model is the one to beat; if no epoch does,
        // the result is the base model (with this training's summary).
        if o.init.is_some() {
            best = v0;
            summary.best_val_loss = v0;
            summary.best_val_rmse_kph = v0.sqrt() * s;
            write_model(&net.valid(), &contract, &summary, o)?;
        }
    }
    let mut stopped = "max_epochs".to_string();
    let run_start = Instant::now();
    for epoch in start + 1..=o.epochs {
        let te = Instant::now();
        let mut erng = SplitMix64::new(o.seed.wrapping_mul(31).wrapping_add(epoch as u64));
        shuffle(&mut train_w, &mut erng);
        let ws: &[Window] = match o.windows_per_epoch {
            Some(k) => &train_w[..k.min(train_w.len())],
            None => &train_w,
        };
        let steps = ws.len().div_ceil(o.batch.max(1));
        let bar = crate::report::progress_bar(steps as u64, o.progress, &format!("steps, epoch {epoch}/{}", o.epochs));
        let (mut sum, mut n) = (0.0, 0usize);
        for chunk in ws.chunks(o.batch.max(1)) {
            let b = dataset::batch(&train_p, &contract, chunk);
            let (p, f, t) = tensors(&b, &contract, &ad);
            let loss = mse(net.forward(p, f), t);
            let l: f32 = loss.clone().into_scalar();
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            net = optim.step(o.lr, net, grads);
            sum += l as f64 * chunk.len() as f64;
            n += chunk.len();
            bar.set_message(format!("loss {:.4}", sum / n as f64));
            bar.inc(1);
        }
        bar.finish_and_clear();
        let train_loss = sum / n.max(1) as f64;
        let val = evaluate_loss(&net.valid(), &val_p, &contract, &val_w, 256, &device);
        summary.train_loss.push(train_loss);
        summary.val_loss.push(val);
        summary.epochs_run = epoch;
        let improved = val < best;
        eprintln!(
            "epoch {epoch}/{}: train loss {train_loss:.4}, validation loss {val:.4} (RMSE {:.2} km/h){}  [{:.0} s]",
            o.epochs,
            val.sqrt() * s,
            if improved { ", best so far" } else { "" },
            te.elapsed().as_secs_f64()
        );
        if improved {
            best = val;
            bad = 0;
            summary.best_epoch = epoch;
            summary.best_val_loss = val;
            summary.best_val_rmse_kph = val.sqrt() * s;
        } else {
            bad += 1;
        }
        summary.wall_s += te.elapsed().as_secs_f64();
        if improved {
            write_model(&net.valid(), &contract, &summary, o)?;
        }
        // Checkpoint after the epoch (model, optimizer, bookkeeping).
        let ck = |e: String| TrainError::Invalid(format!("checkpoint in {}: {e}", o.checkpoint_dir.display()));
        net.clone().save_file(o.checkpoint_dir.join("model.bpk")).map_err(|e| ck(format!("{e:?}")))?;
        optim.save(o.checkpoint_dir.join("optim.bpk")).map_err(|e| ck(format!("{e:?}")))?;
        let st = State { fingerprint: fingerprint.clone(), epoch, best, bad_epochs: bad, summary: summary.clone() };
        crate::output::write_atomic(&state_path, |f| {
            use std::io::Write;
            f.write_all(serde_json::to_string_pretty(&st).unwrap_or_default().as_bytes())
                .map_err(|e| crate::output::OutputError::Io { path: state_path.clone(), source: e })
        })
        .map_err(|e| ck(e.to_string()))?;
        if bad >= o.patience {
            stopped = format!("early stopping: no improvement in {} epochs", o.patience);
            break;
        }
        if o.time_budget_min.is_some_and(|m| run_start.elapsed().as_secs_f64() > m * 60.0) {
            stopped = format!("time budget of {} min reached", o.time_budget_min.unwrap_or(0.0));
            break;
        }
    }
    summary.stopped = stopped;
    if summary.epochs_run == 0 {
        return Err(TrainError::Invalid("no epoch was trained (is --epochs above the checkpoint's epoch?)".into()));
    }
    if summary.best_epoch == 0 {
        eprintln!("no epoch beat the base model's validation loss {best:.4}: {} is the base model", o.out.display());
    }
    // Rewrite the best model with the final summary (how training ended).
    let best_net = export::from_onnx(&o.out, &device)?;
    write_model(&best_net, &contract, &summary, o)?;
    Ok(summary)
}

fn write_model(net: &DriverNet, c: &Contract, summary: &TrainSummary, o: &TrainOptions) -> Result<(), TrainError> {
    let mut c = c.clone();
    c.kind = format!("learned (bev-batch train, {})", if o.init.is_some() { "fine-tuned" } else { "from scratch" });
    c.training = serde_json::to_string(summary).unwrap_or_default();
    let mut meta = dataset::contract_metadata(&c);
    meta.insert("bev_batch.flops_per_window".into(), format!("{:.0}", flops_per_window(net, &c)));
    let m = export::to_onnx(net, c.past_m + 1, c.future_m, &meta);
    export::write(&o.out, &m)?;
    Ok(())
}

/// 2 × multiply-adds of one window (LSTM gates and dense layers).
pub fn flops_per_window(net: &DriverNet, c: &Contract) -> f64 {
    let lstm = |l: &super::model::Lstm, steps: usize| {
        let [d, h4] = l.w.dims();
        2.0 * steps as f64 * (d * h4 + (h4 / 4) * h4) as f64
    };
    let (tp, tf) = (c.past_m + 1, c.future_m);
    lstm(&net.enc_p_fw, tp) * 2.0
        + lstm(&net.enc_f_fw, tf) * 2.0
        + lstm(&net.dec, tf)
        + lstm(&net.post_fw, tf) * 2.0
        + 2.0 * (net.fuse1.w.dims()[0] * net.fuse1.w.dims()[1] + net.fuse2.w.dims()[0] * net.fuse2.w.dims()[1]) as f64
        + 2.0 * tf as f64 * net.td.w.dims()[0] as f64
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
