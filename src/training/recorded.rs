//! Recorded trips: GPS traces with speed, read from CSV or Parquet in our
//! format (`time_s, lat, lon, speed_mps`, optional `driver_id`, `trip_id`)
//! or as SUMO floating-car data (`timestep_time, vehicle_id, vehicle_x`
//! (lon with `--fcd-output.geo`), `vehicle_y` (lat), `vehicle_speed`).
//!
//! A file that cannot be read at all (missing column, not a table) is one
//! error naming the file; a bad value only rejects the trip it belongs to,
//! with the line (CSV) or row (Parquet) in the reason, so one broken trip
//! never loses the others.

use std::collections::HashMap;
use std::path::Path;

use polars::prelude::*;

/// One recorded trip, time-ordered.
#[derive(Clone, Debug, Default)]
pub struct RecordedTrip {
    pub driver: String,
    pub trip: String,
    pub file: String,
    pub time_s: Vec<f64>,
    pub lat: Vec<f64>,
    pub lon: Vec<f64>,
    pub speed_mps: Vec<f64>,
    /// Why the trip cannot be used, found while reading (first problem).
    pub problem: Option<String>,
}

/// Longest time between two samples of one piece of a trip, s: `ingest`
/// splits a trip where the log has a longer gap (a GPS dropout, the logger
/// off), so no piece straddles one.
pub const MAX_GAP_S: f64 = 10.0;
/// Fewest samples / shortest duration of a usable trip.
pub const MIN_SAMPLES: usize = 10;
/// Largest plausible speed, m/s (250 km/h).
pub const MAX_SPEED_MPS: f64 = 70.0;

#[derive(Debug, thiserror::Error)]
pub enum RecordedError {
    #[error("{file}: {message}")]
    File { file: String, message: String },
}

/// Column names of the two formats.
struct Names {
    time: &'static str,
    lat: &'static str,
    lon: &'static str,
    speed: &'static str,
    trip: &'static str,
    driver: &'static str,
}
const OURS: Names = Names { time: "time_s", lat: "lat", lon: "lon", speed: "speed_mps", trip: "trip_id", driver: "driver_id" };
const FCD: Names =
    Names { time: "timestep_time", lat: "vehicle_y", lon: "vehicle_x", speed: "vehicle_speed", trip: "vehicle_id", driver: "vehicle_type" };

/// Columns read from a file, with a label per row for messages.
struct Table {
    t: Vec<f64>,
    lat: Vec<f64>,
    lon: Vec<f64>,
    v: Vec<f64>,
    trip: Vec<String>,
    driver: Vec<Option<String>>,
    at: Vec<String>,
    fcd: bool,
}

/// Read every trip of `path`. `driver` names the driver when the file has no
/// driver column (SUMO FCD has none unless `vehicle_type` was written).
pub fn read(path: &Path, driver: Option<&str>) -> Result<Vec<RecordedTrip>, RecordedError> {
    let file = path.display().to_string();
    let err = |message: String| RecordedError::File { file: file.clone(), message };
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let table = match ext.as_str() {
        "csv" => read_csv(path).map_err(err)?,
        "parquet" => read_parquet(path).map_err(err)?,
        _ => return Err(err(format!("unsupported recorded-trip format `.{ext}`; expected .csv or .parquet"))),
    };
    if table.t.is_empty() {
        return Err(err("no samples".into()));
    }
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("trip").to_string();
    let mut order: Vec<(String, String)> = Vec::new();
    let mut rows: HashMap<(String, String), Vec<usize>> = HashMap::new();
    for i in 0..table.t.len() {
        let d = match (&table.driver[i], driver) {
            (Some(d), _) if !d.is_empty() => d.clone(),
            (_, Some(d)) => d.to_string(),
            _ => {
                return Err(err(format!(
                    "{}: no driver: the file has no `{}` column; name one with DRIVER=PATH",
                    table.at[i],
                    if table.fcd { FCD.driver } else { OURS.driver }
                )))
            }
        };
        let t = if table.trip[i].is_empty() { stem.clone() } else { table.trip[i].clone() };
        let key = (d, t);
        rows.entry(key.clone()).or_insert_with(|| {
            order.push(key.clone());
            Vec::new()
        });
        rows.get_mut(&key).unwrap().push(i);
    }
    Ok(order
        .into_iter()
        .map(|key| {
            let mut idx = rows.remove(&key).unwrap_or_default();
            idx.sort_by(|&a, &b| table.t[a].total_cmp(&table.t[b]));
            let mut trip = RecordedTrip { driver: key.0, trip: key.1, file: file.clone(), ..Default::default() };
            for &i in &idx {
                trip.time_s.push(table.t[i]);
                trip.lat.push(table.lat[i]);
                trip.lon.push(table.lon[i]);
                trip.speed_mps.push(table.v[i]);
            }
            trip.problem = check(&table, &idx);
            trip
        })
        .collect())
}

/// The first reason a trip cannot be used, if any.
fn check(tb: &Table, idx: &[usize]) -> Option<String> {
    for (k, &i) in idx.iter().enumerate() {
        let at = &tb.at[i];
        if !tb.t[i].is_finite() {
            return Some(format!("{at}: time is {}", tb.t[i]));
        }
        if !(tb.lat[i].is_finite() && tb.lat[i].abs() <= 90.0 && tb.lon[i].is_finite() && tb.lon[i].abs() <= 180.0) {
            return Some(format!("{at}: position lat {}, lon {} is not a WGS84 coordinate", tb.lat[i], tb.lon[i]));
        }
        if !(tb.v[i].is_finite() && tb.v[i] >= 0.0) {
            return Some(format!("{at}: speed must be finite and ≥ 0 m/s, found {}", tb.v[i]));
        }
        if tb.v[i] > MAX_SPEED_MPS {
            return Some(format!("{at}: speed {} m/s is above {MAX_SPEED_MPS} m/s; is the unit km/h?", tb.v[i]));
        }
        if k > 0 {
            let dt = tb.t[i] - tb.t[idx[k - 1]];
            if dt <= 0.0 {
                return Some(format!("{at}: time {} repeats an earlier sample of the trip", tb.t[i]));
            }
        }
    }
    if idx.len() < MIN_SAMPLES {
        return Some(format!("{} samples; a trip needs at least {MIN_SAMPLES}", idx.len()));
    }
    None
}

fn read_csv(path: &Path) -> Result<Table, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("cannot read: {e}"))?;
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty() && !l.starts_with('#'));
    let (hline, header) = lines.next().ok_or("empty file; expected a header `time_s,lat,lon,speed_mps[,driver_id][,trip_id]`")?;
    // SUMO writes CSV with `;`.
    let sep = if header.contains(';') { ';' } else { ',' };
    let cols: Vec<&str> = header.split(sep).map(|s| s.trim()).collect();
    let fcd = cols.contains(&FCD.time);
    let n = if fcd { &FCD } else { &OURS };
    let find = |c: &str| cols.iter().position(|x| *x == c);
    let need = |c: &'static str| {
        find(c).ok_or_else(|| {
            format!(
                "line {}: missing column `{c}`; expected {} (found `{header}`)",
                hline + 1,
                if fcd {
                    "SUMO FCD with --fcd-output.geo: timestep_time, vehicle_id, vehicle_x, vehicle_y, vehicle_speed"
                } else {
                    "time_s, lat, lon, speed_mps (optional driver_id, trip_id)"
                }
            )
        })
    };
    let (ti, lai, loi, vi) = (need(n.time)?, need(n.lat)?, need(n.lon)?, need(n.speed)?);
    let (tri, dri) = (find(n.trip), find(n.driver));
    let mut tb = Table { t: vec![], lat: vec![], lon: vec![], v: vec![], trip: vec![], driver: vec![], at: vec![], fcd };
    for (ln, line) in lines {
        let f: Vec<&str> = line.split(sep).map(|s| s.trim()).collect();
        if f.len() != cols.len() {
            return Err(format!("line {}: expected {} fields like the header, found {}", ln + 1, cols.len(), f.len()));
        }
        // A value that is not a number makes NaN, which rejects its trip only.
        let num = |i: usize| f[i].parse::<f64>().unwrap_or(f64::NAN);
        tb.t.push(num(ti));
        tb.lat.push(num(lai));
        tb.lon.push(num(loi));
        tb.v.push(num(vi));
        tb.trip.push(tri.map(|i| f[i].to_string()).unwrap_or_default());
        tb.driver.push(dri.map(|i| f[i].to_string()));
        tb.at.push(format!("line {}", ln + 1));
    }
    Ok(tb)
}

fn read_parquet(path: &Path) -> Result<Table, String> {
    let f = std::fs::File::open(path).map_err(|e| format!("cannot open: {e}"))?;
    let df = ParquetReader::new(f).finish().map_err(|e| format!("not a readable Parquet file: {e}"))?;
    let fcd = df.column(FCD.time).is_ok();
    let n = if fcd { &FCD } else { &OURS };
    let num = |c: &str| -> Result<Vec<f64>, String> {
        let col = df.column(c).map_err(|_| {
            format!(
                "missing column `{c}`; expected {}",
                if fcd {
                    "SUMO FCD with --fcd-output.geo: timestep_time, vehicle_id, vehicle_x, vehicle_y, vehicle_speed"
                } else {
                    "time_s, lat, lon, speed_mps (optional driver_id, trip_id)"
                }
            )
        })?;
        if !col.dtype().is_primitive_numeric() {
            return Err(format!("column `{c}`: expected numbers, found {}", col.dtype()));
        }
        let col = col.cast(&DataType::Float64).map_err(|e| e.to_string())?;
        Ok(col.f64().map_err(|e| e.to_string())?.iter().map(|x| x.unwrap_or(f64::NAN)).collect())
    };
    let text = |c: &str| -> Result<Option<Vec<String>>, String> {
        let Ok(col) = df.column(c) else { return Ok(None) };
        let col = col.cast(&DataType::String).map_err(|e| format!("column `{c}`: {e}"))?;
        Ok(Some(col.str().map_err(|e| e.to_string())?.iter().map(|x| x.unwrap_or("").to_string()).collect()))
    };
    let t = num(n.time)?;
    let rows = t.len();
    Ok(Table {
        lat: num(n.lat)?,
        lon: num(n.lon)?,
        v: num(n.speed)?,
        trip: text(n.trip)?.unwrap_or_else(|| vec![String::new(); rows]),
        driver: text(n.driver)?.map(|v| v.into_iter().map(Some).collect()).unwrap_or_else(|| vec![None; rows]),
        at: (0..rows).map(|i| format!("row {i}")).collect(),
        t,
        fcd,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(name: &str, text: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("bev-batch-recorded-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn file_level_problems_name_the_file_and_line() {
        let p = write("no_speed.csv", "time_s,lat,lon\n0,60.17,24.94\n");
        let e = read(&p, Some("d")).unwrap_err().to_string();
        assert!(e.contains("no_speed.csv") && e.contains("line 1") && e.contains("missing column `speed_mps`"), "{e}");
        let p = write("empty.csv", "");
        assert!(read(&p, Some("d")).unwrap_err().to_string().contains("empty file"));
        let p = write("trip.gpx", "<gpx/>");
        assert!(read(&p, Some("d")).unwrap_err().to_string().contains("expected .csv or .parquet"));
        let p = write("ragged.csv", "time_s,lat,lon,speed_mps\n0,60.17,24.94\n");
        assert!(read(&p, Some("d")).unwrap_err().to_string().contains("line 2: expected 4 fields"));
        let p = write("nodriver.csv", "time_s,lat,lon,speed_mps\n0,60.17,24.94,0\n");
        assert!(read(&p, None).unwrap_err().to_string().contains("DRIVER=PATH"));
    }

    #[test]
    fn a_bad_value_rejects_its_trip_only_and_trips_are_time_ordered() {
        let mut s = String::from("driver_id,trip_id,time_s,lat,lon,speed_mps\n");
        for i in (0..12).rev() {
            s.push_str(&format!("a,t1,{i},60.17,24.94,{}\n", i as f64 * 0.5));
            s.push_str(&format!("a,t2,{i},60.17,24.94,{}\n", if i == 5 { "fast".to_string() } else { "1".into() }));
        }
        let trips = read(&write("two.csv", &s), None).unwrap();
        assert_eq!(trips.len(), 2);
        assert!(trips[0].problem.is_none() && trips[0].time_s.windows(2).all(|w| w[0] < w[1]));
        let why = trips[1].problem.as_deref().unwrap();
        assert!(why.contains("line 15") && why.contains("speed must be finite"), "{why}");
    }

    #[test]
    fn sumo_fcd_csv_is_read_with_semicolons() {
        let mut s = String::from("timestep_time;vehicle_id;vehicle_x;vehicle_y;vehicle_speed\n");
        for i in 0..12 {
            s.push_str(&format!("{i}.0;v0;24.94;60.17;{}\n", i as f64));
        }
        let trips = read(&write("fcd.csv", &s), Some("calm")).unwrap();
        assert_eq!((trips[0].driver.as_str(), trips[0].trip.as_str(), trips[0].lat[0]), ("calm", "v0", 60.17));
        assert_eq!(trips[0].speed_mps[11], 11.0);
    }
}
