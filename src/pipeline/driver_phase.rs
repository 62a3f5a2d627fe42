//! The driver phase of a chunk of routes: each driver's model on all of the
//! chunk's routes at once (batched windows), between the route stages and
//! the per-vehicle stages. Also writes `predictions/<route>+<driver>.parquet`.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use polars::prelude::*;
use rayon::prelude::*;

use super::RunCtx;
use crate::driver::batch::BatchStats;
use crate::driver::DriverModel;
use crate::frames::ItemData;
use crate::output;
use crate::stages::driver::{DriverParams, PREDICTED};
use crate::features::GRID;

type Data = Result<ItemData, String>;

/// `predictions/<route>+<driver>.parquet`: a driver's predicted profile on the
/// route's 1 m grid beside the PID profile it started from.
pub fn predictions_path(out_dir: &Path, route: &str, driver: &str) -> PathBuf {
    out_dir.join("predictions").join(format!("{route}+{driver}.parquet"))
}

/// Columns: `route_id, driver_id, distance_m, v_pid_mps, a_pid_mps2,
/// v_stitched_mps, v_pred_mps, a_pred_mps2, time_s, standing_s, grade`.
fn predictions_frame(item: &ItemData, route: &str, driver: &str) -> PolarsResult<DataFrame> {
    let g = &item.frames[GRID];
    let p = &item.frames[PREDICTED];
    let n = p.height();
    DataFrame::new(
        n,
        vec![
            Column::new("route_id".into(), vec![route; n]),
            Column::new("driver_id".into(), vec![driver; n]),
            p.column("distance_grid_m")?.clone().with_name("distance_m".into()),
            g.column("v_pid_mps")?.clone(),
            g.column("a_pid_mps2")?.clone(),
            p.column("v_stitched_mps")?.clone(),
            p.column("v_pred_mps")?.clone(),
            p.column("a_pred_mps2")?.clone(),
            p.column("time_s")?.clone(),
            p.column("standing_s")?.clone(),
            p.column("grade")?.clone(),
        ],
    )
}

/// `[driver][k]`: route `routes[k]`'s data with driver's `predicted` frame.
pub(super) fn run(
    rc: &RunCtx<'_>,
    stage: usize,
    params: &DriverParams,
    models: &[Option<Arc<DriverModel>>],
    routes: &[usize],
    bases: &[Data],
) -> (Vec<Vec<Data>>, BatchStats) {
    let p = rc.p;
    let stage_id = &p.stages[stage].id;
    // Drivers run side by side: each has its own session, and a small
    // model's call is mostly fixed cost that one core would serialise.
    let per_driver: Vec<(Vec<Data>, BatchStats)> = models
        .par_iter()
        .enumerate()
        .map(|(d, model)| {
            let driver = &p.drivers[d].id;
            let Some(model) = model else {
                return (bases.iter().map(|_| Err(format!("driver `{driver}` has no model"))).collect(), BatchStats::default());
            };
            let ok: Vec<&ItemData> = bases.iter().filter_map(|b| b.as_ref().ok()).collect();
            // A panic here (a bug) fails this driver's routes of the chunk, not the run.
            let (preds, s) = catch_unwind(AssertUnwindSafe(|| crate::stages::driver::run_batched(params, model, &ok)))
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
            let data: Vec<Data> = data
                .into_par_iter()
                .zip(routes.par_iter())
                .map(|(item, &ri)| {
                    let path = predictions_path(rc.out_dir, &p.routes[ri].id, driver);
                    let written = item.and_then(|item| {
                        if p.output.trajectories {
                            let mut df = predictions_frame(&item, &p.routes[ri].id, driver)
                                .map_err(|e| format!("building predictions: {e}"))?;
                            output::write_parquet(&path, &mut df).map_err(|e| format!("writing predictions: {e}"))?;
                        }
                        Ok(item)
                    });
                    if written.is_err() {
                        // A stale file from an earlier run must not pass for this run's.
                        let _ = std::fs::remove_file(&path);
                    }
                    written
                })
                .collect();
            (data, s)
        })
        .collect();
    let mut stats = BatchStats::default();
    let mut out = Vec::with_capacity(per_driver.len());
    for (data, s) in per_driver {
        stats.add(&s);
        out.push(data);
    }
    (out, stats)
}
