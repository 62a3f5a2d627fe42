//! The training commands of the CLI: `ingest`, `train`, `evaluate`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Args;

use bev_batch::config::load_pipeline;
use bev_batch::training::{dataset, evaluate, ingest, recorded, train};

#[derive(Args)]
pub struct IngestArgs {
    /// A pipeline whose `valhalla:`, `cache:` and route-phase stages
    /// (features, reference, pid) process the trips (its routes are ignored).
    pipeline: PathBuf,
    /// Recorded trips, `[DRIVER=]PATH` (.csv or .parquet; ours or SUMO FCD).
    /// DRIVER names the driver when the file has no driver column.
    #[arg(long, required = true, num_args = 1..)]
    trips: Vec<String>,
    /// Output directory: `<driver>.parquet` per driver and `trips.csv`.
    #[arg(long)]
    out: PathBuf,
    /// Seed of the train / validation / test split (by trip id).
    #[arg(long, default_value_t = 7)]
    seed: u64,
    #[arg(long, short)]
    jobs: Option<usize>,
    #[arg(long)]
    quiet: bool,
}

#[derive(Args)]
pub struct TrainArgs {
    /// Datasets written by `bev-batch ingest` (files, or directories of them).
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// The ONNX model to write (the best epoch, in the driver-model contract).
    #[arg(long)]
    out: PathBuf,
    /// Train on these drivers only (default: every driver in the data).
    #[arg(long, num_args = 1..)]
    drivers: Vec<String>,
    /// `bev_batch.driver_id` of the model (default: the file stem of --out).
    #[arg(long)]
    driver_id: Option<String>,
    /// Fine-tune from this model (one written by `bev-batch train`).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Road features of the model: `base` (the shipped models'), `paper`
    /// (base + elevation, absolute heading, road class, link, start-stop)
    /// or `stops` (base + `signal_stop`: whether the driver stops at each
    /// signal, from the trace; drawn by the driver stage at inference).
    #[arg(long, default_value = "base")]
    features: dataset::FeatureSet,
    /// The paper's cell-state path: the decoder's cell starts from the
    /// encoders' fused final cells (c^D) instead of zero.
    #[arg(long)]
    cell_path: bool,
    #[arg(long, default_value_t = 30)]
    epochs: usize,
    /// Epochs without a better validation loss before stopping.
    #[arg(long, default_value_t = 3)]
    patience: usize,
    #[arg(long, default_value_t = 64)]
    batch: usize,
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    /// After an epoch without a better validation loss, multiply the
    /// learning rate by this (0 < F ≤ 1; 1: constant, the paper's).
    #[arg(long, default_value_t = 1.0)]
    lr_decay: f64,
    /// Stop once `--lr-decay` takes the rate below this.
    #[arg(long)]
    lr_min: Option<f64>,
    /// Windows drawn per epoch (default: all training windows).
    #[arg(long)]
    windows_per_epoch: Option<usize>,
    /// Validation windows, a fixed seeded subset (default: all).
    #[arg(long)]
    val_windows: Option<usize>,
    /// Use only each driver's first N training trips.
    #[arg(long)]
    max_train_trips: Option<usize>,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Train N times (seeds seed, seed+1, …) and keep the best validation loss.
    #[arg(long, default_value_t = 1)]
    restarts: usize,
    /// Continue from the checkpoint of an interrupted run.
    #[arg(long)]
    resume: bool,
    /// Where checkpoints go (default: `<out>.ckpt/`).
    #[arg(long)]
    checkpoint_dir: Option<PathBuf>,
    /// Stop after the epoch that crosses this many minutes.
    #[arg(long)]
    time_budget_min: Option<f64>,
    #[arg(long)]
    quiet: bool,
}

#[derive(Args)]
pub struct EvaluateArgs {
    /// A pipeline naming the drivers (id → personalized model), the vehicle
    /// (its first) and the driver / energy stage settings.
    pipeline: PathBuf,
    /// Datasets written by `bev-batch ingest` (files, or directories of them).
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// The generic model every driver is also evaluated with.
    #[arg(long)]
    generic: PathBuf,
    /// Markdown report to write.
    #[arg(long)]
    out: PathBuf,
    /// Per-trip metrics as Parquet.
    #[arg(long)]
    table: Option<PathBuf>,
    /// Evaluate these `DRIVER=MODEL` pairs instead of the pipeline's drivers.
    #[arg(long = "model", num_args = 1..)]
    models: Vec<String>,
    /// Score every trip of the data, not only its test split (for data no
    /// model was trained on, such as another map region).
    #[arg(long)]
    all_trips: bool,
    /// Score only trips kept whole by `ingest`, not the pieces of split ones
    /// (a piece's ends are where the log broke, not where the car stopped).
    #[arg(long)]
    whole_trips: bool,
    /// Drives per trip of the profiles with drawn stops (`personalized`,
    /// `generic`): their Wh/km is the mean over these draws of which
    /// signals are red and how long they last, as the uncertainty stage's
    /// `wh_per_km_mean`. 1 scores a single drive.
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    draws: u32,
}

#[derive(Args)]
pub struct StopsArgs {
    /// A model written by `bev-batch train`; its `bev_batch.stops` is set.
    model: PathBuf,
    /// Datasets written by `bev-batch ingest` (files, or directories of them).
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// The drivers whose training trips it is learned from (default: all).
    #[arg(long, num_args = 1..)]
    drivers: Vec<String>,
    /// A model whose `bev_batch.stops` the learned behaviour is shrunk
    /// towards (the one MODEL was fine-tuned from, as `train --init` does).
    #[arg(long)]
    prior: Option<PathBuf>,
}

#[derive(Args)]
pub struct RouteErrorArgs {
    /// A model whose stops are learned (`bev-batch train` or `stops`); its
    /// `bev_batch.route_error` is set.
    model: PathBuf,
    /// A pipeline with the vehicle (its first) and the driver / energy stage
    /// settings, as `evaluate` takes it.
    #[arg(long)]
    pipeline: PathBuf,
    /// Datasets written by `bev-batch ingest` (files, or directories of them).
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// The drivers whose validation trips it is measured on, pooled: the
    /// model's own driver for a fine-tuned model, the drivers it was
    /// trained on for a generic one (another driver's trips would measure
    /// how far the model is from them).
    #[arg(long, required = true, num_args = 1..)]
    drivers: Vec<String>,
    /// Drives per trip, as `evaluate --draws`.
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u32).range(2..=10_000))]
    draws: u32,
    /// The fewest whole validation trips to measure it from; fewer (but at
    /// least one) are padded with the model's `bev_batch.route_error_prior`
    /// (the route error of the model `train --init` started from) where it
    /// holds one.
    #[arg(long, default_value_t = bev_batch::training::route_error::MIN_TRIPS as u32, value_parser = clap::value_parser!(u32).range(1..))]
    min_trips: u32,
    /// A model whose route error becomes MODEL's `bev_batch.route_error_prior`
    /// (what `train --init` records) before it is measured: it pads too few
    /// trips and is drawn until MODEL holds its own; stored even when there
    /// is no trip to measure on.
    #[arg(long)]
    prior: Option<PathBuf>,
}

/// Measure the model's error on a route on its drivers' whole validation
/// trips (how far they land from the expected drive beyond the drives'
/// spread, `training::route_error`) and store it in the model, for the
/// uncertainty stage's band. Run it after `train` or `stops`: it measures
/// the model as it then draws.
pub fn route_error_cmd(a: RouteErrorArgs) -> ExitCode {
    exit(route_error(a))
}

fn route_error(a: RouteErrorArgs) -> Result<ExitCode, Failure> {
    let p = load_pipeline(&a.pipeline)?;
    let (_, trips) = load_trips(&a.data)?;
    let drivers: std::collections::BTreeSet<String> = a.drivers.iter().cloned().collect();
    if let Some(p) = &a.prior {
        if std::fs::canonicalize(p).ok().is_some_and(|c| std::fs::canonicalize(&a.model).ok() == Some(c)) {
            return Err(Failure(format!("--prior {}: the model itself (a prior is another model's route error)", p.display())));
        }
        let Some(prior) = bev_batch::driver::DriverModel::load(p, 1)?.contract.prior_for_fine_tune(&p.display().to_string()) else {
            return Err(Failure(format!("--prior {}: the model holds no route error (`bev-batch route-error` measures it)", p.display())));
        };
        bev_batch::training::export::set_metadata(
            &a.model,
            "bev_batch.route_error_prior",
            &serde_json::to_string(&prior).unwrap_or_default(),
        )?;
    }
    let sel = evaluate::Selection { all_splits: false, whole_trips: true, validation: true };
    if let Some(d) = drivers.iter().find(|d| !trips.iter().any(|t| &t.driver == *d && sel.takes(t))) {
        let meta = bev_batch::training::export::metadata(&a.model)?;
        let stored = if a.prior.is_some() { "; --prior: stored as its `bev_batch.route_error_prior`" } else { "" };
        let meanwhile = if meta.contains_key("bev_batch.route_error_prior") && !meta.contains_key("bev_batch.route_error") {
            "; until one is measured, the uncertainty stage draws the model's `bev_batch.route_error_prior` (`bev-batch model` shows it)"
        } else {
            ""
        };
        return Err(Failure(format!(
            "driver `{d}` has no whole validation trips in the data (`ingest` splits them 70/15/15){stored}{meanwhile}"
        )));
    }
    // Measured on a copy without the route error it may hold (an older
    // one may not load), so that the model keeps it if this fails.
    let tmp = Scratch(std::env::temp_dir().join(format!("bev-batch-route-error-{}.onnx", std::process::id())));
    std::fs::copy(&a.model, &tmp.0).map_err(|e| Failure(format!("{}: {e}", a.model.display())))?;
    bev_batch::training::export::remove_metadata(&tmp.0, "bev_batch.route_error")?;
    let load = || bev_batch::driver::DriverModel::load(&tmp.0, 2).map_err(|e| Failure(format!("{}: {e}", a.model.display())));
    let model = load()?;
    if model.contract.stops.is_none() {
        return Err(Failure(format!(
            "{}: the model holds no `bev_batch.stops`, so the uncertainty stage draws no stops of its own to measure the error beyond (`bev-batch stops` learns them)",
            a.model.display()
        )));
    }
    let prior = model.contract.route_error_prior.clone();
    let mut models = BTreeMap::new();
    models.insert(drivers.iter().next().cloned().unwrap_or_default(), model);
    for d in drivers.iter().skip(1) {
        models.insert(d.clone(), load()?);
    }
    let params = p.driver_stage().map(|(_, d)| d.clone()).unwrap_or_default();
    let vehicle = p.vehicles.first().map(|v| v.id.clone()).unwrap_or_default();
    let rows = evaluate::evaluate(&p, &trips, &models, &load()?, &params, sel, a.draws as usize)?;
    let names: Vec<&str> = drivers.iter().map(String::as_str).collect();
    let r = bev_batch::training::route_error::fit(
        &rows,
        "personalized",
        &vehicle,
        a.min_trips as usize,
        prior.as_ref().map(|p| &p.route_error),
    )
    .map_err(|e| Failure(format!("{}: on the whole validation trips of {}: {e} (`--min-trips`)", a.model.display(), names.join(", "))))?;
    bev_batch::training::export::set_metadata(&a.model, "bev_batch.route_error", &serde_json::to_string(&r).unwrap_or_default())?;
    let held = |d: &str, s| bev_batch::training::bands::calibration(&rows, d, "personalized", s).map(|c| c.inside * c.trips as f64);
    let inside: f64 = names.iter().filter_map(|d| held(d, bev_batch::training::bands::Spread::Drives)).sum();
    let padded = match (&prior, r.prior_trips) {
        (Some(p), k) if k > 0 => format!(
            ", padded with {k} trips' worth of {}'s {:.1} % (its `bev_batch.route_error_prior`{}) up to --min-trips {}",
            p.model,
            p.route_error.var_at(r.km, f64::INFINITY).sqrt().min(bev_batch::driver::contract::RouteError::MAX_REL_SD) * 100.0,
            if p.route_error.vehicle == vehicle { String::new() } else { format!(", measured on `{}`", p.route_error.vehicle) },
            a.min_trips
        ),
        _ => String::new(),
    };
    println!(
        "{}: route error {:.1} % of Wh/km on {:.1} km routes (s.d. beyond the drives', from {} whole validation trips of {}, vehicle `{vehicle}`{padded}; the drives alone held {:.0} % of them in their P10–P90)",
        a.model.display(),
        r.wh_per_km_rel_sd * 100.0,
        r.km,
        r.trips,
        names.join(", "),
        inside / r.trips as f64 * 100.0
    );
    Ok(ExitCode::SUCCESS)
}

/// A scratch file, removed when dropped (whether the command succeeds or not).
struct Scratch(PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Learn the drivers' behaviour at signals, their cruise ratio and how hard
/// they speed up and brake from their training trips, and the range of the
/// speed inputs in them, choose the model's rollout on their validation
/// trips, and store all five in the model (what `train` does for the models
/// it writes).
pub fn stops_cmd(a: StopsArgs) -> ExitCode {
    exit(stops(a))
}

fn stops(a: StopsArgs) -> Result<ExitCode, Failure> {
    // A route error was measured on the drives as they were drawn before
    // (and an older one may not load): removed first.
    let had_route_error = bev_batch::training::export::metadata(&a.model)?.contains_key("bev_batch.route_error");
    bev_batch::training::export::remove_metadata(&a.model, "bev_batch.route_error")?;
    let (_, trips) = load_trips(&a.data)?;
    let train: Vec<&dataset::Trip> =
        trips.iter().filter(|t| t.split == dataset::Split::Train && (a.drivers.is_empty() || a.drivers.contains(&t.driver))).collect();
    if train.is_empty() {
        return Err(Failure(format!(
            "no training trips{} in the data",
            if a.drivers.is_empty() { String::new() } else { format!(" of {}", a.drivers.join(", ")) }
        )));
    }
    let prior = match &a.prior {
        Some(p) => Some(
            bev_batch::driver::DriverModel::load(p, 1)?
                .contract
                .stops
                .ok_or_else(|| Failure(format!("--prior {}: the model holds no `bev_batch.stops`", p.display())))?,
        ),
        None => None,
    };
    let (own, hard) = dataset::learn_stops_and_hard_accel(&train, bev_batch::stages::driver::DriverParams::default().v_floor_mps)?;
    let b = bev_batch::driver::stops::with_prior(own, prior.as_ref())
        .ok_or_else(|| Failure(format!("the {} training trips pass no traffic signal", train.len())))?;
    let json = serde_json::to_string(&b).unwrap_or_default();
    bev_batch::training::export::set_metadata(&a.model, "bev_batch.stops", &json)?;
    let ratio = dataset::learn_cruise_ratio(&train)?;
    if let Some(r) = ratio {
        bev_batch::training::export::set_metadata(&a.model, "bev_batch.cruise_ratio", &format!("{r:.4}"))?;
    }
    match hard {
        Some(h) => {
            bev_batch::training::export::set_metadata(&a.model, "bev_batch.hard_accel", &serde_json::to_string(&h).unwrap_or_default())?
        }
        None => bev_batch::training::export::remove_metadata(&a.model, "bev_batch.hard_accel")?,
    }
    let features = bev_batch::driver::DriverModel::load(&a.model, 1)?.contract.road_features;
    let range = dataset::learn_training_max(&train, &features)?;
    if range.is_empty() {
        bev_batch::training::export::remove_metadata(&a.model, "bev_batch.training_max")?;
    } else {
        bev_batch::training::export::set_metadata(&a.model, "bev_batch.training_max", &serde_json::to_string(&range).unwrap_or_default())?;
    }
    let val: Vec<&dataset::Trip> =
        trips.iter().filter(|t| t.split == dataset::Split::Validation && (a.drivers.is_empty() || a.drivers.contains(&t.driver))).collect();
    // Last: the dip rate is fitted on the model's profile as it now runs
    // (its cruise ratio and training range decide where it hands over), on
    // trips it was not fitted to (`signal_rate::fit`).
    let b = bev_batch::training::signal_rate::store(&a.model, &train, &val)?.unwrap_or(b);
    let rollout = choose_rollout(&a.model, &val)?;
    println!(
        "{}: stops at {:.0} % of {} signals ({}), brakes {:.2} m/s², pulls away {:.2} m/s² ({}), stands {:.1} s; cruises at {}{} (from {} training trips); {rollout}",
        a.model.display(),
        b.stop_share * 100.0,
        b.signals,
        b.dip_rate.map_or("no dip rate".to_string(), |r| format!("dip rate {r:.3}")),
        b.decel_mps2,
        b.accel_mps2,
        b.envelopes(),
        b.dwell_s,
        ratio.map_or("no learned ratio".to_string(), |r| format!("{r:.3} × the reference speed")),
        hard.map_or(String::new(), |h| format!(", speeds up ≤ {:.2} and brakes ≤ {:.2} m/s² (p95)", h.accel_mps2, h.decel_mps2)),
        train.len()
    );
    if had_route_error {
        println!("  its route error is removed: measure it again with `bev-batch route-error`");
    }
    Ok(ExitCode::SUCCESS)
}

/// A command's error, from any error that displays (so that `?` works on
/// every error type a command meets); printed by [`exit`].
struct Failure(String);

impl<E: std::fmt::Display> From<E> for Failure {
    fn from(e: E) -> Failure {
        Failure(e.to_string())
    }
}

/// A command's exit code: its own on success, 1 after printing the error.
fn exit(r: Result<ExitCode, Failure>) -> ExitCode {
    r.unwrap_or_else(|Failure(msg)| {
        eprintln!("error: {msg}");
        ExitCode::from(1)
    })
}

/// The dataset files given (files, or directories of them) and their trips.
fn load_trips(paths: &[PathBuf]) -> Result<(Vec<PathBuf>, Vec<dataset::Trip>), String> {
    let files = data_files(paths)?;
    let trips = dataset::load(&files).map_err(|e| e.to_string())?;
    Ok((files, trips))
}

/// Dataset files: the given files, and the `.parquet` files of given dirs.
fn data_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>, String> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| format!("{}: {e}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.extension().is_some_and(|x| x == "parquet"))
                .collect();
            v.sort();
            if v.is_empty() {
                return Err(format!("{}: no .parquet datasets in this directory", p.display()));
            }
            out.extend(v);
        } else if p.exists() {
            out.push(p.clone());
        } else {
            return Err(format!("{}: no such file", p.display()));
        }
    }
    Ok(out)
}

pub fn ingest_cmd(a: IngestArgs) -> ExitCode {
    exit(ingest_trips(a))
}

fn ingest_trips(a: IngestArgs) -> Result<ExitCode, Failure> {
    let p = load_pipeline(&a.pipeline)?;
    let mut trips = Vec::new();
    let mut unreadable = 0;
    for spec in &a.trips {
        let (driver, path) = match spec.split_once('=') {
            Some((d, f)) if !d.is_empty() && !d.contains('/') => (Some(d), Path::new(f)),
            _ => (None, Path::new(spec.as_str())),
        };
        match recorded::read(path, driver) {
            Ok(t) => trips.extend(t),
            Err(e) => {
                eprintln!("error: {e}");
                unreadable += 1;
            }
        }
    }
    if trips.is_empty() {
        return Err(Failure("no trips read".into()));
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(a.jobs.unwrap_or(0)).build();
    let run = || {
        ingest::ingest(
            &p,
            &trips,
            &ingest::MatchLimits::default(),
            a.seed,
            &a.out,
            !a.quiet && std::io::IsTerminal::is_terminal(&std::io::stderr()),
        )
    };
    let outcomes = pool?.install(run)?;
    let mut by: BTreeMap<(String, &str), usize> = BTreeMap::new();
    let mut reasons: BTreeMap<String, usize> = BTreeMap::new();
    for o in &outcomes {
        *by.entry((o.driver.clone(), if o.rejected.is_some() { "rejected" } else { "accepted" })).or_default() += 1;
        if let Some(r) = &o.rejected {
            // Group reasons by their text before the first number.
            let key: String = r.split(|c: char| c.is_ascii_digit()).next().unwrap_or(r).trim().to_string();
            *reasons.entry(key).or_default() += 1;
        }
    }
    let drivers: std::collections::BTreeSet<&String> = outcomes.iter().map(|o| &o.driver).collect();
    for d in drivers {
        let acc = by.get(&(d.clone(), "accepted")).copied().unwrap_or(0);
        let rej = by.get(&(d.clone(), "rejected")).copied().unwrap_or(0);
        let mine = || outcomes.iter().filter(|o| &o.driver == d);
        let (rec, kept): (f64, f64) = (mine().map(|o| o.recorded_m).sum(), mine().map(|o| o.kept_m).sum());
        let split = mine().filter(|o| o.rejected.is_none() && !o.dropped.is_empty()).count();
        println!(
            "{d}: {acc} trips accepted ({split} of them in pieces), {rej} rejected; {:.1} % of {:.1} km recorded kept → {}",
            100.0 * kept / rec.max(1e-9),
            rec / 1000.0,
            a.out.join(format!("{d}.parquet")).display()
        );
    }
    for (r, n) in reasons {
        println!("  rejected {n}×: {r}…");
    }
    println!("per trip: {}", a.out.join("trips.csv").display());
    Ok(if unreadable > 0 { ExitCode::from(3) } else { ExitCode::SUCCESS })
}

pub fn train_cmd(a: TrainArgs) -> ExitCode {
    exit(train_model(a))
}

fn train_model(a: TrainArgs) -> Result<ExitCode, Failure> {
    let data = data_files(&a.data)?;
    let mut o = train::TrainOptions::new(data, a.out.clone());
    if let Some(d) = a.driver_id {
        o.driver_id = d;
    }
    o.drivers = a.drivers;
    o.init = a.init;
    o.features = a.features;
    o.cell_path = a.cell_path;
    o.epochs = a.epochs;
    o.patience = a.patience.max(1);
    o.batch = a.batch.max(1);
    o.lr = a.lr;
    if !(a.lr_decay > 0.0 && a.lr_decay <= 1.0) {
        return Err(format!("--lr-decay {}: expected a factor in (0, 1] (1: a constant rate)", a.lr_decay).into());
    }
    o.lr_decay = a.lr_decay;
    if let Some(m) = a.lr_min {
        if !(m > 0.0 && m < a.lr) {
            return Err(format!("--lr-min {m}: expected a rate above 0 and below --lr {}", a.lr).into());
        }
        if a.lr_decay >= 1.0 {
            return Err(format!("--lr-min {m}: the rate only falls with --lr-decay below 1 (it is {})", a.lr_decay).into());
        }
    }
    o.lr_min = a.lr_min;
    o.windows_per_epoch = a.windows_per_epoch;
    o.val_windows = a.val_windows;
    o.max_train_trips = a.max_train_trips;
    o.seed = a.seed;
    o.restarts = a.restarts;
    o.resume = a.resume;
    o.time_budget_min = a.time_budget_min;
    o.progress = !a.quiet && std::io::IsTerminal::is_terminal(&std::io::stderr());
    if let Some(c) = a.checkpoint_dir {
        o.checkpoint_dir = c;
    }
    let s = train::train(&o)?;
    let (_, trips) = load_trips(&o.data)?;
    let val: Vec<&dataset::Trip> =
        trips.iter().filter(|t| t.split == dataset::Split::Validation && (o.drivers.is_empty() || o.drivers.contains(&t.driver))).collect();
    let rollout = choose_rollout(&o.out, &val)?;
    println!(
        "{}: best epoch {} of {} (validation loss {:.4}, RMSE {:.2} km/h; {}), restart {} of {}, {} training windows, {:.0} s ({:.0} windows/s)",
        o.out.display(),
        s.best_epoch,
        s.epochs_run,
        s.best_val_loss,
        s.best_val_rmse_kph,
        s.stopped,
        s.best_restart + 1,
        s.restart_val_loss.len().max(1),
        s.windows_train,
        s.wall_s,
        s.windows_per_s
    );
    println!("{}: {rollout}", o.out.display());
    Ok(ExitCode::SUCCESS)
}

/// Choose the rollout of the model at `path` on validation trips `val`
/// (`training::rollout`), store it as `bev_batch.rollout`, and say what was chosen.
fn choose_rollout(path: &Path, val: &[&dataset::Trip]) -> Result<String, Failure> {
    let model = bev_batch::driver::model::DriverModel::load(path, 1)?;
    match bev_batch::training::rollout::choose(&model, val)? {
        Some(r) => {
            bev_batch::training::export::set_metadata(path, "bev_batch.rollout", &serde_json::to_string(&r).unwrap_or_default())?;
            Ok(format!(
                "rollout `{}` for `rollout: auto` (validation speed MAE {:.3} km/h with `pid`, {:.3} with `autoregressive`, {} trips)",
                r.chosen.name(),
                r.mae_pid_kph,
                r.mae_autoregressive_kph,
                r.trips
            ))
        }
        None => {
            bev_batch::training::export::remove_metadata(path, "bev_batch.rollout")?;
            Ok("no rollout chosen (no validation metre to predict): `rollout: auto` runs `pid`".into())
        }
    }
}

pub fn evaluate_cmd(a: EvaluateArgs) -> ExitCode {
    exit(evaluate_models(a))
}

fn evaluate_models(a: EvaluateArgs) -> Result<ExitCode, Failure> {
    let p = load_pipeline(&a.pipeline)?;
    let (data, trips) = load_trips(&a.data)?;
    let load = |path: &Path| bev_batch::driver::DriverModel::load(path, 2);
    let mut models = BTreeMap::new();
    let mut named: Vec<(String, PathBuf)> = p.drivers.iter().filter_map(|d| d.model.clone().map(|m| (d.id.clone(), m))).collect();
    if !a.models.is_empty() {
        named.clear();
        for s in &a.models {
            match s.split_once('=') {
                Some((d, m)) if !d.is_empty() && !m.is_empty() => named.push((d.to_string(), PathBuf::from(m))),
                _ => return Err(Failure(format!("--model `{s}`: expected DRIVER=MODEL.onnx"))),
            }
        }
    }
    for (id, m) in &named {
        models.insert(id.clone(), load(m)?);
    }
    let generic = load(&a.generic)?;
    let params = p.driver_stage().map(|(_, d)| d.clone()).unwrap_or_default();
    let sel = evaluate::Selection { all_splits: a.all_trips, whole_trips: a.whole_trips, validation: false };
    let rows = evaluate::evaluate(&p, &trips, &models, &generic, &params, sel, a.draws as usize)?;
    let vehicle = p.vehicles.first().map(|v| v.id.clone()).unwrap_or_default();
    let header = format!(
        "{}{} of {} ({} trips), vehicle `{vehicle}`, models: {}; generic {}.\n",
        if a.all_trips { "Every trip" } else { "Test split" },
        if a.whole_trips { " (trips kept whole only, no pieces)" } else { "" },
        data.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(", "),
        rows.len(),
        named.iter().map(|(d, m)| format!("{d} = {}", m.display())).collect::<Vec<_>>().join(", "),
        a.generic.display()
    );
    let md = evaluate::report(&rows, &header);
    print!("{md}");
    std::fs::write(&a.out, &md).map_err(|e| Failure(format!("{}: {e}", a.out.display())))?;
    if let Some(t) = &a.table {
        bev_batch::output::write_parquet(t, &mut evaluate::table(&rows)?)?;
    }
    Ok(ExitCode::SUCCESS)
}
