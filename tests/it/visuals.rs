//! Figures, the fleet report and the Rerun recording of a real run (the demo
//! pipeline on its committed cache), read back: PNGs decoded, the `.rrd`
//! decoded by the rerun crate, the report's links resolved.

use std::path::Path;

use bev_batch::config::load_pipeline;
use bev_batch::output::recording::{inspect, SERIES};
use bev_batch::pipeline::{run, RunOptions};

fn demo(out: &Path, only: &[&str]) -> bev_batch::pipeline::RunReport {
    let p = load_pipeline(&Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/urban_vs_hilly.yaml")).unwrap();
    let opts = RunOptions { out: Some(out.to_path_buf()), only: only.iter().map(|s| s.to_string()).collect(), ..Default::default() };
    let rep = run(&p, &opts).unwrap();
    assert_eq!(rep.items_failed, 0, "{:?}", rep.rows);
    rep
}

#[test]
fn figures_are_real_images_with_content() {
    let dir = tempfile::tempdir().unwrap();
    demo(dir.path(), &["urban_helsinki"]);
    let figs = dir.path().join("figures");
    for name in ["urban_helsinki+calm+leaf", "urban_helsinki+aggressive+model3"] {
        let img = image::open(figs.join(format!("{name}.png"))).unwrap().to_rgb8();
        // The map band on top of the six panels.
        assert_eq!(img.dimensions(), (1200, 2060));
        let px: Vec<&image::Rgb<u8>> = img.pixels().collect();
        let nonwhite = px.iter().filter(|p| p.0 != [255, 255, 255]).count() as f64 / px.len() as f64;
        let orange = px.iter().filter(|p| p.0 == [255, 127, 14]).count();
        let blue = px.iter().filter(|p| p.0 == [31, 119, 180]).count();
        assert!(nonwhite > 0.03, "{name}: {nonwhite}");
        assert!(orange > 1000 && blue > 1000, "{name}: the predicted and PID lines are drawn ({orange}, {blue})");
        let svg = std::fs::read_to_string(figs.join(format!("{name}.svg"))).unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("Speed") && svg.contains("State of charge") && svg.contains("predicted"));
        assert!(svg.contains("SOC P10 (uncertainty draws)"), "{name}: the SOC band is drawn");
        assert!(svg.contains("ensemble max (3 models, no stops)"), "{name}: the model ensemble's range is drawn");
    }
    // The drivers compared per route and vehicle, linked from the report.
    for v in ["leaf", "model3"] {
        let png = figs.join(format!("compare/urban_helsinki+{v}.png"));
        let img = image::open(&png).unwrap_or_else(|e| panic!("{}: {e}", png.display())).to_rgb8();
        assert!(img.width() >= 800 && img.height() >= 800);
    }
    let html = std::fs::read_to_string(dir.path().join("report.html")).unwrap();
    for s in [
        "Where the energy goes, by cause",
        "Routes: who uses more, and why",
        "Uncertainty (P10",
        "model s.d. (members)",
        "Drivers compared",
        "figures/compare/urban_helsinki+leaf.png",
        "<svg class=\"parts\"",
    ] {
        assert!(html.contains(s), "report.html lacks {s}");
    }
    // The learned drivers' route error is drawn into their bands, and says so.
    let route_error_cell = |part: &str| part.split_once("</td>").is_some_and(|(v, rest)| v.ends_with(" %") && rest.starts_with("</tr>"));
    assert!(
        html.contains("<th>route error</th>") && html.split("<td>± ").any(route_error_cell),
        "report.html does not show the route error"
    );
}

#[test]
fn the_recording_holds_every_item_series_and_the_map() {
    let dir = tempfile::tempdir().unwrap();
    let rep = demo(dir.path(), &["urban_helsinki"]);
    let rrd = dir.path().join("recording.rrd");
    let ents = inspect(&rrd).unwrap();
    for r in &rep.rows {
        let prof = r.profile.as_deref().unwrap();
        let traj = bev_batch::output::read_parquet(
            &dir.path().join(format!("trajectories/urban_helsinki+{}+{}.parquet", r.driver_id, r.vehicle_id)),
        )
        .unwrap();
        let pc = traj.column("profile").unwrap().str().unwrap().clone();
        let n = (0..pc.len()).filter(|&i| pc.get(i) == Some(prof)).count();
        for s in SERIES {
            let e = &ents[&format!("/items/urban_helsinki/{}/{}/{prof}/{s}", r.driver_id, r.vehicle_id)];
            assert_eq!(e.rows, n, "{s}");
            assert!(e.timelines.contains(&"distance_m".to_string()) && e.timelines.contains(&"time".to_string()));
        }
    }
    // The uncertainty stage's SOC band, per item (one row per 100 m).
    for r in rep.rows.iter().filter(|r| r.profile.as_deref() == Some("predicted")) {
        let e = &ents[&format!("/items/urban_helsinki/{}/{}/soc_band/soc_p10", r.driver_id, r.vehicle_id)];
        assert!(e.rows >= 9 && e.timelines.contains(&"distance_m".to_string()), "{e:?}");
    }
    assert!(ents["/routes/urban_helsinki/path"].components.iter().any(|c| c.contains("GeoPoints")));
    assert!(ents["/routes/urban_helsinki/signals"].is_static);
    assert!(ents["/routes/urban_helsinki/events"].rows >= 5, "one event per signal");
    // A truncated file is an error, not a panic.
    let bytes = std::fs::read(&rrd).unwrap();
    let cut = dir.path().join("cut.rrd");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    assert!(inspect(&cut).is_err());
    let cli = std::process::Command::new(env!("CARGO_BIN_EXE_bev-batch")).arg("inspect").arg(&rrd).output().unwrap();
    let text = String::from_utf8_lossy(&cli.stdout);
    assert!(cli.status.success() && text.contains("/items/urban_helsinki/calm/leaf/predicted/speed_mps"), "{text}");
}

#[test]
fn the_report_summarizes_and_links_what_the_run_wrote() {
    let dir = tempfile::tempdir().unwrap();
    demo(dir.path(), &["urban_helsinki", "hilly_synthetic"]);
    let html = std::fs::read_to_string(dir.path().join("report.html")).unwrap();
    for s in [
        "Per driver and profile",
        "Per vehicle and profile",
        "Routes compared",
        "hilly_synthetic",
        "aggressive / predicted",
        "<svg class=\"strip\"",
        // The demo's eco stage: each driver's predicted profile against the PID's.
        "Eco-delta (against the reference profile)",
        "% on ",
    ] {
        assert!(html.contains(s), "report lacks {s}");
    }
    // Every relative link and image points at a file the run wrote.
    let mut links = 0;
    for part in html.split(['"']).filter(|s| s.starts_with("figures/") || s.starts_with("trajectories/")) {
        assert!(dir.path().join(part).is_file(), "dangling link {part}");
        links += 1;
    }
    assert!(links >= 2 * 8 * 2, "{links}");
    // `bev-batch report` remakes it from the directory alone.
    std::fs::remove_file(dir.path().join("report.md")).unwrap();
    let cli = std::process::Command::new(env!("CARGO_BIN_EXE_bev-batch")).arg("report").arg(dir.path()).output().unwrap();
    assert!(cli.status.success());
    let md = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(md.contains("| urban_helsinki |") && md.contains("## Per vehicle and profile") && md.contains("## All items"));
    assert!(md.contains("## Eco-delta") && md.contains("| calm / predicted | 6 |"), "{md}");
    // Both routes ranked, each with its 2 drivers × 2 vehicles.
    assert!(md.contains("### Routes with the most energy above the reference (first 2)") && md.contains("| urban_helsinki | 6 |"), "{md}");
    let missing = std::process::Command::new(env!("CARGO_BIN_EXE_bev-batch")).arg("report").arg(dir.path().join("nope")).output().unwrap();
    assert_eq!(missing.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&missing.stderr).contains("aggregates.parquet"));
}
