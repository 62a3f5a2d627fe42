//! The driver phase of a chunk of routes: each driver's model on all of the
//! chunk's routes at once (batched windows), between the route stages and
//! the per-vehicle stages; each route's prediction goes to the run's sink
//! (`predictions/<route>+<driver>.parquet`). With the driver stage's
//! `ensemble: true` the driver's ensemble models run on the same batch; with
//! `reference_driver:` every driver's data gets that driver's profile.

use rayon::prelude::*;
use std::panic::{catch_unwind, AssertUnwindSafe};

use super::sink::RunSink;
use crate::config::Pipeline;
use crate::driver::batch::BatchStats;
use crate::driver::DriverModel;
use crate::frames::ItemData;
use crate::resources::Resources;
use crate::stages::driver::DriverParams;

type Data = Result<ItemData, String>;

/// `[driver][k]`: route `routes[k]`'s data with driver's `predicted` frame.
pub(super) fn run(
    p: &Pipeline,
    sink: &RunSink<'_>,
    stage: usize,
    params: &DriverParams,
    res: &Resources,
    routes: &[usize],
    bases: &[Data],
) -> (Vec<Vec<Data>>, BatchStats) {
    let stage_id = &p.stages[stage].id;
    // Drivers run side by side: each has its own session, and a small
    // model's call is mostly fixed cost that one core would serialise.
    let per_driver: Vec<(Vec<Data>, BatchStats)> = res
        .models
        .par_iter()
        .enumerate()
        .map(|(d, model)| {
            let driver = &p.drivers[d].id;
            let Some(model) = model else {
                return (bases.iter().map(|_| Err(format!("driver `{driver}` has no model"))).collect(), BatchStats::default());
            };
            let ok: Vec<&ItemData> = bases.iter().filter_map(|b| b.as_ref().ok()).collect();
            let members: Vec<&DriverModel> = res.ensembles.get(d).map(|e| e.iter().map(|m| m.as_ref()).collect()).unwrap_or_default();
            // A panic here (a bug) fails this driver's routes of the chunk, not the run.
            let (preds, s) = catch_unwind(AssertUnwindSafe(|| crate::stages::driver::run_batched_ensemble(params, model, &members, &ok)))
                .unwrap_or_else(|panic| {
                    let msg = super::panic_message(panic);
                    (ok.iter().map(|_| Err(msg.clone())).collect(), BatchStats::default())
                });
            let mut preds = preds.into_iter();
            let data: Vec<Data> = bases
                .iter()
                .map(|b| match b {
                    Err(e) => Err(e.clone()),
                    Ok(_) => preds
                        .next()
                        .unwrap_or_else(|| Err("internal: prediction missing".into()))
                        .map_err(|e| format!("stage `{stage_id}`: {e}")),
                })
                .collect();
            let data: Vec<Data> =
                data.into_par_iter().zip(routes.par_iter()).map(|(item, &ri)| sink.predictions(&p.routes[ri].id, driver, item)).collect();
            (data, s)
        })
        .collect();
    let mut stats = BatchStats::default();
    let mut out = Vec::with_capacity(per_driver.len());
    for (data, s) in per_driver {
        stats.add(&s);
        out.push(data);
    }
    if let Some(rd) = params.reference_driver.as_ref().and_then(|id| p.drivers.iter().position(|d| &d.id == id)) {
        with_reference(&mut out, rd, params.reference_driver.as_deref().unwrap_or_default());
    }
    (out, stats)
}

/// Every driver's data on each route gets driver `rd`'s profile there
/// (`reference_driver:`); where that failed, so does every driver's route.
fn with_reference(out: &mut [Vec<Data>], rd: usize, id: &str) {
    // Only the reference's profile is kept (not its whole route data).
    let reference: Vec<Result<polars::prelude::DataFrame, String>> = out[rd]
        .iter()
        .map(|r| {
            r.as_ref().map_err(Clone::clone).and_then(|r| r.frame(crate::stages::driver::PREDICTED).cloned().map_err(|e| e.to_string()))
        })
        .collect();
    for data in out.iter_mut() {
        for (slot, r) in data.iter_mut().zip(&reference) {
            let Ok(item) = slot else { continue };
            let attached = match r {
                Ok(r) => crate::stages::driver::with_reference(item, r).map_err(|e| format!("reference driver `{id}`: {e}")),
                Err(e) => Err(format!("reference driver `{id}` failed on this route: {e}")),
            };
            if let Err(e) = attached {
                *slot = Err(e);
            }
        }
    }
}
