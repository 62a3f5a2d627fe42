//! Run outputs: `aggregates.parquet`, `trajectories/`, `figures/`,
//! `recording.rrd`, `report.html`/`report.md`, `manifest.json`.
//! Every file is written to a temporary name and renamed into place, so a
//! reader (or a rerun after a crash) never sees a partial file.

pub mod aggregates;
pub mod compare;
pub mod figures;
pub mod fleet_report;
pub mod insights_report;
pub mod manifest;
pub mod recording;
pub mod trajectories;

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use polars::prelude::*;

#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {source}")]
    Polars { path: PathBuf, source: PolarsError },
    #[error(transparent)]
    Figure(#[from] figures::FigureError),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> OutputError + '_ {
    move |source| OutputError::Io { path: path.to_path_buf(), source }
}

pub use crate::files::write_atomic;

impl From<crate::files::FileError> for OutputError {
    fn from(e: crate::files::FileError) -> OutputError {
        OutputError::Io { path: e.path, source: e.source }
    }
}

/// Write a DataFrame as Parquet (zstd) atomically.
pub fn write_parquet(path: &Path, df: &mut DataFrame) -> Result<(), OutputError> {
    write_parquet_as(path, df, ParquetCompression::Zstd(None))
}

/// [`write_parquet`] uncompressed: for a run's short-lived files (spills,
/// journal parts until the end-of-run compaction), where a zstd context per
/// column chunk cost more than the writing (~40 % of a run of one-item
/// routes, chunk after chunk).
pub fn write_parquet_scratch(path: &Path, df: &mut DataFrame) -> Result<(), OutputError> {
    write_parquet_as(path, df, ParquetCompression::Uncompressed)
}

fn write_parquet_as(path: &Path, df: &mut DataFrame, compression: ParquetCompression) -> Result<(), OutputError> {
    write_atomic(path, |f| {
        // Buffered: the Parquet writer issues thousands of small writes.
        let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
        ParquetWriter::new(&mut w)
            .with_compression(compression)
            .finish(df)
            .map(|_| ())
            .map_err(|source| OutputError::Polars { path: path.to_path_buf(), source })?;
        w.flush().map_err(io(path))
    })
}

/// Read a Parquet file written by [`write_parquet`].
/// Rows `offset .. offset + len` of a Parquet file (fewer at its end): for
/// reading a large table in batches.
pub fn read_parquet_slice(path: &Path, offset: usize, len: usize) -> Result<DataFrame, OutputError> {
    let f = File::open(path).map_err(io(path))?;
    ParquetReader::new(f)
        .with_slice(Some((offset, len)))
        .finish()
        .map_err(|source| OutputError::Polars { path: path.to_path_buf(), source })
}

/// Rows of a Parquet file, from its metadata.
pub fn parquet_rows(path: &Path) -> Result<usize, OutputError> {
    let f = File::open(path).map_err(io(path))?;
    ParquetReader::new(f).num_rows().map_err(|source| OutputError::Polars { path: path.to_path_buf(), source })
}

pub fn read_parquet(path: &Path) -> Result<DataFrame, OutputError> {
    let f = File::open(path).map_err(io(path))?;
    ParquetReader::new(f).finish().map_err(|source| OutputError::Polars { path: path.to_path_buf(), source })
}

/// `routes/<route>.parquet`: the route's 1 m grid with every column the
/// route-phase stages wrote.
pub fn route_grid_path(out_dir: &std::path::Path, route: &str) -> std::path::PathBuf {
    out_dir.join("routes").join(format!("{route}.parquet"))
}

/// A progress bar on stderr (hidden when `show` is false), `what` naming the units.
pub fn progress_bar(len: u64, show: bool, what: &str) -> indicatif::ProgressBar {
    let bar = if show { indicatif::ProgressBar::new(len) } else { indicatif::ProgressBar::hidden() };
    let tpl = format!("{{bar:40}} {{pos}}/{{len}} {what}  {{elapsed_precise}} (eta {{eta}}) {{msg}}");
    bar.set_style(indicatif::ProgressStyle::with_template(&tpl).unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    bar
}
