//! The route processor against a real Valhalla (the pyvalhalla binaries that
//! `just setup` fetches), started by the engine on a free 127.0.0.1 port.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use bev_batch::config::load_pipeline;
use bev_batch::features::geometry::haversine_m;
use bev_batch::output::read_parquet;
use bev_batch::pipeline::{run, RunOptions, RunReport};
use bev_batch::valhalla::{build, terrain};
use polars::prelude::*;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Tiles: the ones `just tiles` built, else built here once (1–2 s).
fn tiles() -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let shipped = root().join("data/valhalla/helsinki");
        if build::read_dataset(&shipped).is_ok() {
            return shipped;
        }
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("helsinki-tiles");
        let dem = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("dem-synthetic");
        terrain::write_tile(&terrain::HELSINKI_HILL, &dem).unwrap();
        let pbf = bev_batch::valhalla::tools_home().join("osm/Helsinki.osm.pbf");
        assert!(pbf.is_file(), "{} missing: run `just setup`", pbf.display());
        build::build_tiles(&pbf, Some(&dem), &dir).expect("valhalla_build_tiles");
        dir
    })
    .clone()
}

/// A pipeline in `dir` over the given GeoJSON files (copied in) with only the features stage.
fn features_pipeline(dir: &Path, routes: &[(&str, &str)], extra_stages: &str) -> PathBuf {
    features_pipeline_on(dir, &tiles(), "", routes, extra_stages)
}

/// [`features_pipeline`] on the tiles in `tiles`, with `features_params`
/// (e.g. `, elevation: flat`) on the features stage.
fn features_pipeline_on(dir: &Path, tiles: &Path, features_params: &str, routes: &[(&str, &str)], extra_stages: &str) -> PathBuf {
    features_pipeline_with(dir, tiles, "", features_params, routes, extra_stages)
}

/// [`features_pipeline_on`] with `valhalla_extra` (YAML lines) in the
/// `valhalla:` section.
fn features_pipeline_with(
    dir: &Path,
    tiles: &Path,
    valhalla_extra: &str,
    features_params: &str,
    routes: &[(&str, &str)],
    extra_stages: &str,
) -> PathBuf {
    for (name, text) in routes {
        std::fs::write(dir.join(format!("{name}.geojson")), text).unwrap();
    }
    let yaml = format!(
        r#"
sources:
  - {{id: r, type: geojson, path: "*.geojson"}}
vehicles:
  - {{id: leaf, preset: nissan_leaf_2016}}
valhalla:
  tiles: {}
  timeout_s: 20
  retries: 1
{valhalla_extra}
cache: cache
output: {{dir: out}}
stages:
  - {{id: features, type: features{features_params}}}
{extra_stages}
"#,
        tiles.display()
    );
    std::fs::write(dir.join("p.yaml"), yaml).unwrap();
    dir.join("p.yaml")
}

fn route_text(name: &str) -> String {
    std::fs::read_to_string(root().join("data/routes").join(format!("{name}.geojson"))).unwrap()
}

fn run_in(p: &Path, refresh: bool) -> RunReport {
    let pl = load_pipeline(p).unwrap_or_else(|e| panic!("{e}"));
    // `fresh`: every run computes its items, so the cache is what is tested.
    run(&pl, &RunOptions { refresh, fresh: true, ..Default::default() }).unwrap()
}

/// The one features entry of a cache dir.
fn grid_of(cache: &Path) -> DataFrame {
    let mut found = Vec::new();
    for e in std::fs::read_dir(cache).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "json") {
            let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            if m["kind"] == "features" {
                found.push(p.with_extension("parquet"));
            }
        }
    }
    assert_eq!(found.len(), 1, "{found:?}");
    read_parquet(&found[0]).unwrap()
}

fn f64s(df: &DataFrame, c: &str) -> Vec<f64> {
    df.column(c).unwrap().f64().unwrap().into_no_null_iter().collect()
}
fn bools(df: &DataFrame, c: &str) -> Vec<bool> {
    df.column(c).unwrap().bool().unwrap().iter().map(|b| b.unwrap()).collect()
}

fn csv_rows(name: &str) -> Vec<Vec<String>> {
    std::fs::read_to_string(root().join("tests/fixtures").join(name))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#'))
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect()
}

#[test]
fn urban_route_has_signals_and_limits_where_osm_has_them() {
    let dir = tempfile::tempdir().unwrap();
    let p = features_pipeline(dir.path(), &[("urban", &route_text("urban_helsinki"))], "");
    let r = run_in(&p, false);
    assert_eq!(r.items_failed, 0, "{:?}", r.rows);
    let g = grid_of(&dir.path().join("cache"));
    let (d, lat, lon) = (f64s(&g, "distance_m"), f64s(&g, "lat"), f64s(&g, "lon"));
    assert!(g.height() > 800);
    for i in 1..g.height() {
        assert_eq!(d[i], i as f64);
        let step = haversine_m((lat[i - 1], lon[i - 1]), (lat[i], lon[i]));
        // 1 m along the path; a chord across a sharp corner is shorter.
        assert!(step <= 1.01 && step > 0.5, "metre {i}: {step} m");
    }
    // Signals: each flagged metre is near an OSM highway=traffic_signals node.
    let osm: Vec<(f64, f64)> = csv_rows("helsinki_signals.csv").iter().map(|r| (r[1].parse().unwrap(), r[2].parse().unwrap())).collect();
    let sig = bools(&g, "traffic_signal");
    let flagged: Vec<usize> = (0..g.height()).filter(|&i| sig[i]).collect();
    assert!(flagged.len() >= 4, "{} signals", flagged.len());
    for &i in &flagged {
        let near = osm.iter().map(|&o| haversine_m(o, (lat[i], lon[i]))).fold(f64::MAX, f64::min);
        assert!(near < 30.0, "signal at metre {i} is {near:.0} m from the nearest OSM signal");
    }
    // OSM signal nodes the route passes over (within 3 m) are flagged within 30 m.
    // Valhalla keeps a signal only for the directions it controls, so a node
    // for the opposite carriageway may go unflagged: require 75 %.
    let (mut on_path, mut missed) = (0, Vec::new());
    for &o in &osm {
        let (k, dist) =
            (0..g.height()).map(|i| (i, haversine_m(o, (lat[i], lon[i])))).fold((0, f64::MAX), |a, b| if b.1 < a.1 { b } else { a });
        if dist < 3.0 {
            on_path += 1;
            if !flagged.iter().any(|&f| (f as i64 - k as i64).abs() <= 30) {
                missed.push((o, k));
            }
        }
    }
    eprintln!("OSM signals on the path: {on_path}, flagged metres: {}, missed: {missed:?}", flagged.len());
    assert!(on_path >= 4 && missed.len() * 4 <= on_path, "missed {missed:?} of {on_path}");
    // Speed limits: tagged ones equal the OSM maxspeed of their way.
    let tags: std::collections::HashMap<i64, f64> =
        csv_rows("helsinki_maxspeed.csv").iter().filter_map(|r| Some((r[0].parse().ok()?, r[1].parse().ok()?))).collect();
    let (lim, inferred) = (f64s(&g, "speed_limit_kph"), bools(&g, "speed_limit_inferred"));
    let way: Vec<i64> = g.column("way_id").unwrap().i64().unwrap().into_no_null_iter().collect();
    let mut checked = 0;
    for i in 0..g.height() {
        if let (false, Some(t)) = (inferred[i], tags.get(&way[i])) {
            assert_eq!(lim[i], *t, "metre {i}, way {}", way[i]);
            checked += 1;
        }
    }
    assert!(checked > g.height() / 2, "{checked} of {} metres checked", g.height());
    // Flat part of town: the synthetic hill is far away.
    let z = f64s(&g, "elevation_m");
    assert!(z.iter().cloned().fold(f64::MIN, f64::max) - z.iter().cloned().fold(f64::MAX, f64::min) < 2.0);
}

#[test]
fn hilly_heights_follow_the_synthetic_terrain() {
    let dir = tempfile::tempdir().unwrap();
    let p = features_pipeline(dir.path(), &[("hilly", &route_text("hilly_synthetic"))], "");
    assert_eq!(run_in(&p, false).items_failed, 0);
    let g = grid_of(&dir.path().join("cache"));
    let (lat, lon, raw, z) = (f64s(&g, "lat"), f64s(&g, "lon"), f64s(&g, "elevation_raw_m"), f64s(&g, "elevation_m"));
    for i in (0..g.height()).step_by(5) {
        let want = terrain::height(&terrain::HELSINKI_HILL, lat[i], lon[i]);
        assert!((raw[i] - want).abs() < 1.0, "metre {i}: Valhalla {} vs terrain {want}", raw[i]);
    }
    let climb: f64 = z.windows(2).map(|w| (w[1] - w[0]).max(0.0)).sum();
    assert!(climb >= 30.0, "climb {climb} m");
    let (gr, graw) = (f64s(&g, "grade"), f64s(&g, "grade_raw"));
    let maxabs = |v: &[f64]| v.iter().map(|x| x.abs()).fold(0.0, f64::max);
    assert!(maxabs(&gr) <= maxabs(&graw) && maxabs(&gr) > 0.05);
}

#[test]
fn a_second_run_sends_no_request_and_refresh_refetches() {
    let dir = tempfile::tempdir().unwrap();
    let p = features_pipeline(dir.path(), &[("fast", &route_text("fastest_road"))], "");
    let first = run_in(&p, false);
    assert!(first.valhalla_requests >= 3, "{}", first.valhalla_requests);
    let second = run_in(&p, false);
    assert_eq!(second.valhalla_requests, 0);
    let plan = bev_batch::pipeline::plan::describe(&load_pipeline(&p).unwrap(), &[]).unwrap();
    assert!(plan.contains("[features cached]") && plan.contains("1 of 1 routes have cached features"), "{plan}");
    assert!(run_in(&p, true).valhalla_requests >= 3);
}

#[test]
fn bad_routes_fail_clearly_and_the_others_complete() {
    let dir = tempfile::tempdir().unwrap();
    let outside = r#"{"type":"LineString","coordinates":[[23.76,61.49],[23.78,61.50]]}"#; // Tampere
    let one_point = r#"{"type":"Feature","properties":{},"geometry":{"type":"LineString","coordinates":[[24.94,60.17]]}}"#;
    let p = features_pipeline(dir.path(), &[("outside", outside), ("one_point", one_point), ("urban", &route_text("urban_helsinki"))], "");
    let r = run_in(&p, false);
    assert_eq!(r.items_failed, 2);
    let err = |id: &str| r.rows.iter().find(|x| x.route_id == id).and_then(|x| x.error.clone());
    let e = err("outside").unwrap();
    assert!(e.contains("trace_attributes") && e.contains("HTTP 400"), "{e}");
    let e = err("one_point").unwrap();
    assert!(e.contains("one_point.geojson") && e.contains("at least 2 positions, found 1"), "{e}");
    assert!(err("urban").is_none());
}

#[test]
fn an_od_pair_becomes_a_geojson_route_that_reads_back_and_runs() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("od.geojson");
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_bev-batch"))
        .args(["route", "--from", "60.1655,24.9440", "--to", "60.1690,24.9530", "--tiles"])
        .arg(tiles())
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let routes = bev_batch::sources::geojson::read(&out).unwrap();
    assert_eq!(routes.len(), 1);
    let km: f64 = routes[0].points.windows(2).map(|w| haversine_m(w[0], w[1])).sum::<f64>() / 1000.0;
    assert!(km > 0.5 && km < 3.0, "{km} km");
    // The same pair as an od_pairs source, through reference → PID → energy.
    let yaml = format!(
        r#"
sources:
  - id: od
    type: od_pairs
    pairs: [{{id: esplanadi, from: [60.1655, 24.9440], to: [60.1690, 24.9530]}}]
vehicles: [{{id: leaf, preset: nissan_leaf_2016}}]
valhalla: {{tiles: {}}}
cache: cache
output: {{dir: out}}
stages:
  - {{id: features, type: features}}
  - {{id: reference, type: reference, after: [features]}}
  - {{id: pid, type: pid, after: [reference]}}
  - {{id: kinematics, type: kinematics, profile: pid, after: [pid]}}
  - {{id: energy, type: energy, profile: pid, after: [kinematics]}}
"#,
        tiles().display()
    );
    std::fs::write(dir.path().join("od.yaml"), yaml).unwrap();
    let r = run_in(&dir.path().join("od.yaml"), false);
    assert_eq!(r.items_failed, 0, "{:?}", r.rows);
    let s = r.rows[0].summary.as_ref().unwrap();
    assert!((s.distance_km - km).abs() < 0.1, "{} vs {km}", s.distance_km);
    assert!(s.wh_per_km.unwrap() > 80.0 && s.wh_per_km.unwrap() < 400.0);
}

/// A map built without a DEM (the common first try with one's own region):
/// the default fails each route saying how to add a DEM; `elevation: flat`
/// runs with grade 0, flagged in the grid, the manifest and the report, and
/// every other column equal to the same route's on the DEM dataset.
#[test]
fn without_a_dem_routes_fail_with_how_to_add_one_or_run_flat_when_asked() {
    let nodem = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("helsinki-tiles-nodem");
    let pbf = bev_batch::valhalla::tools_home().join("osm/Helsinki.osm.pbf");
    build::build_tiles(&pbf, None, &nodem).expect("valhalla_build_tiles");
    let hilly = [("hilly", route_text("hilly_synthetic"))];
    let routes: Vec<(&str, &str)> = hilly.iter().map(|(n, t)| (*n, t.as_str())).collect();

    let d = tempfile::tempdir().unwrap();
    let p = features_pipeline_on(d.path(), &nodem, "", &routes, "");
    let r = run_in(&p, false);
    assert_eq!(r.items_failed, 1);
    let err = r.rows[0].error.clone().unwrap_or_default();
    for want in ["no elevation for any of the route's", "--dem DIR", "elevation: flat"] {
        assert!(err.contains(want), "{want:?} not in: {err}");
    }

    let f = tempfile::tempdir().unwrap();
    let p = features_pipeline_on(f.path(), &nodem, ", elevation: flat", &routes, "");
    assert_eq!(run_in(&p, false).items_failed, 0);
    let flat = grid_of(&f.path().join("cache"));
    assert!(bools(&flat, "elevation_flat").iter().all(|b| *b));
    for c in ["elevation_m", "elevation_raw_m", "grade", "grade_raw"] {
        assert!(f64s(&flat, c).iter().all(|x| *x == 0.0), "{c}");
    }
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(f.path().join("out/manifest.json")).unwrap()).unwrap();
    assert_eq!(m["elevation"], "flat");
    bev_batch::output::fleet_report::write(&f.path().join("out")).unwrap();
    let report = std::fs::read_to_string(f.path().join("out/report.md")).unwrap();
    assert!(report.contains("FLAT: no DEM, grade 0 everywhere"), "{report}");

    let g = tempfile::tempdir().unwrap();
    let p = features_pipeline(g.path(), &routes, "");
    assert_eq!(run_in(&p, false).items_failed, 0);
    let dem = grid_of(&g.path().join("cache"));
    assert_eq!(flat.height(), dem.height());
    let elevation = ["elevation_m", "elevation_raw_m", "grade", "grade_raw", "elevation_flat"];
    for c in dem.get_column_names() {
        if !elevation.contains(&c.as_str()) {
            assert!(flat.column(c).unwrap().equals_missing(dem.column(c).unwrap()), "column {c} differs between the flat and the DEM grid");
        }
    }
    assert!(f64s(&dem, "grade").iter().any(|x| x.abs() > 0.01));
}

/// A GeoJSON LineString of (lat, lon) points.
fn linestring(pts: &[(f64, f64)]) -> String {
    let coords: Vec<String> = pts.iter().map(|(la, lo)| format!("[{lo:.7},{la:.7}]")).collect();
    format!(r#"{{"type":"Feature","properties":{{}},"geometry":{{"type":"LineString","coordinates":[{}]}}}}"#, coords.join(","))
}

/// A trace longer than one request allows (Valhalla's 16 000 points): laps
/// of a loop through central Helsinki logged every 0.5 m (a 10 Hz log at
/// 5 m/s), 40 000 points. Matched in chunks and joined, it gives the grid of
/// the unsplit match (a server that accepts 50 000 points) on every column,
/// and on its first 16 000 points the grid of those points matched alone.
#[test]
fn a_40_000_point_trace_is_matched_in_chunks_without_a_seam() {
    use bev_batch::valhalla::api::LatLon;
    let srv = bev_batch::valhalla::ManagedServer::start(&tiles().join("tiles"), None, 2).unwrap();
    let c = bev_batch::valhalla::Client::new(&srv.url, Default::default()).unwrap();
    // A 3.5 km loop without U-turns (Valhalla's edge walk of a U-turn in the
    // middle of an edge lists the edge twice, which no grid accepts).
    let stops =
        [LatLon { lat: 60.1655, lon: 24.944 }, LatLon { lat: 60.170445, lon: 24.945272 }, LatLon { lat: 60.169027, lon: 24.939574 }];
    let mut lap = vec![(stops[0].lat, stops[0].lon)];
    for k in 0..3 {
        lap.extend(c.route(stops[k], stops[(k + 1) % 3]).unwrap().into_iter().skip(1));
    }
    let mut trace = Vec::new();
    while trace.len() < 40_000 {
        for w in lap.windows(2) {
            let n = (haversine_m(w[0], w[1]) / 0.5).ceil().max(1.0) as usize;
            trace.extend((0..n).map(|i| {
                let f = i as f64 / n as f64;
                (w[0].0 + f * (w[1].0 - w[0].0), w[0].1 + f * (w[1].1 - w[0].1))
            }));
        }
    }
    trace.truncate(40_000);
    drop(srv);

    let grid = |name: &str, pts: &[(f64, f64)], valhalla_extra: &str| {
        let d = tempfile::tempdir().unwrap();
        let text = linestring(pts);
        let p = features_pipeline_with(d.path(), &tiles(), valhalla_extra, "", &[(name, &text)], "");
        let r = run_in(&p, false);
        assert_eq!(r.items_failed, 0, "{name}: {:?}", r.rows[0].error);
        let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.path().join("out/manifest.json")).unwrap()).unwrap();
        (grid_of(&d.path().join("cache")), m["valhalla_requests"].as_u64().unwrap())
    };
    let (split, split_requests) = grid("split", &trace, "");
    let (whole, whole_requests) = grid("whole", &trace, "  max_trace_points: 50000");
    let (first, _) = grid("first", &trace[..16_000], "");
    // The split run's server refuses more than 16 000 points per request, so
    // it could only have matched in chunks; and it asked more.
    assert!(split_requests > whole_requests, "{split_requests} vs {whole_requests} requests");
    assert!(split.height() > 19_000, "{} m", split.height());
    let same = |x: &DataFrame, y: &DataFrame, rows: usize, what: &str| {
        for name in x.get_column_names() {
            let (a, b) = (x.column(name).unwrap().head(Some(rows)), y.column(name).unwrap().head(Some(rows)));
            match a.dtype() {
                DataType::Float64 => {
                    let (a, b) = (a.f64().unwrap(), b.f64().unwrap());
                    let worst = a.into_no_null_iter().zip(b.into_no_null_iter()).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max);
                    assert!(worst <= 1e-6, "{what}: column {name} differs by up to {worst}");
                }
                _ => assert!(a.equals_missing(&b), "{what}: column {name} differs"),
            }
        }
    };
    assert_eq!(split.height(), whole.height());
    same(&split, &whole, split.height(), "split vs unsplit");
    // The first 16 000 points alone end mid-trace: compare up to 300 m before
    // their end (the elevation smoothing and the last, partial edge differ there).
    same(&split, &first, first.height() - 300, "split vs its first 16 000 points alone");
}
