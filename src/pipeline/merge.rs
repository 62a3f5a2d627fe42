//! `bev-batch merge DIR… --out DIR`: the output directories of the shards of
//! one plan (`run --shard I/N`) combined into the files a single run writes
//! — `aggregates.parquet` in plan order, the per-item and per-route files,
//! the journal (so a rerun into the merged directory has nothing to do),
//! the recording, the report and a manifest that sums the shards'.
//!
//! The shards must come from the same pipeline file (same SHA-256), the
//! same `--only` and the same N, every index exactly once, each finished
//! (a manifest is written last). Shard I holds every N-th route from the
//! I-th, in plan order, so the plan order is restored by interleaving.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use polars::prelude::*;

use super::journal::{self, Journal};
use crate::output::aggregates::{self, AggregateRow};
use crate::output::{write_atomic, OutputError};

#[derive(Debug)]
pub struct MergeReport {
    /// The merged rows in plan order, if there are at most `keep_routes`
    /// routes (else empty: a fleet's rows stay on disk).
    pub rows: Vec<AggregateRow>,
    pub shards: usize,
    pub items_total: u64,
    pub items_failed: u64,
    pub files: usize,
}

/// Subdirectories holding per-item and per-route files.
const FILE_DIRS: &[&str] = &["routes", "trajectories", "bands", "predictions", "figures"];

struct Shard {
    dir: PathBuf,
    /// The manifest without its `inputs`.
    manifest: Value,
    pipeline_sha: Option<String>,
    index: usize,
    count: usize,
}

/// Shards that cannot be merged, or a merge that failed.
#[derive(Debug, thiserror::Error)]
pub enum MergeError {
    #[error("no shard directories given")]
    NoShards,
    #[error("{0}: this run was not a shard (run with --shard I/N to make shards to merge)")]
    NotAShard(PathBuf),
    #[error("{0}: `shard` must have `index` and `count`")]
    BadShard(PathBuf),
    /// Every way the shards do not belong together, one per line.
    #[error("{}", .0.join("\n"))]
    Mismatch(Vec<String>),
    #[error("--out {0} is one of the shards")]
    OutIsShard(PathBuf),
    /// The shards' routes or files do not fit one plan.
    #[error("{0}")]
    Plan(String),
    #[error("{0}")]
    Manifest(String),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Output(#[from] OutputError),
    #[error(transparent)]
    Recording(#[from] crate::output::recording::RecordingError),
    #[error(transparent)]
    Run(#[from] super::RunError),
}

fn read_shard(dir: &Path) -> Result<Shard, MergeError> {
    let mpath = dir.join("manifest.json");
    // The inputs list (a hash per route file) is not held: only the
    // pipeline file's hash is kept, to check the shards belong together.
    let mut pipeline_sha = None;
    let manifest = Value::Object(
        crate::output::manifest::read(&mpath, &mut |h| {
            if h.role == "pipeline" && pipeline_sha.is_none() {
                pipeline_sha = Some(h.sha256);
            }
        })
        .map_err(MergeError::Manifest)?,
    );
    let sh = manifest.get("shard").filter(|v| !v.is_null()).ok_or_else(|| MergeError::NotAShard(dir.to_path_buf()))?;
    let num = |k: &str| sh.get(k).and_then(Value::as_u64).map(|n| n as usize);
    match (num("index"), num("count")) {
        (Some(index), Some(count)) => Ok(Shard { dir: dir.to_path_buf(), manifest, pipeline_sha, index, count }),
        _ => Err(MergeError::BadShard(mpath)),
    }
}

/// Check that the shards belong together; every problem at once.
fn check(shards: &[Shard]) -> Result<(), MergeError> {
    let mut errs = Vec::new();
    let first = &shards[0];
    for s in &shards[1..] {
        for (what, a, b) in [
            ("pipeline", first.manifest.get("pipeline"), s.manifest.get("pipeline")),
            ("--only", first.manifest.get("only"), s.manifest.get("only")),
        ] {
            if a != b {
                errs.push(format!("{}: {what} {} differs from {}'s {}", s.dir.display(), fmt(b), first.dir.display(), fmt(a)));
            }
        }
        if s.pipeline_sha != first.pipeline_sha {
            errs.push(format!("{}: made from a different pipeline file than {} (SHA-256 differs)", s.dir.display(), first.dir.display()));
        }
        if s.count != first.count {
            errs.push(format!("{}: shard of {} but {} is a shard of {}", s.dir.display(), s.count, first.dir.display(), first.count));
        }
    }
    let mut by_index: BTreeMap<usize, Vec<&Path>> = BTreeMap::new();
    for s in shards {
        by_index.entry(s.index).or_default().push(&s.dir);
    }
    for (i, dirs) in &by_index {
        if dirs.len() > 1 {
            let list: Vec<String> = dirs.iter().map(|d| d.display().to_string()).collect();
            errs.push(format!("shard {i} given {} times: {}", dirs.len(), list.join(", ")));
        }
    }
    let missing: Vec<String> = (0..first.count).filter(|i| !by_index.contains_key(i)).map(|i| format!("{i}/{}", first.count)).collect();
    if !missing.is_empty() {
        errs.push(format!("missing shard(s) {}", missing.join(", ")));
    }
    if errs.is_empty() {
        Ok(())
    } else {
        Err(MergeError::Mismatch(errs))
    }
}

fn fmt(v: Option<&Value>) -> String {
    v.map(|v| v.to_string()).unwrap_or_else(|| "(none)".into())
}

/// A shard's `aggregates.parquet` read in batches, a route (its rows are
/// contiguous, in plan order) at a time: a merge holds one batch per shard,
/// not the shards' rows.
struct Routes {
    path: PathBuf,
    total: usize,
    off: usize,
    buf: Option<DataFrame>,
    pos: usize,
}

/// Rows read per batch.
const BATCH: usize = 8192;

impl Routes {
    fn open(path: PathBuf) -> Result<Routes, OutputError> {
        let total = crate::output::parquet_rows(&path)?;
        Ok(Routes { path, total, off: 0, buf: None, pos: 0 })
    }

    /// Rows left at `pos`, reading the next batch when this one is used up.
    fn fill(&mut self) -> Result<bool, OutputError> {
        if self.buf.as_ref().is_some_and(|b| self.pos < b.height()) {
            return Ok(true);
        }
        if self.off >= self.total {
            return Ok(false);
        }
        let df = crate::output::read_parquet_slice(&self.path, self.off, BATCH)?;
        self.off += df.height().max(1);
        self.pos = 0;
        let more = df.height() > 0;
        self.buf = Some(df);
        Ok(more)
    }

    /// The next route's rows, `None` after the last.
    fn next_route(&mut self) -> Result<Option<DataFrame>, OutputError> {
        let path = self.path.clone();
        let polars = move |source| OutputError::Polars { path: path.clone(), source };
        let mut out: Option<DataFrame> = None;
        let mut id: Option<String> = None;
        while self.fill()? {
            let Some(buf) = self.buf.as_ref() else { break };
            let ids = buf.column("route_id").and_then(|c| c.str().cloned()).map_err(polars.clone())?;
            let here = ids.get(self.pos).unwrap_or("").to_string();
            if id.get_or_insert_with(|| here.clone()) != &here {
                break;
            }
            let mut end = self.pos;
            while end < buf.height() && ids.get(end) == Some(here.as_str()) {
                end += 1;
            }
            let piece = buf.slice(self.pos as i64, end - self.pos);
            self.pos = end;
            out = Some(match out {
                None => piece,
                Some(mut o) => {
                    o.vstack_mut(&piece).map_err(polars.clone())?;
                    o
                }
            });
            if end < buf.height() {
                break;
            }
        }
        Ok(out)
    }
}

/// Hard link (same file system), else copy; atomically either way.
fn place(src: &Path, dst: &Path) -> Result<(), OutputError> {
    let _ = std::fs::remove_file(dst);
    if std::fs::hard_link(src, dst).is_ok() {
        return Ok(());
    }
    let bytes = std::fs::read(src).map_err(|source| OutputError::Io { path: src.to_path_buf(), source })?;
    write_atomic(dst, |f| {
        use std::io::Write;
        f.write_all(&bytes).map_err(|source| OutputError::Io { path: dst.to_path_buf(), source })
    })
}

pub fn merge(dirs: &[PathBuf], out: &Path, keep_routes: usize) -> Result<MergeReport, MergeError> {
    if dirs.is_empty() {
        return Err(MergeError::NoShards);
    }
    let mut shards = dirs.iter().map(|d| read_shard(d)).collect::<Result<Vec<_>, _>>()?;
    check(&shards)?;
    shards.sort_by_key(|s| s.index);
    let out_abs = std::fs::canonicalize(out).ok();
    if shards.iter().any(|s| std::fs::canonicalize(&s.dir).ok() == out_abs && out_abs.is_some()) {
        return Err(MergeError::OutIsShard(out.to_path_buf()));
    }
    fn io(path: &Path) -> impl FnOnce(std::io::Error) -> MergeError + '_ {
        move |source| MergeError::Io { path: path.to_path_buf(), source }
    }
    std::fs::create_dir_all(out).map_err(io(out))?;
    let _lock = super::lock(out)?;

    // Aggregates in plan order: route j of shard i is route i + j·N, read
    // and written a batch at a time.
    let n = shards.len();
    let mut cursors = shards.iter().map(|s| Routes::open(s.dir.join("aggregates.parquet"))).collect::<Result<Vec<_>, _>>()?;
    let mut rows = Vec::new();
    let mut recorded = Vec::new();
    let mut routes = 0usize;
    let record = shards.iter().any(|s| s.dir.join(crate::output::recording::FILE).is_file());
    let empty = aggregates::to_frame(&[]).map_err(|source| OutputError::Polars { path: out.join("aggregates.parquet"), source })?;
    let mut plan_error: Option<String> = None;
    journal::write_batches(&out.join("aggregates.parquet"), &empty, |write| {
        loop {
            let (i, j) = (routes % n, routes / n);
            let Some(g) = cursors[i].next_route()? else {
                // The plan ends here: every other shard must have ended too.
                for (k, c) in cursors.iter_mut().enumerate() {
                    if c.next_route()?.is_some() {
                        plan_error = Some(format!(
                            "shard {i}/{n} has {j} routes where the plan puts route {} in it, but shard {k}/{n} has more; were the shards run with the same inputs?",
                            routes
                        ));
                    }
                }
                return Ok(());
            };
            if routes < keep_routes {
                rows.extend(
                    aggregates::from_frame(&g)
                        .map_err(|m| OutputError::Io { path: out.join("aggregates.parquet"), source: std::io::Error::other(m) })?,
                );
            } else {
                rows.clear();
            }
            if record {
                crate::output::recording::items_of(&g, &mut recorded)
                    .map_err(|m| OutputError::Io { path: out.join(crate::output::recording::FILE), source: std::io::Error::other(m) })?;
            }
            write(&g)?;
            routes += 1;
        }
    })?;
    if let Some(err) = plan_error {
        return Err(MergeError::Plan(err));
    }

    // Per-item and per-route files; a name in two shards is an error.
    let mut files = 0;
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    for s in &shards {
        for sub in FILE_DIRS {
            let Ok(rd) = std::fs::read_dir(s.dir.join(sub)) else { continue };
            std::fs::create_dir_all(out.join(sub)).map_err(io(&out.join(sub)))?;
            for entry in rd.flatten() {
                let name = entry.file_name().to_string_lossy().into_owned();
                if name.starts_with('.') || !entry.path().is_file() {
                    continue;
                }
                let rel = format!("{sub}/{name}");
                if let Some(prev) = seen.insert(rel.clone(), s.index) {
                    return Err(MergeError::Plan(format!("{rel} is in shard {prev} and shard {}; the shards overlap", s.index)));
                }
                place(&entry.path(), &out.join(&rel))?;
                files += 1;
            }
        }
    }
    // The shards' journal parts, put side by side and compacted into one, so
    // a rerun into the merged directory reuses every item.
    let journal = Journal::new(out);
    for old in journal.parts() {
        let _ = std::fs::remove_file(old);
    }
    let jdir = out.join(journal::DIR);
    std::fs::create_dir_all(&jdir).map_err(io(&jdir))?;
    for s in &shards {
        for part in Journal::new(&s.dir).parts() {
            let name = part.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            place(&part, &jdir.join(format!("shard{}-{name}", s.index)))?;
        }
    }
    journal.compact_batches(&[], None, &|_, _, _| false)?;

    let name = shards[0].manifest.get("pipeline").and_then(Value::as_str).unwrap_or("merged").to_string();
    if record {
        crate::output::recording::Recording::write_from_dir(out, &name, &recorded)?;
    }
    // Shard 0's inputs are copied entry by entry while the manifest is written.
    let manifest = merged_manifest(&shards);
    let head = manifest.as_object().cloned().unwrap_or_default();
    let from = shards[0].dir.join("manifest.json");
    crate::output::manifest::write(&out.join("manifest.json"), &crate::output::manifest::WithInputsOf { head: &head, from: &from })?;
    if shards.iter().any(|s| s.dir.join("report.html").is_file()) {
        crate::output::fleet_report::write(out)?;
    }
    let u = |k: &str| manifest.get(k).and_then(Value::as_u64).unwrap_or(0);
    Ok(MergeReport { rows, shards: n, items_total: u("items_total"), items_failed: u("items_failed"), files })
}

/// Shard 0's manifest with counts summed, wall time the longest shard's,
/// per-stage busy time and inference summed, and the shards listed.
fn merged_manifest(shards: &[Shard]) -> Value {
    let mut m = shards[0].manifest.clone();
    let sum = |k: &str| -> u64 { shards.iter().map(|s| s.manifest.get(k).and_then(Value::as_u64).unwrap_or(0)).sum() };
    for k in ["items_total", "items_ok", "items_failed", "items_reused", "valhalla_requests", "valhalla_restarts"] {
        m[k] = json!(sum(k));
    }
    let wall = shards.iter().filter_map(|s| s.manifest.get("wall_s").and_then(Value::as_f64)).fold(0.0, f64::max);
    m["wall_s"] = json!(wall);
    m["shard"] = Value::Null;
    if let Some(stages) = m.get_mut("stages").and_then(Value::as_array_mut) {
        for (k, st) in stages.iter_mut().enumerate() {
            let busy: f64 = shards.iter().filter_map(|s| s.manifest["stages"].get(k)?.get("busy_s")?.as_f64()).sum();
            st["busy_s"] = json!(busy);
        }
    }
    if m.get("inference").is_some_and(|v| !v.is_null()) {
        for k in ["windows", "calls"] {
            m["inference"][k] = json!(shards.iter().filter_map(|s| s.manifest["inference"].get(k)?.as_u64()).sum::<u64>());
        }
        for k in ["model_s", "prep_s"] {
            m["inference"][k] = json!(shards.iter().filter_map(|s| s.manifest["inference"].get(k)?.as_f64()).sum::<f64>());
        }
    }
    m["merged_from"] = json!(shards
        .iter()
        .map(|s| json!({"dir": s.dir.display().to_string(), "shard": format!("{}/{}", s.index, s.count), "wall_s": s.manifest["wall_s"], "jobs": s.manifest["jobs"]}))
        .collect::<Vec<_>>());
    m
}
