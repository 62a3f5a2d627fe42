//! What the stages need besides an item's columns, built once per run before
//! any route and shared read-only by every rayon worker: the Valhalla client
//! and the feature cache ([`Services`], here also the stages'
//! [`FeatureProvider`]), the PID's required-distance tables and the driver
//! models. Building them here, outside the worker pool, is also what keeps a
//! worker from waiting on a lazily built table that another item it stole
//! waits on too (a rayon/OnceLock deadlock).
//!
//! This is the I/O edge of the stages: requests, retries and cache writes
//! for the features stage, stored tables for the PID, model files.

use std::sync::Arc;

use polars::prelude::DataFrame;

use crate::config::Pipeline;
use crate::driver::{DriverError, DriverModel};
use crate::dynamics::lut::{RequiredDistance, Tables};
use crate::features::grid::{self, Grid};
use crate::services::{Services, ValhallaService};
use crate::stages::driver::StopsMode;
use crate::stages::features::{cache_entry, to_frame, Elevation, FeatureParams, FeatureProvider, GRID_COLUMNS};
use crate::stages::{StageConfig, StageContext, StageError};
use crate::valhalla::Client;
use crate::vehicle::Vehicle;

/// What to build.
#[derive(Clone, Copy, Debug, Default)]
pub struct Needs {
    /// The PID tables (not when every item of a run is reused).
    pub pid_tables: bool,
    /// The driver models, with ONNX Runtime sessions of this many threads
    /// (`None`: none loaded).
    pub models: Option<usize>,
    /// Ignore feature-cache hits (entries are rewritten).
    pub refresh: bool,
}

pub struct Resources {
    pub services: Services,
    pub pid_tables: Tables,
    /// Per driver of the pipeline (`None` for a driver without a model, or
    /// when not loaded).
    pub models: Vec<Option<Arc<DriverModel>>>,
    /// Per driver, its `ensemble:` models (empty unless the driver stage has
    /// `ensemble: true`).
    pub ensembles: Vec<Vec<Arc<DriverModel>>>,
}

impl Resources {
    /// Build what the pipeline's stages need. Every model problem is
    /// reported together.
    pub fn build(p: &Pipeline, needs: Needs) -> Result<Resources, Vec<DriverError>> {
        let services = Services::new(p.valhalla.as_ref(), p.cache_dir.clone(), needs.refresh);
        let mut pid_tables = Tables::new();
        for s in p.stages.iter().filter(|_| needs.pid_tables) {
            if let StageConfig::Pid(pp) = &s.config {
                pid_tables
                    .entry(RequiredDistance::key(&pp.pid))
                    .or_insert_with(|| Arc::new(RequiredDistance::stored(&pp.pid, &p.cache_dir)));
            }
        }
        let (models, ensembles) = match needs.models {
            Some(threads) if p.driver_stage().is_some() => load_all_models(p, threads)?,
            _ => (Vec::new(), Vec::new()),
        };
        Ok(Resources { services, pid_tables, models, ensembles })
    }

    /// The stages' view of these resources, with the item's vehicle (`None`
    /// in the route phase).
    pub fn context<'a>(&'a self, vehicle: Option<&'a Vehicle>) -> StageContext<'a> {
        StageContext { vehicle, features: Some(&self.services), pid_tables: &self.pid_tables, driver_stops: None, driver_route_error: None }
    }

    /// [`Resources::context`] of one item: its vehicle and its driver's
    /// learned stops and route error.
    pub fn item_context<'a>(&'a self, vehicle: &'a Vehicle, driver: usize) -> StageContext<'a> {
        let contract = self.models.get(driver).and_then(|m| m.as_ref()).map(|m| &m.contract);
        StageContext {
            driver_stops: contract.and_then(|c| c.stops.as_ref()),
            driver_route_error: contract.and_then(|c| c.drawn_route_error()),
            ..self.context(Some(vehicle))
        }
    }
}

/// Load every driver's model (`None` for drivers without one), each once,
/// on the runtime the `driver` stage names (and refused when it draws stops
/// the model has not learned). All problems are reported
/// together, before any route runs.
pub fn load_models(p: &Pipeline, intra_threads: usize) -> Result<Vec<Option<Arc<DriverModel>>>, Vec<DriverError>> {
    let params = p.driver_stage().map(|(_, dp)| dp);
    let runtime = params.as_ref().map(|dp| dp.runtime).unwrap_or_default();
    let drawn = params.is_some_and(|dp| dp.stops == StopsMode::Drawn);
    let mut out = Vec::new();
    let mut errs = Vec::new();
    for d in &p.drivers {
        match &d.model {
            None => out.push(None),
            Some(path) => match DriverModel::load_with(path, intra_threads, runtime) {
                Ok(m) if drawn && m.contract.stops.is_none() => {
                    out.push(None);
                    errs.push(DriverError::Contract {
                        path: path.clone(),
                        problems: vec!["the driver stage has `stops: drawn`, but the model has no `bev_batch.stops` (for a model `bev-batch train` wrote, learn it from the driver's trips with `bev-batch stops MODEL --data DIR`)".into()],
                    });
                }
                Ok(m) => {
                    if params.is_some_and(|dp| dp.stops == StopsMode::Auto) && m.contract.stops.is_none() {
                        tracing::warn!(
                            "driver `{}`: model {} has no `bev_batch.stops`, so its signals are as the model predicts them (`stops: auto`; learn them with `bev-batch stops MODEL --data DIR`)",
                            d.id,
                            path.display()
                        );
                    }
                    out.push(Some(Arc::new(m)))
                }
                Err(e) => {
                    out.push(None);
                    errs.push(e);
                }
            },
        }
        if matches!(errs.last(), Some(DriverError::Runtime(_))) {
            break; // no library: every model would say the same
        }
    }
    if errs.is_empty() {
        Ok(out)
    } else {
        Err(errs)
    }
}

/// Every driver's model and ensemble ([`load_models`], [`load_ensembles`]),
/// all problems of both together.
pub type Models = (Vec<Option<Arc<DriverModel>>>, Vec<Vec<Arc<DriverModel>>>);
pub fn load_all_models(p: &Pipeline, intra_threads: usize) -> Result<Models, Vec<DriverError>> {
    let models = match load_models(p, intra_threads) {
        // No library: the ensemble would say the same.
        Err(e) if e.iter().any(|e| matches!(e, DriverError::Runtime(_))) => return Err(e),
        r => r,
    };
    let ensembles = load_ensembles(p, intra_threads, models.as_ref().ok());
    match (models, ensembles) {
        (Ok(m), Ok(e)) => Ok((m, e)),
        (m, e) => Err(m.err().unwrap_or_default().into_iter().chain(e.err().unwrap_or_default()).collect()),
    }
}

/// Load every driver's `ensemble:` models when the driver stage runs them
/// (`ensemble: true`): on the stage's runtime, each of the same driver as
/// the driver's `model:` (`bev_batch.driver_id`, checked against `primary`
/// when it loaded) and holding stops when the stage draws them.
pub fn load_ensembles(
    p: &Pipeline,
    intra_threads: usize,
    primary: Option<&Vec<Option<Arc<DriverModel>>>>,
) -> Result<Vec<Vec<Arc<DriverModel>>>, Vec<DriverError>> {
    let Some((_, dp)) = p.driver_stage().filter(|(_, dp)| dp.ensemble) else {
        return Ok(p.drivers.iter().map(|_| Vec::new()).collect());
    };
    let mut out = Vec::new();
    let mut errs = Vec::new();
    for (d, spec) in p.drivers.iter().enumerate() {
        let mut members = Vec::new();
        let primary_id = primary.and_then(|m| m.get(d)).and_then(|m| m.as_ref()).map(|m| m.contract.driver_id.clone());
        for path in &spec.ensemble {
            match DriverModel::load_with(path, intra_threads, dp.runtime) {
                Ok(m) => {
                    let mut problems = Vec::new();
                    if let Some(id) = primary_id.as_ref().filter(|id| **id != m.contract.driver_id) {
                        problems.push(format!(
                            "it is a model of driver `{}`, driver `{}`'s `model:` one of `{id}`: an ensemble is restarts of one driver's model",
                            m.contract.driver_id, spec.id
                        ));
                    }
                    if dp.stops == StopsMode::Drawn && m.contract.stops.is_none() {
                        problems.push("the driver stage has `stops: drawn`, but this ensemble model has no `bev_batch.stops`".into());
                    }
                    if dp.stops == StopsMode::Auto && m.contract.stops.is_none() {
                        tracing::warn!(
                            "driver `{}`: ensemble model {} has no `bev_batch.stops`, so its profile has the model's own signals (`stops: auto`) where the others may have drawn stops",
                            spec.id,
                            path.display()
                        );
                    }
                    if problems.is_empty() {
                        members.push(Arc::new(m));
                    } else {
                        errs.push(DriverError::Contract { path: path.clone(), problems });
                    }
                }
                Err(e) => errs.push(e),
            }
        }
        out.push(members);
    }
    if errs.is_empty() {
        Ok(out)
    } else {
        Err(errs)
    }
}

/// The features stage's grid from the feature cache, or from Valhalla (and
/// then cached). A transport failure may be the server this run started
/// dying; then it is restarted (a bounded number of times) and the route
/// fetched again.
impl FeatureProvider for Services {
    fn grid(&self, p: &FeatureParams, pts: &[(f64, f64)]) -> Result<DataFrame, StageError> {
        let svc = self.valhalla.as_ref().ok_or_else(|| StageError::Invalid("no `valhalla:` section".into()))?;
        let k = cache_entry(p, svc.dataset(), pts);
        let key = k.key();
        if !self.refresh {
            if let Some(df) = self.cache.get(&key) {
                if df.height() > 0 && GRID_COLUMNS.iter().all(|(n, _, _)| df.column(n).is_ok()) {
                    return Ok(df);
                }
                tracing::warn!("cache entry {key} lacks grid columns; recomputing");
            }
        }
        let g = svc.with_client(|client| fetch(p, svc, client, pts), |e| StageError::Invalid(e.to_string()))?;
        let mut df = to_frame(g).map_err(|e| StageError::Invalid(e.to_string()))?;
        let hint = format!("{} points from ({:.6}, {:.6})", pts.len(), pts[0].0, pts[0].1);
        self.cache.put(&k, &hint, &mut df).map_err(|e| StageError::Invalid(e.to_string()))?;
        Ok(df)
    }
}

/// The route's grid from Valhalla; an error says whether it was a transport
/// failure (worth a retry on a restarted server).
fn fetch(p: &FeatureParams, svc: &ValhallaService, client: &Client, pts: &[(f64, f64)]) -> Result<Grid, (StageError, bool)> {
    let v = valhalla_error;
    let invalid = |m: String| (StageError::Invalid(m), false);
    let trace = match_trace(p, svc, client, pts)?;
    let m = grid::matched(&trace).map_err(|e| {
        let message = format!("Valhalla trace_attributes: inconsistent response: {e}");
        match grid::first_gap(&trace) {
            Some((before, after)) => (StageError::Discontinuous { message, before, after }, false),
            None => invalid(message),
        }
    })?;
    let mids = grid::edge_midpoints(&trace, &m);
    let headings = grid::edge_headings(&trace, &m);
    let located = client.locate(&mids).map_err(v)?;
    let signs: Vec<grid::EdgeSigns> =
        trace.edges.iter().zip(&headings).zip(&located).map(|((e, h), l)| grid::signs_for(e, *h, l)).collect();
    let unmatched = signs.iter().filter(|s| s.unmatched).count();
    if unmatched > 0 {
        tracing::debug!("{unmatched} of {} edges had no matching /locate edge (no sign data for them)", signs.len());
    }
    let heights = match p.elevation {
        Elevation::Dem => Some(client.height(&grid::height_points(&m, p.height_stride_m.max(1))).map_err(v)?),
        Elevation::Flat => None,
    };
    grid::build(&trace, &m, &signs, heights.as_deref(), &p.grid_params()).map_err(|e| invalid(format!("building the feature grid: {e}")))
}

/// A Valhalla failure as the stage's error, and whether it was a transport
/// failure (worth a retry on a restarted server).
fn valhalla_error(e: crate::valhalla::ValhallaError) -> (StageError, bool) {
    let transport = matches!(e, crate::valhalla::ValhallaError::Transport { .. });
    (StageError::Invalid(e.to_string()), transport)
}

/// The trace's match: one `/trace_attributes` request, or for a trace longer
/// than `valhalla.max_trace_points` one per overlapping chunk, joined.
fn match_trace(
    p: &FeatureParams,
    svc: &ValhallaService,
    client: &Client,
    pts: &[(f64, f64)],
) -> Result<crate::valhalla::api::TraceResponse, (StageError, bool)> {
    use crate::features::stitch;
    use crate::valhalla::ValhallaError;
    let invalid = |m: String| (StageError::Invalid(m), false);
    let one = |pts: &[(f64, f64)]| {
        client.trace_attributes(pts, p.shape_match.as_str()).map_err(|e| {
            // Valhalla's words for "nothing of this map is near these points".
            if matches!(&e, ValhallaError::Api { code: 171 | 442 | 443 | 444, .. }) {
                invalid(format!(
                    "{e} (is the route inside the map data, dataset {}? GeoJSON positions are [lon, lat]; the first point read is lat {:.6}, lon {:.6})",
                    svc.dataset(),
                    pts[0].0,
                    pts[0].1
                ))
            } else {
                valhalla_error(e)
            }
        })
    };
    let chunks = stitch::chunks(pts, svc.spec.max_trace_points);
    let mut joined = one(&pts[chunks[0].points.clone()])?;
    for (k, c) in chunks.iter().enumerate().skip(1) {
        let next = one(&pts[c.points.clone()])?;
        joined = stitch::join(&joined, &next, c.overlap_m).map_err(|e| {
            invalid(format!(
                "joining the matches of points {}–{} and {}–{}: {e}",
                chunks[k - 1].points.start,
                chunks[k - 1].points.end - 1,
                c.points.start,
                c.points.end - 1
            ))
        })?;
    }
    if chunks.len() > 1 {
        tracing::debug!("{} points matched in {} chunks", pts.len(), chunks.len());
    }
    Ok(joined)
}
