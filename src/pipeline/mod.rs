//! The engine: work items (routes × drivers × vehicles) mapped over rayon,
//! each item's columns flowing through the stages in DAG order.

pub mod driver_phase;
pub mod journal;
pub mod merge;
pub mod plan;
pub mod sink;

use std::collections::{HashMap, HashSet};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use indicatif::{ProgressBar, ProgressStyle};
use polars::prelude::SortMultipleOptions;
use rayon::prelude::*;

use crate::config::Pipeline;
use crate::output::aggregates::AggregateRow;
use crate::output::{self, manifest, OutputError};
use crate::resources::{Needs, Resources};
use crate::sources;
use crate::stages::{Scope, StageContext};

pub use plan::{work_items, WorkItem};
pub use sink::lock;

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Plan(#[from] plan::PlanError),
    #[error(transparent)]
    Figures(#[from] output::figures::FigureError),
    #[error(transparent)]
    Recording(#[from] output::recording::RecordingError),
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
        RunOptions {
            out: None,
            jobs: None,
            only: Vec::new(),
            progress: false,
            refresh: false,
            report: true,
            fresh: false,
            chunk_routes: None,
            shard: None,
            keep_rows: true,
        }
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

/// A run: prepare, then chunk by chunk of routes { the route phase, the
/// driver phase, the item phase, commit }, then finish (the final tables,
/// the journal's compaction, the manifest and the report).
pub fn run(p: &Pipeline, opts: &RunOptions) -> Result<RunReport, RunError> {
    let r = Run::prepare(p, opts)?;
    let mut routes = 0;
    let mut state = Progress::default();
    while let Some(part) = r.next_chunk(&mut routes) {
        let bases = r.route_phase(&part);
        let by_driver = r.driver_phase(&part, &bases, &mut state);
        let rows = r.item_phase(&part, &bases, &by_driver);
        r.commit(&part, rows, &mut state)?;
    }
    r.finish(state)
}

/// One chunk's items still to compute, by route: (route, [(plan index, item, key)]).
type Part = Vec<(usize, Vec<(usize, WorkItem, String)>)>;
type Data = Result<crate::frames::ItemData, String>;

/// What the chunks accumulate.
#[derive(Default)]
struct Progress {
    /// Each chunk's rows (aggregates columns, `plan_index`, and for finished
    /// items `item_key` and `artifacts`), spilled to disk in plan order; the
    /// final tables are assembled from the spills in batches at the end.
    spills: Vec<journal::Spill>,
    failed_items: usize,
    inference: crate::driver::batch::BatchStats,
}

/// Everything a run's phases read, made once by [`Run::prepare`].
struct Run<'p> {
    p: &'p Pipeline,
    opts: &'p RunOptions,
    started: Instant,
    started_unix: u64,
    jobs: usize,
    pool: rayon::ThreadPool,
    plan: plan::Plan,
    sink: sink::RunSink<'p>,
    keys: journal::ItemKeys<'p>,
    /// Keys of the items an earlier run into the directory finished, and
    /// their rows (reused, not recomputed).
    done: HashSet<String>,
    reused_rows: Option<polars::prelude::DataFrame>,
    res: Resources,
    phase: Vec<Scope>,
    /// Summed time per stage (CPU-side, over workers), ns.
    busy: Vec<AtomicU64>,
    /// Routes per chunk.
    chunk: usize,
    bar: ProgressBar,
}

impl<'p> Run<'p> {
    fn prepare(p: &'p Pipeline, opts: &'p RunOptions) -> Result<Run<'p>, RunError> {
        let started = Instant::now();
        let started_unix = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        // Shards of one plan write to their own directories (`bev-batch merge`
        // combines them); by default beside each other under `output.dir`.
        let out_dir = match (&opts.out, opts.shard) {
            (Some(o), _) => o.clone(),
            (None, Some((i, n))) => p.output.dir.join(format!("shard-{i}-of-{n}")),
            (None, None) => p.output.dir.clone(),
        };
        let plan = plan::Plan::new(p, &opts.only, opts.shard)?;
        if p.features_stage().is_some_and(|f| f.elevation == crate::stages::features::Elevation::Flat) {
            tracing::warn!(
                "elevation: flat — no DEM, every route is level (grade 0): the grade's share of the energy is missing; \
                 build the map with `bev-batch valhalla build --dem DIR` for real grades"
            );
        }
        let jobs = opts.jobs.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)).max(1);
        let pool = rayon::ThreadPoolBuilder::new().num_threads(jobs).build().map_err(|e| RunError::Pool(jobs, e.to_string()))?;
        let sink = sink::RunSink::open(out_dir, p)?;
        // Items an earlier run into this directory finished (same inputs, same
        // configuration, files all present) are reused, not recomputed.
        // Keys are computed per item when needed, never held for the whole plan:
        // on a resume, only those of journaled items (key → plan index).
        let keys = journal::ItemKeys::new(p)?;
        let (reused_rows, done) = if opts.fresh || opts.refresh {
            (None, HashSet::new())
        } else {
            let journaled = sink.journal().keys();
            let index: HashMap<String, u32> = if journaled.is_empty() {
                HashMap::new()
            } else {
                (0..plan.len())
                    .filter_map(|ix| Some(keys.key(&plan.item(ix))).filter(|k| journaled.contains(k)).map(|k| (k, ix as u32)))
                    .collect()
            };
            sink.journal().load_frame(&index)
        };
        // What the stages need, built once before any route: the PID tables
        // (not when every item is reused: nothing will ask for them) and the
        // driver models, each loaded and checked first. A model call runs
        // while the rayon workers wait, so its sessions get every core.
        let needs = Needs { pid_tables: plan.len() > done.len(), models: Some(jobs), refresh: opts.refresh };
        let res = Resources::build(p, needs).map_err(RunError::Models)?;
        if p.output.figures {
            output::figures::register_font()?;
        }
        let bar = if opts.progress { ProgressBar::new((plan.len() - done.len()) as u64) } else { ProgressBar::hidden() };
        bar.set_style(
            ProgressStyle::with_template("{bar:40} {pos}/{len} items  {elapsed_precise} (eta {eta})")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        tracing::info!(items = plan.len(), reused = done.len(), jobs, out = %sink.dir().display(), "run {}", p.name);
        // Routes go through in chunks: memory is bounded by the chunk, not by
        // the number of routes.
        let chunk = opts.chunk_routes.unwrap_or((jobs * 8).max(16)).max(1);
        Ok(Run {
            p,
            opts,
            started,
            started_unix,
            jobs,
            pool,
            plan,
            sink,
            keys,
            done,
            reused_rows,
            res,
            phase: p.phases(),
            busy: p.stages.iter().map(|_| AtomicU64::new(0)).collect(),
            chunk,
            bar,
        })
    }

    /// The next chunk's items still to compute, grouped by route (routes in
    /// plan order, from `*next`), made when needed; `None` when done.
    fn next_chunk(&self, next: &mut usize) -> Option<Part> {
        let mut part: Part = Vec::new();
        while part.len() < self.chunk && *next < self.plan.routes() {
            let route_part = self.keys.route_part(self.plan.route_indices()[*next]);
            let its: Vec<(usize, WorkItem, String)> = self
                .plan
                .route_items(*next)
                .map(|ix| {
                    let it = self.plan.item(ix);
                    (ix, it, self.keys.key_with(&route_part, &it))
                })
                .filter(|(_, _, k)| !self.done.contains(k))
                .collect();
            if !its.is_empty() {
                part.push((its[0].1.route, its));
            }
            *next += 1;
        }
        (!part.is_empty()).then_some(part)
    }

    /// Each route's data through its `Route` phase, once for all its drivers
    /// and vehicles, in parallel; the grid to `routes/<route>.parquet`.
    fn route_phase(&self, part: &Part) -> Vec<Data> {
        self.pool.install(|| part.par_iter().map(|(ri, _)| self.route_base(*ri)).collect())
    }

    /// `[driver][route of the chunk]`: the route data with the driver's
    /// prediction (empty without a driver stage).
    fn driver_phase(&self, part: &Part, bases: &[Data], state: &mut Progress) -> Vec<Vec<Data>> {
        let Some((si, dp)) = self.p.driver_stage() else { return Vec::new() };
        let t0 = Instant::now();
        let routes: Vec<usize> = part.iter().map(|(ri, _)| *ri).collect();
        let (by_driver, stats) = self.pool.install(|| driver_phase::run(self.p, &self.sink, si, dp, &self.res, &routes, bases));
        state.inference.add(&stats);
        self.busy[si].fetch_add(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
        by_driver
    }

    /// Every item of the chunk through its `Item` phase, a route's items on
    /// one worker; rows per route, in the order of `part`'s items.
    fn item_phase(&self, part: &Part, bases: &[Data], by_driver: &[Vec<Data>]) -> Vec<Vec<(usize, Vec<AggregateRow>)>> {
        self.pool.install(|| {
            part.par_iter()
                .enumerate()
                .map(|(k, (_, its))| {
                    let mut rows = Vec::new();
                    for (ix, it, _) in its {
                        let data = if by_driver.is_empty() { &bases[k] } else { &by_driver[it.driver][k] };
                        rows.push((*ix, self.item(it, data)));
                        self.bar.inc(1);
                    }
                    rows
                })
                .collect()
        })
    }

    /// The chunk's finished items to the journal (see [`sink::RunSink::commit`]).
    fn commit(&self, part: &Part, rows: Vec<Vec<(usize, Vec<AggregateRow>)>>, state: &mut Progress) -> Result<(), RunError> {
        let items = rows
            .into_iter()
            .flatten()
            .zip(part.iter().flat_map(|(_, its)| its))
            .map(|((ix, r), (_, it, key))| (ix, it, key.as_str(), r))
            .collect();
        state.failed_items += self.sink.commit(items, &mut state.spills)?;
        Ok(())
    }

    /// Every item in plan order, computed now or reused: the final tables,
    /// the journal compacted to the plan, the manifest and the report.
    fn finish(self, state: Progress) -> Result<RunReport, RunError> {
        let Run { p, opts, started, started_unix, jobs, plan, sink, done, reused_rows, res, busy, bar, .. } = self;
        let Progress { spills, failed_items, inference } = state;
        bar.finish_and_clear();
        res.services.shutdown();
        let valhalla_requests = res.services.valhalla_requests();
        let valhalla_restarts = res.services.valhalla_restarts();
        let items_reused = done.len();
        let reused_rows =
            reused_rows.map(|df| df.sort(["plan_index"], SortMultipleOptions::default().with_maintain_order(true))).transpose()?;
        let rows = sink.tables(&spills, reused_rows.as_ref(), opts.keep_rows)?;
        let plan_routes: HashSet<&str> = plan.route_indices().iter().map(|&r| p.routes[r].id.as_str()).collect();
        let in_plan = |r: &str, d: &str, v: &str| {
            plan_routes.contains(r) && p.drivers.iter().any(|x| x.id == d) && p.vehicles.iter().any(|x| x.id == v)
        };
        sink.journal().compact_batches(&spills, reused_rows.as_ref(), &in_plan)?;
        drop(reused_rows);

        let wall_s = started.elapsed().as_secs_f64();
        let (models, driver_stage) = (&res.models, p.driver_stage());
        let m = manifest::Manifest {
            tool: "bev-batch",
            version: env!("CARGO_PKG_VERSION"),
            build: crate::BUILD,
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
                    params_sha256: manifest::sha256_hex(serde_json::to_string(&v.vehicle).unwrap_or_default().as_bytes()),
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
        sink.finish(&m, opts.report)?;
        let out_dir = sink.dir().to_path_buf();
        Ok(RunReport {
            out_dir,
            rows,
            items_total: plan.len(),
            items_failed: failed_items,
            items_reused,
            wall_s,
            valhalla_requests,
            valhalla_restarts,
        })
    }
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

impl Run<'_> {
    fn stages(&self, scope: Scope, ctx: &StageContext<'_>, item: &mut crate::frames::ItemData) -> Result<(), String> {
        run_phase(self.p, &self.phase, scope, ctx, item, Some(&self.busy)).map_err(|(i, e)| format!("stage `{}`: {e}", self.p.stages[i].id))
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
    fn route_base(&self, ri: usize) -> Data {
        let base = self.route_data(ri)?;
        self.sink.route_grid(&self.p.routes[ri].id, &base)?;
        Ok(base)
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
                self.stages(Scope::Item, &self.res.item_context(&vehicle.vehicle, it.driver), &mut item)?;
                self.sink.item_files(&item, &route.id, &driver.id, &vehicle.id)?;
                Ok(item)
            }))
            .unwrap_or_else(|panic| Err(panic_message(panic))),
        };
        match result {
            Ok(item) if item.summaries.is_empty() => vec![row(None, None, None)],
            Ok(item) => item.summaries.into_iter().map(|(prof, s)| row(Some(prof), Some(s), None)).collect(),
            Err(error) => {
                tracing::warn!(route = %route.id, driver = %driver.id, vehicle = %vehicle.id, "item failed: {error}");
                self.sink.remove_item_files(&route.id, &driver.id, &vehicle.id);
                vec![row(None, None, Some(error))]
            }
        }
    }
}
