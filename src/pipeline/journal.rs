//! The run journal: `journal/*.parquet` in the output directory, one part
//! per chunk of finished items, so that a run that is killed (or that lost
//! items to a Valhalla outage) can be rerun and computes only what is
//! missing or failed.
//!
//! A part is the aggregates table of the items that succeeded, plus
//! `item_key` (what the item was computed from, see [`ItemKeys`]) and
//! `artifacts` (the files it wrote, relative to the output directory,
//! newline-separated). Parts are written atomically after the item's own
//! files, so a journaled item's files are complete; on reading, an item counts
//! as done only if its key still matches the pipeline and every artifact
//! still exists. Failed items are never journaled: a rerun retries them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use polars::prelude::*;

use super::WorkItem;
use crate::config::Pipeline;
use crate::output::aggregates::{self, AggregateRow};
use crate::output::manifest::sha256_hex;
use crate::output::{self, OutputError};

pub const DIR: &str = "journal";

/// An item recorded as done.
#[derive(Clone, Debug, PartialEq)]
pub struct Done {
    pub rows: Vec<AggregateRow>,
    pub artifacts: Vec<String>,
}

/// The key of every item of a pipeline: SHA-256 over the tool version, the
/// stages' resolved configuration, the map dataset, the output switches,
/// and the item's route (spec and source file bytes), driver (spec and model
/// bytes) and vehicle (resolved parameters). Change any of them and the
/// item is computed again; change nothing and it is reused.
pub struct ItemKeys {
    common: String,
    routes: Vec<String>,
    drivers: Vec<String>,
    vehicles: Vec<String>,
}

fn file_sha(path: &Path, memo: &mut HashMap<PathBuf, String>) -> Result<String, OutputError> {
    if let Some(s) = memo.get(path) {
        return Ok(s.clone());
    }
    let bytes = std::fs::read(path).map_err(|source| OutputError::Io { path: path.to_path_buf(), source })?;
    let s = sha256_hex(&bytes);
    memo.insert(path.to_path_buf(), s.clone());
    Ok(s)
}

impl ItemKeys {
    pub fn new(p: &Pipeline) -> Result<ItemKeys, OutputError> {
        let mut memo = HashMap::new();
        let common = sha256_hex(
            format!(
                "{}|{:?}|{:?}|{}{}",
                env!("CARGO_PKG_VERSION"),
                p.stages,
                p.valhalla.as_ref().map(|v| &v.dataset),
                p.output.trajectories as u8,
                p.output.figures as u8,
            )
            .as_bytes(),
        );
        let mut routes = Vec::with_capacity(p.routes.len());
        for r in &p.routes {
            let file = match &r.kind {
                crate::config::RouteKind::DriveCycle { path } | crate::config::RouteKind::GeoJson { path, .. } => {
                    file_sha(path, &mut memo)?
                }
                crate::config::RouteKind::Od { .. } => String::new(),
            };
            routes.push(format!("{r:?}|{file}"));
        }
        let mut drivers = Vec::with_capacity(p.drivers.len());
        for d in &p.drivers {
            let model = match &d.model {
                Some(m) => file_sha(m, &mut memo)?,
                None => String::new(),
            };
            drivers.push(format!("{d:?}|{model}"));
        }
        let vehicles = p.vehicles.iter().map(|v| format!("{v:?}")).collect();
        Ok(ItemKeys { common, routes, drivers, vehicles })
    }

    pub fn key(&self, it: &WorkItem) -> String {
        sha256_hex(
            format!("{}|{}|{}|{}", self.common, self.routes[it.route], self.drivers[it.driver], self.vehicles[it.vehicle])
                .as_bytes(),
        )
    }
}

/// The output directory's journal.
pub struct Journal {
    dir: PathBuf,
    out_dir: PathBuf,
}

impl Journal {
    pub fn new(out_dir: &Path) -> Journal {
        Journal { dir: out_dir.join(DIR), out_dir: out_dir.to_path_buf() }
    }

    fn parts(&self) -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(&self.dir)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.extension().is_some_and(|e| e == "parquet")
                    && !p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with('.'))
            })
            .collect();
        v.sort();
        v
    }

    /// Items recorded as done whose key is in `wanted` and whose artifacts
    /// all exist. An unreadable part is skipped with a warning (its items
    /// are computed again), never trusted.
    pub fn load(&self, wanted: &std::collections::HashSet<String>) -> HashMap<String, Done> {
        let mut done: HashMap<String, Done> = HashMap::new();
        for part in self.parts() {
            match read_part(&part) {
                Ok(entries) => {
                    for (key, d) in entries {
                        if wanted.contains(&key) && d.artifacts.iter().all(|a| self.out_dir.join(a).is_file()) {
                            done.insert(key, d);
                        }
                    }
                }
                Err(e) => tracing::warn!("ignoring journal part {}: {e}", part.display()),
            }
        }
        done
    }

    /// Every entry of every readable part (an item in several parts once).
    pub fn entries(&self) -> Vec<(String, Done)> {
        let mut seen = std::collections::HashSet::new();
        let mut out = Vec::new();
        for part in self.parts() {
            for (k, d) in read_part(&part).unwrap_or_default() {
                if seen.insert(k.clone()) {
                    out.push((k, d));
                }
            }
        }
        out
    }

    /// Record finished items (one new part).
    pub fn append(&self, entries: &[(String, Done)]) -> Result<(), OutputError> {
        if entries.is_empty() {
            return Ok(());
        }
        let name = format!("part-{:020}-{}.parquet", now_ns(), std::process::id());
        self.write_part(&self.dir.join(name), entries)
    }

    /// Replace every part by one: `entries` and the entries of items outside
    /// `this_run` (other `--only` subsets), but nothing else of this run's
    /// items: they are done as `entries` says.
    pub fn compact(&self, entries: &[(String, Done)], this_run: &[String]) -> Result<(), OutputError> {
        let path = self.dir.join("entries");
        self.compact_frame(entries_frame(&path, entries)?, this_run)
    }

    /// [`compact`](Self::compact) for a table of finished items' rows (the
    /// aggregates columns plus `item_key` and `artifacts`, see
    /// [`with_keys`]). Old parts are read one at a time, so memory holds this
    /// run's table and one part.
    pub fn compact_frame(&self, mut ours: DataFrame, this_run: &[String]) -> Result<(), OutputError> {
        let old = self.parts();
        let keys: std::collections::HashSet<&str> = this_run.iter().map(String::as_str).collect();
        for part in &old {
            let Ok(df) = output::read_parquet(part) else { continue };
            let Ok(k) = df.column("item_key").and_then(|c| c.str().cloned()) else { continue };
            let mask: BooleanChunked = k.iter().map(|v| Some(v.is_some_and(|v| !keys.contains(v)))).collect();
            if let Ok(keep) = df.filter(&mask) {
                if keep.height() > 0 && keep.schema() == ours.schema() {
                    let polars = |source| OutputError::Polars { path: part.clone(), source };
                    ours.vstack_mut_owned(keep).map_err(polars)?;
                }
            }
        }
        let new = self.dir.join(format!("run-{:020}-{}.parquet", now_ns(), std::process::id()));
        output::write_parquet(&new, &mut ours)?;
        for p in old {
            if p != new {
                let _ = std::fs::remove_file(p);
            }
        }
        Ok(())
    }

    fn write_part(&self, path: &Path, entries: &[(String, Done)]) -> Result<(), OutputError> {
        output::write_parquet(path, &mut entries_frame(path, entries)?)
    }
}

/// The aggregates table `df` with the journal's columns: a row's item key
/// (`None`: its item failed, it is left out) and its item's files.
pub fn with_keys(df: DataFrame, keys: Vec<Option<String>>, artifacts: Vec<String>) -> Result<DataFrame, OutputError> {
    let path = PathBuf::from(DIR);
    let polars = |source| OutputError::Polars { path: path.clone(), source };
    let mut df = df;
    let mask: BooleanChunked = keys.iter().map(|k| Some(k.is_some())).collect();
    df.with_column(Column::new("item_key".into(), keys)).map_err(polars)?;
    df.with_column(Column::new("artifacts".into(), artifacts)).map_err(polars)?;
    df.filter(&mask).map_err(polars)
}

fn entries_frame(path: &Path, entries: &[(String, Done)]) -> Result<DataFrame, OutputError> {
    let rows: Vec<AggregateRow> = entries.iter().flat_map(|(_, d)| d.rows.iter().cloned()).collect();
    let mut keys = Vec::with_capacity(rows.len());
    let mut arts = Vec::with_capacity(rows.len());
    for (k, d) in entries {
        for _ in &d.rows {
            keys.push(Some(k.clone()));
            arts.push(d.artifacts.join("\n"));
        }
    }
    let df = aggregates::to_frame(&rows).map_err(|source| OutputError::Polars { path: path.to_path_buf(), source })?;
    with_keys(df, keys, arts)
}

fn now_ns() -> u128 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0)
}

fn read_part(path: &Path) -> Result<Vec<(String, Done)>, String> {
    let df = output::read_parquet(path).map_err(|e| e.to_string())?;
    let rows = aggregates::from_frame(&df)?;
    let col = |n: &str| -> Result<Vec<String>, String> {
        let c = df.column(n).map_err(|_| format!("no column `{n}`"))?;
        let c = c.str().map_err(|_| format!("column `{n}`: expected strings"))?;
        Ok(c.iter().map(|v| v.unwrap_or_default().to_string()).collect())
    };
    let (keys, arts) = (col("item_key")?, col("artifacts")?);
    // Rows of one item are adjacent (written together).
    let mut out: Vec<(String, Done)> = Vec::new();
    for ((row, key), art) in rows.into_iter().zip(keys).zip(arts) {
        match out.last_mut() {
            Some((k, d)) if *k == key => d.rows.push(row),
            _ => {
                let artifacts = art.split('\n').filter(|s| !s.is_empty()).map(str::to_string).collect();
                out.push((key, Done { rows: vec![row], artifacts }));
            }
        }
    }
    Ok(out)
}

/// Remove temporary files a killed run left behind (`.<name>.<pid>.<n>.tmp`).
pub fn remove_stale_temps(out_dir: &Path) {
    for sub in ["", DIR, "routes", "trajectories", "figures", "predictions"] {
        let dir = out_dir.join(sub);
        for e in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            let name = e.file_name();
            let name = name.to_string_lossy();
            if name.starts_with('.') && name.ends_with(".tmp") {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}
