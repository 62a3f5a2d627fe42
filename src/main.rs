//! `bev-batch` command line: validate, plan and run pipelines.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use bev_batch::config::load_pipeline;
use bev_batch::pipeline::{self, plan, RunOptions};
use bev_batch::report;

mod train_cmd;

/// Exit codes: 0 ok, 1 invalid pipeline or fatal error, 3 run finished with failed items.
const EXIT_INVALID: u8 = 1;
const EXIT_ITEMS_FAILED: u8 = 3;
/// Above this many routes `run` prints no per-route table.
const TABLE_MAX_ROUTES: usize = 100;

#[derive(Parser)]
#[command(name = "bev-batch", version, about = "Driver-specific BEV energy estimation for many routes at once")]
struct Cli {
    /// More log output (-v info, -vv debug, -vvv trace).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Check a pipeline file and report every problem with file:line:column.
    Validate { file: PathBuf },
    /// Show the stage DAG, the work items and what is cached.
    Plan {
        file: PathBuf,
        /// Restrict to these route ids.
        #[arg(long, num_args = 1..)]
        only: Vec<String>,
    },
    /// Run a pipeline.
    Run {
        file: PathBuf,
        /// Output directory (overrides the pipeline's `output.dir`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Worker threads (default: number of cores).
        #[arg(long, short)]
        jobs: Option<usize>,
        /// Restrict to these route ids.
        #[arg(long, num_args = 1..)]
        only: Vec<String>,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        /// Recompute cached features and routes (the cache is rewritten).
        #[arg(long)]
        refresh: bool,
        /// Do not write report.html / report.md at the end.
        #[arg(long)]
        no_report: bool,
        /// Recompute every item. By default a rerun into the same output
        /// directory reuses the items an earlier run finished (journal/) and
        /// computes only the failed and missing ones.
        #[arg(long)]
        fresh: bool,
        /// Routes per chunk: held in memory together and journaled together
        /// (default: 8 × jobs, at least 16).
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
        chunk_routes: Option<u64>,
        /// Compute only shard I of N (every N-th route from the I-th; 0 ≤ I < N),
        /// into `<output.dir>/shard-I-of-N` unless --out is given. Combine
        /// the shards with `bev-batch merge`.
        #[arg(long, value_parser = plan::parse_shard)]
        shard: Option<(usize, usize)>,
    },
    /// Route an O-D pair with Valhalla and write it as GeoJSON.
    Route {
        /// Origin as LAT,LON.
        #[arg(long, value_parser = parse_latlon, allow_hyphen_values = true)]
        from: (f64, f64),
        /// Destination as LAT,LON.
        #[arg(long, value_parser = parse_latlon, allow_hyphen_values = true)]
        to: (f64, f64),
        /// Output GeoJSON file.
        #[arg(short, long)]
        output: PathBuf,
        /// A tile dir made by `bev-batch valhalla build` (a server is started for the call).
        #[arg(long, conflicts_with = "url")]
        tiles: Option<PathBuf>,
        /// A running Valhalla, e.g. http://127.0.0.1:8002.
        #[arg(long)]
        url: Option<String>,
    },
    /// Write report.html and report.md for a run directory.
    Report { dir: PathBuf },
    /// Combine the output directories of `run --shard I/N` (all N shards of
    /// one plan) into the files a single run writes.
    Merge {
        #[arg(required = true, num_args = 1..)]
        dirs: Vec<PathBuf>,
        /// The merged output directory.
        #[arg(long)]
        out: PathBuf,
    },
    /// List the entities, components and row counts of a Rerun .rrd file.
    Inspect { file: PathBuf },
    /// Check driver models against the contract and print what they declare.
    Model { files: Vec<PathBuf> },
    /// Recorded trips (CSV / Parquet GPS traces with speed, SUMO FCD) →
    /// map-matched training data on the 1 m grid, split by route.
    Ingest(train_cmd::IngestArgs),
    /// Train a driver model (the paper's BiLSTM) and export it to ONNX.
    Train(train_cmd::TrainArgs),
    /// Evaluate driver models on their drivers' held-out test trips.
    Evaluate(train_cmd::EvaluateArgs),
    /// Learn drivers' stop behaviour at signals, cruise ratio and hard acceleration from their training trips, and the model's rollout from their validation trips, into a model.
    Stops(train_cmd::StopsArgs),
    /// Measure a driver model's error on a route on its drivers' validation trips, for the uncertainty stage's band.
    RouteError(train_cmd::RouteErrorArgs),
    /// Fit a vehicle's free parameters to measured energy (least squares over
    /// the VT-CPEM stage) and write the fitted vehicle file.
    Calibrate {
        /// The calibration spec (docs/calibration.md).
        spec: PathBuf,
        /// The fitted vehicle file to write (loadable with `path:` in a pipeline).
        #[arg(long)]
        out: PathBuf,
    },
    /// Build and serve local Valhalla tiles.
    Valhalla {
        #[command(subcommand)]
        command: ValhallaCommand,
    },
}

#[derive(Subcommand)]
enum ValhallaCommand {
    /// Build tiles from an OSM extract (grades from a DEM dir of .hgt tiles).
    Build {
        #[arg(long)]
        pbf: PathBuf,
        #[arg(long)]
        dem: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Serve a tile dir on 127.0.0.1 until interrupted.
    Serve {
        dir: PathBuf,
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// Write the SYNTHETIC hill terrain tile (.hgt) used for the hilly case.
    Terrain {
        #[arg(long)]
        out: PathBuf,
    },
}

fn parse_latlon(s: &str) -> Result<(f64, f64), String> {
    let (a, b) = s.split_once(',').ok_or_else(|| format!("expected LAT,LON, found `{s}`"))?;
    let p = (
        a.trim().parse::<f64>().map_err(|_| format!("bad latitude `{a}`"))?,
        b.trim().parse::<f64>().map_err(|_| format!("bad longitude `{b}`"))?,
    );
    bev_batch::features::geometry::check_point(p)?;
    Ok(p)
}

/// On SIGINT, SIGTERM or SIGHUP: stop the Valhalla servers this process
/// started (they ignore SIGTERM and would be left listening), then exit with
/// 128 + the signal's number as the default action would. Files are written
/// atomically and a run journals finished items, so a rerun completes it.
fn stop_servers_on_signals() {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP]) else {
        return tracing::warn!("could not install signal handlers: an interrupted run may leave its Valhalla server running");
    };
    std::thread::spawn(move || {
        if let Some(sig) = signals.forever().next() {
            let name = match sig {
                SIGINT => "SIGINT",
                SIGTERM => "SIGTERM",
                _ => "SIGHUP",
            };
            let n = bev_batch::valhalla::server::stop_all();
            eprintln!("bev-batch: {name} received: stopped {n} Valhalla server(s) this process started; a rerun completes an interrupted run from its journal");
            use std::io::Write;
            let _ = std::io::stdout().flush();
            // _exit, not exit: other threads are mid-work (ONNX Runtime's
            // among them), and C++ static destructors must not run under them.
            // SAFETY: ends the process; nothing runs after it.
            unsafe { libc::_exit(128 + sig) };
        }
    });
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let level = match cli.verbose {
        0 => tracing::Level::WARN,
        1 => tracing::Level::INFO,
        2 => tracing::Level::DEBUG,
        _ => tracing::Level::TRACE,
    };
    tracing_subscriber::fmt().with_max_level(level).with_writer(std::io::stderr).with_target(false).init();
    stop_servers_on_signals();

    match cli.command {
        Command::Validate { file } => match load_pipeline(&file) {
            Ok(p) => {
                // Driver models are checked against their contract here too,
                // so a bad model is found without starting a run.
                if p.drivers.iter().any(|d| d.model.is_some()) {
                    if let Err(errs) = bev_batch::resources::load_all_models(&p, 1) {
                        for e in &errs {
                            eprintln!("error: {e}");
                        }
                        eprintln!("{}: {} error(s)", file.display(), errs.len());
                        return ExitCode::from(EXIT_INVALID);
                    }
                }
                println!(
                    "{}: ok — {} routes, {} drivers, {} vehicles, {} stages",
                    file.display(),
                    p.routes.len(),
                    p.drivers.len(),
                    p.vehicles.len(),
                    p.stages.len()
                );
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("{e}");
                eprintln!("{}: {} error(s)", file.display(), e.0.len());
                ExitCode::from(EXIT_INVALID)
            }
        },
        Command::Plan { file, only } => {
            let p = match load_pipeline(&file) {
                Ok(p) => p,
                Err(e) => {
                    eprintln!("{e}");
                    return ExitCode::from(EXIT_INVALID);
                }
            };
            match plan::describe(&p, &only) {
                Ok(text) => {
                    print!("{text}");
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    ExitCode::from(EXIT_INVALID)
                }
            }
        }
        Command::Route { from, to, output, tiles, url } => route_cmd(from, to, &output, tiles, url),
        Command::Valhalla { command } => valhalla_cmd(command),
        Command::Calibrate { spec, out } => calibrate_cmd(&spec, &out),
        Command::Model { files } => model_cmd(&files),
        Command::Ingest(a) => train_cmd::ingest_cmd(a),
        Command::Train(a) => train_cmd::train_cmd(a),
        Command::Evaluate(a) => train_cmd::evaluate_cmd(a),
        Command::Stops(a) => train_cmd::stops_cmd(a),
        Command::RouteError(a) => train_cmd::route_error_cmd(a),
        Command::Report { dir } => match bev_batch::output::fleet_report::write(&dir) {
            Ok(()) => {
                println!("{}", dir.join("report.html").display());
                println!("{}", dir.join("report.md").display());
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::from(EXIT_INVALID)
            }
        },
        Command::Merge { dirs, out } => match bev_batch::pipeline::merge::merge(&dirs, &out, TABLE_MAX_ROUTES) {
            Ok(r) => {
                if r.rows.is_empty() {
                    println!("(more than {TABLE_MAX_ROUTES} routes: see aggregates.parquet and report.html)");
                } else {
                    print!("{}", report::wh_per_km_table(&r.rows));
                }
                println!("{} shards, {} items ({} failed), {} files → {}", r.shards, r.items_total, r.items_failed, r.files, out.display());
                items_exit(r.items_failed as usize)
            }
            Err(e) => fail(e),
        },
        Command::Inspect { file } => match bev_batch::output::recording::inspect(&file) {
            Ok(entities) => {
                use std::fmt::Write as _;
                let rows: usize = entities.values().map(|e| e.rows).sum();
                let mut text = format!("{}: {} entities, {rows} rows\n", file.display(), entities.len());
                for (path, e) in &entities {
                    let kind = if e.is_static { "static" } else { "temporal" };
                    let _ = writeln!(
                        text,
                        "  {path:<60} {:>7} rows  {kind:<8}  {}  [{}]",
                        e.rows,
                        e.components.join(", "),
                        e.timelines.join(", ")
                    );
                }
                // A closed pipe (`| head`) is not an error worth a panic.
                let _ = std::io::Write::write_all(&mut std::io::stdout(), text.as_bytes());
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::from(EXIT_INVALID)
            }
        },
        Command::Run { file, out, jobs, only, quiet, refresh, no_report, fresh, chunk_routes, shard } => {
            let p = match load_pipeline(&file) {
                Ok(p) => p,
                Err(e) => {
                    eprintln!("{e}");
                    return ExitCode::from(EXIT_INVALID);
                }
            };
            // The terminal table is for studies one can read; a fleet's rows
            // stay on disk (memory stays flat in the number of routes).
            let keep_rows = p.routes.len() <= TABLE_MAX_ROUTES;
            let opts = RunOptions {
                out,
                jobs,
                only,
                progress: !quiet && std::io::stderr().is_terminal(),
                refresh,
                report: !no_report,
                fresh,
                chunk_routes: chunk_routes.map(|n| n as usize),
                shard,
                keep_rows,
            };
            match pipeline::run(&p, &opts) {
                Ok(r) => {
                    if keep_rows {
                        print!("{}", report::wh_per_km_table(&r.rows));
                    } else {
                        println!("(more than {TABLE_MAX_ROUTES} routes: see aggregates.parquet and report.html)");
                    }
                    let reused = match r.items_reused {
                        0 => String::new(),
                        n => format!(", {n} reused from an earlier run"),
                    };
                    println!(
                        "{} items ({} failed{reused}) in {:.2} s, {} Valhalla requests → {}",
                        r.items_total,
                        r.items_failed,
                        r.wall_s,
                        r.valhalla_requests,
                        r.out_dir.display()
                    );
                    items_exit(r.items_failed)
                }
                Err(e) => fail(e),
            }
        }
    }
}

/// 3 when some items failed (their rows say why), else 0.
fn items_exit(failed: usize) -> ExitCode {
    if failed > 0 {
        ExitCode::from(EXIT_ITEMS_FAILED)
    } else {
        ExitCode::SUCCESS
    }
}

fn fail(msg: impl std::fmt::Display) -> ExitCode {
    eprintln!("error: {msg}");
    ExitCode::from(EXIT_INVALID)
}

fn route_cmd(from: (f64, f64), to: (f64, f64), output: &std::path::Path, tiles: Option<PathBuf>, url: Option<String>) -> ExitCode {
    use bev_batch::valhalla::{api::LatLon, Client, ClientOptions, ManagedServer};
    let mut _server = None;
    let base = match (tiles, url) {
        (Some(t), None) => {
            let dem = bev_batch::valhalla::build::read_dataset(&t).ok().and_then(|d| d.dem);
            match ManagedServer::start(&t.join("tiles"), dem.as_deref(), 1) {
                Ok(s) => {
                    let u = s.url.clone();
                    _server = Some(s);
                    u
                }
                Err(e) => return fail(e),
            }
        }
        (None, Some(u)) => u,
        _ => return fail("give --tiles DIR or --url URL"),
    };
    let client = match Client::new(&base, ClientOptions::default()) {
        Ok(c) => c,
        Err(e) => return fail(e),
    };
    match client.route(LatLon { lat: from.0, lon: from.1 }, LatLon { lat: to.0, lon: to.1 }) {
        Ok(pts) => {
            let km: f64 = pts.windows(2).map(|w| bev_batch::features::geometry::haversine_m(w[0], w[1])).sum::<f64>() / 1000.0;
            let name = output.file_stem().and_then(|s| s.to_str()).map(str::to_string);
            let r = bev_batch::sources::geojson::GeoRoute { id: name, points: pts };
            if let Err(e) = bev_batch::sources::geojson::write(output, &[r]) {
                return fail(format!("{}: {e}", output.display()));
            }
            println!("{}: {km:.3} km route written", output.display());
            ExitCode::SUCCESS
        }
        Err(e) => fail(e),
    }
}

/// `bev-batch calibrate SPEC --out FILE`: the before/after table, or every problem of the spec.
fn calibrate_cmd(spec: &std::path::Path, out: &std::path::Path) -> ExitCode {
    use bev_batch::calibrate::{self, CalibrateError};
    match calibrate::run(spec, out) {
        Ok((_, c)) => {
            print!("{}", calibrate::table(&c));
            println!("→ {}", out.display());
            ExitCode::SUCCESS
        }
        Err(CalibrateError::Spec(e)) => {
            eprintln!("{e}");
            eprintln!("{}: {} error(s)", spec.display(), e.0.len());
            ExitCode::from(EXIT_INVALID)
        }
        Err(e) => fail(e),
    }
}

/// `bev-batch model FILE…`: the contract of each driver model, or why it has none.
fn model_cmd(files: &[PathBuf]) -> ExitCode {
    let mut bad = 0;
    for f in files {
        match bev_batch::driver::DriverModel::load(f, 1) {
            Ok(m) => {
                let c = &m.contract;
                println!("{}: driver `{}` ({}), sha256 {}…", f.display(), c.driver_id, c.kind, &m.sha256[..12]);
                println!("  windows: past {} m, future {} m, stride {} m", c.past_m, c.future_m, c.stride_m);
                println!(
                    "  runtime (auto): {}",
                    match m.native() {
                        Some(n) if n.arch.cell_path => "native kernels (the paper's architecture family, with the cell-state path c^D)",
                        Some(_) => "native kernels (the paper's architecture family)",
                        None => "ONNX Runtime (not the paper's architecture family)",
                    }
                );
                let names =
                    bev_batch::driver::contract::VEHICLE_FEATURES.iter().map(|s| s.to_string()).chain(c.road_features.iter().cloned());
                for (name, sc) in names.zip(&c.past_scales) {
                    match sc {
                        Some(s) => println!("  {name:<20} standardized (mean {}, std {})", s.mean, s.std),
                        None => println!("  {name:<20} categorical (as is)"),
                    }
                }
                if let Some(fl) = c.flops_per_window {
                    println!("  {:.1} MFLOP per window", fl / 1e6);
                }
                match &c.stops {
                    Some(b) => println!(
                        "  stops: at {:.0} % of {} signals ({}), braking {:.2} m/s², pulling away {:.2} m/s², {}, standing {:.1} s (`stops: drawn`)",
                        b.stop_share * 100.0,
                        b.signals,
                        b.dip_rate.map_or("the same share on every route".to_string(), |r| format!("by the model's slowdown, rate {r:.3}")),
                        b.decel_mps2,
                        b.accel_mps2,
                        b.envelopes(),
                        b.dwell_s
                    ),
                    None => println!("  stops: none learned (`stops: drawn` refuses it; `bev-batch stops` learns them)"),
                }
                match c.cruise_ratio {
                    Some(r) => println!("  cruise ratio: {r:.3} × the reference speed (beyond the training data: the PID profile × it)"),
                    None => println!(
                        "  cruise ratio: none learned (beyond the training data: the PID profile as it is; `bev-batch stops` learns it)"
                    ),
                }
                match c.hard_accel {
                    Some(h) => println!(
                        "  hard acceleration: speeds up ≤ {:.2}, brakes ≤ {:.2} m/s² (the 95th percentiles; beyond the training data: the PID profile's limits)",
                        h.accel_mps2, h.decel_mps2
                    ),
                    None => println!(
                        "  hard acceleration: none learned (beyond the training data: the PID profile limited to the stops' braking and pulling away; `bev-batch stops` learns it)"
                    ),
                }
                let prior = c.route_error_prior.as_ref();
                match (&c.route_error, prior) {
                    (Some(r), _) => println!(
                        "  route error: {:.1} % of Wh/km on {:.1} km routes, {:.1} % on 10 km (s.d., from {} validation trips of {}{} on `{}`; the uncertainty stage draws it into its band)",
                        r.wh_per_km_rel_sd * 100.0,
                        r.km,
                        r.rel_sd_at(10.0) * 100.0,
                        r.trips,
                        r.drivers.join(", "),
                        match (r.prior_trips, prior) {
                            (0, _) => String::new(),
                            (k, Some(p)) => format!(" padded with {k} trips' worth of {}'s", p.model),
                            (k, None) => format!(" padded with {k} trips' worth of a prior's"),
                        },
                        r.vehicle
                    ),
                    (None, Some(p)) => println!(
                        "  route error: none measured; as a driver's `model:` the uncertainty stage draws its prior, {}'s (as an `ensemble:` member, the driver's model's): {:.1} % of Wh/km on {:.1} km routes, {:.1} % on 10 km (from {} validation trips of {}; `bev-batch route-error` measures this model's)",
                        p.model,
                        p.route_error.wh_per_km_rel_sd * 100.0,
                        p.route_error.km,
                        p.route_error.rel_sd_at(10.0) * 100.0,
                        p.route_error.trips,
                        p.route_error.drivers.join(", ")
                    ),
                    (None, None) => println!("  route error: none measured (the band is the drives' alone; `bev-batch route-error` measures it)"),
                }
                if let (Some(_), Some(p)) = (&c.route_error, prior) {
                    println!(
                        "  route error prior: {}'s {:.1} % on {:.1} km routes (`train --init` or `route-error --prior`; drawn if this model's is removed, as `bev-batch stops` does)",
                        p.model,
                        p.route_error.wh_per_km_rel_sd * 100.0,
                        p.route_error.km
                    );
                }
                if c.training_max.is_empty() {
                    println!(
                        "  training range: none stored (the guard takes {} s.d. above the training mean; `bev-batch stops` learns it)",
                        bev_batch::driver::domain::DEFAULT_Z
                    );
                } else {
                    let r: Vec<String> = c.training_max.iter().map(|(k, v)| format!("{k} ≤ {v:.1}")).collect();
                    println!(
                        "  training range: {} (beyond it × {:.2}: the driver stage's guard)",
                        r.join(", "),
                        1.0 + bev_batch::driver::domain::RANGE_MARGIN
                    );
                }
                match &c.rollout {
                    Some(r) => println!(
                        "  rollout: `{}` for `rollout: auto` (validation speed MAE {:.3} km/h with pid, {:.3} autoregressive, {} trips)",
                        r.chosen.name(),
                        r.mae_pid_kph,
                        r.mae_autoregressive_kph,
                        r.trips
                    ),
                    None => println!("  rollout: none chosen (`rollout: auto` runs pid; `bev-batch stops` chooses it)"),
                }
                if !c.training.is_empty() {
                    println!("  training: {}", c.training);
                }
            }
            Err(e) => {
                bad += 1;
                eprintln!("error: {e}");
            }
        }
    }
    if bad > 0 {
        ExitCode::from(EXIT_INVALID)
    } else {
        ExitCode::SUCCESS
    }
}

fn valhalla_cmd(c: ValhallaCommand) -> ExitCode {
    use bev_batch::valhalla::{build, terrain, ManagedServer};
    match c {
        ValhallaCommand::Build { pbf, dem, out } => match build::build_tiles(&pbf, dem.as_deref(), &out) {
            Ok(ds) => {
                println!("{}: dataset {} (Valhalla {}, pbf {}…)", out.display(), ds.dataset_id, ds.valhalla_version, &ds.pbf_sha256[..12]);
                ExitCode::SUCCESS
            }
            Err(e) => fail(e),
        },
        ValhallaCommand::Serve { dir, threads } => {
            let dem = build::read_dataset(&dir).ok().and_then(|d| d.dem);
            match ManagedServer::start(&dir.join("tiles"), dem.as_deref(), threads) {
                Ok(s) => {
                    println!("Valhalla serving {} at {} (pid {}); Ctrl-C to stop", dir.display(), s.url, s.pid());
                    loop {
                        std::thread::sleep(std::time::Duration::from_secs(3600));
                    }
                }
                Err(e) => fail(e),
            }
        }
        ValhallaCommand::Terrain { out } => match terrain::write_tile(&terrain::HELSINKI_HILL, &out) {
            Ok(p) => {
                let h = terrain::HELSINKI_HILL;
                println!("{}: SYNTHETIC terrain, a {} m hill (σ {} m) at {}, {}", p.display(), h.peak_m, h.sigma_m, h.lat, h.lon);
                ExitCode::SUCCESS
            }
            Err(e) => fail(format!("{}: {e}", out.display())),
        },
    }
}
