//! Ambient temperature per route: a source's `temperature_c:` (all its
//! routes) and the pipeline's `weather:` table (per route, winning over the
//! source's). The energy stage adds the cabin's heating or cooling at that
//! temperature (`Vehicle::at_ambient`).

use super::*;

/// Accepted ambient temperatures, °C (beyond them a value is a unit slip).
const RANGE_C: std::ops::RangeInclusive<f64> = -60.0..=60.0;

/// Take a source entry's `temperature_c:` out of its mapping (so the
/// source's own keys deserialize as before); errors point at the key.
pub(super) fn take_source_temperature(cx: &mut Ctx<'_>, at: &NodePath, v: &mut Value) -> Option<f64> {
    let raw = v.as_mapping_mut()?.remove("temperature_c")?;
    match raw.as_f64() {
        Some(t) if RANGE_C.contains(&t) => Some(t),
        _ => {
            cx.err(&at.key("temperature_c"), format!("expected an ambient temperature in −60…60 °C, found {}", show(&raw)));
            None
        }
    }
}

fn show(v: &Value) -> String {
    serde_norway::to_string(v).map(|s| s.trim().to_string()).unwrap_or_else(|_| format!("{v:?}"))
}

/// Apply the pipeline's `weather:` table (a CSV with a header naming
/// `route_id` and `temperature_c`, or a Parquet file with those columns;
/// one row per route) to the routes. Every problem names the file and line
/// (CSV; the row for Parquet): a route the pipeline does not have, a route
/// given twice, a value that is not a temperature. Routes carry no
/// departure time, so the table is keyed by route alone.
pub(super) fn apply_weather(cx: &mut Ctx<'_>, inputs: &mut Vec<InputFile>, routes: &mut [RouteSpec]) {
    let at = NodePath::root().key("weather");
    let Some(v) = cx.doc.get(&at).cloned() else { return };
    let Some(p) = v.as_str() else {
        cx.err(&at, "expected the path of a CSV file with columns route_id, temperature_c");
        return;
    };
    let file = cx.resolve(Path::new(p));
    let parquet = file.extension().is_some_and(|e| e == "parquet");
    let rows = if parquet {
        read_parquet_table(&file)
    } else {
        match std::fs::read_to_string(&file) {
            Ok(text) => parse(&text),
            Err(e) => {
                cx.err(&at, format!("cannot read {}: {e}", file.display()));
                return;
            }
        }
    };
    inputs.push(InputFile { role: "weather".into(), path: file.clone() });
    let line = if parquet { "row " } else { "" };
    match rows {
        Err((n, m)) => cx.err(&at, format!("{}:{line}{n}: {m}", file.display())),
        Ok(rows) => {
            let index: HashMap<&str, usize> = routes.iter().enumerate().map(|(i, r)| (r.id.as_str(), i)).collect();
            let mut set: Vec<Option<f64>> = vec![None; routes.len()];
            let mut errs = Vec::new();
            for (n, id, t) in rows {
                match index.get(id.as_str()) {
                    None => errs.push(format!("{}:{line}{n}: route `{id}` is not a route of this pipeline", file.display())),
                    Some(&i) if set[i].is_some() => errs.push(format!("{}:{line}{n}: route `{id}` is given twice", file.display())),
                    Some(&i) => set[i] = Some(t),
                }
            }
            for m in errs {
                cx.err(&at, m);
            }
            for (r, t) in routes.iter_mut().zip(set) {
                if t.is_some() {
                    r.temperature_c = t;
                }
            }
        }
    }
}

/// The rows of a Parquet table (`route_id` str, `temperature_c` f64), by
/// row number from 1; the first problem as `(row, message)` (row 0: the file).
fn read_parquet_table(file: &Path) -> Result<Vec<(usize, String, f64)>, (usize, String)> {
    let df = crate::output::read_parquet(file).map_err(|e| (0, e.to_string()))?;
    let ids = df.column("route_id").and_then(|c| c.str().cloned()).map_err(|_| (0, "expected a string column `route_id`".to_string()))?;
    let temps = df
        .column("temperature_c")
        .and_then(|c| c.cast(&polars::prelude::DataType::Float64))
        .map_err(|_| (0, "expected a numeric column `temperature_c`".to_string()))?;
    let temps = temps.f64().map_err(|e| (0, e.to_string()))?.clone();
    let mut rows = Vec::with_capacity(df.height());
    for i in 0..df.height() {
        let id = ids.get(i).ok_or((i + 1, "route_id is null".to_string()))?;
        let t = temps.get(i).ok_or((i + 1, "temperature_c is null".to_string()))?;
        if !RANGE_C.contains(&t) {
            return Err((i + 1, format!("temperature_c: expected −60…60 °C, found {t}")));
        }
        rows.push((i + 1, id.to_string(), t));
    }
    Ok(rows)
}

/// `(line, route_id, temperature_c)` rows of the table; the first problem
/// as `(line, message)`.
fn parse(text: &str) -> Result<Vec<(usize, String, f64)>, (usize, String)> {
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty());
    let (hl, header) = lines.next().ok_or((1, "the file is empty; expected a header `route_id,temperature_c`".to_string()))?;
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let col = |n: &str| names.iter().position(|h| *h == n).ok_or((hl, format!("the header has no `{n}` column (found: {header})")));
    let (ri, ti) = (col("route_id")?, col("temperature_c")?);
    let mut rows = Vec::new();
    for (line, l) in lines {
        let f: Vec<&str> = l.split(',').map(str::trim).collect();
        if f.len() != names.len() {
            return Err((line, format!("expected {} fields like the header, found {}", names.len(), f.len())));
        }
        let t: f64 = f[ti].parse().map_err(|_| (line, format!("temperature_c: expected a number, found `{}`", f[ti])))?;
        if !RANGE_C.contains(&t) {
            return Err((line, format!("temperature_c: expected −60…60 °C, found {t}")));
        }
        rows.push((line, f[ri].to_string(), t));
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::parse;

    #[test]
    fn the_table_names_the_line_of_a_bad_row() {
        let ok = parse("route_id,temperature_c\na,-10\n\nb, 25.5\n").unwrap();
        assert_eq!(ok, vec![(2, "a".to_string(), -10.0), (4, "b".to_string(), 25.5)]);
        assert_eq!(parse("route_id,temperature_c\na,cold\n").unwrap_err().0, 2);
        assert!(parse("route_id,temperature_c\na,300\n").unwrap_err().1.contains("−60…60"));
        assert!(parse("route,temp\n").unwrap_err().1.contains("route_id"));
        assert_eq!(parse("temperature_c,route_id\n1\n").unwrap_err().0, 2);
    }
}
