//! GeoJSON routes: a LineString, a MultiLineString, a Feature of one, or a
//! FeatureCollection of them — the shape openstreetmap.org's "Download route
//! as GeoJSON" writes. Coordinates are `[lon, lat(, elevation)]`.
//!
//! Writes frame `route`: `lat, lon` (degrees), one row per vertex.

use std::path::Path;

use serde_json::Value;

use super::SourceError;
use crate::features::geometry::check_point;

/// One LineString-like geometry with an optional id from its properties.
#[derive(Clone, Debug, PartialEq)]
pub struct GeoRoute {
    pub id: Option<String>,
    pub points: Vec<(f64, f64)>,
}

fn err(file: &Path, message: String) -> SourceError {
    SourceError::File { file: file.display().to_string(), message }
}

/// One line of a file: the route, or why that feature cannot be one. A bad
/// feature of a collection fails alone, so one broken line in a file of
/// many never loses the others.
pub type Line = Result<GeoRoute, BadLine>;

/// A feature that is not a usable route, with its id when it has one.
#[derive(Debug)]
pub struct BadLine {
    pub id: Option<String>,
    pub error: SourceError,
}

/// Parse a file into its routes (each feature with a line geometry); the
/// first bad line is the error.
pub fn read(file: &Path) -> Result<Vec<GeoRoute>, SourceError> {
    read_lines(file)?.into_iter().map(|l| l.map_err(|b| b.error)).collect()
}

pub fn parse(file: &Path, text: &str) -> Result<Vec<GeoRoute>, SourceError> {
    parse_lines(file, text)?.into_iter().map(|l| l.map_err(|b| b.error)).collect()
}

/// Parse a file into its lines. The outer error is the whole file's (not
/// JSON, no line geometry at all); inner errors are per feature.
pub fn read_lines(file: &Path) -> Result<Vec<Line>, SourceError> {
    let text = std::fs::read_to_string(file).map_err(|e| err(file, format!("cannot read: {e}")))?;
    parse_lines(file, &text)
}

pub fn parse_lines(file: &Path, text: &str) -> Result<Vec<Line>, SourceError> {
    // A byte-order mark is what some Windows editors put first; not an error.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    if text.trim().is_empty() {
        return Err(err(file, "the file is empty; expected GeoJSON (a LineString, Feature or FeatureCollection)".into()));
    }
    let v: Value = serde_json::from_str(text).map_err(|e| {
        // serde_json appends "at line L column C"; we lead with the position instead.
        let msg = e.to_string();
        let msg = msg.split(" at line ").next().unwrap_or(&msg).to_string();
        SourceError::AtLine {
            file: file.display().to_string(),
            line: e.line(),
            message: format!("column {}: invalid JSON: {msg}", e.column()),
        }
    })?;
    let mut out = Vec::new();
    collect(file, &v, "$", None, &mut out)?;
    if out.is_empty() {
        return Err(err(file, "no LineString or MultiLineString geometry found".into()));
    }
    Ok(out)
}

fn collect(file: &Path, v: &Value, at: &str, id: Option<String>, out: &mut Vec<Line>) -> Result<(), SourceError> {
    let ty = v.get("type").and_then(Value::as_str).ok_or_else(|| {
        err(file, format!("{at}.type: expected a GeoJSON type (FeatureCollection, Feature, LineString, MultiLineString)"))
    })?;
    match ty {
        "FeatureCollection" => {
            let fs = v.get("features").and_then(Value::as_array).ok_or_else(|| err(file, format!("{at}.features: expected an array")))?;
            for (i, f) in fs.iter().enumerate() {
                let mut lines = Vec::new();
                match collect(file, f, &format!("{at}.features[{i}]"), None, &mut lines) {
                    Ok(()) => out.extend(lines),
                    Err(error) => out.push(Err(BadLine { id: feature_id(f), error })),
                }
            }
        }
        "Feature" => {
            let id = feature_id(v);
            match v.get("geometry") {
                Some(g) if !g.is_null() => collect(file, g, &format!("{at}.geometry"), id, out)?,
                _ => return Err(err(file, format!("{at}.geometry: missing"))),
            }
        }
        "LineString" => {
            let pts = line(file, v.get("coordinates"), &format!("{at}.coordinates"))?;
            out.push(Ok(GeoRoute { id, points: routable(file, &format!("{at}.coordinates"), pts)? }));
        }
        "MultiLineString" => {
            let parts = v
                .get("coordinates")
                .and_then(Value::as_array)
                .ok_or_else(|| err(file, format!("{at}.coordinates: expected an array of lines")))?;
            let mut pts: Vec<(f64, f64)> = Vec::new();
            for (i, p) in parts.iter().enumerate() {
                let l = line(file, Some(p), &format!("{at}.coordinates[{i}]"))?;
                let skip = usize::from(pts.last().is_some() && pts.last() == l.first());
                pts.extend(l.into_iter().skip(skip));
            }
            out.push(Ok(GeoRoute { id, points: routable(file, &format!("{at}.coordinates"), pts)? }));
        }
        "Point" | "MultiPoint" | "Polygon" | "MultiPolygon" => {} // markers beside the route are fine
        other => {
            return Err(err(
                file,
                format!("{at}.type: unsupported GeoJSON type `{other}`; expected FeatureCollection, Feature, LineString or MultiLineString (case matters)"),
            ))
        }
    }
    Ok(())
}

/// `properties.id` or `properties.name` of a feature.
fn feature_id(v: &Value) -> Option<String> {
    v.get("properties")
        .and_then(|p| p.get("id").or_else(|| p.get("name")))
        .and_then(|x| x.as_str().map(str::to_string).or_else(|| x.as_i64().map(|n| n.to_string())))
}

/// A line the engine can drive: at least two points, and not all in one place.
fn routable(file: &Path, at: &str, pts: Vec<(f64, f64)>) -> Result<Vec<(f64, f64)>, SourceError> {
    if pts.len() < 2 {
        return Err(err(file, format!("{at}: a route needs at least 2 positions, found {}", pts.len())));
    }
    let len: f64 = pts.windows(2).map(|w| crate::features::geometry::haversine_m(w[0], w[1])).sum();
    if len < 1.0 {
        return Err(err(file, format!("{at}: the line is {len:.2} m long (zero-length route); expected distinct positions")));
    }
    Ok(pts)
}

fn line(file: &Path, v: Option<&Value>, at: &str) -> Result<Vec<(f64, f64)>, SourceError> {
    let arr = v.and_then(Value::as_array).ok_or_else(|| err(file, format!("{at}: expected an array of [lon, lat] positions")))?;
    let mut pts = Vec::with_capacity(arr.len());
    for (i, c) in arr.iter().enumerate() {
        let pos = c.as_array().filter(|a| a.len() >= 2);
        let (lon, lat) = match pos.map(|a| (a[0].as_f64(), a[1].as_f64())) {
            Some((Some(lon), Some(lat))) => (lon, lat),
            _ => return Err(err(file, format!("{at}[{i}]: expected [lon, lat], found {c}"))),
        };
        check_point((lat, lon)).map_err(|m| err(file, format!("{at}[{i}]: {m}")))?;
        pts.push((lat, lon));
    }
    Ok(pts)
}

/// Write routes as a FeatureCollection of LineString features.
pub fn write(path: &Path, routes: &[GeoRoute]) -> std::io::Result<()> {
    let features: Vec<Value> = routes
        .iter()
        .map(|r| {
            let coords: Vec<Value> = r.points.iter().map(|&(lat, lon)| serde_json::json!([lon, lat])).collect();
            serde_json::json!({
                "type": "Feature",
                "properties": {"name": r.id},
                "geometry": {"type": "LineString", "coordinates": coords},
            })
        })
        .collect();
    let fc = serde_json::json!({"type": "FeatureCollection", "features": features});
    std::fs::write(path, serde_json::to_string_pretty(&fc).unwrap_or_default())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_feature_collections_and_names_bad_positions() {
        let text = r#"{"type":"FeatureCollection","features":[
            {"type":"Feature","properties":{"name":"a"},"geometry":{"type":"LineString","coordinates":[[24.94,60.17],[24.95,60.171]]}},
            {"type":"Feature","properties":{},"geometry":{"type":"MultiLineString","coordinates":[[[24.94,60.17],[24.941,60.17]],[[24.941,60.17],[24.942,60.17]]]}}]}"#;
        let r = parse(Path::new("x.geojson"), text).unwrap();
        assert_eq!(r.len(), 2);
        assert_eq!(r[0].id.as_deref(), Some("a"));
        assert_eq!(r[1].points.len(), 3);
        let bad = r#"{"type":"LineString","coordinates":[[24.94,60.17],[24.95,"x"]]}"#;
        let e = parse(Path::new("x.geojson"), bad).unwrap_err().to_string();
        assert!(e.contains("$.coordinates[1]: expected [lon, lat]"), "{e}");
        let far = r#"{"type":"LineString","coordinates":[[24.94,60.17],[24.95,95.0]]}"#;
        assert!(parse(Path::new("x.geojson"), far).unwrap_err().to_string().contains("invalid coordinate"));
        let e = parse(Path::new("x.geojson"), "{\n  \"type\": ").unwrap_err().to_string();
        assert!(e.starts_with("x.geojson:2:"), "{e}");
    }
}
