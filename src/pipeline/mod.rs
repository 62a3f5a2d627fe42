//! The engine: work items (routes × drivers × vehicles) mapped over rayon,
//! each item's columns flowing through the stages in DAG order.

pub mod driver_phase;
pub mod journal;
pub mod merge;
pub mod plan;

use std::collections::{HashMap, HashSet};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use indicatif::{ProgressBar, ProgressStyle};
use polars::prelude::{Column, SortMultipleOptions};
use rayon::prelude::*;

use crate::config::Pipeline;
use crate::output::aggregates::{self, AggregateRow};
use crate::output::{self, manifest, trajectories, OutputError};
use crate::resources::{Needs, Resources};
use crate::sources;
use crate::stages::{Scope, StageContext};

pub use plan::{work_items, WorkItem};

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("{0}")]
    Plan(String),
    #[error("cannot start {0} worker threads: {1}")]
    Pool(usize, String),
    #[error(transparent)]
    Output(#[from] OutputError),
    #[error("building aggregates: {0}")]
    Polars(#[from] polars::prelude::PolarsError),
    #[error("{}", .0.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("\n"))]
    Models(Vec<crate::driver::DriverError>),
    #[error("{0}: another bev-batch run is writing to this output directory (wait for it, or use --out)")]
    Locked(PathBuf),
}

#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Overrides the pipeline's `output.dir`.
    pub out: Option<PathBuf>,
    /// Worker threads; default: the number of cores.
    pub jobs: Option<usize>,
    /// Restrict to these route ids.
    pub only: Vec<String>,
    pub progress: bool,
    /// Recompute cached features and routes.
    pub refresh: bool,
    /// Write the fleet report at the end (when the pipeline's `output.report` allows).
    pub report: bool,
    /// Compute every item, ignoring finished items journaled by an earlier
    /// run into the same output directory.
    pub fresh: bool,
    /// Routes per chunk (default 8 × workers, at least 16). A chunk's
    /// route data is held in memory at once, and its finished items are
    /// journaled together when it ends.
    pub chunk_routes: Option<usize>,
    /// Run only shard `(index, count)` of the plan (see [`plan::shard`]).
    pub shard: Option<(usize, usize)>,
    /// Return every aggregate row in [`RunReport::rows`] (the library's
    /// default). A fleet run from the command line leaves them on disk.
    pub keep_rows: bool,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions { out: None, jobs: None, only: Vec::new(), progress: false, refresh: false, report: true, fresh: false, chunk_routes: None, shard: None, keep_rows: true }
    }
}

/// What a run did.
#[derive(Clone, Debug)]
pub struct RunReport {
    pub out_dir: PathBuf,
    /// The aggregate rows in plan order (empty unless `keep_rows`).
    pub rows: Vec<AggregateRow>,
    pub items_total: usize,
    pub items_failed: usize,
    /// Items taken from the journal of an earlier run, not computed again.
    pub items_reused: usize,
    pub wall_s: f64,
    /// Requests sent to Valhalla during the run.
    pub valhalla_requests: u64,
    /// Restarts of the Valhalla server the run started, after it died.
    pub valhalla_restarts: u32,
}

pub fn run(p: &Pipeline, opts: &RunOptions) -> Result<RunReport, RunError> {
    let started = Instant::now();
    let started_unix = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    // Shards of one plan write to their own directories (`bev-batch merge`
    // combines them); by default beside each other under `output.dir`.
    let out_dir = match (&opts.out, opts.shard) {
        (Some(o), _) => o.clone(),
        (None, Some((i, n))) => p.output.dir.join(format!("shard-{i}-of-{n}")),
        (None, None) => p.output.dir.clone(),
    };
    let plan = plan::Plan::new(p, &opts.only, opts.shard).map_err(RunError::Plan)?;
    if p.features_stage().is_some_and(|f| f.elevation == crate::stages::features::Elevation::Flat) {
        tracing::warn!(
            "elevation: flat — no DEM, every route is level (grade 0): the grade's share of the energy is missing; \
             build the map with `bev-batch valhalla build --dem DIR` for real grades"
        );
    }
    let jobs = opts.jobs.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)).max(1);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(jobs)
        .build()
        .map_err(|e| RunError::Pool(jobs, e.to_string()))?;
    std::fs::create_dir_all(&out_dir).map_err(|source| OutputError::Io { path: out_dir.clone(), source })?;
    let _lock = lock(&out_dir)?;
    journal::remove_stale_temps(&out_dir);
    // Items an earlier run into this directory finished (same inputs, same
    // configuration, files all present) are reused, not recomputed.
    // Keys are computed per item when needed, never held for the whole plan:
    // on a resume, only those of journaled items (key → plan index).
    let keys = journal::ItemKeys::new(p)?;
    let jr = journal::Journal::new(&out_dir);
    let (reused_rows, done) = if opts.fresh || opts.refresh {
        (None, HashSet::new())
    } else {
        let journaled = jr.keys();
        let index: HashMap<String, u32> = if journaled.is_empty() {
            HashMap::new()
        } else {
            (0..plan.len()).filter_map(|ix| Some(keys.key(&plan.item(ix))).filter(|k| journaled.contains(k)).map(|k| (k, ix as u32))).collect()
        };
        jr.load_frame(&index)
    };
    let items_reused = done.len();

    // What the stages need, built once before any route: the PID tables
    // (not when every item is reused: nothing will ask for them) and the
    // driver models, each loaded and checked first. A model call runs while
    // the rayon workers wait, so its sessions get every core.
    let needs = Needs { pid_tables: plan.len() > items_reused, models: Some(jobs), refresh: opts.refresh };
    let res = Resources::build(p, needs).map_err(RunError::Models)?;
    if p.output.figures {
        output::figures::register_font().map_err(RunError::Plan)?;
    }
    let busy: Vec<AtomicU64> = p.stages.iter().map(|_| AtomicU64::new(0)).collect();
    let bar = if opts.progress { ProgressBar::new((plan.len() - items_reused) as u64) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} items  {elapsed_precise} (eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    tracing::info!(items = plan.len(), reused = items_reused, jobs, out = %out_dir.display(), "run {}", p.name);
    let phase = p.phases();
    let driver_stage = p.driver_stage();
    let models = &res.models;
    let rc = RunCtx { p, out_dir: &out_dir, busy: &busy, res: &res, phase: &phase };
    let mut inference = crate::driver::batch::BatchStats::default();
    // Routes go through in chunks: the route stages of a chunk in parallel,
    // then the chunk's windows in batched model calls, then its items in
    // parallel. Memory is bounded by the chunk, not by the number of routes.
    let chunk = opts.chunk_routes.unwrap_or((jobs * 8).max(16)).max(1);
    // Each chunk's rows (aggregates columns, `plan_index`, and for finished
    // items `item_key` and `artifacts`) are spilled to disk in plan order;
    // the final tables are assembled from the spills in batches at the end.
    let mut spills: Vec<journal::Spill> = Vec::new();
    let mut failed_items = 0usize;
    // Items still to compute, grouped by route (routes in plan order), made
    // chunk by chunk: each worker takes a route, computes its route-phase
    // stages once, then runs its drivers × vehicles. Entries are (plan
    // index, item, key).
    let mut next_route = 0;
    loop {
        let mut part: Vec<(usize, Vec<(usize, WorkItem, String)>)> = Vec::new();
        while part.len() < chunk && next_route < plan.routes() {
            let route_part = keys.route_part(plan.route_indices()[next_route]);
            let its: Vec<(usize, WorkItem, String)> = plan
                .route_items(next_route)
                .map(|ix| {
                    let it = plan.item(ix);
                    (ix, it, keys.key_with(&route_part, &it))
                })
                .filter(|(_, _, k)| !done.contains(k))
                .collect();
            if !its.is_empty() {
                part.push((its[0].1.route, its));
            }
            next_route += 1;
        }
        if part.is_empty() {
            break;
        }
        let part = &part[..];
        let bases: Vec<Result<crate::frames::ItemData, String>> =
            pool.install(|| part.par_iter().map(|(ri, _)| rc.route_base(*ri)).collect());
        // [driver][route of the chunk]: the route data with the driver's prediction.
        let by_driver = match driver_stage {
            Some((si, dp)) => {
                let t0 = Instant::now();
                let routes: Vec<usize> = part.iter().map(|(ri, _)| *ri).collect();
                let (by_driver, stats) = pool.install(|| driver_phase::run(&rc, si, dp, models, &routes, &bases));
                inference.add(&stats);
                busy[si].fetch_add(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
                by_driver
            }
            None => Vec::new(),
        };
        let rows: Vec<Vec<(usize, Vec<AggregateRow>)>> = pool.install(|| {
            part.par_iter()
                .enumerate()
                .map(|(k, (_, its))| {
                    let mut rows = Vec::new();
                    for (ix, it, _) in its {
                        let data = if by_driver.is_empty() { &bases[k] } else { &by_driver[it.driver][k] };
                        rows.push((*ix, rc.item(it, data)));
                        bar.inc(1);
                    }
                    rows
                })
                .collect()
        });
        // The chunk's finished items go to the journal as one part, after
        // their files: a run killed from here on keeps them.
        // `rows` come in the order of `part`'s items (per route, in order).
        let (mut chunk_rows, mut row_keys, mut arts, mut row_plan) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for ((ix, r), (_, it, key)) in rows.into_iter().flatten().zip(part.iter().flat_map(|(_, its)| its)) {
            let ok = r.iter().all(|x| x.error.is_none());
            failed_items += usize::from(!ok);
            let a = if ok { rc.artifacts(it, driver_stage.is_some()).join("\n") } else { String::new() };
            for _ in &r {
                row_keys.push(ok.then(|| key.clone()));
                arts.push(a.clone());
                row_plan.push(ix as u32);
            }
            chunk_rows.extend(r);
        }
        let mut frame = journal::with_keys_all(aggregates::to_frame(&chunk_rows)?, row_keys, arts)?;
        drop(chunk_rows);
        jr.append_frame(&frame)?;
        frame.with_column(Column::new("plan_index".into(), row_plan))?;
        spills.extend(jr.spill(spills.len(), &mut frame)?);
    }
    bar.finish_and_clear();
    res.services.shutdown();
    let valhalla_requests = res.services.valhalla_requests();
    let valhalla_restarts = res.services.valhalla_restarts();

    // Every item in plan order, computed now or reused, batch by batch.
    let reused_rows = reused_rows.map(|df| df.sort(["plan_index"], SortMultipleOptions::default().with_maintain_order(true))).transpose()?;
    let empty = aggregates::to_frame(&[])?;
    let mut rows: Vec<AggregateRow> = Vec::new();
    let mut ok_items: Vec<(String, Vec<(String, String)>)> = Vec::new();
    journal::write_batches(&out_dir.join("aggregates.parquet"), &empty, |write| {
        journal::for_each_batch(&spills, reused_rows.as_ref(), |batch| {
            let agg = batch.drop_many(["plan_index", "item_key", "artifacts"]);
            if opts.keep_rows {
                rows.extend(aggregates::from_frame(&agg).map_err(|m| OutputError::Io { path: out_dir.join("aggregates.parquet"), source: std::io::Error::other(m) })?);
            }
            if p.output.recording {
                output::recording::items_of(&agg, &mut ok_items).map_err(|m| OutputError::Io { path: out_dir.join("recording.rrd"), source: std::io::Error::other(m) })?;
            }
            write(&agg)
        })
    })?;
    if p.output.recording {
        output::recording::Recording::write_from_dir(&out_dir, &p.name, &ok_items).map_err(RunError::Plan)?;
    }
    let plan_routes: HashSet<&str> = plan.route_indices().iter().map(|&r| p.routes[r].id.as_str()).collect();
    let in_plan = |r: &str, d: &str, v: &str| {
        plan_routes.contains(r) && p.drivers.iter().any(|x| x.id == d) && p.vehicles.iter().any(|x| x.id == v)
    };
    jr.compact_batches(&spills, reused_rows.as_ref(), &in_plan)?;
    drop(reused_rows);

    let wall_s = started.elapsed().as_secs_f64();
    let m = manifest::Manifest {
        tool: "bev-batch",
        version: env!("CARGO_PKG_VERSION"),
        pipeline: p.name.clone(),
        pipeline_file: p.file.display().to_string(),
        started_unix_s: started_unix,
        wall_s,
        jobs,
        only: opts.only.clone(),
        shard: opts.shard.map(|(index, count)| manifest::ShardEntry { index, count }),
        items_total: plan.len(),
        items_ok: plan.len() - failed_items,
        items_failed: failed_items,
        items_reused,
        valhalla_requests,
        valhalla_restarts,
        elevation: p.features_stage().map(|f| match f.elevation {
            crate::stages::features::Elevation::Dem => "dem",
            crate::stages::features::Elevation::Flat => "flat",
        }),
        inputs: manifest::Inputs(p.inputs.iter().map(|f| (f.role.as_str(), f.path.as_path()))),
        vehicles: p
            .vehicles
            .iter()
            .map(|v| manifest::VehicleEntry {
                id: v.id.clone(),
                origin: v.origin.clone(),
                params_sha256: manifest::sha256_hex(
                    serde_json::to_string(&v.vehicle).unwrap_or_default().as_bytes(),
                ),
            })
            .collect(),
        drivers: p
            .drivers
            .iter()
            .enumerate()
            .map(|(d, spec)| {
                let m = models.get(d).and_then(|m| m.as_ref());
                manifest::DriverEntry {
                    id: spec.id.clone(),
                    model: spec.model.as_ref().map(|m| m.display().to_string()),
                    model_sha256: m.map(|m| m.sha256.clone()),
                    kind: m.map(|m| m.contract.kind.clone()),
                    runtime: m.map(|m| m.runtime().name().to_string()),
                    training: m.map(|m| m.contract.training.clone()).filter(|t| !t.is_empty()),
                }
            })
            .collect(),
        inference: driver_stage.map(|_| manifest::InferenceEntry {
            windows: inference.windows,
            calls: inference.calls,
            intra_op_threads: jobs,
            model_s: inference.model_s,
            model_wall_s: inference.model_wall_s(),
            prep_s: inference.prep_s,
        }),
        stages: p
            .stages
            .iter()
            .zip(&busy)
            .map(|(s, b)| manifest::StageTiming {
                id: s.id.clone(),
                type_name: s.config.type_name().to_string(),
                busy_s: b.load(Ordering::Relaxed) as f64 / 1e9,
            })
            .collect(),
    };
    manifest::write(&out_dir.join("manifest.json"), &m)?;
    if p.output.report && opts.report {
        output::fleet_report::write(&out_dir)?;
    }
    Ok(RunReport { out_dir, rows, items_total: plan.len(), items_failed: failed_items, items_reused, wall_s, valhalla_requests, valhalla_restarts })
}

/// Run the stages of one phase (`phases`: [`Pipeline::phases`]) on an item,
/// in execution order, adding each stage's time to `busy` when given. The
/// one stage runner: the run's phases, `ingest` (the route phase on a
/// recorded trip) and `evaluate` use it. An error names the stage by index.
pub fn run_phase(
    p: &Pipeline,
    phases: &[Scope],
    scope: Scope,
    ctx: &StageContext<'_>,
    item: &mut crate::frames::ItemData,
    busy: Option<&[AtomicU64]>,
) -> Result<(), (usize, crate::stages::StageError)> {
    for (i, stage) in p.stages.iter().enumerate().filter(|(i, _)| phases[*i] == scope) {
        let t0 = Instant::now();
        let r = stage.config.run(ctx, item);
        if let Some(b) = busy {
            b[i].fetch_add(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
        }
        r.map_err(|e| (i, e))?;
    }
    Ok(())
}

fn panic_message(panic: Box<dyn std::any::Any + Send>) -> String {
    let msg = panic
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "unknown panic".into());
    format!("internal error (please report): {msg}")
}

struct RunCtx<'a> {
    p: &'a Pipeline,
    out_dir: &'a std::path::Path,
    busy: &'a [AtomicU64],
    res: &'a Resources,
    phase: &'a [Scope],
}

/// Hold `<out>/.lock` for the run: two runs writing one directory would
/// interleave their journals and outputs. The OS releases it when the
/// process ends, killed or not.
pub fn lock(out_dir: &std::path::Path) -> Result<std::fs::File, RunError> {
    let path = out_dir.join(".lock");
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|source| OutputError::Io { path: path.clone(), source })?;
    match f.try_lock() {
        Ok(()) => Ok(f),
        Err(std::fs::TryLockError::WouldBlock) => Err(RunError::Locked(out_dir.to_path_buf())),
        Err(std::fs::TryLockError::Error(source)) => Err(OutputError::Io { path, source }.into()),
    }
}

impl RunCtx<'_> {
    fn stages(&self, scope: Scope, ctx: &StageContext<'_>, item: &mut crate::frames::ItemData) -> Result<(), String> {
        run_phase(self.p, self.phase, scope, ctx, item, Some(self.busy)).map_err(|(i, e)| format!("stage `{}`: {e}", self.p.stages[i].id))
    }

    /// The route's data through the route-phase stages, computed once for all
    /// its drivers and vehicles. A panic becomes the route's error.
    fn route_data(&self, ri: usize) -> Result<crate::frames::ItemData, String> {
        let route = &self.p.routes[ri];
        catch_unwind(AssertUnwindSafe(|| {
            let mut item = sources::load_route(route, &self.res.services).map_err(|e| e.to_string())?;
            self.stages(Scope::Route, &self.res.context(None), &mut item)?;
            Ok(item)
        }))
        .unwrap_or_else(|panic| Err(panic_message(panic)))
    }

    /// The route's data through the route-phase stages, with its 1 m grid
    /// written to `routes/<route>.parquet` (shared by the route's items).
    fn route_base(&self, ri: usize) -> Result<crate::frames::ItemData, String> {
        let base = self.route_data(ri)?;
        if self.p.output.trajectories {
            if let Some(grid) = base.frames.get(crate::features::GRID) {
                let route = &self.p.routes[ri];
                let mut df = grid.clone();
                output::write_parquet(&output::route_grid_path(self.out_dir, &route.id), &mut df)
                    .map_err(|e| format!("writing the route grid: {e}"))?;
            }
        }
        Ok(base)
    }

    /// The files an item's results live in (relative to the output
    /// directory): those of its route grid, prediction, trajectory and
    /// figures that exist.
    fn artifacts(&self, it: &WorkItem, driver_stage: bool) -> Vec<String> {
        let (r, d, v) = (&self.p.routes[it.route].id, &self.p.drivers[it.driver].id, &self.p.vehicles[it.vehicle].id);
        let mut c = vec![output::route_grid_path(self.out_dir, r), trajectories::path(self.out_dir, r, d, v)];
        if driver_stage {
            c.push(driver_phase::predictions_path(self.out_dir, r, d));
        }
        for ext in ["png", "svg"] {
            c.push(output::figures::path(self.out_dir, r, d, v, ext));
        }
        c.into_iter()
            .filter(|f| f.is_file())
            .filter_map(|f| f.strip_prefix(self.out_dir).ok().map(|x| x.to_string_lossy().into_owned()))
            .collect()
    }

    fn item(&self, it: &WorkItem, base: &Result<crate::frames::ItemData, String>) -> Vec<AggregateRow> {
        let p = self.p;
        let (route, driver, vehicle) = (&p.routes[it.route], &p.drivers[it.driver], &p.vehicles[it.vehicle]);
        let row = |profile: Option<String>, summary, error| AggregateRow {
            route_id: route.id.clone(),
            driver_id: driver.id.clone(),
            vehicle_id: vehicle.id.clone(),
            profile,
            summary,
            error,
        };
        let result = match base {
            Err(e) => Err(e.clone()),
            Ok(data) => catch_unwind(AssertUnwindSafe(|| {
                let mut item = data.clone();
                self.stages(Scope::Item, &self.res.context(Some(&vehicle.vehicle)), &mut item)?;
                if p.output.trajectories {
                    if let Some(mut df) = trajectories::to_frame(&item, &route.id, &driver.id, &vehicle.id)
                        .map_err(|e| format!("building trajectory: {e}"))?
                    {
                        output::write_parquet(&trajectories::path(self.out_dir, &route.id, &driver.id, &vehicle.id), &mut df)
                            .map_err(|e| e.to_string())?;
                    }
                }
                if p.output.figures && !item.summaries.is_empty() {
                    output::figures::write(&item, self.out_dir, &route.id, &driver.id, &vehicle.id)
                        .map_err(|e| format!("writing the figure: {e}"))?;
                }
                Ok(item)
            }))
            .unwrap_or_else(|panic| Err(panic_message(panic))),
        };
        match result {
            Ok(item) if item.summaries.is_empty() => vec![row(None, None, None)],
            Ok(item) => item.summaries.into_iter().map(|(prof, s)| row(Some(prof), Some(s), None)).collect(),
            Err(error) => {
                tracing::warn!(route = %route.id, driver = %driver.id, vehicle = %vehicle.id, "item failed: {error}");
                // A stale trajectory from an earlier run must not pass for this run's.
                let _ = std::fs::remove_file(trajectories::path(self.out_dir, &route.id, &driver.id, &vehicle.id));
                for ext in ["png", "svg"] {
                    let _ = std::fs::remove_file(output::figures::path(self.out_dir, &route.id, &driver.id, &vehicle.id, ext));
                }
                vec![row(None, None, Some(error))]
            }
        }
    }
}
