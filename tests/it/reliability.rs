//! Faults, crashes and damaged files lose nothing: Valhalla misbehaving
//! (a real server killed mid-run, and a proxy in front of a real server that
//! answers slowly, with 5xx, truncated, garbage or incomplete JSON, or not at
//! all), the run itself SIGKILLed at random points, a corrupted cache entry,
//! two runs on one directory, and the servers we start listening on
//! 127.0.0.1 only.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use crate::fault_proxy::{Fault, Proxy};
use bev_batch::config::load_pipeline;
use bev_batch::output::read_parquet;
use bev_batch::pipeline::{run, RunError, RunOptions, RunReport};
use bev_batch::valhalla::{build, ManagedServer};
use polars::prelude::*;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The tiles `just tiles` builds (the test recipe depends on it).
fn tiles() -> PathBuf {
    let t = root().join("data/valhalla/helsinki");
    assert!(build::read_dataset(&t).is_ok(), "no tiles in {}: run `just tiles`", t.display());
    t
}

fn start_valhalla() -> ManagedServer {
    let ds = build::read_dataset(&tiles()).unwrap();
    ManagedServer::start(&tiles().join("tiles"), ds.dem.as_deref(), 2).expect("valhalla_service")
}

fn dataset_id() -> String {
    build::read_dataset(&tiles()).unwrap().dataset_id
}

/// How a route's first point appears in the body of its `/trace_attributes` request.
fn first_point_json(route: &str) -> String {
    let text = std::fs::read_to_string(root().join(format!("data/routes/{route}.geojson"))).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let c = &v["features"][0]["geometry"]["coordinates"][0];
    format!("\"lat\":{},\"lon\":{}", c[1], c[0])
}

const ROUTES: [&str; 3] = ["fastest_road", "hilly_synthetic", "urban_helsinki"];

/// The three demo routes against `url`, in `dir` (own cache). `energy`
/// adds reference → PID → kinematics → energy after the features.
fn map_pipeline(dir: &Path, url: &str, energy: bool) -> PathBuf {
    std::fs::create_dir_all(dir.join("routes")).unwrap();
    for r in ROUTES {
        std::fs::copy(root().join(format!("data/routes/{r}.geojson")), dir.join(format!("routes/{r}.geojson"))).unwrap();
    }
    let stages = if energy {
        r#"
  - {id: reference, type: reference, after: [features]}
  - {id: pid, type: pid, after: [reference]}
  - {id: kinematics, type: kinematics, after: [pid], profile: pid}
  - {id: energy, type: energy, after: [kinematics], profile: pid}"#
    } else {
        ""
    };
    let yaml = format!(
        r#"
name: faults
sources:
  - {{id: r, type: geojson, path: "routes/*.geojson"}}
vehicles:
  - {{id: leaf, preset: nissan_leaf_2016}}
valhalla:
  url: {url}
  dataset: {ds}
  timeout_s: 1.5
  retries: 1
cache: cache
output: {{dir: out, figures: false}}
stages:
  - {{id: features, type: features}}{stages}
"#,
        ds = dataset_id(),
    );
    let p = dir.join("p.yaml");
    std::fs::write(&p, yaml).unwrap();
    p
}

/// [`map_pipeline`] with a server the run starts itself on the test tiles.
fn managed_pipeline(dir: &Path, energy: bool) -> PathBuf {
    let p = map_pipeline(dir, "http://unused", energy);
    let text = std::fs::read_to_string(&p)
        .unwrap()
        .replace(&format!("  url: http://unused\n  dataset: {}\n", dataset_id()), &format!("  tiles: {}\n", tiles().display()));
    std::fs::write(&p, text).unwrap();
    p
}

fn run_opts(p: &Path, opts: RunOptions) -> Result<RunReport, RunError> {
    let pl = load_pipeline(p).unwrap_or_else(|e| panic!("{e}"));
    run(&pl, &opts)
}

fn jobs1() -> RunOptions {
    RunOptions { jobs: Some(1), chunk_routes: Some(1), report: false, ..Default::default() }
}

fn error_of<'a>(r: &'a RunReport, route: &str) -> Option<&'a str> {
    r.rows.iter().find(|x| x.route_id == route).and_then(|x| x.error.as_deref())
}

fn aggregates(dir: &Path) -> DataFrame {
    read_parquet(&dir.join("out/aggregates.parquet")).unwrap()
}

/// Frames equal, nulls included (NaN-free outputs).
fn assert_same(a: &DataFrame, b: &DataFrame, what: &str) {
    assert_eq!(a.shape(), b.shape(), "{what}: shapes differ");
    assert!(a.equals_missing(b), "{what} differ:\n{a}\n{b}");
}

static SERVER: OnceLock<std::sync::Mutex<ManagedServer>> = OnceLock::new();

/// Held by the tests that start, use or kill Valhalla servers: one of them
/// kills servers it finds by process name, which must not hit another's.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// One real Valhalla shared by the proxy tests that do not kill it.
fn shared_server_url() -> String {
    SERVER.get_or_init(|| std::sync::Mutex::new(start_valhalla())).lock().unwrap().url.clone()
}

#[test]
fn each_kind_of_valhalla_fault_fails_only_the_affected_route_with_its_reason() {
    let _serial = serial();
    let proxy = Proxy::start(&shared_server_url());
    let dir = tempfile::tempdir().unwrap();
    let p = map_pipeline(dir.path(), &proxy.url, false);
    let hilly = first_point_json("hilly_synthetic");
    let cases: Vec<(Fault, &[&str])> = vec![
        (Fault::Status(500, "injected"), &["trace_attributes", "HTTP 500", "after 2 attempts"]),
        (Fault::Status(503, "overloaded"), &["HTTP 503", "after 2 attempts"]),
        (Fault::Status(400, "No suitable edges near location"), &["HTTP 400", "error 171", "No suitable edges"]),
        (Fault::Slow(Duration::from_secs(4)), &["trace_attributes", "timed out after 1.5 s"]),
        (Fault::Truncate, &["trace_attributes: unexpected response", "EOF while parsing"]),
        (Fault::Garbage, &["unexpected response", "upstream overloaded"]),
        (Fault::Omit("shape"), &["unexpected response", "missing field `shape`"]),
        (Fault::Omit("begin_shape_index"), &["missing field `begin_shape_index`"]),
        (Fault::ShortBody, &["trace_attributes", "request failed", "after 2 attempts"]),
        (Fault::Close, &["trace_attributes", "request failed", "after 2 attempts"]),
    ];
    for (fault, expect) in cases {
        proxy.set(fault.clone(), Some(&hilly));
        let r = run_opts(&p, RunOptions { fresh: true, ..jobs1() }).unwrap();
        let e = error_of(&r, "hilly_synthetic").unwrap_or_else(|| panic!("{fault:?}: hilly did not fail: {:?}", r.rows));
        for s in expect {
            assert!(e.contains(s), "{fault:?}: `{s}` not in: {e}");
        }
        assert!(e.starts_with("stage `features`"), "{e}");
        for ok in ["fastest_road", "urban_helsinki"] {
            assert_eq!(error_of(&r, ok), None, "{fault:?}: {ok} failed too");
        }
        assert_eq!(r.items_failed, 1, "{fault:?}");
        assert!(proxy.faulted() >= 1, "{fault:?}: the proxy saw no request to fault");
    }
    // Faults on every endpoint but trace_attributes (locate, height): the
    // route still fails with the endpoint named.
    proxy.set(Fault::Omit("edges"), None);
    let r = run_opts(&p, RunOptions { refresh: true, ..jobs1() }).unwrap();
    for route in ROUTES {
        let e = error_of(&r, route).unwrap_or_else(|| panic!("{route} did not fail"));
        assert!(e.contains("missing field `edges`"), "{e}");
    }
    assert_eq!(r.items_failed, 3);
}

#[test]
fn valhalla_killed_mid_run_then_rerun_completes_only_the_failed_items() {
    let _serial = serial();
    let server = std::sync::Arc::new(std::sync::Mutex::new(Some(start_valhalla())));
    let proxy = Proxy::start(&server.lock().unwrap().as_ref().unwrap().url);
    let dir = tempfile::tempdir().unwrap();
    let p = map_pipeline(dir.path(), &proxy.url, true);
    // Routes run in plan order (one worker, one route per chunk): the
    // server dies when the second route's trace arrives.
    proxy.set(Fault::Pass, Some(&first_point_json("hilly_synthetic")));
    let s2 = server.clone();
    proxy.on_first_fault(move || {
        let pid = s2.lock().unwrap().as_ref().unwrap().pid();
        Command::new("kill").args(["-9", &pid.to_string()]).status().unwrap();
        std::thread::sleep(Duration::from_millis(200));
    });
    let first = run_opts(&p, jobs1()).unwrap();
    assert_eq!(error_of(&first, "fastest_road"), None);
    for dead in ["hilly_synthetic", "urban_helsinki"] {
        let e = error_of(&first, dead).unwrap_or_else(|| panic!("{dead} did not fail: {:?}", first.rows));
        assert!(e.contains("request failed") && e.contains("after 2 attempts"), "{e}");
    }
    assert_eq!(first.items_failed, 2);
    let agg = aggregates(dir.path());
    assert_eq!(agg.column("status").unwrap().str().unwrap().iter().filter(|s| *s == Some("failed")).count(), 2);

    // A new server; the same pipeline, rerun: only the two failed items run.
    *server.lock().unwrap() = Some(start_valhalla());
    proxy.set_upstream(&server.lock().unwrap().as_ref().unwrap().url);
    proxy.set(Fault::Pass, None);
    let before = proxy.state.requests.load(std::sync::atomic::Ordering::SeqCst);
    let second = run_opts(&p, jobs1()).unwrap();
    assert_eq!((second.items_total, second.items_failed, second.items_reused), (3, 0, 1));
    let fastest_requests = proxy.state.requests.load(std::sync::atomic::Ordering::SeqCst) - before;
    assert!(second.valhalla_requests > 0 && fastest_requests == second.valhalla_requests as usize);

    // Equal to one uninterrupted run (own directory, own cache).
    let clean = tempfile::tempdir().unwrap();
    let q = map_pipeline(clean.path(), &proxy.url, true);
    let r = run_opts(&q, jobs1()).unwrap();
    assert_eq!(r.items_failed, 0);
    assert_same(&aggregates(dir.path()), &aggregates(clean.path()), "aggregates after the rerun");
    for route in ROUTES {
        let g = |d: &Path| read_parquet(&d.join(format!("out/routes/{route}.parquet"))).unwrap();
        assert_same(&g(dir.path()), &g(clean.path()), route);
    }
    // A third run has nothing left to do.
    let third = run_opts(&p, jobs1()).unwrap();
    assert_eq!((third.items_reused, third.valhalla_requests), (3, 0));
    assert_same(&aggregates(dir.path()), &aggregates(clean.path()), "aggregates after a no-op rerun");
}

#[test]
fn corrupted_cache_entry_is_detected_and_refetched() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let url = shared_server_url();
    let p = map_pipeline(dir.path(), &url, false);
    let first = run_opts(&p, jobs1()).unwrap();
    assert_eq!(first.items_failed, 0);
    let grids: Vec<DataFrame> = ROUTES.iter().map(|r| read_parquet(&dir.path().join(format!("out/routes/{r}.parquet"))).unwrap()).collect();
    // Flip one byte in the middle of every features entry.
    let cache = dir.path().join("cache");
    let mut flipped = 0;
    for e in std::fs::read_dir(&cache).unwrap() {
        let path = e.unwrap().path();
        let side = path.with_extension("json");
        if path.extension().is_some_and(|x| x == "parquet") && std::fs::read_to_string(&side).unwrap().contains("\"features\"") {
            let mut b = std::fs::read(&path).unwrap();
            let i = b.len() / 2;
            b[i] ^= 0x40;
            std::fs::write(&path, b).unwrap();
            flipped += 1;
        }
    }
    assert_eq!(flipped, 3);
    let second = run_opts(&p, RunOptions { fresh: true, ..jobs1() }).unwrap();
    assert_eq!(second.items_failed, 0);
    assert!(second.valhalla_requests >= 3, "damaged entries were served: {} requests", second.valhalla_requests);
    for (r, g) in ROUTES.iter().zip(&grids) {
        let now = read_parquet(&dir.path().join(format!("out/routes/{r}.parquet"))).unwrap();
        assert_same(&now, g, r);
    }
    // Repaired: a third run is served from the cache.
    let third = run_opts(&p, RunOptions { fresh: true, ..jobs1() }).unwrap();
    assert_eq!(third.valhalla_requests, 0);
}

#[test]
fn a_second_run_on_the_same_directory_is_refused_while_the_first_holds_it() {
    let dir = tempfile::tempdir().unwrap();
    let p = load_pipeline(&root().join("pipelines/epa_cycles.yaml")).unwrap();
    std::fs::create_dir_all(dir.path()).unwrap();
    let held = std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(dir.path().join(".lock")).unwrap();
    held.try_lock().unwrap();
    let opts = RunOptions { out: Some(dir.path().to_path_buf()), ..Default::default() };
    let e = run(&p, &opts).unwrap_err();
    assert!(e.to_string().contains("another bev-batch run is writing"), "{e}");
    held.unlock().unwrap();
    assert_eq!(run(&p, &opts).unwrap().items_failed, 0);
}

/// Listening sockets on `port` from /proc/net/tcp{,6}: their local addresses (hex).
fn listeners(port: u16) -> Vec<String> {
    let mut out = Vec::new();
    for f in ["/proc/net/tcp", "/proc/net/tcp6"] {
        for line in std::fs::read_to_string(f).unwrap_or_default().lines().skip(1) {
            let cols: Vec<&str> = line.split_whitespace().collect();
            if cols.len() > 3 && cols[3] == "0A" {
                if let Some((addr, p)) = cols[1].split_once(':') {
                    if u16::from_str_radix(p, 16).ok() == Some(port) {
                        out.push(addr.to_string());
                    }
                }
            }
        }
    }
    out
}

#[test]
fn the_valhalla_we_start_listens_on_loopback_only() {
    let _serial = serial();
    let s = start_valhalla();
    assert!(s.url.starts_with("http://127.0.0.1:"), "{}", s.url);
    let l = listeners(s.port);
    assert!(!l.is_empty(), "no listener on port {}", s.port);
    // 127.0.0.1 in /proc's little-endian hex; never 0.0.0.0 or ::.
    assert!(l.iter().all(|a| a == "0100007F"), "{l:?}");
}

/// `n` drive-cycle routes (copies of the EPA cycles) × 2 vehicles with
/// trajectories, figures and the recording: enough items and chunks that a
/// kill lands mid-run.
fn cycles_pipeline(dir: &Path, n: usize) -> PathBuf {
    std::fs::create_dir_all(dir.join("cycles")).unwrap();
    for i in 0..n {
        let src = ["udds", "hwfet", "us06"][i % 3];
        std::fs::copy(root().join(format!("data/cycles/{src}.csv")), dir.join(format!("cycles/c{i:02}_{src}.csv"))).unwrap();
    }
    let yaml = r#"
name: kill_test
sources:
  - {id: c, type: drive_cycle, path: "cycles/*.csv"}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
  - {id: model3, preset: tesla_model3_sr_2019}
output: {dir: out}
stages:
  - {id: kinematics, type: kinematics, profile: cycle}
  - {id: energy, type: energy, after: [kinematics], profile: cycle}
"#;
    std::fs::write(dir.join("p.yaml"), yaml).unwrap();
    dir.join("p.yaml")
}

fn bin_run(p: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_bev-batch"));
    c.args(["run", "--quiet", "--jobs", "2", "--chunk-routes", "2"]).arg(p);
    c.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null());
    c
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .filter(|e| e.path().is_file())
                .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap()))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn sigkill_at_random_points_then_rerun_equals_an_uninterrupted_run() {
    let reference = tempfile::tempdir().unwrap();
    let rp = cycles_pipeline(reference.path(), 18);
    let t0 = Instant::now();
    assert!(bin_run(&rp).status().unwrap().success());
    let full = t0.elapsed();

    let dir = tempfile::tempdir().unwrap();
    let p = cycles_pipeline(dir.path(), 18);
    // Kill points spread over the run (a fixed LCG, so a failure can be replayed).
    let mut x: u64 = 0x2545F4914F6CDD1D;
    let mut kills = Vec::new();
    for _ in 0..6 {
        x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let frac = 0.15 + 0.7 * ((x >> 33) as f64 / (1u64 << 31) as f64);
        let at = full.mul_f64(frac);
        let mut child = bin_run(&p).spawn().unwrap();
        std::thread::sleep(at);
        let finished = child.try_wait().unwrap().is_some();
        child.kill().unwrap_or(()); // SIGKILL
        child.wait().unwrap();
        kills.push((at, finished));
        // Never a partial file in place: every Parquet file there reads.
        for sub in ["", "trajectories", "journal"] {
            for e in std::fs::read_dir(dir.path().join("out").join(sub)).into_iter().flatten().flatten() {
                let path = e.path();
                if path.extension().is_some_and(|x| x == "parquet") {
                    read_parquet(&path).unwrap_or_else(|e| panic!("partial file in place after a kill: {e}"));
                }
            }
        }
    }
    let out = Command::new(env!("CARGO_BIN_EXE_bev-batch"))
        .args(["run", "--quiet", "--jobs", "2", "--chunk-routes", "2"])
        .arg(&p)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("uninterrupted run {full:?}; kills at {kills:?} (finished before the kill?); final: {}", stdout.lines().last().unwrap_or(""));
    assert!(stdout.contains("reused from an earlier run"), "the kills left nothing to resume ({kills:?}): {stdout}");

    let agg = |d: &Path| read_parquet(&d.join("out/aggregates.parquet")).unwrap();
    assert_same(&agg(dir.path()), &agg(reference.path()), "aggregates");
    assert_eq!(agg(dir.path()).height(), 36);
    for (sub, n) in [("trajectories", 36), ("figures", 72)] {
        let (a, b) = (files(&dir.path().join("out").join(sub)), files(&reference.path().join("out").join(sub)));
        assert_eq!(a.len(), n, "{sub}");
        assert!(a == b, "{sub}: files differ from the uninterrupted run");
    }
    // Nothing temporary left, one journal part, a complete recording.
    for sub in ["", "trajectories", "figures", "journal"] {
        for e in std::fs::read_dir(dir.path().join("out").join(sub)).unwrap().flatten() {
            assert!(!e.file_name().to_string_lossy().ends_with(".tmp"), "{:?} left behind", e.path());
        }
    }
    assert_eq!(std::fs::read_dir(dir.path().join("out/journal")).unwrap().count(), 1);
    let inspect = Command::new(env!("CARGO_BIN_EXE_bev-batch")).arg("inspect").arg(dir.path().join("out/recording.rrd")).output().unwrap();
    assert!(inspect.status.success(), "{}", String::from_utf8_lossy(&inspect.stderr));
    let listing = String::from_utf8_lossy(&inspect.stdout);
    assert_eq!(listing.matches("/soc").count(), 36, "{listing}");
}

#[test]
fn demo_rerun_reuses_finished_items_and_recomputes_those_whose_files_are_gone() {
    let dir = tempfile::tempdir().unwrap();
    let p = load_pipeline(&root().join("pipelines/urban_vs_hilly.yaml")).unwrap();
    let opts = RunOptions { out: Some(dir.path().to_path_buf()), report: false, ..Default::default() };
    let first = run(&p, &opts).unwrap();
    assert_eq!((first.items_total, first.items_failed, first.items_reused), (18, 0, 0));
    let agg = || read_parquet(&dir.path().join("aggregates.parquet")).unwrap();
    let a1 = agg();
    let second = run(&p, &opts).unwrap();
    assert_eq!((second.items_failed, second.items_reused), (0, 18));
    assert_same(&agg(), &a1, "aggregates of a rerun with nothing to do");
    // One driver's prediction on one route is gone: its three items (three
    // vehicles) are computed again, nothing else.
    std::fs::remove_file(dir.path().join("predictions/hilly_synthetic+aggressive.parquet")).unwrap();
    // A figure of another item is gone: that item alone.
    std::fs::remove_file(dir.path().join("figures/urban_helsinki+calm+leaf.svg")).unwrap();
    let third = run(&p, &opts).unwrap();
    assert_eq!((third.items_failed, third.items_reused), (0, 14));
    assert!(dir.path().join("predictions/hilly_synthetic+aggressive.parquet").is_file());
    assert!(dir.path().join("figures/urban_helsinki+calm+leaf.svg").is_file());
    assert_same(&agg(), &a1, "aggregates after recomputing four items");
    // --fresh computes everything again, to the same result.
    let fresh = run(&p, &RunOptions { fresh: true, ..opts.clone() }).unwrap();
    assert_eq!(fresh.items_reused, 0);
    assert_same(&agg(), &a1, "aggregates of a fresh run");
    // A changed input (the vehicle parameters) invalidates what it touches.
    let mut q = p.clone();
    q.vehicles[1].vehicle.mass_kg += 100.0;
    let changed = run(&q, &opts).unwrap();
    assert_eq!(changed.items_reused, 12, "only the two Leafs' items are still valid");
}

/// Every file of a run directory that must not depend on scheduling: all
/// but the manifest and report (wall times) and the recording (Rerun stamps
/// each recording with a fresh id; its contents are compared via `inspect`).
fn deterministic_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v = Vec::new();
    for sub in ["", "routes", "trajectories", "bands", "predictions", "figures", "figures/compare"] {
        for (name, bytes) in files(&dir.join(sub)) {
            let skip = ["manifest.json", "report.html", "report.md", "recording.rrd", ".lock"].contains(&name.as_str());
            if !skip && !dir.join(sub).join(&name).is_dir() {
                v.push((format!("{sub}/{name}"), bytes));
            }
        }
    }
    v
}

#[test]
fn outputs_are_byte_identical_for_one_and_two_workers_and_across_reruns() {
    let p = load_pipeline(&root().join("pipelines/urban_vs_hilly.yaml")).unwrap();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let opts = |d: &Path, jobs| RunOptions { out: Some(d.to_path_buf()), jobs: Some(jobs), fresh: true, ..Default::default() };
    run(&p, &opts(a.path(), 1)).unwrap();
    run(&p, &opts(b.path(), 2)).unwrap();
    let (fa, fb) = (deterministic_files(a.path()), deterministic_files(b.path()));
    assert!(fa.len() > 40, "{} files", fa.len());
    let names = |f: &[(String, Vec<u8>)]| f.iter().map(|x| x.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(&fa), names(&fb));
    for ((n, x), (_, y)) in fa.iter().zip(&fb) {
        assert!(x == y, "{n} differs between --jobs 1 and --jobs 2");
    }
    // A rerun (computing everything again) writes the same bytes.
    run(&p, &opts(b.path(), 2)).unwrap();
    for ((n, x), (_, y)) in fa.iter().zip(&deterministic_files(b.path())) {
        assert!(x == y, "{n} differs across reruns");
    }
    let listing = |d: &Path| {
        let o = Command::new(env!("CARGO_BIN_EXE_bev-batch")).arg("inspect").arg(d.join("recording.rrd")).output().unwrap();
        assert!(o.status.success());
        // Without the first line, which names the file.
        String::from_utf8(o.stdout).unwrap().split_once('\n').unwrap().1.to_string()
    };
    assert_eq!(listing(a.path()), listing(b.path()), "recording contents differ");
}

#[test]
fn the_valhalla_a_run_started_is_restarted_when_it_dies() {
    let _serial = serial();
    let shared = shared_server_url();
    let shared_port = shared.rsplit(':').next().unwrap().to_string();
    for attempt in 0..3 {
        let dir = tempfile::tempdir().unwrap();
        let p = managed_pipeline(dir.path(), false);
        let pl = load_pipeline(&p).unwrap_or_else(|e| panic!("{e}"));
        let worker = std::thread::spawn(move || run(&pl, &jobs1()).unwrap());
        // When the first route's features are cached, kill the server the
        // run started (SIGKILL), found by its work dir name.
        let cache = dir.path().join("cache");
        let t0 = Instant::now();
        while std::fs::read_dir(&cache).map(|d| d.count()).unwrap_or(0) < 2 && t0.elapsed() < Duration::from_secs(60) {
            std::thread::sleep(Duration::from_millis(10));
        }
        let pat = format!("bev-batch-valhalla-{}-", std::process::id());
        let out = Command::new("pgrep").args(["-af", &pat]).output().unwrap();
        let victims: Vec<String> = String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter(|l| !l.contains(&format!("-{shared_port}/")))
            .filter_map(|l| l.split_whitespace().next().map(str::to_string))
            .collect();
        let in_time = !worker.is_finished() && !victims.is_empty();
        for v in &victims {
            Command::new("kill").args(["-9", v]).status().unwrap();
        }
        let r = worker.join().unwrap();
        if !in_time {
            eprintln!("attempt {attempt}: the run finished before the kill; again");
            continue;
        }
        assert_eq!(r.items_failed, 0, "{:?}", r.rows);
        assert_eq!(r.valhalla_restarts, 1);
        return;
    }
    panic!("could not kill the server mid-run in three attempts");
}

/// Pids of live (not zombie) processes whose command line contains `pat`.
fn live_processes(pat: &str) -> Vec<u32> {
    let mut v = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
        let cmd = std::fs::read(e.path().join("cmdline")).unwrap_or_default();
        let stat = std::fs::read_to_string(e.path().join("stat")).unwrap_or_default();
        // State is the field after the parenthesised name.
        let state = stat.rsplit(')').next().and_then(|s| s.split_whitespace().next()).unwrap_or("Z");
        if state != "Z" && String::from_utf8_lossy(&cmd).replace('\0', " ").contains(pat) {
            v.push(pid);
        }
    }
    v
}

/// Wait until `f` is true (polling every 10 ms) or `limit` passes.
fn wait_for(limit: Duration, mut f: impl FnMut() -> bool) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    f()
}

/// SIGINT, SIGTERM and SIGKILL to `bev-batch run` while the Valhalla server
/// it started is up: the server is gone afterwards (the first two through
/// the signal handler, exit 128 + n; SIGKILL through the kernel's
/// parent-death signal), and a rerun completes the run.
#[test]
fn a_signalled_run_leaves_no_valhalla_server_behind() {
    let _serial = serial();
    for (sig, name) in [(libc::SIGINT, "SIGINT"), (libc::SIGTERM, "SIGTERM"), (libc::SIGKILL, "SIGKILL")] {
        let mut caught = false;
        for attempt in 0..3 {
            let dir = tempfile::tempdir().unwrap();
            let p = managed_pipeline(dir.path(), true);
            let mut child = bin_run(&p).stderr(std::process::Stdio::piped()).spawn().unwrap();
            let pat = format!("bev-batch-valhalla-{}-", child.id());
            let mut server = Vec::new();
            let up = wait_for(Duration::from_secs(60), || {
                server = live_processes(&pat);
                !server.is_empty() || child.try_wait().unwrap().is_some()
            });
            if !up || server.is_empty() || child.try_wait().unwrap().is_some() {
                let _ = child.kill();
                let _ = child.wait();
                eprintln!("{name}, attempt {attempt}: the run ended before its server was seen; again");
                continue;
            }
            // SAFETY: a plain kill(2) of our own child.
            unsafe { libc::kill(child.id() as libc::pid_t, sig) };
            let out = child.wait_with_output().unwrap();
            let gone = wait_for(Duration::from_secs(10), || live_processes(&pat).is_empty());
            assert!(gone, "{name}: valhalla_service {server:?} still running after the run ended ({:?})", out.status);
            use std::os::unix::process::ExitStatusExt;
            if sig == libc::SIGKILL {
                assert_eq!(out.status.signal(), Some(libc::SIGKILL));
            } else {
                assert_eq!(out.status.code(), Some(128 + sig), "{name}: {:?}", out.status);
                let err = String::from_utf8_lossy(&out.stderr);
                assert!(err.contains(&format!("{name} received: stopped 1 Valhalla server")), "{name}: {err}");
            }
            assert!(
                !std::env::temp_dir().read_dir().unwrap().flatten().any(|e| e.file_name().to_string_lossy().starts_with(&pat))
                    || sig == libc::SIGKILL
            );
            // The interrupted run completes on a rerun.
            let rerun = bin_run(&p).status().unwrap();
            assert!(rerun.success(), "{name}: rerun failed");
            caught = true;
            break;
        }
        assert!(caught, "{name}: the run never outlived its server's start in 3 attempts");
    }
}

/// `bev-batch valhalla serve` ("Ctrl-C to stop"): SIGINT, SIGTERM and
/// SIGKILL each leave no server behind.
#[test]
fn valhalla_serve_stops_its_server_on_signals() {
    let _serial = serial();
    for (sig, name) in [(libc::SIGINT, "SIGINT"), (libc::SIGTERM, "SIGTERM"), (libc::SIGKILL, "SIGKILL")] {
        let mut child = Command::new(env!("CARGO_BIN_EXE_bev-batch"))
            .args(["valhalla", "serve"])
            .arg(tiles())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let mut line = String::new();
        std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.take().unwrap()), &mut line).unwrap();
        assert!(line.contains("Ctrl-C to stop"), "{line}");
        let pat = format!("bev-batch-valhalla-{}-", child.id());
        assert_eq!(live_processes(&pat).len(), 1, "{name}: {line}");
        // SAFETY: a plain kill(2) of our own child.
        unsafe { libc::kill(child.id() as libc::pid_t, sig) };
        let status = child.wait().unwrap();
        assert!(wait_for(Duration::from_secs(10), || live_processes(&pat).is_empty()), "{name}: server left running ({status:?})");
        if sig != libc::SIGKILL {
            assert_eq!(status.code(), Some(128 + sig), "{name}");
        }
    }
}
