//! The run directory, owned by one value for the run: its layout, the lock,
//! every write (atomic, through `output`), the removal of an earlier run's
//! files that this run's failed items must not seem to have, each finished
//! item's artifact list, and the journal (a chunk's rows appended and
//! spilled when it commits). The phases compute; they hand their results to
//! the sink, and nothing else in a run touches the directory.

use std::fs::File;
use std::path::{Path, PathBuf};

use polars::prelude::*;

use super::journal::{self, Journal, Spill};
use super::{RunError, WorkItem};
use crate::config::{OutputSpec, Pipeline};
use crate::features::GRID;
use crate::frames::ItemData;
use crate::output::aggregates::{self, AggregateRow};
use crate::output::{self, manifest, trajectories, OutputError};
use crate::stages::driver::PREDICTED;

pub struct RunSink<'p> {
    dir: PathBuf,
    p: &'p Pipeline,
    journal: Journal,
    /// Held for the run (see [`lock`]).
    _lock: File,
}

/// `predictions/<route>+<driver>.parquet`: a driver's predicted profile on the
/// route's 1 m grid beside the PID profile it started from.
pub fn predictions_path(out_dir: &Path, route: &str, driver: &str) -> PathBuf {
    out_dir.join("predictions").join(format!("{route}+{driver}.parquet"))
}

/// Hold `<out>/.lock` for the run: two runs writing one directory would
/// interleave their journals and outputs. The OS releases it when the
/// process ends, killed or not.
///
/// A lock just released can stay held for a moment: the lock belongs to
/// the open file, and a child process that another thread of this process
/// is starting (a Valhalla server) holds a copy of every open file from its
/// fork until its exec closes them. A run that starts in that moment would
/// be refused as if another run held the directory (seen once in the test
/// suite, where runs and servers start in parallel), so a held lock is
/// retried for [`LOCK_WAIT`] before the run is refused.
pub fn lock(out_dir: &Path) -> Result<File, RunError> {
    let path = out_dir.join(".lock");
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|source| OutputError::Io { path: path.clone(), source })?;
    let start = std::time::Instant::now();
    loop {
        match f.try_lock() {
            Ok(()) => return Ok(f),
            Err(std::fs::TryLockError::WouldBlock) if start.elapsed() < LOCK_WAIT => std::thread::sleep(LOCK_WAIT / 40),
            Err(std::fs::TryLockError::WouldBlock) => return Err(RunError::Locked(out_dir.to_path_buf())),
            Err(std::fs::TryLockError::Error(source)) => return Err(OutputError::Io { path, source }.into()),
        }
    }
}

/// How long a held output lock is retried before the run is refused.
pub const LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

impl<'p> RunSink<'p> {
    /// Create and lock the directory, and remove the temporary files of a
    /// run killed in it.
    pub fn open(dir: PathBuf, p: &'p Pipeline) -> Result<RunSink<'p>, RunError> {
        std::fs::create_dir_all(&dir).map_err(|source| OutputError::Io { path: dir.clone(), source })?;
        let lock = lock(&dir)?;
        journal::remove_stale_temps(&dir);
        let journal = Journal::new(&dir);
        Ok(RunSink { dir, p, journal, _lock: lock })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn journal(&self) -> &Journal {
        &self.journal
    }

    fn output(&self) -> &OutputSpec {
        &self.p.output
    }

    /// `routes/<route>.parquet` (with `output.trajectories`): the route's
    /// 1 m grid with every column its route phase wrote.
    pub fn route_grid(&self, route: &str, data: &ItemData) -> Result<(), String> {
        if let (true, Some(grid)) = (self.output().trajectories, data.frames.get(GRID)) {
            let mut df = grid.clone();
            output::write_parquet(&output::route_grid_path(&self.dir, route), &mut df)
                .map_err(|e| format!("writing the route grid: {e}"))?;
        }
        Ok(())
    }

    /// `predictions/<route>+<driver>.parquet` (with `output.trajectories`)
    /// of a route's driver phase; on a failure (the phase's or the write's)
    /// the file of an earlier run is removed.
    pub fn predictions(&self, route: &str, driver: &str, data: Result<ItemData, String>) -> Result<ItemData, String> {
        let path = predictions_path(&self.dir, route, driver);
        let written = data.and_then(|item| {
            if self.output().trajectories {
                let mut df = predictions_frame(&item, route, driver).map_err(|e| format!("building predictions: {e}"))?;
                output::write_parquet(&path, &mut df).map_err(|e| format!("writing predictions: {e}"))?;
            }
            Ok(item)
        });
        if written.is_err() {
            let _ = std::fs::remove_file(&path);
        }
        written
    }

    /// An item's trajectory and figure (as the output section asks).
    pub fn item_files(&self, item: &ItemData, route: &str, driver: &str, vehicle: &str) -> Result<(), String> {
        if self.output().trajectories {
            if let Some(mut df) = trajectories::to_frame(item, route, driver, vehicle).map_err(|e| format!("building trajectory: {e}"))? {
                output::write_parquet(&trajectories::path(&self.dir, route, driver, vehicle), &mut df).map_err(|e| e.to_string())?;
            }
            if let Some(band) = item.frames.get(crate::frames::SOC_BAND) {
                let mut df = band.clone();
                output::write_parquet(&trajectories::band_path(&self.dir, route, driver, vehicle), &mut df).map_err(|e| e.to_string())?;
            }
        }
        if self.output().figures && !item.summaries.is_empty() {
            output::figures::write(item, &self.dir, route, driver, vehicle).map_err(|e| format!("writing the figure: {e}"))?;
        }
        Ok(())
    }

    /// A failed item's trajectory and figures of an earlier run: they must
    /// not pass for this run's.
    pub fn remove_item_files(&self, route: &str, driver: &str, vehicle: &str) {
        let _ = std::fs::remove_file(trajectories::path(&self.dir, route, driver, vehicle));
        let _ = std::fs::remove_file(trajectories::band_path(&self.dir, route, driver, vehicle));
        for ext in ["png", "svg"] {
            let _ = std::fs::remove_file(output::figures::path(&self.dir, route, driver, vehicle, ext));
        }
    }

    /// The files a finished item's results live in (relative to the
    /// directory): those of its route grid, prediction, trajectory and
    /// figures that exist.
    pub fn artifacts(&self, it: &WorkItem) -> Vec<String> {
        let p = self.p;
        let (r, d, v) = (&p.routes[it.route].id, &p.drivers[it.driver].id, &p.vehicles[it.vehicle].id);
        let mut c = vec![
            output::route_grid_path(&self.dir, r),
            trajectories::path(&self.dir, r, d, v),
            trajectories::band_path(&self.dir, r, d, v),
        ];
        if p.driver_stage().is_some() {
            c.push(predictions_path(&self.dir, r, d));
        }
        for ext in ["png", "svg"] {
            c.push(output::figures::path(&self.dir, r, d, v, ext));
        }
        c.into_iter()
            .filter(|f| f.is_file())
            .filter_map(|f| f.strip_prefix(&self.dir).ok().map(|x| x.to_string_lossy().into_owned()))
            .collect()
    }

    /// A chunk's rows to the journal, as one part (after their files: a run
    /// killed from here on keeps them), and spilled in plan order for the
    /// final tables. `rows` are per item: plan index, item, key, rows.
    pub fn commit(&self, items: Vec<(usize, &WorkItem, &str, Vec<AggregateRow>)>, spills: &mut Vec<Spill>) -> Result<usize, RunError> {
        let mut failed = 0;
        let (mut chunk_rows, mut row_keys, mut arts, mut row_plan) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (ix, it, key, r) in items {
            let ok = r.iter().all(|x| x.error.is_none());
            failed += usize::from(!ok);
            let a = if ok { self.artifacts(it).join("\n") } else { String::new() };
            for _ in &r {
                row_keys.push(ok.then(|| key.to_string()));
                arts.push(a.clone());
                row_plan.push(ix as u32);
            }
            chunk_rows.extend(r);
        }
        let mut frame = journal::with_keys_all(aggregates::to_frame(&chunk_rows)?, row_keys, arts)?;
        drop(chunk_rows);
        self.journal.append_frame(&frame)?;
        frame.with_column(Column::new("plan_index".into(), row_plan))?;
        spills.extend(self.journal.spill(spills.len(), &mut frame)?);
        Ok(failed)
    }

    /// `aggregates.parquet` from the spills and the reused rows (plan
    /// order, batch by batch), and `recording.rrd` of the finished items;
    /// returns the rows when `keep_rows`.
    pub fn tables(&self, spills: &[Spill], reused: Option<&DataFrame>, keep_rows: bool) -> Result<Vec<AggregateRow>, RunError> {
        let (dir, record) = (&self.dir, self.output().recording);
        let empty = aggregates::to_frame(&[])?;
        let mut rows: Vec<AggregateRow> = Vec::new();
        let mut ok_items: Vec<(String, Vec<(String, String)>)> = Vec::new();
        journal::write_batches(&dir.join("aggregates.parquet"), &empty, |write| {
            journal::for_each_batch(spills, reused, |batch| {
                let agg = batch.drop_many(["plan_index", "item_key", "artifacts"]);
                if keep_rows {
                    rows.extend(
                        aggregates::from_frame(&agg)
                            .map_err(|m| OutputError::Io { path: dir.join("aggregates.parquet"), source: std::io::Error::other(m) })?,
                    );
                }
                if record {
                    output::recording::items_of(&agg, &mut ok_items)
                        .map_err(|m| OutputError::Io { path: dir.join("recording.rrd"), source: std::io::Error::other(m) })?;
                }
                write(&agg)
            })
        })?;
        if record {
            output::recording::Recording::write_from_dir(dir, &self.p.name, &ok_items)?;
        }
        Ok(rows)
    }

    /// `manifest.json`, then (when asked) the fleet report.
    pub fn finish(&self, m: &impl serde::Serialize, report: bool) -> Result<(), RunError> {
        manifest::write(&self.dir.join("manifest.json"), m)?;
        if self.output().report && report {
            output::fleet_report::write(&self.dir)?;
        }
        Ok(())
    }
}

/// Columns: `route_id, driver_id, distance_m, v_pid_mps, a_pid_mps2,
/// v_stitched_mps, v_pred_mps, v_pass_mps, a_pred_mps2, time_s, standing_s,
/// grade, beyond_training`.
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
            p.column("v_pass_mps")?.clone(),
            p.column("a_pred_mps2")?.clone(),
            p.column("time_s")?.clone(),
            p.column("standing_s")?.clone(),
            p.column("grade")?.clone(),
            p.column("beyond_training")?.clone(),
        ],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A lock released within [`LOCK_WAIT`] (a forked child's copy of the
    /// file closing at its exec) is taken; one held beyond it is refused.
    #[test]
    fn a_lock_released_in_a_moment_is_taken_one_held_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let open = || std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(dir.path().join(".lock")).unwrap();
        let held = open();
        held.try_lock().unwrap();
        let released = std::thread::spawn(move || {
            std::thread::sleep(std::time::Duration::from_millis(200));
            drop(held);
        });
        let f = lock(dir.path()).expect("taken once released");
        released.join().unwrap();
        drop(f);
        let held = open();
        held.try_lock().unwrap();
        assert!(matches!(lock(dir.path()), Err(RunError::Locked(_))));
    }
}
