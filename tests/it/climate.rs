//! Ambient temperature: a source's `temperature_c:`, the `weather:` table
//! and a vehicle's `ambient_temperature_c`, through `bev-batch run`.

use std::path::{Path, PathBuf};
use std::process::Command;

use bev_batch::output::read_parquet;
use polars::prelude::*;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The EPA cycles on the Leaf: UDDS and HWFET from a source at 20 °C, with
/// the weather table putting UDDS at −10 °C; a second vehicle at 30 °C.
fn pipeline(dir: &Path, weather: &str) -> PathBuf {
    let cycles = root().join("data/cycles");
    std::fs::write(dir.join("weather.csv"), weather).unwrap();
    let p = dir.join("p.yaml");
    std::fs::write(
        &p,
        format!(
            "name: climate\noutput: {{dir: out, figures: false, report: false, recording: false}}\nweather: weather.csv\n\
             sources:\n  - {{id: a, type: drive_cycle, path: {0}/udds.csv, temperature_c: 20}}\n  - {{id: b, type: drive_cycle, path: {0}/hwfet.csv, temperature_c: 20}}\n  - {{id: c, type: drive_cycle, path: {0}/us06.csv}}\n\
             vehicles:\n  - {{id: leaf, preset: nissan_leaf_2016}}\n  - {{id: hot, preset: nissan_leaf_2016, set: {{ambient_temperature_c: 30}}}}\n\
             stages:\n  - {{id: k, type: kinematics}}\n  - {{id: e, type: energy, after: [k]}}\n",
            cycles.display()
        ),
    )
    .unwrap();
    p
}

fn bin(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_bev-batch")).args(args).output().unwrap()
}

#[test]
fn the_route_temperature_wins_and_colder_costs_more() {
    let dir = tempfile::tempdir().unwrap();
    let p = pipeline(dir.path(), "route_id,temperature_c\nudds,-10\n");
    let out = bin(&["run", "--quiet", p.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let df = read_parquet(&dir.path().join("out/aggregates.parquet")).unwrap();
    let get = |route: &str, veh: &str, c: &str| -> Option<f64> {
        let m = df.column("route_id").unwrap().str().unwrap().equal(route) & df.column("vehicle_id").unwrap().str().unwrap().equal(veh);
        df.filter(&m).unwrap().column(c).unwrap().f64().unwrap().get(0)
    };
    // The table's −10 °C beats the source's 20 °C, for both vehicles; the
    // source's 20 °C beats the vehicle's 30 °C; US06 has no route
    // temperature, so the hot vehicle's applies and the plain Leaf has none.
    assert_eq!(get("udds", "leaf", "temperature_c"), Some(-10.0));
    assert_eq!(get("udds", "hot", "temperature_c"), Some(-10.0));
    assert_eq!(get("hwfet", "hot", "temperature_c"), Some(20.0));
    assert_eq!(get("us06", "hot", "temperature_c"), Some(30.0));
    assert_eq!(get("us06", "leaf", "temperature_c"), None);
    assert!(get("udds", "leaf", "hvac_w").unwrap() > 3000.0 && get("hwfet", "leaf", "hvac_w") == Some(0.0));
    // Colder: more auxiliary energy and more Wh/km on the same cycle; hot: A/C.
    let plain = bin(&[
        "run",
        "--quiet",
        "--out",
        dir.path().join("plain").to_str().unwrap(),
        root().join("pipelines/epa_cycles.yaml").to_str().unwrap(),
    ]);
    assert!(plain.status.success());
    let base = read_parquet(&dir.path().join("plain/aggregates.parquet")).unwrap();
    let m = base.column("route_id").unwrap().str().unwrap().equal("udds") & base.column("vehicle_id").unwrap().str().unwrap().equal("leaf");
    let udds_plain = base.filter(&m).unwrap().column("wh_per_km").unwrap().f64().unwrap().get(0).unwrap();
    assert!(get("udds", "leaf", "wh_per_km").unwrap() > 1.3 * udds_plain);
    assert!(get("us06", "hot", "wh_per_km").unwrap() > get("us06", "leaf", "wh_per_km").unwrap());
    assert!(get("udds", "leaf", "aux_wh").unwrap() > get("hwfet", "leaf", "aux_wh").unwrap());
}

#[test]
fn a_bad_weather_table_is_named_by_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    for (table, want) in [
        ("route_id,temperature_c\nudds,cold\n", "weather.csv:2: temperature_c: expected a number, found `cold`"),
        ("route_id,temperature_c\nudds,1\nnowhere,2\n", "weather.csv:3: route `nowhere` is not a route of this pipeline"),
        ("route_id,temperature_c\nudds,1\nudds,2\n", "weather.csv:3: route `udds` is given twice"),
        ("route,temp\n", "weather.csv:1: the header has no `route_id` column"),
    ] {
        let p = pipeline(dir.path(), table);
        let out = bin(&["run", "--quiet", p.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(want) && err.contains("p.yaml"), "{table}: {err}");
    }
}

#[test]
fn the_weather_table_may_be_parquet() {
    let dir = tempfile::tempdir().unwrap();
    let p = pipeline(dir.path(), "");
    let mut df = df!("route_id" => ["us06", "hwfet"], "temperature_c" => [-5.0, 35.0]).unwrap();
    bev_batch::output::write_parquet(&dir.path().join("weather.parquet"), &mut df).unwrap();
    let yaml = std::fs::read_to_string(&p).unwrap().replace("weather: weather.csv", "weather: weather.parquet");
    std::fs::write(&p, yaml).unwrap();
    let out = bin(&["run", "--quiet", p.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let agg = read_parquet(&dir.path().join("out/aggregates.parquet")).unwrap();
    let m = agg.column("route_id").unwrap().str().unwrap().equal("us06") & agg.column("vehicle_id").unwrap().str().unwrap().equal("leaf");
    assert_eq!(agg.filter(&m).unwrap().column("temperature_c").unwrap().f64().unwrap().get(0), Some(-5.0));
    // A bad value names its row.
    let mut bad = df!("route_id" => ["us06"], "temperature_c" => [300.0]).unwrap();
    bev_batch::output::write_parquet(&dir.path().join("weather.parquet"), &mut bad).unwrap();
    let out = bin(&["run", "--quiet", p.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("weather.parquet:row 1: temperature_c: expected −60…60 °C, found 300"), "{err}");
}

/// A weather table keyed by time: the sources' departures look it up, the
/// `*` rows serve every route without rows of its own, linearly between
/// two times; a route without a departure, or departing outside the rows,
/// is an error naming the table.
#[test]
fn a_timed_weather_table_is_read_at_each_departure() {
    let dir = tempfile::tempdir().unwrap();
    let p = pipeline(dir.path(), "route_id,time,temperature_c\n*,2026-01-15T07:00,-10\n*,2026-01-15T09:00,-2\nus06,2026-01-15T08:00,5\n");
    let yaml = std::fs::read_to_string(&p)
        .unwrap()
        .replace("udds.csv, temperature_c: 20}", "udds.csv, departure: \"2026-01-15T07:30\"}")
        .replace("hwfet.csv, temperature_c: 20}", "hwfet.csv, departure: \"2026-01-15 08:00\"}")
        .replace("us06.csv}", "us06.csv, departure: \"2026-01-15T08:00\"}");
    std::fs::write(&p, &yaml).unwrap();
    let out = bin(&["run", "--quiet", p.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let agg = read_parquet(&dir.path().join("out/aggregates.parquet")).unwrap();
    let temp = |route: &str| {
        let m =
            agg.column("route_id").unwrap().str().unwrap().equal(route) & agg.column("vehicle_id").unwrap().str().unwrap().equal("leaf");
        agg.filter(&m).unwrap().column("temperature_c").unwrap().f64().unwrap().get(0)
    };
    assert_eq!((temp("udds"), temp("hwfet"), temp("us06")), (Some(-8.0), Some(-6.0), Some(5.0)));
    for (from, to, want) in [
        ("udds.csv, departure: \"2026-01-15T07:30\"}", "udds.csv}", "route `udds` has no departure time"),
        (
            "2026-01-15T07:30",
            "2026-01-15T09:30",
            "route `udds` departs at 2026-01-15T09:30:00, outside the table's times for it (2026-01-15T07:00:00 – 2026-01-15T09:00:00)",
        ),
        (
            "2026-01-15T07:30",
            "2026-01-15T7h30",
            "sources[0].departure: expected a local date and time like `2026-01-15T08:30`, found `2026-01-15T7h30`",
        ),
    ] {
        std::fs::write(&p, yaml.replace(from, to)).unwrap();
        let out = bin(&["validate", p.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.code() == Some(1) && err.contains(want), "{to}: {err}");
    }
}

/// The pipeline's `temperature_c:` is every route's whose source gives
/// none; the source's and the table's win over it, and it over a vehicle's.
#[test]
fn the_pipeline_temperature_is_the_default_of_every_route() {
    let dir = tempfile::tempdir().unwrap();
    let p = pipeline(dir.path(), "route_id,temperature_c\nudds,-10\n");
    let yaml = std::fs::read_to_string(&p).unwrap().replace("weather: weather.csv", "weather: weather.csv\ntemperature_c: 5");
    std::fs::write(&p, &yaml).unwrap();
    let out = bin(&["run", "--quiet", p.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let agg = read_parquet(&dir.path().join("out/aggregates.parquet")).unwrap();
    let temp = |route: &str, veh: &str| {
        let m = agg.column("route_id").unwrap().str().unwrap().equal(route) & agg.column("vehicle_id").unwrap().str().unwrap().equal(veh);
        agg.filter(&m).unwrap().column("temperature_c").unwrap().f64().unwrap().get(0)
    };
    assert_eq!(
        (temp("udds", "leaf"), temp("hwfet", "leaf"), temp("us06", "leaf"), temp("us06", "hot")),
        (Some(-10.0), Some(20.0), Some(5.0), Some(5.0))
    );
    std::fs::write(&p, yaml.replace("temperature_c: 5", "temperature_c: 500")).unwrap();
    let out = bin(&["validate", p.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.code() == Some(1) && err.contains("temperature_c: expected an ambient temperature in −60…60 °C, found 500"),
        "{err}"
    );
}
