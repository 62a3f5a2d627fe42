//! The `sources:` section: GeoJSON routes, drive cycles, O-D pairs and generated O-D sets, each into its routes.

use super::*;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGeoJson {
    id: String,
    #[serde(rename = "type")]
    _type: String,
    path: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawOdPair {
    id: String,
    from: [f64; 2],
    to: [f64; 2],
    /// This trip's departure (`YYYY-MM-DDTHH:MM[:SS]`, local), over the source's.
    #[serde(default)]
    departure: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawOdPairs {
    id: String,
    #[serde(rename = "type")]
    _type: String,
    pairs: Vec<RawOdPair>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawOdGenerate {
    id: String,
    #[serde(rename = "type")]
    _type: String,
    n: usize,
    /// [min_lat, min_lon, max_lat, max_lon]
    bbox: [f64; 4],
    min_km: f64,
    max_km: f64,
    #[serde(default)]
    seed: u64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDriveCycle {
    id: String,
    #[serde(rename = "type")]
    _type: String,
    /// A file, or a glob of files (`data/cycles/*.csv`).
    path: String,
    /// Route id for a single file (default: the file stem).
    name: Option<String>,
}

pub(super) fn compile_sources(cx: &mut Ctx<'_>, inputs: &mut Vec<InputFile>) -> Vec<RouteSpec> {
    let mut routes: Vec<RouteSpec> = Vec::new();
    let mut source_ids = HashSet::new();
    let mut route_at: HashMap<String, NodePath> = HashMap::new();
    let mut temperatures: Vec<(usize, Option<f64>, Option<i64>)> = Vec::new();
    for (at, mut v) in cx.seq("sources", true) {
        let t = super::weather::take_source_temperature(cx, &at, &mut v);
        let dep = super::weather::take_source_departure(cx, &at, &mut v);
        temperatures.push((routes.len(), t, dep));
        let Some(ty) = entry_type(cx, &at, &v, SOURCE_TYPES, "source") else { continue };
        // `departure`: the route's own (an O-D pair's), over its source's.
        let mut add = |cx: &mut Ctx<'_>, id: String, source: &str, kind: RouteKind, path: &NodePath, departure: Option<i64>| {
            if let Some(prev) = route_at.get(&id) {
                let prev = cx.doc.locate(prev);
                cx.err(path, format!("route id `{id}` is already given by the source at {prev}"));
                return;
            }
            if !valid_id(&id) {
                cx.err(path, format!("route id `{id}` must be 1–64 characters of A–Z, a–z, 0–9, `_-.`"));
                return;
            }
            route_at.insert(id.clone(), path.clone());
            routes.push(RouteSpec { id, source_id: source.to_string(), kind, temperature_c: None, departure_s: departure });
        };
        match ty.as_str() {
            "geojson" => {
                let Some(raw) = cx.ok(cx.doc.deserialize::<RawGeoJson>(&v, &at)) else { continue };
                cx.check_id(&at.key("id"), &raw.id, &mut source_ids, "source");
                let files = match expand(&cx.resolve(Path::new(&raw.path))) {
                    Ok(f) => f,
                    Err(m) => {
                        cx.err(&at.key("path"), m);
                        continue;
                    }
                };
                for f in files {
                    inputs.push(InputFile { role: format!("source:{}", raw.id), path: f.clone() });
                    let stem = f.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_string();
                    // A readable file with several lines gives one route each; an
                    // unreadable one stays one route that fails when it runs.
                    match crate::sources::geojson::read_lines(&f) {
                        Ok(rs) if rs.len() > 1 => {
                            for (i, r) in rs.iter().enumerate() {
                                let named = match r {
                                    Ok(r) => r.id.clone(),
                                    Err(b) => b.id.clone(),
                                };
                                let id = named.filter(|x| valid_id(x)).unwrap_or_else(|| format!("{stem}-{i}"));
                                add(cx, id, &raw.id, RouteKind::GeoJson { path: f.clone(), index: Some(i) }, &at.key("path"), None);
                            }
                        }
                        _ => add(cx, stem, &raw.id, RouteKind::GeoJson { path: f.clone(), index: None }, &at.key("path"), None),
                    }
                }
                continue;
            }
            "od_pairs" => {
                let Some(raw) = cx.ok(cx.doc.deserialize::<RawOdPairs>(&v, &at)) else { continue };
                cx.check_id(&at.key("id"), &raw.id, &mut source_ids, "source");
                for (i, pr) in raw.pairs.iter().enumerate() {
                    let pat = at.key("pairs").index(i);
                    let mut ok = true;
                    for (k, pt) in [("from", pr.from), ("to", pr.to)] {
                        if let Err(m) = crate::features::geometry::check_point((pt[0], pt[1])) {
                            cx.err(&pat.key(k), format!("{m}; expected [lat, lon]"));
                            ok = false;
                        }
                    }
                    let dep = pr.departure.as_ref().and_then(|d| match super::weather::parse_time(d) {
                        Ok(t) => Some(t),
                        Err(m) => {
                            cx.err(&pat.key("departure"), m);
                            None
                        }
                    });
                    if ok {
                        add(
                            cx,
                            pr.id.clone(),
                            &raw.id,
                            RouteKind::Od { from: (pr.from[0], pr.from[1]), to: (pr.to[0], pr.to[1]) },
                            &pat.key("id"),
                            dep,
                        );
                    }
                }
                continue;
            }
            "od_generate" => {
                let Some(raw) = cx.ok(cx.doc.deserialize::<RawOdGenerate>(&v, &at)) else { continue };
                cx.check_id(&at.key("id"), &raw.id, &mut source_ids, "source");
                let b = raw.bbox;
                if crate::features::geometry::check_point((b[0], b[1])).is_err()
                    || crate::features::geometry::check_point((b[2], b[3])).is_err()
                    || b[0] >= b[2]
                    || b[1] >= b[3]
                {
                    cx.err(&at.key("bbox"), format!("expected [min_lat, min_lon, max_lat, max_lon] with min < max, found {b:?}"));
                    continue;
                }
                if !(raw.min_km >= 0.0 && raw.min_km <= raw.max_km && raw.max_km.is_finite()) {
                    cx.err(&at.key("min_km"), format!("need 0 ≤ min_km ≤ max_km, found {} and {}", raw.min_km, raw.max_km));
                    continue;
                }
                if raw.n == 0 || raw.n > 1_000_000 {
                    cx.err(&at.key("n"), format!("expected 1 to 1000000 pairs, found {}", raw.n));
                    continue;
                }
                match crate::sources::od::generate(raw.n, b, raw.min_km, raw.max_km, raw.seed) {
                    Ok(pairs) => {
                        let w = raw.n.to_string().len().max(4);
                        for (i, (o, d)) in pairs.into_iter().enumerate() {
                            add(cx, format!("{}-{:0w$}", raw.id, i + 1), &raw.id, RouteKind::Od { from: o, to: d }, &at.key("n"), None);
                        }
                    }
                    Err(m) => cx.err(&at.key("n"), m),
                }
                continue;
            }
            _ => {}
        }
        let Some(raw) = cx.ok(cx.doc.deserialize::<RawDriveCycle>(&v, &at)) else { continue };
        cx.check_id(&at.key("id"), &raw.id, &mut source_ids, "source");
        let pattern = cx.resolve(Path::new(&raw.path));
        let files = match expand(&pattern) {
            Ok(f) => f,
            Err(m) => {
                cx.err(&at.key("path"), m);
                continue;
            }
        };
        if raw.name.is_some() && files.len() != 1 {
            cx.err(&at.key("name"), format!("`name` needs `path` to match one file; it matches {}", files.len()));
            continue;
        }
        for f in files {
            let id = raw.name.clone().unwrap_or_else(|| f.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_string());
            if !valid_id(&id) {
                cx.err(&at.key("path"), format!("route id `{id}` (from {}) must be 1–64 characters of A–Z, a–z, 0–9, `_-.`", f.display()));
                continue;
            }
            if let Some(prev) = route_at.get(&id) {
                let prev = cx.doc.locate(prev);
                cx.err(&at.key("path"), format!("route id `{id}` is already given by the source at {prev}"));
                continue;
            }
            route_at.insert(id.clone(), at.key("path"));
            inputs.push(InputFile { role: format!("source:{}", raw.id), path: f.clone() });
            routes.push(RouteSpec {
                id,
                source_id: raw.id.clone(),
                kind: RouteKind::DriveCycle { path: f },
                temperature_c: None,
                departure_s: None,
            });
        }
    }
    // Each source's temperature and departure on the routes it gave (a pair's own departure wins).
    let ends: Vec<usize> = temperatures.iter().skip(1).map(|t| t.0).chain([routes.len()]).collect();
    for ((start, t, dep), end) in temperatures.into_iter().zip(ends) {
        for r in &mut routes[start..end] {
            r.temperature_c = t;
            r.departure_s = r.departure_s.or(dep);
        }
    }
    routes
}

/// A path, or a glob when it has `*`, `?` or `[`. Zero matches is an error.
fn expand(pattern: &Path) -> Result<Vec<PathBuf>, String> {
    let s = pattern.to_string_lossy();
    if !s.contains(['*', '?', '[']) {
        return if pattern.is_file() { Ok(vec![pattern.to_path_buf()]) } else { Err(format!("file not found: {}", pattern.display())) };
    }
    let mut files: Vec<PathBuf> =
        glob::glob(&s).map_err(|e| format!("bad glob `{s}`: {e}"))?.filter_map(Result::ok).filter(|p| p.is_file()).collect();
    files.sort();
    if files.is_empty() {
        return Err(format!("glob `{s}` matches no file"));
    }
    Ok(files)
}
