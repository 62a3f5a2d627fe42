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
//!
//! Every chunk's rows (failed ones too) are also spilled to
//! `journal/.spill-<pid>/` while the run goes on; the final
//! `aggregates.parquet` and the compacted journal are assembled from the
//! spills in batches ([`for_each_batch`], [`write_batches`]), so no run holds
//! all its rows in memory.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use polars::prelude::*;

use super::WorkItem;
use crate::config::Pipeline;
use crate::output::aggregates;
use crate::output::manifest::{hex, sha256_hex};
use crate::output::{self, OutputError};

pub const DIR: &str = "journal";

/// The key of every item of a pipeline: SHA-256 over the build
/// ([`crate::BUILD`]: the tool version and a digest of its sources), the
/// stages' resolved configuration, the map dataset, the output switches,
/// and the item's route (spec and source file bytes), driver (spec and model
/// bytes) and vehicle (resolved parameters). Change any of them and the
/// item is computed again; change nothing and it is reused.
///
/// Per route it holds only the 32-byte digest of the route's file; the key
/// text is made when a key is asked for, so a plan of 10⁵ routes does not
/// hold 10⁵ route descriptions twice.
pub struct ItemKeys<'p> {
    p: &'p Pipeline,
    common: String,
    route_files: Vec<Option<[u8; 32]>>,
    drivers: Vec<String>,
    vehicles: Vec<String>,
}

fn file_digest(path: &Path) -> Result<[u8; 32], OutputError> {
    use sha2::Digest;
    let bytes = std::fs::read(path).map_err(|source| OutputError::Io { path: path.to_path_buf(), source })?;
    Ok(sha2::Sha256::digest(&bytes).into())
}

impl<'p> ItemKeys<'p> {
    pub fn new(p: &'p Pipeline) -> Result<ItemKeys<'p>, OutputError> {
        Self::with_build(p, crate::BUILD)
    }

    /// The keys as the build `build` makes them ([`new`](Self::new): this one).
    fn with_build(p: &'p Pipeline, build: &str) -> Result<ItemKeys<'p>, OutputError> {
        let common = sha256_hex(
            format!(
                "{}|{:?}|{:?}|{}{}",
                build,
                p.stages,
                p.valhalla.as_ref().map(|v| &v.dataset),
                p.output.trajectories as u8,
                p.output.figures as u8,
            )
            .as_bytes(),
        );
        // Several routes can be features of one GeoJSON file: hash it once.
        let mut last: Option<(&Path, [u8; 32])> = None;
        let mut route_files = Vec::with_capacity(p.routes.len());
        for r in &p.routes {
            route_files.push(match &r.kind {
                crate::sources::RouteKind::DriveCycle { path } | crate::sources::RouteKind::GeoJson { path, .. } => {
                    let d = match last {
                        Some((lp, d)) if lp == path.as_path() => d,
                        _ => file_digest(path)?,
                    };
                    last = Some((path.as_path(), d));
                    Some(d)
                }
                crate::sources::RouteKind::Od { .. } => None,
            });
        }
        let mut drivers = Vec::with_capacity(p.drivers.len());
        for d in &p.drivers {
            let model = match &d.model {
                Some(m) => hex(&file_digest(m)?),
                None => String::new(),
            };
            drivers.push(format!("{d:?}|{model}"));
        }
        let vehicles = p.vehicles.iter().map(|v| format!("{v:?}")).collect();
        Ok(ItemKeys { p, common, route_files, drivers, vehicles })
    }

    pub fn key(&self, it: &WorkItem) -> String {
        self.key_with(&self.route_part(it.route), it)
    }

    /// The key text shared by a route's items: made once per route when its
    /// items' keys are made together ([`ItemKeys::key_with`]).
    pub fn route_part(&self, route: usize) -> String {
        let file = self.route_files[route].map(|d| hex(&d)).unwrap_or_default();
        format!("{}|{:?}|{file}", self.common, self.p.routes[route])
    }

    /// The key of `it`, whose route's [`ItemKeys::route_part`] is `route_part`.
    pub fn key_with(&self, route_part: &str, it: &WorkItem) -> String {
        sha256_hex(format!("{route_part}|{}|{}", self.drivers[it.driver], self.vehicles[it.vehicle]).as_bytes())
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

    /// The parts, in name order (dot names are never parts).
    pub fn parts(&self) -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(&self.dir)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.extension().is_some_and(|e| e == "parquet") && !p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with('.'))
            })
            .collect();
        v.sort();
        v
    }

    /// Every item key in the parts (one column read per part): which plan
    /// items a resumed run must look up.
    pub fn keys(&self) -> std::collections::HashSet<String> {
        let mut out = std::collections::HashSet::new();
        for part in self.parts() {
            let Ok(f) = std::fs::File::open(&part) else { continue };
            let Ok(df) = ParquetReader::new(f).with_columns(Some(vec!["item_key".into()])).finish() else { continue };
            let Ok(k) = df.column("item_key").and_then(|c| c.str().cloned()) else { continue };
            out.extend(k.iter().flatten().map(str::to_string));
        }
        out
    }

    /// The rows of the journaled items
    /// whose key is in `index` (key → plan position) and whose files all
    /// exist, with a `plan_index` column; and the set of those keys. Parts
    /// are read one at a time and rows stay columnar, so a long run resumed
    /// does not hold its earlier results as structs.
    pub fn load_frame(&self, index: &HashMap<String, u32>) -> (Option<DataFrame>, std::collections::HashSet<String>) {
        let mut taken: HashMap<String, usize> = HashMap::new();
        let mut files_ok: HashMap<String, bool> = HashMap::new();
        let mut frames: Vec<DataFrame> = Vec::new();
        for (pi, part) in self.parts().iter().enumerate() {
            let df = match output::read_parquet(part) {
                Ok(df) => df,
                Err(e) => {
                    tracing::warn!("ignoring journal part {}: {e}", part.display());
                    continue;
                }
            };
            let (Ok(keys), Ok(arts)) =
                (df.column("item_key").and_then(|c| c.str().cloned()), df.column("artifacts").and_then(|c| c.str().cloned()))
            else {
                tracing::warn!("ignoring journal part {}: no item_key/artifacts", part.display());
                continue;
            };
            let mut mask = Vec::with_capacity(df.height());
            let mut plan = Vec::with_capacity(df.height());
            for (k, a) in keys.iter().zip(arts.iter()) {
                let Some((k, &ix)) = k.and_then(|k| index.get_key_value(k)) else {
                    mask.push(false);
                    continue;
                };
                let ok = *files_ok
                    .entry(k.to_string())
                    .or_insert_with(|| a.unwrap_or("").split('\n').filter(|x| !x.is_empty()).all(|x| self.out_dir.join(x).is_file()));
                let first = *taken.entry(k.to_string()).or_insert(pi) == pi;
                mask.push(ok && first);
                if ok && first {
                    plan.push(ix);
                }
            }
            let mask: BooleanChunked = mask.into_iter().map(Some).collect();
            if let Ok(mut keep) = df.filter(&mask) {
                if keep.height() > 0 && keep.with_column(Column::new("plan_index".into(), plan)).is_ok() {
                    frames.push(keep);
                }
            }
        }
        let done: std::collections::HashSet<String> =
            taken.into_iter().filter(|(k, _)| files_ok.get(k).copied().unwrap_or(false)).map(|(k, _)| k).collect();
        (concat(frames), done)
    }

    /// Replace every part by one, in batches: this
    /// run's finished rows (from its spills and the reused rows), then the
    /// entries of items outside this run's plan from the old parts, one part
    /// at a time (`in_plan(route, driver, vehicle)`: the item is this run's,
    /// so an old entry of it is superseded). Then the old parts and the
    /// spills are removed.
    pub fn compact_batches(
        &self,
        spills: &[Spill],
        reused: Option<&DataFrame>,
        in_plan: &dyn Fn(&str, &str, &str) -> bool,
    ) -> Result<(), OutputError> {
        let old = self.parts();
        let empty = with_keys_all(
            aggregates::to_frame(&[]).map_err(|source| OutputError::Polars { path: self.dir.clone(), source })?,
            Vec::new(),
            Vec::new(),
        )?;
        let new = self.dir.join(format!("run-{:020}-{}.parquet", now_ns(), std::process::id()));
        write_batches(&new, &empty, |write| {
            for_each_batch(spills, reused, |batch| {
                let polars = |source| OutputError::Polars { path: self.dir.clone(), source };
                let batch = batch.drop("plan_index").map_err(polars)?;
                write(&finished_only(&batch)?)
            })?;
            // Old parts a slice at a time: a compacted part holds a whole
            // earlier run (or a shard, in a merge).
            for part in &old {
                let Ok(rows) = output::parquet_rows(part) else { continue };
                for off in (0..rows).step_by(COMPACT_BATCH) {
                    let Ok(df) = output::read_parquet_slice(part, off, COMPACT_BATCH) else { break };
                    let ids = ["route_id", "driver_id", "vehicle_id"].map(|c| df.column(c).and_then(|c| c.str().cloned()));
                    let [Ok(r), Ok(d), Ok(v)] = ids else { break };
                    let mask: BooleanChunked = r
                        .iter()
                        .zip(d.iter())
                        .zip(v.iter())
                        .map(|((r, d), v)| Some(!in_plan(r.unwrap_or(""), d.unwrap_or(""), v.unwrap_or(""))))
                        .collect();
                    if let Ok(keep) = df.filter(&mask) {
                        if keep.height() > 0 && keep.schema() == empty.schema() {
                            write(&keep)?;
                        }
                    }
                }
            }
            Ok(())
        })?;
        for p in old {
            if p != new {
                let _ = std::fs::remove_file(p);
            }
        }
        let _ = std::fs::remove_dir_all(self.spill_dir());
        Ok(())
    }

    /// Record a chunk's finished items (one new part) from its table
    /// (aggregates columns, `item_key`, `artifacts`; failed rows dropped).
    pub fn append_frame(&self, df: &DataFrame) -> Result<(), OutputError> {
        let mut part = finished_only(df)?;
        if part.height() == 0 {
            return Ok(());
        }
        let name = format!("part-{:020}-{}.parquet", now_ns(), std::process::id());
        output::write_parquet_scratch(&self.dir.join(name), &mut part)
    }
}

/// The aggregates table `df` with the journal's columns: a row's item key
/// (`None`: its item failed) and its item's files; every row kept.
pub fn with_keys_all(df: DataFrame, keys: Vec<Option<String>>, artifacts: Vec<String>) -> Result<DataFrame, OutputError> {
    let polars = |source| OutputError::Polars { path: PathBuf::from(DIR), source };
    let mut df = df;
    df.with_column(Column::new("item_key".into(), keys)).map_err(polars)?;
    df.with_column(Column::new("artifacts".into(), artifacts)).map_err(polars)?;
    Ok(df)
}

fn finished_only(df: &DataFrame) -> Result<DataFrame, OutputError> {
    let polars = |source| OutputError::Polars { path: PathBuf::from(DIR), source };
    let mask = df.column("item_key").map_err(polars)?.is_not_null();
    df.filter(&mask).map_err(polars)
}

fn now_ns() -> u128 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0)
}

/// Stack frames of one schema (None for none).
pub fn concat(frames: Vec<DataFrame>) -> Option<DataFrame> {
    let mut it = frames.into_iter();
    let mut acc = it.next()?;
    for f in it {
        if acc.vstack_mut_owned(f).is_err() {
            tracing::warn!("journal frames of different schemas; one left out");
        }
    }
    Some(acc)
}

/// Remove temporary files a killed run left behind (`.<name>.<pid>.<n>.tmp`,
/// `journal/.spill-<pid>/`). Only ever called with the directory's lock held.
pub fn remove_stale_temps(out_dir: &Path) {
    for e in std::fs::read_dir(out_dir.join(DIR)).into_iter().flatten().flatten() {
        if e.file_name().to_string_lossy().starts_with(".spill-") {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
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

/// A chunk's rows as computed this run (ok and failed), spilled to disk in
/// plan order so the end of the run can assemble the final tables in
/// batches instead of holding every row.
pub struct Spill {
    pub path: PathBuf,
    /// Largest `plan_index` in the file.
    pub hi: u32,
}

impl Journal {
    /// `journal/.spill-<pid>/`: this run's spills (a dot name: never a part).
    pub fn spill_dir(&self) -> PathBuf {
        self.dir.join(format!(".spill-{}", std::process::id()))
    }

    /// Write a chunk's table (with `plan_index`) as spill `n`.
    pub fn spill(&self, n: usize, df: &mut DataFrame) -> Result<Option<Spill>, OutputError> {
        let polars = |source| OutputError::Polars { path: self.spill_dir(), source };
        let hi = df.column("plan_index").map_err(polars)?.u32().map_err(polars)?.max();
        let Some(hi) = hi else { return Ok(None) };
        let path = self.spill_dir().join(format!("chunk-{n:08}.parquet"));
        output::write_parquet_scratch(&path, df)?;
        Ok(Some(Spill { path, hi }))
    }
}

/// Feed `f` the run's rows in plan order, one batch per spill (with the
/// reused rows that fall in its plan range), then the reused rows after the
/// last spill. Memory: one spill and the reused rows.
pub fn for_each_batch(
    spills: &[Spill],
    reused: Option<&DataFrame>,
    mut f: impl FnMut(DataFrame) -> Result<(), OutputError>,
) -> Result<(), OutputError> {
    let sort = |df: DataFrame, path: &Path| -> Result<DataFrame, OutputError> {
        df.sort(["plan_index"], SortMultipleOptions::default().with_maintain_order(true))
            .map_err(|source| OutputError::Polars { path: path.to_path_buf(), source })
    };
    let range = |lo: Option<u32>, hi: Option<u32>| -> Result<Option<DataFrame>, OutputError> {
        let Some(r) = reused else { return Ok(None) };
        let polars = |source| OutputError::Polars { path: PathBuf::from(DIR), source };
        let ix = r.column("plan_index").map_err(polars)?.u32().map_err(polars)?.clone();
        let mask: BooleanChunked =
            ix.iter().map(|v| Some(v.is_some_and(|v| lo.is_none_or(|lo| v > lo) && hi.is_none_or(|hi| v <= hi)))).collect();
        let part = r.filter(&mask).map_err(polars)?;
        Ok((part.height() > 0).then_some(part))
    };
    let mut prev: Option<u32> = None;
    for s in spills {
        let mut df = output::read_parquet(&s.path)?;
        if let Some(extra) = range(prev, Some(s.hi))? {
            df.vstack_mut_owned(extra).map_err(|source| OutputError::Polars { path: s.path.clone(), source })?;
        }
        f(sort(df, &s.path)?)?;
        prev = Some(s.hi);
    }
    if let Some(rest) = range(prev, None)? {
        f(sort(rest, Path::new(DIR))?)?;
    }
    Ok(())
}

/// Rows read at a time from an old journal part when compacting.
const COMPACT_BATCH: usize = 65_536;

/// Rows per row group of the tables written in batches.
const ROW_GROUP: usize = 8192;

/// Write `path` atomically from batches of one schema (`schema_of` an empty
/// frame of it, used when no batch comes).
pub fn write_batches(
    path: &Path,
    empty: &DataFrame,
    mut feed: impl FnMut(&mut dyn FnMut(&DataFrame) -> Result<(), OutputError>) -> Result<(), OutputError>,
) -> Result<(), OutputError> {
    let polars = |source| OutputError::Polars { path: path.to_path_buf(), source };
    output::write_atomic(path, |f| {
        let mut buf = std::io::BufWriter::with_capacity(1 << 20, &mut *f);
        let mut w =
            ParquetWriter::new(&mut buf).with_compression(ParquetCompression::Zstd(None)).batched(empty.schema()).map_err(polars)?;
        // Batches are gathered into row groups of about ROW_GROUP rows: the
        // writer keeps metadata per row group, so one per spill would make
        // its memory grow with the run.
        let mut rows = 0usize;
        let mut pending: Option<DataFrame> = None;
        feed(&mut |df: &DataFrame| {
            rows += df.height();
            match pending.as_mut() {
                Some(acc) => {
                    acc.vstack_mut(df).map_err(polars)?;
                }
                None if df.height() > 0 => pending = Some(df.clone()),
                None => {}
            }
            if pending.as_ref().is_some_and(|p| p.height() >= ROW_GROUP) {
                let mut group = pending.take().unwrap_or_default();
                group.rechunk_mut();
                w.write_batch(&group).map_err(polars)?;
            }
            Ok(())
        })?;
        if let Some(mut group) = pending.take() {
            group.rechunk_mut();
            w.write_batch(&group).map_err(polars)?;
        } else if rows == 0 {
            w.write_batch(empty).map_err(polars)?;
        }
        w.finish().map(|_| ()).map_err(polars)?;
        std::io::Write::flush(&mut buf).map_err(|source| OutputError::Io { path: path.to_path_buf(), source })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Another build (the same version, other sources: a `git pull`, an
    /// edit) keys every item anew, so a rerun computes it again; the same
    /// build keys it the same, so a rerun reuses it.
    #[test]
    fn another_build_keys_every_item_anew() {
        let p = crate::config::load_pipeline(&Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/epa_cycles.yaml")).unwrap();
        let it = WorkItem { route: 0, driver: 0, vehicle: 0 };
        let this = ItemKeys::new(&p).unwrap().key(&it);
        assert_eq!(this, ItemKeys::new(&p).unwrap().key(&it));
        assert_eq!(this, ItemKeys::with_build(&p, crate::BUILD).unwrap().key(&it));
        let other = concat!(env!("CARGO_PKG_VERSION"), "+0000000000000000");
        assert_ne!(this, ItemKeys::with_build(&p, other).unwrap().key(&it));
        assert!(crate::BUILD.len() == env!("CARGO_PKG_VERSION").len() + 17, "{}", crate::BUILD);
    }
}
