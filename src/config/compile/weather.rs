//! Ambient temperature per route: the pipeline's `temperature_c:` (every
//! route), a source's (all its routes, over the pipeline's) and the pipeline's `weather:` table (per route, or per route and
//! time at its departure — a source's or O-D pair's `departure:` — winning
//! over the source's). The energy stage adds the cabin's heating or cooling at that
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

/// The pipeline's top-level `temperature_c:` on every route whose source
/// gave none (the `weather:` table, applied after, wins over both).
pub(super) fn apply_pipeline_temperature(cx: &mut Ctx<'_>, routes: &mut [RouteSpec]) {
    let at = NodePath::root().key("temperature_c");
    let Some(raw) = cx.doc.get(&at).cloned() else { return };
    match raw.as_f64() {
        Some(t) if RANGE_C.contains(&t) => {
            for r in routes.iter_mut().filter(|r| r.temperature_c.is_none()) {
                r.temperature_c = Some(t);
            }
        }
        _ => cx.err(&at, format!("expected an ambient temperature in −60…60 °C, found {}", show(&raw))),
    }
}

/// Take a source entry's `departure:` (`YYYY-MM-DDTHH:MM[:SS]`, local) out
/// of its mapping; errors point at the key.
pub(super) fn take_source_departure(cx: &mut Ctx<'_>, at: &NodePath, v: &mut Value) -> Option<i64> {
    let raw = v.as_mapping_mut()?.remove("departure")?;
    match raw.as_str().map(parse_time) {
        Some(Ok(t)) => Some(t),
        Some(Err(m)) => {
            cx.err(&at.key("departure"), m);
            None
        }
        None => {
            cx.err(&at.key("departure"), format!("expected a local date and time like `2026-01-15T08:30`, found {}", show(&raw)));
            None
        }
    }
}

/// `YYYY-MM-DDTHH:MM[:SS[.fff]]` (or a space for `T`), local time with no
/// zone, as seconds since 1970-01-01T00:00 of the same calendar.
pub fn parse_time(text: &str) -> Result<i64, String> {
    let bad = || format!("expected a local date and time like `2026-01-15T08:30`, found `{text}`");
    let t = text.trim();
    let (date, time) = t.split_once(['T', ' ']).ok_or_else(bad)?;
    let d: Vec<&str> = date.split('-').collect();
    let h: Vec<&str> = time.split(':').collect();
    if d.len() != 3 || !(2..=3).contains(&h.len()) || d[0].len() != 4 {
        return Err(bad());
    }
    let num = |x: &str| x.parse::<i64>().map_err(|_| bad());
    let (y, mo, da) = (num(d[0])?, num(d[1])?, num(d[2])?);
    let (hh, mi) = (num(h[0])?, num(h[1])?);
    let ss = match h.get(2) {
        Some(x) => x.split('.').next().map(num).transpose()?.unwrap_or(0),
        None => 0,
    };
    let leap = (y % 4 == 0 && y % 100 != 0) || y % 400 == 0;
    let days_in = [31, if leap { 29 } else { 28 }, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31];
    if !(1..=12).contains(&mo)
        || da < 1
        || da > days_in[(mo - 1) as usize]
        || !(0..24).contains(&hh)
        || !(0..60).contains(&mi)
        || !(0..60).contains(&ss)
    {
        return Err(bad());
    }
    Ok(days_from_civil(y, mo, da) * 86_400 + hh * 3600 + mi * 60 + ss)
}

/// Days since 1970-01-01 of a proleptic Gregorian date (H. Hinnant's algorithm).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * (m + if m > 2 { -3 } else { 9 }) + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// [`parse_time`]'s inverse, `YYYY-MM-DDTHH:MM:SS`.
pub fn fmt_time(t: i64) -> String {
    let (days, secs) = (t.div_euclid(86_400), t.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}", secs / 3600, secs % 3600 / 60, secs % 60)
}

/// One row of a weather table: its line (CSV) or row (Parquet), the route
/// (`*`: every route without rows of its own), the time if the table has a
/// `time` column, the temperature.
#[derive(Clone, Debug, PartialEq)]
pub struct Row {
    pub n: usize,
    pub route_id: String,
    pub time_s: Option<i64>,
    pub temperature_c: f64,
}

/// Each route's temperature from the rows (`routes`: id and departure),
/// and the problems as `(line or row, message)`. A table without times
/// gives each route one row; with times, a route's rows (or the `*` rows)
/// are a time series interpolated linearly at its departure, which must
/// lie within them.
pub fn resolve(rows: &[Row], routes: &[(&str, Option<i64>)]) -> (Vec<Option<f64>>, Vec<(Option<usize>, String)>) {
    let mut errs = Vec::new();
    let known: HashSet<&str> = routes.iter().map(|r| r.0).collect();
    // Each route's rows (and the `*` rows), first line of each time kept.
    let mut first: HashMap<(&str, Option<i64>), usize> = HashMap::new();
    let mut by_route: HashMap<&str, Vec<(Option<i64>, f64)>> = HashMap::new();
    for r in rows {
        if r.route_id != "*" && !known.contains(r.route_id.as_str()) {
            errs.push((Some(r.n), format!("route `{}` is not a route of this pipeline", r.route_id)));
            continue;
        }
        if let Some(&prev) = first.get(&(r.route_id.as_str(), r.time_s)) {
            let what = r.time_s.map_or(String::new(), |t| format!(" at {}", fmt_time(t)));
            errs.push((Some(r.n), format!("route `{}` is given twice{what} (first on {prev})", r.route_id)));
            continue;
        }
        first.insert((r.route_id.as_str(), r.time_s), r.n);
        by_route.entry(r.route_id.as_str()).or_default().push((r.time_s, r.temperature_c));
    }
    // Sorted by time once, for every route that reads them.
    for series in by_route.values_mut() {
        series.sort_by_key(|x| x.0);
    }
    let mut out = Vec::with_capacity(routes.len());
    for (id, departure) in routes {
        let Some(s) = by_route.get(id).or_else(|| by_route.get("*")) else {
            out.push(None);
            continue;
        };
        if s[0].0.is_none() {
            out.push(Some(s[0].1));
            continue;
        }
        let Some(dep) = departure else {
            errs.push((
                None,
                format!("route `{id}` has no departure time, and the table is keyed by time: give its source (or O-D pair) a `departure:`"),
            ));
            out.push(None);
            continue;
        };
        // A table with a `time` column has a time on every row.
        let (from, to) = (s[0].0.unwrap_or(i64::MIN), s[s.len() - 1].0.unwrap_or(i64::MAX));
        if *dep < from || *dep > to {
            errs.push((
                None,
                format!(
                    "route `{id}` departs at {}, outside the table's times for it ({} – {})",
                    fmt_time(*dep),
                    fmt_time(from),
                    fmt_time(to)
                ),
            ));
            out.push(None);
            continue;
        }
        let k = s.partition_point(|x| x.0 <= Some(*dep));
        let t = match (s[k - 1], s.get(k)) {
            ((Some(t0), c0), Some(&(Some(t1), c1))) => c0 + (c1 - c0) * (dep - t0) as f64 / (t1 - t0) as f64,
            ((_, c0), _) => c0,
        };
        out.push(Some(t));
    }
    (out, errs)
}

/// Apply the pipeline's `weather:` table (a CSV with a header naming
/// `route_id` and `temperature_c`, and optionally `time`; or a Parquet file
/// with those columns) to the routes ([`resolve`]). Every problem names the
/// file and line (CSV; the row for Parquet): a route the pipeline does not
/// have, a route given twice, a value that is not a temperature or a time,
/// a route without a departure or departing outside its rows' times.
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
            let ids: Vec<(&str, Option<i64>)> = routes.iter().map(|r| (r.id.as_str(), r.departure_s)).collect();
            let (set, errs) = resolve(&rows, &ids);
            for (n, m) in errs {
                match n {
                    Some(n) => cx.err(&at, format!("{}:{line}{n}: {m}", file.display())),
                    None => cx.err(&at, format!("{}: {m}", file.display())),
                }
            }
            for (r, t) in routes.iter_mut().zip(set) {
                if t.is_some() {
                    r.temperature_c = t;
                }
            }
        }
    }
}

/// The rows of a Parquet table (`route_id` str, `temperature_c` numeric,
/// optionally `time`: str as [`parse_time`] reads, or a datetime), by row
/// number from 1; the first problem as `(row, message)` (row 0: the file).
fn read_parquet_table(file: &Path) -> Result<Vec<Row>, (usize, String)> {
    use polars::prelude::DataType;
    let df = crate::output::read_parquet(file).map_err(|e| (0, e.to_string()))?;
    let ids = df.column("route_id").and_then(|c| c.str().cloned()).map_err(|_| (0, "expected a string column `route_id`".to_string()))?;
    let temps = df
        .column("temperature_c")
        .and_then(|c| c.cast(&DataType::Float64))
        .map_err(|_| (0, "expected a numeric column `temperature_c`".to_string()))?;
    let temps = temps.f64().map_err(|e| (0, e.to_string()))?.clone();
    let times = match df.column("time") {
        Err(_) => None,
        Ok(c) => {
            let s = c.cast(&DataType::String).map_err(|_| (0, "expected a column `time` of strings or datetimes".to_string()))?;
            Some(s.str().map_err(|e| (0, e.to_string()))?.clone())
        }
    };
    let mut rows = Vec::with_capacity(df.height());
    for i in 0..df.height() {
        let id = ids.get(i).ok_or((i + 1, "route_id is null".to_string()))?;
        let t = temps.get(i).ok_or((i + 1, "temperature_c is null".to_string()))?;
        if !RANGE_C.contains(&t) {
            return Err((i + 1, format!("temperature_c: expected −60…60 °C, found {t}")));
        }
        let time_s = match &times {
            None => None,
            Some(c) => Some(parse_time(c.get(i).ok_or((i + 1, "time is null".to_string()))?).map_err(|m| (i + 1, format!("time: {m}")))?),
        };
        rows.push(Row { n: i + 1, route_id: id.to_string(), time_s, temperature_c: t });
    }
    Ok(rows)
}

/// The rows of a CSV table; the first problem as `(line, message)`.
fn parse(text: &str) -> Result<Vec<Row>, (usize, String)> {
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty());
    let (hl, header) = lines.next().ok_or((1, "the file is empty; expected a header `route_id,temperature_c`".to_string()))?;
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let col = |n: &str| names.iter().position(|h| *h == n).ok_or((hl, format!("the header has no `{n}` column (found: {header})")));
    let (ri, ti) = (col("route_id")?, col("temperature_c")?);
    let time = names.iter().position(|h| *h == "time");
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
        let time_s = time.map(|k| parse_time(f[k]).map_err(|m| (line, format!("time: {m}")))).transpose()?;
        rows.push(Row { n: line, route_id: f[ri].to_string(), time_s, temperature_c: t });
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(n: usize, id: &str, time: Option<&str>, t: f64) -> Row {
        Row { n, route_id: id.into(), time_s: time.map(|x| parse_time(x).unwrap()), temperature_c: t }
    }

    #[test]
    fn the_table_names_the_line_of_a_bad_row() {
        let ok = parse("route_id,temperature_c\na,-10\n\nb, 25.5\n").unwrap();
        assert_eq!(ok, vec![row(2, "a", None, -10.0), row(4, "b", None, 25.5)]);
        assert_eq!(parse("route_id,temperature_c\na,cold\n").unwrap_err().0, 2);
        assert!(parse("route_id,temperature_c\na,300\n").unwrap_err().1.contains("−60…60"));
        assert!(parse("route,temp\n").unwrap_err().1.contains("route_id"));
        assert_eq!(parse("temperature_c,route_id\n1\n").unwrap_err().0, 2);
        let e = parse("route_id,time,temperature_c\na,2026-01-15T08:00,-3\na,noon,-1\n").unwrap_err();
        assert_eq!(e.0, 3);
        assert!(e.1.contains("time: expected a local date and time"), "{}", e.1);
    }

    #[test]
    fn times_parse_and_print_back() {
        assert_eq!(parse_time("1970-01-01T00:00").unwrap(), 0);
        assert_eq!(parse_time("2000-03-01 12:30:15.250").unwrap(), 951_913_815);
        assert_eq!(fmt_time(parse_time("2024-02-29T23:59:59").unwrap()), "2024-02-29T23:59:59");
        for bad in ["2023-02-29T10:00", "2026-13-01T00:00", "2026-01-01", "2026-01-01T24:00", "26-01-01T10:00"] {
            assert!(parse_time(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_timed_table_is_interpolated_at_each_departure() {
        let rows = [
            row(2, "*", Some("2026-01-15T06:00"), -12.0),
            row(3, "*", Some("2026-01-15T12:00"), -6.0),
            row(4, "b", Some("2026-01-15T08:00"), 1.0),
            row(5, "b", Some("2026-01-15T09:00"), 3.0),
        ];
        let t = |s: &str| Some(parse_time(s).unwrap());
        let routes = [("a", t("2026-01-15T08:00")), ("b", t("2026-01-15T08:30")), ("c", t("2026-01-15T12:00"))];
        let (set, errs) = resolve(&rows, &routes);
        assert!(errs.is_empty(), "{errs:?}");
        // a and c from the `*` series (a: a third of the way), b from its own rows.
        assert_eq!(set, vec![Some(-10.0), Some(2.0), Some(-6.0)]);
        // No departure, or one outside the rows: errors naming the route.
        let (set, errs) = resolve(&rows, &[("a", None), ("b", t("2026-01-15T10:00"))]);
        assert_eq!(set, vec![None, None]);
        assert!(errs[0].1.contains("route `a` has no departure time"), "{errs:?}");
        assert!(errs[1].1.contains("route `b` departs at 2026-01-15T10:00:00, outside the table's times for it"), "{errs:?}");
        // The same route and time twice, or an unknown route: by line.
        let (_, errs) = resolve(&[rows[2].clone(), row(6, "b", Some("2026-01-15T08:00"), 2.0), row(7, "x", None, 0.0)], &routes);
        // (and b's one row left, at 08:00, does not cover its 08:30 departure)
        assert_eq!(errs.iter().map(|e| e.0).collect::<Vec<_>>(), vec![Some(6), Some(7), None]);
        // Without times: one row per route, `*` for the others.
        let (set, _) = resolve(&[row(2, "*", None, 5.0), row(3, "a", None, -1.0)], &[("a", None), ("b", None)]);
        assert_eq!(set, vec![Some(-1.0), Some(5.0)]);
    }
}
