//! Fleet scale: shards of a plan merged back equal a single run; the fleet
//! pipeline and the deploy examples stay valid.

use std::path::{Path, PathBuf};
use std::process::Command;

use bev_batch::output::read_parquet;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn bev(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_bev-batch")).args(args).output().unwrap()
}

fn ok(o: &std::process::Output) -> String {
    let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{text}");
    text
}

/// Files that must be identical between a single run and merged shards.
fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v = Vec::new();
    for sub in ["routes", "trajectories", "bands", "predictions", "figures"] {
        for e in std::fs::read_dir(dir.join(sub)).into_iter().flatten().flatten() {
            if e.path().is_file() {
                v.push((format!("{sub}/{}", e.file_name().to_string_lossy()), std::fs::read(e.path()).unwrap()));
            }
        }
    }
    v.sort();
    v
}

#[test]
fn shards_merged_equal_a_single_run() {
    let t = tempfile::tempdir().unwrap();
    let d = |n: &str| t.path().join(n);
    let p = root().join("pipelines/urban_vs_hilly.yaml");
    let p = p.to_str().unwrap();
    ok(&bev(&["run", "--quiet", p, "--out", d("single").to_str().unwrap()]));
    // Three routes in two shards (2 + 1) and in three (1 + 1 + 1).
    for n in [2usize, 3] {
        let mut shard_dirs = Vec::new();
        for i in 0..n {
            let out = d(&format!("s{i}of{n}"));
            ok(&bev(&["run", "--quiet", p, "--shard", &format!("{i}/{n}"), "--out", out.to_str().unwrap()]));
            shard_dirs.push(out.to_str().unwrap().to_string());
        }
        // Given in any order.
        shard_dirs.reverse();
        let merged = d(&format!("merged{n}"));
        let mut args = vec!["merge"];
        args.extend(shard_dirs.iter().map(String::as_str));
        args.extend(["--out", merged.to_str().unwrap()]);
        let text = ok(&bev(&args));
        assert!(text.contains(&format!("{n} shards, 18 items (0 failed)")), "{text}");
        let (a, b) =
            (read_parquet(&d("single").join("aggregates.parquet")).unwrap(), read_parquet(&merged.join("aggregates.parquet")).unwrap());
        assert!(a.equals_missing(&b), "aggregates differ:\n{a}\n{b}");
        assert!(files(&d("single")) == files(&merged), "per-item files differ");
        let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(merged.join("manifest.json")).unwrap()).unwrap();
        assert_eq!((m["items_total"].as_u64(), m["merged_from"].as_array().map(Vec::len)), (Some(18), Some(n)));
        let inspect = ok(&bev(&["inspect", merged.join("recording.rrd").to_str().unwrap()]));
        // 17 route entities (paths, map features, reference speed, grade) and
        // per item 2 profiles × 7 series and 3 SOC-band lines: 17 + 18 × 17.
        assert!(inspect.contains("323 entities"), "{inspect}");
        assert!(merged.join("report.html").is_file());
        // The merged directory is a finished run: a rerun into it reuses all.
        let text = ok(&bev(&["run", "--quiet", p, "--out", merged.to_str().unwrap()]));
        assert!(text.contains("18 reused from an earlier run"), "{text}");
    }
    // Refusals: a missing shard, a shard twice, a directory that is not a shard.
    let s0 = d("s0of2");
    let out = d("bad");
    for (args, expect) in [
        (vec![s0.clone()], "missing shard(s) 1/2"),
        (vec![s0.clone(), d("s1of2"), s0.clone()], "shard 0 given 2 times"),
        (vec![s0.clone(), d("s1of3")], "shard of 3 but"),
        (vec![d("single"), s0.clone()], "this run was not a shard"),
        (vec![d("nowhere")], "not a finished run"),
    ] {
        let mut a = vec!["merge".to_string()];
        a.extend(args.iter().map(|x| x.display().to_string()));
        a.extend(["--out".into(), out.display().to_string()]);
        let o = Command::new(env!("CARGO_BIN_EXE_bev-batch")).args(&a).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains(expect), "`{expect}` not in: {err}");
    }
}

#[test]
fn without_out_each_shard_writes_its_own_directory() {
    let t = tempfile::tempdir().unwrap();
    let yaml = std::fs::read_to_string(root().join("pipelines/epa_cycles.yaml"))
        .unwrap()
        .replace("dir: ../out/epa_cycles", &format!("dir: {}", t.path().join("out").display()))
        .replace("../data/", &format!("{}/data/", root().display()));
    let p = t.path().join("epa.yaml");
    std::fs::write(&p, yaml).unwrap();
    for i in 0..2 {
        ok(&bev(&["run", "--quiet", p.to_str().unwrap(), "--shard", &format!("{i}/2")]));
    }
    let count = |i: usize| read_parquet(&t.path().join(format!("out/shard-{i}-of-2/aggregates.parquet"))).unwrap().height();
    // Three cycles: two in shard 0, one in shard 1, three vehicles each.
    assert_eq!((count(0), count(1)), (6, 3));
}

#[test]
fn the_fleet_pipeline_validates_with_a_thousand_routes_three_drivers_two_vehicles() {
    let o = ok(&bev(&["validate", root().join("pipelines/fleet_helsinki.yaml").to_str().unwrap()]));
    let routes: usize = o.split(" routes").next().and_then(|s| s.rsplit(' ').next()).and_then(|n| n.parse().ok()).unwrap();
    assert!(routes >= 1000, "{o}");
    assert!(o.contains("3 drivers, 2 vehicles"), "{o}");
}

/// The EPA pipeline with its paths made absolute, in `dir`.
fn epa_pipeline(dir: &Path) -> PathBuf {
    let yaml = std::fs::read_to_string(root().join("pipelines/epa_cycles.yaml"))
        .unwrap()
        .replace("../data/", &format!("{}/data/", root().display()));
    let p = dir.join("epa.yaml");
    std::fs::write(&p, yaml).unwrap();
    p
}

fn same_aggregates(a: &Path, b: &Path) {
    let (x, y) = (read_parquet(&a.join("aggregates.parquet")).unwrap(), read_parquet(&b.join("aggregates.parquet")).unwrap());
    assert!(x.equals_missing(&y), "aggregates differ:\n{x}\n{y}");
}

#[test]
fn the_slurm_scripts_run_shards_and_merge_them() {
    let t = tempfile::tempdir().unwrap();
    let p = epa_pipeline(t.path());
    ok(&bev(&["run", "--quiet", p.to_str().unwrap(), "--out", t.path().join("single").to_str().unwrap()]));
    let out = t.path().join("shared");
    let script = |name: &str| root().join("deploy/slurm").join(name);
    let env = |c: &mut Command| {
        c.env("PIPELINE", &p).env("OUT", &out).env("BEV_BATCH", env!("CARGO_BIN_EXE_bev-batch"));
    };
    for i in 0..3 {
        let mut c = Command::new("bash");
        c.arg(script("shard.sbatch")).env("SLURM_ARRAY_TASK_ID", i.to_string()).env("SLURM_ARRAY_TASK_COUNT", "3");
        env(&mut c);
        ok(&c.output().unwrap());
    }
    let mut c = Command::new("bash");
    c.arg(script("merge.sbatch")).env("SHARDS", "3");
    env(&mut c);
    ok(&c.output().unwrap());
    same_aggregates(&t.path().join("single"), &out.join("merged"));
    let n = Command::new("bash").args(["-n"]).arg(script("submit.sh")).output().unwrap();
    assert!(n.status.success(), "submit.sh: {}", String::from_utf8_lossy(&n.stderr));
}

#[test]
fn the_kubernetes_jobs_run_shards_and_merge_them() {
    let t = tempfile::tempdir().unwrap();
    let p = epa_pipeline(t.path());
    ok(&bev(&["run", "--quiet", p.to_str().unwrap(), "--out", t.path().join("single").to_str().unwrap()]));
    let out = t.path().join("shared");
    let bin_dir = Path::new(env!("CARGO_BIN_EXE_bev-batch")).parent().unwrap().to_path_buf();
    let path = format!("{}:{}", bin_dir.display(), std::env::var("PATH").unwrap_or_default());
    let job = |file: &str| -> (serde_norway::Value, String, u64) {
        let v: serde_norway::Value =
            serde_norway::from_str(&std::fs::read_to_string(root().join("deploy/k8s").join(file)).unwrap()).unwrap();
        assert_eq!(v["kind"].as_str(), Some("Job"), "{file}");
        let c = &v["spec"]["template"]["spec"]["containers"][0];
        let script = c["args"][0].as_str().unwrap().to_string();
        let shards =
            c["env"].as_sequence().unwrap().iter().find(|e| e["name"] == "SHARDS").unwrap()["value"].as_str().unwrap().parse().unwrap();
        (v, script, shards)
    };
    let (shard_job, script, shards) = job("fleet-job.yaml");
    assert_eq!(shard_job["spec"]["completionMode"].as_str(), Some("Indexed"));
    assert_eq!(shard_job["spec"]["completions"].as_u64(), Some(shards), "completions must equal SHARDS");
    for k in 0..shards {
        let o = Command::new("bash")
            .args(["-c", &script])
            .env("PATH", &path)
            .env("JOB_COMPLETION_INDEX", k.to_string())
            .env("SHARDS", shards.to_string())
            .env("PIPELINE", &p)
            .env("OUT", &out)
            .output()
            .unwrap();
        ok(&o);
    }
    let (_, merge, merge_shards) = job("merge-job.yaml");
    assert_eq!(merge_shards, shards);
    let o =
        Command::new("bash").args(["-c", &merge]).env("PATH", &path).env("SHARDS", shards.to_string()).env("OUT", &out).output().unwrap();
    ok(&o);
    same_aggregates(&t.path().join("single"), &out.join("merged"));
}

/// The second built-in region (Kotka on the E18, no DEM): its pipeline runs
/// every item, flat and flagged, and the PID profile orders the roads as
/// physics does (motorway above arterial above residential, per vehicle).
#[test]
fn the_freeway_pipeline_runs_on_the_second_region_flat_and_flagged() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("freeway");
    let o = bev(&[
        "run",
        "--quiet",
        "--fresh",
        root().join("pipelines/freeway_suburban.yaml").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    ok(&o);
    let df = read_parquet(&out.join("aggregates.parquet")).unwrap();
    let col = |c: &str| -> Vec<String> { df.column(c).unwrap().str().unwrap().iter().map(|s| s.unwrap_or_default().to_string()).collect() };
    let (route, vehicle, profile, status) = (col("route_id"), col("vehicle_id"), col("profile"), col("status"));
    let whkm: Vec<f64> = df.column("wh_per_km").unwrap().f64().unwrap().into_no_null_iter().collect();
    assert_eq!(df.height(), 36, "3 routes × 2 drivers × 3 vehicles × 2 profiles");
    assert!(status.iter().all(|s| s == "ok"), "{status:?}");
    for v in ["leaf", "bolt", "model3"] {
        let pid = |r: &str| (0..df.height()).find(|&i| route[i] == r && vehicle[i] == v && profile[i] == "pid").map(|i| whkm[i]).unwrap();
        let (m, a, r) = (pid("e18_round_trip"), pid("arterial_357_170"), pid("residential_otsonkatu"));
        assert!(m > a && a > r, "{v}: motorway {m:.1}, arterial {a:.1}, residential {r:.1} Wh/km");
    }
    let grade: Vec<f64> = df.column("grade_wh").unwrap().f64().unwrap().into_no_null_iter().collect();
    assert!(grade.iter().all(|g| *g == 0.0), "flat: no grade energy");
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["elevation"], "flat");
    assert!(std::fs::read_to_string(out.join("report.md")).unwrap().contains("FLAT: no DEM"));
    assert!(out.join("figures/e18_round_trip+calm+leaf.png").is_file());
}
