//! The bad-input corpus, `tests/bad_inputs/<kind>/`, through the command
//! line as a user meets it. Every case must be refused with its expected
//! fragments (the file, the line or field, what was expected), with the
//! documented exit code, and without a panic; bad routes fail alone.
//!
//! - `pipelines/*.yaml`: `bev-batch validate`, exit 1 (`# expect:` headers,
//!   positions checked in-process by config_errors.rs);
//! - `vehicles/`, `models/`: a generated pipeline using the file, `validate`,
//!   exit 1 (and `bev-batch model` for models);
//! - `geojson/`, `cycles/`: all cases as routes of ONE run beside a good
//!   route: exit 3, each case's `error` row has its fragments, the good route
//!   is computed;
//! - `recordings/`: `bev-batch inspect`, exit 1.
//!
//! The fragments of the last four are in each folder's `expect.yaml`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use bev_batch::output::read_parquet;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn corpus(kind: &str) -> PathBuf {
    root().join("tests/bad_inputs").join(kind)
}

fn bin(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bev-batch")).args(args).output().unwrap()
}

/// Exit code and no panic; returns stdout + stderr.
fn refused(out: &Output, code: i32, what: &str) -> String {
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(!text.contains("panicked"), "{what}: panicked:\n{text}");
    assert_eq!(out.status.code(), Some(code), "{what}: exit code; output:\n{text}");
    text
}

#[derive(serde::Deserialize)]
#[serde(untagged)]
enum Expect {
    Fragments(Vec<String>),
    Routes(BTreeMap<String, RouteExpect>),
}

#[derive(serde::Deserialize)]
#[serde(untagged)]
enum RouteExpect {
    Fragments(Vec<String>),
    Ok(#[allow(dead_code)] String),
}

fn expectations(kind: &str) -> BTreeMap<String, Expect> {
    let text = std::fs::read_to_string(corpus(kind).join("expect.yaml")).unwrap();
    let e: BTreeMap<String, Expect> = serde_norway::from_str(&text).unwrap();
    // Every file of the folder has an entry, and every entry a file.
    let mut files: Vec<String> = std::fs::read_dir(corpus(kind))
        .unwrap()
        .map(|d| d.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n != "expect.yaml")
        .collect();
    files.sort();
    assert_eq!(files, e.keys().cloned().collect::<Vec<_>>(), "{kind}/: files and expect.yaml entries differ");
    e
}

fn fragments(e: &Expect) -> &[String] {
    match e {
        Expect::Fragments(f) => f,
        Expect::Routes(_) => panic!("a per-route entry where fragments were expected"),
    }
}

fn has_all(text: &str, frags: &[String], what: &str, failures: &mut Vec<String>) {
    for f in frags {
        if !text.contains(f.as_str()) {
            failures.push(format!("{what}: `{f}` not in:\n    {}", text.replace('\n', "\n    ")));
        }
    }
}

fn pipeline_cases() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(corpus("pipelines"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with(|c: char| c.is_ascii_digit()))
        .collect();
    v.sort();
    v
}

#[test]
fn the_corpus_has_at_least_sixty_cases() {
    let n = pipeline_cases().len()
        + ["vehicles", "models", "geojson", "cycles", "recordings"]
            .iter()
            .map(|k| {
                expectations(k)
                    .values()
                    .map(|e| match e {
                        Expect::Fragments(_) => 1,
                        Expect::Routes(r) => r.values().filter(|x| matches!(x, RouteExpect::Fragments(_))).count(),
                    })
                    .sum::<usize>()
            })
            .sum::<usize>();
    eprintln!("{n} bad inputs");
    assert!(n >= 60, "{n} cases");
}

#[test]
fn malformed_pipelines_are_refused_by_the_cli() {
    let mut failures = Vec::new();
    for case in pipeline_cases() {
        let out = bin(&["validate", case.to_str().unwrap()]);
        let text = refused(&out, 1, &case.display().to_string());
        let src = std::fs::read_to_string(&case).unwrap();
        for exp in src.lines().filter_map(|l| l.strip_prefix("# expect: ")) {
            // `LINE:COL: message`: the message part must be printed.
            let msg = exp.splitn(3, ':').nth(2).map(str::trim).filter(|_| exp.starts_with(|c: char| c.is_ascii_digit())).unwrap_or(exp);
            has_all(&text, &[msg.to_string()], &case.display().to_string(), &mut failures);
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

fn validate_generated(dir: &Path, name: &str, yaml: String) -> String {
    let p = dir.join(format!("{name}.pipeline.yaml"));
    std::fs::write(&p, yaml).unwrap();
    refused(&bin(&["validate", p.to_str().unwrap()]), 1, name)
}

#[test]
fn bad_vehicle_files_are_refused_with_their_position() {
    let dir = tempfile::tempdir().unwrap();
    let mut failures = Vec::new();
    for (file, e) in expectations("vehicles") {
        let yaml = format!(
            "sources:\n  - {{id: c, type: drive_cycle, path: {}}}\nvehicles:\n  - {{id: v, path: {}}}\nstages:\n  - {{id: k, type: kinematics}}\n",
            root().join("data/cycles/udds.csv").display(),
            corpus("vehicles").join(&file).display()
        );
        let text = validate_generated(dir.path(), &file, yaml);
        has_all(&text, fragments(&e), &file, &mut failures);
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn bad_driver_models_are_refused_before_any_route_runs() {
    let dir = tempfile::tempdir().unwrap();
    let mut failures = Vec::new();
    for (file, e) in expectations("models") {
        let model = corpus("models").join(&file);
        let yaml = format!(
            r#"
sources:
  - {{id: r, type: geojson, path: {route}}}
drivers:
  - {{id: d, model: {model}}}
vehicles:
  - {{id: v, preset: nissan_leaf_2016}}
valhalla: {{url: "http://127.0.0.1:9", dataset: x}}
stages:
  - {{id: features, type: features}}
  - {{id: reference, type: reference, after: [features]}}
  - {{id: pid, type: pid, after: [reference]}}
  - {{id: driver, type: driver, after: [pid]}}
"#,
            route = root().join("data/routes/urban_helsinki.geojson").display(),
            model = model.display()
        );
        let text = validate_generated(dir.path(), &file, yaml);
        has_all(&text, fragments(&e), &format!("validate with {file}"), &mut failures);
        let text = refused(&bin(&["model", model.to_str().unwrap()]), 1, &format!("model {file}"));
        has_all(&text, fragments(&e), &format!("model {file}"), &mut failures);
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Run `yaml` (written in `dir`); the aggregates' route → error (None = ok).
fn run_all(dir: &Path, yaml: &str) -> BTreeMap<String, Option<String>> {
    let p = dir.join("p.yaml");
    std::fs::write(&p, yaml).unwrap();
    let out = bin(&["run", "--quiet", "--no-report", p.to_str().unwrap()]);
    refused(&out, 3, "run");
    let df = read_parquet(&dir.join("out/aggregates.parquet")).unwrap();
    let ids = df.column("route_id").unwrap().str().unwrap().clone();
    let errs = df.column("error").unwrap().str().unwrap().clone();
    ids.iter().zip(errs.iter()).map(|(r, e)| (r.unwrap().to_string(), e.map(str::to_string))).collect()
}

/// Check a run's rows against a folder's expectations; `good` must be ok.
fn check_routes(kind: &str, rows: &BTreeMap<String, Option<String>>, good: &str) {
    let mut failures = Vec::new();
    let mut expected_routes = vec![good.to_string()];
    for (file, e) in expectations(kind) {
        let stem = Path::new(&file).file_stem().unwrap().to_string_lossy().into_owned();
        let per_route: Vec<(String, Option<Vec<String>>)> = match &e {
            Expect::Fragments(f) => vec![(stem, Some(f.clone()))],
            Expect::Routes(m) => m
                .iter()
                .map(|(r, x)| {
                    (
                        r.clone(),
                        match x {
                            RouteExpect::Fragments(f) => Some(f.clone()),
                            RouteExpect::Ok(_) => None,
                        },
                    )
                })
                .collect(),
        };
        for (route, frags) in per_route {
            expected_routes.push(route.clone());
            match (rows.get(&route), frags) {
                (None, _) => failures.push(format!("{file}: no row for route `{route}`")),
                (Some(None), Some(_)) => failures.push(format!("{file}: route `{route}` succeeded but should fail")),
                (Some(Some(err)), None) => failures.push(format!("{file}: route `{route}` should succeed: {err}")),
                (Some(Some(err)), Some(f)) => {
                    assert!(!err.contains("internal error"), "{file}: {err}");
                    has_all(err, &f, &format!("{file} (route {route})"), &mut failures)
                }
                (Some(None), None) => {}
            }
        }
    }
    assert_eq!(rows.get(good), Some(&None), "the good route `{good}` must be computed");
    expected_routes.sort();
    assert_eq!(rows.keys().cloned().collect::<Vec<_>>(), expected_routes, "routes of the run");
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn bad_geojson_routes_fail_alone_and_the_good_route_is_computed() {
    let dir = tempfile::tempdir().unwrap();
    let yaml = format!(
        r#"
sources:
  - {{id: bad, type: geojson, path: "{bad}/*.geojson"}}
  - {{id: good, type: geojson, path: {good}}}
vehicles:
  - {{id: leaf, preset: nissan_leaf_2016}}
valhalla: {{tiles: {tiles}, timeout_s: 20, retries: 0}}
cache: cache
output: {{dir: out, figures: false}}
stages:
  - {{id: features, type: features}}
"#,
        bad = corpus("geojson").display(),
        good = root().join("data/routes/urban_helsinki.geojson").display(),
        tiles = root().join("data/valhalla/helsinki").display(),
    );
    let rows = run_all(dir.path(), &yaml);
    check_routes("geojson", &rows, "urban_helsinki");
}

#[test]
fn bad_drive_cycles_fail_alone_and_the_good_cycle_is_computed() {
    let dir = tempfile::tempdir().unwrap();
    let yaml = format!(
        r#"
sources:
  - {{id: bad, type: drive_cycle, path: "{bad}/*.csv"}}
  - {{id: good, type: drive_cycle, path: {good}}}
vehicles:
  - {{id: leaf, preset: nissan_leaf_2016}}
output: {{dir: out, figures: false}}
stages:
  - {{id: kinematics, type: kinematics, profile: cycle}}
  - {{id: energy, type: energy, after: [kinematics], profile: cycle}}
"#,
        bad = corpus("cycles").display(),
        good = root().join("data/cycles/udds.csv").display(),
    );
    let rows = run_all(dir.path(), &yaml);
    check_routes("cycles", &rows, "udds");
}

#[test]
fn broken_recordings_are_refused_by_inspect() {
    let mut failures = Vec::new();
    for (file, e) in expectations("recordings") {
        let p = corpus("recordings").join(&file);
        let text = refused(&bin(&["inspect", p.to_str().unwrap()]), 1, &file);
        has_all(&text, fragments(&e), &file, &mut failures);
    }
    // A real recording cut off part-way (what a killed writer would leave,
    // had it not written under a temporary name).
    let dir = tempfile::tempdir().unwrap();
    let out = bin(&["run", "--quiet", "--out", dir.path().to_str().unwrap(), root().join("pipelines/epa_cycles.yaml").to_str().unwrap()]);
    assert!(out.status.success());
    let full = std::fs::read(dir.path().join("recording.rrd")).unwrap();
    for cut in [full.len() / 3, full.len() - 7] {
        let p = dir.path().join(format!("cut{cut}.rrd"));
        std::fs::write(&p, &full[..cut]).unwrap();
        let text = refused(&bin(&["inspect", p.to_str().unwrap()]), 1, "a cut recording");
        assert!(text.contains("incomplete recording") || text.contains("not a readable Rerun recording"), "{text}");
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
