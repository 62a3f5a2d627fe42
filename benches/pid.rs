//! `just bench` (PID part): Euler steps per second per core, time per route-km
//! on the demo routes (features from the committed cache), and the effect of
//! the Euler step on energy (h vs h/10). Prints; asserts nothing.

use std::path::Path;
use std::time::Instant;

use bev_batch::dynamics::command::{simulate, RouteInput};
use bev_batch::dynamics::PidParams;
use bev_batch::stages::energy::{simulate as energy, EnergyInput, EnergyParams};
use bev_batch::stages::kinematics::intervals;
use bev_batch::stages::pid::lut_for;
use bev_batch::stages::reference::{reference, RefInput, ReferenceParams};
use bev_batch::vehicle::{preset_text, Vehicle};

fn grids() -> Vec<(String, polars::prelude::DataFrame)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/cache");
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "json") {
            let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            if m["kind"] == "features" {
                out.push((
                    m["route_hint"].as_str().unwrap_or("").to_string(),
                    bev_batch::output::read_parquet(&p.with_extension("parquet")).unwrap(),
                ));
            }
        }
    }
    out
}

fn main() {
    let veh: Vehicle = serde_norway::from_str(preset_text("nissan_leaf_2016").unwrap()).unwrap();
    let base = PidParams::default();
    let t0 = Instant::now();
    let _ = lut_for(&base);
    println!("required-distance table (h = {} s): built in {:.2} s", base.h_s, t0.elapsed().as_secs_f64());
    let (mut steps, mut secs, mut km) = (0u64, 0.0, 0.0);
    for (name, g) in grids() {
        let f = |c: &str| -> Vec<f64> { g.column(c).unwrap().f64().unwrap().into_no_null_iter().collect() };
        let b = |c: &str| -> Vec<bool> { g.column(c).unwrap().bool().unwrap().iter().map(|x| x.unwrap()).collect() };
        let (sig, st, y) = (b("traffic_signal"), b("stop_sign"), b("yield_sign"));
        let sp: Vec<bool> = (0..sig.len()).map(|i| sig[i] || st[i] || y[i]).collect();
        let (lim, es, cu, hc, inter) =
            (f("speed_limit_kph"), f("edge_speed_kph"), f("curvature"), f("heading_change_deg"), b("intersection"));
        let x = RefInput {
            speed_limit_kph: &lim,
            edge_speed_kph: &es,
            curvature: &cu,
            stop_point: &sp,
            intersection: &inter,
            heading_change_deg: &hc,
        };
        let (_, ty, tr) = reference(&ReferenceParams::default(), &x);
        let stop: Vec<bool> = ty.iter().map(|&t| t == 3).collect();
        let grade = f("grade");
        let mut wh = Vec::new();
        for p in [base.clone(), PidParams { h_s: base.h_s / 10.0, ..base.clone() }] {
            let lut = lut_for(&p);
            let t0 = Instant::now();
            let r = simulate(&p, &lut, &RouteInput { v_track_mps: &tr, stop: &stop }, 0.1).unwrap();
            let dt = t0.elapsed().as_secs_f64();
            if p.h_s == base.h_s {
                steps += r.steps;
                secs += dt;
                km += (tr.len() - 1) as f64 / 1000.0;
            }
            let t: Vec<f64> = r.series.iter().map(|s| s[0]).collect();
            let v: Vec<f64> = r.series.iter().map(|s| s[2]).collect();
            let gr: Vec<f64> = r.series.iter().map(|s| grade[(s[1] as usize).min(grade.len() - 1)]).collect();
            let k = intervals(&t, &v).unwrap();
            let input = EnergyInput {
                time_s: &t,
                dt_s: &k.dt_s,
                speed_mean_mps: &k.speed_mean_mps,
                accel_mps2: &k.accel_mps2,
                distance_m: &k.distance_m,
                grade: &gr,
            };
            wh.push(energy(&veh, &EnergyParams::default(), &input).unwrap().1.wh_per_km.unwrap());
        }
        println!(
            "{name:>40}: {:.0} m, Wh/km at h {:.1}, at h/10 {:.1} ({:+.2} %)",
            tr.len(),
            wh[0],
            wh[1],
            100.0 * (wh[1] - wh[0]) / wh[0]
        );
    }
    println!(
        "PID: {:.1} M Euler steps/s on one core; {:.1} ms per route-km (h = {} s)",
        steps as f64 / secs / 1e6,
        1e3 * secs / km,
        base.h_s
    );
}
