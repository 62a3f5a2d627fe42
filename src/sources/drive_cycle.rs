//! Drive-cycle source: a speed–time trace from CSV or Parquet.
//!
//! Writes frame `cycle`: `time_s` (s), `speed_mps` (m/s), `grade` (rise/run;
//! 0 where the file has no `grade` column). Other columns are ignored with a
//! warning. Every value is checked (finite, speed ≥ 0, |grade| ≤ 1, time
//! strictly increasing) and a bad one is reported with its line (CSV) or row
//! (Parquet).

use std::fs::File;
use std::path::Path;

use polars::prelude::*;

use super::SourceError;
use crate::frames::ColumnSpec;

pub const FRAME: &str = "cycle";
const REQUIRED: [&str; 2] = ["time_s", "speed_mps"];
const OPTIONAL: [&str; 1] = ["grade"];

pub fn produces() -> Vec<ColumnSpec> {
    vec![ColumnSpec::f64(FRAME, "time_s", "s"), ColumnSpec::f64(FRAME, "speed_mps", "m/s"), ColumnSpec::f64(FRAME, "grade", "rise/run")]
}

/// Read a cycle file (by extension: `.csv` or `.parquet`).
pub fn read(path: &Path) -> Result<DataFrame, SourceError> {
    let file = path.display().to_string();
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let (t, v, g, where_) = match ext.as_str() {
        "csv" => read_csv(path)?,
        "parquet" => read_parquet(path)?,
        _ => {
            return Err(SourceError::File { file, message: format!("unsupported drive-cycle format `.{ext}`; expected .csv or .parquet") })
        }
    };
    check(&file, &t, &v, &g, &where_)?;
    let n = t.len();
    DataFrame::new(n, vec![Column::new("time_s".into(), t), Column::new("speed_mps".into(), v), Column::new("grade".into(), g)])
        .map_err(|e| SourceError::File { file, message: e.to_string() })
}

/// How to name row `i` in an error: its CSV line, or its Parquet row.
enum Where {
    Lines(Vec<usize>),
    Rows,
}

fn at(file: &str, w: &Where, i: usize, message: String) -> SourceError {
    match w {
        Where::Lines(lines) => SourceError::AtLine { file: file.to_string(), line: lines[i], message },
        Where::Rows => SourceError::File { file: file.to_string(), message: format!("row {i}: {message}") },
    }
}

/// Largest gap between two samples, s.
const MAX_STEP_S: f64 = 3600.0;

fn check(file: &str, t: &[f64], v: &[f64], g: &[f64], w: &Where) -> Result<(), SourceError> {
    if t.len() < 2 {
        return Err(SourceError::File {
            file: file.to_string(),
            message: format!("a drive cycle needs at least 2 samples, found {}", t.len()),
        });
    }
    for i in 0..t.len() {
        if !t[i].is_finite() {
            return Err(at(file, w, i, format!("time_s must be finite, found {}", t[i])));
        }
        if !(v[i].is_finite() && v[i] >= 0.0) {
            return Err(at(file, w, i, format!("speed_mps must be finite and ≥ 0, found {}", v[i])));
        }
        if v[i] > 100.0 {
            return Err(at(file, w, i, format!("speed_mps {} is above 100 m/s (360 km/h); is the unit km/h?", v[i])));
        }
        if !(g[i].is_finite() && g[i].abs() <= 1.0) {
            return Err(at(file, w, i, format!("grade must be a finite rise/run in [-1, 1], found {}", g[i])));
        }
        if i > 0 && t[i] <= t[i - 1] {
            return Err(at(file, w, i, format!("time_s must strictly increase, found {} after {}", t[i], t[i - 1])));
        }
        // Samples are integrated step by step: an hour without a sample is
        // a broken log (or a unit mix-up), not a drive.
        if i > 0 && t[i] - t[i - 1] > MAX_STEP_S {
            return Err(at(
                file,
                w,
                i,
                format!(
                    "time_s jumps by {:e} s after {} (at most {MAX_STEP_S} s between samples); is the unit ms?",
                    t[i] - t[i - 1],
                    t[i - 1]
                ),
            ));
        }
    }
    Ok(())
}

type Columns = (Vec<f64>, Vec<f64>, Vec<f64>, Where);

fn read_csv(path: &Path) -> Result<Columns, SourceError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| SourceError::File { file: file.clone(), message: format!("cannot read: {e}") })?;
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty() && !l.starts_with('#'));
    let (hline, header) = lines.next().ok_or_else(|| SourceError::File {
        file: file.clone(),
        message: "empty file; expected a header `time_s,speed_mps[,grade]`".into(),
    })?;
    let names: Vec<&str> = header.split(',').map(|s| s.trim()).collect();
    let idx = |name: &str| names.iter().position(|n| *n == name);
    let mut cols = Vec::new();
    for r in REQUIRED {
        cols.push(idx(r).ok_or_else(|| SourceError::AtLine {
            file: file.clone(),
            line: hline + 1,
            message: format!("missing column `{r}`; the header must name time_s and speed_mps (optional: grade), found `{header}`"),
        })?);
    }
    let gi = idx(OPTIONAL[0]);
    for n in &names {
        if !REQUIRED.contains(n) && !OPTIONAL.contains(n) {
            tracing::warn!("{file}: ignoring column `{n}`");
        }
    }
    let (mut t, mut v, mut g, mut at_line) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (ln, line) in lines {
        let fields: Vec<&str> = line.split(',').map(|s| s.trim()).collect();
        if fields.len() != names.len() {
            return Err(SourceError::AtLine {
                file: file.clone(),
                line: ln + 1,
                message: format!("expected {} fields like the header, found {}", names.len(), fields.len()),
            });
        }
        let num = |i: usize| -> Result<f64, SourceError> {
            fields[i].parse::<f64>().map_err(|_| SourceError::AtLine {
                file: file.clone(),
                line: ln + 1,
                message: format!("column `{}`: expected a number, found `{}`", names[i], fields[i]),
            })
        };
        t.push(num(cols[0])?);
        v.push(num(cols[1])?);
        g.push(match gi {
            Some(i) => num(i)?,
            None => 0.0,
        });
        at_line.push(ln + 1);
    }
    Ok((t, v, g, Where::Lines(at_line)))
}

fn read_parquet(path: &Path) -> Result<Columns, SourceError> {
    let file = path.display().to_string();
    let err = |message: String| SourceError::File { file: file.clone(), message };
    let f = File::open(path).map_err(|e| err(format!("cannot open: {e}")))?;
    let df = ParquetReader::new(f).finish().map_err(|e| err(format!("not a readable Parquet file: {e}")))?;
    let get = |name: &str, required: bool| -> Result<Option<Vec<f64>>, SourceError> {
        let Ok(c) = df.column(name) else {
            return if required {
                Err(err(format!("missing column `{name}`; expected time_s, speed_mps (optional: grade)")))
            } else {
                Ok(None)
            };
        };
        if !c.dtype().is_primitive_numeric() {
            return Err(err(format!("column `{name}`: expected a numeric column, found {}", c.dtype())));
        }
        let c = c.cast(&DataType::Float64).map_err(|e| err(e.to_string()))?;
        let ca = c.f64().map_err(|e| err(e.to_string()))?;
        let mut out = Vec::with_capacity(ca.len());
        for (i, x) in ca.iter().enumerate() {
            out.push(x.ok_or_else(|| err(format!("row {i}: column `{name}` is null")))?);
        }
        Ok(Some(out))
    };
    let t = get("time_s", true)?.unwrap_or_default();
    let v = get("speed_mps", true)?.unwrap_or_default();
    let g = get("grade", false)?.unwrap_or_else(|| vec![0.0; t.len()]);
    Ok((t, v, g, Where::Rows))
}
