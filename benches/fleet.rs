//! `just bench` (fleet part): the fleet pipeline end to end with the release
//! binary, as a user runs it. Prints; asserts nothing.
//!
//! - route-km per second per core for each stage (stage busy time is CPU
//!   time summed over workers) and end to end (wall × workers), features cached;
//! - peak RSS (wait4's ru_maxrss of the run) at 100, 1000 and 5000 routes;
//! - the speed-up from 1 to 2 workers;
//! - where a run's time goes with the paper's BiLSTM as every driver's model
//!   (`tests/fixtures/models/paper_arch.onnx`: the architecture with seeded
//!   weights, the real cost), on ONNX Runtime and on the native kernels,
//!   against everything else.
//!
//! The first run routes and map-matches the 5000 trips through the local
//! Valhalla (`just tiles`) into data/cache/fleet; later runs read the cache.

#[path = "support/rss.rs"]
mod rss;

use std::path::{Path, PathBuf};
use std::time::Instant;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The fleet pipeline with `n` trips, paths absolute, output in `out`;
/// `paper` swaps every driver's model for the paper architecture.
fn pipeline(dir: &Path, n: usize, out: &Path, paper: bool) -> PathBuf {
    pipeline_on(dir, n, out, paper, "auto")
}

/// [`pipeline`] with the driver stage's `runtime:` set.
fn pipeline_on(dir: &Path, n: usize, out: &Path, paper: bool, runtime: &str) -> PathBuf {
    let mut y = std::fs::read_to_string(root().join("pipelines/fleet_helsinki.yaml")).unwrap();
    y = y.replace("    n: 1200\n", &format!("    n: {n}\n"));
    y = y.replace("dir: ../out/fleet_helsinki", &format!("dir: {}", out.display()));
    y = y.replace("../", &format!("{}/", root().display()));
    if paper {
        for d in ["calm", "normal", "brisk"] {
            y = y.replace(&format!("models/{d}.onnx"), "tests/fixtures/models/paper_arch.onnx");
        }
    }
    y = y.replace("    type: driver\n", &format!("    type: driver\n    runtime: {runtime}\n"));
    let p = dir.join(format!("fleet_{n}{}_{runtime}.yaml", if paper { "_paper" } else { "" }));
    std::fs::write(&p, y).unwrap();
    p
}

struct Run {
    wall_s: f64,
    max_rss_mb: f64,
    manifest: serde_json::Value,
    out: PathBuf,
}

fn run(p: &Path, out: &Path, jobs: usize) -> Run {
    let (code, wall_s, max_rss_mb) =
        rss::measure(&["run", "--quiet", "--fresh", "--no-report", "--jobs", &jobs.to_string(), p.to_str().unwrap()]);
    assert!(code == 0 || code == 3, "bev-batch run {} exited with {code}", p.display());
    let manifest = serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    Run { wall_s, max_rss_mb, manifest, out: out.to_path_buf() }
}

/// Route-km of the routes that ran (one PID row per route).
fn route_km(r: &Run) -> (usize, f64) {
    let df = bev_batch::output::read_parquet(&r.out.join("aggregates.parquet")).unwrap();
    let rows = bev_batch::output::aggregates::from_frame(&df).unwrap();
    let mut seen = std::collections::BTreeMap::new();
    for row in rows.iter().filter(|x| x.profile.as_deref() == Some("pid")) {
        if let Some(s) = &row.summary {
            seen.entry(row.route_id.clone()).or_insert(s.distance_km);
        }
    }
    (seen.len(), seen.values().sum())
}

fn main() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let out = |name: &str| dir.join(name);

    let warm = pipeline(dir, 5000, &out("warm"), false);
    let t0 = Instant::now();
    let w = run(&warm, &out("warm"), 2);
    println!(
        "cache: 5000 trips ready in {:.1} s ({} Valhalla requests; 0 when already cached)",
        t0.elapsed().as_secs_f64(),
        w.manifest["valhalla_requests"]
    );

    println!("\npeak RSS (2 workers, features cached):");
    println!("  {:>6} {:>7} {:>9} {:>8} {:>10}", "routes", "ok", "route-km", "wall s", "peak RSS");
    let mut r1000 = None;
    for n in [100usize, 1000, 5000] {
        let p = pipeline(dir, n, &out(&format!("n{n}")), false);
        let r = run(&p, &out(&format!("n{n}")), 2);
        let (ok, km) = route_km(&r);
        println!("  {n:>6} {ok:>7} {km:>9.1} {:>8.2} {:>7.0} MB", r.wall_s, r.max_rss_mb);
        if n == 1000 {
            r1000 = Some((p, r));
        }
    }
    let (p1000, r2) = r1000.unwrap();
    let r1 = run(&p1000, &out("n1000"), 1);
    let (_, km) = route_km(&r2);
    println!(
        "\n1000 routes, {km:.1} route-km: 1 worker {:.2} s, 2 workers {:.2} s: speed-up {:.2}×",
        r1.wall_s,
        r2.wall_s,
        r1.wall_s / r2.wall_s
    );

    println!("\nroute-km per second per core (1000 routes, features cached, 2 workers):");
    let stages = r2.manifest["stages"].as_array().unwrap();
    for st in stages {
        let busy = st["busy_s"].as_f64().unwrap_or(0.0);
        println!(
            "  {:<22} {:>10.0}   ({:.2} CPU-s)",
            format!("{} [{}]", st["id"].as_str().unwrap(), st["type"].as_str().unwrap()),
            km / busy.max(1e-9),
            busy
        );
    }
    println!("  {:<22} {:>10.1}   (wall {:.2} s × 2 workers)", "end to end", km / (r2.wall_s * 2.0), r2.wall_s);

    // The paper architecture as the three drivers' model, on both runtimes.
    let n = 200;
    for runtime in ["ort", "native"] {
        let p = pipeline_on(dir, n, &out("paper"), true, runtime);
        let r = run(&p, &out("paper"), 2);
        let (_, km) = route_km(&r);
        let inf = &r.manifest["inference"];
        // Wall time with a model call in flight (drivers run side by side).
        let model_s = inf["model_wall_s"].as_f64().unwrap_or(0.0);
        let prep_s = inf["prep_s"].as_f64().unwrap_or(0.0);
        let wall = r.manifest["wall_s"].as_f64().unwrap_or(r.wall_s);
        println!("\nwith the paper's BiLSTM for all 3 drivers on runtime `{runtime}` ({n} routes, {km:.1} route-km, 2 workers, {} windows in {} calls):", inf["windows"], inf["calls"]);
        println!("  process wall           {:>7.2} s", r.wall_s);
        println!("  engine wall (manifest) {:>7.2} s", wall);
        println!(
            "  a model call running   {:>7.2} s  {:>5.1} % of the engine wall ({:.2} s summed over drivers)",
            model_s,
            100.0 * model_s / wall,
            inf["model_s"].as_f64().unwrap_or(0.0)
        );
        println!("  everything else        {:>7.2} s  {:>5.1} %", wall - model_s, 100.0 * (wall - model_s) / wall);
        println!("    of which: window inputs + stitching {:.2} s", prep_s);
        for st in r.manifest["stages"].as_array().unwrap() {
            if st["type"] != "driver" {
                println!("    stage {:<20} {:>6.2} CPU-s", st["id"].as_str().unwrap(), st["busy_s"].as_f64().unwrap_or(0.0));
            }
        }
        if runtime == "native" {
            let r1 = run(&p, &out("paper"), 1);
            println!("  1 worker {:.2} s, 2 workers {:.2} s: speed-up {:.2}×", r1.wall_s, r.wall_s, r1.wall_s / r.wall_s);
        }
    }
}
