//! `just bench` (memory part): peak RSS of `bev-batch run` and `merge` as
//! the plan grows, with the release binary. Prints; asserts nothing.
//!
//! Plans of 10⁴, 10⁵ and 10⁶ items: short synthetic drive cycles (31 s)
//! × 10 drivers × 10 vehicles (100 items per route), energy only, report
//! on; then the same plan as 2 shards and their merge. A second table keeps
//! one item per route (10⁴ and 10⁵ routes), where what grows is per route.
//!
//!     cargo bench --bench memory

#[path = "support/rss.rs"]
mod rss;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// `routes` cycle files in `dir/cycles` and a pipeline over them with
/// `drivers` × `vehicles`; returns the pipeline file.
fn plan(dir: &Path, routes: usize, drivers: usize, vehicles: usize) -> PathBuf {
    let cycles = dir.join("cycles");
    std::fs::create_dir_all(&cycles).unwrap();
    for i in 0..routes {
        let mut csv = String::from("time_s,speed_mps\n");
        for t in 0..=30 {
            let v = 10.0 * (std::f64::consts::PI * t as f64 / 30.0).sin().powi(2) + 0.01 * (i % 7) as f64;
            let _ = writeln!(csv, "{t},{v:.4}");
        }
        std::fs::write(cycles.join(format!("c{i:06}.csv")), csv).unwrap();
    }
    let mut y = String::from("name: memory\noutput: {dir: out, trajectories: false, figures: false, recording: false}\n");
    y.push_str("sources:\n  - {id: c, type: drive_cycle, path: \"cycles/*.csv\"}\ndrivers:\n");
    for d in 0..drivers {
        let _ = writeln!(y, "  - {{id: d{d}}}");
    }
    y.push_str("vehicles:\n");
    for v in 0..vehicles {
        let _ = writeln!(y, "  - {{id: v{v}, preset: nissan_leaf_2016}}");
    }
    y.push_str("stages:\n  - {id: kinematics, type: kinematics, profile: cycle}\n  - {id: energy, type: energy, after: [kinematics], profile: cycle}\n");
    let p = dir.join("p.yaml");
    std::fs::write(&p, y).unwrap();
    p
}

fn row(routes: usize, per_route: usize, dir: &Path, p: &Path, shards: bool) {
    let s = |x: &Path| x.to_str().unwrap().to_string();
    let out = dir.join("single");
    let (code, wall, rss) = rss::measure(&["run", "--quiet", "--fresh", "--jobs", "2", &s(p), "--out", &s(&out)]);
    assert!(code == 0, "run exited {code}");
    let items = routes * per_route;
    let mut line = format!("| {items} | {routes} | {rss:.0} | {wall:.1} | {:.0} |", items as f64 / wall);
    if shards {
        let mut shard_rss: f64 = 0.0;
        for i in 0..2 {
            let (code, _, r) = rss::measure(&[
                "run",
                "--quiet",
                "--fresh",
                "--jobs",
                "2",
                "--shard",
                &format!("{i}/2"),
                &s(p),
                "--out",
                &s(&dir.join(format!("s{i}"))),
            ]);
            assert!(code == 0, "shard {i} exited {code}");
            shard_rss = shard_rss.max(r);
        }
        let (code, wall_m, rss_m) = rss::measure(&["merge", &s(&dir.join("s0")), &s(&dir.join("s1")), "--out", &s(&dir.join("merged"))]);
        assert!(code == 0, "merge exited {code}");
        let _ = write!(line, " {shard_rss:.0} | {rss_m:.0} | {wall_m:.1} |");
    }
    println!("{line}");
}

fn main() {
    println!("bev-batch memory bench: peak RSS (MB) of the release binary, 2 workers, report on, per-item files off\n");
    println!("| items | routes | run peak RSS MB | run wall s | items/s | shard peak RSS MB | merge peak RSS MB | merge wall s |");
    println!("|---|---|---|---|---|---|---|---|");
    for routes in [100, 1_000, 10_000] {
        let t = tempfile::tempdir().unwrap();
        let p = plan(t.path(), routes, 10, 10);
        row(routes, 100, t.path(), &p, true);
    }
    println!("\none item per route (what grows is per route: its compiled spec and 32 bytes of key material):\n");
    println!("| items | routes | run peak RSS MB | run wall s | items/s |");
    println!("|---|---|---|---|---|");
    for routes in [10_000, 100_000] {
        let t = tempfile::tempdir().unwrap();
        let p = plan(t.path(), routes, 1, 1);
        row(routes, 1, t.path(), &p, false);
    }
}
