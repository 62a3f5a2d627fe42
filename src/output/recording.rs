//! `recording.rrd`: one Rerun recording per run (open it with `rerun
//! recording.rrd`), and `bev-batch inspect` to list what an `.rrd` holds.
//!
//! Entities:
//! - `routes/<route>/path` — the matched route as `GeoPoints` (every 10 m);
//!   `routes/<route>/signals`, `stop_signs`, `yield_signs` — `GeoPoints` of
//!   the map features (one entity per kind: `GeoPoints` carry no labels);
//!   `routes/<route>/events` — a `TextLog` per feature on the distance timeline;
//!   `routes/<route>/v_ref_mps`, `grade` — `Scalars` per metre.
//! - `items/<route>/<driver>/<vehicle>/<profile>/<series>` — `Scalars` for
//!   `speed_mps, accel_mps2, p_wheel_w, p_motor_w, p_batt_w, energy_wh, soc`,
//!   one row per sample, on the timelines `distance_m` (sequence, whole metres)
//!   and `time` (duration).
//! - `items/<route>/<driver>/<vehicle>/soc_band/{soc_p10, soc_p50, soc_p90}`
//!   — the uncertainty stage's SOC band (`bands/`), on `distance_m`.
//!
//! Logged column-wise (`send_columns`), one call per series. The file is
//! written under a temporary name and renamed when the recording is closed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rerun::external::re_log_encoding::DecoderApp;
use rerun::log::{Chunk, LogMsg};
use rerun::{GeoPoints, RecordingStream, Scalars, TextLog, TimeColumn};

use crate::frames::ItemData;
use crate::frames::GRID;

pub const FILE: &str = "recording.rrd";

/// Series logged per profile.
pub const SERIES: &[&str] = &["speed_mps", "accel_mps2", "p_wheel_w", "p_motor_w", "p_batt_w", "energy_wh", "soc"];

/// A run's recording, shared by all workers (`RecordingStream` is thread-safe).
pub struct Recording {
    rec: RecordingStream,
    tmp: PathBuf,
    path: PathBuf,
}

/// A recording that cannot be written or read. Rerun, polars and the file
/// system each have their own error types; their message is kept.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("recording: {0}")]
    Write(String),
    /// Reading `path` (`bev-batch inspect`).
    #[error("{path}: {message}")]
    Read { path: PathBuf, message: String },
}

fn err(e: impl std::fmt::Display) -> RecordingError {
    RecordingError::Write(e.to_string())
}

/// Append the items that succeeded in an aggregates table (in its order) to
/// `routes` (route → its (driver, vehicle) pairs), as
/// [`Recording::write_from_dir`] takes them.
pub fn items_of(df: &polars::prelude::DataFrame, routes: &mut Vec<(String, Vec<(String, String)>)>) -> Result<(), RecordingError> {
    let col = |n: &str| -> Result<Vec<Option<String>>, RecordingError> {
        let c = df.column(n).map_err(err)?.str().map_err(err)?.clone();
        Ok(c.iter().map(|v| v.map(str::to_string)).collect())
    };
    let (r, d, v, st) = (col("route_id")?, col("driver_id")?, col("vehicle_id")?, col("status")?);
    for i in (0..df.height()).filter(|&i| st[i].as_deref() == Some("ok")) {
        let (route, pair) = (r[i].clone().unwrap_or_default(), (d[i].clone().unwrap_or_default(), v[i].clone().unwrap_or_default()));
        match routes.last_mut() {
            Some((id, items)) if *id == route => {
                if items.last() != Some(&pair) {
                    items.push(pair)
                }
            }
            _ => routes.push((route, vec![pair])),
        }
    }
    Ok(())
}

impl Recording {
    pub fn create(out_dir: &Path, pipeline: &str) -> Result<Recording, RecordingError> {
        std::fs::create_dir_all(out_dir).map_err(err)?;
        let path = out_dir.join(FILE);
        let tmp = out_dir.join(format!(".{FILE}.{}.tmp", std::process::id()));
        // Application ids take letters, digits, `_` and `-` (no `.` or `/`).
        let name: String = pipeline.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' || c == '-' { c } else { '_' }).collect();
        let app = rerun::ApplicationId::try_from(format!("bev-batch_{name}")).map_err(err)?;
        let rec = rerun::RecordingStreamBuilder::new(app).save(&tmp).map_err(err)?;
        Ok(Recording { rec, tmp, path })
    }

    /// The route's map and features (once per route).
    pub fn log_route(&self, route: &str, item: &ItemData) -> Result<(), RecordingError> {
        if !item.frames.contains_key(GRID) {
            return Ok(());
        }
        let col = |c: &str| item.f64s(GRID, c).map_err(err);
        let (d, lat, lon) = (col("distance_m")?, col("lat")?, col("lon")?);
        let base = format!("routes/{route}");
        let every: Vec<[f64; 2]> = lat.iter().zip(&lon).step_by(10).map(|(&a, &b)| [a, b]).collect();
        self.rec
            .log_static(
                format!("{base}/path"),
                &GeoPoints::from_lat_lon(every)
                    .with_radii([rerun::components::Radius::new_ui_points(2.0)])
                    .with_colors([rerun::Color::from_rgb(31, 119, 180)]),
            )
            .map_err(err)?;
        let seq: Vec<i64> = d.iter().map(|x| x.round() as i64).collect();
        let mut events: Vec<(i64, String)> = Vec::new();
        for (c, name, rgb) in [
            ("traffic_signal", "signals", (220, 30, 30)),
            ("stop_sign", "stop_signs", (140, 0, 0)),
            ("yield_sign", "yield_signs", (230, 140, 0)),
        ] {
            let flags = item.bools(GRID, c).map_err(err)?;
            let at: Vec<usize> = (0..flags.len()).filter(|&i| flags[i]).collect();
            if at.is_empty() {
                continue;
            }
            let pts: Vec<[f64; 2]> = at.iter().map(|&i| [lat[i], lon[i]]).collect();
            self.rec
                .log_static(
                    format!("{base}/{name}"),
                    &GeoPoints::from_lat_lon(pts)
                        .with_radii([rerun::components::Radius::new_ui_points(6.0)])
                        .with_colors([rerun::Color::from_rgb(rgb.0, rgb.1, rgb.2)]),
                )
                .map_err(err)?;
            events.extend(at.iter().map(|&i| (seq[i], format!("{} at {:.0} m", c.replace('_', " "), d[i]))));
        }
        events.sort();
        for (s, text) in events {
            self.rec.set_time_sequence("distance_m", s);
            self.rec.log(format!("{base}/events"), &TextLog::new(text)).map_err(err)?;
        }
        self.rec.reset_time();
        for c in ["v_ref_mps", "grade"] {
            if let Ok(v) = item.f64s(GRID, c) {
                self.rec
                    .send_columns(
                        format!("{base}/{c}"),
                        [TimeColumn::new_sequence("distance_m", seq.clone())],
                        Scalars::new(v).columns_of_unit_batches().map_err(err)?,
                    )
                    .map_err(err)?;
            }
        }
        Ok(())
    }

    /// Every profile of one item's trajectory table (profiles stacked, as
    /// `trajectories/` writes them).
    pub fn log_trajectory(
        &self,
        traj: &polars::prelude::DataFrame,
        route: &str,
        driver: &str,
        vehicle: &str,
    ) -> Result<(), RecordingError> {
        let profiles: Vec<String> =
            traj.column("profile").and_then(|c| c.str().cloned()).map_err(err)?.iter().map(|v| v.unwrap_or_default().to_string()).collect();
        let mut start = 0;
        while start < profiles.len() {
            let profile = &profiles[start];
            let len = profiles[start..].iter().take_while(|p| *p == profile).count();
            let mut data = ItemData::default();
            data.frames.insert("t".into(), traj.slice(start as i64, len));
            let col = |c: &str| data.f64s("t", c).map_err(err);
            let seq: Vec<i64> = col("distance_m")?.iter().map(|x| x.round() as i64).collect();
            let t = col("time_s")?;
            for s in SERIES {
                let idx = [TimeColumn::new_sequence("distance_m", seq.clone()), TimeColumn::new_duration_secs("time", t.clone())];
                self.rec
                    .send_columns(
                        format!("items/{route}/{driver}/{vehicle}/{profile}/{s}"),
                        idx,
                        Scalars::new(col(s)?).columns_of_unit_batches().map_err(err)?,
                    )
                    .map_err(err)?;
            }
            start += len;
        }
        Ok(())
    }

    /// An item's SOC band (P10/P50/P90 over the uncertainty draws) per stretch.
    pub fn log_band(&self, band: &polars::prelude::DataFrame, route: &str, driver: &str, vehicle: &str) -> Result<(), RecordingError> {
        let mut data = ItemData::default();
        data.frames.insert("b".into(), band.clone());
        let col = |c: &str| data.f64s("b", c).map_err(err);
        let seq: Vec<i64> = col("distance_m")?.iter().map(|x| x.round() as i64).collect();
        for s in ["soc_p10", "soc_p50", "soc_p90"] {
            self.rec
                .send_columns(
                    format!("items/{route}/{driver}/{vehicle}/soc_band/{s}"),
                    [TimeColumn::new_sequence("distance_m", seq.clone())],
                    Scalars::new(col(s)?).columns_of_unit_batches().map_err(err)?,
                )
                .map_err(err)?;
        }
        Ok(())
    }

    /// The run's recording, built from what the run directory holds: each
    /// route's grid (`routes/`) and each finished item's trajectory, in plan
    /// order. Built at the end of a run from files, it is the same whether
    /// the items were computed now or by an earlier, interrupted run.
    pub fn write_from_dir(out_dir: &Path, pipeline: &str, routes: &[(String, Vec<(String, String)>)]) -> Result<PathBuf, RecordingError> {
        let rec = Recording::create(out_dir, pipeline)?;
        for (route, items) in routes {
            let grid = crate::output::route_grid_path(out_dir, route);
            if grid.is_file() {
                let df = super::read_parquet(&grid).map_err(err)?;
                let mut data = ItemData::default();
                data.frames.insert(GRID.into(), df);
                rec.log_route(route, &data)?;
            }
            for (driver, vehicle) in items {
                let path = super::trajectories::path(out_dir, route, driver, vehicle);
                if path.is_file() {
                    let df = super::read_parquet(&path).map_err(err)?;
                    rec.log_trajectory(&df, route, driver, vehicle)?;
                }
                let band = super::trajectories::band_path(out_dir, route, driver, vehicle);
                if band.is_file() {
                    rec.log_band(&super::read_parquet(&band).map_err(err)?, route, driver, vehicle)?;
                }
            }
        }
        rec.close()
    }

    /// Flush, write the footer and put the file in place.
    pub fn close(self) -> Result<PathBuf, RecordingError> {
        let Recording { rec, tmp, path } = self;
        rec.flush_blocking().map_err(err)?;
        drop(rec); // the last handle: the file sink writes its footer and joins
        std::fs::rename(&tmp, &path).map_err(err)?;
        Ok(path)
    }
}

/// Per entity: rows, component names and whether it is static.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EntitySummary {
    pub rows: usize,
    pub components: Vec<String>,
    pub timelines: Vec<String>,
    pub is_static: bool,
}

/// Read an `.rrd` and summarize it by entity path.
pub fn inspect(path: &Path) -> Result<BTreeMap<String, EntitySummary>, RecordingError> {
    let fail = |e: &dyn std::fmt::Display| RecordingError::Read { path: path.to_path_buf(), message: e.to_string() };
    let f = std::fs::File::open(path).map_err(|e| fail(&e))?;
    let len = f.metadata().map_err(|e| fail(&e))?.len();
    let mut out: BTreeMap<String, EntitySummary> = BTreeMap::new();
    if len == 0 {
        return Err(fail(&"the file is empty (0 bytes); expected a Rerun recording (.rrd)"));
    }
    let not_rrd = |e: &dyn std::fmt::Display| fail(&format!("not a readable Rerun recording: {e}"));
    let mut msgs = DecoderApp::decode_eager(std::io::BufReader::new(f)).map_err(|e| not_rrd(&e))?;
    for msg in msgs.by_ref() {
        let LogMsg::ArrowMsg(_, arrow) = msg.map_err(|e| not_rrd(&e))? else { continue };
        let chunk = Chunk::from_arrow_msg(&arrow).map_err(|e| fail(&e))?;
        let e = out.entry(chunk.entity_path().to_string()).or_default();
        e.rows += chunk.num_rows();
        e.is_static |= chunk.is_static();
        for d in chunk.component_descriptors() {
            let s = d.to_string();
            if !e.components.contains(&s) {
                e.components.push(s);
            }
        }
        for t in chunk.timelines().keys() {
            let s = t.to_string();
            if !e.timelines.contains(&s) {
                e.timelines.push(s);
            }
        }
    }
    // A complete recording ends with a footer (written when the recording is
    // closed); a cut-off file ends without one, or mid-message.
    let footers = msgs.rrd_manifests().map_err(|e| fail(&e))?;
    if footers.is_empty() || msgs.num_bytes_processed() < len {
        return Err(fail(&format!(
            "incomplete recording ({} of {len} bytes decoded, {} footer(s)): the writer did not finish",
            msgs.num_bytes_processed(),
            footers.len()
        )));
    }
    Ok(out)
}
